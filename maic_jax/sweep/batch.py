"""Trials as one batched rollout: params or the world on the arm axis, sharded.

A trial is one arm of the batched rollout (:func:`maic_jax.rollout.make_runner`): a gain
sweep carries the params on the arm axis (``params_in_axes=0``, or only the searched fields),
a Monte Carlo the disturbance and the model (``model_in_axes``,
:func:`maic_jax.sweep.monte_carlo.mc_model_in_axes`). The arm axis is sharded over the
devices (:mod:`maic_jax.sweep.sharding`); compiled runners are cached per structure, so the
chunks of a sweep, padded to one shape, compile once.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from maic_jax import plant as plant_lib
from maic_jax import rollout
from maic_jax import scenarios as scen
from maic_jax import search_space as ss
from maic_jax.controllers.online_precision import OnlineState
from maic_jax.sweep.monte_carlo import mc_model_in_axes
from maic_jax.sweep.problem import Problem, get_controller, make_problem, sample_dists, trial_keys
from maic_jax.sweep.sharding import device_mesh, fetch, padded, put_batch, put_shared
from maic_jax.sweep.tables import arm_table
from maic_jax.types import Controller

PyTree = Any


_RUNNERS: dict[tuple, Callable] = {}


def runner_for(problem: Problem, params_axes: Any, model_batched: bool) -> Callable:
    """The compiled batched rollout of a problem (cached per structure). ``params_axes``:
    ``params_in_axes`` of :func:`maic_jax.rollout.make_runner` (None, 0 or per field).

    Args:
        problem: the problem.
        params_axes: ``params_in_axes`` of :func:`maic_jax.rollout.make_runner` (None, 0 or a pytree
            of 0 / None per field).
        model_batched: the model carries the arm axis in the fields of :func:`mc_model_in_axes`.

    Returns:
        The jitted runner (logs off).
    """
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
        )
    return _RUNNERS[key]


def params_axes(params: PyTree, batched_fields: Sequence[str]) -> PyTree:
    """``in_axes`` of params whose ``batched_fields`` carry the arm axis (others shared).

    Args:
        params: the params.
        batched_fields: the fields with the arm axis.

    Returns:
        A params-shaped pytree of 0 (batched) and None (shared).
    """
    return ss.replace(
        params,
        **{
            f: jax.tree.map(lambda _, f=f: 0 if f in batched_fields else None, getattr(params, f))
            for f in ss.fields(params)
        },
    )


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
    :func:`arm_table`.

    Args:
        problem: the problem.
        ids: (n,) trial indices (their keys: :func:`trial_keys`).
        params: params with the arm axis n, or None for the base params.
        dists: batched disturbances, or None to draw them.
        model: a batched model (:func:`draw_scenarios`), or None for the plant's.
        mesh: the device mesh (default: all devices).
        batch_to: pad the batch to at least this many arms (one compiled shape for every chunk).
        batched_fields: the params fields with the arm axis (default: all).

    Returns:
        The per-arm table (:func:`arm_table`): column -> (n,) array.
    """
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

    Args:
        controller: a Controller or a registered name.
        params: label -> Params (unbatched).
        scenarios: scenario names.
        quick: hold each goal 5 s.
        duration_s: the protocol's length, s (default: the scenario's).
        n_arms: seeded arms per scenario and param set.
        seed: the seed of the draws.

    Returns:
        ``{label: {scenario: table}}``, each table column -> (n_arms,) array (with
        ``learned_<field>`` for an :func:`online_precisions` controller).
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
    the CPU's default) or the model replicated on the mesh (passed, the GPU's, where it runs
    4% faster than folded; docs/performance.md)."""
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
