"""Nonlinear model predictive torque control (the paper's appendix "Model Predictive
Controller", maxspahn/panda_ros_mpc), registered as ``mpc``.

Every 0.1 s (``SLOW_EVERY`` = 100 ticks of 1 ms, 10 Hz) :func:`slow_step` solves, from the
measured state x_0 = [q, dq] (14,)::

    min_{tau_0..tau_{N-1}}  sum_{k=0}^{N-1} [ (q_k - q_goal)^T W_goal (q_k - q_goal)
                                              + tau_k^T W_a tau_k ]
                            + (q_N - q_goal)^T W_goal (q_N - q_goal)        (paper: J, eq. in
                                                                             appendix MPC)
    s.t.  x_{k+1} = RK2(x_k, tau_k)        (explicit midpoint rule, step h = 0.1 s)
          -tau_max <= tau_k <= tau_max     (exactly)
          q_min <= q_k <= q_max,  |dq_k| <= dq_max   (exterior quadratic penalty w_bound)

with N = 20, W_goal = 400 I, W_a = diag(1.75, 2, 2.5, 5, 20, 18.75, 62.5). The paper's
sum runs over k = 0..N with tau_N; tau_N = 0 at the optimum, so the two agree. The model is
the nominal arm with gravity off (the robot compensates it), M(q) ddq + c(q, dq) = tau,
from :func:`maic_jax.dynamics.chain_forward_dynamics` (recursive Newton-Euler in JAX,
checked against ``mjx.forward`` in the tests). RK2 (midpoint, "ERK2")::

    a_1 = FD(q, dq, tau);  q_m = q + h/2 dq;  dq_m = dq + h/2 a_1
    a_2 = FD(q_m, dq_m, tau);  q+ = q + h dq_m;  dq+ = dq + h a_2

The solver is a box-constrained Gauss-Newton iLQR (:mod:`maic_jax.mpc_solver`), warm started
from the previous plan shifted by one step (the last input repeated). One iteration per plan
by default (``n_iter``; a real-time-iteration scheme: the shifted warm start carries the
previous plans' work). The problem is nearly linear-quadratic: from a cold start toward
q_d1 one iteration reaches the converged cost to 6e-4 relative, a second to 1e-9; with a
binding torque bound three iterations converge, i.e. within 0.3 s of replanning. The
velocity penalty (w_bound = 1e5) is stiff for Gauss-Newton: when it binds, the plans
approach its optimum over several replannings, violating the bound by up to ~10% meanwhile
(on the paper's goals the velocity and joint bounds never bind: peak ~1.1 rad/s). Between plans
:func:`step` holds the plan's first torque for the whole 0.1 s (zero-order hold, as the
paper's 10 Hz controller). The state penalty is soft: a plan may sit past a state bound by
about W_goal |e| / w_bound (~1e-3 rad at the defaults); torque bounds hold exactly.

Failure (as the original, which sends zero torque when FORCES does not converge): a plan
whose result is non-finite, whose bounds are infeasible (q_min > q_max, dq_max <= 0,
tau_max < 0), whose state or goal is non-finite, or whose iterations found no lower cost
while the backward pass still predicted a decrease (``stall_tol`` relative) holds zero
torque for that 0.1 s, resets the warm start, and counts in ``n_fail``. ``readout`` gives
``solver_fail`` (failed plans so far) and ``plan_cost`` (cost of the plan in force).

Where the steady-state offsets come from in our plant (MPC has no integral action and no
disturbance model, so any torque its model does not predict leaves an offset):

- Payload (``inertial``) and band (``constraint``): a constant unmodelled torque d. At rest
  the model predicts that zero torque keeps the arm still, so the arm settles where the
  plan's first torque equals d: with the LQ feedback gain G of the problem (tau_0 ~ -G e)
  the offset is e ~ G^-1 d, larger on joints with a large W_a (the wrist: W_a up to 62.5).
- Friction (Gaz et al., every scenario): zero at rest, so it leaves no offset by itself; it
  brakes the approach the model plans for, so the arm arrives later (a transient error),
  and near rest its steep slope acts as extra damping.
- The 10 Hz zero-order hold: the torque of a plan is held for 0.1 s while the arm moves,
  so with a disturbance the arm cycles around the offset point; with none it settles
  exactly (the model integrates the same held input).
- Model mismatch in the integrator (RK2 over 0.1 s vs the plant's 1 ms Euler) and joint
  noise (``noisy``: each plan starts from a noisy state, so its first torque is noisy and is
  held 0.1 s) add errors that average out rather than offsets.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Float

from maic_jax import dynamics, mpc_solver, panda
from maic_jax.controllers.validation import PresetFactory, check_fields, check_preset
from maic_jax.types import Controller, Goal, Obs

SENSES: tuple[str, ...] = ()
#: Replanning period in 1 ms control ticks (10 Hz), the rollout's slow-step period.
SLOW_EVERY = 100

W_GOAL = (400.0,) * 7
W_A = (1.75, 2.0, 2.5, 5.0, 20.0, 18.75, 62.5)


@struct.dataclass
class Params:
    """MPC parameters. Arrays (traced: vmap-able for sweeps) and static solver settings.

    w_goal, w_a: (7,) diagonals of W_goal (1/rad^2) and W_a (1/Nm^2).
    q_min, q_max: (7,) rad; dq_max: (7,) rad/s; tau_max: (7,) Nm.
    w_bound: () penalty weight on squared state-bound violations.
    h: () s, the model's time step (= SLOW_EVERY ticks of the plant for the shifted warm
    start to be exact).
    stall_tol: () relative predicted decrease above which "no cost decrease" is a failure.
    horizon, n_iter, n_qp, alphas: static (horizon length, iLQR iterations per plan,
    box-QP passes, line-search step sizes).
    """

    w_goal: Array
    w_a: Array
    q_min: Array
    q_max: Array
    dq_max: Array
    tau_max: Array
    w_bound: Array
    h: Array
    stall_tol: Array
    horizon: int = struct.field(pytree_node=False, default=20)
    n_iter: int = struct.field(pytree_node=False, default=1)
    n_qp: int = struct.field(pytree_node=False, default=2)
    alphas: tuple[float, ...] = struct.field(pytree_node=False, default=(1.0, 0.5, 0.25, 0.1, 0.03))


@struct.dataclass
class State:
    """u_plan: (N, 7) current plan; tau: (7,) torque held until the next plan;
    cost: () its cost; failed: () last plan failed; n_fail, n_plans: () counters."""

    u_plan: Float[Array, "N 7"]
    tau: Float[Array, "7"]
    cost: Float[Array, ""]
    failed: Array
    n_fail: Array
    n_plans: Array


#: One preset, the paper's (appendix table); the solver settings are Params' defaults.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(
        w_goal=W_GOAL,
        w_a=W_A,
        q_min=panda.Q_MIN,
        q_max=panda.Q_MAX,
        dq_max=panda.DQ_MAX,
        tau_max=panda.TAU_MAX,
        w_bound=1e5,
        h=SLOW_EVERY * 0.001,
        stall_tol=1e-4,
    ),
}
DEFAULT_PRESET = "paper"
#: Every field an override may name: the arrays and the static solver settings.
FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Params))
_STATIC = ("horizon", "n_iter", "n_qp", "alphas")


def make_params(preset: str = DEFAULT_PRESET, **overrides: Any) -> Params:
    """Params of a named preset (see :data:`PRESETS`) with fields overridden (arrays or the
    static solver settings); validated.

    Args:
        preset: a name of :data:`PRESETS`.
        **overrides: fields replaced after the preset: arrays, or the static solver settings
            (``horizon``, ``n_iter``, ``n_qp``, ``alphas``).

    Returns:
        The validated Params.

    Raises:
        ValueError: an unknown preset or field, or a value :func:`validate_params` rejects.
    """
    check_preset("mpc", preset, PRESETS, overrides, FIELDS)
    values = {**PRESETS[preset], **overrides}
    return validate_params(
        Params(**{k: v if k in _STATIC else jnp.asarray(v) for k, v in values.items()})
    )


def default_params() -> Params:
    """The paper's MPC (appendix table): N = 20, 0.1 s, W_goal = 400 I, W_a as published.

    Returns:
        The ``"paper"`` Params.
    """
    return make_params(DEFAULT_PRESET)


def validate_params(p: Params) -> Params:
    """Raise ValueError on nonsense weights, bounds or solver settings; return p.

    Args:
        p: the MPC params.

    Returns:
        ``p`` unchanged.

    Raises:
        ValueError: a parameter is out of range or of the wrong shape; the message names the
            controller and the parameter.
    """
    per_joint = ("w_goal", "w_a", "q_min", "q_max", "dq_max", "tau_max")
    check_fields(
        "mpc",
        p,
        positive=("w_a", "dq_max", "h", "stall_tol"),
        nonnegative=("w_goal", "tau_max", "w_bound"),
        # 7 entries per joint; leading axes are allowed (stacked params)
        shapes={name: ((..., panda.N_JOINTS),) for name in per_joint},
    )
    if np.any(np.asarray(p.q_min) > np.asarray(p.q_max)):
        raise ValueError(f"mpc: infeasible joint bounds, q_min {p.q_min} > q_max {p.q_max}")
    if p.horizon < 1 or p.n_iter < 1 or p.n_qp < 0 or not p.alphas:
        raise ValueError("mpc: horizon and n_iter must be >= 1, n_qp >= 0, alphas non-empty")
    if any(not (0 < a <= 1) for a in p.alphas):
        raise ValueError(f"mpc: line-search step sizes must lie in (0, 1], got {p.alphas}")
    return p


def rk2(
    x: Float[Array, "14"], tau: Float[Array, "7"], h: Array, chain: dynamics.Chain | None = None
) -> Float[Array, "14"]:
    """One explicit midpoint (RK2) step of the nominal arm, gravity off (see module doc).

    Args:
        x: (14,) state [q, dq], rad and rad/s.
        tau: (7,) torque held over the step, Nm.
        h: () step, s.
        chain: the arm's kinematic chain (default: the bundled Panda's).

    Returns:
        (14,) the state after ``h``.
    """
    n = panda.N_JOINTS
    q, dq = x[:n], x[n:]
    a1 = dynamics.chain_forward_dynamics(q, dq, tau, chain)
    qm, dqm = q + 0.5 * h * dq, dq + 0.5 * h * a1
    a2 = dynamics.chain_forward_dynamics(qm, dqm, tau, chain)
    return jnp.concatenate([q + h * dqm, dq + h * a2])


def rk2_jacobians(
    x: Float[Array, "14"], tau: Float[Array, "7"], h: Array, chain: dynamics.Chain | None = None
) -> tuple[Float[Array, "14 14"], Float[Array, "14 7"]]:
    """(A, B) = d RK2(x, tau) / d(x, tau) by the chain rule through the two stages, with the
    stage Jacobians J_s = (d a_s/dq, d a_s/d dq, d a_s/d tau) of the forward dynamics::

        d q_m = [I, h/2 I, 0]                 d dq_m = [h/2 J1q, I + h/2 J1dq, h/2 J1u]
        d a_2 = J2q d q_m + J2dq d dq_m + [0, 0, J2u]
        d q+ = [I, 0, 0] + h d dq_m           d dq+ = [0, I, 0] + h d a_2

    Args:
        x: (14,) state [q, dq], rad and rad/s.
        tau: (7,) torque held over the step, Nm.
        h: () step, s.
        chain: the arm's kinematic chain (default: the bundled Panda's).

    Returns:
        ``(A, B)``: (14, 14) d x+/d x and (14, 7) d x+/d tau.
    """
    n = panda.N_JOINTS
    dt = x.dtype
    eye, zero = jnp.eye(n, dtype=dt), jnp.zeros((n, n), dt)
    q, dq = x[:n], x[n:]
    a1, j1q, j1dq, j1u = dynamics.chain_forward_dynamics_jacobians(q, dq, tau, chain)
    qm, dqm = q + 0.5 * h * dq, dq + 0.5 * h * a1
    _, j2q, j2dq, j2u = dynamics.chain_forward_dynamics_jacobians(qm, dqm, tau, chain)
    d_qm = jnp.concatenate([eye, 0.5 * h * eye, zero], axis=1)  # (7, 21)
    d_dqm = jnp.concatenate([0.5 * h * j1q, eye + 0.5 * h * j1dq, 0.5 * h * j1u], axis=1)
    d_a2 = j2q @ d_qm + j2dq @ d_dqm + jnp.concatenate([zero, zero, j2u], axis=1)
    d_q_next = jnp.concatenate([eye, zero, zero], axis=1) + h * d_dqm
    d_dq_next = jnp.concatenate([zero, eye, zero], axis=1) + h * d_a2
    jac = jnp.concatenate([d_q_next, d_dq_next], axis=0)  # (14, 21)
    return jac[:, : 2 * n], jac[:, 2 * n :]


def _state_cost(p: Params, x: Array, q_goal: Array) -> Array:
    """(q - q_goal)^T W_goal (q - q_goal) + w_bound * (squared bound violations)."""
    n = panda.N_JOINTS
    q, dq = x[:n], x[n:]
    e = q - q_goal
    over = (
        jnp.maximum(q - p.q_max, 0.0) ** 2
        + jnp.maximum(p.q_min - q, 0.0) ** 2
        + jnp.maximum(jnp.abs(dq) - p.dq_max, 0.0) ** 2
    )
    return jnp.sum(p.w_goal * e**2) + p.w_bound * jnp.sum(over)


def bounds_ok(p: Params) -> Array:
    """() bool: the bound set is feasible (traced check, for swept parameters).

    Args:
        p: the params (possibly batched).

    Returns:
        A () bool array.
    """
    return jnp.all(p.q_min <= p.q_max) & jnp.all(p.dq_max > 0) & jnp.all(p.tau_max >= 0)


def plan(
    p: Params, x0: Float[Array, "14"], q_goal: Float[Array, "7"], u_init: Float[Array, "N 7"]
) -> mpc_solver.Solution:
    """Solve the MPC problem from x0 toward q_goal, warm started at u_init (N, 7).

    Args:
        p: the params.
        x0: (14,) measured state [q, dq].
        q_goal: (7,) joint goal, rad.
        u_init: (N, 7) warm start, Nm.

    Returns:
        The solver's :class:`~maic_jax.mpc_solver.Solution` (plan ``u`` (N, 7), its cost, and the
        iteration's diagnostics).
    """
    f = lambda x, u: rk2(x, u, p.h)
    stage = lambda x, u: _state_cost(p, x, q_goal) + jnp.sum(p.w_a * u**2)
    final = lambda x: _state_cost(p, x, q_goal)
    return mpc_solver.solve(
        f,
        stage,
        final,
        x0,
        u_init,
        -p.tau_max,
        p.tau_max,
        n_iter=p.n_iter,
        alphas=p.alphas,
        n_qp=p.n_qp,
        linearize=lambda x, u: rk2_jacobians(x, u, p.h),
    )


def init(params: Params, obs: Obs) -> State:
    """An empty plan (zeros), zero torque, no failures: the first slow step plans.

    Args:
        params: the params (``horizon``).
        obs: the first readings (their dtype).

    Returns:
        The State.
    """
    dt = obs.q.dtype
    return State(
        u_plan=jnp.zeros((params.horizon, panda.N_JOINTS), dt),
        tau=jnp.zeros((panda.N_JOINTS,), dt),
        cost=jnp.zeros((), dt),
        failed=jnp.zeros((), bool),
        n_fail=jnp.zeros((), jnp.int32),
        n_plans=jnp.zeros((), jnp.int32),
    )


def slow_step(params: Params, state: State, obs: Obs, goal: Goal) -> State:
    """Replan (10 Hz): shifted warm start, solve, hold the first torque or zero on failure.

    Args:
        params: the params.
        state: the State (the plan in force).
        obs: the readings q, dq of this tick.
        goal: the goal (``goal.q``).

    Returns:
        The State with the new plan, its first torque held, or zeros and a failure counted.
    """
    x0 = jnp.concatenate([obs.q, obs.dq])
    valid = jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(goal.q)) & bounds_ok(params)
    # the solver runs on finite stand-ins either way (no branch under vmap); discarded if invalid
    x0 = jnp.where(jnp.isfinite(x0), x0, 0.0)
    q_goal = jnp.where(jnp.isfinite(goal.q), goal.q, 0.0)
    u_init = jnp.concatenate([state.u_plan[1:], state.u_plan[-1:]], axis=0)
    sol = plan(params, x0, q_goal, u_init)
    finite = jnp.all(jnp.isfinite(sol.u)) & jnp.isfinite(sol.cost)
    stalled = (sol.n_accepted == 0) & (sol.decrease > params.stall_tol * (1 + sol.cost0))
    failed = ~valid | ~finite | stalled
    u_plan = jnp.where(failed, 0.0, sol.u)
    return State(
        u_plan=u_plan,
        tau=u_plan[0],
        cost=jnp.where(finite, sol.cost, 0.0),
        failed=failed,
        n_fail=state.n_fail + failed.astype(jnp.int32),
        n_plans=state.n_plans + 1,
    )


def step(params: Params, state: State, obs: Obs, goal: Goal) -> tuple[State, Array]:
    """1 kHz tick: the zero-order-held torque of the plan in force.

    Args:
        params: the params (unused).
        state: the State.
        obs: the readings (unused).
        goal: the goal (unused).

    Returns:
        ``(state, tau)``: the State unchanged and the held torque (7,) Nm (zero where it is not
        finite).
    """
    del params, obs, goal
    return state, jnp.where(jnp.isfinite(state.tau), state.tau, 0.0)


def readout(params: Params, state: State, obs: Obs) -> dict:
    """The solver's health: failed plans so far and the cost of the plan in force.

    Args:
        params: the params (unused).
        state: the State.
        obs: the readings (unused).

    Returns:
        ``{"solver_fail": () int, "plan_cost": ()}``.
    """
    del params, obs
    return {"solver_fail": state.n_fail, "plan_cost": state.cost}


_TEMPLATE = Controller("mpc", default_params, init, step, readout, SENSES, validate_params)
_TEMPLATE = _TEMPLATE._replace(slow_every=SLOW_EVERY, slow_step=slow_step)
_FACTORY = PresetFactory(_TEMPLATE, PRESETS, FIELDS, make_params, DEFAULT_PRESET)


def controller(preset: str = DEFAULT_PRESET, **overrides: Any) -> Controller:
    """The MPC (``mpc``) at the preset ``"paper"``, fields (arrays or static solver
    settings) overridden (:class:`~maic_jax.controllers.validation.PresetFactory`).

    Args:
        preset: a name of :data:`PRESETS`.
        **overrides: fields (arrays or static solver settings) replaced after the preset.

    Returns:
        The Controller; equal requests return the same object, so compiled runners cached on it are
        reused.
    """
    return _FACTORY(preset, **overrides)
