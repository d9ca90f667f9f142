"""Several controllers in one batch of arms: each arm is driven by one of them.

On an accelerator a rollout of a few hundred arms is bound by the number of kernels a tick
launches, most of them the plant's (MJX's step and its constraint solve), not by
arithmetic. Run side by side in one program, K controllers share one plant step over all
their arms, instead of K rollouts each stepping the plant for its own.

For K controllers ``c_0 .. c_{K-1}`` with params ``p_k`` the combined controller's params
are ``(index, (p_0, .., p_{K-1}))`` with ``index`` the arm's controller (batched,
``in_axes`` 0) and the tuple shared (``in_axes`` None), see :func:`combined_params`. Its
state is the tuple of every controller's state; each tick every controller steps on the
arm's readings (restricted to its own senses), and the arm gets the torque of its own:

    s_k' , tau_k = c_k.step(p_k, s_k, obs|senses_k, goal|senses_k)   for every k
    tau = tau_index

So an arm's own controller sees exactly what it would alone; the others' states follow an
arm they do not drive and are never read. Under ``vmap`` every controller runs on every arm
(the arithmetic grows K-fold, the kernel count by the controllers' kernels only), which is
why this suits an accelerator and not a CPU, whose time goes with the arithmetic.

The readout is the union of the controllers' keys, each arm's entry that of its own
controller, zeros where its controller has no such key: an arm's error sums of a kind its
controller does not report (:data:`maic_jax.rollout.READOUT_ERRORS`) must be dropped by the
caller (:func:`readout_keys` says which keys a controller has).

Controllers with a slow step or the camera (``slow_every > 0``: MAIC-VAE, the MPC) are not
combined: their slow updates run on their own period, and a camera would render for every
arm. MAIC-VAE's ablation has neither and is combined.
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
    """Whether ``c`` can run in a combined controller: no slow step and no camera.

    Args:
        c: a controller.

    Returns:
        True for a controller with only a per-tick step on joint (and end-effector) readings.
    """
    return c.slow_every <= 0 and c.slow_step is None and "image" not in c.senses


@functools.cache
def _combine(controllers: tuple[Controller, ...]) -> Controller:
    senses = tuple(dict.fromkeys(s for c in controllers for s in c.senses))

    def default_params():
        return combined_params([c.default_params() for c in controllers], [1])

    def init(params, obs):
        _, sub = params
        return tuple(c.init(p, _restrict(c, obs)) for c, p in zip(controllers, sub, strict=True))

    def step(params, state, obs, goal):
        index, sub = params
        states, taus = [], []
        for c, p, s in zip(controllers, sub, state, strict=True):
            o, g = _restrict(c, obs, goal)
            s, tau = c.step(p, s, o, g)
            states.append(s)
            taus.append(tau)
        return tuple(states), jax.lax.select_n(index, *taus)

    def readout(params, state, obs):
        index, sub = params
        ros = [
            c.readout(p, s, _restrict(c, obs))
            for c, p, s in zip(controllers, sub, state, strict=True)
        ]
        out = {}
        for key in dict.fromkeys(k for ro in ros for k in ro):
            like = next(ro[key] for ro in ros if key in ro)
            vals = [ro.get(key, jnp.zeros_like(like)) for ro in ros]
            shapes = {(v.shape, v.dtype) for v in vals}
            if len(shapes) > 1:
                raise ValueError(f"readout {key!r} differs in shape among the controllers")
            out[key] = jax.lax.select_n(index, *vals)
        return out

    return Controller(
        name="+".join(c.name for c in controllers),
        default_params=default_params,
        init=init,
        step=step,
        readout=readout,
        senses=senses,
    )


def combine(controllers: Sequence[Controller]) -> Controller:
    """One controller that runs ``controllers`` side by side, each arm driven by one.

    The same sequence gives the same object (so that its compiled runners are reused).

    Args:
        controllers: two or more controllers, each :func:`can_combine`.

    Returns:
        The combined :class:`~maic_jax.types.Controller`; its params are
        :func:`combined_params`'s, batched with ``in_axes`` :data:`PARAMS_IN_AXES`.

    Raises:
        ValueError: no controller, or one that cannot be combined.
    """
    controllers = tuple(controllers)
    if not controllers:
        raise ValueError("combine needs at least one controller")
    bad = [c.name for c in controllers if not can_combine(c)]
    if bad:
        raise ValueError(f"cannot combine {', '.join(bad)}: a slow step or the camera")
    return _combine(controllers)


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
    counts = list(counts) * len(params) if len(counts) == 1 else list(counts)
    if len(counts) != len(params):
        raise ValueError(f"{len(params)} controllers but {len(counts)} counts")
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
