"""Compile time and XLA's memory analysis of the batched closed loop against batch size,
without running it.

    python -m bench --only compile_scaling [--controllers aic] [--batches 1048576,8388608]
                                           [--steps 20] [--arm-chunk N]

Why (docs/performance.md): on a GPU one vmap of the closed loop past 8.4M arms can compile
for minutes, so a run that outlasts its time box says nothing about memory. The rollout
here is lowered from shapes and only compiled, so no arm's array is ever made: a size past
a device's memory still compiles and reports the bytes it would ask for, and a compile
whose time jumps with the batch shows up as a compile, not as a run. On a GPU each row also
says whether those bytes fit the device's allocator limit.
"""

from __future__ import annotations

import math
import re

import jax

from bench.closed_loop import (
    case_name,
    chunk_for,
    compile_timed,
    error_text,
    memory_footprint,
    prepare,
)
from bench.common import save_partial


def _device_limit() -> int | None:
    """Bytes the device's allocator may hand out (``memory_stats()['bytes_limit']``);
    ``None`` on a CPU, which reports none."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001  (not every runtime provides it)
        return None
    return int(stats["bytes_limit"]) if stats and "bytes_limit" in stats else None


def largest_per_arm_array(compiled, batch: int) -> dict | None:
    """The array of the compiled program with the most elements an arm, among those whose
    shape has a ``batch``-long axis: its shape, its elements an arm, and whether its element
    count passes 2^31 - 1 (where 32-bit indexing ends).
    ``None`` where the runtime gives no HLO text or no shape has such an axis."""
    try:
        text = compiled.as_text()
    except Exception:  # noqa: BLE001  (not every runtime provides it)
        return None
    best = None
    for m in re.finditer(r"\b[a-z]+[0-9]*\[([0-9,]+)\]", text):
        dims = [int(d) for d in m.group(1).split(",")]
        if batch in dims:
            n = math.prod(dims)
            if best is None or n > best[0]:
                best = (n, dims)
    if best is None:
        return None
    n, dims = best
    return {"largest_array_shape": dims, "largest_array_elements_per_arm": n // batch,
            "largest_array_past_int32": n > 2**31 - 1}  # fmt: skip


def run(
    quick: bool = False,
    controllers=None,
    batches=None,
    steps: int | None = None,
    arm_chunk: int | None = None,
) -> dict:
    """One row per (controller, batch): ``compile_s``, XLA's ``device_bytes`` /
    ``bytes_per_arm``, the largest per-arm array (:func:`largest_per_arm_array`), and, where
    the device reports a limit, ``fits_device``. Defaults: the AIC, 20 ticks, at 1M to
    33.6M arms (8 and 1,024 with ``quick``), one vmap (``arm_chunk`` as in
    :func:`bench.closed_loop.run`)."""
    controllers = list(controllers or ["aic"])
    if batches is None:
        batches = [8, 1024] if quick else [2**20, 2**23, 2**24, 2**25]
    n_steps = steps or 20
    limit = _device_limit()
    rows, errors = [], {}
    for name in controllers:
        for b in batches:
            case = case_name((name, b))
            chunk = chunk_for(b, name, arm_chunk)
            try:
                low, _, ticks = prepare(name, b, n_steps, chunk)
            except Exception as e:  # an unknown controller, a missing model
                errors[case] = error_text(e)
                continue
            comp, c_s = compile_timed(low)
            if isinstance(comp, Exception):
                errors[case] = error_text(comp)
            else:
                row = {"controller": name, "batch": b, "n_steps": ticks,
                       "compile_s": c_s, **(memory_footprint(comp, b) or {})}  # fmt: skip
                row.update(largest_per_arm_array(comp, b) or {})
                if chunk:
                    row["arm_chunk"] = chunk
                if limit is not None and "device_bytes" in row:
                    row["device_bytes_limit"] = limit
                    row["fits_device"] = row["device_bytes"] <= limit
                rows.append(row)
                del comp  # one compiled program held at a time
            # a time box may end inside the next, slower compile
            save_partial("compile_scaling", {"compile": rows, "errors": errors})
    return {"compile": rows, "errors": errors, "n_steps": n_steps}
