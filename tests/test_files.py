"""Atomic writes: whole files, no temporaries left, open()'s permissions."""

import os
import stat

import pytest

from maic_jax import files


def test_atomic_write_replaces_whole_and_leaves_nothing_else(tmp_path):
    p = tmp_path / "a.json"
    p.write_text("old")
    assert files.write_text_atomic(p, "new ü") == p
    assert p.read_text(encoding="utf-8") == "new ü"
    files.write_bytes_atomic(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    assert sorted(tmp_path.iterdir()) == [p]  # no temporary left beside it
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask  # as open() makes it, not 0600


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("old")
    with pytest.raises(TypeError):
        files.write_bytes_atomic(p, "not bytes")  # fails inside the write
    assert p.read_text() == "old" and sorted(tmp_path.iterdir()) == [p]
    with pytest.raises(FileNotFoundError):
        files.write_text_atomic(tmp_path / "missing" / "b.txt", "x")
