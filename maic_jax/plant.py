"""The plant: a simulated Panda behind an FCI-like torque interface, batched in MJX.

Like the real Franka Control Interface, the plant has no soft joint limit that pushes an
arm back: a joint that leaves its range by ``LIMIT_TOLERANCE`` triggers a reflex stop. The
arm is flagged ``over_limit`` (it has failed) and held at rest just inside its range from
the next tick on, with no torque and no external force; an arm whose simulation became
non-finite (``diverged``) is held the same way. The arm's joint limits are therefore not
constraint rows of MuJoCo's solve (:func:`make_plant` removes them); limits that model a
physical stop of an experiment (the bottle's water travel) stay.

One control tick (1 ms, the model timestep)::

    tau_cmd  --(non-finite -> 0, flagged)--> clip(+-TAU_MAX) --> rate limit (1000 Nm/s)
             --> ctrl of the 7 motors;  + gravity compensation of the *nominal* arm
                 (``gravcomp`` on the arm bodies; a payload gets none)
             + joint friction tau_f(dq) (Gaz et al., optional, unknown to controllers)
             + elastic band and pushes (scenario disturbances)  --> mjx.step

Gaz et al. friction per joint (the torque friction opposes motion with)::

    tau_f(dq) = FI1 / (1 + exp(-FI2 (dq + FI3))) - FI1 / (1 + exp(-FI2 FI3))

Everything is a pure function of ``(model, disturbance, state, ...)``: ``model`` is the
``mjx.Model`` (batched for domain randomisation), ``disturbance`` a per-arm pytree of
scenario parameters (see :mod:`maic_jax.scenarios`), ``state`` a :class:`PlantState`.
The band force uses body poses of the previous tick (1 ms lag, as any sensor-driven force).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jaxtyping import Array, Float
from mujoco import mjx

from maic_jax import kinematics, panda
from maic_jax.types import Obs

#: A joint this far past its range (rad) marks the arm as over its limits (a reflex stop).
LIMIT_TOLERANCE = 0.02
#: rad inside the joint range where :func:`step` holds an arm that was stopped.
STOP_MARGIN = 0.01


class Disturbance(NamedTuple):
    """Per-arm scenario parameters (all present in every scenario; zeros mean "off").

    friction: () scale of the Gaz friction (1 = identified values, 0 = none).
    noise_std: () std (rad) of additive Gaussian noise on each joint-position reading.
    band_k, band_rest, band_max: () elastic band stiffness (N/m), rest length (m) and
        tension bound (N), link1 -> link7.
    push_t0, push_t1: (P,) push start and end times (s).
    push_force: (P, 3) push force (N, world frame) at the link's centre of mass.
    push_body: (P,) int body id that each push acts on.
    """

    friction: Array
    noise_std: Array
    band_k: Array
    band_rest: Array
    band_max: Array
    push_t0: Array
    push_t1: Array
    push_force: Array
    push_body: Array


def no_disturbance(n_pushes: int = 4, dtype=jnp.float32) -> Disturbance:
    """A disturbance that changes nothing (the vanilla plant without friction).

    Args:
        n_pushes: the number of (inactive) pushes, P: one per goal in the scenarios.
        dtype: the float dtype of the fields.

    Returns:
        The :class:`Disturbance`: zeros, pushes on body 1 that never start.
    """
    z = jnp.zeros((), dtype)
    return Disturbance(
        friction=z,
        noise_std=z,
        band_k=z,
        band_rest=z,
        band_max=z,
        push_t0=jnp.zeros((n_pushes,), dtype),
        push_t1=jnp.zeros((n_pushes,), dtype),
        push_force=jnp.zeros((n_pushes, 3), dtype),
        push_body=jnp.ones((n_pushes,), jnp.int32),
    )


@struct.dataclass
class PlantState:
    """Traced state of one arm.

    data: the MJX data. tau: (7,) torque applied last tick (after clip and rate limit).
    tick: int step counter. key: PRNG key for sensor noise.
    n_bad_torque: ticks whose commanded torque was non-finite (replaced by zero).
    over_limit: a joint went past its range (+ LIMIT_TOLERANCE) at some tick.
    diverged: the simulation state became non-finite at some tick.
    """

    data: mjx.Data
    tau: Array
    tick: Array
    key: Array
    n_bad_torque: Array
    over_limit: Array
    diverged: Array


@dataclass(frozen=True)
class Plant:
    """Static description of a plant: the C model, its MJX copy and a few ids."""

    mj_model: mujoco.MjModel
    model: mjx.Model
    band_body_a: int
    band_body_b: int
    band_point_a: tuple[float, float, float]
    band_point_b: tuple[float, float, float]

    @property
    def dt(self) -> float:
        return float(self.mj_model.opt.timestep)

    @property
    def nq(self) -> int:
        return int(self.mj_model.nq)

    @property
    def nv(self) -> int:
        return int(self.mj_model.nv)


#: Band attachment points: on link1 (outside the column, shoulder height) and on the
#: link7 axis; the paper's band links the first link to the last one.
BAND_POINT_LINK1 = (0.0, 0.08, -0.1)
BAND_POINT_LINK7 = (0.0, 0.0, 0.05)


def without_arm_limits(mj_model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``mj_model`` whose seven arm joints are not limited (other joints are).

    Args:
        mj_model: a C model with the arm's ``joint1`` .. ``joint7``.

    Returns:
        The copy (the input is not changed).
    """
    mj_model = copy.copy(mj_model)
    arm = [mj_model.joint(f"joint{i + 1}").id for i in range(panda.N_JOINTS)]
    mj_model.jnt_limited[arm] = 0
    return mj_model


