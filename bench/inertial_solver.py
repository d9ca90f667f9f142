"""The inertial experiment's constraint solve: MuJoCo's default solver iterations against the
plant's cap (:data:`maic_jax.scenarios.BOTTLE_SOLVER_ITERATIONS`), arm-steps/s per batch.

The plant is the inertial experiment's (the bottle's water on three slide joints with
travel limits, the only constraint rows of any experiment's plant), each arm with its own
drawn bottle (:func:`maic_jax.reproduce.draws.draw_arms`, the per-arm model the
reproduction runs), under a PD law toward goal 1 from home, so the water swings into its
limits. Baseline in the same run: the same rollout with MuJoCo's default ``iterations=100``,
``ls_iterations=50``. ``max_abs_dq_arm_rad`` and ``max_abs_dwater_m`` are the largest
differences of an arm joint and of a water slide between the two settings over the rollout,
of any arm (``max_abs_dqpos`` the larger of both; the water's motion is chaotic, so in float32
a rounding difference grows in some drawn arms, and more so the more arms there are).

    python -m bench --only inertial_solver [--batches 64,256] [--steps 2000]
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import call_times
from maic_jax import panda
from maic_jax import plant as P
from maic_jax import scenarios as scen
from maic_jax.reproduce import draws

K = np.array([600.0, 600, 600, 600, 250, 150, 50])
D = np.array([50.0, 50, 50, 20, 20, 20, 10])
#: MuJoCo's own defaults (mjOption), the baseline
MUJOCO_DEFAULT = (100, 50)


def pd_rollout(plant: P.Plant, model_axes, n_steps: int):
    """A jitted ``(model, dist, keys) -> qpos`` (arms, n_steps, nq): the plant from home under
    the PD law K, D toward goal 1, one arm per key (``model_axes``: the model's ``in_axes``,
    None for one model shared by every arm)."""
    dtype = plant.model.opt.timestep.dtype
    goal = jnp.asarray(panda.GOALS[0], dtype)
    q0 = jnp.asarray(panda.HOME, dtype)
    kk, dd = jnp.asarray(K, dtype), jnp.asarray(D, dtype)

    def one(model, dist, key):
        st = P.init(plant, model, q0, key)

        def body(s, _):
            q, dq = P.true_state(s)
            s = P.step(plant, model, dist, s, kk * (goal - q) - dd * dq)
            return s, s.data.qpos

        return jax.lax.scan(body, st, None, length=n_steps)[1]

    return jax.jit(jax.vmap(one, in_axes=(model_axes, 0, 0)))


def _rollout(batch: int, n_steps: int, iterations: int, ls_iterations: int):
    sc = scen.get("inertial")
    mj = scen.build_mj_model(sc)
    mj.opt.iterations, mj.opt.ls_iterations = iterations, ls_iterations
    plant = P.make_plant(mj)
    drawn = draws.draw_arms(sc, plant, batch, 0)
    f = pd_rollout(plant, draws.model_in_axes(plant.model), n_steps)
    args = (drawn.model, drawn.dist, drawn.keys)
    calls = call_times(lambda: f(*args))
    return batch * n_steps / float(calls.seconds[0]), np.asarray(calls.carry)


def run(quick: bool = False, batches=None, steps: int | None = None) -> dict:
    gpu = jax.default_backend() != "cpu"
    n_steps = steps or (200 if quick else 2000)
    if batches is None:
        batches = [4] if quick else ([64, 256, 1024] if gpu else [4, 16, 64])
    cap = (scen.BOTTLE_SOLVER_ITERATIONS, scen.BOTTLE_SOLVER_LS_ITERATIONS)
    rows = []
    for b in batches:
        base, q_base = _rollout(b, n_steps, *MUJOCO_DEFAULT)
        rate, q_cap = _rollout(b, n_steps, *cap)
        rows.append({
            "batch": b,
            "default_arm_steps_per_s": base,
            "capped_arm_steps_per_s": rate,
            "speedup": rate / base,
            "max_abs_dq_arm_rad": float(np.max(np.abs(q_cap - q_base)[..., :7])),
            "max_abs_dwater_m": float(np.max(np.abs(q_cap - q_base)[..., 7:])),
            "max_abs_dqpos": float(np.max(np.abs(q_cap - q_base))),
        })  # fmt: skip
    return {
        "rows": rows,
        "n_steps_per_rollout": n_steps,
        "solver_default": list(MUJOCO_DEFAULT),
        "solver_capped": list(cap),
    }
