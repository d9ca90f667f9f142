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
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

Array = jax.Array
PyTree = Any


class Obs(NamedTuple):
    """Readings of one arm. q, dq: (7,) rad, rad/s; ee: (3,) m flange position; image: (H, W)."""

    q: Array
    dq: Array
    ee: Array | None = None
    image: Array | None = None


class Goal(NamedTuple):
    """A goal. q: (7,) rad; ee: (3,) m; image: (H, W) grey in [0, 1]."""

    q: Array
    ee: Array | None = None
    image: Array | None = None


class Controller(NamedTuple):
    """A controller: static name + pure functions (see module docstring)."""

    name: str
    default_params: Callable[[], PyTree]
    init: Callable[[PyTree, Obs], PyTree]
    step: Callable[[PyTree, PyTree, Obs, Goal], tuple[PyTree, Array]]
    readout: Callable[[PyTree, PyTree, Obs], dict[str, Array]]
    senses: tuple[str, ...] = ()
    validate: Callable[[PyTree], PyTree] | None = None
    slow_every: int = 0
    slow_step: Callable[[PyTree, PyTree, Obs, Goal], PyTree] | None = None


def no_readout(params: PyTree, state: PyTree, obs: Obs) -> dict[str, Array]:
    """Readout of a controller with no belief."""
    del params, state, obs
    return {}
