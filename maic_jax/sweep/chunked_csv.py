"""A sweep as a resumable CSV: trials run in chunks, each appended in one write.

Trials ``0 .. N-1`` are generated deterministically from the sweep's description (space,
method, seed), so a trial is its index. They run in chunks of a fixed size; each finished
chunk is appended to the CSV in one write and ``fsync``-ed. A restarted sweep reads the CSV
(a torn last line, from a kill mid-write, is cut off), checks that the sidecar
``<csv>.meta.json`` describes the same sweep, and runs only the trials not yet written, in
the same order and the same padded chunk shape, so the finished CSV is byte-identical to an
uninterrupted run's. Process 0 alone reads and writes the files; the others learn which
trials are done from it (:func:`maic_jax.sweep.sharding.broadcast`).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from maic_jax.sweep.sharding import broadcast, is_writer


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def meta_digest(meta: Mapping) -> str:
    """A short hash of a sweep's description (``<csv>.meta.json``).

    Args:
        meta: the sweep's description (JSON-able; other values by ``str``).

    Returns:
        16 hex digits of the SHA-256 of its sorted JSON.
    """
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:16]


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """A sweep CSV as columns (numbers parsed; a torn last line ignored).

    Args:
        path: the CSV file.

    Returns:
        Column -> array (``trial`` int64, ``failed`` bool, others float); empty for an empty file.
    """
    header, rows = _read_rows(Path(path))
    if header is None:
        return {}
    cols = list(zip(*rows, strict=True)) if rows else [()] * len(header)
    out = {}
    for name, col in zip(header, cols, strict=True):
        out[name] = np.asarray([float(x) for x in col]) if col else np.zeros((0,))
    if "trial" in out:
        out["trial"] = out["trial"].astype(np.int64)
    if "failed" in out:
        out["failed"] = out["failed"].astype(bool)
    return out


def _read_rows(path: Path) -> tuple[list[str] | None, list[list[str]]]:
    if not path.exists():
        return None, []
    text = path.read_text()
    complete = text[: text.rfind("\n") + 1] if "\n" in text else ""
    lines = list(csv.reader(io.StringIO(complete)))
    if not lines:
        return None, []
    return lines[0], [r for r in lines[1:] if r]


def _truncate_torn(path: Path) -> None:
    """Cut a partially written last line (a kill during a write)."""
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(path, "r+b") as f:
            f.truncate(end)


def run_chunked(
    path: str | Path,
    n_trials: int,
    chunk: int,
    eval_chunk: Callable[[np.ndarray], Mapping[str, np.ndarray]],
    meta: Mapping,
    *,
    fresh: bool = False,
    progress: bool = True,
    on_chunk: Callable[[int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Run trials ``0 .. n_trials - 1`` in chunks, appending each chunk's rows to ``path``.

    ``eval_chunk(ids) -> {column: (len(ids),) array}`` (the trial inputs and outputs; the
    column set must not change between chunks). Resumes from the trials already in the
    file when its ``<path>.meta.json`` matches ``meta``; ``fresh=True`` starts over.
    ``on_chunk(k)`` is called after chunk k is on disk. Returns the whole CSV's columns.

    Args:
        path: the CSV file (parent folders are made).
        n_trials: the number of trials N.
        chunk: trials per chunk (>= 1).
        eval_chunk: ``eval_chunk(ids) -> {column: (len(ids),) array}``.
        meta: the sweep's description, kept in ``<path>.meta.json``.
        fresh: delete the CSV and its meta file first.
        progress: show a tqdm bar.
        on_chunk: called with the chunk's index after each chunk is on disk.

    Returns:
        The whole CSV's columns (:func:`read_csv`) on process 0; an empty dict on the others.

    Raises:
        ValueError: ``chunk < 1``, a CSV of a different sweep, or columns that change between
            chunks.
    """
    if chunk < 1:
        raise ValueError(f"chunk size must be >= 1, got {chunk}")
    path = Path(path)
    meta_path = Path(str(path) + ".meta.json")
    digest = meta_digest(meta)
    done = np.zeros(n_trials, bool)
    if is_writer():
        path.parent.mkdir(parents=True, exist_ok=True)
        if fresh:
            for p in (path, meta_path):
                if p.exists():
                    p.unlink()
        if path.exists():
            old = json.loads(meta_path.read_text()) if meta_path.exists() else {}
            if old.get("digest") != digest:
                raise ValueError(
                    f"{path} holds a different sweep (its {meta_path.name} does not match); "
                    "choose another output or pass --fresh"
                )
            _truncate_torn(path)
            header, rows = _read_rows(path)
            if header is not None and header[0] == "trial":
                ids = np.asarray([int(r[0]) for r in rows], np.int64)
                done[ids[ids < n_trials]] = True
        else:
            meta_path.write_text(json.dumps({"digest": digest, **meta}, indent=2, default=str))
    done = broadcast(done.astype(np.int32)).astype(bool)
    todo = np.flatnonzero(~done)
    chunks = [todo[i : i + chunk] for i in range(0, todo.size, chunk)]
    bar = None
    if progress and chunks and is_writer():
        from tqdm import tqdm

        bar = tqdm(total=n_trials, initial=int(done.sum()), unit="trial", leave=False)
    header = _read_rows(path)[0] if is_writer() else None
    for k, ids in enumerate(chunks):
        cols = dict(eval_chunk(ids))
        names = ["trial"] + [c for c in cols if c != "trial"]
        if is_writer():
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            if header is None:
                w.writerow(names)
            elif header != names:
                raise ValueError(f"{path}: columns changed between chunks ({header} vs {names})")
            for i, t in enumerate(ids):
                w.writerow([str(int(t))] + [_fmt(np.asarray(cols[c])[i]) for c in names[1:]])
            with open(path, "a") as f:
                f.write(buf.getvalue())
                f.flush()
                os.fsync(f.fileno())
            header = names
        if bar is not None:
            bar.update(ids.size)
        if on_chunk is not None:
            on_chunk(k)
    if bar is not None:
        bar.close()
    return read_csv(path) if is_writer() else {}
