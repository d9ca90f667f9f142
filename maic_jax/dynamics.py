"""Rigid-body dynamics of the *nominal* Panda (the bare bundled model), through MJX.

What the controllers' models know: no payload, no friction, no band. Gravity is excluded
everywhere because the robot (FCI) compensates it. Equation of motion::

    M(q) ddq + c(q, dq) = tau          (c = C(q, dq) dq, Coriolis and centrifugal)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float
from mujoco import mjx

from maic_jax import panda


@functools.lru_cache(maxsize=4)
def nominal_model(x64: bool) -> mjx.Model:
    """MJX copy of the bundled Panda with gravity off (cached per precision)."""
    m = panda.mj_model()
    m.opt.gravity[:] = 0.0
    model = mjx.put_model(m)
    dtype = jnp.float64 if x64 else jnp.float32
    return jax.tree.map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, model
    )


def _model_for(x: Array) -> mjx.Model:
    return nominal_model(x.dtype == jnp.float64)


def _data(model: mjx.Model, q: Array, dq: Array) -> mjx.Data:
    return mjx.make_data(model).replace(qpos=q, qvel=dq)


def coriolis(q: Float[Array, "7"], dq: Float[Array, "7"]) -> Float[Array, "7"]:
    """c(q, dq) = C(q, dq) dq of the nominal model (gravity excluded)."""
    model = _model_for(q)
    d = _data(model, q, dq)
    d = mjx.kinematics(model, d)
    d = mjx.com_pos(model, d)
    d = mjx.com_vel(model, d)
    d = mjx.rne(model, d)
    return d.qfrc_bias


def mass_matrix(q: Float[Array, "7"]) -> Float[Array, "7 7"]:
    """Joint-space inertia M(q) of the nominal model (armature included)."""
    model = _model_for(q)
    d = _data(model, q, jnp.zeros_like(q))
    d = mjx.kinematics(model, d)
    d = mjx.com_pos(model, d)
    d = mjx.crb(model, d)
    return mjx.full_m(model, d)


def forward_dynamics(
    q: Float[Array, "7"], dq: Float[Array, "7"], tau: Float[Array, "7"]
) -> Float[Array, "7"]:
    """ddq = M(q)^-1 (tau - c(q, dq)), gravity compensated by the robot."""
    return jnp.linalg.solve(mass_matrix(q), tau - coriolis(q, dq))
