"""Several controllers in one batch of arms: each arm is driven by one of them.

On an accelerator a rollout of a few hundred arms is bound by the number of kernels a tick
launches, most of them the plant's (MJX's step and its constraint solve), not by
arithmetic. Run side by side in one program, K controllers share one plant step over all
their arms, instead of K rollouts each stepping the plant for its own.

For K controllers ``c_0 .. c_{K-1}`` with params ``p_k`` the combined controller's params
are ``(index, (p_0, .., p_{K-1}))`` with ``index`` the arm's controller (batched,
``in_axes`` 0) and the tuple shared (``in_axes`` None), see :func:`combined_params`. Its
state is the tuple of every controller's state; each tick the arm's own controller
``k = index`` steps on the arm's readings (restricted to its own senses) and the arm gets
its torque:

    s_k' , tau = c_k.step(p_k, s_k, obs|senses_k, goal|senses_k)

So an arm's own controller sees exactly what it would alone. How the others are treated
depends on whether the arms' layout is known when tracing:

- With ``counts`` (:func:`combine`'s argument: consecutive arms per controller, as
  :func:`combined_params` lays them out) and under a ``vmap`` of exactly ``sum(counts)``
  arms, each controller steps on its own arms only (a batching rule,
  ``jax.custom_batching.custom_vmap``, slices the batch): the plant is stepped once over
  every arm and each controller's arithmetic is that of its own arms. The states a
  controller keeps for the arms it does not drive stay at their initial value. Even on
  the 2-core CPU, whose time goes with the arithmetic, the reproduction's seven
  controllers without the camera then take less time a tick side by side than alone
  (``python -m bench --only reproduce_rollouts``).
- Otherwise (no ``counts``, or a vmap of another size, such as a rollout's ``arm_chunk``)
  every controller runs on every arm under ``vmap`` and the arm's own torque is selected:
  the arithmetic grows K-fold, the kernel count by the controllers' kernels only. The
  others' states follow an arm they do not drive and are never read.

Either way an arm's own controller computes on the same values, so its results agree with
the controller run alone to rounding.

The readout is the union of the controllers' keys, each arm's entry that of its own
controller, zeros where its controller has no such key: an arm's error sums of a kind its
controller does not report (:data:`maic_jax.rollout.READOUT_ERRORS`) must be dropped by the
caller (:func:`readout_keys` says which keys a controller has).

A slow step (the MPC's replanning) is combined too: the combined controller has the slow
period of its slow controllers (they must share one), and its slow step runs theirs, each
on its own arms when sliced; the others' states pass through it. A controller with the
camera (MAIC-VAE) is not combined: the rollout would render a frame for every arm.
MAIC-VAE's ablation has no camera and is combined.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from maic_jax.types import Controller, Goal, Obs, PyTree


def _restrict(c: Controller, obs: Obs, goal: Goal | None = None):
    """``obs`` (and ``goal``) with the senses ``c`` does not have removed, as it sees them
    alone."""
    obs = obs if "ee" in c.senses else obs._replace(ee=None)
    if goal is None:
        return obs
    return obs, goal if "ee" in c.senses else goal._replace(ee=None)


def can_combine(c: Controller) -> bool:
    """Whether ``c`` can run in a combined controller: no camera.

    Args:
        c: a controller.

    Returns:
        True for a controller on joint (and end-effector) readings, with or without a slow
        step.
    """
    return "image" not in c.senses


def _axes(batched):
    """vmap ``in_axes`` from custom_vmap's ``in_batched`` flags (0 batched, None shared)."""
    return jax.tree.map(lambda b: 0 if b else None, batched)


def _own_arms(fn, args: tuple, flags: tuple, lo: int, n: int):
    """``fn`` under a vmap of arms ``lo .. lo + n - 1``: the batched leaves of ``args`` (by
    their ``in_batched`` ``flags``) sliced to them, the shared ones passed as they are."""
    part = tuple(
        jax.tree.map(lambda x, b: x[lo : lo + n] if b else x, a, f)
        for a, f in zip(args, flags, strict=True)
    )
    return jax.vmap(fn, in_axes=tuple(_axes(flags)), axis_size=n)(*part)


def _updated(state, flags, part, lo: int, axis_size: int):
    """``state`` over every arm (shared leaves broadcast) with arms ``lo ..`` from ``part``."""

    def put(whole, y):
        return jax.lax.dynamic_update_slice_in_dim(whole, y.astype(whole.dtype), lo, 0)

    return jax.tree.map(put, _batched(state, flags, axis_size), part)


def _batched(tree, flags, axis_size: int):
    """Every leaf of ``tree`` with the arm axis (shared leaves broadcast)."""
    return jax.tree.map(
        lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), tree, flags
    )


def _all_batched(tree):
    return jax.tree.map(lambda _: True, tree)


