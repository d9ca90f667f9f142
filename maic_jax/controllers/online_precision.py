"""Learned precisions: a wrapper that descends F in the log-precisions online.

Like Optax's ``inject_hyperparams``, :func:`online_precisions` takes a controller and
returns one with the same params whose state carries the hyperparameters (here the
variances) next to the inner state, updated every tick::

    online = online_precisions("aic", rate=0.1)
    state = online.init(params, obs)                  # OnlineState(inner, log_prec)
    state, tau = online.step(params, state, obs, goal)

It needs the controller's generative model (``Controller.free_energy_model``, see
:mod:`maic_jax.types`) and its belief ``state.mu``: the AIC, uAIC and MAIC-GP have both.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from maic_jax import controllers
from maic_jax import free_energy as fe
from maic_jax.controllers.validation import param_fields
from maic_jax.types import Controller

PyTree = Any


class OnlineState(NamedTuple):
    """inner: the wrapped controller's state; log_prec: field -> log precision
    lambda = -log Sigma, the field's variance broadcast to its reading's shape."""

    inner: PyTree
    log_prec: dict  # field -> log precision, shape of the field's variance


def online_precisions(
    controller: str | Controller,
    *,
    rate: float = 0.1,
    fields: Sequence[str] | None = None,
    bounds: tuple[float, float] = (1e-3, 1e3),
) -> Controller:
    """A controller that learns its variances online by descending F in log-precisions.

    With lambda_m = log Pi_m = -log Sigma_m per component, F (the Laplace free energy, with its
    1/2 log|Sigma_m| terms) gives per component::

        dF/dlambda_m = 1/2 (Pi_m eps_m^2 - 1),       lambda_m <- lambda_m - dt rate dF/dlambda_m

    (``jax.grad`` of :func:`maic_jax.free_energy.free_energy` at the updated belief), so
    Sigma_m tracks the mean of eps_m^2: without the log-determinant F would be minimised by
    Sigma -> infinity. Variances are kept in ``bounds``; a tick whose update is not finite
    keeps the last log-precisions.

    A variance ``var_<m>`` of a reading m present in the observation (q, dq, ee) is learned
    per component of that reading, any other (the priors') per joint.

    Args:
        controller: a Controller with a ``free_energy_model`` and a ``State.mu`` belief,
            or a registered name.
        rate: the learning rate (1/s), >= 0.
        fields: the variance fields to learn (default: every ``var_*`` field).
        bounds: (min, max) of the learned variances.

    Returns:
        The wrapped Controller, named ``<name>+online-prec``. Its params are the inner
        controller's; its state is :class:`OnlineState`; its readout adds the learned
        variances under their field names.

    Raises:
        ValueError: no free-energy model, an unknown field or a negative rate.
    """
    ctrl = controllers.get(controller) if isinstance(controller, str) else controller
    if ctrl.free_energy_model is None:
        raise ValueError(
            f"{ctrl.name}: online precisions need the controller's free_energy_model "
            "(a free-energy controller with a State.mu belief: aic, uaic, maic-gp)"
        )
    fem = ctrl.free_energy_model
    base = ctrl.default_params()
    have = param_fields(base)
    names = tuple(fields) if fields is not None else tuple(f for f in have if f.startswith("var_"))
    for f in names:
        if f not in have:
            raise ValueError(f"{ctrl.name} has no parameter {f!r}")
    if rate < 0:
        raise ValueError(f"precision learning rate must be >= 0, got {rate}")
    lo, hi = -np.log(bounds[1]), -np.log(bounds[0])

    def readings(obs):
        x = {"q": obs.q, "dq": obs.dq}
        if obs.ee is not None:
            x["ee"] = obs.ee
        return x

    def with_vars(params, log_prec):
        return params._replace(**{f: jnp.exp(-log_prec[f]) for f in names})

    def component_shape(field, x):
        # var_<m> weighs reading m; the priors' variances are per joint
        m = field.removeprefix("var_")
        return jnp.shape(x[m] if field.startswith("var_") and m in x else x["q"])

    def init(params, obs):
        x = readings(obs)
        lp = {
            f: -jnp.log(jnp.broadcast_to(jnp.asarray(getattr(params, f)), component_shape(f, x)))
            for f in names
        }
        return OnlineState(ctrl.init(params, obs), lp)

    def step(params, state, obs, goal):
        p = with_vars(params, state.log_prec)
        inner, tau = ctrl.step(p, state.inner, obs, goal)
        x = readings(obs)

        def free(lp):
            mods, priors = fem(with_vars(params, lp), inner)
            return fe.free_energy(inner.mu, x, goal, mods, priors)

        g = jax.grad(free)(state.log_prec)
        lp = {f: jnp.clip(state.log_prec[f] - params.dt * rate * g[f], lo, hi) for f in names}
        ok = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(v)) for v in lp.values()]))
        lp = jax.tree.map(lambda new, old: jnp.where(ok, new, old), lp, state.log_prec)
        return OnlineState(inner, lp), tau

    def readout(params, state, obs):
        ro = dict(ctrl.readout(with_vars(params, state.log_prec), state.inner, obs))
        ro.update({f: jnp.exp(-state.log_prec[f]) for f in names})
        return ro

    # the wrapper's state is an OnlineState, not the belief the model's protocol reads
    return ctrl._replace(
        name=f"{ctrl.name}+online-prec",
        init=init,
        step=step,
        readout=readout,
        free_energy_model=None,
    )


__all__ = ["OnlineState", "online_precisions"]
