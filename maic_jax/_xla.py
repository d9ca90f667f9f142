"""XLA flags the package needs, set before jax initialises its backend.

MJX on CPU with jax 0.10.x runs ~800x slower with XLA's CPU fusion emitters (measured on
the 2-core CI machine, see docs/performance.md), so the package turns them off. XLA reads
``XLA_FLAGS`` when the first backend is created, which is after ``import jax`` but before
the first computation; we therefore set it on import of ``maic_jax`` and check it worked.
"""

from __future__ import annotations

import os
import sys
import warnings

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - private API moved
        return True


def _jaxlib_has_flag() -> bool:
    """The flag exists up to jaxlib 0.10.x; jaxlib 0.11 removed it and aborts on it."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major, minor = (int(v) for v in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return False
    return (major, minor) < (0, 11)


def ensure_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags or not _jaxlib_has_flag():
        return
    if _backend_started():
        warnings.warn(
            "maic_jax: jax was initialised before maic_jax was imported, without "
            f"XLA_FLAGS={CPU_FLAG}; MJX on CPU will be ~800x slower. Import maic_jax "
            "first or export the flag.",
            RuntimeWarning,
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()


def import_mjx_quietly() -> None:
    """Import mujoco.mjx once with stdout captured: MJX 3.17 prints "Failed to import warp"
    when the optional Warp backend is absent, which would pollute our CLI's output."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx  # noqa: F401
