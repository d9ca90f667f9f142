"""Crash-safe file writes: a killed run leaves the old file or the new one, never a part."""

from __future__ import annotations

import os
from pathlib import Path


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through ``path.tmp``: write, fsync, then ``os.replace``
    (atomic on one file system), so a checkpoint read after a kill is whole.

    Args:
        path: the destination (its folder must exist).
        data: the contents.

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path
