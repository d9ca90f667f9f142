"""Precisions learned on Monte Carlo draws of all five experiments, judged on held-out draws.

The free-energy controllers' variances and rates (AIC, uAIC, MAIC-GP with its ``var_ee``
and ``k_ee``) are fitted by gradient through the differentiable closed loop of the five
experiments at once (:func:`make_loss`), each step on a fresh Monte Carlo draw of the
disturbances (:func:`draw`, the reproduction's draws :func:`maic_jax.reproduce.draws.draw_arms`),
and judged with the reproduction's statistics on seeds the fit never saw
(:func:`evaluate_sets`, :func:`cell_table`).

The loss. With ``MSE_{e,p,a}`` the mean squared joint goal error of arm ``a`` of
experiment ``e`` in phase ``p`` (transient, steady; per tick and joint, rad^2, the squares
of the reproduction's ``goal_rmse_<phase>``) over the ``A`` arms of a draw::

    m_{e,p}(theta) = 1/A sum_a MSE_{e,p,a}(theta)
    L(theta)       = 1/(2 E) sum_e sum_{p in (transient, steady)} log m_{e,p}(theta)

``L`` is the log of the geometric mean of the ten cells the reproduction reports (five
experiments, two phases). The logarithm makes the loss blind to each cell's scale: a 10 %
lower error counts the same in every cell, so the transient (whose squared errors are about
100x the steady ones) cannot buy its improvement with a worse steady state, and no
experiment (the noisy one has the largest errors) outweighs the others. The mean over arms
stays inside the logarithm: ``m_{e,p}`` estimates the cell's expected squared error.

The coordinates ``theta`` are the logarithms of the searched values (every dimension of the
controller's search space is log-scaled, :mod:`maic_jax.search_space`), kept in the space's
box. Updates: :class:`~maic_jax.sweep.gradients.BackoffAdam` (optax Adam after global-norm
clipping; a step onto a failed arm goes back to the last good point with half the step).
The fit's state is written after every step with ``flax.serialization`` (msgpack), so a
killed fit resumes from its last step with the same result (:func:`fit`).

Seeds. Training step ``i`` draws arms ``1..A`` of seed ``train_seed + i``; the search
arms ``1..A`` of one seed; the judgement arms ``0..N-1`` of the
held-out seed, which are the cells of ``maic reproduce --seed K --arms N`` on the same
protocol (arm 0 the nominal experiment). Arm 0 is never trained on: it is the same world
under every seed in the inertial and constraint experiments.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from maic_jax import metrics, rollout
from maic_jax import plant as plant_lib
from maic_jax import scenarios as scen
from maic_jax import search_space as ss
from maic_jax.files import write_bytes_atomic
from maic_jax.reproduce import draws as draws_lib
from maic_jax.reproduce import statistics
from maic_jax.sweep.batch import params_axes
from maic_jax.sweep.gradients import (
    BackoffAdam,
    BackoffState,
    differentiable_model,
    goal_error_sums,
)
from maic_jax.sweep.problem import plant_for
from maic_jax.types import Controller, Goal

PyTree = Any

#: the paper's five experiments, in the reproduction's order
EXPERIMENTS: tuple[str, ...] = ("vanilla", "inertial", "constraint", "human", "noisy")
#: the phases the loss weighs (the reproduction also reports ``full``)
FIT_PHASES: tuple[str, ...] = ("transient", "steady")
#: the reproduction's phases
PHASES: tuple[str, ...] = ("full", "transient", "steady")


class Protocol(NamedTuple):
    """The protocol of a fit and its judgement: the paper's goals, held ``hold_s`` each.

    Attributes:
        name: a label for reports.
        hold_s: seconds each goal is held.
        transient_s: seconds of each hold counted as transient (the rest is steady).
        n_goals: how many of the paper's four goals are run (the first ones).
    """

    name: str
    hold_s: float
    transient_s: float
    n_goals: int

    @property
    def duration_s(self) -> float:
        """The protocol's length, s: ``hold_s * n_goals``."""
        return self.hold_s * self.n_goals


#: ``full``: the paper's (four goals, 20 s each, transient 10 s); ``quick``: the reproduction's
#: ``--quick`` (5 s, 2.5 s); ``short``: two goals of 2 s with a 1 s transient, for a CPU.
PROTOCOLS: dict[str, Protocol] = {
    "full": Protocol("full", 20.0, 10.0, 4),
    "quick": Protocol("quick", 5.0, 2.5, 4),
    "short": Protocol("short", 2.0, 1.0, 2),
}


