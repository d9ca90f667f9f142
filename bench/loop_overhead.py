"""What ``rollout.make_runner`` adds over a hand-written closed loop (AIC, sweeps' plant).

Per arm-step, best of ``repeats`` timed calls after a compiling one, same batch and ticks:

- ``hand``: one ``lax.scan`` of ``plant.step`` + ``plant.observe`` + the AIC's ``step`` with
  the goal of the tick and the goal-error sums, params, goals and model closed over;
- ``runner``: ``rollout.make_runner(..., log=False, stop_failed=True)``, the sweeps' loop,
  at the default log period (10 ticks) and with one log period for the whole run;
- ``runner, model None``: the same runner with ``model=None``, the plant's model folded into
  the compiled program as constants (the CPU's default since attempt 19; a GPU's is the
  model passed, attempt 21, ``rollout.model_arg``), instead of passed as an argument.

The difference between ``hand`` and ``runner`` is the rollout's own cost (log periods,
carry layout, arguments instead of constants); docs/performance.md says what it showed.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from maic_jax import controllers as registry
from maic_jax import plant as plant_lib
from maic_jax import rollout
from maic_jax import scenarios as scen


def _best_us(fn, args, n_arm_steps: int, repeats: int) -> float:
    jax.block_until_ready(jax.tree.leaves(fn(*args)))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(jax.tree.leaves(fn(*args)))
        best = min(best, time.perf_counter() - t0)
    return best / n_arm_steps * 1e6


def run(quick: bool = False, batch: int | None = None, repeats: int = 3) -> dict:
    gpu = jax.default_backend() != "cpu"
    batch = batch or (8 if quick else (65536 if gpu else 128))
    n = 200 if quick else 1000
    ctrl = registry.get("aic")
    params = ctrl.default_params()
    sc = scen.get("vanilla")
    plant = scen.build_plant(sc, limit_constraint=False)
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
                ps = plant_lib.step(plant, model, dist, ps, tau, True)
                return (ps, cs, plant_lib.observe(dist, ps), sq), None

            c0 = (ps, ctrl.init(params, obs), obs, jnp.zeros((), dtype))
            return jax.lax.scan(tick, c0, None, n)[0][3]

        return jax.vmap(one)(keys, dists)

    def runner(log_every: int):
        t = rollout.timing(sc, plant.dt, n * plant.dt, log_every, block=ctrl.slow_every)
        return rollout.make_runner(plant, ctrl, t, log=False, stop_failed=True)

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
    rows = [
        {"case": name, "batch": batch, "us_per_arm_step": _best_us(f, a, batch * n, repeats)}
        for name, (f, a) in cases.items()
    ]
    hand_us = rows[0]["us_per_arm_step"]
    for r in rows:
        r["vs_hand"] = r["us_per_arm_step"] / hand_us
    return {"rows": rows, "n_steps": n, "repeats": repeats, "controller": "aic", "plant": "sweep"}
