"""The reproduction's rollouts one at a time: the controllers without the camera, each alone
against all of them side by side in one program (:mod:`maic_jax.controllers.combined`), per
group of experiments, at ``--batches`` arms per cell.

``maic reproduce`` runs its rollouts several at a time; there each one's compile and run
share the host and the card with the others. Here nothing else runs, so a row says what
one rollout costs: its lowering, its compile (with ``maic reproduce``'s compiler options,
:func:`maic_jax.reproduce.run.compiler_options`, and no persistent cache), and the run of
``--steps`` ticks (the second call; the first is ``first_run_s``). The combined row is the
baseline of the same run: ``alone_over_combined`` is the summed per-tick time of the
controllers alone over the combined one's, the card's (or the cores') work that running
side by side saves.

Right after each group's combined row comes the reproduction's controller that never
combines (MAIC-VAE: the camera), alone (a ``separate`` row); these come
for every group before any controller is timed alone for the comparison, and
``protocol_card_s`` adds up, per group of each ``--batches`` size, the combined row's and
the separate rows' time a tick over the full protocol's ticks (80 s of 1 ms ticks): on an
accelerator (where ``maic reproduce`` combines) the card time of a whole run at that size,
the floor of its wall time when the rollouts take turns on the card, before any compile.

    python -m bench --only reproduce_rollouts [--controllers ic,aic,...] [--batches 256]
        [--steps 2000]
"""

from __future__ import annotations

import time

import jax
import numpy as np

from bench.common import save_partial
from maic_jax import controllers as registry
from maic_jax import experiments as exp_lib
from maic_jax import rollout
from maic_jax import scenarios as scen
from maic_jax.controllers import combined
from maic_jax.reproduce import run as repro
from maic_jax.reproduce.draws import DrawRanges

#: the reproduction's controllers that can run side by side
DEFAULT_CONTROLLERS = tuple(
    n for n in repro.DEFAULT_CONTROLLERS if combined.can_combine(registry.get(n))
)
#: and those that run alone (the camera)
SEPARATE_CONTROLLERS = tuple(n for n in repro.DEFAULT_CONTROLLERS if n not in DEFAULT_CONTROLLERS)


def _one(names, group, n_arms: int, n_steps: int, dt: float) -> dict:
    ctrls = [registry.get(n) for n in names]
    params = [repro.controller_params(n) for n in names]
    t0 = time.perf_counter()
    g = repro.lower_group(
        ctrls, params, group, n_arms=n_arms, seed=0, duration_s=n_steps * dt,
        ranges=DrawRanges(),
    )  # fmt: skip
    t1 = time.perf_counter()
    compiled = g.lowered.compile(repro.compiler_options(g.controller))
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(*g.args))
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(*g.args))
    t4 = time.perf_counter()
    return {
        "rollout": " + ".join(names),
        "group": [sc.name for sc in group],
        "arms_per_cell": n_arms,
        "batch": n_arms * len(group) * len(names),
        "lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "first_run_s": t3 - t2,
        "run_s": t4 - t3,
        "us_per_tick": 1e6 * (t4 - t3) / n_steps,
    }


def run(quick: bool = False, controllers=None, batches=None, steps: int | None = None) -> dict:
    gpu = jax.default_backend() != "cpu"
    names = list(controllers or DEFAULT_CONTROLLERS)
    if len(names) < 2:
        raise ValueError("reproduce_rollouts compares two or more controllers side by side")
    n_steps = steps or (100 if quick else 2000)
    arms = list(batches or ([256] if gpu else [2]))
    groups = exp_lib._group([scen.get(e) for e in repro.DEFAULT_EXPERIMENTS])
    groups.sort(key=len, reverse=True)  # the four-experiment group first
    separate = [] if quick or controllers else list(SEPARATE_CONTROLLERS)
    rows: list[dict] = []
    card: dict[str, float] = {}

    def result() -> dict:
        extra = {"protocol_card_s": card} if separate and gpu else {}
        return {"rows": rows, "n_steps": n_steps, **extra}

    def save():
        save_partial("reproduce_rollouts", result())

    # First every group's combined and separate rows, which make `protocol_card_s`, so that
    # a run stopped by its time box still has the whole floor; then the comparison alone.
    for n in arms:
        combined_rows = []
        for group in groups[:1] if quick else groups:
            dt = scen.build_plant(group[0]).dt  # the group's control period
            both = _one(names, group, n, n_steps, dt)
            rows.append(both)
            combined_rows.append((group, dt, both))
            save()
            tick_us = both["us_per_tick"]
            for name in separate:
                rows.append({**_one([name], group, n, n_steps, dt), "separate": True})
                tick_us += rows[-1]["us_per_tick"]
                save()
            if separate and gpu:  # the whole protocol's ticks of this group, on its card
                ticks = rollout.timing(group[0], dt).n_steps
                card[str(n)] = card.get(str(n), 0.0) + 1e-6 * tick_us * ticks
                save()
        for group, dt, both in combined_rows:
            alone = []
            for name in names:
                alone.append(_one([name], group, n, n_steps, dt))
                rows.append(alone[-1])
                save()
            both["alone_over_combined"] = float(
                np.sum([r["us_per_tick"] for r in alone]) / both["us_per_tick"]
            )
            both["alone_compile_s"] = float(np.sum([r["compile_s"] for r in alone]))
            save()
    return result()
