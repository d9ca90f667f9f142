"""Wall time of an N-point AIC gain search through the product path of
``sweeps/gain_search.py`` (Sobol points, chunks, sharding, CSV appends, resume
bookkeeping), compilation included and the first chunk's time reported apart: the issue's
10,000-point figure of the full vanilla protocol on one GPU.

    python -m bench --only gain_search [--points 10000] [--batches 5000]

``batches``: trials a chunk (one compiled call each, the last padded to it), one search
per size. Defaults: 10,000 points in chunks of 5,000 on a GPU, 64 in chunks of 32 on a
CPU, of the full protocol; ``quick``: 8 points in one chunk of the quick protocol.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import maic_jax  # noqa: F401  (XLA CPU flag before jax starts)


def run(quick: bool = False, points: int | None = None, batches=None) -> dict:
    import jax

    gpu = jax.default_backend() != "cpu"
    n_points = points or (8 if quick else (10_000 if gpu else 64))
    batches = batches or [8 if quick else (5000 if gpu else 32)]
    rows = [gain_search_time(n_points, full=not quick, chunk=b) for b in batches]
    return {"n_points": n_points, "controller": "aic", "scenario": "vanilla",
            "full_protocol": not quick, "n_devices": jax.device_count(),
            "searches": rows}  # fmt: skip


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

    from bench.common import call_times, save_partial
    from maic_jax import precision, sweep
    from maic_jax import search_space as ss

    precision.configure()
    pb = sweep.make_problem(controller, scenario, quick=not full, duration_s=duration_s)
    space = ss.SPACES.get(controller) or ss.auto_space(pb.base_params)
    values = ss.from_unit(space, ss.points(space, method, n_points, 0))
    names = [d.name for d in space]
    chunk_s = []
    done = [0]  # trials finished so far
    t_start = time.perf_counter()

    def ev(ids):
        def one():
            p = ss.to_params(space, pb.base_params, values[ids], broadcast=False)
            return sweep.evaluate(pb, ids, params=p, batch_to=chunk, batched_fields=names)

        call = call_times(one, warm=0)
        chunk_s.append(float(call.seconds[0]))
        done[0] += len(ids)
        print(f"gain search: chunk {len(chunk_s)} of {len(ids)} trials in {chunk_s[-1]:.1f} s",
              flush=True)  # fmt: skip
        # each finished chunk's time, kept if the search is stopped at a time box
        save_partial(
            "gain_search",
            {"n_points": n_points, "chunk": chunk, "n_steps": pb.timing.n_steps,
             "chunk_s": chunk_s, "trials_done": done[0],
             "elapsed_s": time.perf_counter() - t_start},
        )  # fmt: skip
        return {**{d.column: values[ids, j] for j, d in enumerate(space)}, **call.carry}

    tmp = tempfile.mkdtemp() if out is None else out
    path = Path(tmp) / "trials.csv"
    search = call_times(
        lambda: sweep.run_chunked(path, len(values), chunk, ev, {"bench": n_points}, fresh=True),
        warm=0,
    )
    table, total = search.carry, float(search.seconds[0])
    return {
        "controller": controller,
        "scenario": scenario,
        "n_points": int(len(values)),
        "n_steps": pb.timing.n_steps,
        "chunk": chunk,
        "seconds": total,
        "first_chunk_s": chunk_s[0],
        "chunk_s": chunk_s,
        "trials_per_s": len(values) / total,
        "n_failed": int(np.sum(table["failed"])),
        "best_loss": float(np.min(np.where(table["failed"], np.inf, table["loss"]))),
        "csv": str(path),
    }
