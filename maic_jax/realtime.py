"""A controller step packed for a real-time loop: one state vector in, one readings vector in.

A jitted call from Python costs a fixed dispatch (about 18 us on the 2-core CPU for
``x + 1``) plus a cost for every array that crosses the call: the AIC's ``step`` takes its
params, state, readings and goal as pytrees (a dozen buffers) and costs about twice the
floor. Packing cuts that to two buffers in and two out::

    x  = ravel(state)                        (n_state,)
    y  = ravel((obs, goal))                  (n_readings,)  q, dq [, ee] and goal q [, ee]
    x', tau = packed.step(x, y)              params baked in as constants

The state stays on the device between calls (feed ``x'`` back as it is); only ``y`` comes
from the robot and only ``tau`` goes back. Same arithmetic as ``Controller.step``: the
packing is ``jax.flatten_util.ravel_pytree`` around it (tested equal to 1e-12; not bit-equal,
as XLA folds the baked params as constants).
``bench/step_latency.py`` measures ``step_packed`` beside the pytree ``step``.

Multi-rate controllers get ``slow_step(x, y) -> x'`` in the same layout.

On CPU, a loop process should also switch jax's asynchronous dispatch off
(``jax.config.update("jax_cpu_enable_async_dispatch", False)``, process-wide): with it on,
a computation on arrays above a few thousand elements (the GP's (M, 7) basis, the MVAE's
decoder) is handed to a worker thread per call, which costs tens of microseconds;
``bench/step_latency.py`` reports ``step_packed_sync`` beside ``step_packed``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from maic_jax.types import Controller, Goal, Obs


class PackedStep(NamedTuple):
    x0: Float[Array, " n_state"]  # the packed initial state
    step: Callable[..., tuple[Array, Array]]  # (x, y) -> (x', tau (7,)), jitted
    slow_step: Callable[..., Array] | None  # (x, y) -> x', jitted; None for one-rate controllers
    pack: Callable[[Obs, Goal], Array]  # (obs, goal) -> y, the readings' layout
    unpack_state: Callable[[Array], Any]  # x -> the controller's State pytree


def make_packed_step(controller: Controller, params: Any, obs: Obs, goal: Goal) -> PackedStep:
    """Pack ``controller`` (with ``params`` baked in) around its first readings ``obs``.

    ``obs`` and ``goal`` fix the readings' layout (which senses, their shapes and dtype);
    every later ``y`` must be ``pack(obs, goal)`` of readings of the same structure.
    """
    if controller.validate is not None:
        params = controller.validate(params)
    state0 = controller.init(params, obs)
    x0, unravel_state = ravel_pytree(state0)
    y0, unravel_readings = ravel_pytree((obs, goal))
    layout = jax.tree.structure((obs, goal))
    if y0.dtype != x0.dtype:
        raise ValueError(f"readings dtype {y0.dtype} differs from the state's {x0.dtype}")

    def pack(o: Obs, g: Goal) -> Array:
        y, _ = ravel_pytree((o, g))
        if jax.tree.structure((o, g)) != layout or y.shape != y0.shape:
            raise ValueError(
                f"readings {jax.tree.structure((o, g))} pack to {y.shape}; the layout fixed "
                f"at build is {layout}, {y0.shape}"
            )
        return y

    def step(x, y):
        o, g = unravel_readings(y)
        state, tau = controller.step(params, unravel_state(x), o, g)
        return ravel_pytree(state)[0], tau

    slow = controller.slow_step
    packed_slow = None
    if slow is not None:

        def packed_slow(x, y):
            o, g = unravel_readings(y)
            return ravel_pytree(slow(params, unravel_state(x), o, g))[0]

        packed_slow = jax.jit(packed_slow)
    return PackedStep(x0, jax.jit(step), packed_slow, pack, unravel_state)
