"""Numerical precision policy.

float32 on GPU (throughput), float64 on CPU: MJX on the 2-core CPU runs faster in float64
than in float32 at 1, 128 and 1,024 arms (50.3k against 17.5k arm-steps/s at 1,024;
``python -m bench --only plant``, ``bench/results/plant-cpu.json``).
Entry points (CLI, sweeps, benchmarks, the tests) call :func:`configure`; library
functions themselves follow the dtype of their inputs.
"""

from __future__ import annotations

import os

import jax


def default_x64() -> bool:
    """float64 on CPU, float32 elsewhere; ``MAIC_JAX_X64=0/1`` overrides."""
    env = os.environ.get("MAIC_JAX_X64")
    if env is not None:
        return env not in ("0", "false", "False", "")
    return jax.default_backend() == "cpu"


def configure(x64: bool | None = None) -> bool:
    """Set ``jax_enable_x64`` by the policy above; returns the choice."""
    x64 = default_x64() if x64 is None else bool(x64)
    jax.config.update("jax_enable_x64", x64)
    return x64


def float_dtype():
    """The float dtype in force (float64 when x64 is enabled)."""
    import jax.numpy as jnp

    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
