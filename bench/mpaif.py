"""MPAIF: plan latency, and the tick between plans against the AIC's.

- ``single`` / ``single_gp``: one arm, ``jax.jit(slow_step)`` of ``mpaif`` / ``mpaif-gp`` (one
  plan: shifted warm start, ``n_steps`` damped Newton steps over K knots), called in a loop
  from readings that move between calls; median / p90 / min of the ``block_until_ready``
  wall time of each call, and process CPU time per call.
- ``tick``: one arm, ``jax.jit(step)`` of ``mpaif`` (the AIC's flows plus the plan's knot)
  against ``jax.jit(aic.step)`` in the same run: what a tick costs between plans.
- ``batched``: ``jax.jit(jax.vmap(slow_step))`` over B arms; plans per second = B / median.
- ``budget``: the plan runs once per ``SLOW_EVERY`` ticks of 1 ms; ``plan_share_of_period``
  is the single-arm median plan over that period (below 1: the plan fits between ticks;
  the rollout, the export and the robot loop call it at the slow rate, so the 1 kHz tick
  never waits for it).

Wall-clock on a shared machine: compare figures only within one run.
"""

from __future__ import annotations

import platform

import maic_jax  # noqa: F401  (XLA CPU flag before jax initialises)
from maic_jax import precision

precision.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import batched_plan_times, call_times, latency_stats  # noqa: E402
from maic_jax import kinematics, panda  # noqa: E402
from maic_jax.controllers import aic, mpaif  # noqa: E402
from maic_jax.types import Goal, Obs  # noqa: E402


def _inputs(params, b: int | None, dtype):
    rng = np.random.default_rng(0)
    shape = (7,) if b is None else (b, 7)
    idx = 0 if b is None else np.arange(b) % 4
    q = jnp.asarray(panda.GOALS[idx] + rng.normal(0, 0.05, shape), dtype)
    dq = jnp.asarray(rng.normal(0, 0.2, shape), dtype)
    gq = jnp.asarray(panda.GOALS[(idx + 1) % 4] if b is not None else panda.GOALS[1], dtype)
    gp = isinstance(params, mpaif.GPParams)
    fk = kinematics.flange_position if b is None else jax.vmap(kinematics.flange_position)
    obs = Obs(q=q, dq=dq, ee=fk(q) if gp else None)
    goal = Goal(q=gq, ee=fk(gq) if gp else None)
    return obs, goal


def _single(params, n: int, dtype) -> dict:
    plan = jax.jit(lambda p, s, o, g: mpaif.slow_step(p, s, o, g))
    obs, goal = _inputs(params, None, dtype)
    s0 = mpaif.init(params, obs)
    # readings move between calls (untimed), so each warm start is a new problem
    then = lambda c: (c[0], c[1]._replace(q=c[1].q + 1e-3, dq=0.99 * c[1].dq))  # noqa: E731
    calls = call_times(lambda c: (plan(params, c[0], c[1], goal), c[1]), (s0, obs), n, then=then)
    return {
        "compile_s": calls.first_s,
        **latency_stats(calls.seconds, "ms", 90),
        "cpu_ms_per_plan": calls.cpu_s / n * 1e3,
        "n_held": int(calls.carry[0].n_held),
    }


def _tick(params, n: int, dtype) -> dict:
    obs, goal = _inputs(params, None, dtype)
    pa = aic.default_params()
    out = {}
    for name, fn, p, s in (
        ("mpaif", jax.jit(mpaif.step), params, mpaif.init(params, obs)),
        ("aic", jax.jit(aic.step), pa, aic.init(pa, obs)),
    ):
        calls = call_times(lambda s, fn=fn, p=p: fn(p, s, obs, goal)[0], s, n)
        out[name] = latency_stats(calls.seconds, "us", 90)
    out["ratio_median"] = out["mpaif"]["median_us"] / out["aic"]["median_us"]
    return out


def _batched(params, sizes, n: int, dtype) -> dict:
    inputs = lambda b: _inputs(params, b, dtype)  # noqa: E731
    return batched_plan_times(mpaif.slow_step, mpaif.init, params, inputs, sizes, n)


def run(quick: bool = False) -> dict:
    dtype = precision.float_dtype()
    params = mpaif.default_params()
    n = 20 if quick else 200
    gpu = jax.default_backend() != "cpu"
    sizes = (1, 8) if quick else ((1, 8, 64, 1024, 8192) if gpu else (1, 8, 64, 256))
    single = _single(params, n, dtype)
    period_ms = mpaif.SLOW_EVERY * float(params.dt) * 1e3
    res = {
        "platform": platform.platform(),
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "dtype": str(jnp.dtype(dtype)),
        "horizon_s": float(params.horizon),
        "n_knots": params.n_knots,
        "n_steps_per_plan": params.n_steps,
        "slow_every_ticks": mpaif.SLOW_EVERY,
        "single": single,
        "tick": _tick(params, 10 * n, dtype),
        "batched": _batched(params, sizes, max(5, n // 10), dtype),
        "budget": {
            "plan_period_ms": period_ms,
            "plan_share_of_period": single["median_ms"] / period_ms,
        },
    }
    try:
        res["single_gp"] = _single(mpaif.gp_params(), n, dtype)
    except ValueError as e:  # no GP available in this checkout
        res["single_gp"] = {"error": str(e)}
    return res


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=2))
