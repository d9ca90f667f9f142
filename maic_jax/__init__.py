"""maic-jax: multisensory active-inference torque control of a simulated Panda in JAX.

Importing the package sets the XLA CPU flag MJX needs (see :mod:`maic_jax._xla`), so import
``maic_jax`` before doing any JAX computation.
"""

from maic_jax import _xla

_xla.ensure_cpu_flags()
_xla.import_mjx_quietly()

from maic_jax.types import Controller, Goal, Obs  # noqa: E402

__all__ = ["Controller", "Goal", "Obs", "__version__"]
__version__ = "0.1.0"
