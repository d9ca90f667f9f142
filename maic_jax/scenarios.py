"""The paper's five experiments as data.

A :class:`Scenario` is a static description (Python numbers): the goal sequence, its
timing and the disturbance settings. :func:`build_plant` makes its plant (the inertial
experiment adds a bottle to link 5), :func:`sample_disturbance` draws the per-arm
:class:`~maic_jax.plant.Disturbance` (pushes are random, seeded). Model randomisation
for Monte Carlo is a function ``(model, key) -> model`` (:func:`randomize_model`).

Scenarios (each goal held ``hold_s``; phases: transient ``[0, transient_s)``, steady after):

- ``vanilla``: sequential reaching of the paper's goals 1, 2, 3, 4 from home = goal 4,
  20 s each (transient 0-10 s, steady 10-20 s), 80 s in all.
- ``inertial``: a half-full water bottle rigidly on link 5. The water is a point mass on
  three spring-damper slide joints inside the bottle, so the payload's inertia changes as
  the arm moves. Neither is gravity-compensated (the robot does not know them).
- ``constraint``: an elastic band link 1 -> link 7, tension ``min(k (L - L0)+, T_max)``.
- ``human``: one push per goal segment at a random time inside the window
  ``[push_window[0], push_window[1]] * hold_s`` of the segment; random link (3-7), random
  direction, size and duration, seeded.
- ``noisy``: additive Gaussian noise on every joint-position reading. The paper writes
  "covariance 0.1"; we read it literally as a per-joint variance of 0.1 rad^2 per 1 kHz
  sample (std 0.316 rad), configurable through ``noise_var``.

Friction (Gaz et al.) is on in every scenario by default (``friction=True``): the real
robot has it and the controllers' models do not.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from maic_jax import panda
from maic_jax import plant as plant_lib


class Bottle(NamedTuple):
    """A bottle on link 5 half full of water (SI units)."""

    bottle_mass: float = 0.15
    water_mass: float = 0.25
    pos: tuple[float, float, float] = (0.0, 0.06, -0.08)  # in link 5's frame
    stiffness: float = 20.0  # N/m per slide joint of the water
    damping: float = 0.4  # N s/m
    travel: float = 0.03  # m, water travel each way


#: MuJoCo's constraint solve of the bottle's plant: at most this many Newton iterations and
#: line-search steps. Its only rows are the water's six travel limits, which C MuJoCo's
#: Newton settles within three iterations, also at the corners of the reproduction's draw
#: ranges (lightest and heaviest water, softest and stiffest slosh), where three iterations
#: of four line-search steps give MuJoCo's default trajectory to 1e-16 (``tests/test_plant.py``
#: checks it). MuJoCo's defaults (100 and 50, tolerance 1e-8) cannot stop early in float32,
#: where the improvement never falls below 1e-8, and a batched ``while_loop`` runs until
#: its last arm stops, so every tick ran far more iterations for the same state; the
#: line search is a fixed-length scan, so each step it allows costs every tick.
#: ``bench/inertial_solver.py`` measures both settings and their trajectories' difference.
BOTTLE_SOLVER_ITERATIONS = 3
BOTTLE_SOLVER_LS_ITERATIONS = 4


class Band(NamedTuple):
    stiffness: float = 120.0  # N/m
    rest_length: float = 0.3  # m
    max_tension: float = 30.0  # N


class Pushes(NamedTuple):
    force_range: tuple[float, float] = (10.0, 30.0)  # N
    duration_range: tuple[float, float] = (0.2, 0.6)  # s
    window: tuple[float, float] = (0.55, 0.85)  # fraction of each goal segment
    bodies: tuple[str, ...] = ("link3", "link4", "link5", "link6", "link7")


class Scenario(NamedTuple):
    """One experiment: goals, timing and disturbance settings (Python numbers, static).

    Attributes:
        name: the experiment's name.
        goals: the joint goals (rad), reached in sequence, each held ``hold_s``.
        start: the start configuration (rad).
        hold_s: seconds each goal is held.
        transient_s: the first seconds of each hold that count as the transient phase.
        friction: Gaz et al. joint friction on.
        bottle: the payload on link 5 (``inertial``), or None.
        band: the elastic band (``constraint``), or None.
        pushes: the pushes (``human``), or None.
        noise_var: variance of the joint-position reading noise, rad^2 per sample.
    """

    name: str
    goals: tuple[tuple[float, ...], ...] = tuple(map(tuple, panda.GOALS))
    start: tuple[float, ...] = tuple(panda.HOME)
    hold_s: float = 20.0
    transient_s: float = 10.0
    friction: bool = True
    bottle: Bottle | None = None
    band: Band | None = None
    pushes: Pushes | None = None
    noise_var: float = 0.0

    @property
    def duration_s(self) -> float:
        return self.hold_s * len(self.goals)

    @property
    def goals_array(self) -> np.ndarray:
        return np.asarray(self.goals, dtype=float)

    def push_windows(self) -> np.ndarray:
        """(n_goals, 2) absolute push windows (s); empty when no pushes.

        Returns:
            (n_goals, 2) start and end of each goal's push window, s.
        """
        if self.pushes is None:
            return np.zeros((0, 2))
        k = np.arange(len(self.goals))[:, None]
        return (k + np.asarray(self.pushes.window)[None, :]) * self.hold_s


SCENARIOS: dict[str, Scenario] = {
    "vanilla": Scenario("vanilla"),
    "inertial": Scenario("inertial", bottle=Bottle()),
    "constraint": Scenario("constraint", band=Band()),
    "human": Scenario("human", pushes=Pushes()),
    "noisy": Scenario("noisy", noise_var=0.1),
}


#: stable ids for seeding each scenario's random stream
SCENARIO_IDS = {name: i for i, name in enumerate(SCENARIOS)}


def get(name: str, **overrides) -> Scenario:
    """A scenario by name, with fields overridden (e.g. ``hold_s=5``).

    Args:
        name: a key of :data:`SCENARIOS`.
        **overrides: Scenario fields to replace.

    Returns:
        The validated Scenario.

    Raises:
        ValueError: an unknown name or invalid fields (:func:`validate`).
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    sc = SCENARIOS[name]._replace(**overrides)
    validate(sc)
    return sc


