"""Crash-safe file writes: a killed run leaves the old file or the new one, never a part."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

# read once at import (os.umask can only be read by setting it): temporary files get the
# permissions open() would have given, not mkstemp's 0600
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder: write, fsync,
    then ``os.replace`` (atomic on one file system), so a file read after a kill is whole.

    The temporary file's name is unique (``.<name>.<random>.tmp``), so two writers of the
    same path (threads finishing cells, two processes on one folder) never write into each
    other's temporary; the last ``os.replace`` wins. The file gets the permissions ``open``
    would have given it (the process's umask). On an error the temporary file is removed.

    Args:
        path: the destination (its folder must exist).
        data: the contents.

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """:func:`write_bytes_atomic` of ``text`` encoded (UTF-8 by default).

    Args:
        path: the destination (its folder must exist).
        text: the contents.
        encoding: the text encoding.

    Returns:
        ``path`` as a Path.
    """
    return write_bytes_atomic(path, text.encode(encoding))
