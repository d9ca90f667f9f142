"""The variational free energy as one scalar JAX function; belief and action flows by autodiff.

Public API (what the AIC, uAIC, MAIC-GP and MAIC-VAE controllers build on)
---------------------------------------------------------------------------
``Modality(name, g, var, rate=1.0, k_a=1.0, dx_da=None)``
    One sensory channel m. ``g(belief) -> x_hat`` predicts the reading; the reading
    itself is ``x[name]`` in the dict of readings handed to every function below;
    ``var`` is Sigma_m (diagonal, broadcast to the reading's shape: a scalar, a (7,)
    vector, an (H, W) mask); ``rate`` is k_m, the modality's rate in the belief flow;
    ``k_a`` is k_{a_m}, its gain in the action flow; ``dx_da(belief, a) -> dx`` is the
    *linear* map saying how the reading moves with the action (:data:`IDENTITY`: the
    paper's sign-only joints; a GP's Jacobian for the end effector); ``None``: the reading
    does not depend on the action (e.g. the image in MAIC-VAE), so it takes no part in the
    action flow.
``Prior(name, residual, var, rate=1.0)``
    One prior term; ``residual(belief, goal) -> eps`` (any shape), ``var`` as above.
``generalised_priors(f, variances, rate=1.0, coords=None)``
    The prior-dynamics terms of generalised coordinates (orders 0..n_d, n_d =
    ``len(variances)``), with ``f(mu, goal)`` the internal dynamics (the goal enters here).
``free_energy(belief, x, goal, modalities, priors, weighted=False) -> ()``
    the Laplace-approximated F; ``weighted=True`` gives the rate-weighted F_k (see below).
``belief_flow(belief, x, goal, modalities, priors, shift=shift)``
    d belief / dt, the belief flow with per-modality rates (same pytree as ``belief``).
``action_flow(belief, x, a, modalities)``
    da/dt, the action flow summed over the modalities (same shape as ``a``).
``shift(mu_tilde)``: the shift operator D. ``gaussian_energy(eps, var)``: one term.

The belief is any pytree: the generalised coordinates ``mu_tilde = [mu, mu', ...,
mu^(n_d)]`` as an array ``(n_d + 1, n)`` or as a tuple of the n_d + 1 orders, or e.g.
``{"z": ..., "mu": (mu, mu', mu'')}`` for a latent belief with proprioceptive higher orders
(then pass ``coords`` to :func:`generalised_priors` and a matching ``shift``). Prefer the
tuple in a controller step: the gradient of a row slice ``b[i]`` of one array is a pad op
per term, and on CPU (one XLA thunk each) that made a jitted AIC step ~2x slower than the
tuple form (measured with ``bench/step_latency.py``); the controllers stack the tuple into
their (n_d + 1, 7) state.

``Modality`` and ``Prior`` hold functions: build them inside the jitted step from the
params (as :func:`maic_jax.controllers.aic.model` does), not as jit arguments.

Example: the AIC (:mod:`maic_jax.controllers.aic`) plus an end-effector sense (MAIC-GP)::

    mods, priors = aic.model(params)            # q, dq modalities; f = mu_d - mu priors
    ee = Modality("ee", lambda b: gp(b[0]), var_ee, rate=k_ee, k_a=k_a,
                  dx_da=lambda b, a: jax.jvp(gp, (b[0],), (a,))[1])   # J_gp a
    b_dot = belief_flow(b, {"q": q, "dq": dq, "ee": x_ee}, goal, mods + (ee,), priors)
    a_dot = action_flow(b_new, {...same...}, tau, mods + (ee,))      # MAIC-GP's action

The math
--------
Laplace-approximated free energy, for diagonal covariances, summed over the
sensory modalities m and the prior terms p::

    F = sum_m [ 1/2 eps_m^T Pi_m eps_m + 1/2 log|Sigma_m| ]        eps_m = x_m - g_m(belief)
      + sum_p [ 1/2 eps_p^T Pi_p eps_p + 1/2 log|Sigma_p| ]        Pi = Sigma^-1

(the paper writes its Laplace free energy without the 1/2 on the quadratic terms but
differentiates it with it: its MAIC-GP belief and action laws carry no factor 2; we keep
the 1/2.)
The log-determinants do not depend on the belief or the readings, so they change no flow;
they are there so that a precision can be learned by descending F in the variances.

Prior dynamics in generalised coordinates (:func:`generalised_priors`): with the internal
dynamics ``D mu_tilde = f_tilde(mu_tilde) + w`` and the local-linear generalised motion
``f^(0) = f(mu, rho)``, ``f^(i) = (df/dmu) mu^(i)`` (a Jacobian-vector product)::

    eps_mu^(i) = mu^(i+1) - f^(i)(mu_tilde),   i = 0 .. n_d - 1,   var = Sigma_mu^(i)

For the AIC, f = mu_d - mu (the goal attracts the belief), so eps_mu = mu' + mu - mu_d and
eps_mu' = mu'' + mu', the errors of Pezzato et al. and of the paper's MAIC-GP belief law.

Belief flow (the general perception law of active inference), with per-modality rates::

    d mu_tilde / dt = D mu_tilde - grad_mu_tilde F_k,
    F_k = sum_m k_m F_m + sum_p k_p F_p         (the rate-weighted F, ``weighted=True``)

so that each modality's gradient is scaled by its own k_m (k_mu, k_ee, k_q, k_v in the
paper); when every rate equals k, grad F_k = k grad F, the general law exactly.
``D [mu, mu', ..., mu^(n_d)] = [mu', mu'', ..., mu^(n_d), 0]`` (the top order has no
higher one to move with). Pass ``shift=None`` for a flow without D (pure descent of F_k).

Action flow (the action acts on F only through the readings, x = x(a))::

    da/dt = - sum_m k_{a_m} (dx_m/da)^T grad_{x_m} F,      grad_{x_m} F = Pi_m eps_m

with (dx_m/da)^T applied by ``jax.vjp`` of the modality's linear map ``dx_da``. For
joint positions and velocities the paper (after Pezzato et al.) takes dx/da = I, giving
MAIC-GP's action law without its end-effector term:
da/dt = -k_a (Pi_q eps_q + Pi_dq eps_dq).

Every gradient here is ``jax.grad`` / ``jax.jvp`` / ``jax.vjp`` of F; no law is written by
hand (the hand-derived laws live in the tests, which check these against them).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

Belief = Any  # a pytree of arrays
Goal = Any  # whatever the priors' residuals read (maic_jax.types.Goal for the controllers)


def IDENTITY(belief: Belief, a: Array) -> Array:  # noqa: N802  (a constant of the API)
    """dx/da = I: the reading moves with the action by sign only (the paper's joints).

    Args:
        belief: the belief (unused: the map does not depend on it).
        a: the action, e.g. (7,) Nm.

    Returns:
        ``a`` itself, the identity map applied to the action.
    """
    del belief
    return a


class Modality(NamedTuple):
    """One sensory channel m: a reading, its prediction from the belief, and its weights.

    Attributes:
        name: the reading's key in the dict of readings ``x`` (e.g. ``"q"``, ``"ee"``).
        g: ``g(belief) -> x_hat``, the predicted reading (the reading's shape).
        var: Sigma_m, the diagonal variance, broadcast to the reading's shape (a scalar, a
            (7,) vector, an (H, W) mask).
        rate: k_m, the weight of this term in the belief flow (the rate-weighted F_k).
        k_a: k_{a_m}, the gain of this term in the action flow.
        dx_da: ``dx_da(belief, a) -> dx``, the linear map of how the reading moves with the
            action (:data:`IDENTITY` for the paper's joints; a Jacobian-vector product for
            the end effector); None: the reading does not depend on the action and takes no
            part in the action flow.
    """

    name: str
    g: Callable[[Belief], Array]
    var: ArrayLike
    rate: ArrayLike = 1.0
    k_a: ArrayLike = 1.0
    dx_da: Callable[[Belief, Array], Array] | None = None


class Prior(NamedTuple):
    """One prior term 1/2 eps^T Pi eps + 1/2 log|Sigma|, eps = residual(belief, goal).

    Attributes:
        name: a label (e.g. ``"mu^(0)"``).
        residual: ``residual(belief, goal) -> eps``, any shape.
        var: Sigma_p, the diagonal variance, broadcast to the residual's shape.
        rate: k_p, the weight of this term in the belief flow.
    """

    name: str
    residual: Callable[[Belief, Goal], Array]
    var: ArrayLike
    rate: ArrayLike = 1.0


#: A generative model as free-energy terms: ``(modalities, priors)``.
Terms = tuple[tuple[Modality, ...], tuple[Prior, ...]]


def gaussian_energy(eps: Array, var: ArrayLike, weight: ArrayLike = 1.0) -> Float[Array, ""]:
    """sum_j w_j [1/2 eps_j^2 / Sigma_jj + 1/2 log Sigma_jj] (diagonal Sigma, w broadcast).

    With w = 1 this is 1/2 eps^T Sigma^-1 eps + 1/2 log|Sigma|; a weight w = k (scalar or
    per component) gives the rate-weighted term of F_k.

    Args:
        eps: the prediction error, any shape.
        var: the diagonal of Sigma, broadcast to ``eps``'s shape (> 0).
        weight: w, broadcast to ``eps``'s shape.

    Returns:
        The energy, a () scalar.

    Example:
        >>> import jax.numpy as jnp
        >>> float(gaussian_energy(jnp.array([1.0, 2.0]), 1.0))  # 1/2 (1 + 4), log 1 = 0
        2.5
    """
    var = jnp.broadcast_to(jnp.asarray(var, eps.dtype), eps.shape)
    w = jnp.broadcast_to(jnp.asarray(weight, eps.dtype), eps.shape)
    return 0.5 * jnp.sum(w * eps**2 / var) + 0.5 * jnp.sum(w * jnp.log(var))


def shift(mu_tilde: Float[Array, "o ..."] | tuple[Array, ...]) -> Float[Array, "o ..."] | tuple:
    """The shift operator D: [mu, mu', ..., mu^(n_d)] -> [mu', ..., mu^(n_d), 0].

    Args:
        mu_tilde: the generalised coordinates, an array with the orders on axis 0
            ((n_d + 1, ...)) or a tuple of the n_d + 1 orders.

    Returns:
        D mu_tilde, of the same kind and shape as ``mu_tilde`` (the top order zero).

    Example:
        >>> import jax.numpy as jnp
        >>> shift(jnp.array([[1.0], [2.0], [3.0]])).ravel().tolist()
        [2.0, 3.0, 0.0]
    """
    if isinstance(mu_tilde, tuple | list):
        return (*mu_tilde[1:], jnp.zeros_like(mu_tilde[-1]))
    return jnp.concatenate([mu_tilde[1:], jnp.zeros_like(mu_tilde[:1])], axis=0)


def generalised_priors(
    f: Callable[[Array, Goal], Array],
    variances: Sequence[ArrayLike],
    rate: ArrayLike = 1.0,
    coords: Callable[[Belief], Array] | None = None,
) -> tuple[Prior, ...]:
    """Prior-dynamics terms eps^(i) = mu^(i+1) - f^(i)(mu_tilde), i = 0..n_d-1.

    The local-linear generalised motion: f^(0) = f(mu, goal), f^(i) = (df/dmu) mu^(i), a
    Jacobian-vector product. For the AIC, f = mu_d - mu gives eps^(0) = mu' + mu - mu_d and
    eps^(1) = mu'' + mu'.

    Args:
        f: ``f(mu, goal)``, the internal dynamics of the order-0 state (where the goal
            enters).
        variances: Sigma_mu^(i) for i = 0..n_d-1; n_d = ``len(variances)``.
        rate: the rate k of every term in the belief flow.
        coords: ``coords(belief)``, the generalised coordinates ``(n_d + 1, ...)`` inside the
            belief (default: the belief itself).

    Returns:
        n_d :class:`Prior` terms, named ``"mu^(0)"``, ``"mu^(1)"``, ...
    """
    coords = (lambda b: b) if coords is None else coords

    def residual(i: int):
        def eps(belief: Belief, goal: Goal) -> Array:
            mu_t = coords(belief)
            if i == 0:
                f_i = f(mu_t[0], goal)
            else:
                f_i = jax.jvp(lambda m: f(m, goal), (mu_t[0],), (mu_t[i],))[1]
            return mu_t[i + 1] - f_i

        return eps

    return tuple(
        Prior(name=f"mu^({i})", residual=residual(i), var=v, rate=rate)
        for i, v in enumerate(variances)
    )


def free_energy(
    belief: Belief,
    x: Mapping[str, Array],
    goal: Goal,
    modalities: Sequence[Modality],
    priors: Sequence[Prior] = (),
    weighted: bool = False,
) -> Float[Array, ""]:
    """The Laplace-approximated free energy F of the modalities and priors.

    F = sum_m [1/2 eps_m^T Pi_m eps_m + 1/2 log|Sigma_m|] + sum_p [same for the priors],
    eps_m = x_m - g_m(belief) (see the module docstring).

    Args:
        belief: the belief, any pytree the modalities' ``g`` and the priors' residuals read.
        x: the readings by modality name (e.g. ``{"q": (7,), "dq": (7,)}``).
        goal: what the priors' residuals read (a :class:`maic_jax.types.Goal` for the
            controllers).
        modalities: the sensory terms.
        priors: the prior terms.
        weighted: weight each term by its rate k, which may be a scalar or per component
            (e.g. a (7,) per-joint k_mu): the rate-weighted F_k of the belief flow.

    Returns:
        F (or F_k), a () scalar.
    """
    total = 0.0
    for m in modalities:
        e = x[m.name] - m.g(belief)
        total = total + gaussian_energy(e, m.var, m.rate if weighted else 1.0)
    for p in priors:
        total = total + gaussian_energy(
            p.residual(belief, goal), p.var, p.rate if weighted else 1.0
        )
    return jnp.asarray(total)


def belief_flow(
    belief: Belief,
    x: Mapping[str, Array],
    goal: Goal,
    modalities: Sequence[Modality],
    priors: Sequence[Prior] = (),
    shift: Callable[[Belief], Belief] | None = shift,
) -> Belief:
    """d belief/dt = D belief - grad_belief F_k: the belief update law with per-modality rates.

    When every rate equals k, grad F_k = k grad F: the general perception law of active
    inference, d mu_tilde/dt = D mu_tilde - k grad F.

    Args:
        belief: the belief pytree (e.g. a tuple of the orders ``(mu, mu', mu'')``).
        x: the readings by modality name.
        goal: what the priors' residuals read.
        modalities: the sensory terms.
        priors: the prior terms.
        shift: the operator D on the belief (default :func:`shift`); None: no D term, a pure
            descent of F_k.

    Returns:
        d belief/dt, the same pytree as ``belief``.
    """
    grad = jax.grad(lambda b: free_energy(b, x, goal, modalities, priors, weighted=True))(belief)
    if shift is None:
        return jax.tree.map(jnp.negative, grad)
    return jax.tree.map(jnp.subtract, shift(belief), grad)


def action_flow(
    belief: Belief,
    x: Mapping[str, Array],
    a: Array,
    modalities: Sequence[Modality],
) -> Array:
    """da/dt = -sum_m k_{a_m} (dx_m/da)^T grad_{x_m} F: the action law.

    The action acts on F only through the readings, x = x(a); grad_{x_m} F = Pi_m eps_m, and
    (dx_m/da)^T is applied by ``jax.vjp`` of the modality's linear map ``dx_da``. Modalities
    without ``dx_da`` do not enter. The priors do not depend on the readings, so they do not
    enter grad_x F.

    Args:
        belief: the belief the predictions are made from (the updated one, in the
            controllers).
        x: the readings by modality name.
        a: the current action, e.g. the (7,) torque in Nm: the point the linear maps
            ``dx_da`` are taken at.
        modalities: the sensory terms.

    Returns:
        da/dt, the same shape as ``a``.
    """
    acting = [m for m in modalities if m.dx_da is not None]
    grad_x = jax.grad(lambda xs: free_energy(belief, xs, None, acting))(
        {m.name: x[m.name] for m in acting}
    )
    a_dot = jnp.zeros_like(a)
    for m in acting:
        _, transpose = jax.vjp(lambda a_, m=m: m.dx_da(belief, a_), a)
        (ga,) = transpose(grad_x[m.name])
        a_dot = a_dot - m.k_a * ga
    return a_dot


__all__ = [
    "IDENTITY",
    "Modality",
    "Prior",
    "action_flow",
    "belief_flow",
    "free_energy",
    "gaussian_energy",
    "generalised_priors",
    "shift",
]