def make_plant(mj_model: mujoco.MjModel | None = None, **removed: object) -> Plant:
    """Wrap a C model (default: the bundled Panda) for MJX stepping.

    The arm's seven joint limits are taken out of the constraint solve (on a copy of
    ``mj_model``, :func:`without_arm_limits`; a payload's own limits stay): an arm inside
    its range moves as it would with them, since a limit row only acts once a joint is past
    its range, and an arm that leaves its range is stopped by :func:`step` instead, as the
    Franka's reflex stops a robot. Without the limit rows a batch also skips MuJoCo's
    Newton solve (the bare step 1.5x faster at 128 arms on the CPU, 1.6x on an H100).

    Args:
        mj_model: the C model; its 7 actuators drive the arm joints.

    Returns:
        The :class:`Plant`.
    """
    if removed:
        raise TypeError(
            f"make_plant() got {sorted(removed)}: the plant has one form, with a reflex stop "
            "at the joint limits and no limit constraint; drop the argument"
        )
    mj_model = panda.mj_model() if mj_model is None else mj_model
    if mj_model.nu != panda.N_JOINTS:
        raise ValueError(f"plant model must have 7 actuators, has {mj_model.nu}")
    mj_model = without_arm_limits(mj_model)
    model = mjx.put_model(mj_model)
    return Plant(
        mj_model=mj_model,
        model=model,
        band_body_a=mj_model.body("link1").id,
        band_body_b=mj_model.body("link7").id,
        band_point_a=BAND_POINT_LINK1,
        band_point_b=BAND_POINT_LINK7,
    )


def init(plant: Plant, model: mjx.Model, q0: Float[Array, "7"], key: Array, dq0=None) -> PlantState:
    """State at rest (or at ``dq0``) in joint configuration ``q0``; extra DOFs at zero.

    Args:
        plant: the static plant.
        model: the MJX model (its timestep's dtype is the state's).
        q0: (7,) joint configuration, rad.
        key: this arm's PRNG key (sensor noise).
        dq0: (7,) joint velocities, rad/s (default: at rest).

    Returns:
        The :class:`PlantState` at tick 0, no flags set.
    """
    dtype = model.opt.timestep.dtype
    qpos = jnp.zeros((plant.nq,), dtype).at[: panda.N_JOINTS].set(q0)
    qvel = jnp.zeros((plant.nv,), dtype)
    if dq0 is not None:
        qvel = qvel.at[: panda.N_JOINTS].set(dq0)
    data = mjx.make_data(model).replace(qpos=qpos, qvel=qvel)
    # body poses for the first tick's band force; mjx.step computes the rest itself
    data = mjx.kinematics(model, data)
    return PlantState(
        data=data,
        tau=jnp.zeros((panda.N_JOINTS,), dtype),
        tick=jnp.zeros((), jnp.int32),
        key=key,
        n_bad_torque=jnp.zeros((), jnp.int32),
        over_limit=jnp.zeros((), bool),
        diverged=jnp.zeros((), bool),
    )


