"""Batched closed loop against the arm chunk at one batch size: which ``arm_chunk`` to give
``rollout.make_runner`` on this machine.

    python -m bench --only arm_chunk [--arm-chunks 65536,16384] [--repeats 3] [--controllers aic]
                                     [--batches 262144] [--steps 10]

Why (docs/performance.md): chunks of arms inside one program let a batch past one vmap's
memory run, and on the 2-core CPU they also ran faster than one vmap at the same size. This
measures that in one run: at each batch, one vmap over every arm (the reference,
``arm_chunk`` ``None``) and each chunk size asked for that is smaller than the batch. All
are compiled first, then timed in turn, round after round, on the same arms, so a slow spell
of the host (on the 2-core VM one timed call of the same program varied widely between runs
minutes apart) falls on every size alike; a row gives the median and the best of its rounds,
and ``ratio_vs_one_vmap`` is of the medians. A chunk's working set is about its arms times
the one vmap's ``bytes_per_arm``; the rows give both, so a speed-up that follows the chunk's
fit in a cache can be read off.
"""

from __future__ import annotations

import jax
import numpy as np

from bench.closed_loop import case_name, compile_timed, error_text, memory_footprint, prepare
from bench.common import call_times, save_partial


def _minor_faults() -> int:
    """This process's minor page faults so far (a page first touched, or handed back by the
    allocator and touched again). A timed call's count says how much fresh memory it maps:
    on this VM a first touch costs far more than a reuse. 0 where the OS does
    not count them."""
    try:
        import resource
    except ImportError:  # not a Unix
        return 0
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def fresh_page_us(n_bytes: int = 1 << 28, repeats: int = 3) -> float | None:
    """Microseconds a first touch of a fresh page (4 kB on x86-64 Linux) costs here, median of
    ``repeats``: an anonymous map of ``n_bytes`` written once a page, no huge pages asked for
    (XLA:CPU's temporaries ask for none either). It prices a call's minor page faults;
    ``None`` where the OS does not count them."""
    import mmap

    costs = []
    for _ in range(repeats):
        with mmap.mmap(-1, n_bytes) as m:

            def touch(m=m):  # the view is gone after the call: the map closes only then
                np.frombuffer(m, dtype=np.uint8)[:: mmap.PAGESIZE] = 1

            f0 = _minor_faults()
            dt = float(call_times(touch, n=1, warm=0).seconds[0])
            df = _minor_faults() - f0
        if df <= 0:
            return None
        costs.append(dt / df * 1e6)
    return float(np.median(costs))


def _variant_name(name: str, batch: int, chunk: int | None) -> str:
    """A variant's key in ``errors``: closed_loop's case name, ``@chunk<N>`` when chunked."""
    return case_name((name, batch)) + (f"@chunk{chunk}" if chunk else "")


def _variants(name: str, batch: int, n_steps: int, chunks: list[int], errors: dict):
    """{arm_chunk: (compiled rollout, compile seconds, ticks)} of one vmap (``None``) and each
    chunk smaller than ``batch``, and the arms' arguments (the same for all: seed 0); a
    variant that fails to build or compile is reported in ``errors`` and left out."""
    out, make_args = {}, None
    for chunk in [None, *(c for c in chunks if c < batch)]:
        case = _variant_name(name, batch, chunk)
        try:
            low, make_args, steps = prepare(name, batch, n_steps, chunk)
            comp, c_s = compile_timed(low)
            if isinstance(comp, Exception):
                raise comp
        except Exception as e:  # an unknown controller, a missing model
            errors[case] = error_text(e)
        else:
            out[chunk] = (comp, c_s, steps)
    return out, (make_args() if out else None)


def run(
    quick: bool = False,
    controllers=None,
    batches=None,
    steps: int | None = None,
    arm_chunks=None,
    repeats: int = 3,
) -> dict:
    """Rows per (controller, batch): one vmap, then each of ``arm_chunks`` smaller than the
    batch, largest first; ``repeats`` timed rounds after one warm-up call each. Defaults:
    AIC, 10 ticks (the fewest a rollout has: one log period); on a CPU 262,144 arms in
    chunks of 65,536 down to 1,024, on a GPU 8,388,608 arms (the largest one vmap that
    compiled inside a device call) in chunks of 2,097,152 down to 131,072; ``quick``: 64
    arms in chunks of 16.
    A variant that fails (out of memory) is reported in ``errors`` and timed no more."""
    gpu = jax.default_backend() != "cpu"
    controllers = list(controllers or ["aic"])
    if batches is None:
        batches = [64] if quick else ([2**23] if gpu else [2**18])
    if arm_chunks is None:
        if quick:
            arm_chunks = [16]
        else:
            arm_chunks = [2**21, 2**19, 2**17] if gpu else [2**16, 2**14, 2**12, 2**10]
    chunks = sorted(set(arm_chunks), reverse=True)
    n_steps = steps or 10
    rows, errors = [], {}
    for name in controllers:
        for b in batches:
            rows += _timed_in_turn(name, b, n_steps, chunks, repeats, errors)
            save_partial("arm_chunk", {"by_chunk": rows, "errors": errors})
    return {"by_chunk": rows, "errors": errors, "n_steps": n_steps, "repeats": repeats,
            "fresh_page_fault_us": fresh_page_us()}  # fmt: skip


def _timed_in_turn(name, batch, n_steps, chunks, repeats, errors) -> list[dict]:
    """The rows of one (controller, batch): each variant's warm-up call, then ``repeats``
    rounds timing every variant once in turn."""
    variants, args = _variants(name, batch, n_steps, chunks, errors)
    times, faults, first, finite = {c: [] for c in variants}, {c: [] for c in variants}, {}, {}
    for round_ in range(repeats + 1):  # round 0 is the warm-up
        for chunk, (comp, _, _) in variants.items():
            if chunk not in times:
                continue
            f0 = _minor_faults()
            try:
                call = call_times(lambda comp=comp: comp(*args).acc, n=1, warm=0)
            except Exception as e:  # out of memory
                errors[_variant_name(name, batch, chunk)] = error_text(e)
                del times[chunk]
                continue
            dt, df = float(call.seconds[0]), _minor_faults() - f0
            if round_ == 0:
                first[chunk] = dt
                finite[chunk] = bool(np.all(np.isfinite(np.asarray(call.carry["goal"]["sq"]))))
            else:
                times[chunk].append(dt)
                faults[chunk].append(df)
            del call
    rows = []
    for chunk, ts in times.items():
        comp, c_s, steps = variants[chunk]
        rows.append({
            "controller": name, "batch": batch, "arm_chunk": chunk,
            "arm_steps_per_s": batch * steps / float(np.median(ts)),
            "arm_steps_per_s_best": batch * steps / min(ts), "n_steps": steps,
            "rounds_s": ts, "minor_page_faults_per_call": int(np.median(faults[chunk])),
            "compile_s": c_s, "first_run_s": first[chunk],
            "finite": finite[chunk], **(memory_footprint(comp, batch) or {}),
        })  # fmt: skip
    if rows and rows[0]["arm_chunk"] is None:  # the one-vmap reference ran
        for r in rows:
            r["ratio_vs_one_vmap"] = r["arm_steps_per_s"] / rows[0]["arm_steps_per_s"]
    return rows
