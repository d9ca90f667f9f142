"""The user cache folder: what maic_jax can remake but keeps to save time.

One root, ``$MAIC_JAX_CACHE`` (default ``~/.cache/maic_jax``), holds

- ``xla/``: JAX's persistent compilation cache (compiled rollouts), used by every ``maic``
  command, ``maic_jax.reproduce`` and the sweep scripts, so a second run of the same
  command loads its executables instead of compiling them;
- the default GP's fit (:func:`maic_jax.senses.gp.default_cache_path`) when the checkout
  has no ``data/gp/gp.npz``.

Deleting the folder is always safe. ``MAIC_JAX_NO_CACHE=1`` turns the compilation cache off.
"""

from __future__ import annotations

import os
from pathlib import Path


def root() -> Path:
    """The cache root.

    Returns:
        ``$MAIC_JAX_CACHE`` (``~`` expanded), else ``~/.cache/maic_jax``; it may not exist yet.
    """
    return Path(os.environ.get("MAIC_JAX_CACHE") or "~/.cache/maic_jax").expanduser()


def compilation_dir() -> Path:
    """JAX's persistent compilation cache folder, ``root() / "xla"`` (it may not exist yet)."""
    return root() / "xla"


def enable_compilation_cache(enabled: bool = True, min_compile_s: float = 0.5) -> Path | None:
    """Turn JAX's persistent compilation cache on (in :func:`compilation_dir`) or off.

    Off when ``enabled`` is false or ``MAIC_JAX_NO_CACHE`` is set (not ``0``). A second run of
    the same rollouts then loads their executables instead of compiling them; compiles
    shorter than ``min_compile_s`` are not stored.

    Args:
        enabled: whether to use the cache.
        min_compile_s: the shortest compile that is cached (s).

    Returns:
        The cache folder, or None when off (or the folder cannot be made).
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    if os.environ.get("MAIC_JAX_NO_CACHE", "0") not in ("", "0"):
        enabled = False
    path = compilation_dir() if enabled else None
    if path is not None:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            path = None  # a cache is an optimisation only
    jax.config.update("jax_enable_compilation_cache", path is not None)
    if path is not None:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    cc.reset_cache()  # settings changed after an earlier compile take effect
    return path
