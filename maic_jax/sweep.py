"""Sweeps: many trials of the closed loop in one call, sharded, chunked and resumable.

The library side of ``sweeps/gain_search.py``, ``sweeps/monte_carlo.py`` and
``sweeps/learn_precisions.py`` (the scripts only parse arguments and plot).

Batching. A trial is one arm of the batched rollout (:func:`maic_jax.rollout.make_runner`):
a gain sweep carries the params on the arm axis (``params_in_axes=0``), a Monte Carlo the
disturbance and the model (``model_in_axes``). The arm axis is sharded over every visible
device: a 1-D :class:`jax.sharding.Mesh` named ``"batch"``, the batch padded to a multiple
of the device count (padding repeats the first trial and is dropped afterwards), the
shared arguments replicated. Several hosts join through :func:`init_distributed`
(``jax.distributed``); every process builds the same global arrays from the same trial
list, and process 0 alone writes files.

Chunks and resume (:func:`run_chunked`). Trials ``0 .. N-1`` are generated
deterministically from the sweep's description (space, method, seed), so a trial is its
index. They run in chunks of a fixed size; each finished chunk is appended to the CSV in one
write and ``fsync``-ed. A restarted sweep reads the CSV (a torn last line, from a kill
mid-write, is cut off), checks that the sidecar ``<csv>.meta.json`` describes the same
sweep, and runs only the trials not yet written, in the same order and the same padded
chunk shape, so the finished CSV is byte-identical to an uninterrupted run's.

Failures. An arm that diverged, left its joint range or commanded a non-finite torque, or
whose metrics are not finite, is ``failed`` (:func:`maic_jax.metrics.arm_metrics`); it stays
in the CSV (flagged) and is excluded from summaries and from the choice of the best trial.

Loss. The search objective is the mean squared joint goal error over the protocol::

    L = 1 / (7 T) sum_{t < T} sum_j (q_j(t) - q_goal,j(t))^2       (rad^2, T = n_steps)

read from the rollout's on-device sums (``loss`` column) or computed by
:func:`rollout_loss` for gradients.

Gradients (:func:`grad_search`). ``L`` is differentiated through the MJX closed loop
(controller, FCI torque clip and rate limit, mjx.step) with respect to the search
coordinates (log of log-scaled dimensions). Reverse mode cannot pass the ``while_loop`` of
MJX's constraint solver, and the solver dominates compile time; the only constraints of our
plant are the joint limits (contacts are off), which act only past a joint's range, where
the arm is flagged failed anyway (``over_limit``). The differentiable rollout therefore uses
the model with constraints disabled (:func:`differentiable_model`): the same dynamics, and
the same gradient, for every arm that stays inside its ranges; an arm that leaves them is
``failed`` and its step is skipped. Long horizons use truncated backpropagation: windows of
``window`` ticks, each under ``jax.checkpoint`` (memory: one carry per window plus one
window's ticks), and with ``truncate=True`` the gradient through the state is stopped at
window boundaries (the loss of a window then depends on the params only through that
window's ticks). ``mode="forward"`` uses forward mode (``jax.jacfwd``: the cost of about d
rollouts, no memory growth with the horizon, no truncation needed). Updates are optax's Adam after
global-norm clipping, skipped when the loss or gradient is not finite; coordinates are
projected back into the box.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, Float

from maic_jax import controllers as registry
from maic_jax import free_energy as fe
from maic_jax import metrics, rollout
from maic_jax import plant as plant_lib
from maic_jax import scenarios as scen
from maic_jax import search_space as ss
from maic_jax.types import Controller

PyTree = Any
BATCH = "batch"

# ---------------------------------------------------------------------------------------
# devices: sharding and several processes


def init_distributed(
    coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> bool:
    """Join a multi-process run through ``jax.distributed`` (returns True if joined).

    Arguments default to the environment: ``MAIC_COORDINATOR`` (host:port),
    ``MAIC_NUM_PROCESSES``, ``MAIC_PROCESS_ID``. With none set this is a no-op (one process).
    On CPU the cross-process collectives use gloo.
    """
    coordinator = coordinator or os.environ.get("MAIC_COORDINATOR")
    if not coordinator:
        return False
    num_processes = int(num_processes or os.environ["MAIC_NUM_PROCESSES"])
    process_id = int(process_id if process_id is not None else os.environ["MAIC_PROCESS_ID"])
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001  (option renamed or gone in a later jax: default then)
        pass
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
    return True


def is_writer() -> bool:
    """Only process 0 writes files."""
    return jax.process_index() == 0


def device_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh ``("batch",)`` over the given (default: all visible) devices."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH,))


def padded(n: int, multiple: int) -> int:
    """The smallest multiple of ``multiple`` that is >= n."""
    return -(-n // multiple) * multiple


def _global(x: np.ndarray, sharding: NamedSharding) -> jax.Array:
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def put_batch(tree: PyTree, mesh: Mesh, n_to: int) -> PyTree:
    """Pad every leaf's leading axis to ``n_to`` (repeating row 0) and shard it on ``batch``."""
    sh = NamedSharding(mesh, P(BATCH))

    def put(x):
        x = np.asarray(x)
        if x.shape[0] < n_to:
            pad = np.repeat(x[:1], n_to - x.shape[0], axis=0)
            x = np.concatenate([x, pad], axis=0)
        return _global(x, sh)

    return jax.tree.map(put, tree)


