"""Helpers shared by the benchmarks."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np


def run_meta(command: str) -> dict:
    """Where and how a result was measured: the fields every results JSON carries."""
    return {
        "platform": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "jax_version": jax.__version__,
        "x64": bool(jax.config.jax_enable_x64),
        "date": time.strftime("%Y-%m-%d"),
        "command": command,
    }


def time_calls(fn, carry, n: int, warm: int) -> dict:
    """Latency of ``carry = fn(carry)`` (state fed back, as in a loop): ``warm`` untimed calls,
    then ``n`` calls each ``block_until_ready`` and timed with ``time.perf_counter``; us."""
    for _ in range(warm):
        carry = jax.block_until_ready(fn(carry))
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        carry = jax.block_until_ready(fn(carry))
        ts[i] = time.perf_counter() - t0
    us = ts * 1e6
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "min_us": float(np.min(us)),
        "n_calls": n,
    }


def save_partial(name: str, res: dict) -> None:
    """Write ``res`` to ``$BENCH_PARTIAL_DIR/<name>_partial-<platform>.json`` when that is set.

    A module calls this after each finished row, so a run killed at its time box (the
    device calls have one) still leaves every figure it had measured."""
    d = os.environ.get("BENCH_PARTIAL_DIR")
    if d:
        meta = run_meta(f"python -m bench --only {name} (partial: rows finished so far)")
        path = Path(d) / f"{name}_partial-{meta['platform']}.json"
        path.write_text(json.dumps({**meta, **res}, indent=2, default=float))