def _slow_period(controllers: tuple[Controller, ...]) -> int:
    slow = [c for c in controllers if c.slow_every > 0 or c.slow_step is not None]
    periods = {c.slow_every for c in slow}
    if len(periods) > 1:
        raise ValueError(
            f"cannot combine {', '.join(c.name for c in slow)}: their slow steps have "
            "different periods "
            f"({sorted(periods)} ticks)"
        )
    return periods.pop() if periods else 0


@functools.cache
def _combine(controllers: tuple[Controller, ...], counts: tuple[int, ...] | None) -> Controller:
    senses = tuple(dict.fromkeys(s for c in controllers for s in c.senses))
    slow_every = _slow_period(controllers)
    slow = [k for k, c in enumerate(controllers) if c.slow_step is not None]
    total = None if counts is None else sum(counts)
    offsets = None if counts is None else [sum(counts[:k]) for k in range(len(counts))]

    def default_params():
        return combined_params([c.default_params() for c in controllers], [1])

    def init(params, obs):
        _, sub = params
        return tuple(c.init(p, _restrict(c, obs)) for c, p in zip(controllers, sub, strict=True))

    def step_every(params, state, obs, goal):
        """One arm: every controller steps, the arm's own torque is kept."""
        index, sub = params
        states, taus = [], []
        for c, p, s in zip(controllers, sub, state, strict=True):
            s, tau = c.step(p, s, *_restrict(c, obs, goal))
            states.append(s)
            taus.append(tau)
        return tuple(states), jax.lax.select_n(index, *taus)

    def slow_step_every(params, state, obs, goal):
        """One arm: every slow controller's slow step; the others' states as they are."""
        _, sub = params
        states = list(state)
        for k in slow:
            c = controllers[k]
            states[k] = c.slow_step(sub[k], state[k], *_restrict(c, obs, goal))
        return tuple(states)

    def readout_every(params, state, obs):
        index, sub = params
        ros = [
            c.readout(p, s, _restrict(c, obs))
            for c, p, s in zip(controllers, sub, state, strict=True)
        ]
        keys = list(dict.fromkeys(k for ro in ros for k in ro))
        out = {}
        for key, vals in zip(keys, _union(ros, keys, [None] * len(ros)), strict=True):
            out[key] = jax.lax.select_n(index, *vals)
        return out

    if counts is None:
        step, slow_step, readout = step_every, slow_step_every, readout_every
    else:

        def fallback(fn, axis_size, in_batched, args):
            """A vmap of another size than the layout's: every controller on every arm."""
            out = jax.vmap(fn, in_axes=tuple(_axes(in_batched)), axis_size=axis_size)(*args)
            return out, _all_batched(out)

        def own_update(k, fn, in_batched, params, state, obs, goal):
            """Controller k's ``fn`` (its step or slow step) on its own arms."""
            (_, sub_b), state_b, obs_b, goal_b = in_batched
            c = controllers[k]
            args = (params[1][k], state[k], *_restrict(c, obs, goal))
            flags = (sub_b[k], state_b[k], *_restrict(c, obs_b, goal_b))
            return _own_arms(fn, args, flags, offsets[k], counts[k])

        step = jax.custom_batching.custom_vmap(step_every)
        slow_step = jax.custom_batching.custom_vmap(slow_step_every)
        readout = jax.custom_batching.custom_vmap(readout_every)

        @step.def_vmap
        def _step_sliced(axis_size, in_batched, params, state, obs, goal):
            if axis_size != total:
                return fallback(step_every, axis_size, in_batched, (params, state, obs, goal))
            state_b = in_batched[1]
            states, taus = [], []
            for k, c in enumerate(controllers):
                s, tau = own_update(k, c.step, in_batched, params, state, obs, goal)
                states.append(_updated(state[k], state_b[k], s, offsets[k], axis_size))
                taus.append(tau)
            out = (tuple(states), jnp.concatenate(taus))
            return out, _all_batched(out)

        @slow_step.def_vmap
        def _slow_step_sliced(axis_size, in_batched, params, state, obs, goal):
            if axis_size != total:
                return fallback(slow_step_every, axis_size, in_batched, (params, state, obs, goal))
            state_b = in_batched[1]
            states = [_batched(s, b, axis_size) for s, b in zip(state, state_b, strict=True)]
            for k in slow:
                s = own_update(k, controllers[k].slow_step, in_batched, params, state, obs, goal)
                states[k] = _updated(state[k], state_b[k], s, offsets[k], axis_size)
            out = tuple(states)
            return out, _all_batched(out)

        @readout.def_vmap
        def _readout_sliced(axis_size, in_batched, params, state, obs):
            if axis_size != total:
                return fallback(readout_every, axis_size, in_batched, (params, state, obs))
            (_, sub_b), state_b, obs_b = in_batched
            _, sub = params
            ros = []
            for k, c in enumerate(controllers):
                args = (sub[k], state[k], _restrict(c, obs))
                flags = (sub_b[k], state_b[k], _restrict(c, obs_b))
                ros.append(_own_arms(c.readout, args, flags, offsets[k], counts[k]))
            keys = list(dict.fromkeys(k for ro in ros for k in ro))
            vals = _union(ros, keys, counts)
            out = {key: jnp.concatenate(v) for key, v in zip(keys, vals, strict=True)}
            return out, _all_batched(out)

    return Controller(
        name="+".join(c.name for c in controllers),
        default_params=default_params,
        init=init,
        step=step,
        readout=readout,
        senses=senses,
        slow_every=slow_every,
        slow_step=slow_step if slow else None,
    )