def protocol(spec: str) -> Protocol:
    """A protocol by name (:data:`PROTOCOLS`) or as ``"HOLD:TRANSIENT:GOALS"`` (s, s, count).

    Args:
        spec: the name or the three numbers.

    Returns:
        The :class:`Protocol`.

    Raises:
        ValueError: an unknown name or bad numbers (hold > 0, 0 < transient <= hold,
            1 <= goals <= 4).
    """
    if spec in PROTOCOLS:
        return PROTOCOLS[spec]
    try:
        hold, tr, n = spec.split(":")
        out = Protocol(spec, float(hold), float(tr), int(n))
    except ValueError:
        raise ValueError(
            f"unknown protocol {spec!r}; choose {', '.join(PROTOCOLS)} or HOLD:TRANSIENT:GOALS"
        ) from None
    if not (out.hold_s > 0 and 0 < out.transient_s <= out.hold_s and 1 <= out.n_goals <= 4):
        raise ValueError(f"protocol {spec!r}: need hold > 0, 0 < transient <= hold, 1-4 goals")
    return out


class Group(NamedTuple):
    """Experiments of one plant structure (the bottle or none), run in one batch.

    Attributes:
        scenarios: the experiments as run (the protocol's hold and transient).
        plant: their plant.
        timing: the protocol's ticks.
        goals: the goal sequence (with the flange goals for an ``ee`` controller).
        q0: (7,) the start, rad.
    """

    scenarios: tuple[scen.Scenario, ...]
    plant: plant_lib.Plant
    timing: rollout.Timing
    goals: Goal
    q0: Array

    @property
    def experiments(self) -> tuple[str, ...]:
        """The experiments' names, in batch order."""
        return tuple(sc.name for sc in self.scenarios)


def make_groups(
    controller: Controller, protocol: Protocol, experiments: Sequence[str] = EXPERIMENTS
) -> tuple[Group, ...]:
    """The experiments under ``protocol``, grouped by plant structure (first-seen order).

    Args:
        controller: the controller (its senses pick the goals, its slow period the ticks).
        protocol: the protocol.
        experiments: scenario names.

    Returns:
        The groups; their experiments, concatenated, are ``experiments`` reordered by group.

    Raises:
        ValueError: an unknown experiment, or one asked for twice.
    """
    if len(set(experiments)) != len(experiments):
        raise ValueError(f"an experiment is asked for twice: {list(experiments)}")
    scs = [
        scen.get(e, hold_s=protocol.hold_s, transient_s=protocol.transient_s) for e in experiments
    ]
    by: dict[Any, list[scen.Scenario]] = {}
    for sc in scs:
        by.setdefault(sc.bottle, []).append(sc)
    out = []
    for members in by.values():
        plant = plant_for(members[0])
        dtype = plant.model.opt.timestep.dtype
        tm = rollout.timing(members[0], plant.dt, protocol.duration_s, block=controller.slow_every)
        goals = rollout.make_goals(members[0], controller.senses, dtype)
        out.append(Group(tuple(members), plant, tm, goals, jnp.asarray(members[0].start, dtype)))
    return tuple(out)


def experiment_order(groups: Sequence[Group]) -> tuple[str, ...]:
    """The experiments in the order of the loss's cells (group by group).

    Args:
        groups: the groups.

    Returns:
        The experiments' names.
    """
    return tuple(e for g in groups for e in g.experiments)


class Draw(NamedTuple):
    """One group's arms, experiment-major (``E_g`` experiments x ``A`` arms each).

    Attributes:
        dist: the disturbances, leaves (E_g A, ...).
        keys: (E_g A, 2) the arms' keys (sensor noise).
        model: the model with the bottle's drawn fields batched (E_g A, ...), or None (the
            plant's model).
    """

    dist: plant_lib.Disturbance
    keys: Array
    model: Any


def _take_model(axes: Any, model: Any, sl: slice) -> Any:
    return jax.tree.map(
        lambda ax, x: x if ax is None else x[sl], axes, model, is_leaf=lambda x: x is None
    )


def draw(group: Group, seed: int, n_arms: int, *, first_arm: int = 0) -> Draw:
    """Arms ``first_arm .. first_arm + n_arms - 1`` of each experiment's reproduction cell.

    Args:
        group: the group.
        seed: the seed K of :func:`maic_jax.reproduce.draws.draw_arms`.
        n_arms: arms per experiment.
        first_arm: the first arm (0: the nominal experiment; 1: drawn arms only).

    Returns:
        The :class:`Draw`.
    """
    sl = slice(first_arm, first_arm + n_arms)
    drawn = [
        draws_lib.draw_arms(sc, group.plant, first_arm + n_arms, seed) for sc in group.scenarios
    ]
    dist = jax.tree.map(lambda *x: jnp.concatenate([a[sl] for a in x]), *(d.dist for d in drawn))
    keys = jnp.concatenate([d.keys[sl] for d in drawn])
    model = None
    if any(d.model is not None for d in drawn):
        axes = draws_lib.model_in_axes(group.plant.model)
        parts = []
        for d in drawn:
            if d.model is None:
                parts.append(
                    jax.tree.map(
                        lambda ax, x: x if ax is None else jnp.broadcast_to(x, (n_arms,) + x.shape),
                        axes,
                        group.plant.model,
                        is_leaf=lambda x: x is None,
                    )
                )
            else:
                parts.append(_take_model(axes, d.model, sl))
        model = jax.tree.map(
            lambda ax, *xs: xs[0] if ax is None else jnp.concatenate(xs),
            axes,
            *parts,
            is_leaf=lambda x: x is None,
        )
    return Draw(dist, keys, model)