def put_shared(tree: PyTree, mesh: Mesh) -> PyTree:
    """Replicate every leaf over the mesh."""
    sh = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: _global(np.asarray(x), sh), tree)


def fetch(tree: PyTree) -> PyTree:
    """Global arrays -> numpy on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree.map(
            lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree
        )
    return jax.tree.map(np.asarray, jax.device_get(tree))


def _broadcast(x: np.ndarray) -> np.ndarray:
    if jax.process_count() == 1:
        return x
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(x))


# ---------------------------------------------------------------------------------------
# one sweep problem: a controller on a scenario protocol


class Problem(NamedTuple):
    """What a batch of trials of one controller on one protocol needs (static + data)."""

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

    Its arm limits are no constraint: a trial whose arm leaves its joint range fails and
    is held there (``stop_failed`` in :func:`runner_for`), as the Franka's reflex stops it,
    and the batch skips the constraint solve (``plant.make_plant``)."""
    key = (sc.bottle, jax.config.jax_enable_x64)
    if key not in _PLANTS:
        _PLANTS[key] = scen.build_plant(sc, limit_constraint=False)
    return _PLANTS[key]


def get_controller(controller: str | Controller) -> Controller:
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
    """A controller on a scenario's protocol (``quick``: 5 s per goal), seeded."""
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
    trials when ``common_noise``."""
    base = jax.random.PRNGKey(problem.seed)
    ids = np.asarray(ids)
    src = np.zeros_like(ids) if problem.common_noise else ids
    keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(base, i)))(jnp.asarray(src))
    return keys[:, 0], keys[:, 1]


def sample_dists(problem: Problem, dist_keys: Array) -> plant_lib.Disturbance:
    dtype = problem.plant.model.opt.timestep.dtype
    return jax.vmap(lambda k: scen.sample_disturbance(problem.scenario, problem.plant, k, dtype))(
        dist_keys
    )


_RUNNERS: dict[tuple, Callable] = {}


def runner_for(problem: Problem, params_axes: Any, model_batched: bool) -> Callable:
    """The compiled batched rollout of a problem (cached per structure). ``params_axes``:
    ``params_in_axes`` of :func:`maic_jax.rollout.make_runner` (None, 0 or per field)."""
    axes_key = (
        params_axes
        if params_axes in (None, 0)
        else tuple(jax.tree.leaves(params_axes, is_leaf=lambda x: x is None))
    )
    key = (problem.controller, id(problem.plant), problem.timing, axes_key, model_batched)
    if key not in _RUNNERS:
        _RUNNERS[key] = rollout.make_runner(
            problem.plant,
            problem.controller,
            problem.timing,
            params_in_axes=params_axes,
            model_in_axes=mc_model_in_axes(problem.plant.model) if model_batched else None,
            log=False,
            # failed arms are excluded from every statistic: holding them at rest keeps
            # them from slowing the batch's constraint solves (plant.step) and stands in
            # for the limit constraint plant_for leaves out
            stop_failed=True,
        )
    return _RUNNERS[key]


def params_axes(params: PyTree, batched_fields: Sequence[str]) -> PyTree:
    """``in_axes`` of params whose ``batched_fields`` carry the arm axis (others shared)."""
    return ss.replace(
        params,
        **{
            f: jax.tree.map(lambda _, f=f: 0 if f in batched_fields else None, getattr(params, f))
            for f in ss.fields(params)
        },
    )


def arm_table(acc: Mapping, flags: Mapping) -> dict[str, np.ndarray]:
    """Per-arm ``loss`` (mean squared joint goal error, the full protocol), the Table 1
    metrics of :func:`maic_jax.metrics.arm_metrics` and the raw flags."""
    g = {k: np.asarray(v, np.float64) for k, v in acc["goal"].items()}
    with np.errstate(invalid="ignore", divide="ignore"):
        loss = np.where(g["n"][:, 0] > 0, g["sq"][:, 0] / g["n"][:, 0], np.nan)
    with np.errstate(all="ignore"):  # failed arms' sums may be inf or NaN
        per = metrics.arm_metrics(acc, flags)
    failed = np.asarray(per.pop("failed"), bool) | ~np.isfinite(loss)
    out = {"loss": loss}
    # the errors this controller provides (sample counts do not depend on the values, so
    # the column set is the same in every chunk)
    provided = [e for e in rollout.ERRORS if np.any(np.asarray(acc[e]["n"])[:, 0] > 0)]
    out.update({k: v for k, v in per.items() if k.split("_")[0] in provided})
    out["n_bad_torque"] = np.asarray(flags["n_bad_torque"], np.int64)
    out["over_limit"] = np.asarray(flags["over_limit"], bool)
    out["diverged"] = np.asarray(flags["diverged"], bool)
    out["failed"] = failed
    return out


def evaluate(
    problem: Problem,
    ids: np.ndarray,
    *,
    params: PyTree | None = None,
    dists: plant_lib.Disturbance | None = None,
    model: Any = None,
    mesh: Mesh | None = None,
    batch_to: int | None = None,
    batched_fields: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Run trials ``ids``: ``params`` batched (n, ...) or the problem's base params;
    ``dists`` batched or drawn from the trials' keys; ``model`` batched in the fields of
    :func:`mc_model_in_axes` (Monte Carlo, :func:`draw_scenarios`) or the plant's.
    The arm axis is sharded over ``mesh`` (default: all devices) and padded to ``batch_to``
    (default: a multiple of the device count). ``batched_fields``: only these params
    fields carry the arm axis (e.g. the searched ones, from
    ``search_space.to_params(..., broadcast=False)``); default all. Returns
    :func:`arm_table`."""
    ids = np.asarray(ids)
    n = ids.size
    mesh = device_mesh() if mesh is None else mesh
    n_to = padded(max(n, batch_to or 0), mesh.size)
    k_dist, k_arm = trial_keys(problem, ids)
    dists = sample_dists(problem, k_dist) if dists is None else dists
    if params is None:
        axes, p = None, put_shared(problem.base_params, mesh)
    elif batched_fields is None:
        axes, p = 0, put_batch(params, mesh, n_to)
    else:
        axes = params_axes(params, batched_fields)
        p = jax.tree.map(
            lambda ax, x: put_batch(x, mesh, n_to) if ax == 0 else put_shared(x, mesh),
            axes,
            params,
            is_leaf=lambda x: x is None,
        )
    run = runner_for(problem, axes, model is not None)
    if model is None:
        m = _plant_model(problem, mesh)
    else:  # the fields of mc_model_in_axes batched, the rest shared
        m = jax.tree.map(
            lambda ax, x: put_batch(x, mesh, n_to) if ax == 0 else put_shared(x, mesh),
            mc_model_in_axes(problem.plant.model),
            model,
            is_leaf=lambda x: x is None,
        )
    res = run(
        p,
        put_batch(dists, mesh, n_to),
        put_batch(k_arm, mesh, n_to),
        m,
        put_shared(problem.goals, mesh),
        put_shared(problem.q0, mesh),
    )
    out = fetch({"acc": res.acc, "flags": res.flags})
    out = jax.tree.map(lambda x: x[:n], out)
    return arm_table(out["acc"], out["flags"])


