"""Model-predictive active inference (MPAIF): the AIC's action flow around a plan made by
imagined rollouts of the generative model; registered as ``mpaif`` and ``mpaif-gp``.

Two rates, as MAIC-VAE's camera and the MPC's replanning (``slow_every`` = M = 20 ticks of
1 ms, 50 Hz):

- every M ticks :func:`slow_step` plans a torque offset u = (u_0 .. u_{K-1}) (K, 7),
  piecewise constant over K knots of h = H / K seconds spanning the horizon H (defaults:
  H = 1 s, K = 10), by warm-started damped Gauss-Newton steps (:func:`plan`; for this
  linear-quadratic problem one undamped step is the exact minimiser, the iLQR step) on the
  expected free energy G(u) below;
- every tick :func:`step` runs the AIC's belief and action flows
  (:func:`maic_jax.controllers.aic.flow_step`, unchanged) and adds the plan's current knot::

      tau = clip(tau_aic + u_0, -tau_max, tau_max)          (panda.TAU_MAX)

  u_0 is held for the whole plan period (M dt = 0.02 s, a fifth of a default knot: a
  receding horizon applies the plan's first input), so the tick costs the AIC's step plus
  one add and one clip.

The imagined plant (the controller's own model, not MuJoCo's). The AIC assumes only the sign
of how torque moves the joints (dx/da = I); to predict how far they move, the plan takes a
double integrator in joint space with a nominal constant inertia m (``inertia``, (7,)
kg m^2, rounded from the Panda's mass-matrix diagonal at its goals)::

    m ddq = u          =>   exactly, over one knot of h under a held u_k:
    q_{k+1}  = q_k + h dq_k + h^2 / (2 m) u_k
    dq_{k+1} = dq_k + h / m u_k,                 (q_0, dq_0) = the belief (mu, mu')

Approximations, all of them:

1. The AIC's own torque and every force the model does not know (friction, payload, the
   human) are taken to balance at the plan's start and to stay so over the horizon: the
   offset alone accelerates the imagined joints (no coupling, no gravity: the FCI
   compensates it; no Coriolis terms).
2. The inertia is one constant per joint (the mass matrix's off-diagonal terms and its
   dependence on q are ignored).
3. The plan is a mean prediction: with a linear-Gaussian model the expected free energy's
   ambiguity (the expected entropy of the readings) does not depend on u and is dropped;
   its risk is the precision-weighted squared distance of the predicted states from the
   preferred (goal) state, and the action cost is a Gaussian prior on the offset.
4. The optimiser runs ``n_steps`` Gauss-Newton steps from a warm start (the previous plan
   shifted by one knot, the last knot repeated). For ``mpaif`` G is quadratic and one
   step is exact whatever the warm start; for ``mpaif-gp`` the GP term makes it one
   Gauss-Newton step on a non-quadratic G (the GP's curvature dropped; a real-time
   iteration: the warm start carries the earlier plans' work).
5. The plan starts from the belief, not the readings: the imagined rollout is of the
   generative model, whose state is (mu, mu'), so the AIC's perception filters the sensor
   noise before the plan acts on it. The feedback the plan implies is then a PD law on the
   belief: linear in (mu - q_d, mu'), its
   gains set by H, lambda, m and the precisions (at the defaults about 9-16 Nm/rad and
   8-14 Nm s/rad on joints 1-4, 1-1.5 and ~1.2 on the wrist).

The objective (the expected free energy of the plan; P = 1 / Sigma, the AIC's prior
precisions as weights, lambda = ``w_u``)::

    G(u) = sum_{k=1}^{K} h [ (q_k - q_d)^T P_mu (q_k - q_d) + dq_k^T P_mu' dq_k
                             + P_ee |g_ee(q_k) - ee_d|^2 ]                  (mpaif-gp only)
         + sum_{k=0}^{K-1} h lambda |u_k|^2

a Riemann sum of the integral over [0, H]; ``mpaif-gp`` adds MAIC-GP's learned
end-effector sense g_ee (the GP's posterior mean, :mod:`maic_jax.senses.gp`), weighted by
``use_ee / var_ee``, toward the goal's flange position ``goal.ee``, and runs MAIC-GP's flows
(:mod:`maic_jax.controllers.maic_gp`) in :func:`step`.

H -> 0 (``horizon`` = 0) makes h = 0, so G = 0 and every gradient is exactly zero: the
step is then never accepted (a zero Hessian: no finite step lowers G = 0), the plan stays
at its start (zeros from :func:`init`) and
:func:`step` is the AIC's step bit for bit. So are ``n_steps`` = 0 and ``n_knots`` = 0.

Bad readings. A plan whose readings, goal or result are not finite keeps the last plan (not
shifted) and counts in ``n_held``; the tick's AIC flow holds its belief and torque as the
AIC does, and the returned torque is always finite and within ``panda.TAU_MAX``.

Presets: ``"pezzato"`` (default, the AIC's published values with the plan's defaults) and
``"gp"`` (MAIC-GP's ``"maic-code"`` values and the default GP, registered as ``mpaif-gp``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, ArrayLike, Float, Int

from maic_jax import panda, small_linalg
from maic_jax.controllers import aic, maic_gp
from maic_jax.controllers.aic import all_finite
from maic_jax.controllers.validation import JOINT_SHAPES, PresetFactory, check_fields, check_preset
from maic_jax.senses import gp as gp_lib
from maic_jax.types import Controller, Goal, Obs

SENSES: tuple[str, ...] = ()
#: Replanning period in 1 ms control ticks (50 Hz): one knot of the default plan.
SLOW_EVERY = 20
#: Nominal joint inertia of the imagined double integrator, kg m^2 (a constant per joint,
#: rounded from the diagonal of the Panda's mass matrix at its four goals).
INERTIA = (0.8, 1.4, 0.9, 0.9, 0.12, 0.12, 0.1)

_AIC_FIELDS = aic.Params._fields
_STATIC = ("n_knots", "n_steps")


@struct.dataclass
class Params:
    """MPAIF parameters: the AIC's (variances, rates, ``dt``), then the plan's.

    horizon: H (s), >= 0. inertia: m (kg m^2), scalar or (7,). w_u: lambda (1/Nm^2), the
    action cost. damping: delta >= 0, the Gauss-Newton step's Levenberg damping (units of
    G / Nm^2). n_knots: K (static). n_steps: Gauss-Newton steps per plan (static).
    """

    var_q: ArrayLike
    var_dq: ArrayLike
    var_mu: ArrayLike
    var_dmu: ArrayLike
    k_mu: ArrayLike
    k_a: ArrayLike
    dt: ArrayLike
    horizon: ArrayLike
    inertia: ArrayLike
    w_u: ArrayLike
    damping: ArrayLike
    n_knots: int = struct.field(pytree_node=False, default=10)
    n_steps: int = struct.field(pytree_node=False, default=1)


@struct.dataclass
class GPParams:
    """``mpaif-gp`` parameters: :class:`Params`' fields plus MAIC-GP's sense (``gp``,
    ``var_ee`` m^2, ``k_ee``, ``use_ee`` in [0, 1]; see :mod:`maic_jax.controllers.maic_gp`).
    """

    var_q: ArrayLike
    var_dq: ArrayLike
    var_mu: ArrayLike
    var_dmu: ArrayLike
    k_mu: ArrayLike
    k_a: ArrayLike
    dt: ArrayLike
    horizon: ArrayLike
    inertia: ArrayLike
    w_u: ArrayLike
    damping: ArrayLike
    gp: gp_lib.GP
    var_ee: ArrayLike
    k_ee: ArrayLike
    use_ee: ArrayLike
    n_knots: int = struct.field(pytree_node=False, default=10)
    n_steps: int = struct.field(pytree_node=False, default=1)


class State(NamedTuple):
    """mu: (3, 7) belief; tau: (7,) the AIC flow's torque (Nm, before the offset); n_bad: ()
    ticks held on a bad reading; u: (K, 7) the plan (Nm); cost: () G of the plan in force;
    n_plans: () plans made; n_held: () plans held on bad readings or results."""

    mu: Float[Array, "3 7"]
    tau: Float[Array, "7"]
    n_bad: Int[Array, ""]
    u: Float[Array, "K 7"]
    cost: Float[Array, ""]
    n_plans: Int[Array, ""]
    n_held: Int[Array, ""]


_PLAN = dict(horizon=1.0, inertia=INERTIA, w_u=2e-5, damping=0.0)
PRESETS: dict[str, dict[str, Any]] = {
    "pezzato": {**aic.PRESETS["pezzato"], **_PLAN},
    "gp": {**maic_gp.PRESETS["maic-code"], **_PLAN},
}
DEFAULT_PRESET = "pezzato"
#: Every field an override may name (``gp``, ``var_ee``, ``k_ee``, ``use_ee``: preset "gp").
FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(GPParams))
_GP_ONLY = ("gp", "var_ee", "k_ee", "use_ee")


def validate_params(p: Params | GPParams) -> Params | GPParams:
    """Reject non-finite or out-of-range parameters, bad static settings and a malformed GP.

    Args:
        p: the MPAIF params (:class:`Params` or :class:`GPParams`).

    Returns:
        ``p`` unchanged.

    Raises:
        ValueError: a parameter is out of range or of the wrong shape; the message names the
            controller and the parameter.
    """
    names = tuple(f.name for f in dataclasses.fields(p))
    arrays = tuple(f for f in names if f not in _STATIC and f != "gp")
    check_fields(
        "mpaif",
        p,
        fields=arrays,
        positive=(*_AIC_FIELDS, "inertia", "w_u", "var_ee", "k_ee"),
        nonnegative=("horizon", "damping"),
        within={"use_ee": (0.0, 1.0)},
        shapes={f: ((), (3,)) if f == "var_ee" else JOINT_SHAPES for f in arrays},
    )
    if np.ndim(p.horizon) != 0:
        raise ValueError(f"mpaif: parameter horizon must be a scalar, got {p.horizon}")
    if not (isinstance(p.n_knots, int) and isinstance(p.n_steps, int)):
        raise ValueError("mpaif: n_knots and n_steps must be Python ints (static settings)")
    if p.n_knots < 0 or p.n_steps < 0:
        raise ValueError(f"mpaif: n_knots and n_steps must be >= 0, got {p.n_knots}, {p.n_steps}")
    if isinstance(p, GPParams):
        maic_gp.validate_params(
            maic_gp.Params(**{f: getattr(p, f) for f in maic_gp.Params._fields})
        )
    return p


def make_params(preset: str = DEFAULT_PRESET, **overrides: Any) -> Params | GPParams:
    """Params of a named preset with fields overridden; validated. The preset ``"gp"``
    gives :class:`GPParams` with ``gp`` defaulting to :func:`maic_jax.senses.gp.load_default`.

    Args:
        preset: a name of :data:`PRESETS`.
        **overrides: fields replaced after the preset (arrays, ``gp``, or the static
            ``n_knots`` and ``n_steps``).

    Returns:
        The validated params.

    Raises:
        ValueError: an unknown preset or field, or a value :func:`validate_params` rejects.
    """
    is_gp = preset == "gp"
    allowed = FIELDS if is_gp else tuple(f for f in FIELDS if f not in _GP_ONLY)
    check_preset("mpaif", preset, PRESETS, overrides, allowed)
    values = {**PRESETS[preset], **overrides}
    out = {k: v if k in _STATIC else jnp.asarray(v) for k, v in values.items() if k != "gp"}
    if is_gp:
        gp = values.get("gp")
        return validate_params(GPParams(gp=gp_lib.load_default() if gp is None else gp, **out))
    return validate_params(Params(**out))


def default_params() -> Params:
    """The AIC's ``"pezzato"`` values with the plan's defaults (H = 1 s, K = 10, 1 step).

    Returns:
        The ``"pezzato"`` Params.
    """
    return make_params(DEFAULT_PRESET)


def gp_params() -> GPParams:
    """MAIC-GP's ``"maic-code"`` values and the default GP with the plan's defaults.

    Returns:
        The ``"gp"`` GPParams.
    """
    return make_params("gp")


def _aic_params(params: Params | GPParams) -> aic.Params | maic_gp.Params:
    if isinstance(params, GPParams):
        return maic_gp.Params(**{f: getattr(params, f) for f in maic_gp.Params._fields})
    return aic.Params(**{f: getattr(params, f) for f in _AIC_FIELDS})


def model(params: Params | GPParams) -> tuple[tuple, tuple]:
    """The generative model of the tick's flows: the AIC's (``mpaif``) or MAIC-GP's
    (``mpaif-gp``) free-energy terms.

    Args:
        params: the params.

    Returns:
        ``(modalities, priors)`` of :func:`maic_jax.controllers.aic.model` or
        :func:`maic_jax.controllers.maic_gp.model`.
    """
    inner = _aic_params(params)
    return maic_gp.model(inner) if isinstance(params, GPParams) else aic.model(inner)


def free_energy_model(params: Params | GPParams, state: State) -> tuple[tuple, tuple]:
    """:func:`model` in the protocol of ``Controller.free_energy_model``.

    Args:
        params: the params.
        state: the State (unused: the terms do not depend on it).

    Returns:
        ``(modalities, priors)``, the terms of :func:`model`.
    """
    del state
    return model(params)


def imagine(
    params: Params | GPParams, q0: Float[Array, "7"], dq0: Float[Array, "7"], u: Float[Array, "K 7"]
) -> tuple[Float[Array, "K 7"], Float[Array, "K 7"]]:
    """The imagined joints under the plan: the exact double integrator over each knot::

        q_{k+1} = q_k + h dq_k + h^2 / (2 m) u_k,   dq_{k+1} = dq_k + h / m u_k,   h = H / K

    Args:
        params: the params (``horizon``, ``inertia``).
        q0: (7,) joints at the plan's start, rad.
        dq0: (7,) velocities, rad/s.
        u: (K, 7) the plan's torque offsets, Nm.

    Returns:
        ``(q, dq)``: (K, 7) each, the imagined state at the end of knots 1..K.
    """
    h = params.horizon / max(u.shape[0], 1)
    inv_m = 1.0 / jnp.asarray(params.inertia, q0.dtype)

    def knot(x, uk):
        q, dq = x
        q = q + h * dq + 0.5 * h * h * inv_m * uk
        dq = dq + h * inv_m * uk
        return (q, dq), (q, dq)

    return jax.lax.scan(knot, (q0, dq0), u)[1]


def objective(
    params: Params | GPParams,
    q0: Float[Array, "7"],
    dq0: Float[Array, "7"],
    goal: Goal,
    u: Float[Array, "K 7"],
) -> Float[Array, ""]:
    """The plan's expected free energy G(u) (module docstring)::

        G = sum_k h [ (q_k - q_d)^T P_mu (q_k - q_d) + dq_k^T P_mu' dq_k
                      (+ use_ee / var_ee |g_ee(q_k) - ee_d|^2) ] + sum_k h lambda |u_k|^2

    Args:
        params: the params.
        q0: (7,) joints at the plan's start, rad.
        dq0: (7,) velocities, rad/s.
        goal: the goal (``goal.q``; ``goal.ee`` for ``mpaif-gp``).
        u: (K, 7) the plan, Nm.

    Returns:
        () G.
    """
    h = params.horizon / max(u.shape[0], 1)
    q, dq = imagine(params, q0, dq0, u)
    e = q - goal.q
    risk = jnp.sum(e * e / params.var_mu) + jnp.sum(dq * dq / params.var_dmu)
    if isinstance(params, GPParams):
        ee = jax.vmap(lambda qk: gp_lib.predict(params.gp, qk))(q)
        risk = risk + params.use_ee * jnp.sum((ee - goal.ee) ** 2 / params.var_ee)
    return h * (risk + jnp.sum(params.w_u * u * u))


def _residuals(
    params: Params | GPParams,
    q0: Float[Array, "7"],
    dq0: Float[Array, "7"],
    goal: Goal,
    v: Float[Array, " n"],
) -> tuple[Float[Array, " R"], Float[Array, "R n"]]:
    """G as a sum of squares, G(u) = |r(u)|^2, and the Jacobian J = dr/du (u flattened, n =
    7K)::

        r = sqrt(h) [ P_mu^1/2 (q_k - q_d);  P_mu'^1/2 dq_k;  (use_ee / var_ee)^1/2
                      (g_ee(q_k) - ee_d);  lambda^1/2 u_k ]_k

    The imagined (q_k, dq_k) are linear in u (:func:`imagine`), so their Jacobians B_q,
    B_dq are exact and cheap; the end-effector rows go through the chain rule,
    dg_ee(q_k)/du = (dg_ee/dq)(q_k) B_q,k, so the GP is differentiated at the K imagined
    joints along their 7 directions (7 forward-mode passes over K points) instead of
    along the 7K plan directions.
    """
    shape = (v.size // panda.N_JOINTS, panda.N_JOINTS)
    h = params.horizon / max(shape[0], 1)
    lin = lambda w: imagine(params, q0, dq0, w.reshape(shape))  # noqa: E731
    q, dq = lin(v)
    bq, bdq = jax.jacfwd(lin)(v)  # (K, 7, n) each; exact: the map is linear
    sq = lambda w: jnp.sqrt(h * jnp.broadcast_to(w, (panda.N_JOINTS,)))  # noqa: E731
    w_q, w_dq, w_u = sq(1.0 / params.var_mu), sq(1.0 / params.var_dmu), sq(params.w_u)
    rows = [w_q * (q - goal.q), w_dq * dq, w_u * v.reshape(shape)]
    jacs = [w_q[:, None] * bq, w_dq[:, None] * bdq]
    eye = jnp.eye(v.size, dtype=v.dtype).reshape(shape + (v.size,))
    jacs.append(w_u[:, None] * eye)
    if isinstance(params, GPParams):
        predict = lambda qk: gp_lib.predict(params.gp, qk)  # noqa: E731
        ee = jax.vmap(predict)(q)  # (K, 3)
        dg = jax.vmap(jax.jacfwd(predict))(q)  # (K, 3, 7)
        w_ee = jnp.sqrt(h * params.use_ee / jnp.broadcast_to(params.var_ee, (3,)))
        rows.append(w_ee * (ee - goal.ee))
        jacs.append(w_ee[:, None] * jnp.einsum("kij,kjn->kin", dg, bq))
    r = jnp.concatenate([x.reshape(-1) for x in rows])
    jac = jnp.concatenate([x.reshape(-1, v.size) for x in jacs])
    return r, jac


def plan(
    params: Params | GPParams,
    q0: Float[Array, "7"],
    dq0: Float[Array, "7"],
    goal: Goal,
    u_init: Float[Array, "K 7"],
) -> tuple[Float[Array, "K 7"], Float[Array, " S"]]:
    """``n_steps`` damped Gauss-Newton steps on :func:`objective` from ``u_init``, each kept
    only where it lowers G (r, J of :func:`_residuals`, G = |r|^2)::

        u <- u - (2 J^T J + delta I)^-1 2 J^T r,                    delta = damping

    For ``mpaif`` the imagined dynamics are linear, r is affine in u and 2 J^T J is G's
    exact Hessian, so one step with delta = 0 is the exact minimiser (the iLQR step of this
    linear-quadratic problem); delta > 0 shortens it. For ``mpaif-gp`` the GP rows make r
    non-linear; Gauss-Newton drops G's second-derivative term r . d^2 r (it keeps the step
    matrix positive definite, and needs only first derivatives of the GP, which is what
    makes the plan cheap: :func:`_residuals`). The factor is
    :func:`maic_jax.small_linalg.cholesky` (plain jnp, safe under ``vmap`` on the CPU).

    Args:
        params: the params (``damping``, ``n_steps``).
        q0: (7,) joints at the plan's start, rad.
        dq0: (7,) velocities, rad/s.
        goal: the goal.
        u_init: (K, 7) warm start, Nm.

    Returns:
        ``(u, costs)``: the plan (K, 7) and G before each step and after the last,
        (n_steps + 1,); non-increasing.
    """
    shape = u_init.shape
    cost = lambda v: objective(params, q0, dq0, goal, v.reshape(shape))  # noqa: E731

    def one(carry, _):
        v, c = carry
        r, jac = _residuals(params, q0, dq0, goal, v)
        hess = 2.0 * jac.T @ jac + params.damping * jnp.eye(v.size, dtype=v.dtype)
        cand = v - small_linalg.cho_solve(small_linalg.cholesky(hess), 2.0 * jac.T @ r)
        c_new = cost(cand)
        better = jnp.isfinite(c_new) & (c_new < c)
        return (jnp.where(better, cand, v), jnp.where(better, c_new, c)), c

    v0 = u_init.reshape(-1)
    (v, c), costs = jax.lax.scan(one, (v0, cost(v0)), None, length=params.n_steps)
    return v.reshape(shape), jnp.concatenate([costs, c[None]])


def init(params: Params | GPParams, obs: Obs) -> State:
    """The AIC's initial belief (mu = q, mu' = dq, mu'' = 0), zero torque and a zero plan.

    Args:
        params: the params (``n_knots``).
        obs: the first readings of one arm.

    Returns:
        The State.
    """
    s = aic.init(_aic_params(params), obs)
    dt = obs.q.dtype
    zero = jnp.zeros((), jnp.int32)
    return State(
        mu=s.mu,
        tau=s.tau,
        n_bad=s.n_bad,
        u=jnp.zeros((params.n_knots, panda.N_JOINTS), dt),
        cost=jnp.zeros((), dt),
        n_plans=zero,
        n_held=zero,
    )


def slow_step(params: Params | GPParams, state: State, obs: Obs, goal: Goal) -> State:
    """Replan (every ``SLOW_EVERY`` ticks): shifted warm start, :func:`plan` from the
    belief (mu, mu'); a plan on bad readings, goal or result keeps the last plan.

    Args:
        params: the params.
        state: the State (the plan in force).
        obs: this tick's readings (q, dq; ee for ``mpaif-gp``, which only the check reads).
        goal: the goal.

    Returns:
        The State with the new plan and its cost, or the last plan and ``n_held`` + 1.
    """
    if params.n_knots == 0:
        return state._replace(n_plans=state.n_plans + 1)
    is_gp = isinstance(params, GPParams)
    goals = (goal.q, goal.ee) if is_gp else (goal.q,)
    good = all_finite(obs.q, obs.dq, *goals)
    # the imagined rollout starts from the belief (module doc, 5); on bad readings the plan
    # still runs (no branch under vmap) and is discarded
    q0, dq0 = state.mu[0], state.mu[1]
    g = Goal(
        q=jnp.where(good, goal.q, q0),
        ee=jnp.where(good, goal.ee, jnp.zeros_like(goal.ee)) if is_gp else None,
    )
    u_init = jnp.concatenate([state.u[1:], state.u[-1:]], axis=0)
    u, costs = plan(params, q0, dq0, g, u_init)
    ok = good & all_finite(u, costs[-1:])
    return State(
        mu=state.mu,
        tau=state.tau,
        n_bad=state.n_bad,
        u=jnp.where(ok, u, state.u).astype(state.u.dtype),
        cost=jnp.where(ok, costs[-1], state.cost).astype(state.cost.dtype),
        n_plans=state.n_plans + 1,
        n_held=state.n_held + (~ok).astype(jnp.int32),
    )


def step(params: Params | GPParams, state: State, obs: Obs, goal: Goal) -> tuple[State, Array]:
    """One tick: the AIC's (or MAIC-GP's) belief and action flows, then the plan's current
    knot added: tau = clip(tau_aic + u_0, -tau_max, tau_max).

    Args:
        params: the params.
        state: the State of the previous tick.
        obs: this tick's readings (``obs.ee`` for ``mpaif-gp``).
        goal: this tick's goal.

    Returns:
        ``(state, tau)``: the new State and the torque (7,) Nm (finite, within
        ``panda.TAU_MAX``).

    Raises:
        ValueError: ``mpaif-gp`` without the end-effector reading.
    """
    inner = _aic_params(params)
    s = aic.State(mu=state.mu, tau=state.tau, n_bad=state.n_bad)
    if isinstance(params, GPParams):
        if obs.ee is None:
            raise ValueError("mpaif-gp needs the end-effector reading: observe with senses ('ee',)")
        s, tau_aic = maic_gp.step(inner, s, obs, goal)
    else:
        s, tau_aic = aic.step(inner, s, obs, goal)
    state = state._replace(mu=s.mu, tau=s.tau, n_bad=s.n_bad)
    if params.n_knots == 0:
        return state, tau_aic
    tau_max = jnp.asarray(panda.TAU_MAX, tau_aic.dtype)
    tau = jnp.clip(tau_aic + state.u[0], -tau_max, tau_max)
    return state, jnp.where(jnp.isfinite(tau), tau, tau_aic).astype(tau_aic.dtype)


def readout(params: Params | GPParams, state: State, obs: Obs) -> dict[str, Array]:
    """The joint belief, and the plan in force.

    Args:
        params: the params.
        state: the State.
        obs: the readings (unused).

    Returns:
        ``{"mu_q": (7,) rad, "plan_cost": () G, "plan_held": () int}`` (and ``"ee"`` (3,) m,
        g_ee(mu), for ``mpaif-gp``).
    """
    del obs
    out = {"mu_q": state.mu[0], "plan_cost": state.cost, "plan_held": state.n_held}
    if isinstance(params, GPParams):
        out["ee"] = gp_lib.predict(params.gp, state.mu[0])
    return out


_TEMPLATE = Controller("mpaif", default_params, init, step, readout, SENSES, validate_params)
_TEMPLATE = _TEMPLATE._replace(
    slow_every=SLOW_EVERY, slow_step=slow_step, free_energy_model=free_energy_model
)
_FACTORY = PresetFactory(_TEMPLATE, PRESETS, FIELDS, make_params, DEFAULT_PRESET)
_FACTORY.add_variant("gp", gp_params, name="mpaif-gp", senses=("ee",))


def controller(preset: str = DEFAULT_PRESET, **overrides: Any) -> Controller:
    """MPAIF (``mpaif``; ``mpaif-gp`` for the preset ``"gp"``), fields overridden
    (:class:`~maic_jax.controllers.validation.PresetFactory`).

    Args:
        preset: a name of :data:`PRESETS`.
        **overrides: Params fields replaced after the preset (arrays, ``gp``, or the static
            ``n_knots`` and ``n_steps``).

    Returns:
        The Controller; equal requests return the same object, so compiled runners cached on it are
        reused.
    """
    return _FACTORY(preset, **overrides)
