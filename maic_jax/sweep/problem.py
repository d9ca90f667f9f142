"""One sweep problem: a controller on a scenario's protocol, and its trials' random draws.

A trial is its index: its keys (disturbance draw, sensor noise) are folded from the
problem's seed and the index (:func:`trial_keys`), so the trials ``0 .. N-1`` of a sweep are
a pure function of its description and any subset of them can be run again.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from maic_jax import controllers as registry
from maic_jax import plant as plant_lib
from maic_jax import rollout
from maic_jax import scenarios as scen
from maic_jax.types import Controller

PyTree = Any


class Problem(NamedTuple):
    """What a batch of trials of one controller on one protocol needs (static + data).

    Attributes:
        controller: the controller.
        scenario: the scenario (quick or full protocol).
        plant: its plant.
        timing: the protocol's ticks.
        goals: the goal sequence (:func:`maic_jax.rollout.make_goals`).
        q0: (7,) start configuration, rad.
        base_params: the params a trial starts from (its searched fields replaced).
        seed: the seed of the trials' keys.
        common_noise: every trial sees the same disturbance draw (common random numbers).
    """

    controller: Controller
    scenario: scen.Scenario
    plant: plant_lib.Plant
    timing: rollout.Timing
    goals: Any
    q0: Array
    base_params: PyTree
    seed: int
    common_noise: bool  # every trial sees the same disturbance draw (common random numbers)


_PLANTS: dict[Any, plant_lib.Plant] = {}


def plant_for(sc: scen.Scenario) -> plant_lib.Plant:
    """One plant per structure (the bottle or none), so compiled runners are reused.

    Args:
        sc: the scenario.

    Returns:
        The cached plant for its structure and the current x64 setting.
    """
    key = (sc.bottle, jax.config.jax_enable_x64)
    if key not in _PLANTS:
        _PLANTS[key] = scen.build_plant(sc)
    return _PLANTS[key]


def get_controller(controller: str | Controller) -> Controller:
    """The registered controller of that name, or the controller itself.

    Args:
        controller: a Controller or a registered name.

    Returns:
        The Controller.
    """
    return registry.get(controller) if isinstance(controller, str) else controller


def make_problem(
    controller: str | Controller,
    scenario: str | scen.Scenario = "vanilla",
    *,
    quick: bool = False,
    duration_s: float | None = None,
    seed: int = 0,
    common_noise: bool = True,
    base_params: PyTree | None = None,
    plant: plant_lib.Plant | None = None,
) -> Problem:
    """A controller on a scenario's protocol (``quick``: 5 s per goal), seeded.

    Args:
        controller: a Controller or a registered name.
        scenario: a Scenario or a scenario name.
        quick: hold each goal 5 s (:func:`maic_jax.scenarios.quick`).
        duration_s: the protocol's length, s (default: the scenario's).
        seed: the seed of the trials' keys.
        common_noise: one disturbance draw for every trial (a gain search); False: each trial its
            own (a Monte Carlo).
        base_params: the params trials start from (default: the controller's defaults), validated.
        plant: the plant (default: :func:`plant_for`).

    Returns:
        The :class:`Problem`.

    Raises:
        ValueError: an image controller (sweeps need no camera), or params the controller rejects.
    """
    ctrl = get_controller(controller)
    if "image" in ctrl.senses:
        raise ValueError(f"{ctrl.name}: sweeps of image controllers are not supported here")
    sc = scen.get(scenario) if isinstance(scenario, str) else scenario
    sc = scen.quick(sc) if quick else sc
    plant = plant_for(sc) if plant is None else plant
    dtype = plant.model.opt.timestep.dtype
    tm = rollout.timing(sc, plant.dt, duration_s, block=ctrl.slow_every)
    params = ctrl.default_params() if base_params is None else base_params
    if ctrl.validate is not None:
        params = ctrl.validate(params)
    goals = rollout.make_goals(sc, ctrl.senses, dtype)
    q0 = jnp.asarray(sc.start, dtype)
    return Problem(ctrl, sc, plant, tm, goals, q0, params, seed, common_noise)


def trial_keys(problem: Problem, ids: np.ndarray) -> tuple[Array, Array]:
    """(disturbance keys, arm keys) per trial: from the trial index, or one pair for all
    trials when ``common_noise``.

    Args:
        problem: the problem (its seed and ``common_noise``).
        ids: (n,) trial indices.

    Returns:
        ``(dist_keys, arm_keys)``, each (n, 2) PRNG keys.
    """
    base = jax.random.PRNGKey(problem.seed)
    ids = np.asarray(ids)
    src = np.zeros_like(ids) if problem.common_noise else ids
    keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(base, i)))(jnp.asarray(src))
    return keys[:, 0], keys[:, 1]


def sample_dists(problem: Problem, dist_keys: Array) -> plant_lib.Disturbance:
    """The scenario's disturbances drawn from ``dist_keys`` (one per trial).

    Args:
        problem: the problem.
        dist_keys: (n, 2) PRNG keys.

    Returns:
        The batched :class:`~maic_jax.plant.Disturbance` (arm axis n).
    """
    dtype = problem.plant.model.opt.timestep.dtype
    return jax.vmap(lambda k: scen.sample_disturbance(problem.scenario, problem.plant, k, dtype))(
        dist_keys
    )
