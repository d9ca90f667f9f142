"""MAIC-VAE (paper section "MAIC-VAE"), registered as ``maic-vae`` and ``maic-vae-ablated``.

Belief: the MVAE's shared latent ``z`` (L,) with ``mu = g_q(z)`` (the joint decoder), plus the
proprioceptive higher orders ``mu'``, ``mu''`` (7,) each (the paper: "we track both the
multimodal shared latent space z and the higher orders of the proprioceptive state").
One free energy (:mod:`maic_jax.free_energy`), readings x = {q, dq, image}::

    F = 1/2 P_q |q - g_q(z)|^2 + 1/2 P_dq |dq - mu'|^2                       joints
      + 1/2 sum_p Pi_p (x_v - g_v(z))_p^2                                    image
      + 1/2 P_mu |mu' + g_q(z) - q_d|^2 + 1/2 P_mu' |mu'' + mu'|^2          goal prior, f = q_d - mu
      + 1/2 sum_p Pi_d,p (x_vd - g_v(z))_p^2                                 goal image
    Pi = (1 + mask) / var_v,  Pi_d = (1 + mask) / var_vd,  mask = the MVAE's precision mask

Belief flow = ``free_energy.belief_flow`` (autodiff through both decoders), rates per term
(k_q joints, k_v image and goal image, k_mu goal prior and dq), which is the paper's
MAIC-VAE latent update for z and MAIC-GP's mu', mu'' laws for the higher orders::

    z'   = - gamma [k_q J_q^T P_q (g_q - q) + k_v J_v^T Pi (g_v - x_v) + k_mu J_q^T P_mu eps_mu
                    + k_v J_v^T Pi_d (g_v - x_vd)]
    mu'' = D-shift:  d mu'/dt = mu'' - k_mu [P_dq (mu' - dq) + P_mu eps_mu + P_mu' eps_mu']
                     d mu''/dt = - k_mu P_mu' eps_mu'
    eps_mu = mu' + g_q(z) - q_d,  eps_mu' = mu'' + mu'    (J_q = dg_q/dz, J_v = dg_v/dz)

``gamma`` (``latent_gain``): the latent's units are whatever training made them, so the
paper's rates (tuned for its network) have no meaning in z. We express the z flow in joint
units: gamma = 7 / trace(J_q J_q^T), averaged over latents of the paper's goals, so that a
rate k moves mu = g_q(z) about as fast as in MAIC-GP's belief law. There is no D z term:
the paper has no z', z'' ("we do not have access to the high-order generalized coordinates
of the latent space").

Action, the paper's MAIC-VAE action law (joints errors only, dx/da = I as the paper)::

    tau <- tau - dt k_a (P_q (q - g_q(z)) + P_dq (dq - mu'))     (free_energy.action_flow)

Multi-rate (camera rate). The image terms need the 128x128 decoder and its VJP; they run in
:func:`slow_step`, every ``SLOW_EVERY`` ticks (the camera rate: SLOW_EVERY = 20 ticks =
50 Hz by default; 10/20/40 = 100/50/25 Hz), which stores the visual drive
``-gamma k_v grad_z F_image`` (at the frame's z). The 1 kHz :func:`step` adds the held
drive to its own joint-space flow: the proprioceptive loop never waits for vision.

Presets (:data:`PRESETS`, :func:`controller`): ``"paper"`` (default, :func:`make_params`'s
values) and ``"ablated"`` (``ablated_params``, registered as ``maic-vae-ablated``):
``use_image = 0`` removes the image and goal-image terms, and the Controller has no
camera sense and no slow step (without a frame it would change nothing); everything
else is equal.

No ``free_energy_model``: the belief is a latent plus joint-space higher orders, not one
``state.mu`` array, and the image terms are evaluated at the camera rate only.

Bad readings: a tick whose reading or update is not finite holds the last good belief and
torque and counts it in ``State.n_bad``; the torque is always finite and within TAU_MAX.

One module for one controller: its latent belief, the image and joint terms built on the
trained MVAE, the camera-rate update and the presets all read the same :class:`Params`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from maic_jax import free_energy as fe
from maic_jax import panda
from maic_jax.controllers.validation import PresetFactory, check_fields, check_preset
from maic_jax.senses import mvae
from maic_jax.types import Controller, Goal, Obs

SENSES: tuple[str, ...] = ("image",)
#: Camera rate: ticks between camera frames / visual updates (20 ticks = 50 Hz at 1 kHz).
#: Must divide 10 or be a multiple of 10 (the rollout's log period).
SLOW_EVERY: int = 20
#: Curvature of the image term relative to the joints term (see :func:`image_variance`).
IMAGE_RATIO = 0.5
#: The paper's joint-sense variance and the rates of the joints and image terms: the
#: defaults of :func:`make_params` and the values :func:`image_variance` calibrates var_v at.
PAPER_VAR_Q, PAPER_K_Q, PAPER_K_V = 3.0, 18.67, 0.2
#: Gauss-Newton steps fitting z to the first joint reading in :func:`init`.
INIT_ITERS = 20
#: Where :func:`default_params` looks for the trained MVAE (env ``MAIC_JAX_MVAE`` wins).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "mvae"


class Params(NamedTuple):
    """MAIC-VAE parameters (variances, not precisions; scalars or (7,) per joint).

    model: the trained MVAE (decoders g_v, g_q; precision mask). var_q, var_dq: Sigma_q,
    Sigma_dq. var_mu, var_dmu: Sigma_mu, Sigma_mu'. var_v, var_vd: image and goal-image
    variance scales (per pixel var / (1 + mask)). k_q, k_v, k_mu: belief rates (1/s).
    k_a: action rate. latent_gain: gamma (module doc). use_image: 1 (MAIC-VAE) or 0
    (ablated). dt: Euler step (s).
    """

    model: mvae.Model
    var_q: ArrayLike
    var_dq: ArrayLike
    var_mu: ArrayLike
    var_dmu: ArrayLike
    var_v: ArrayLike
    var_vd: ArrayLike
    k_q: ArrayLike
    k_v: ArrayLike
    k_mu: ArrayLike
    k_a: ArrayLike
    latent_gain: ArrayLike
    use_image: ArrayLike
    dt: ArrayLike


class State(NamedTuple):
    """z (L,) latent; mu_hi (2, 7) = [mu', mu'']; tau (7,) Nm; drive (L,) the held visual
    z flow; n_bad () ticks with a non-finite reading or update; image_err () the image
    reconstruction error ||x_v - g_v(z)||_F of the last camera frame, against the belief's
    prediction at that frame (computed by the slow step from its own decoder pass)."""

    z: Float[Array, " latent"]
    mu_hi: Float[Array, "2 7"]
    tau: Float[Array, "7"]
    drive: Float[Array, " latent"]
    n_bad: Array
    image_err: Array


@jax.jit
def _jacobian_traces(model: mvae.Model, qs: Array) -> tuple[Array, Array]:
    """(tr(J_v^T W J_v), tr(J_q^T J_q)) at the latent encoded from each joint configuration
    of ``qs`` (n, 7), W = diag(1 + mask). One compiled call for all of ``qs`` (it ran op
    by op, once per configuration, before; 2.0 s now with its compile on the 2-core CPU)."""
    w = 1.0 + model.stats.mask

    def one(q):
        z = mvae.encode(model, None, q)
        jv = jax.jacfwd(lambda z_: mvae.decode_image(model, z_))(z)  # (H, W, L)
        jq = jax.jacfwd(lambda z_: mvae.decode_joints(model, z_))(z)  # (7, L)
        return jnp.sum(w[..., None] * jv**2), jnp.sum(jq**2)

    return jax.vmap(one)(qs)


def goal_traces(model: mvae.Model, qs: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """(tr(J_v^T W J_v), tr(J_q^T J_q)) per configuration of ``qs`` (default: the paper's
    goals), float64: what :func:`latent_gain` and :func:`image_variance` average.

    Args:
        model: the trained MVAE.
        qs: (n, 7) joint configurations, rad (default: the paper's four goals).

    Returns:
        ``(tr_v, tr_q)``, each (n,) float64.
    """
    qs = panda.GOALS if qs is None else np.asarray(qs)
    tv, tq = _jacobian_traces(model, jnp.asarray(qs, jnp.float32))
    return np.asarray(tv, np.float64), np.asarray(tq, np.float64)


def latent_gain(
    model: mvae.Model, qs: np.ndarray | None = None, traces: tuple | None = None
) -> float:
    """gamma = 7 / mean trace(J_q J_q^T) over latents encoded from joint configurations
    (default: the paper's goals). ``traces``: :func:`goal_traces` of them, if at hand.

    Args:
        model: the trained MVAE.
        qs: (n, 7) joint configurations, rad (default: the paper's goals).
        traces: :func:`goal_traces` of ``qs``, to skip recomputing them.

    Returns:
        gamma, a float (joint units per latent unit squared).
    """
    traces = goal_traces(model, qs) if traces is None else traces
    return float(panda.N_JOINTS / np.mean(traces[1]))


def image_variance(
    model: mvae.Model,
    ratio: float = IMAGE_RATIO,
    var_q: float = PAPER_VAR_Q,
    k_q: float = PAPER_K_Q,
    k_v: float = PAPER_K_V,
    traces: tuple | None = None,
) -> float:
    """var_v such that the image term's curvature in z is ``ratio`` times the joints term's:

        k_v tr(J_v^T W J_v) / var_v = ratio k_q tr(J_q^T J_q) / var_q,   W = diag(1 + mask)

    averaged over latents of the paper's goals. The paper sets Sigma_v to "the variances of
    the training dataset"; per pixel that is the mask W (up to scale), and this fixes the
    scale, which otherwise depends on the number of pixels and on the decoder. ``traces``:
    :func:`goal_traces` of the goals, if at hand.

    Args:
        model: the trained MVAE.
        ratio: the image term's curvature over the joints term's.
        var_q: the joint-sense variance the ratio is taken at (rad^2).
        k_q: the joints term's rate (1/s).
        k_v: the image term's rate (1/s).
        traces: :func:`goal_traces` of the goals, to skip recomputing them.

    Returns:
        var_v, a float (the per-pixel variance scale).
    """
    tv, tq = goal_traces(model) if traces is None else traces
    return float(k_v * np.mean(tv) * var_q / (ratio * k_q * np.mean(tq)))


def make_params(model: mvae.Model, **overrides) -> Params:
    """Params for a trained MVAE: the paper's variances and rates (k_a: the authors'
    code's 900), var_v from :func:`image_variance`; ``overrides`` replace any field.

    var_v (and var_vd) stay calibrated at the paper's var_q, k_q and k_v when those are
    overridden: an override of k_v then scales the image term, as a user asking for it
    expects, instead of being cancelled by a re-calibrated var_v. To keep the curvature
    ratio at other values, pass ``var_v=image_variance(model, var_q=..., k_q=..., k_v=...)``.

    Args:
        model: the trained MVAE.
        **overrides: Params fields replacing the computed values.

    Returns:
        The validated Params.

    Raises:
        ValueError: a value :func:`validate_params` rejects.
    """
    traces = goal_traces(model)  # one decoder-Jacobian pass for var_v and gamma
    var_v = image_variance(model, traces=traces)
    p = Params(
        model=model,
        var_q=PAPER_VAR_Q,
        var_dq=3.0,
        var_mu=5.0,
        var_dmu=5.0,
        var_v=var_v,
        var_vd=var_v,
        k_q=PAPER_K_Q,
        k_v=PAPER_K_V,
        k_mu=18.67,
        k_a=900.0,
        latent_gain=latent_gain(model, traces=traces),
        use_image=1.0,
        dt=0.001,
    )
    p = p._replace(**overrides)
    return validate_params(p)


#: Preset -> fields over :func:`make_params`'s values; "ablated" has no camera sense.
PRESETS: dict[str, dict[str, Any]] = {"paper": {}, "ablated": {"use_image": 0.0}}
DEFAULT_PRESET = "paper"
_NUMERIC = tuple(f for f in Params._fields if f != "model")


def checkpoint_path() -> Path:
    """Where the trained MVAE is read from: ``$MAIC_JAX_MVAE``, else :data:`DEFAULT_CHECKPOINT`.

    Returns:
        The checkpoint directory (it may not exist).
    """
    return Path(os.environ.get("MAIC_JAX_MVAE", DEFAULT_CHECKPOINT))


def preset_params(
    preset: str = DEFAULT_PRESET, model: mvae.Model | None = None, **overrides: ArrayLike
) -> Params:
    """Params of a named preset (see :data:`PRESETS`) with fields overridden; validated.

    Args:
        preset: a key of :data:`PRESETS`.
        model: the MVAE (default: the trained one at :func:`checkpoint_path`).
        **overrides: parameter fields replacing the preset's values.

    Returns:
        ``make_params(model, **PRESETS[preset], **overrides)``.
    """
    check_preset("maic-vae", preset, PRESETS, overrides, _NUMERIC)
    model = mvae.load_model(checkpoint_path()) if model is None else model
    return make_params(model, **{**PRESETS[preset], **overrides})


def default_params() -> Params:
    """MAIC-VAE with the trained MVAE at :func:`checkpoint_path`.

    Returns:
        The ``"paper"`` Params of the trained MVAE.
    """
    return preset_params(DEFAULT_PRESET)


def ablated_params() -> Params:
    """MAIC-VAE without the image sense (the paper's ablation).

    Returns:
        The ``"ablated"`` Params (``use_image = 0``) of the trained MVAE.
    """
    return preset_params("ablated")


def validate_params(p: Params) -> Params:
    """Reject a non-MVAE model, non-finite values, variances/rates/step/gain <= 0 and a
    use_image other than 0 or 1.

    Args:
        p: the MAIC-VAE params.

    Returns:
        ``p`` unchanged.

    Raises:
        ValueError: a parameter is out of range or of the wrong shape; the message names the
            controller and the parameter.
    """
    if not isinstance(p.model, mvae.Model):
        raise ValueError("maic-vae: params.model must be a maic_jax.senses.mvae.Model")
    check_fields(
        "maic-vae",
        p,
        fields=_NUMERIC,
        positive=tuple(
            f for f in _NUMERIC if f.startswith(("var_", "k_")) or f in ("dt", "latent_gain")
        ),
        choices={"use_image": (0.0, 1.0)},
    )
    return p


# ----------------------------------------------------------------------------- generative model
def _g_q(p: Params, z):
    return mvae.decode_joints(p.model, z)


def _g_v(p: Params, z):
    return mvae.decode_image(p.model, z)


def predicted_image(params: Params, z: Array) -> Array:
    """g_v(z): the image the belief predicts, (latent,) -> (S, S) in [0, 1].

    Args:
        params: the params (``params.model``).
        z: (latent,) the belief's latent.

    Returns:
        (S, S) the predicted grey image in [0, 1].
    """
    return _g_v(params, z)


def _coords(p: Params, belief):
    """Generalised joint coordinates [g_q(z), mu', mu''] (3, 7)."""
    return jnp.concatenate([_g_q(p, belief["z"])[None], belief["mu_hi"]], axis=0)


def joint_modalities(p: Params) -> tuple[fe.Modality, ...]:
    """The joint modalities: q predicted by g_q(z), dq by mu', both with dx/da = I.

    Args:
        p: the params.

    Returns:
        The q and dq :class:`~maic_jax.free_energy.Modality` terms (rates ``k_q`` and ``k_mu``,
        action gain ``k_a``).
    """
    return (
        fe.Modality("q", lambda b: _g_q(p, b["z"]), p.var_q, p.k_q, p.k_a, fe.IDENTITY),
        fe.Modality("dq", lambda b: b["mu_hi"][0], p.var_dq, p.k_mu, p.k_a, fe.IDENTITY),
    )


def joint_priors(p: Params) -> tuple[fe.Prior, ...]:
    """The goal prior: the AIC's prior dynamics f = goal.q - mu on [g_q(z), mu', mu''].

    Args:
        p: the params.

    Returns:
        The two prior-dynamics terms (variances ``var_mu``, ``var_dmu``, rate ``k_mu``).
    """
    return fe.generalised_priors(
        lambda mu, goal: goal.q - mu,
        (p.var_mu, p.var_dmu),
        rate=p.k_mu,
        coords=lambda b: _coords(p, b),
    )


def image_terms(p: Params, predict: Callable[[dict], Array] | None = None):
    """The image modality (g_v(z); no action: dx/da unknown) and the goal-image prior.

    ``predict(belief)`` is the predicted image, g_v(z) by default; :func:`visual_drive`
    passes a belief that carries the decoded image instead, so that both terms share one
    decoder pass.

    Args:
        p: the params.
        predict: ``predict(belief) -> (S, S)``, the predicted image (default g_v(belief["z"])).

    Returns:
        ``(image modality, goal-image prior)``: per-pixel variances ``var_v / (1 + mask)`` and
        ``var_vd / (1 + mask)``, rate ``k_v``.
    """
    predict = predict or (lambda b: _g_v(p, b["z"]))
    mask = p.model.stats.mask
    w = 1.0 + mask.astype(jnp.promote_types(mask.dtype, jnp.asarray(p.var_v).dtype))
    img = fe.Modality("image", predict, p.var_v / w, p.k_v, 1.0, None)
    goal = fe.Prior("goal_image", lambda b, g: g.image - predict(b), p.var_vd / w, p.k_v)
    return img, goal


def _shift(belief):
    """D on the belief: z has no higher order (no D z term); D [mu', mu''] = [mu'', 0]."""
    return {"z": jnp.zeros_like(belief["z"]), "mu_hi": fe.shift(belief["mu_hi"])}


def _belief(state: State) -> dict:
    return {"z": state.z, "mu_hi": state.mu_hi}


# ----------------------------------------------------------------------------- controller
def init(params: Params, obs: Obs) -> State:
    """z from the encoder (image and joints, or joints only when ablated or no image), then
    ``INIT_ITERS`` Gauss-Newton steps on |g_q(z) - q|^2; mu' = dq, mu'' = 0, tau = 0.

    Args:
        params: the params.
        obs: the first readings of one arm: q, dq (7,) and, with the camera, the image (S, S).

    Returns:
        The State at the first readings.

    Raises:
        ValueError: the image is not the MVAE's size.
    """
    dtype = obs.q.dtype
    z_j = mvae.encode(params.model, None, obs.q, dtype)
    _check_image(params, obs.image)
    if obs.image is not None:
        z_b = mvae.encode(params.model, obs.image, obs.q, dtype)
        z = jnp.where(jnp.asarray(params.use_image) > 0, z_b, z_j)
    else:
        z = z_j

    def gn(z, _):
        r = _g_q(params, z) - obs.q
        jac = jax.jacfwd(lambda z_: _g_q(params, z_))(z)  # (7, L)
        lam = 1e-3 * jnp.trace(jac @ jac.T) / panda.N_JOINTS
        dz = jac.T @ jnp.linalg.solve(jac @ jac.T + lam * jnp.eye(panda.N_JOINTS, dtype=dtype), r)
        return z - dz, None

    z, _ = jax.lax.scan(gn, z, None, length=INIT_ITERS)
    n = panda.N_JOINTS
    return State(
        z=z,
        mu_hi=jnp.stack([obs.dq, jnp.zeros((n,), dtype)]),
        tau=jnp.zeros((n,), dtype),
        drive=jnp.zeros_like(z),
        n_bad=jnp.zeros((), jnp.int32),
        image_err=(
            jnp.zeros((), dtype)
            if obs.image is None
            else _image_error(obs.image, _g_v(params, z)).astype(dtype)
        ),
    )


def _visual_update(params: Params, state: State, obs: Obs, goal: Goal) -> tuple[Array, Array]:
    """(visual drive, g_v(z)): see :func:`visual_drive`; the decoded image is returned for
    the image error, so that no second decoder pass is needed."""
    g, pullback = jax.vjp(lambda z: _g_v(params, z), state.z)
    img, goal_prior = image_terms(params, predict=lambda b: b["g"])
    priors = (goal_prior,) if goal.image is not None else ()
    flow = fe.belief_flow({"g": g}, {"image": obs.image}, goal, (img,), priors, shift=None)
    (flow_z,) = pullback(flow["g"])
    return params.latent_gain * flow_z, g


def visual_drive(params: Params, state: State, obs: Obs, goal: Goal) -> Array:
    """-gamma grad_z (k_v F_image + k_v F_goal_image) at the current z (autodiff, VJP of g_v).

    By the chain rule in two stages, ``-grad_z F = J_gv(z)^T (-grad_g F)`` with g = g_v(z):
    F's gradient with respect to the predicted image (both image terms, autodiff), pulled
    back through one VJP of the decoder. Differentiating F(z) in one go would decode twice
    (once per term) and run two decoder VJPs: twice the camera-rate cost.

    Args:
        params: the params.
        state: the State (its latent z).
        obs: the readings with the camera frame ``obs.image`` (S, S).
        goal: the goal (``goal.image`` enters when not None).

    Returns:
        (latent,) the visual z flow, held by the slow step until the next frame.
    """
    return _visual_update(params, state, obs, goal)[0]


def _image_error(image: Array, predicted: Array) -> Array:
    """||x_v - g_v(z)||_F, the paper's image reconstruction error."""
    return jnp.sqrt(jnp.sum((image - predicted) ** 2))


def _check_image(params: Params, image) -> None:
    s = params.model.cfg.image_size
    if image is not None and tuple(image.shape) != (s, s):
        raise ValueError(
            f"maic-vae: the MVAE expects {s}x{s} images, the camera gives {tuple(image.shape)}; "
            f"use make_camera(mj_model, size={s}) or a checkpoint for this size"
        )


def slow_step(params: Params, state: State, obs: Obs, goal: Goal) -> State:
    """Camera-rate update: recompute the held visual drive from the new frame.

    Args:
        params: the params.
        state: the State.
        obs: the readings with the new camera frame (None: no update).
        goal: the goal.

    Returns:
        The State with the new visual drive and image error.

    Raises:
        ValueError: the image is not the MVAE's size.
    """
    if obs.image is None:
        return state
    _check_image(params, obs.image)
    on = jnp.asarray(params.use_image) > 0
    dtype = state.z.dtype
    # The error needs g_v(z) whether vision is on or off, and the drive's VJP reuses that
    # decode, so both are computed and the switch is a select: with a lax.cond here the
    # update takes 0.61 ms on an H100 instead of 0.54 (bench/results/vae-gpu.json).
    drive, g = _visual_update(params, state, obs, goal)
    drive = jnp.where(on, drive, 0.0).astype(dtype)
    err = _image_error(obs.image, g).astype(dtype)
    ok = jnp.all(jnp.isfinite(drive))
    return state._replace(drive=jnp.where(ok, drive, 0.0), n_bad=state.n_bad + (~ok), image_err=err)


def step(params: Params, state: State, obs: Obs, goal: Goal) -> tuple[State, Array]:
    """One 1 kHz tick: joint-space belief flow + held visual drive, then the action.

    Args:
        params: the params.
        state: the State of the previous tick.
        obs: this tick's readings of one arm.
        goal: this tick's goal (``goal.q`` (7,) rad).

    Returns:
        ``(state, tau)``: the new State and the commanded torque tau (7,) Nm, before the FCI
        (finite, within ``panda.TAU_MAX``).
    """
    x = {"q": obs.q, "dq": obs.dq}
    mods = joint_modalities(params)
    belief = _belief(state)
    flow = fe.belief_flow(belief, x, goal, mods, joint_priors(params), shift=_shift)
    dt = params.dt
    z = state.z + dt * (params.latent_gain * flow["z"] + state.drive)
    mu_hi = state.mu_hi + dt * flow["mu_hi"]
    new_belief = {"z": z, "mu_hi": mu_hi}
    tau = state.tau + dt * fe.action_flow(new_belief, x, state.tau, mods)
    tau_max = jnp.asarray(panda.TAU_MAX, tau.dtype)
    tau = jnp.clip(tau, -tau_max, tau_max)
    ok = (
        jnp.all(jnp.isfinite(obs.q))
        & jnp.all(jnp.isfinite(obs.dq))
        & jnp.all(jnp.isfinite(z))
        & jnp.all(jnp.isfinite(mu_hi))
        & jnp.all(jnp.isfinite(tau))
    )
    new = State(
        z=jnp.where(ok, z, state.z),
        mu_hi=jnp.where(ok, mu_hi, state.mu_hi),
        tau=jnp.where(ok, tau, state.tau),
        drive=state.drive,
        n_bad=state.n_bad + (~ok).astype(jnp.int32),
        image_err=state.image_err,
    )
    return new, new.tau


def readout(params: Params, state: State, obs: Obs) -> dict:
    """mu_q = g_q(z); image_err = ||x_v - g_v(z)||_F (the paper's image reconstruction error)
    of the last camera frame against the prediction the belief had when it arrived (held by
    the slow step: the log ticks fall between frames, and decoding again there cost as much
    as the visual update itself); z, the latent (logged, so predicted images can be decoded
    afterwards).

    Args:
        params: the params.
        state: the State.
        obs: the readings (``image_err`` only when it has an image).

    Returns:
        ``{"mu_q": (7,) rad, "z": (latent,)[, "image_err": ()]}``.
    """
    out = {"mu_q": _g_q(params, state.z), "z": state.z}
    if obs.image is not None:
        out["image_err"] = state.image_err
    return out


_TEMPLATE = Controller("maic-vae", default_params, init, step, readout, SENSES, validate_params)
_TEMPLATE = _TEMPLATE._replace(slow_every=SLOW_EVERY, slow_step=slow_step)
_FACTORY = PresetFactory(_TEMPLATE, PRESETS, Params._fields, preset_params, DEFAULT_PRESET)
# The ablation has no camera sense: it needs no images, and without a frame the slow step
# is the identity, so it has none and runs at one rate (it can then share a rollout with the
# other one-rate controllers, maic_jax.controllers.combined).
_FACTORY.add_variant(
    "ablated", ablated_params, name="maic-vae-ablated", senses=(), slow_every=0, slow_step=None
)


def controller(preset: str = DEFAULT_PRESET, **overrides: Any) -> Controller:
    """MAIC-VAE (``maic-vae``; ``maic-vae-ablated``, with no camera sense, for the preset
    ``"ablated"``), fields overridden; ``model`` replaces the trained MVAE (loaded from
    :func:`checkpoint_path` when params are made). See
    :class:`~maic_jax.controllers.validation.PresetFactory`.

    Args:
        preset: a name of :data:`PRESETS`.
        **overrides: Params fields replaced after the preset (``model``: another MVAE).

    Returns:
        The Controller; equal requests return the same object, so compiled runners cached on it are
        reused.
    """
    return _FACTORY(preset, **overrides)
