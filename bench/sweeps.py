"""Sweep throughput: trials per second against batch size.

    python -m bench --only sweeps [--batches 1,1024,8192] [--repeats 2]

Times one chunk of an AIC gain search (Sobol points of its declared space, the vanilla
protocol cut to ``duration_s``) at several batch sizes, after compilation (compile time
reported apart); the baseline is batch 1 of the same run. The batch is sharded over every
visible device (:mod:`maic_jax.sweep`). A whole N-point search: ``bench/gain_search.py``.
"""

from __future__ import annotations

import maic_jax  # noqa: F401  (XLA CPU flag before jax starts)


def _device() -> dict:
    import jax

    return {
        "platform": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "n_devices": jax.device_count(),
    }


def run(
    quick: bool = False,
    batches: tuple[int, ...] | None = None,
    duration_s: float | None = None,
    controller: str = "aic",
    repeats: int = 2,
) -> dict:
    """Trials/s and arm-steps/s per batch size (one compiled runner per size)."""
    import jax
    import numpy as np

    from bench.common import call_times, save_partial
    from maic_jax import precision, sweep
    from maic_jax import search_space as ss

    precision.configure()
    gpu = jax.default_backend() != "cpu"
    batches = batches or ((1, 8) if quick else ((1, 1024, 8192) if gpu else (1, 4, 16, 64)))
    duration_s = duration_s or (0.2 if quick else 1.0)
    pb = sweep.make_problem(controller, "vanilla", quick=True, duration_s=duration_s)
    space = ss.SPACES.get(controller) or ss.auto_space(pb.base_params)
    rows = []
    for b in batches:
        values = ss.from_unit(space, ss.points(space, "sobol", b, 0))
        ids = np.arange(b)
        params = ss.to_params(space, pb.base_params, values)
        calls = call_times(lambda i=ids, p=params: sweep.evaluate(pb, i, params=p), n=repeats)
        best, compile_s = float(np.min(calls.seconds)), calls.first_s
        rows.append(
            {
                "controller": controller,
                "n_steps": pb.timing.n_steps,
                "batch": b,
                "seconds": best,
                "trials_per_s": b / best,
                "arm_steps_per_s": b * pb.timing.n_steps / best,
                "first_call_s": compile_s,
            }
        )
        save_partial("sweeps", {"rows": rows})
    base = rows[0]["trials_per_s"]
    for r in rows:
        r["speedup_vs_batch1"] = r["trials_per_s"] / base
    return {
        **_device(),
        "jax": jax.__version__,
        "x64": bool(jax.config.jax_enable_x64),
        "controller": controller,
        "n_steps": pb.timing.n_steps,
        "baseline": "batch 1 of the same run",
        "rows": rows,
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=2))
