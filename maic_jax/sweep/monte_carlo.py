"""Monte Carlo draws of scenario parameters: payload, band, pushes, noise, friction, model.

Each trial draws its world from its own key (:func:`maic_jax.sweep.problem.trial_keys`
without common noise), so trial ``i`` is the same world for every controller. The draws
are a disturbance per trial and a model batched in the fields of :func:`mc_model_in_axes`,
both passed to :func:`maic_jax.sweep.batch.evaluate`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from maic_jax import plant as plant_lib
from maic_jax import scenarios as scen
from maic_jax.sweep.problem import Problem, trial_keys


class MCRanges(NamedTuple):
    """Uniform ranges of the Monte Carlo scenario draws (SI units; (a, a) fixes a value).

    Payload (a plant with the bottle, :class:`maic_jax.scenarios.Bottle`): bottle and water
    mass (kg; inertia scaled with mass), slosh stiffness (N/m) and damping (N s/m) of the
    water's slide joints. Band: stiffness (N/m; 0 = no band). Pushes: one per goal
    segment, size (N), duration (s), start uniform in the scenario's push window, random
    link and direction. Joint noise std (rad). Friction scale (1 = Gaz et al.). Model
    mismatch: arm link masses and armature scaled by U[1 - s, 1 + s]
    (:func:`maic_jax.scenarios.randomize_model`; gravity compensation stays nominal).
    """

    bottle_mass: tuple[float, float] = (0.1, 0.3)
    water_mass: tuple[float, float] = (0.05, 0.5)
    slosh_stiffness: tuple[float, float] = (5.0, 50.0)
    slosh_damping: tuple[float, float] = (0.1, 1.0)
    band_k: tuple[float, float] = (0.0, 200.0)
    push_force: tuple[float, float] = (0.0, 40.0)
    push_duration: tuple[float, float] = (0.1, 0.8)
    noise_std: tuple[float, float] = (0.0, 0.05)
    friction: tuple[float, float] = (0.5, 1.5)
    mass_mismatch: float = 0.1
    armature_mismatch: float = 0.2


#: The scenario the Monte Carlo draws around: the paper's goals, the bottle on link 5,
#: the band and one push per segment (their sizes drawn per trial).
MC_SCENARIO = scen.Scenario(
    "monte-carlo", bottle=scen.Bottle(), band=scen.Band(), pushes=scen.Pushes()
)


def mc_model_in_axes(model: Any) -> Any:
    """``in_axes`` of a model batched by :func:`draw_scenarios` (mass, armature, slosh).

    Args:
        model: the plant's MJX model (its structure).

    Returns:
        The model-shaped ``in_axes`` pytree: 0 on masses, inertias, ``gravcomp``, armature,
        ``jnt_stiffness`` and ``dof_damping``, None elsewhere.
    """
    axes = scen.model_in_axes(model)
    return axes.tree_replace({"jnt_stiffness": 0, "dof_damping": 0})


def draw_scenarios(
    problem: Problem, ids: np.ndarray, ranges: MCRanges = MCRanges()
) -> tuple[plant_lib.Disturbance, Any, dict[str, np.ndarray]]:
    """Per-trial (disturbance, model, drawn values) from the trials' keys (deterministic).

    Args:
        problem: the problem (its scenario, plant and seed).
        ids: (n,) trial indices.
        ranges: the draws' ranges.

    Returns:
        ``(dist, model, drawn)``: the batched disturbance (arm axis n), the model batched in the
        fields of :func:`mc_model_in_axes`, and the drawn values, name -> (n,) numpy array.

    Raises:
        ValueError: a range that is not 0 <= low <= high.
    """
    for name, r in ranges._asdict().items():
        if isinstance(r, tuple) and not (np.all(np.isfinite(r)) and r[0] <= r[1] and r[0] >= 0):
            raise ValueError(f"Monte Carlo range {name} must be 0 <= low <= high, got {r}")
    k_dist, _ = trial_keys(problem._replace(common_noise=False), ids)
    sc, plant = problem.scenario, problem.plant
    mj = plant.mj_model
    dtype = plant.model.opt.timestep.dtype
    has_bottle = sc.bottle is not None
    if has_bottle:
        b_id, w_id = mj.body("bottle").id, mj.body("water").id
        slide = np.asarray([mj.joint(f"water_{a}").id for a in "xyz"])
        slide_dof = np.asarray([mj.jnt_dofadr[j] for j in slide])

    def one(key):
        ks = jax.random.split(key, 12)
        u = lambda k, r: jax.random.uniform(k, (), dtype, r[0], r[1])  # noqa: E731
        base = scen.sample_disturbance(sc, plant, ks[0], dtype)  # push timing, link, direction
        size = jax.random.uniform(ks[1], base.push_t0.shape, dtype, *ranges.push_force)
        dur = jax.random.uniform(ks[2], base.push_t0.shape, dtype, *ranges.push_duration)
        direction = base.push_force / jnp.maximum(
            jnp.linalg.norm(base.push_force, axis=-1, keepdims=True), 1e-12
        )
        vals = {
            "band_k": u(ks[3], ranges.band_k),
            "noise_std": u(ks[4], ranges.noise_std),
            "friction": u(ks[5], ranges.friction),
            "push_force_mean": jnp.mean(size),
        }
        dist = base._replace(
            band_k=vals["band_k"],
            noise_std=vals["noise_std"],
            friction=vals["friction"],
            push_force=size[:, None] * direction,
            push_t1=base.push_t0 + dur,
        )
        mism = scen.ModelMismatch(ranges.mass_mismatch, ranges.armature_mismatch)
        model = scen.randomize_model(plant.model, ks[6], mism)
        if has_bottle:
            bm, wm = u(ks[7], ranges.bottle_mass), u(ks[8], ranges.water_mass)
            stiff, damp = u(ks[9], ranges.slosh_stiffness), u(ks[10], ranges.slosh_damping)
            nominal = jnp.asarray(mj.body_mass, dtype)
            mass = model.body_mass.at[b_id].set(bm).at[w_id].set(wm)
            inertia = model.body_inertia.at[b_id].multiply(bm / nominal[b_id])
            inertia = inertia.at[w_id].multiply(wm / nominal[w_id])
            model = model.tree_replace(
                {
                    "body_mass": mass,
                    "body_inertia": inertia,
                    "jnt_stiffness": model.jnt_stiffness.at[slide].set(stiff),
                    "dof_damping": model.dof_damping.at[slide_dof].set(damp),
                }
            )
            vals.update(bottle_mass=bm, water_mass=wm, slosh_stiffness=stiff, slosh_damping=damp)
        vals["arm_mass_scale"] = jnp.sum(model.body_mass[1:8]) / jnp.sum(
            jnp.asarray(mj.body_mass[1:8], dtype)
        )
        return dist, model, vals

    dist, model, vals = jax.vmap(one)(k_dist)
    axes = mc_model_in_axes(plant.model)
    # keep only the batched model fields batched; the rest as the shared model
    model = jax.tree.map(
        lambda ax, batched, shared: batched if ax == 0 else shared,
        axes,
        model,
        plant.model,
        is_leaf=lambda x: x is None,
    )
    return dist, model, {k: np.asarray(v) for k, v in vals.items()}
