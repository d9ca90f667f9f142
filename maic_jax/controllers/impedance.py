"""Joint impedance control (the paper's appendix "Impedance Controller"), registered as ``ic``.

    tau = K (q_ref - q) - D dq + C(q, dq) dq

C(q, dq) dq from the nominal model (:mod:`maic_jax.dynamics`); gravity comes from the
plant, as on the robot. K and D: the franka_ros defaults.

The reference. The paper's goals are steps of 0.2-0.7 rad; a step fed straight into
K (q_goal - q) asks for hundreds of Nm at once, which the FCI's 1000 Nm/s rate limit turns
into a lasting oscillation that leaves the joint ranges (seen in an independent C MuJoCo
check). Franka's own examples never step the reference: they move it smoothly. We do the
same: ``q_ref`` follows the goal through a critically damped second-order filter with
natural frequency ``ref_omega`` (rad/s), so the reference arrives without overshoot in
about ``5 / ref_omega`` s. ``ref_omega = inf`` is not allowed; a very large value gives
the raw step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from maic_jax import dynamics
from maic_jax.types import Goal, Obs

SENSES: tuple[str, ...] = ()

FRANKA_K = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
FRANKA_D = (50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0)


class Params(NamedTuple):
    K: Array  # (7,) Nm/rad
    D: Array  # (7,) Nm s/rad
    ref_omega: Array  # () rad/s, reference filter bandwidth
    dt: Array  # () s


class State(NamedTuple):
    q_ref: Float[Array, "7"]
    dq_ref: Float[Array, "7"]


def default_params() -> Params:
    return validate_params(
        Params(
            K=jnp.asarray(FRANKA_K),
            D=jnp.asarray(FRANKA_D),
            ref_omega=jnp.asarray(4.0),
            dt=jnp.asarray(0.001),
        )
    )


def validate_params(p: Params) -> Params:
    for name in Params._fields:
        v = np.asarray(getattr(p, name))
        if not np.all(np.isfinite(v)):
            raise ValueError(f"ic: parameter {name} must be finite, got {v}")
    for name in ("K", "D", "ref_omega", "dt"):
        if np.any(np.asarray(getattr(p, name)) <= 0):
            raise ValueError(f"ic: parameter {name} must be > 0, got {getattr(p, name)}")
    return p


def init(params: Params, obs: Obs) -> State:
    del params
    return State(q_ref=obs.q, dq_ref=jnp.zeros_like(obs.q))


def step(params: Params, state: State, obs: Obs, goal: Goal) -> tuple[State, Array]:
    w, dt = params.ref_omega, params.dt
    # critically damped reference filter: ddq_ref = w^2 (q_goal - q_ref) - 2 w dq_ref
    ddq_ref = w**2 * (goal.q - state.q_ref) - 2 * w * state.dq_ref
    dq_ref = state.dq_ref + dt * ddq_ref
    q_ref = state.q_ref + dt * dq_ref
    tau = params.K * (q_ref - obs.q) - params.D * obs.dq + dynamics.coriolis(obs.q, obs.dq)
    return State(q_ref=q_ref, dq_ref=dq_ref), tau


def readout(params: Params, state: State, obs: Obs) -> dict:
    del params, obs
    return {"q_ref": state.q_ref}
