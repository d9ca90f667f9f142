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

One preset, ``"franka"`` (:data:`PRESETS`): the franka_ros gains, ref_omega 4 rad/s, dt 1 ms;
:func:`controller` builds the Controller with fields overridden.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from maic_jax import dynamics
from maic_jax.controllers.validation import PresetFactory, check_fields, from_preset
from maic_jax.types import Controller, Goal, Obs

SENSES: tuple[str, ...] = ()

FRANKA_K = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
FRANKA_D = (50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0)


class Params(NamedTuple):
    """IC parameters.

    Attributes:
        K: (7,) stiffness, Nm/rad.
        D: (7,) damping, Nm s/rad.
        ref_omega: () natural frequency of the reference filter, rad/s.
        dt: () Euler step of the filter, s.
    """

    K: Array  # (7,) Nm/rad
    D: Array  # (7,) Nm s/rad
    ref_omega: Array  # () rad/s, reference filter bandwidth
    dt: Array  # () s


class State(NamedTuple):
    """The smoothed reference: q_ref (7,) rad and dq_ref (7,) rad/s."""

    q_ref: Float[Array, "7"]
    dq_ref: Float[Array, "7"]


PRESETS: dict[str, dict] = {
    "franka": dict(K=FRANKA_K, D=FRANKA_D, ref_omega=4.0, dt=0.001),
}
DEFAULT_PRESET = "franka"


def make_params(preset: str = DEFAULT_PRESET, **overrides: ArrayLike) -> Params:
    """Params of a named preset (see :data:`PRESETS`) with fields overridden; validated.

    Args:
        preset: a name of :data:`PRESETS`.
        **overrides: fields replaced after the preset (scalars or per-joint (7,) values).

    Returns:
        The validated Params.

    Raises:
        ValueError: an unknown preset or field, or a value :func:`validate_params` rejects.
    """
    return validate_params(from_preset("ic", Params, PRESETS, preset, overrides))


def default_params() -> Params:
    """The franka_ros joint impedance gains (``"franka"``).

    Returns:
        The ``"franka"`` Params.
    """
    return make_params(DEFAULT_PRESET)


def validate_params(p: Params) -> Params:
    """Reject non-finite parameters and gains, bandwidth or step <= 0.

    Args:
        p: the IC params.

    Returns:
        ``p`` unchanged.

    Raises:
        ValueError: a parameter is out of range or of the wrong shape; the message names the
            controller and the parameter.
    """
    check_fields("ic", p, positive=Params._fields)
    return p


def init(params: Params, obs: Obs) -> State:
    """The reference starts at the measured joints, at rest: q_ref = q, dq_ref = 0.

    Args:
        params: the params (unused).
        obs: the first readings of one arm: q (7,) rad.

    Returns:
        The State (q_ref, dq_ref).
    """
    del params
    return State(q_ref=obs.q, dq_ref=jnp.zeros_like(obs.q))


def step(params: Params, state: State, obs: Obs, goal: Goal) -> tuple[State, Array]:
    """One tick: the reference filter, then tau = K (q_ref - q) - D dq + C(q, dq) dq.

    Args:
        params: the params.
        state: the reference (q_ref, dq_ref) of the previous tick.
        obs: this tick's readings of one arm (q, dq).
        goal: this tick's goal (``goal.q`` (7,) rad).

    Returns:
        ``(state, tau)``: the moved reference and the torque tau (7,) Nm, before the FCI (gravity
        comes from the plant).
    """
    w, dt = params.ref_omega, params.dt
    # critically damped reference filter: ddq_ref = w^2 (q_goal - q_ref) - 2 w dq_ref
    ddq_ref = w**2 * (goal.q - state.q_ref) - 2 * w * state.dq_ref
    dq_ref = state.dq_ref + dt * ddq_ref
    q_ref = state.q_ref + dt * dq_ref
    tau = params.K * (q_ref - obs.q) - params.D * obs.dq + dynamics.coriolis(obs.q, obs.dq)
    return State(q_ref=q_ref, dq_ref=dq_ref), tau


def readout(params: Params, state: State, obs: Obs) -> dict:
    """The reference position (the IC has no belief).

    Args:
        params: the params (unused).
        state: the State.
        obs: the readings (unused).

    Returns:
        ``{"q_ref": (7,)}`` rad.
    """
    del params, obs
    return {"q_ref": state.q_ref}


_TEMPLATE = Controller("ic", default_params, init, step, readout, SENSES, validate_params)
_FACTORY = PresetFactory(_TEMPLATE, PRESETS, Params._fields, make_params, DEFAULT_PRESET)


def controller(preset: str = DEFAULT_PRESET, **overrides: ArrayLike) -> Controller:
    """Joint impedance control (``ic``) at a preset of :data:`PRESETS` (``"franka"``), fields
    overridden (:class:`~maic_jax.controllers.validation.PresetFactory`).

    Args:
        preset: a name of :data:`PRESETS`.
        **overrides: Params fields replaced after the preset.

    Returns:
        The Controller; equal requests return the same object, so compiled runners cached on it are
        reused.
    """
    return _FACTORY(preset, **overrides)