def friction_torque(dq: Float[Array, "7"]) -> Float[Array, "7"]:
    """Gaz et al. friction torque (Nm) at joint velocity dq (zero at rest).

    Args:
        dq: (7,) joint velocities, rad/s.

    Returns:
        (7,) friction torque, Nm.
    """
    fi1, fi2, fi3 = (jnp.asarray(c, dq.dtype) for c in panda.FRICTION_FI)
    return fi1 / (1 + jnp.exp(-fi2 * (dq + fi3))) - fi1 / (1 + jnp.exp(-fi2 * fi3))


def _point_world(data: mjx.Data, body: int, local) -> Array:
    return data.xpos[body] + data.xmat[body] @ jnp.asarray(local, data.xpos.dtype)


def band_force(plant: Plant, dist: Disturbance, data: mjx.Data):
    """Band: tension T = min(k max(L - L0, 0), T_max) along the segment a -> b.

    Args:
        plant: the static plant (the band's bodies and attachment points).
        dist: this arm's disturbance (``band_k``, ``band_rest``, ``band_max``; k = 0: no band).
        data: the MJX data whose body poses place the band.

    Returns:
        ``(xfrc, tension)``: (nbody, 6) wrenches on the two bodies (force N, torque Nm, world
        frame) and the () tension, N.
    """
    pa = _point_world(data, plant.band_body_a, plant.band_point_a)
    pb = _point_world(data, plant.band_body_b, plant.band_point_b)
    delta = pb - pa
    length = jnp.sqrt(jnp.sum(delta**2) + 1e-12)
    tension = jnp.minimum(dist.band_k * jnp.maximum(length - dist.band_rest, 0.0), dist.band_max)
    f_b = -tension * delta / length  # pulls b toward a
    xfrc = jnp.zeros_like(data.xfrc_applied)
    # xfrc_applied acts at the body's centre of mass: add the moment of the offset.
    for body, point, f in ((plant.band_body_b, pb, f_b), (plant.band_body_a, pa, -f_b)):
        torque = jnp.cross(point - data.xipos[body], f)
        xfrc = xfrc.at[body].add(jnp.concatenate([f, torque]))
    return xfrc, tension


def push_force(dist: Disturbance, t: Array, nbody: int, dtype) -> Array:
    """Sum of the pushes active at time t as xfrc (nbody, 6); active iff t0 <= t < t1.

    Args:
        dist: this arm's disturbance (``push_t0``, ``push_t1``, ``push_force``, ``push_body``).
        t: () time, s.
        nbody: the model's number of bodies.
        dtype: the float dtype of the result.

    Returns:
        (nbody, 6) wrenches (force N, zero torque).
    """
    active = (t >= dist.push_t0) & (t < dist.push_t1)
    forces = jnp.where(active[:, None], dist.push_force, 0.0).astype(dtype)
    onehot = jax.nn.one_hot(dist.push_body, nbody, dtype=dtype)  # (P, nbody)
    f_body = onehot.T @ forces  # (nbody, 3)
    return jnp.concatenate([f_body, jnp.zeros_like(f_body)], axis=1)


