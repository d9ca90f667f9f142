"""Run controllers on the paper's experiments and collect Table 1 metrics and curves.

Scenarios that share a plant structure and timing (all but ``inertial``, whose bottle adds
degrees of freedom) run as one batch: their differences are per-arm data
(:class:`~maic_jax.plant.Disturbance`), so one compiled rollout serves them all. A table of
C controllers therefore costs 2 C compilations, not 5 C.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from maic_jax import controllers as registry
from maic_jax import metrics, plots, rollout
from maic_jax import scenarios as scen


class TableResult(NamedTuple):
    results: dict[str, dict[str, dict[str, float]]]  # controller -> scenario -> aggregate
    rows: list[dict[str, Any]]  # per-arm rows (CSV)
    curves: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]  # scenario -> controller
    seconds: dict[str, float]  # controller -> its tracing + compile + run time
    # scenario -> controller -> (t (n,), observed (n, S, S), predicted (n, S, S)): arm 0 of
    # each image controller, for the paper's strip of predicted images along a trajectory
    strips: dict[str, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]] | None = None


def _camera_for(controller, plant):
    if "image" not in controller.senses:
        return None
    from maic_jax.senses import camera as camera_lib

    return camera_lib.make_camera(plant.mj_model)


def image_strip(camera_batch: Callable, params, logs: Mapping, n: int = 8):
    """(t, observed, predicted) at ``n`` log ticks of arm 0: the camera image of the true
    pose (``camera_batch``: (n, 7) -> (n, S, S)) and the belief's decoded image g_v(z) (the
    controller logs its latent ``z``)."""
    t = np.asarray(logs["t"])[0]
    idx = np.linspace(0, t.size - 1, n).round().astype(int)
    q = jnp.asarray(np.asarray(logs["q"])[0, idx])
    z = jnp.asarray(np.asarray(logs["z"])[0, idx])
    observed = camera_batch(q)
    predicted = _decode_batch()(params, z)
    return t[idx], np.asarray(observed), np.asarray(predicted)


@functools.cache
def _decode_batch():
    """g_v over a batch of latents, jitted once for the process."""
    from maic_jax.controllers import maic_vae

    return jax.jit(jax.vmap(maic_vae.predicted_image, in_axes=(None, 0)))


def _group(scs: Sequence[scen.Scenario]) -> list[list[scen.Scenario]]:
    groups: dict[tuple, list[scen.Scenario]] = {}
    for sc in scs:
        key = (sc.bottle, sc.goals, sc.start, sc.hold_s, sc.transient_s)
        groups.setdefault(key, []).append(sc)
    return list(groups.values())


class PreparedGroup(NamedTuple):
    """A group's batched rollout, traced and lowered, with its arguments (not yet compiled)."""

    controller: Any
    params: Any
    scenarios: tuple
    n_arms: int
    lowered: Any  # jax.stages.Lowered
    args: tuple
    camera: Callable | None
    log: bool


def prepare_group(
    controller,
    params,
    scs: Sequence[scen.Scenario],
    *,
    n_arms: int,
    seed: int,
    duration_s: float | None,
    log: bool = True,
) -> PreparedGroup:
    """Build the plant, per-arm disturbances and keys of scenarios of one plant structure,
    and lower their one batched rollout (tracing only; :func:`run_table` compiles it)."""
    plant = scen.build_plant(scs[0])
    dtype = plant.model.opt.timestep.dtype
    camera = _camera_for(controller, plant)
    tm = rollout.timing(scs[0], plant.dt, duration_s, block=controller.slow_every)
    dists, keys = [], []
    for sc in scs:
        # per scenario its own seeded stream, independent of the grouping
        k = jax.random.fold_in(jax.random.PRNGKey(seed), scen.SCENARIO_IDS[sc.name])
        k_dist, k_arm = jax.random.split(k)
        dists.append(
            jax.vmap(lambda kk, sc=sc: scen.sample_disturbance(sc, plant, kk, dtype))(
                jax.random.split(k_dist, n_arms)
            )
        )
        keys.append(jax.random.split(k_arm, n_arms))
    dist = jax.tree.map(lambda *x: jnp.concatenate(x), *dists)
    key = jnp.concatenate(keys)
    goals = rollout.make_goals(scs[0], controller.senses, dtype, camera)
    runner = rollout.make_runner(plant, controller, tm, camera=camera, log=log)
    # the plant's model: folded in on a CPU, passed on a GPU (rollout.model_arg)
    args = (params, dist, key, rollout.model_arg(plant), goals, jnp.asarray(scs[0].start, dtype))
    return PreparedGroup(
        controller, params, tuple(scs), n_arms, runner.lower(*args), args, camera, log
    )