def draw_all(groups: Sequence[Group], seed: int, n_arms: int, first_arm: int = 0) -> tuple:
    """:func:`draw` of every group.

    Args:
        groups: the groups.
        seed: the seed.
        n_arms: arms per experiment.
        first_arm: the first arm.

    Returns:
        One :class:`Draw` per group.
    """
    return tuple(draw(g, seed, n_arms, first_arm=first_arm) for g in groups)


def phase_mse(
    group: Group,
    controller: Controller,
    params: PyTree,
    dist: plant_lib.Disturbance,
    key: Array,
    model: Any,
    *,
    window: int = 1000,
    truncate: bool = False,
) -> tuple[Float[Array, "2"], Array]:
    """One arm's mean squared joint goal error in the transient and the steady phase.

    The closed loop of :func:`maic_jax.sweep.gradients.goal_error_sums` (windows of
    ``window`` ticks under ``jax.checkpoint``; ``truncate`` stops the gradient through the
    state at window boundaries), with the sums split by phase as in
    :func:`maic_jax.rollout.simulate`::

        MSE_p = 1 / (7 T_p) sum_{t in p} sum_j (q_j(t) - q_goal,j(t))^2      (rad^2)

    ``T_p`` the ticks of phase p (NaN where a phase has none).

    Args:
        group: the group (plant, timing, goals, start).
        controller: the controller.
        params: its params.
        dist: this arm's disturbance.
        key: this arm's key.
        model: the MJX model to step (:func:`~maic_jax.sweep.gradients.differentiable_model`
            for gradients).
        window: ticks per checkpointed window (a multiple of the slow period).
        truncate: truncated backpropagation at window boundaries.

    Returns:
        ``(mse, failed)``: (2,) rad^2 (transient, steady) and () bool.
    """
    tm = group.timing
    ticks = np.arange(tm.n_steps)
    seg = np.minimum(ticks // tm.hold_steps, group.goals.q.shape[0] - 1)
    n_tr = int(np.sum(ticks - seg * tm.hold_steps < tm.transient_steps))
    counts = np.array([n_tr, tm.n_steps - n_tr], float) * group.q0.shape[0]
    ps, s = goal_error_sums(
        controller, group.plant, tm, group.goals, group.q0, params, dist, key, model,
        window=window, truncate=truncate, by_phase=True,
    )  # fmt: skip
    dtype = group.q0.dtype
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(counts > 0, 1.0 / np.maximum(counts, 1.0), np.nan)
    mse = s * jnp.asarray(inv, dtype)
    failed = ps.diverged | ps.over_limit | (ps.n_bad_torque > 0) | ~jnp.all(jnp.isfinite(mse))
    return mse, failed


def coords_to_params(space: ss.Space, base: PyTree, theta: Array) -> PyTree:
    """Params at coordinates ``theta`` (log of log-scaled dimensions), traceable.

    Args:
        space: the search space.
        base: the params whose searched fields are replaced.
        theta: (d,) coordinates.

    Returns:
        ``base`` with each dimension's field set (``value``: broadcast to the field's shape;
        ``scale``: times the base value).
    """
    is_log = jnp.asarray([d.log for d in space])
    vals = jnp.where(is_log, jnp.exp(theta), theta)
    fields = {}
    for j, d in enumerate(space):
        b = jnp.asarray(getattr(base, d.name))
        v = vals[j] * b if d.mode == "scale" else jnp.broadcast_to(vals[j], b.shape)
        fields[d.name] = v.astype(b.dtype)
    return ss.replace(base, **fields)


def combine(cells: Array) -> Array:
    """The loss of the per-experiment, per-phase mean squared errors (module docstring).

    Args:
        cells: (E, 2) ``m_{e,p}``, rad^2.

    Returns:
        () ``L = mean_{e,p} log m_{e,p}``.
    """
    return jnp.mean(jnp.log(cells))


class LossOut(NamedTuple):
    """One evaluation of the multi-experiment loss.

    Attributes:
        loss: () L.
        grad: (d,) dL/dtheta.
        cells: (E, 2) mean squared goal error per experiment (:func:`experiment_order`) and
            phase (transient, steady), rad^2.
        failed: (E,) some arm of that experiment failed.
    """

    loss: Array
    grad: Array
    cells: Array
    failed: Array


def make_loss(
    controller: Controller,
    space: ss.Space,
    base: PyTree,
    groups: Sequence[Group],
    *,
    window: int = 1000,
    truncate: bool = False,
    mode: str = "reverse",
) -> Callable[[Array, tuple], LossOut]:
    """A jitted ``(theta, draws) -> LossOut``: L and its gradient over every group's arms.

    ``draws`` holds one :class:`Draw` per group (same arm count per experiment), so a
    fresh draw reuses the compiled function. The rollouts run on the model with
    constraints disabled (:func:`~maic_jax.sweep.gradients.differentiable_model`; see
    there for what that changes with the bottle).

    Args:
        controller: the controller.
        space: the search space (coordinates: :func:`coords_to_params`).
        base: the params the searched fields replace.
        groups: the groups (:func:`make_groups`).
        window: ticks per checkpointed window.
        truncate: truncated backpropagation at window boundaries.
        mode: ``"reverse"`` (``jax.grad``) or ``"forward"`` (``jax.jacfwd``: about ``d``
            rollouts' arithmetic in one pass, no memory growth with the horizon).

    Returns:
        The jitted function.

    Raises:
        ValueError: an unknown ``mode``.
    """
    if mode not in ("reverse", "forward"):
        raise ValueError(f"gradient mode must be 'reverse' or 'forward', got {mode!r}")
    groups = tuple(groups)
    const_models = tuple(differentiable_model(g.plant.model) for g in groups)
    # the disable flags are static: the axes tree must be the differentiable model's
    axes = tuple(draws_lib.model_in_axes(m) for m in const_models)

    def cells_of(theta, draws):
        p = coords_to_params(space, base, theta)
        cells, failed = [], []
        for g, d, m0, ax in zip(groups, draws, const_models, axes, strict=True):
            n_exp = len(g.scenarios)
            if d.model is None:
                run = jax.vmap(
                    lambda dist, key, g=g, m0=m0: phase_mse(
                        g, controller, p, dist, key, m0, window=window, truncate=truncate
                    )
                )
                mse, fail = run(d.dist, d.keys)
            else:
                model = differentiable_model(d.model)
                run = jax.vmap(
                    lambda dist, key, model, g=g: phase_mse(
                        g, controller, p, dist, key, model, window=window, truncate=truncate
                    ),
                    in_axes=(0, 0, ax),
                )
                mse, fail = run(d.dist, d.keys, model)
            cells.append(jnp.mean(mse.reshape(n_exp, -1, 2), axis=1))
            failed.append(jnp.any(fail.reshape(n_exp, -1), axis=1))
        cells = jnp.concatenate(cells)
        return combine(cells), (cells, jnp.concatenate(failed))

    if mode == "reverse":
        vg = jax.value_and_grad(cells_of, has_aux=True)

        def f(theta, draws):
            (loss, (cells, failed)), g = vg(theta, draws)
            return LossOut(loss, g, cells, failed)

    else:

        def with_aux(theta, draws):
            loss, aux = cells_of(theta, draws)
            return loss, (loss, aux)

        def f(theta, draws):
            g, (loss, (cells, failed)) = jax.jacfwd(with_aux, has_aux=True)(theta, draws)
            return LossOut(loss, g, cells, failed)

    return jax.jit(f)


class FitStep(NamedTuple):
    """One iterate of :func:`fit`.

    Attributes:
        it: the iteration (0: the start).
        seed: the seed of its training draw.
        values: (d,) the search values at this iterate.
        loss: L on its draw.
        cells: (E, 2) its cells' mean squared errors, rad^2.
        grad_norm: the norm of dL/dtheta.
        failed: an arm failed (the step backs off).
        seconds: wall time of the evaluation (the first includes compilation).
    """

    it: int
    seed: int
    values: list[float]
    loss: float
    cells: list[list[float]]
    grad_norm: float
    failed: bool
    seconds: float


class FitResult(NamedTuple):
    """What :func:`fit` returns.

    Attributes:
        trace: the iterates so far (with those of the runs it resumed).
        values: (d,) the learned values: the last iterate that did not fail (the start
            when every one failed).
        done: all ``steps + 1`` iterates were evaluated (False: stopped at the deadline).
        resumed_at: the iteration the run resumed at (0: a fresh fit).
    """

    trace: list[FitStep]
    values: np.ndarray
    done: bool
    resumed_at: int


def save_checkpoint(path: Path, state: BackoffState, trace: Sequence[FitStep], meta: dict) -> None:
    """Write the fit's state (flax msgpack) atomically: a temporary file, fsync, rename.

    Args:
        path: the checkpoint file.
        state: the optimiser's state after the last step.
        trace: the iterates so far.
        meta: the fit's description (a resumed fit must have the same).
    """
    from flax import serialization

    doc = {
        "state": jax.tree.map(np.asarray, serialization.to_state_dict(state)),
        "trace": json.dumps([r._asdict() for r in trace]),
        "meta": json.dumps(meta, sort_keys=True),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, serialization.msgpack_serialize(doc))


def load_checkpoint(
    path: Path, template: BackoffState, meta: dict
) -> tuple[BackoffState, list[FitStep]] | None:
    """The state and iterates of :func:`save_checkpoint`, or None without a file.

    Args:
        path: the checkpoint file.
        template: a state of the same structure (the fresh optimiser's).
        meta: the fit's description; it must equal the file's.

    Returns:
        ``(state, trace)`` or None.

    Raises:
        ValueError: the file holds another fit (different ``meta``).
    """
    from flax import serialization

    if not path.exists():
        return None
    doc = serialization.msgpack_restore(path.read_bytes())
    if json.loads(str(doc["meta"])) != json.loads(json.dumps(meta, sort_keys=True)):
        raise ValueError(f"{path} holds another fit; remove it or start fresh")
    state = serialization.from_state_dict(template, doc["state"])
    arrays = jax.tree.map(jnp.asarray, state._replace(has_good=None, scale=None))
    state = arrays._replace(has_good=bool(state.has_good), scale=float(state.scale))
    trace = [FitStep(**r) for r in json.loads(str(doc["trace"]))]
    return state, trace


def fit(
    loss_fn: Callable[[Array, tuple], LossOut],
    space: ss.Space,
    init_values: np.ndarray,
    groups: Sequence[Group],
    *,
    steps: int,
    n_arms: int,
    train_seed: int,
    lr: float = 0.1,
    clip: float = 1.0,
    checkpoint: Path | None = None,
    meta: dict | None = None,
    deadline: float | None = None,
    callback: Callable[[FitStep], None] | None = None,
) -> FitResult:
    """Adam with back-off on ``L``, each iterate on a fresh training draw, resumable.

    Iterate ``i`` (``0..steps``) evaluates ``loss_fn`` at the current point on arms
    ``1..n_arms`` of seed ``train_seed + i`` and, unless it is the last, steps
    (:class:`~maic_jax.sweep.gradients.BackoffAdam`: ``ok`` when no arm failed and L and its
    gradient are finite). After each step the state and iterates go to ``checkpoint``; a
    call with the same ``meta`` and an existing file goes on from there, and ends where an
    uninterrupted fit ends (the draws depend on the iteration only).

    Args:
        loss_fn: :func:`make_loss`'s function.
        space: the search space.
        init_values: (d,) the start in search values (clipped into the box).
        groups: the groups (:func:`make_groups`) of ``loss_fn``.
        steps: Adam steps (``steps + 1`` evaluations).
        n_arms: arms per experiment per draw.
        train_seed: the first training seed.
        lr: Adam's step size in log coordinates.
        clip: the global-norm gradient clip.
        checkpoint: the state file (None: not saved).
        meta: the fit's description, stored with the state and checked on resume.
        deadline: ``time.monotonic()`` after which no further step starts (the state is
            saved; call again to go on).
        callback: called with each :class:`FitStep`.

    Returns:
        The :class:`FitResult`.
    """
    lo, hi = ss.coord_bounds(space)
    opt = BackoffAdam(lr, clip, lo, hi)
    start = jnp.asarray(ss.to_coords(space, np.asarray(init_values, float)[None])[0])
    state = opt.init(start)
    meta = dict(meta or {}, steps=steps, n_arms=n_arms, train_seed=train_seed, lr=lr, clip=clip)
    trace: list[FitStep] = []
    if checkpoint is not None:
        got = load_checkpoint(checkpoint, state, meta)
        if got is not None:
            state, trace = got
    resumed_at = len(trace)
    is_log = np.array([d.log for d in space])
    done = True
    for it in range(len(trace), steps + 1):
        if deadline is not None and time.monotonic() > deadline:
            done = False
            break
        seed = train_seed + it
        t0 = time.perf_counter()
        out = loss_fn(state.theta, draw_all(groups, seed, n_arms, first_arm=1))
        loss = float(out.loss)
        g = np.asarray(out.grad)
        th = np.asarray(state.theta)
        failed = bool(np.any(np.asarray(out.failed)))
        rec = FitStep(
            it=it,
            seed=seed,
            values=np.where(is_log, np.exp(th), th).tolist(),
            loss=loss,
            cells=np.asarray(out.cells).tolist(),
            grad_norm=float(np.linalg.norm(g)),
            failed=failed,
            seconds=time.perf_counter() - t0,
        )
        trace.append(rec)
        if it < steps:
            ok = not failed and np.isfinite(loss) and bool(np.all(np.isfinite(g)))
            state = opt.step(state, jnp.asarray(out.grad), ok)
        if checkpoint is not None:
            save_checkpoint(checkpoint, state, trace, meta)
        if callback is not None:
            callback(rec)
    good = [r for r in trace if not r.failed and np.isfinite(r.loss)]
    values = np.asarray((good[-1] if good else trace[0]).values if trace else init_values)
    return FitResult(trace, values, done and len(trace) == steps + 1, resumed_at)


# -- judging: the reproduction's rollout and statistics ---------------------------------------

_RUNNERS: dict[tuple, Callable] = {}


def _runner(controller: Controller, group: Group, axes: Any, model_batched: bool) -> Callable:
    axes_key = tuple(jax.tree.leaves(axes, is_leaf=lambda x: x is None)) if axes else axes
    key = (controller, id(group.plant), group.timing, axes_key, model_batched)
    if key not in _RUNNERS:
        _RUNNERS[key] = rollout.make_runner(
            group.plant,
            controller,
            group.timing,
            params_in_axes=axes,
            model_in_axes=draws_lib.model_in_axes(group.plant.model) if model_batched else None,
            log=False,
        )
    return _RUNNERS[key]


def _tile(tree: Any, reps: int) -> Any:
    return jax.tree.map(lambda x: jnp.concatenate([x] * reps), tree)


def evaluate_sets(
    controller: Controller,
    groups: Sequence[Group],
    sets: Mapping[str, PyTree],
    draws: Sequence[Draw],
    *,
    batched_fields: Sequence[str],
    chunk: int = 16,
) -> tuple[dict[str, dict[str, dict[str, np.ndarray]]], dict[str, Any]]:
    """Every params set on every arm of ``draws``: the reproduction's per-arm metrics.

    One batched rollout (:func:`maic_jax.rollout.make_runner`, constraints on) per group and
    chunk: the sets' ``batched_fields`` on the arm axis (set-major, then the draw's arms),
    in chunks of ``chunk`` arms per experiment (the last padded), so every call of one
    controller and group reuses one compiled program.

    Args:
        controller: the controller.
        groups: the groups.
        sets: label -> params (unbatched; the same structure).
        draws: one :class:`Draw` per group.
        batched_fields: the params fields that differ between sets.
        chunk: arms per experiment per compiled call.

    Returns:
        ``(per_arm, final)``: label -> experiment -> :func:`maic_jax.metrics.arm_metrics`
        ((A,) per key), and label -> experiment -> the controllers' final states (numpy,
        arm axis first).
    """
    labels = list(sets)
    base = sets[labels[0]]
    stacked = jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *sets.values())
    per_arm: dict[str, dict[str, dict[str, np.ndarray]]] = {lab: {} for lab in labels}
    final: dict[str, dict[str, Any]] = {lab: {} for lab in labels}
    axes = params_axes(base, batched_fields)
    for g, d in zip(groups, draws, strict=True):
        n_arm = int(d.keys.shape[0])
        n_set = len(labels)
        total = n_arm * n_set
        idx_set = np.repeat(np.arange(n_set), n_arm)
        idx_arm = np.tile(np.arange(n_arm), n_set)
        size = chunk * len(g.scenarios)
        n_chunks = -(-total // size)
        pad = n_chunks * size - total
        idx_set = np.concatenate([idx_set, np.full(pad, idx_set[-1])])
        idx_arm = np.concatenate([idx_arm, np.full(pad, idx_arm[-1])])
        run = _runner(controller, g, axes, d.model is not None)
        maxes = draws_lib.model_in_axes(g.plant.model) if d.model is not None else None
        outs = []
        for c in range(n_chunks):
            sl = slice(c * size, (c + 1) * size)
            si, ai = jnp.asarray(idx_set[sl]), jnp.asarray(idx_arm[sl])
            p = jax.tree.map(
                lambda ax, full, one, si=si: full[si] if ax == 0 else one,
                axes,
                stacked,
                base,
                is_leaf=lambda x: x is None,
            )
            dist = jax.tree.map(lambda x, ai=ai: x[ai], d.dist)
            keys = d.keys[ai]
            if d.model is None:
                model = rollout.model_arg(g.plant)
            else:
                model = jax.tree.map(
                    lambda ax, x, ai=ai: x if ax is None else x[ai],
                    maxes,
                    d.model,
                    is_leaf=lambda x: x is None,
                )
            res = run(p, dist, keys, model, g.goals, g.q0)
            outs.append(jax.device_get((res.acc, res.flags, res.final_ctrl)))
        acc, flags, fin = jax.tree.map(lambda *x, total=total: np.concatenate(x)[:total], *outs)
        n_exp = len(g.scenarios)
        per = n_arm // n_exp
        for s, lab in enumerate(labels):
            for k, e in enumerate(g.experiments):
                sl = slice(s * n_arm + k * per, s * n_arm + (k + 1) * per)
                pick = lambda tree, sl=sl: jax.tree.map(lambda x: x[sl], tree)  # noqa: E731
                per_arm[lab][e] = metrics.arm_metrics(pick(acc), pick(flags))
                final[lab][e] = pick(fin)
    return per_arm, final


def cells_mse(per_arm: Mapping[str, Mapping[str, np.ndarray]], experiments: Sequence[str]):
    """The loss's cells from per-arm metrics: mean over arms of ``goal_rmse_<phase>^2``.

    Args:
        per_arm: experiment -> :func:`maic_jax.metrics.arm_metrics`.
        experiments: the experiments, in the loss's order.

    Returns:
        ``(cells (E, 2), failed)``: rad^2, and whether any arm failed.
    """
    cells = np.array(
        [[np.mean(per_arm[e][f"goal_rmse_{p}"] ** 2) for p in FIT_PHASES] for e in experiments]
    )
    failed = any(bool(np.any(per_arm[e]["failed"])) for e in experiments)
    return cells, failed


def cell_table(
    per_arm: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
    *,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, statistics.CellStats]]]:
    """Mean and 95 % bootstrap CI of ``goal_rmse_<phase>`` per set, experiment and phase.

    :func:`maic_jax.reproduce.statistics.cell_stats` (failed arms excluded and counted).

    Args:
        per_arm: label -> experiment -> per-arm metrics.
        n_boot: bootstrap resamples.
        seed: the resampling seed.

    Returns:
        label -> experiment -> phase -> :class:`~maic_jax.reproduce.statistics.CellStats`.
    """
    return {
        lab: {
            e: {
                p: statistics.cell_stats(m[f"goal_rmse_{p}"], m["failed"], n_boot=n_boot, seed=seed)
                for p in PHASES
            }
            for e, m in per.items()
        }
        for lab, per in per_arm.items()
    }


