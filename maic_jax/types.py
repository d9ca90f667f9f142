"""The pytrees that cross module boundaries: readings, goals and the controller protocol.

A controller is an Optax-style NamedTuple of pure functions::

    params = ctrl.default_params()
    state = ctrl.init(params, obs)                       # obs: Obs of one arm
    state, tau = ctrl.step(params, state, obs, goal)     # tau: (7,) Nm, before the FCI

``params`` and ``state`` are pytrees, so ``vmap`` over params is a gain sweep and ``vmap``
over (state, obs) is a batch of arms. ``readout`` exposes what a controller believes (for
metrics); ``senses`` names the optional readings it needs (``"ee"``, ``"image"``).

Multi-rate controllers set ``slow_every`` (ticks) and ``slow_step(params, state, obs, goal)
-> state``: the rollout calls it at the start of every block of ``slow_every`` ticks by
static scan nesting (``lax.cond`` under ``vmap`` would run both branches every tick). Images
are rendered only at those instants and held in between (a camera frame rate).

``validate(params) -> params`` raises ValueError on parameters the controller cannot run
with (non-finite, out of range, wrong shape) and returns them unchanged otherwise.

Free-energy controllers also expose their generative model, for wrappers that act on F
(e.g. :func:`maic_jax.controllers.online_precision.online_precisions`)::

    modalities, priors = ctrl.free_energy_model(params, state)
    F = free_energy.free_energy(state.mu, x, goal, modalities, priors)      # () scalar

``modalities``: tuple of :class:`maic_jax.free_energy.Modality`, one per reading, keyed
by name in ``x = {"q": (7,), "dq": (7,), "ee": (3,)}``; ``priors``: tuple of
:class:`maic_jax.free_energy.Prior`; ``state.mu``: the belief in generalised coordinates,
(n_d + 1, 7) = [mu, mu', ...]. These are the terms the controller's own step descends; they
may depend on the state (the uAIC's prior is the one-step prediction from
``state.mu_prev``). A variance field ``var_<m>`` of the params is the variance of modality
``m``. ``None`` for controllers with no free energy (impedance, MPC) or whose belief is not
one ``state.mu`` array (MAIC-VAE: a latent and joint-space higher orders, with the image
terms evaluated at the camera rate only).

Each controller module builds its Controller with ``controller(preset, **overrides)``;
:mod:`maic_jax.controllers` maps registered names to those factories.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
from jaxtyping import Float

Array = jax.Array
PyTree = Any


class Obs(NamedTuple):
    """Readings of one arm. q, dq: (7,) rad, rad/s; ee: (3,) m flange position; image: (H, W)."""

    q: Float[Array, "7"]
    dq: Float[Array, "7"]
    ee: Float[Array, "3"] | None = None
    image: Float[Array, "H W"] | None = None


class Goal(NamedTuple):
    """A goal. q: (7,) rad; ee: (3,) m; image: (H, W) grey in [0, 1]."""

    q: Float[Array, "7"]
    ee: Float[Array, "3"] | None = None
    image: Float[Array, "H W"] | None = None


class Controller(NamedTuple):
    """A controller: static name + pure functions (see module docstring).

    Hashable (its functions compare by identity), so it is a static jit argument and a
    cache key; the factories return one object per (preset, overrides).
    """

    name: str
    default_params: Callable[[], PyTree]
    init: Callable[[PyTree, Obs], PyTree]
    step: Callable[[PyTree, PyTree, Obs, Goal], tuple[PyTree, Array]]
    readout: Callable[[PyTree, PyTree, Obs], dict[str, Array]]
    senses: tuple[str, ...] = ()
    validate: Callable[[PyTree], PyTree] | None = None
    slow_every: int = 0
    slow_step: Callable[[PyTree, PyTree, Obs, Goal], PyTree] | None = None
    free_energy_model: Callable[[PyTree, PyTree], tuple[tuple, tuple]] | None = None


def no_readout(params: PyTree, state: PyTree, obs: Obs) -> dict[str, Array]:
    """Readout of a controller with no belief.

    Args:
        params: the params (unused).
        state: the state (unused).
        obs: the readings (unused).

    Returns:
        An empty dict: nothing to add to the metrics.
    """
    del params, state, obs
    return {}
