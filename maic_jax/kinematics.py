"""Forward kinematics of the Panda in JAX from Franka's modified DH table.

Independent of the MJCF (tests check the two agree to 1e-6 m). Used for the end-effector
reading, goal end-effector positions and the inverse kinematics of the GP data set.

    T_0^F(q) = prod_i RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(q_i) TransZ(d_i) . TransZ(d_F)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from maic_jax import panda


def _link(a, d, alpha, theta):
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st, zero, a * one]),
            jnp.stack([st * ca, ct * ca, -sa * one, -d * sa * one]),
            jnp.stack([st * sa, ct * sa, ca * one, d * ca * one]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def flange_pose(q: Float[Array, "7"]) -> Float[Array, "4 4"]:
    """Base-to-flange homogeneous transform."""
    dh = jnp.asarray(panda.DH_TABLE, dtype=q.dtype)
    T = jnp.eye(4, dtype=q.dtype)
    for i in range(panda.N_JOINTS):
        T = T @ _link(dh[i, 0], dh[i, 1], dh[i, 2], q[i])
    a, d, alpha = panda.FLANGE_DH
    return T @ _link(a, d, alpha, jnp.zeros((), q.dtype))


def flange_position(q: Float[Array, "7"]) -> Float[Array, "3"]:
    """Flange position (m) in the base frame."""
    return flange_pose(q)[:3, 3]


flange_jacobian = jax.jacfwd(flange_position)
"""d flange_position / d q, shape (3, 7)."""