def compare(a: statistics.CellStats, b: statistics.CellStats) -> str:
    """Whether cell ``a`` beats ``b`` with separated intervals (lower error is better).

    Args:
        a: one cell's statistics.
        b: the other's.

    Returns:
        ``"better"`` (``a.hi < b.lo``), ``"worse"`` (``a.lo > b.hi``), ``"overlap"``, or
        ``"n/a"`` when either has no arm.
    """
    if a.n == 0 or b.n == 0:
        return "n/a"
    if a.hi < b.lo:
        return "better"
    if a.lo > b.hi:
        return "worse"
    return "overlap"


def pareto_front(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the points no other point dominates (lower x and y are better).

    Point ``i`` is dominated when some ``j`` has ``x_j <= x_i``, ``y_j <= y_i`` and one of
    them strictly lower; non-finite points are never on the front.

    Args:
        x: (n,) first objective.
        y: (n,) second objective.

    Returns:
        The front's indices, by increasing ``x``.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    idx = [
        i
        for i in np.flatnonzero(ok)
        if not np.any(ok & (x <= x[i]) & (y <= y[i]) & ((x < x[i]) | (y < y[i])))
    ]
    return np.asarray(sorted(idx, key=lambda i: x[i]), int)


def sobol_values(space: ss.Space, n: int, seed: int = 0) -> np.ndarray:
    """``n`` scrambled Sobol points of the space, in search values.

    Args:
        space: the search space.
        n: points.
        seed: the scrambling seed.

    Returns:
        (n, d) values.
    """
    return ss.from_unit(space, ss.points(space, "sobol", n, seed))