def _union(ros: list[dict], keys: list[str], sizes: Sequence[int | None]) -> list[list]:
    """Per key, every controller's readout entry, zeros where a controller has none.

    ``sizes``: each readout's arm count (its entries' leading axis), None for one arm.
    """
    out = []
    for key in keys:
        k, like = next((i, ro[key]) for i, ro in enumerate(ros) if key in ro)
        arm = like.shape if sizes[k] is None else like.shape[1:]
        vals = []
        for ro, n in zip(ros, sizes, strict=True):
            v = ro[key] if key in ro else jnp.zeros(arm if n is None else (n, *arm), like.dtype)
            if (v.shape[0 if n is None else 1 :], v.dtype) != (arm, like.dtype):
                raise ValueError(f"readout {key!r} differs in shape among the controllers")
            vals.append(v)
        out.append(vals)
    return out


def combine(controllers: Sequence[Controller], counts: Sequence[int] | None = None) -> Controller:
    """One controller that runs ``controllers`` side by side, each arm driven by one.

    The same arguments give the same object (so that its compiled runners are reused).

    Args:
        controllers: two or more controllers, each :func:`can_combine`; those with a slow
            step must share its period.
        counts: how many consecutive arms each drives, as given to :func:`combined_params`
            (one entry: the same for all). With them, under a vmap of ``sum(counts)`` arms
            each controller computes on its own arms only (module doc); without, every
            controller runs on every arm.

    Returns:
        The combined :class:`~maic_jax.types.Controller`; its params are
        :func:`combined_params`'s, batched with ``in_axes`` :data:`PARAMS_IN_AXES`.

    Raises:
        ValueError: no controller, one that cannot be combined, slow steps of different
            periods, or counts that do not match.
    """
    controllers = tuple(controllers)
    if not controllers:
        raise ValueError("combine needs at least one controller")
    bad = [c.name for c in controllers if not can_combine(c)]
    if bad:
        raise ValueError(f"cannot combine {', '.join(bad)}: the camera")
    _slow_period(controllers)
    if counts is not None:
        counts = _counts(counts, len(controllers))
    return _combine(controllers, counts)


def _counts(counts: Sequence[int], n: int) -> tuple[int, ...]:
    counts = list(counts) * n if len(counts) == 1 else list(counts)
    if len(counts) != n:
        raise ValueError(f"{n} controllers but {len(counts)} counts")
    if any(isinstance(k, bool) or int(k) != k or k < 1 for k in counts):
        raise ValueError(f"counts must be positive ints, got {counts}")
    return tuple(int(k) for k in counts)


#: ``in_axes`` of :func:`combined_params`: the index per arm, the controllers' params shared
PARAMS_IN_AXES = (0, None)


def combined_params(params: Sequence[PyTree], counts: Sequence[int]) -> tuple:
    """The params of :func:`combine`'s controller: arm index -> controller, and theirs.

    Args:
        params: each controller's params, in :func:`combine`'s order.
        counts: how many consecutive arms each drives (one entry: the same for all).

    Returns:
        ``(index (A,) int32, tuple of params)``, ``A = sum(counts)``; arms
        ``sum(counts[:k]) .. sum(counts[:k+1]) - 1`` are controller k's.
    """
    counts = _counts(counts, len(params))
    index = jnp.concatenate([jnp.full((n,), k, jnp.int32) for k, n in enumerate(counts)])
    return index, tuple(params)


def readout_keys(c: Controller, params: PyTree, dtype) -> frozenset[str]:
    """The keys of ``c``'s readout (traced only, nothing runs).

    Args:
        c: a controller.
        params: its params.
        dtype: the readings' float dtype.

    Returns:
        The readout's keys.
    """
    s = jax.ShapeDtypeStruct
    obs = Obs(q=s((7,), dtype), dq=s((7,), dtype), ee=s((3,), dtype) if "ee" in c.senses else None)

    def readout(p, o):
        return c.readout(p, c.init(p, o), o)

    return frozenset(jax.eval_shape(readout, params, obs))