def evaluate_experiments(
    controller: str | Controller,
    params: Mapping[str, PyTree],
    scenarios: Sequence[str] = tuple(scen.SCENARIOS),
    *,
    quick: bool = True,
    duration_s: float | None = None,
    n_arms: int = 1,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """Several param sets of one controller on the paper's experiments, per-arm tables.

    ``params``: label -> Params. Scenarios sharing a plant structure (all but the bottle's
    ``inertial``) and every param set run as one batch (one compilation per structure);
    arm ``a`` of a scenario sees the same seeded disturbance under every param set.
    Returns ``{label: {scenario: arm_table}}``.
    """
    ctrl = get_controller(controller)
    scs = [scen.get(s) for s in scenarios]
    scs = [scen.quick(s) for s in scs] if quick else scs
    groups: dict[Any, list] = {}
    for sc in scs:
        groups.setdefault(sc.bottle, []).append(sc)
    labels = list(params)
    out: dict = {lab: {} for lab in labels}
    for group in groups.values():
        pb = make_problem(ctrl, group[0], duration_s=duration_s, seed=seed)
        dists, keys, plist = [], [], []
        for sc in group:
            k = jax.random.fold_in(jax.random.PRNGKey(seed), scen.SCENARIO_IDS[sc.name])
            kd, ka = jax.random.split(k)
            sub = pb._replace(scenario=sc)
            d = sample_dists(sub, jax.random.split(kd, n_arms))
            for lab in labels:
                dists.append(d)
                keys.append(jax.random.split(ka, n_arms))
                plist.append(
                    jax.tree.map(lambda x: np.broadcast_to(x, (n_arms,) + np.shape(x)), params[lab])
                )
        cat = lambda *x: np.concatenate([np.asarray(v) for v in x])  # noqa: E731
        dist, key, p = jax.tree.map(cat, *dists), cat(*keys), jax.tree.map(cat, *plist)
        pb = pb._replace(base_params=jax.tree.map(lambda x: x[0], p))
        res = _run_arms(pb, p, dist, key)
        i = 0
        for sc in group:
            for lab in labels:
                out[lab][sc.name] = {k: v[i : i + n_arms] for k, v in res.items()}
                i += n_arms
    return out


def _plant_model(problem: Problem, mesh) -> Any:
    """The runner's ``model`` for the plant's own: None (folded into the compiled rollout,
    the CPU's default) or the model replicated on the mesh (passed, the GPU's; attempt 21
    in docs/performance.md)."""
    model = rollout.model_arg(problem.plant)
    return None if model is None else put_shared(model, mesh)


def _run_arms(problem: Problem, params: PyTree, dists, keys) -> dict[str, np.ndarray]:
    mesh = device_mesh()
    n = np.asarray(keys).shape[0]
    n_to = padded(n, mesh.size)
    run = runner_for(problem, 0, False)
    res = run(
        put_batch(params, mesh, n_to),
        put_batch(dists, mesh, n_to),
        put_batch(keys, mesh, n_to),
        _plant_model(problem, mesh),
        put_shared(problem.goals, mesh),
        put_shared(problem.q0, mesh),
    )
    keep = {"acc": res.acc, "flags": res.flags}
    if isinstance(res.final_ctrl, OnlineState):  # the learned variances at the end
        keep["learned"] = {f: jnp.exp(-v) for f, v in res.final_ctrl.log_prec.items()}
    out = jax.tree.map(lambda x: x[:n], fetch(keep))
    table = arm_table(out["acc"], out["flags"])
    table.update({f"learned_{f}": v for f, v in out.get("learned", {}).items()})
    return table


# ---------------------------------------------------------------------------------------
# Monte Carlo draws of scenario parameters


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
    """``in_axes`` of a model batched by :func:`draw_scenarios` (mass, armature, slosh)."""
    axes = scen.model_in_axes(model)
    return axes.tree_replace({"jnt_stiffness": 0, "dof_damping": 0})


def draw_scenarios(
    problem: Problem, ids: np.ndarray, ranges: MCRanges = MCRanges()
) -> tuple[plant_lib.Disturbance, Any, dict[str, np.ndarray]]:
    """Per-trial (disturbance, model, drawn values) from the trials' keys (deterministic)."""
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


# ---------------------------------------------------------------------------------------
# chunked, resumable CSV


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def meta_digest(meta: Mapping) -> str:
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:16]


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """A sweep CSV as columns (numbers parsed; a torn last line ignored)."""
    header, rows = _read_rows(Path(path))
    if header is None:
        return {}
    cols = list(zip(*rows, strict=True)) if rows else [()] * len(header)
    out = {}
    for name, col in zip(header, cols, strict=True):
        out[name] = np.asarray([float(x) for x in col]) if col else np.zeros((0,))
    if "trial" in out:
        out["trial"] = out["trial"].astype(np.int64)
    if "failed" in out:
        out["failed"] = out["failed"].astype(bool)
    return out


