"""Latency of one jitted single-arm controller ``step`` on the default device (CPU, or the
GPU on a GPU machine), for every registered controller.

For each name in :func:`maic_jax.controllers.names` (so controllers that land later are
picked up unchanged): ``jax.jit(step)`` on that device, with the arm at home and the
goal q_d1; warm calls first, then ``n`` timed calls, each one waited for and
timed with ``time.perf_counter`` (state fed back, as in the loop). Reports median and p99
in microseconds, and the same for ``slow_step`` (and ``slow_step_fixed_params``) where a
controller has one. Readings a
controller asks for through ``SENSES`` are provided: ``ee`` from the forward kinematics,
``image`` as a black 128x128 frame (the step's cost does not depend on the pixels; rendering
is not part of the step). A controller that cannot be built here (e.g. missing trained
weights) is reported with its error instead of a figure.

Baselines in the same run: ``dispatch_floor``, a jitted ``x + 1`` on a (7,) array (the
fixed cost of calling any jitted function from Python here), ``dispatch_floor_pytree_wait``
(the same call waited for through ``jax.block_until_ready`` on a one-leaf tuple, as the
pytree rows are), ``dispatch_floor_packed``
(two vectors in, two out: the floor of ``step_packed``), ``dispatch_floor_two_in_one_out``
(the same with one vector out), and per controller
``dispatch_same_pytrees``: a trivial jitted body with the controller's own params, state,
obs and goal pytrees in and out (the cost of passing its leaves, which grows with their
number). ``step_fixed_params``: the step with params baked into the compiled function, as a
fixed-gain real-time loop would run it. ``in_scan_us_per_step``: the step's arithmetic
alone, 1000 steps in one ``lax.scan`` divided by 1000 (the cost per tick inside a rollout;
no Python call per step).
``step_packed``: the same step through
:mod:`maic_jax.realtime` (params baked, state and readings packed into one vector each);
``step_packed_host_io``: the packed step as a robot's loop calls it, readings in from a numpy
vector and the torque read back into numpy, against ``dispatch_floor_packed_host_io`` (the
same I/O around a trivial body).
``step_tick``: the packed step in the one-output layout (``PackedStep.tick``: the torque at
the end of the state vector, the state donated), against ``dispatch_floor_tick`` (the same
two in, one out, donated, around a trivial body); ``step_tick_host_io``: the tick with the
readings from numpy and the torque read back through ``PackedStep.torque``, against
``dispatch_floor_tick_host_io``.
``step_packed_sync`` / ``step_packed_host_io_sync`` / ``step_tick_sync`` /
``step_tick_host_io_sync``: the same with synchronous CPU dispatch, in a child process (CPU
only).
The figures are wall-clock on a shared machine:
compare them only within one run.

Target (issue 3): AIC and uAIC median <= 20 us, checked against ``step_tick`` (the layout
a real loop uses; ``target_row`` names it).
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from pathlib import Path

import maic_jax  # noqa: F401  (XLA CPU flag before jax initialises)
from maic_jax import precision

precision.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import save_partial, time_calls  # noqa: E402
from maic_jax import controllers, kinematics, panda, realtime  # noqa: E402
from maic_jax.types import Goal, Obs  # noqa: E402

TARGET_US = {"aic": 20.0, "uaic": 20.0}


def _readings(senses: tuple[str, ...], q: jax.Array, image_size: int = 128):
    ee = kinematics.flange_position(q) if "ee" in senses else None
    image = jnp.zeros((image_size, image_size), q.dtype) if "image" in senses else None
    return ee, image


def _timing_device() -> jax.Device:
    """The accelerator where there is one (its latency is the figure asked for), else CPU."""
    return jax.devices()[0]


def _case(ctrl):
    """(validated default params, readings at home, goal q_d1) for one controller."""
    params = ctrl.default_params()
    if ctrl.validate is not None:
        params = ctrl.validate(params)
    dtype = precision.float_dtype()
    q = jnp.asarray(panda.HOME, dtype)
    ee, image = _readings(ctrl.senses, q)
    obs = Obs(q=q, dq=jnp.zeros_like(q), ee=ee, image=image)
    gq = jnp.asarray(panda.GOALS[0], dtype)
    g_ee, g_image = _readings(ctrl.senses, gq)
    return params, obs, Goal(q=gq, ee=g_ee, image=g_image)


def _host_io(packed_call, y_host: np.ndarray):
    """``x -> x'`` of a packed-convention call ``packed_call(x, y) -> (x', out)`` as a robot's
    loop makes it: ``y`` handed in as a numpy vector, ``out`` read back into numpy."""

    def call(x):
        x, out = packed_call(x, y_host)
        np.asarray(out)  # what goes to the robot
        return x

    return call


def _tick_host_io(tick, torque, y_host: np.ndarray):
    """``z -> z'`` of a tick ``tick(z, y) -> z'`` as a robot's loop makes it: ``y`` from numpy,
    the torque read back through ``torque(z')`` (kept until the next call, as a loop that
    sends it would)."""
    sent = None

    def call(z):
        nonlocal sent
        z = tick(z, y_host)
        sent = torque(z)  # noqa: F841  (what goes to the robot)
        return z

    return call


def _time_packed(ctrl, params, obs: Obs, goal: Goal, n: int, warm: int) -> dict:
    """Packed for a real loop (maic_jax.realtime): one state vector, one readings vector.

    ``step_packed``: the readings already on the device, the state waited for.
    ``step_packed_host_io``: what a loop around a robot pays, the readings handed in as a
    numpy vector (as they come from its driver) and the torque read back into numpy.
    ``step_tick`` / ``step_tick_host_io``: the same in the one-output, state-donated layout."""
    rt = realtime.make_packed_step(ctrl, params, obs, goal)
    y = rt.pack(obs, goal)
    y_host = np.asarray(y)
    return {
        "step_packed": time_calls(lambda x: rt.step(x, y)[0], rt.x0, n, warm),
        "step_packed_host_io": time_calls(_host_io(rt.step, y_host), rt.x0, n, warm),
        "step_tick": time_calls(lambda z: rt.tick(z, y), rt.z0, n, warm),
        "step_tick_host_io": time_calls(_tick_host_io(rt.tick, rt.torque, y_host), rt.z0, n, warm),
    }


def measure(name: str, n: int, warm: int) -> dict:
    ctrl = controllers.get(name)
    with jax.default_device(_timing_device()):
        params, obs, goal = _case(ctrl)
        state0 = ctrl.init(params, obs)
        step = jax.jit(ctrl.step)
        out = {"senses": list(ctrl.senses)}
        out["step"] = time_calls(lambda s: step(params, s[0], obs, goal), (state0, None), n, warm)
        # params baked into the compiled step (a fixed-gain loop): fewer arguments to pass
        fixed = jax.jit(lambda s, o, g: ctrl.step(params, s, o, g))
        out["step_fixed_params"] = time_calls(
            lambda s: fixed(s[0], obs, goal), (state0, None), n, warm
        )
        out.update(_time_packed(ctrl, params, obs, goal, n, warm))

        # the step's own cost with no call around it: 1000 steps inside one lax.scan
        def steps(st):
            return jax.lax.scan(lambda c, _: (ctrl.step(params, c, obs, goal)[0], None), st,
                                None, length=1000)[0]  # fmt: skip

        per_1000 = time_calls(jax.jit(steps), state0, max(n // 60, 20), 3)
        out["in_scan_us_per_step"] = per_1000["median_us"] / 1000
        # baseline: the same pytrees in and out through a trivial jitted body
        trivial = jax.jit(lambda p, s, o, g: (jax.tree.map(lambda v: v * 1, s), o.q * 1))
        out["dispatch_same_pytrees"] = time_calls(
            lambda s: trivial(params, s[0], obs, goal), (state0, None), n, warm
        )
        if ctrl.slow_step is not None:
            slow = jax.jit(ctrl.slow_step)
            out["slow_every"] = ctrl.slow_every
            out["slow_step"] = time_calls(
                lambda s: slow(params, s, obs, goal), state0, max(n // 10, 20), warm
            )
            # and with params baked in, as for step_fixed_params
            slow_fixed = jax.jit(lambda s, o, g: ctrl.slow_step(params, s, o, g))
            out["slow_step_fixed_params"] = time_calls(
                lambda s: slow_fixed(s, obs, goal), state0, max(n // 10, 20), warm
            )
    if name in TARGET_US:
        out["target_us"] = TARGET_US[name]
        out["target_row"] = "step_tick"
        out["meets_target"] = out["step_tick"]["median_us"] <= TARGET_US[name]
    return out


def packed_latency(name: str, n: int, warm: int) -> dict:
    """The packed rows of :func:`_time_packed` alone (what :func:`sync_packed` times in a
    child process)."""
    ctrl = controllers.get(name)
    with jax.default_device(_timing_device()):
        return _time_packed(ctrl, *_case(ctrl), n, warm)


def sync_packed(names: list[str], n: int, warm: int) -> dict:
    """``step_packed`` with synchronous CPU dispatch (``jax_cpu_enable_async_dispatch`` off:
    the call runs on the calling thread instead of being handed to a worker, which a 1 kHz
    loop wants; a process-wide switch, hence the child process)."""
    code = (
        "import json, sys, maic_jax, jax; "
        "jax.config.update('jax_cpu_enable_async_dispatch', False); "
        "from bench import step_latency as s; "
        f"r = {{k: s.packed_latency(k, {n}, {warm}) for k in {names!r}}}; "
        "print(json.dumps(r))"
    )
    root = Path(__file__).resolve().parent.parent
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=900
    )
    if res.returncode != 0:
        return {k: {"error": res.stderr[-300:]} for k in names}
    return json.loads(res.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    """Median / p99 latency (us) of one jitted step per controller; JSON-able."""
    n, warm = (300, 30) if quick else (3000, 200)
    dev = _timing_device()
    with jax.default_device(dev):
        x = jnp.zeros(7)
        floor = jax.jit(lambda v: v + 1)
        baseline = time_calls(floor, x, n, warm)
        # the same, waited for through jax.block_until_ready (what the pytree rows pay)
        pytree_wait = time_calls(lambda c: (floor(c[0]),), (x,), n, warm)
        # the packed convention's floor: two vectors in, two out, no arithmetic to speak of
        floor2 = jax.jit(lambda v, w: (v + 1, w[:7]))
        w = jnp.zeros(21)
        baseline_packed = time_calls(lambda v: floor2(v, w)[0], x, n, warm)
        # two in, one out: what a layout with the torque inside the state vector would cost
        floor21 = jax.jit(lambda v, w: v + w[:7])
        baseline_one_out = time_calls(lambda v: floor21(v, w), x, n, warm)
        # and with the readings from numpy and the "torque" back into numpy (a robot's loop)
        baseline_host_io = time_calls(_host_io(floor2, np.zeros(21)), x, n, warm)
        # the tick's floor: two in, one out, the first donated (PackedStep.tick's convention)
        floor_tick = jax.jit(lambda v, w: v + w[:7], donate_argnums=0)
        baseline_tick = time_calls(lambda v: floor_tick(v, w), np.zeros(7), n, warm)
        # read back as a copy (np.array), as PackedStep.torque does: a np.asarray view kept
        # alive would pin the buffer, and JAX would skip the next call's donation silently
        baseline_tick_host_io = time_calls(
            _tick_host_io(floor_tick, np.array, np.zeros(21)), np.zeros(7), n, warm
        )
    results = {}
    for name in controllers.names():
        try:
            results[name] = measure(name, n, warm)
        except Exception as e:  # noqa: BLE001  (report, do not abort the other controllers)
            results[name] = {"error": f"{type(e).__name__}: {e}"}
        save_partial("step_latency", {"dispatch_floor": baseline, "controllers": results})
    if dev.platform == "cpu":
        ok = [k for k, v in results.items() if "error" not in v]
        for k, v in sync_packed(ok, n, warm).items():
            if "error" in v:
                results[k]["step_packed_sync"] = v
            else:  # step_packed_sync, step_packed_host_io_sync, step_tick_sync, ...
                results[k].update({f"{row}_sync": t for row, t in v.items()})
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "device_kind": jax.devices()[0].device_kind,
        "timed_on": dev.device_kind,
        "jax": jax.__version__,
        "x64": bool(jax.config.jax_enable_x64),
        "quick": quick,
        "dispatch_floor": baseline,
        "dispatch_floor_pytree_wait": pytree_wait,
        "dispatch_floor_packed": baseline_packed,
        "dispatch_floor_packed_host_io": baseline_host_io,
        "dispatch_floor_two_in_one_out": baseline_one_out,
        "dispatch_floor_tick": baseline_tick,
        "dispatch_floor_tick_host_io": baseline_tick_host_io,
        "controllers": results,
    }


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
