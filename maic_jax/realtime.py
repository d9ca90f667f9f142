"""A controller step packed for a real-time loop: one state vector in, one readings vector in.

A jitted call from Python costs a fixed dispatch (about 14 us on the 2-core CPU for
``x + 1``) plus a cost for every array that crosses the call: the AIC's ``step`` takes its
params, state, readings and goal as pytrees (a dozen buffers) and costs about three times
the floor. Packing cuts that to two buffers in and two out::

    x  = ravel(state)                        (n_state,)
    y  = ravel((obs, goal))                  (n_readings,)  q, dq [, ee] and goal q [, ee]
    x', tau = packed.step(x, y)              params baked in as constants

and the *tick* to two in and one out, with the state's buffer reused for the result::

    z  = [ravel(state), tau]                 (n_state + 7,)  the last torque at the end
    z' = packed.tick(z, y)                   z donated: XLA writes z' into z's buffer
    tau = packed.torque(z')                  numpy copy of z'[n_state:]

Each buffer that crosses a call costs about 2 us on the CPU, an output more than an input,
and donating the state saves the output's allocation (about 2 us): ``tick`` ran the AIC
in 18 us where ``step`` took 24 us (``bench/step_latency.py``, ``step_tick`` and
``step_packed``). After ``tick(z, y)`` the old ``z`` is deleted; keep only the new one.
``z0`` is a numpy array, so it can start any number of loops.

The state stays on the device between calls (feed ``x'`` / ``z'`` back as it is); only
``y`` comes from the robot and only ``tau`` goes back. Same arithmetic as
``Controller.step``: the packing is ``jax.flatten_util.ravel_pytree`` around it (tested
equal to 1e-12; not bit-equal, as XLA folds the baked params as constants).
``bench/step_latency.py`` measures ``step_packed`` and ``step_tick`` beside the pytree
``step``.

Multi-rate controllers get ``slow_step(x, y) -> x'`` and ``slow_tick(z, y) -> z'`` (the
state updated, the torque kept) in the same layouts.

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
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from maic_jax.types import Controller, Goal, Obs


class PackedStep(NamedTuple):
    x0: Float[Array, " n_state"]  # the packed initial state
    step: Callable[..., tuple[Array, Array]]  # (x, y) -> (x', tau (7,)), jitted
    slow_step: Callable[..., Array] | None  # (x, y) -> x', jitted; None for one-rate controllers
    pack: Callable[[Obs, Goal], Array]  # (obs, goal) -> y, the readings' layout
    unpack_state: Callable[[Array], Any]  # x -> the controller's State pytree
    z0: np.ndarray  # (n_state + 7,) the tick's initial vector: x0 and a zero torque
    tick: Callable[[Array, Array], Array]  # (z, y) -> z', jitted, z donated
    slow_tick: Callable[[Array, Array], Array] | None  # (z, y) -> z' (torque kept), z donated
    torque: Callable[[Array], np.ndarray]  # z -> tau (7,), a numpy copy of z[n_state:]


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

    n_state = x0.shape[0]

    def tick(z, y):
        # the state and the torque out as one buffer: one output crosses the call, not two
        x, tau = step(z[:n_state], y)
        return jnp.concatenate([x, tau])

    z0 = np.concatenate([np.asarray(x0), np.zeros(7, x0.dtype)])
    z0.flags.writeable = False

    def torque(z) -> np.ndarray:
        # a copy: a numpy view kept alive (the torque being sent) would pin z's buffer, and
        # the next tick would then allocate instead of reusing it
        return np.asarray(z)[n_state:].copy()

    slow = controller.slow_step
    packed_slow = slow_tick = None
    if slow is not None:

        def packed_slow(x, y):
            o, g = unravel_readings(y)
            return ravel_pytree(slow(params, unravel_state(x), o, g))[0]

        def slow_tick(z, y):
            return jnp.concatenate([packed_slow(z[:n_state], y), z[n_state:]])

        slow_tick = jax.jit(slow_tick, donate_argnums=0)
        packed_slow = jax.jit(packed_slow)
    return PackedStep(
        x0, jax.jit(step), packed_slow, pack, unravel_state,
        z0, jax.jit(tick, donate_argnums=0), slow_tick, torque,
    )  # fmt: skip