def _read_rows(path: Path) -> tuple[list[str] | None, list[list[str]]]:
    if not path.exists():
        return None, []
    text = path.read_text()
    complete = text[: text.rfind("\n") + 1] if "\n" in text else ""
    lines = list(csv.reader(io.StringIO(complete)))
    if not lines:
        return None, []
    return lines[0], [r for r in lines[1:] if r]


def _truncate_torn(path: Path) -> None:
    """Cut a partially written last line (a kill during a write)."""
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(path, "r+b") as f:
            f.truncate(end)


def run_chunked(
    path: str | Path,
    n_trials: int,
    chunk: int,
    eval_chunk: Callable[[np.ndarray], Mapping[str, np.ndarray]],
    meta: Mapping,
    *,
    fresh: bool = False,
    progress: bool = True,
    on_chunk: Callable[[int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Run trials ``0 .. n_trials - 1`` in chunks, appending each chunk's rows to ``path``.

    ``eval_chunk(ids) -> {column: (len(ids),) array}`` (the trial inputs and outputs; the
    column set must not change between chunks). Resumes from the trials already in the
    file when its ``<path>.meta.json`` matches ``meta``; ``fresh=True`` starts over.
    ``on_chunk(k)`` is called after chunk k is on disk. Returns the whole CSV's columns.
    """
    if chunk < 1:
        raise ValueError(f"chunk size must be >= 1, got {chunk}")
    path = Path(path)
    meta_path = Path(str(path) + ".meta.json")
    digest = meta_digest(meta)
    done = np.zeros(n_trials, bool)
    if is_writer():
        path.parent.mkdir(parents=True, exist_ok=True)
        if fresh:
            for p in (path, meta_path):
                if p.exists():
                    p.unlink()
        if path.exists():
            old = json.loads(meta_path.read_text()) if meta_path.exists() else {}
            if old.get("digest") != digest:
                raise ValueError(
                    f"{path} holds a different sweep (its {meta_path.name} does not match); "
                    "choose another output or pass --fresh"
                )
            _truncate_torn(path)
            header, rows = _read_rows(path)
            if header is not None and header[0] == "trial":
                ids = np.asarray([int(r[0]) for r in rows], np.int64)
                done[ids[ids < n_trials]] = True
        else:
            meta_path.write_text(json.dumps({"digest": digest, **meta}, indent=2, default=str))
    done = _broadcast(done.astype(np.int32)).astype(bool)
    todo = np.flatnonzero(~done)
    chunks = [todo[i : i + chunk] for i in range(0, todo.size, chunk)]
    bar = None
    if progress and chunks and is_writer():
        from tqdm import tqdm

        bar = tqdm(total=n_trials, initial=int(done.sum()), unit="trial", leave=False)
    header = _read_rows(path)[0] if is_writer() else None
    for k, ids in enumerate(chunks):
        cols = dict(eval_chunk(ids))
        names = ["trial"] + [c for c in cols if c != "trial"]
        if is_writer():
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            if header is None:
                w.writerow(names)
            elif header != names:
                raise ValueError(f"{path}: columns changed between chunks ({header} vs {names})")
            for i, t in enumerate(ids):
                w.writerow([str(int(t))] + [_fmt(np.asarray(cols[c])[i]) for c in names[1:]])
            with open(path, "a") as f:
                f.write(buf.getvalue())
                f.flush()
                os.fsync(f.fileno())
            header = names
        if bar is not None:
            bar.update(ids.size)
        if on_chunk is not None:
            on_chunk(k)
    if bar is not None:
        bar.close()
    return read_csv(path) if is_writer() else {}


# ---------------------------------------------------------------------------------------
# summaries


def summary(table: Mapping[str, np.ndarray], keys: Sequence[str] | None = None) -> dict:
    """Statistics of the arms that did not fail: n, n_failed, success rate, and per metric
    mean / std / quantiles (None when no arm succeeded: never NaN from a failed arm)."""
    failed = np.asarray(table["failed"], bool)
    ok = ~failed
    out: dict[str, Any] = {
        "n": int(failed.size),
        "n_failed": int(failed.sum()),
        "success_rate": float(ok.mean()) if failed.size else None,
    }
    keys = (
        [k for k in table if k.startswith(("goal_", "perception_", "ee_", "loss"))]
        if (keys is None)
        else keys
    )
    for k in keys:
        if k not in table:
            continue
        v = np.asarray(table[k], np.float64)[ok]
        v = v[np.isfinite(v)]
        if v.size == 0:
            out[k] = None
            continue
        q = np.quantile(v, [0.05, 0.5, 0.95])
        out[k] = {
            "mean": float(v.mean()),
            "std": float(v.std()),
            "p05": float(q[0]),
            "median": float(q[1]),
            "p95": float(q[2]),
        }
    return out


def best_trial(table: Mapping[str, np.ndarray], key: str = "loss") -> int:
    """Row index of the best (lowest ``key``) trial that did not fail."""
    v = np.where(np.asarray(table["failed"], bool), np.inf, np.asarray(table[key], np.float64))
    v = np.where(np.isfinite(v), v, np.inf)
    if not np.any(np.isfinite(v)):
        raise ValueError("every trial failed; no best parameters (widen or move the range)")
    return int(np.argmin(v))


# ---------------------------------------------------------------------------------------
# params files (the CLI's and the table's --params FILE)


def _jsonable(x) -> Any:
    a = np.asarray(x)
    return a.item() if a.ndim == 0 else a.tolist()


def save_params(path: str | Path, controller: str, params: PyTree, **info: Any) -> None:
    """Write ``{"controller": name, "params": {field: value}, ...info}`` as JSON (numeric
    array fields only: a nested field such as a learned sense's model keeps its default)."""
    doc = {
        "controller": controller,
        "params": {f: _jsonable(v) for f, v in ss.array_fields(params).items()},
        **info,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(metrics.to_json(doc) + "\n")


def load_params(path: str | Path, controller: str | Controller) -> PyTree:
    """Params of ``controller`` from a file of :func:`save_params` (validated).

    Fields missing from the file keep their defaults; a file for another controller or a
    field the controller does not have is a ValueError.
    """
    ctrl = get_controller(controller)
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read params file {path}: {e}") from None
    if not isinstance(doc, dict) or "params" not in doc:
        raise ValueError(f"{path}: not a params file (needs 'controller' and 'params')")
    if doc.get("controller") != ctrl.name:
        raise ValueError(f"{path} holds params of {doc.get('controller')!r}, not {ctrl.name!r}")
    base = ctrl.default_params()
    names = ss.fields(base)
    unknown = [k for k in doc["params"] if k not in names]
    if unknown:
        raise ValueError(f"{path}: {ctrl.name} has no parameters {unknown}; fields: {names}")
    vals = {
        k: jnp.asarray(v, dtype=np.asarray(getattr(base, k)).dtype)
        for k, v in doc["params"].items()
    }
    p = ss.replace(base, **vals)
    return ctrl.validate(p) if ctrl.validate is not None else p


# ---------------------------------------------------------------------------------------
# gradients through the closed loop


def differentiable_model(model: Any) -> Any:
    """The model with constraints (our joint limits) disabled: no solver ``while_loop``."""
    from mujoco import mjx

    flags = model.opt.disableflags | mjx.DisableBit.CONSTRAINT
    return model.replace(opt=model.opt.replace(disableflags=flags))


def rollout_loss(
    problem: Problem,
    params: PyTree,
    dist: plant_lib.Disturbance,
    key: Array,
    model: Any,
    *,
    window: int = 1000,
    truncate: bool = False,
) -> tuple[Float[Array, ""], Array]:
    """(L, failed) of one arm: L the mean squared joint goal error over ``problem.timing``.

    The same closed loop as :func:`maic_jax.rollout.simulate` (observe, goal of the
    segment, controller step, plant step; a controller's ``slow_step`` every
    ``slow_every`` ticks), written as windows of ``window`` ticks under ``jax.checkpoint``
    so reverse mode keeps one carry per window. ``truncate``: stop the gradient through the
    carried state at window boundaries (truncated backpropagation through time).
    """
    ctrl, tm = problem.controller, problem.timing
    senses = tuple(s for s in ctrl.senses if s != "image")
    n_goals = problem.goals.q.shape[0]
    slow = max(ctrl.slow_every, 1)
    window = max(slow, window - window % slow)
    n_windows, rest = divmod(tm.n_steps, window)

    def goal_at(tick):
        seg = jnp.minimum(tick // tm.hold_steps, n_goals - 1)
        return jax.tree.map(lambda g: g[seg], problem.goals)

    def tick(c, _):
        ps, cs, s = c
        obs = plant_lib.observe(dist, ps, senses)
        goal = goal_at(ps.tick)
        cs, tau = ctrl.step(params, cs, obs, goal)
        q_true, _ = plant_lib.true_state(ps)
        s = s + jnp.sum((q_true - goal.q) ** 2)
        return (plant_lib.step(problem.plant, model, dist, ps, tau), cs, s), None

    def block(c, _):
        ps, cs, s = c
        if ctrl.slow_step is not None:
            cs = ctrl.slow_step(params, cs, plant_lib.observe(dist, ps, senses), goal_at(ps.tick))
        return jax.lax.scan(tick, (ps, cs, s), None, length=slow)[0], None

    def run_ticks(c, n):
        return jax.lax.scan(block, c, None, length=n // slow)[0]

    @jax.checkpoint
    def one_window(c):
        return run_ticks(c, window)

    def outer(c, _):
        c = one_window(c)
        if truncate:
            c = (jax.lax.stop_gradient(c[0]), jax.lax.stop_gradient(c[1]), c[2])
        return c, None

    ps = plant_lib.init(problem.plant, model, problem.q0, key)
    cs = ctrl.init(params, plant_lib.observe(dist, ps, senses))
    dtype = problem.q0.dtype
    c = (ps, cs, jnp.zeros((), dtype))
    c = jax.lax.scan(outer, c, None, length=n_windows)[0]
    if rest:
        c = run_ticks(c, rest)
    ps, _, s = c
    loss = s / (tm.n_steps * problem.q0.shape[0])
    failed = ps.diverged | ps.over_limit | (ps.n_bad_torque > 0) | ~jnp.isfinite(loss)
    return loss, failed


def make_coord_loss(
    problem: Problem,
    space: ss.Space,
    *,
    n_arms: int = 1,
    window: int = 1000,
    truncate: bool = False,
    mode: str = "reverse",
) -> Callable[[Array], tuple[Array, Array, Array]]:
    """A jitted ``theta -> (L, dL/dtheta, failed)`` over ``n_arms`` seeded arms (mean L).

    ``theta`` (d,) are the search coordinates of :func:`maic_jax.search_space.to_coords`
    (log of log-scaled dimensions); ``mode`` ``"reverse"`` (grad) or ``"forward"`` (jacfwd),
    both on :func:`differentiable_model`.
    """
    if mode not in ("reverse", "forward"):
        raise ValueError(f"gradient mode must be 'reverse' or 'forward', got {mode!r}")
    ids = np.arange(n_arms)
    k_dist, k_arm = trial_keys(problem._replace(common_noise=False), ids)
    dists = sample_dists(problem, k_dist)
    model = differentiable_model(problem.plant.model)
    base = problem.base_params
    is_log = jnp.asarray([d.log for d in space])

    def params_of(theta):
        vals = jnp.where(is_log, jnp.exp(theta), theta)
        fields = {}
        for j, d in enumerate(space):
            b = jnp.asarray(getattr(base, d.name))
            fields[d.name] = (
                vals[j] * b if d.mode == "scale" else jnp.broadcast_to(vals[j], b.shape)
            ).astype(b.dtype)  # noqa: E501
        return ss.replace(base, **fields)

    def mean_loss(theta):
        p = params_of(theta)
        loss, failed = jax.vmap(
            lambda d, k: rollout_loss(problem, p, d, k, model, window=window, truncate=truncate)
        )(dists, k_arm)
        return jnp.mean(loss), jnp.any(failed)

    if mode == "reverse":
        vg = jax.value_and_grad(mean_loss, has_aux=True)

        def f(theta):
            (loss, failed), g = vg(theta)
            return loss, g, failed

    else:

        def with_aux(theta):
            loss, failed = mean_loss(theta)
            return loss, (loss, failed)

        def f(theta):
            g, (loss, failed) = jax.jacfwd(with_aux, has_aux=True)(theta)
            return loss, g, failed

    return jax.jit(f)


class GradStep(NamedTuple):
    it: int
    values: np.ndarray  # (d,) search values
    loss: float
    grad_norm: float
    failed: bool


def grad_search(
    problem: Problem,
    space: ss.Space,
    init_values: np.ndarray,
    *,
    steps: int = 20,
    lr: float = 0.05,
    clip: float = 1.0,
    n_arms: int = 1,
    window: int = 1000,
    truncate: bool = False,
    mode: str = "reverse",
    callback: Callable[[GradStep], None] | None = None,
) -> list[GradStep]:
    """Adam on the search coordinates after global-norm clipping (optax), projected into
    the box. A step that lands on a failed arm (or a non-finite loss or gradient) goes back
    to the last good point and halves the step size from then on. Returns every iterate
    (the last one has no update after it)."""
    import optax

    f = make_coord_loss(problem, space, n_arms=n_arms, window=window, truncate=truncate, mode=mode)
    lo, hi = (jnp.asarray(b) for b in ss.coord_bounds(space))
    opt = optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr)), max_consecutive_errors=5
    )
    theta = jnp.asarray(ss.to_coords(space, np.asarray(init_values)[None])[0])
    theta = jnp.clip(theta, lo, hi)
    state = opt.init(theta)
    is_log = np.array([d.log for d in space])
    out = []
    good, scale = None, 1.0
    for it in range(steps + 1):
        loss, g, failed = f(theta)
        th = np.asarray(theta)
        rec = GradStep(
            it,
            np.where(is_log, np.exp(th), th),
            float(loss),
            float(jnp.linalg.norm(g)),
            bool(failed),
        )
        out.append(rec)
        if callback is not None:
            callback(rec)
        if it == steps:
            break
        ok = not failed and np.isfinite(rec.loss) and np.all(np.isfinite(np.asarray(g)))
        if ok:
            good = (theta, state, g)
        elif good is not None:
            # the step left the region where the arm succeeds: back to the last good point
            # with half the step (a failed arm's loss gives no usable direction)
            theta, state, g = good
            scale *= 0.5
        else:
            g = jnp.full_like(g, jnp.nan)  # the start failed: apply_if_finite skips
        upd, state = opt.update(g, state, theta)
        upd = scale * upd  # theta is one (d,) array
        theta = jnp.clip(optax.apply_updates(theta, upd), lo, hi)
    return out


# ---------------------------------------------------------------------------------------
# learned precisions (a): online descent of F in the log-precisions


class OnlineState(NamedTuple):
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

    With lambda_m = log Pi_m = -log Sigma_m per component, F (eq:flaplace, with its
    1/2 log|Sigma_m| terms) gives per component::

        dF/dlambda_m = 1/2 (Pi_m eps_m^2 - 1),       lambda_m <- lambda_m - dt rate dF/dlambda_m

    (``jax.grad`` of :func:`maic_jax.free_energy.free_energy` at the updated belief), so
    Sigma_m tracks the mean of eps_m^2: without the log-determinant F would be minimised by
    Sigma -> infinity. Variances are kept in ``bounds``. The controller's module must expose
    ``model(params)`` (or ``model(params, mu_prev)`` with ``State.mu_prev``) returning its
    free-energy terms and a ``State.mu`` belief (the AIC and uAIC do). Params are the inner
    controller's; the learned variances are in the readout (``var_<field>``) and the state.
    """
    import importlib
    import inspect

    ctrl = get_controller(controller)
    mod = importlib.import_module(registry.REGISTRY[ctrl.name][0])
    if not hasattr(mod, "model"):
        raise ValueError(f"{ctrl.name}: online precisions need the module's model(params)")
    two_args = len(inspect.signature(mod.model).parameters) == 2
    base = ctrl.default_params()
    names = (
        tuple(fields)
        if fields is not None
        else tuple(f for f in ss.fields(base) if f.startswith("var_"))
    )
    for f in names:
        if f not in ss.fields(base):
            raise ValueError(f"{ctrl.name} has no parameter {f!r}")
    if rate < 0:
        raise ValueError(f"precision learning rate must be >= 0, got {rate}")
    lo, hi = -np.log(bounds[1]), -np.log(bounds[0])

    def with_vars(params, log_prec):
        return params._replace(**{f: jnp.exp(-log_prec[f]) for f in names})

    def init(params, obs):
        ref = jnp.zeros_like(obs.q)
        lp = {
            f: -jnp.log(jnp.broadcast_to(jnp.asarray(getattr(params, f)), ref.shape)) for f in names
        }
        return OnlineState(ctrl.init(params, obs), lp)

    def step(params, state, obs, goal):
        p = with_vars(params, state.log_prec)
        inner, tau = ctrl.step(p, state.inner, obs, goal)
        x = {"q": obs.q, "dq": obs.dq}

        def free(lp):
            pp = with_vars(params, lp)
            mods, priors = mod.model(pp, inner.mu_prev) if two_args else mod.model(pp)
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

    return ctrl._replace(name=f"{ctrl.name}+online-prec", init=init, step=step, readout=readout)


__all__ = [
    "GradStep",
    "MCRanges",
    "MC_SCENARIO",
    "OnlineState",
    "Problem",
    "arm_table",
    "best_trial",
    "device_mesh",
    "differentiable_model",
    "draw_scenarios",
    "evaluate",
    "evaluate_experiments",
    "fetch",
    "grad_search",
    "init_distributed",
    "is_writer",
    "load_params",
    "make_coord_loss",
    "make_problem",
    "mc_model_in_axes",
    "online_precisions",
    "params_axes",
    "plant_for",
    "put_batch",
    "put_shared",
    "read_csv",
    "rollout_loss",
    "run_chunked",
    "sample_dists",
    "save_params",
    "summary",
    "trial_keys",
]


def run_script(prog: str, main: Callable[[], int]) -> None:
    """Entry point of a ``sweeps/`` script: bad input (``ValueError``) ends as one line
    ``<prog>: error: ...`` on stderr and exit status 2, before or during the work."""
    import sys

    try:
        sys.exit(main())
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        sys.exit(2)
