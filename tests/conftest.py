"""Test session set-up: the package's precision policy (float64 on CPU) and fixed seeds.

Closed-loop rollouts compile for several seconds; tests share compiled runners through
session-scoped fixtures and use short horizons.
"""

import maic_jax  # noqa: F401  (sets the XLA CPU flag before jax initialises)
from maic_jax import precision

precision.configure()
