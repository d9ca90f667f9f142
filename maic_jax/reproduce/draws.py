"""The disturbance each arm of a reproduction cell sees: the nominal experiment, then draws.

Arm 0 of every cell is the nominal experiment: the disturbance and arm key that
``maic table --arms 1 --seed K`` uses for that scenario. Arms ``i >= 1`` draw the
experiment's disturbance around it, within the ranges of :class:`DrawRanges` (the one place
they are declared). Per scenario ``s`` and seed ``K`` the keys are those of
:func:`maic_jax.experiments.prepare_group`::

    k_s            = fold_in(PRNGKey(K), SCENARIO_IDS[s])
    k_dist, k_arm  = split(k_s)
    d_i, a_i       = split(k_dist, N)[i], split(k_arm, N)[i]        (arm i of N)

``split`` is prefix-stable (JAX's partitionable threefry), so arm ``i``'s keys do not depend
on ``N``: more arms extend a cell, and arm 0 is the table's single arm. The draws depend on
the seed, the scenario and the arm index only, never on the controller: every controller of
a cell sees the same worlds (common random numbers). What each experiment draws for arms
``i >= 1`` (``u(k, r)``: uniform in range ``r`` from key ``fold_in(d_i, tag)``):

- ``vanilla``: nothing but the arm key. Friction (Gaz et al.) is deterministic and there is
  no sensor noise, so every arm repeats arm 0 and the cell's interval has zero width.
- ``inertial``: bottle mass, water mass, slosh stiffness and damping of the water's three
  slide joints. These are MJX model fields, so the model is batched per arm
  (:func:`model_in_axes`); the bottle's and water's inertia scale with their mass.
- ``constraint``: band stiffness and rest length (where the band starts to pull).
- ``human``: push start inside the paper's windows, link, direction, size and duration, by
  :func:`maic_jax.scenarios.sample_disturbance` from ``d_i`` with the push size and duration
  ranges of :class:`DrawRanges` (by default the scenario's own, so arm ``i`` is
  ``maic table --arms N``'s arm ``i``).
- ``noisy``: the noise stream only (the arm key ``a_i``); the noise variance stays 0.1.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from maic_jax import plant as plant_lib
from maic_jax import scenarios as scen

#: ``fold_in`` tags of the drawn quantities (arms ``i >= 1``)
_TAGS = {
    "bottle_mass": 1,
    "water_mass": 2,
    "slosh_stiffness": 3,
    "slosh_damping": 4,
    "band_stiffness": 5,
    "band_rest_length": 6,
}


class DrawRanges(NamedTuple):
    """Uniform ranges (low, high) of arms ``1..N-1`` (SI units; ``(a, a)`` fixes a value).

    Each range holds the nominal value of :mod:`maic_jax.scenarios` (arm 0).

    Attributes:
        bottle_mass: kg, the bottle's own mass (nominal 0.15).
        water_mass: kg, the water's mass (nominal 0.25: half full).
        slosh_stiffness: N/m, stiffness of each of the water's slide joints (nominal 20).
        slosh_damping: N s/m, their damping (nominal 0.4).
        band_stiffness: N/m, the elastic band's stiffness (nominal 120).
        band_rest_length: m, the band's rest length (nominal 0.3).
        push_force: N, size of each push (the scenario's range, 10-30).
        push_duration: s, duration of each push (the scenario's range, 0.2-0.6).
    """

    bottle_mass: tuple[float, float] = (0.10, 0.20)
    water_mass: tuple[float, float] = (0.15, 0.35)
    slosh_stiffness: tuple[float, float] = (10.0, 40.0)
    slosh_damping: tuple[float, float] = (0.2, 0.8)
    band_stiffness: tuple[float, float] = (80.0, 160.0)
    band_rest_length: tuple[float, float] = (0.25, 0.35)
    push_force: tuple[float, float] = (10.0, 30.0)
    push_duration: tuple[float, float] = (0.2, 0.6)


#: per experiment: the :class:`DrawRanges` fields its arms ``1..N-1`` draw
DRAWN: dict[str, tuple[str, ...]] = {
    "vanilla": (),
    "inertial": ("bottle_mass", "water_mass", "slosh_stiffness", "slosh_damping"),
    "constraint": ("band_stiffness", "band_rest_length"),
    "human": ("push_force", "push_duration"),
    "noisy": (),
}

#: per experiment: what its arms ``1..N-1`` change, in words (for the report)
DESCRIPTION: dict[str, str] = {
    "vanilla": "the arm key only; friction is deterministic and there is no sensor noise, "
    "so every arm repeats arm 0",
    "inertial": "bottle and water mass, slosh stiffness and damping (MJX model fields, "
    "batched per arm)",
    "constraint": "band stiffness and rest length",
    "human": "push start inside the paper's windows (55-85 % of each goal segment), link "
    "(3-7), direction, size and duration",
    "noisy": "the sensor-noise stream (a fresh arm key); variance 0.1 rad^2 per reading",
}


class ArmDraws(NamedTuple):
    """The per-arm inputs of one scenario's cell, arm axis A first.

    Attributes:
        dist: the :class:`~maic_jax.plant.Disturbance` of each arm, leaves (A, ...).
        keys: (A, 2) the arms' PRNG keys (sensor noise).
        model: the plant's model with the drawn fields batched (A, ...), or None when the
            scenario draws no model field (the plant's own model is used).
        values: drawn quantity -> (A,) values (arm 0 nominal), for the tables.
    """

    dist: plant_lib.Disturbance
    keys: jax.Array
    model: mjx.Model | None
    values: dict[str, np.ndarray]


def check_ranges(ranges: DrawRanges) -> DrawRanges:
    """Validate ``ranges``: finite, ``0 <= low <= high`` (rest length and durations > 0).

    Args:
        ranges: the ranges.

    Returns:
        ``ranges``, unchanged.

    Raises:
        ValueError: naming the first bad range.
    """
    for name, r in ranges._asdict().items():
        lo, hi = (float(x) for x in r)
        positive = name in ("band_rest_length", "push_duration")
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi) or (positive and lo <= 0):
            raise ValueError(f"draw range {name} must satisfy 0 <= low <= high, got {r}")
    return ranges


def nominal_values(sc: scen.Scenario) -> dict[str, float]:
    """The nominal (arm 0) values of the quantities ``sc`` draws, from its definition.

    Args:
        sc: the scenario.

    Returns:
        quantity -> nominal value (an empty dict for vanilla and noisy).
    """
    out: dict[str, float] = {}
    if sc.bottle is not None:
        b = sc.bottle
        out |= dict(
            bottle_mass=b.bottle_mass,
            water_mass=b.water_mass,
            slosh_stiffness=b.stiffness,
            slosh_damping=b.damping,
        )
    if sc.band is not None:
        out |= dict(band_stiffness=sc.band.stiffness, band_rest_length=sc.band.rest_length)
    if sc.pushes is not None:
        out |= dict(push_force=tuple(sc.pushes.force_range), push_duration=sc.pushes.duration_range)
    return out


def arm_keys(sc: scen.Scenario, n_arms: int, seed: int) -> tuple[jax.Array, jax.Array]:
    """The arms' disturbance keys and arm keys, as :func:`maic_jax.experiments.prepare_group`.

    Args:
        sc: the scenario (its name picks the stream).
        n_arms: arms N.
        seed: the run's seed K.

    Returns:
        ``(dist_keys (N, 2), arm_keys (N, 2))``.
    """
    k = jax.random.fold_in(jax.random.PRNGKey(seed), scen.SCENARIO_IDS[sc.name])
    k_dist, k_arm = jax.random.split(k)
    return jax.random.split(k_dist, n_arms), jax.random.split(k_arm, n_arms)


def _uniform(key: jax.Array, name: str, r: tuple[float, float], dtype) -> jax.Array:
    return jax.random.uniform(jax.random.fold_in(key, _TAGS[name]), (), dtype, r[0], r[1])


def _bottle_ids(plant: plant_lib.Plant) -> tuple[int, int, np.ndarray, np.ndarray]:
    mj = plant.mj_model
    slide = np.asarray([mj.joint(f"water_{a}").id for a in "xyz"])
    return mj.body("bottle").id, mj.body("water").id, slide, np.asarray(mj.jnt_dofadr[slide])


def model_in_axes(model: mjx.Model) -> mjx.Model:
    """``in_axes`` of a model batched by :func:`draw_arms` for the bottle (fields 0).

    Args:
        model: the plant's model.

    Returns:
        A tree like ``model``: 0 for ``body_mass``, ``body_inertia``, ``jnt_stiffness``,
        ``dof_damping``, None elsewhere.
    """
    axes = jax.tree.map(lambda _: None, model)
    return axes.tree_replace(
        {"body_mass": 0, "body_inertia": 0, "jnt_stiffness": 0, "dof_damping": 0}
    )


def _bottle_model(plant: plant_lib.Plant, vals: dict[str, jax.Array]) -> mjx.Model:
    """The model with each arm's bottle (A arms): masses set, inertia scaled by
    ``m_drawn / m_nominal`` (same geometry), slide stiffness and damping set."""
    b_id, w_id, slide, slide_dof = _bottle_ids(plant)
    m = plant.model
    n = vals["bottle_mass"].shape[0]
    mass = jnp.broadcast_to(m.body_mass, (n,) + m.body_mass.shape)
    mass = mass.at[:, b_id].set(vals["bottle_mass"]).at[:, w_id].set(vals["water_mass"])
    inertia = jnp.broadcast_to(m.body_inertia, (n,) + m.body_inertia.shape)
    inertia = inertia.at[:, b_id].multiply((vals["bottle_mass"] / m.body_mass[b_id])[:, None])
    inertia = inertia.at[:, w_id].multiply((vals["water_mass"] / m.body_mass[w_id])[:, None])
    stiff = jnp.broadcast_to(m.jnt_stiffness, (n,) + m.jnt_stiffness.shape)
    stiff = stiff.at[:, slide].set(vals["slosh_stiffness"][:, None])
    damp = jnp.broadcast_to(m.dof_damping, (n,) + m.dof_damping.shape)
    damp = damp.at[:, slide_dof].set(vals["slosh_damping"][:, None])
    return m.tree_replace(
        {"body_mass": mass, "body_inertia": inertia, "jnt_stiffness": stiff, "dof_damping": damp}
    )


def draw_arms(
    sc: scen.Scenario,
    plant: plant_lib.Plant,
    n_arms: int,
    seed: int,
    ranges: DrawRanges = DrawRanges(),
) -> ArmDraws:
    """The N arms of scenario ``sc``'s cell: arm 0 nominal, arms 1..N-1 drawn (module doc).

    Args:
        sc: the scenario (its protocol as run, e.g. after :func:`maic_jax.scenarios.quick`).
        plant: its plant (:func:`maic_jax.scenarios.build_plant`).
        n_arms: arms N >= 1.
        seed: the run's seed K.
        ranges: the draw ranges.

    Returns:
        The :class:`ArmDraws`.
    """
    if n_arms < 1:
        raise ValueError(f"n_arms must be >= 1, got {n_arms}")
    check_ranges(ranges)
    dtype = plant.model.opt.timestep.dtype
    d_keys, a_keys = arm_keys(sc, n_arms, seed)
    drawn_sc = sc
    if sc.pushes is not None:
        drawn_sc = sc._replace(
            pushes=sc.pushes._replace(
                force_range=tuple(ranges.push_force), duration_range=tuple(ranges.push_duration)
            )
        )

    def sample(s, k):
        return scen.sample_disturbance(s, plant, k, dtype)

    dist = jax.vmap(lambda k: sample(sc, k))(d_keys[:1])  # arm 0: exactly the table's
    if n_arms > 1:
        rest = jax.vmap(lambda k: sample(drawn_sc, k))(d_keys[1:])
        dist = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), dist, rest)

    names = DRAWN.get(sc.name, ())
    scalar = [n for n in names if n in _TAGS]
    vals: dict[str, jax.Array] = {}
    if scalar:
        nominal = _nominal_model_values(sc, plant, dtype)
        for name in scalar:
            r = getattr(ranges, name)
            drawn = jax.vmap(lambda k, name=name, r=r: _uniform(k, name, r, dtype))(d_keys[1:])
            vals[name] = jnp.concatenate([nominal[name][None], drawn])
    model = None
    if sc.bottle is not None and "bottle_mass" in vals:
        model = _bottle_model(plant, vals)
    if "band_stiffness" in vals:
        dist = dist._replace(band_k=vals["band_stiffness"], band_rest=vals["band_rest_length"])

    values = {k: np.asarray(v) for k, v in vals.items()}
    if sc.pushes is not None:
        d = jax.tree.map(np.asarray, dist)
        link = {b: int(plant.mj_model.body(int(b)).name.removeprefix("link")) for b in
                np.unique(d.push_body)}  # fmt: skip
        for j in range(d.push_t0.shape[1]):
            values[f"push{j + 1}_t0"] = d.push_t0[:, j]
            values[f"push{j + 1}_duration"] = (d.push_t1 - d.push_t0)[:, j]
            values[f"push{j + 1}_force"] = np.linalg.norm(d.push_force[:, j], axis=-1)
            values[f"push{j + 1}_link"] = np.asarray([link[b] for b in d.push_body[:, j]])
    return ArmDraws(dist=dist, keys=a_keys, model=model, values=values)


def _nominal_model_values(sc: scen.Scenario, plant: plant_lib.Plant, dtype) -> dict[str, Any]:
    """Arm 0's values: read from the plant's model (bottle) and the scenario (band), so that
    arm 0 runs the nominal model bit for bit."""
    out: dict[str, Any] = {}
    if sc.bottle is not None:
        b_id, w_id, slide, slide_dof = _bottle_ids(plant)
        m = plant.model
        out |= dict(
            bottle_mass=m.body_mass[b_id],
            water_mass=m.body_mass[w_id],
            slosh_stiffness=m.jnt_stiffness[slide[0]],
            slosh_damping=m.dof_damping[slide_dof[0]],
        )
    if sc.band is not None:
        out |= dict(
            band_stiffness=jnp.asarray(sc.band.stiffness, dtype),
            band_rest_length=jnp.asarray(sc.band.rest_length, dtype),
        )
    return {k: jnp.asarray(v, dtype) for k, v in out.items()}
