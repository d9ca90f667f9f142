"""What ``rollout.make_runner`` adds over a hand-written closed loop (AIC).

Per arm-step, best of ``repeats`` timed calls after a compiling one, same batch and ticks:

- ``hand``: one ``lax.scan`` of ``plant.step`` + ``plant.observe`` + the AIC's ``step`` with
  the goal of the tick and the goal-error sums, params, goals and model closed over;
- ``runner``: ``rollout.make_runner(..., log=False)``, the sweeps' loop, at the default log
  period (10 ticks) and with one log period for the whole run;
- ``runner, model None``: the same runner with ``model=None``, the plant's model folded into
  the compiled program as constants (a CPU's default; a GPU's is the model passed,
  ``rollout.model_arg``), instead of passed as an argument.

The difference between ``hand`` and ``runner`` is the rollout's own cost (log periods,
carry layout, arguments instead of constants); docs/performance.md gives the figures.

    python -m bench --only loop_overhead [--batches 65536] [--steps 1000] [--repeats 3]
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import call_times
from maic_jax import controllers as registry
from maic_jax import plant as plant_lib
from maic_jax import rollout
from maic_jax import scenarios as scen


def run(quick: bool = False, batches=None, steps: int | None = None, repeats: int = 3) -> dict:
    """Rows per (case, batch). Defaults: 65,536 arms on a GPU, 128 on a CPU (8 with
    ``quick``), 1,000 ticks (200 with ``quick``)."""
    gpu = jax.default_backend() != "cpu"
    batches = batches or [8 if quick else (65536 if gpu else 128)]
    n = steps or (200 if quick else 1000)
    rows = [row for b in batches for row in _rows(b, n, repeats)]
    return {"rows": rows, "n_steps": n, "repeats": repeats, "controller": "aic"}


def _rows(batch: int, n: int, repeats: int) -> list[dict]:
    ctrl = registry.get("aic")
    params = ctrl.default_params()
    sc = scen.get("vanilla")
    plant = scen.build_plant(sc)
    model = plant.model
    dtype = model.opt.timestep.dtype
    goals = rollout.make_goals(sc, ctrl.senses, dtype, None)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys)
    q0 = jnp.asarray(sc.start, dtype)
    tm = rollout.timing(sc, plant.dt, n * plant.dt, block=ctrl.slow_every)

    def hand(keys, dists):
        def one(key, dist):
            ps = plant_lib.init(plant, model, q0, key)
            obs = plant_lib.observe(dist, ps)

            def tick(c, _):
                ps, cs, obs, sq = c
                seg = jnp.minimum(ps.tick // tm.hold_steps, goals.q.shape[0] - 1)
                goal = jax.tree.map(lambda g: g[seg], goals)
                cs, tau = ctrl.step(params, cs, obs, goal)
                sq = sq + jnp.sum((ps.data.qpos[:7] - goal.q) ** 2)
                ps = plant_lib.step(plant, model, dist, ps, tau)
                return (ps, cs, plant_lib.observe(dist, ps), sq), None

            c0 = (ps, ctrl.init(params, obs), obs, jnp.zeros((), dtype))
            return jax.lax.scan(tick, c0, None, n)[0][3]

        return jax.vmap(one)(keys, dists)

    def runner(log_every: int):
        t = rollout.timing(sc, plant.dt, n * plant.dt, log_every, block=ctrl.slow_every)
        return rollout.make_runner(plant, ctrl, t, log=False)

    full = (params, dists, keys, model, goals, q0)
    r10, r_once = runner(10), runner(n)
    cases = {
        "hand": (jax.jit(hand), (keys, dists)),
        "runner": (lambda *a: r10(*a).acc, full),
        "runner, one log period": (lambda *a: r_once(*a).acc, full),
        "runner, model None (folded in)": (
            lambda *a: r10(*a).acc,
            (params, dists, keys, None, goals, q0),
        ),
    }
    rows = []
    for name, (f, a) in cases.items():
        best = float(np.min(call_times(lambda f=f, a=a: f(*a), n=repeats).seconds))
        rows.append({"case": name, "batch": batch, "us_per_arm_step": best / (batch * n) * 1e6})
    hand_us = rows[0]["us_per_arm_step"]
    for r in rows:
        r["vs_hand"] = r["us_per_arm_step"] / hand_us
    return rows
