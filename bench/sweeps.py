"""Sweep throughput: trials per second against batch size, and a timed N-point gain search.

    python -c "import bench.sweeps as b; print(b.run(quick=True))"
    python -c "import bench.sweeps as b; print(b.gain_search_time(10_000, chunk=4096))"   # GPU

``run`` times one chunk of an AIC gain search (Sobol points of its declared space, the
vanilla protocol cut to ``duration_s``) at several batch sizes, after compilation
(compile time reported apart); the baseline is batch 1 of the same run. The batch is
sharded over every visible device (:mod:`maic_jax.sweep`).

``gain_search_time`` is the whole product path of ``sweeps/gain_search.py`` (points,
chunks, sharding, CSV appends, resume bookkeeping) for ``n_points`` trials of the full
vanilla protocol by default: the issue's 10,000-point figure on one GPU.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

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

    from bench.common import save_partial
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
        t0 = time.perf_counter()
        sweep.evaluate(pb, ids, params=params)
        compile_s = time.perf_counter() - t0
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            sweep.evaluate(pb, ids, params=params)
            best = min(best, time.perf_counter() - t0)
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


def gain_search_time(
    n_points: int = 10_000,
    controller: str = "aic",
    scenario: str = "vanilla",
    full: bool = True,
    duration_s: float | None = None,
    chunk: int = 2048,
    method: str = "sobol",
    out: str | None = None,
) -> dict:
    """Wall time of an ``n_points`` gain search (compile included and reported apart)."""
    import numpy as np

    from maic_jax import precision, sweep
    from maic_jax import search_space as ss

    precision.configure()
    pb = sweep.make_problem(controller, scenario, quick=not full, duration_s=duration_s)
    space = ss.SPACES.get(controller) or ss.auto_space(pb.base_params)
    values = ss.from_unit(space, ss.points(space, method, n_points, 0))
    names = [d.name for d in space]
    first = []
    done = [0]  # trials finished so far

    from bench.common import save_partial

    t_start = time.perf_counter()

    def ev(ids):
        t = time.perf_counter()
        p = ss.to_params(space, pb.base_params, values[ids], broadcast=False)
        res = sweep.evaluate(pb, ids, params=p, batch_to=chunk, batched_fields=names)
        first.append(time.perf_counter() - t)
        done[0] += len(ids)
        print(
            f"gain search: chunk {len(first)} of {len(ids)} trials in {first[-1]:.1f} s", flush=True
        )
        # each finished chunk's time, kept if the search is stopped at a time box
        save_partial(
            "gain_search",
            {"n_points": n_points, "chunk": chunk, "n_steps": pb.timing.n_steps,
             "chunk_s": first, "trials_done": done[0],
             "elapsed_s": time.perf_counter() - t_start},
        )  # fmt: skip
        return {**{d.column: values[ids, j] for j, d in enumerate(space)}, **res}

    tmp = tempfile.mkdtemp() if out is None else out
    path = Path(tmp) / "trials.csv"
    t0 = time.perf_counter()
    table = sweep.run_chunked(path, len(values), chunk, ev, {"bench": n_points}, fresh=True)
    total = time.perf_counter() - t0
    return {
        **_device(),
        "controller": controller,
        "scenario": scenario,
        "n_points": int(len(values)),
        "n_steps": pb.timing.n_steps,
        "chunk": chunk,
        "seconds": total,
        "first_chunk_s": first[0],
        "trials_per_s": len(values) / total,
        "n_failed": int(np.sum(table["failed"])),
        "best_loss": float(np.min(np.where(table["failed"], np.inf, table["loss"]))),
        "csv": str(path),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=2))