def quick(sc: Scenario) -> Scenario:
    """The short protocol of ``--quick``: each goal held 5 s (transient 0-2.5 s).

    Args:
        sc: a scenario.

    Returns:
        ``sc`` with ``hold_s = 5`` and ``transient_s = 2.5``.
    """
    return sc._replace(hold_s=5.0, transient_s=2.5)


def validate(sc: Scenario) -> None:
    """Reject goals or a start outside the joint ranges, a bad hold or transient, or a
    negative noise variance.

    Args:
        sc: the scenario.

    Raises:
        ValueError: naming the field and the value.
    """
    panda.check_joint_goal(np.asarray(sc.goals), f"goals of scenario {sc.name}")
    panda.check_joint_goal(np.asarray(sc.start), f"start of scenario {sc.name}")
    if not (np.isfinite(sc.hold_s) and sc.hold_s > 0):
        raise ValueError(f"hold_s must be positive, got {sc.hold_s}")
    if not (0 < sc.transient_s <= sc.hold_s):
        raise ValueError(f"transient_s must lie in (0, hold_s], got {sc.transient_s}")
    if not (np.isfinite(sc.noise_var) and sc.noise_var >= 0):
        raise ValueError(f"noise_var must be >= 0, got {sc.noise_var}")


def _add_bottle(spec: mujoco.MjSpec, b: Bottle) -> None:
    link5 = spec.body("link5")
    bottle = link5.add_body(name="bottle", pos=list(b.pos), gravcomp=0.0)
    bottle.add_geom(
        name="bottle_geom",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.035, 0.09, 0],
        mass=b.bottle_mass,
        material="arm",
        contype=0,
        conaffinity=0,
    )
    water = bottle.add_body(name="water", pos=[0, 0, -0.03], gravcomp=0.0)
    for axis, name in (([1, 0, 0], "x"), ([0, 1, 0], "y"), ([0, 0, 1], "z")):
        water.add_joint(
            name=f"water_{name}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=axis,
            stiffness=b.stiffness,
            damping=b.damping,
            armature=0.0,
            range=[-b.travel, b.travel],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
    water.add_geom(
        name="water_geom",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[0.025, 0, 0],
        mass=b.water_mass,
        material="arm",
        contype=0,
        conaffinity=0,
    )


def build_mj_model(sc: Scenario) -> mujoco.MjModel:
    """The C model of a scenario (the bare Panda unless it carries a bottle).

    Args:
        sc: the scenario.

    Returns:
        The compiled C model (the bundled Panda, plus the bottle for ``inertial``).
    """
    if sc.bottle is None:
        return panda.mj_model()
    spec = panda.mj_spec()
    _add_bottle(spec, sc.bottle)
    mj_model = spec.compile()
    mj_model.opt.iterations = BOTTLE_SOLVER_ITERATIONS
    mj_model.opt.ls_iterations = BOTTLE_SOLVER_LS_ITERATIONS
    return mj_model


def build_plant(sc: Scenario, **removed: object) -> plant_lib.Plant:
    """The plant of a scenario (:func:`maic_jax.plant.make_plant` of its C model).

    Args:
        sc: the scenario.
        **removed: former plant options, refused with a TypeError that names them.

    Returns:
        The :class:`~maic_jax.plant.Plant`.
    """
    return plant_lib.make_plant(build_mj_model(sc), **removed)


def sample_disturbance(
    sc: Scenario, plant: plant_lib.Plant, key: jax.Array, dtype=jnp.float32
) -> plant_lib.Disturbance:
    """Per-arm disturbance parameters for scenario ``sc`` (pushes drawn from ``key``).

    Args:
        sc: the scenario.
        plant: its plant (body ids of the pushed links).
        key: this arm's PRNG key for the pushes.
        dtype: the float dtype of the fields.

    Returns:
        The arm's :class:`~maic_jax.plant.Disturbance` (one push slot per goal; vmap over keys for a
        batch).
    """
    n_goals = len(sc.goals)
    dist = plant_lib.no_disturbance(n_goals, dtype)
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    dist = dist._replace(
        friction=f(1.0 if sc.friction else 0.0), noise_std=f(np.sqrt(sc.noise_var))
    )
    if sc.band is not None:
        dist = dist._replace(
            band_k=f(sc.band.stiffness),
            band_rest=f(sc.band.rest_length),
            band_max=f(sc.band.max_tension),
        )
    if sc.pushes is not None:
        p = sc.pushes
        k_t, k_d, k_f, k_dir, k_b = jax.random.split(key, 5)
        win = jnp.asarray(sc.push_windows(), dtype)
        dur = jax.random.uniform(k_d, (n_goals,), dtype, *p.duration_range)
        # the whole push lies inside its window
        t0 = win[:, 0] + jax.random.uniform(k_t, (n_goals,), dtype) * jnp.maximum(
            win[:, 1] - win[:, 0] - dur, 0.0
        )
        size = jax.random.uniform(k_f, (n_goals,), dtype, *p.force_range)
        direction = jax.random.normal(k_dir, (n_goals, 3), dtype)
        direction = direction / jnp.linalg.norm(direction, axis=1, keepdims=True)
        ids = jnp.asarray([plant.mj_model.body(b).id for b in p.bodies], jnp.int32)
        body = ids[jax.random.randint(k_b, (n_goals,), 0, len(p.bodies))]
        dist = dist._replace(
            push_t0=t0, push_t1=t0 + dur, push_force=size[:, None] * direction, push_body=body
        )
    return dist


class ModelMismatch(NamedTuple):
    """Relative spreads for :func:`randomize_model` (uniform in [1 - s, 1 + s])."""

    mass: float = 0.1
    armature: float = 0.2


ARM_BODIES = tuple(range(1, 8))


def randomize_model(
    model: mjx.Model, key: jax.Array, mismatch: ModelMismatch | None = None
) -> mjx.Model:
    """Domain randomisation ``(model, key) -> model``: link masses and armature scaled.

    The robot's gravity compensation stays that of the nominal masses: ``gravcomp`` of an
    arm body becomes nominal / actual mass, so the compensated force is the nominal one.
    Use with ``jax.vmap(randomize_model, in_axes=(None, 0))`` and :func:`model_in_axes`.

    Args:
        model: the nominal MJX model.
        key: the PRNG key of this draw.
        mismatch: the relative spreads (default :class:`ModelMismatch`).

    Returns:
        The model with arm masses, inertias, ``gravcomp`` and armature replaced.
    """
    mismatch = ModelMismatch() if mismatch is None else mismatch
    k_m, k_a = jax.random.split(key)
    ids = jnp.asarray(ARM_BODIES)
    scale = 1.0 + mismatch.mass * jax.random.uniform(k_m, (len(ARM_BODIES),), minval=-1, maxval=1)
    scale = scale.astype(model.body_mass.dtype)
    mass = model.body_mass.at[ids].multiply(scale)
    inertia = model.body_inertia.at[ids].multiply(scale[:, None])
    gravcomp = model.body_gravcomp.at[ids].set(model.body_gravcomp[ids] / scale)
    arm = 1.0 + mismatch.armature * jax.random.uniform(
        k_a, (model.dof_armature.shape[0],), minval=-1, maxval=1
    )
    armature = model.dof_armature * arm.astype(model.dof_armature.dtype)
    return model.tree_replace(
        {
            "body_mass": mass,
            "body_inertia": inertia,
            "body_gravcomp": gravcomp,
            "dof_armature": armature,
        }
    )


def model_in_axes(model: mjx.Model) -> mjx.Model:
    """``in_axes`` for a model batched by :func:`randomize_model` (batched fields 0).

    Args:
        model: the MJX model (its structure).

    Returns:
        A model-shaped pytree: 0 on ``body_mass``, ``body_inertia``, ``body_gravcomp``,
        ``dof_armature``, None elsewhere.
    """
    axes = jax.tree.map(lambda _: None, model)
    return axes.tree_replace(
        {"body_mass": 0, "body_inertia": 0, "body_gravcomp": 0, "dof_armature": 0}
    )
