"""Numerical precision policy.

float32 on GPU (throughput), float64 on CPU: MJX on the 2-core CPU runs faster in float64
than in float32 at 1, 128 and 1,024 arms (50.3k against 17.5k arm-steps/s at 1,024;
``python -m bench --only plant``, ``bench/results/plant-cpu.json``).
Entry points (CLI, sweeps, benchmarks, the tests) call :func:`configure`; library
functions themselves follow the dtype of their inputs.

float32 means float32 in matrix products too: :func:`configure` sets JAX's default matmul
precision to ``"highest"``. Without it, XLA on NVIDIA cards multiplies float32 matrices in
TF32 (inputs rounded to a 10-bit mantissa), and the GP's posterior mean ``k(mu, X) alpha``,
a sum of terms of size ~20 that cancel to ~0.3 m, comes out 0.6-1.1 m wrong at the paper's
goals (TF32 rounding emulated in numpy; on an H200, MAIC-GP's end-effector reconstruction
error was 0.57 m against 7 mm in float64 on the CPU). ``MAIC_JAX_MATMUL`` overrides it (e.g.
``default`` for TF32 where a benchmark wants it).

One exception, set on the model rather than here: the MVAE's image decoder multiplies in
TF32 (``mvae.Model.image_precision``), where it makes MAIC-VAE's camera-rate update 2.5x
faster on an H100 and changes the visual drive by a median 0.2 %; see there.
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
    """Set ``jax_enable_x64`` and the matmul precision by the policy above; returns x64."""
    x64 = default_x64() if x64 is None else bool(x64)
    jax.config.update("jax_enable_x64", x64)
    jax.config.update("jax_default_matmul_precision", os.environ.get("MAIC_JAX_MATMUL", "highest"))
    return x64


def float_dtype():
    """The float dtype in force (float64 when x64 is enabled)."""
    import jax.numpy as jnp

    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