def step(
    plant: Plant,
    model: mjx.Model,
    dist: Disturbance,
    state: PlantState,
    tau_cmd: Float[Array, "7"],
) -> PlantState:
    """Advance one tick under commanded torque ``tau_cmd`` (7,) Nm (on top of gravity).

    An arm already flagged ``over_limit`` or ``diverged`` is stopped: held at rest, its
    joints just inside their range, with no torque and no external force, as the Franka's
    reflex stops a robot that leaves its joint range. Its flags stay set.

    Args:
        plant: the static plant.
        model: the MJX model to step (``plant.model`` or a randomised copy).
        dist: this arm's scenario disturbance.
        state: this arm's state.
        tau_cmd: (7,) commanded torque, Nm.

    Returns:
        The state one tick (``model.opt.timestep``) later.
    """
    data = state.data
    dtype = data.qpos.dtype
    n = panda.N_JOINTS
    tau_cmd = jnp.asarray(tau_cmd, dtype)
    finite = jnp.all(jnp.isfinite(tau_cmd))
    tau_cmd = jnp.where(finite, tau_cmd, 0.0)
    tau_max = jnp.asarray(panda.TAU_MAX, dtype)
    tau_cmd = jnp.clip(tau_cmd, -tau_max, tau_max)
    max_delta = panda.TAU_RATE_MAX * model.opt.timestep
    tau = state.tau + jnp.clip(tau_cmd - state.tau, -max_delta, max_delta)

    t = state.tick.astype(dtype) * model.opt.timestep
    qfrc = jnp.zeros((plant.nv,), dtype)
    qfrc = qfrc.at[:n].set(-dist.friction * friction_torque(data.qvel[:n]))
    band_xfrc, _ = band_force(plant, dist, data)
    xfrc = band_xfrc + push_force(dist, t, data.xfrc_applied.shape[0], dtype)
    stopped = state.over_limit | state.diverged
    lo = jnp.asarray(panda.Q_MIN, dtype) + STOP_MARGIN
    hi = jnp.asarray(panda.Q_MAX, dtype) - STOP_MARGIN
    held = jnp.zeros_like(data.qpos).at[:n].set(jnp.clip(data.qpos[:n], lo, hi))
    data = data.replace(
        qpos=jnp.where(stopped, held, data.qpos),
        qvel=jnp.where(stopped, 0.0, data.qvel),
    )
    tau = jnp.where(stopped, 0.0, tau)
    qfrc = jnp.where(stopped, 0.0, qfrc)
    xfrc = jnp.where(stopped, 0.0, xfrc)
    data = data.replace(ctrl=tau, qfrc_applied=qfrc, xfrc_applied=xfrc)
    new = mjx.step(model, data)

    ok = jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel))
    # Never carry a non-finite state forward: hold the last finite one and flag it; a
    # stopped arm stays where it was held, and holding it is not diverging.
    # (Only the integrated state; the derived fields are recomputed next tick.)
    advance = ok & ~stopped
    new = new.replace(
        qpos=jnp.where(advance, new.qpos, data.qpos),
        qvel=jnp.where(advance, new.qvel, data.qvel),
    )
    diverged = ~(ok | stopped)
    q = new.qpos[:n]
    tol = LIMIT_TOLERANCE
    over = jnp.any(q < panda.Q_MIN - tol) | jnp.any(q > panda.Q_MAX + tol)
    return PlantState(
        data=new,
        tau=tau,
        tick=state.tick + 1,
        key=state.key,
        n_bad_torque=state.n_bad_torque + (~finite).astype(jnp.int32),
        over_limit=state.over_limit | over,
        diverged=state.diverged | diverged,
    )


def observe(dist: Disturbance, state: PlantState, senses: tuple[str, ...] = (), camera=None) -> Obs:
    """Readings of one arm: q (+ noise), dq, and the optional senses asked for.

    ``"ee"``: flange position from the true joint angles (an external position sensor,
    not corrupted by the joint noise). ``"image"``: ``camera(q_true)`` (a callable that
    renders in the loop, see :mod:`maic_jax.senses.camera`).

    Args:
        dist: this arm's disturbance (``noise_std``, rad).
        state: this arm's state (its tick and key seed the noise).
        senses: the extra readings to make: ``"ee"``, ``"image"``.
        camera: ``q -> (H, W)`` image, for the ``"image"`` sense.

    Returns:
        The :class:`~maic_jax.types.Obs`: q, dq (7,) rad, rad/s; ee (3,) m and image (H, W) when
        asked for, else None.

    Raises:
        ValueError: the image sense without a camera.
    """
    n = panda.N_JOINTS
    q_true = state.data.qpos[:n]
    noise_key = jax.random.fold_in(state.key, state.tick)
    noise = jax.random.normal(noise_key, (n,), q_true.dtype)
    q = q_true + dist.noise_std * noise
    dq = state.data.qvel[:n]
    ee = kinematics.flange_position(q_true) if "ee" in senses else None
    image = None
    if "image" in senses:
        if camera is None:
            raise ValueError("the controller needs images: pass a camera to the rollout")
        image = camera(q_true)
    return Obs(q=q, dq=dq, ee=ee, image=image)


def true_state(state: PlantState) -> tuple[Array, Array]:
    """Noise-free (q, dq) of the arm.

    Args:
        state: this arm's state.

    Returns:
        ``(q, dq)``, each (7,), rad and rad/s.
    """
    n = panda.N_JOINTS
    return state.data.qpos[:n], state.data.qvel[:n]


def gravity_torque(mj_model: mujoco.MjModel, q: np.ndarray) -> np.ndarray:
    """Gravity torque of a C model at q (numpy; for tests and the C MuJoCo baseline).

    Args:
        mj_model: the C model.
        q: joint positions, rad (the first ``len(q)`` DOFs).

    Returns:
        (7,) the bias force of the arm's joints at rest (gravity), Nm.
    """
    d = mujoco.MjData(mj_model)
    d.qpos[: len(q)] = q
    mujoco.mj_forward(mj_model, d)
    return d.qfrc_bias[: panda.N_JOINTS].copy()