def _stats_doc(c: statistics.CellStats) -> dict:
    return dict(mean=c.mean, lo=c.lo, hi=c.hi, n=c.n, n_failed=c.n_failed)


def _as_stats(d: Mapping) -> statistics.CellStats:
    return statistics.CellStats(d["mean"], d["lo"], d["hi"], d["n"], d["n_failed"])


def analyse(controllers: Mapping[str, Mapping], *, n_boot: int = 2000) -> dict:
    """Statistics, verdicts, Pareto fronts and the cross-controller answer of a study.

    ``controllers[c]`` holds ``experiments`` (the loss's order), ``judge.per_arm``
    (label -> experiment -> metric -> per-arm list, held-out arms) and ``search.rows``
    (label -> ``cells`` (E, 2) mean squared errors on the search draw, ``failed``).

    - ``cells``: c -> label -> experiment -> phase -> mean, 95 % CI, arms used and failed
      (:func:`cell_table`).
    - ``verdicts``: c -> label -> experiment -> phase -> :func:`compare` of that label with
      ``hand-tuned``.
    - ``pareto``: c -> the search's labels, their transient and steady error across
      experiments ``exp(mean_e 1/2 log m_{e,p})`` (rad, the geometric mean of the cells'
      root mean squares) and the front (:func:`pareto_front`).
    - ``oracle``: c -> experiment -> phase -> the lowest root mean square error of any
      search point in that cell, and its label.
    - ``best``: experiment -> phase -> c -> the held-out label with the lowest mean and its
      statistics; ``versus``: experiment -> phase -> ``"maic-gp vs aic"`` /
      ``"maic-gp vs uaic"`` -> :func:`compare` of the two best (when all are present).

    Args:
        controllers: the per-controller documents of ``sweeps/learn_precisions.py``.
        n_boot: bootstrap resamples.

    Returns:
        The analysis, JSON-ready.
    """
    cells, verdicts, pareto, oracle = {}, {}, {}, {}
    for c, doc in controllers.items():
        per_arm = {
            lab: {e: {k: np.asarray(v) for k, v in m.items()} for e, m in d.items()}
            for lab, d in doc["judge"]["per_arm"].items()
        }
        for d in per_arm.values():
            for m in d.values():
                m["failed"] = m["failed"].astype(bool)
        tab = cell_table(per_arm, n_boot=n_boot)
        cells[c] = {
            lab: {e: {p: _stats_doc(s) for p, s in d.items()} for e, d in per.items()}
            for lab, per in tab.items()
        }
        verdicts[c] = {
            lab: {
                e: {p: compare(tab[lab][e][p], tab["hand-tuned"][e][p]) for p in PHASES}
                for e in per
            }
            for lab, per in tab.items()
            if lab != "hand-tuned"
        }
        rows = doc["search"]["rows"]
        labels = list(rows)
        arr = np.array([np.asarray(rows[lab]["cells"], float) for lab in labels])  # (n, E, 2)
        bad = np.array([bool(rows[lab]["failed"]) for lab in labels])
        with np.errstate(divide="ignore", invalid="ignore"):
            geo = np.exp(np.mean(0.5 * np.log(arr), axis=1))  # (n, 2)
        geo[bad] = np.nan
        front = pareto_front(geo[:, 0], geo[:, 1])
        pareto[c] = dict(
            labels=labels,
            transient=geo[:, 0].tolist(),
            steady=geo[:, 1].tolist(),
            failed=bad.tolist(),
            front=[labels[i] for i in front],
        )
        sob = [i for i, lab in enumerate(labels) if lab.startswith("sobol-") and not bad[i]]
        oracle[c] = {}
        for k, e in enumerate(doc["experiments"]):
            oracle[c][e] = {}
            for j, p in enumerate(FIT_PHASES):
                if not sob:
                    oracle[c][e][p] = None
                    continue
                i = min(sob, key=lambda i: arr[i, k, j])
                oracle[c][e][p] = dict(label=labels[i], rmse=float(np.sqrt(arr[i, k, j])))
    best: dict = {}
    versus: dict = {}
    exps = [e for e in EXPERIMENTS if all(e in cells[c]["hand-tuned"] for c in cells)]
    for e in exps:
        best[e], versus[e] = {}, {}
        for p in PHASES:
            best[e][p] = {}
            for c in cells:
                cand = {
                    lab: per[e][p]
                    for lab, per in cells[c].items()
                    if "no ee" not in lab and per[e][p]["n"] > 0
                }
                if cand:
                    lab = min(cand, key=lambda lab: cand[lab]["mean"])
                    best[e][p][c] = dict(label=lab, **cand[lab])
            versus[e][p] = {
                f"maic-gp vs {o}": compare(
                    _as_stats(best[e][p]["maic-gp"]), _as_stats(best[e][p][o])
                )
                for o in ("aic", "uaic")
                if "maic-gp" in best[e][p] and o in best[e][p]
            }
    return dict(
        cells=cells, verdicts=verdicts, pareto=pareto, oracle=oracle, best=best, versus=versus
    )


__all__ = [
    "EXPERIMENTS",
    "FIT_PHASES",
    "PHASES",
    "PROTOCOLS",
    "Draw",
    "FitResult",
    "FitStep",
    "Group",
    "LossOut",
    "Protocol",
    "analyse",
    "cell_table",
    "cells_mse",
    "combine",
    "compare",
    "coords_to_params",
    "draw",
    "draw_all",
    "evaluate_sets",
    "experiment_order",
    "fit",
    "load_checkpoint",
    "make_groups",
    "make_loss",
    "pareto_front",
    "protocol",
    "phase_mse",
    "save_checkpoint",
    "sobol_values",
]