def finish_group(prep: PreparedGroup, compiled) -> dict:
    """Run a prepared group with its compiled rollout (``prep.lowered.compile()``).

    Returns {scenario name: (per-arm metrics, logs or None, image strip or None)}; the strip
    (:func:`image_strip`) for controllers that see images and log their latent.
    """
    res = compiled(*prep.args)
    res = jax.device_get(res._replace(final_ctrl=None))
    strips = prep.camera is not None and prep.log and "z" in res.logs
    camera_batch = jax.jit(jax.vmap(prep.camera)) if strips else None  # compiled once per group
    out = {}
    n_arms = prep.n_arms
    for i, sc in enumerate(prep.scenarios):
        sl = slice(i * n_arms, (i + 1) * n_arms)
        pick = lambda tree, sl=sl: jax.tree.map(lambda x: np.asarray(x)[sl], tree)  # noqa: E731
        per_arm = metrics.arm_metrics(pick(res.acc), pick(res.flags))
        logs = pick(res.logs) if prep.log else None
        strip = image_strip(camera_batch, prep.params, logs) if strips else None
        out[sc.name] = (per_arm, logs, strip)
    return out


def run_table(
    controller_names: Sequence[str],
    scenario_names: Sequence[str],
    *,
    quick: bool = False,
    n_arms: int = 1,
    seed: int = 0,
    duration_s: float | None = None,
    params: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    overrides: Mapping[str, Any] | None = None,
    workers: int = 2,
) -> TableResult:
    """Every controller on every scenario (metrics aggregated over ``n_arms`` seeded arms).

    ``overrides``: Scenario fields replaced in every scenario (e.g. a single held goal).
    ``workers``: rollouts built (traced, compiled) and run at once in background threads;
    1 runs them one after the other. The results do not depend on it. ``seconds`` per
    controller sums its tracing, compiles and runs, so with overlapping jobs they add up to
    more than the wall time.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    scs = [scen.get(s, **(overrides or {})) for s in scenario_names]
    if quick:
        scs = [scen.quick(s) for s in scs]
    ctrls = [registry.get(c) for c in controller_names]
    results: dict = {}
    rows: list = []
    curves: dict = {s.name: {} for s in scs}
    seconds: dict = {}
    strips: dict = {s.name: {} for s in scs}
    # Each (controller, group) rollout is traced, compiled and run as one job on a small
    # thread pool. Tracing holds the GIL but XLA's compiles and runs release it, so on two
    # cores two jobs overlap well. Jobs start longest first (controllers that render images,
    # then bigger groups), so the long MAIC-VAE runs do not come last and leave a core idle
    # (docs/performance.md).
    jobs = []
    for ctrl in ctrls:
        p = (params or {}).get(ctrl.name)
        p = ctrl.default_params() if p is None else p
        if ctrl.validate is not None:
            p = ctrl.validate(p)
        results[ctrl.name] = {}
        seconds[ctrl.name] = 0.0
        jobs += [(ctrl, p, group) for group in _group(scs)]

    def job(ctrl, p, group):
        t0 = time.perf_counter()
        prep = prepare_group(ctrl, p, group, n_arms=n_arms, seed=seed, duration_s=duration_s)
        out = finish_group(prep, prep.lowered.compile())
        return prep, out, time.perf_counter() - t0

    def cost(i):  # a rank, not a time: image controllers first, then more scenarios first
        ctrl, _, group = jobs[i]
        return ("image" not in ctrl.senses, -len(group), i)

    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = {pool.submit(job, *jobs[i]): i for i in sorted(range(len(jobs)), key=cost)}
        done = {}
        for fut in as_completed(futures):  # progress as jobs finish
            i = futures[fut]
            done[i] = fut.result()
            if progress:
                ctrl, _, group = jobs[i]
                progress(f"{ctrl.name}: {', '.join(s.name for s in group)}")
    finally:  # on an error, jobs not yet started are dropped
        pool.shutdown(wait=False, cancel_futures=True)
    for i, (ctrl, _, _) in enumerate(jobs):  # assembled in the order asked for
        prep, out, job_s = done[i]
        seconds[ctrl.name] += job_s
        for sc in prep.scenarios:
            per_arm, logs, strip = out[sc.name]
            results[ctrl.name][sc.name] = metrics.aggregate(per_arm)
            rows += metrics.per_arm_rows(ctrl.name, sc.name, per_arm)
            curves[sc.name][ctrl.name] = plots.mean_abs_goal_error(logs, sc.goals_array)
            if strip is not None:
                strips[sc.name][ctrl.name] = strip
    # keep the scenario order asked for
    results = {c: {s.name: results[c][s.name] for s in scs} for c in results}
    strips = {s: v for s, v in strips.items() if v}
    return TableResult(results=results, rows=rows, curves=curves, seconds=seconds, strips=strips)
