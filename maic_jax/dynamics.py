"""Rigid-body dynamics of the *nominal* Panda (the bare bundled model), through MJX.

What the controllers' models know: no payload, no friction, no band. Gravity is excluded
everywhere because the robot (FCI) compensates it. Equation of motion::

    M(q) ddq + c(q, dq) = tau          (c = C(q, dq) dq, Coriolis and centrifugal)
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float
from mujoco import mjx

from maic_jax import panda, small_linalg


@functools.lru_cache(maxsize=4)
def nominal_model(x64: bool) -> mjx.Model:
    """MJX copy of the bundled Panda with gravity off (cached per precision)."""
    m = panda.mj_model()
    m.opt.gravity[:] = 0.0
    dtype = jnp.float64 if x64 else jnp.float32
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a  # noqa: E731
    # concrete arrays even when first called inside a trace (the cache outlives it)
    with jax.ensure_compile_time_eval():
        return jax.tree.map(cast, mjx.put_model(m))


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


# --- Serial-chain rigid-body algorithms (added for the MPC, issue 6) --------------------------
#
# MJX's generic pipeline costs ~0.25 ms per forward-dynamics call on the 2-core CPU (measured:
# ``jit(rk2)`` of two calls 0.48 ms), and the MPC needs thousands of calls and their Jacobians
# per plan. The Panda is a serial chain of 7 hinges, so the textbook world-frame recursive
# Newton-Euler algorithm (Featherstone 2008, ch. 5) and the Jacobian form of the mass matrix
# are a few dozen small vector ops. They are read from the same MuJoCo model and checked
# against ``mjx.forward`` in tests/test_mpc.py.


class Chain(NamedTuple):
    """Static description of a serial chain of hinges, in each body's parent frame (numpy).

    pos: (n, 3) body origin in its parent; rot: (n, 3, 3) body orientation in its parent;
    axis: (n, 3) hinge axis in the body frame (through the body origin); com: (n, 3) centre
    of mass in the body frame; mass: (n,); inertia: (n, 3, 3) about the centre of mass, body
    frame; armature: (n,); damping: (n,); base_pos: (3,), base_rot: (3, 3) world pose of the
    fixed parent of the first moving body.
    """

    pos: np.ndarray
    rot: np.ndarray
    axis: np.ndarray
    com: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    armature: np.ndarray
    damping: np.ndarray
    base_pos: np.ndarray
    base_rot: np.ndarray


def _quat_mat(quat: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=float))
    return out.reshape(3, 3)


def chain_from_model(m: mujoco.MjModel | None = None) -> Chain:
    """The serial chain of a MuJoCo model whose 7 hinges sit on consecutive bodies.

    Default: the bare bundled Panda (the nominal model). Raises ValueError for other trees.
    """
    m = panda.mj_model() if m is None else m
    n = panda.N_JOINTS
    bodies = np.asarray(m.jnt_bodyid[:n])
    if m.njnt < n or np.any(m.jnt_type[:n] != mujoco.mjtJoint.mjJNT_HINGE):
        raise ValueError("chain_from_model: the first 7 joints must be hinges")
    if np.any(m.body_parentid[bodies[1:]] != bodies[:-1]) or np.any(np.diff(bodies) != 1):
        raise ValueError("chain_from_model: the 7 hinges must sit on a serial chain of bodies")
    if np.any(m.body_jntnum[bodies] != 1) or np.any(np.abs(m.jnt_pos[:n]) > 0):
        raise ValueError("chain_from_model: one hinge per body, through the body origin")
    if m.nbody != bodies[-1] + 1:
        raise ValueError("chain_from_model: bodies after the 7th link are not supported")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    base = int(m.body_parentid[bodies[0]])
    inertia = np.stack(
        [
            _quat_mat(m.body_iquat[b]) @ np.diag(m.body_inertia[b]) @ _quat_mat(m.body_iquat[b]).T
            for b in bodies
        ]
    )
    return Chain(
        pos=np.array(m.body_pos[bodies]),
        rot=np.stack([_quat_mat(m.body_quat[b]) for b in bodies]),
        axis=np.array(m.jnt_axis[:n]),
        com=np.array(m.body_ipos[bodies]),
        mass=np.array(m.body_mass[bodies]),
        inertia=inertia,
        armature=np.array(m.dof_armature[:n]),
        damping=np.array(m.dof_damping[:n]),
        base_pos=np.array(d.xpos[base]),
        base_rot=np.array(d.xmat[base]).reshape(3, 3),
    )


@functools.lru_cache(maxsize=1)
def nominal_chain() -> Chain:
    """The chain of the bare bundled Panda (numpy constants, cached)."""
    return chain_from_model()


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def chain_kinematics(chain: Chain, q: Float[Array, "7"]):
    """World joint axes a_i, joint anchors o_i (body origins), centres of mass x_i and
    world inertias I_i = R_i I_i^body R_i^T. Returns (a, o, x, inertia): (n, 3) x3, (n, 3, 3).

    Body i's pose: o_i = o_{i-1} + R_{i-1} pos_i, R_i = R_{i-1} R_rel,i Rot(axis_i, q_i)
    (hinge through the body origin), Rot by Rodrigues: I + sin(q) K + (1 - cos q) K^2 with
    K = skew(axis). Only these products are sequential; the rest is batched over the links.
    """
    dt = q.dtype
    n = q.shape[0]
    k = jnp.asarray(np.stack([_skew(a) for a in chain.axis]), dt)
    k2 = jnp.asarray(np.stack([_skew(a) @ _skew(a) for a in chain.axis]), dt)
    eye = jnp.eye(3, dtype=dt)
    hinge = eye + jnp.sin(q)[:, None, None] * k + (1 - jnp.cos(q))[:, None, None] * k2
    rel = jnp.einsum("nij,njk->nik", jnp.asarray(chain.rot, dt), hinge)
    pos = jnp.asarray(chain.pos, dt)
    r = jnp.asarray(chain.base_rot, dt)
    p = jnp.asarray(chain.base_pos, dt)
    rots, origins = [], []
    for i in range(n):  # (no scatter ops: they are slow on CPU under vmap and jvp)
        p = p + r @ pos[i]
        r = r @ rel[i]
        rots.append(r)
        origins.append(p)
    rot, o = jnp.stack(rots), jnp.stack(origins)
    a = jnp.einsum("nij,nj->ni", rot, jnp.asarray(chain.axis, dt))
    x = o + jnp.einsum("nij,nj->ni", rot, jnp.asarray(chain.com, dt))
    inertia = jnp.einsum("nij,njk,nlk->nil", rot, jnp.asarray(chain.inertia, dt), rot)
    return a, o, x, inertia


def _jacobians(a, o, x, dtype):
    """Centre-of-mass Jacobians: Jv[i, j] = a_j x (x_i - o_j), Jw[i, j] = a_j for j <= i."""
    n = a.shape[0]
    lower = jnp.tril(jnp.ones((n, n), dtype))  # [i, j] = 1 iff j <= i
    jv = jnp.cross(a[None, :, :], x[:, None, :] - o[None, :, :]) * lower[..., None]
    jw = a[None, :, :] * lower[..., None]
    return jv, jw, lower


def chain_mass_matrix(chain: Chain, q: Float[Array, "7"]) -> Float[Array, "7 7"]:
    """M(q) = sum_i m_i Jv_i^T Jv_i + Jw_i^T I_i Jw_i + diag(armature)."""
    a, o, x, inertia = chain_kinematics(chain, q)
    return _mass(chain, q.dtype, *_jacobians(a, o, x, q.dtype)[:2], inertia)


def _mass(chain: Chain, dtype, jv, jw, inertia):
    m_lin = jnp.einsum("i,ija,ika->jk", jnp.asarray(chain.mass, dtype), jv, jv)
    m_ang = jnp.einsum("ija,iab,ikb->jk", jw, inertia, jw)
    return m_lin + m_ang + jnp.diag(jnp.asarray(chain.armature, dtype))


def _bias(chain: Chain, dq, a, o, x, inertia, jv, jw, lower, ddq=None):
    """c = sum_i Jv_i^T m_i bv_i + Jw_i^T (I_i bw_i + w_i x I_i w_i), the Newton-Euler
    equations projected on the joints, with the bias (ddq = 0) accelerations

        w_i = sum_{j<=i} a_j dq_j,      bw_i = sum_{j<=i} (w_j x a_j) dq_j,
        bv_i = sum_{j<=i} (w_j x a_j dq_j) x (x_i - o_j) + a_j dq_j x (v(x_i) - v(o_j)),

    v(p) the velocity of a point p of the body (point velocities from the same sums).
    With ``ddq``, the accelerations gain Jw_i ddq and Jv_i ddq: the result is then the
    inverse dynamics M(q) ddq + c(q, dq).
    """
    wr = a * dq[:, None]  # (n, 3) relative angular velocity of each joint
    w = jnp.cumsum(wr, axis=0)
    dwr = jnp.cross(w, wr)  # time derivative of a_j dq_j (a_j turns with body j)
    bw = jnp.cumsum(dwr, axis=0)
    vx = jnp.einsum("ija,j->ia", jv, dq)  # com velocities
    # anchor velocities v(o_j) = sum_{k<j} wr_k x (o_j - o_k)  (k = j adds zero)
    vo = jnp.sum(jnp.cross(wr[None, :, :], o[:, None, :] - o[None, :, :]) * lower[..., None], 1)
    rel = x[:, None, :] - o[None, :, :]  # (i, j, 3)
    bv = jnp.cross(dwr[None], rel) + jnp.cross(wr[None], vx[:, None, :] - vo[None, :, :])
    bv = jnp.sum(bv * lower[..., None], axis=1)
    if ddq is not None:
        bw = bw + jnp.cumsum(a * ddq[:, None], axis=0)
        bv = bv + jnp.einsum("ija,j->ia", jv, ddq)
    mass = jnp.asarray(chain.mass, dq.dtype)
    f = mass[:, None] * bv
    iw = jnp.einsum("iab,ib->ia", inertia, w)
    nt = jnp.einsum("iab,ib->ia", inertia, bw) + jnp.cross(w, iw)
    return jnp.einsum("ija,ia->j", jv, f) + jnp.einsum("ija,ia->j", jw, nt)


def chain_bias(chain: Chain, q: Float[Array, "7"], dq: Float[Array, "7"]) -> Float[Array, "7"]:
    """c(q, dq) = C(q, dq) dq of a chain, no gravity (see :func:`_bias` for the math)."""
    a, o, x, inertia = chain_kinematics(chain, q)
    jv, jw, lower = _jacobians(a, o, x, q.dtype)
    return _bias(chain, dq, a, o, x, inertia, jv, jw, lower)


def chain_inverse_dynamics(
    chain: Chain, q: Float[Array, "7"], dq: Float[Array, "7"], ddq: Float[Array, "7"]
) -> Float[Array, "7"]:
    """M(q) ddq + c(q, dq) (no gravity, no damping) in one Newton-Euler pass."""
    a, o, x, inertia = chain_kinematics(chain, q)
    jv, jw, lower = _jacobians(a, o, x, q.dtype)
    arm = jnp.asarray(chain.armature, q.dtype) * ddq  # rotor inertia, outside the links
    return _bias(chain, dq, a, o, x, inertia, jv, jw, lower, ddq) + arm


def chain_forward_dynamics(
    q: Float[Array, "7"],
    dq: Float[Array, "7"],
    tau: Float[Array, "7"],
    chain: Chain | None = None,
) -> Float[Array, "7"]:
    """ddq = M(q)^-1 (tau - c(q, dq) - damping dq) of a chain (default: the nominal Panda),
    gravity compensated by the robot. Same result as :func:`forward_dynamics`, ~20x cheaper."""
    chain = nominal_chain() if chain is None else chain
    a, o, x, inertia = chain_kinematics(chain, q)
    jv, jw, lower = _jacobians(a, o, x, q.dtype)
    m = _mass(chain, q.dtype, jv, jw, inertia)
    c = _bias(chain, dq, a, o, x, inertia, jv, jw, lower)
    passive = jnp.asarray(chain.damping, q.dtype) * dq
    chol = small_linalg.cholesky(m)  # M is symmetric positive definite
    return small_linalg.cho_solve(chol, tau - c - passive)


def chain_forward_dynamics_jacobians(
    q: Float[Array, "7"],
    dq: Float[Array, "7"],
    tau: Float[Array, "7"],
    chain: Chain | None = None,
) -> tuple[Float[Array, "7"], Float[Array, "7 7"], Float[Array, "7 7"], Float[Array, "7 7"]]:
    """ddq and its Jacobians (d ddq/dq, d ddq/d dq, d ddq/d tau) of
    :func:`chain_forward_dynamics`, by differentiating the inverse dynamics at fixed ddq
    (no linear solve inside the AD)::

        ID(q, dq) = M(q) ddq + c(q, dq) + damping dq = tau
        d ddq/dq = -M^-1 dID/dq,   d ddq/d dq = -M^-1 dID/d dq,   d ddq/d tau = M^-1

    dID/dq by forward-mode AD over q (7 tangents), dID/d dq over dq with the kinematics of
    q reused. Batches well under vmap (one Cholesky, no batched solves of tangents).
    """
    chain = nominal_chain() if chain is None else chain
    dt = q.dtype
    damping = jnp.asarray(chain.damping, dt)
    a, o, x, inertia = chain_kinematics(chain, q)
    jv, jw, lower = _jacobians(a, o, x, dt)
    m = _mass(chain, dt, jv, jw, inertia)
    bias = lambda v: _bias(chain, v, a, o, x, inertia, jv, jw, lower)
    m_inv = small_linalg.cho_solve(small_linalg.cholesky(m), jnp.eye(q.shape[0], dtype=dt))
    ddq = m_inv @ (tau - bias(dq) - damping * dq)

    id_q = jax.jacfwd(lambda qq: chain_inverse_dynamics(chain, qq, dq, ddq))(q)
    id_dq = jax.jacfwd(bias)(dq) + jnp.diag(damping)
    return ddq, -m_inv @ id_q, -m_inv @ id_dq, m_inv
