"""Closed-loop rollouts: one ``lax.scan`` over control ticks, ``vmap`` over arms.

One tick (1 kHz)::

    obs = plant.observe(...);  goal = goals[segment(t)]
    ctrl_state, tau = controller.step(params, ctrl_state, obs, goal)
    plant_state = plant.step(..., tau)

The scan is nested: an outer scan over log ticks (every ``log_every`` ticks, default 10 ->
100 Hz) around an inner scan of control ticks, so an 80 s protocol for many arms fits in
memory. The Table 1 metrics are reduced on device while the arm runs: per phase
(full, transient, steady) the count, sum and sum of squares of the joint goal error
``q - q_goal`` (every tick), and at log rate the same for the perception error
``mu_q - q_true`` (against the true joint angles, not the reading: under sensor noise the
belief is a filter, and its error is what the noise leaves in it), the end-effector
reconstruction error ``|ee_pred - FK(q_true)|`` and the image reconstruction error
``||x_v - g_v(z)||_F`` (against the frame the controller was given), when the controller's
``readout`` provides them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int
from mujoco import mjx

from maic_jax import kinematics
from maic_jax import plant as plant_lib
from maic_jax import scenarios as scen
from maic_jax.types import Controller, Goal, Obs, PyTree

PHASES = ("full", "transient", "steady")
#: Errors accumulated per phase: name -> number of components per sample.
ERRORS = {"goal": 7, "perception": 7, "ee": 1, "image": 1}
#: readout key -> the error kind :func:`simulate` accumulates from it (``mu_q`` against the
#: true joints, ``ee`` against the true flange position, ``image_err`` as it is)
READOUT_ERRORS = {"mu_q": "perception", "ee": "ee", "image_err": "image"}


class Timing(NamedTuple):
    """Static timing of a protocol, in ticks."""

    n_steps: int
    hold_steps: int
    transient_steps: int
    log_every: int

    @property
    def n_logs(self) -> int:
        """Log ticks of the protocol: ``n_steps // log_every``."""
        return self.n_steps // self.log_every


def timing(
    sc: scen.Scenario,
    dt: float,
    duration_s: float | None = None,
    log_every: int = 10,
    block: int = 1,
) -> Timing:
    """Ticks of a protocol; ``n_steps`` is rounded down to a multiple of the log period and
    of ``block`` (a controller's slow period).

    Args:
        sc: the scenario (its hold and transient).
        dt: the control tick, s.
        duration_s: the protocol's length, s (default: the scenario's, ``hold_s`` per goal).
        log_every: ticks between log rows (10: 100 Hz).
        block: the controller's slow period in ticks (``slow_every``; 0 or 1: none).

    Returns:
        The :class:`Timing`.

    Raises:
        ValueError: a duration that is not a positive number, or ``log_every < 1``.
    """
    duration_s = sc.duration_s if duration_s is None else duration_s
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration_s}")
    if log_every < 1:
        raise ValueError(f"log_every must be >= 1, got {log_every}")
    n_steps = int(round(duration_s / dt))
    unit = int(np.lcm(log_every, max(block, 1)))
    n_steps = max(unit, n_steps - n_steps % unit)
    return Timing(
        n_steps=n_steps,
        hold_steps=int(round(sc.hold_s / dt)),
        transient_steps=int(round(sc.transient_s / dt)),
        log_every=log_every,
    )


def make_goals(
    sc: scen.Scenario, senses: tuple[str, ...], dtype, camera: Callable | None = None
) -> Goal:
    """The scenario's goals as a Goal pytree with a leading goal axis (G, ...).

    Args:
        sc: the scenario.
        senses: the controller's senses: ``"ee"`` adds the goals' flange positions, ``"image"``
            their camera images.
        dtype: the float dtype.
        camera: ``q -> (H, W)`` image, for the image sense.

    Returns:
        The :class:`~maic_jax.types.Goal`: q (G, 7) rad; ee (G, 3) m and image (G, H, W) when asked
        for.

    Raises:
        ValueError: the image sense without a camera.
    """
    q = jnp.asarray(sc.goals_array, dtype)
    ee = jax.vmap(kinematics.flange_position)(q) if "ee" in senses else None
    image = None
    if "image" in senses:
        if camera is None:
            raise ValueError("goal images need a camera")
        # jitted: run eagerly, the camera's MJX kinematics go op by op (~15 s on a CPU)
        image = jax.jit(jax.vmap(camera))(q)
    return Goal(q=q, ee=ee, image=image)


#: Per-phase error sums of one error kind: ``n``, ``sum``, ``sq``, ``absmax``, each (3,)
#: over the phases (full, transient, steady); ``n`` counts scalar samples.
ErrorSums = dict[str, Float[Array, "3"]]


class Carry(NamedTuple):
    """The rollout's loop state for one arm (a leading arm axis once batched).

    plant: the plant's state. ctrl: the controller's state. acc: error kind (:data:`ERRORS`)
    -> :data:`ErrorSums`. image: (H, W) the camera frame held between frames (image sense
    only, else None). reading: this tick's readings (:class:`~maic_jax.types.Obs` without
    the image), taken at the end of the previous tick's plant step and carried, not
    recomputed where they are used (see ``control_tick`` in :func:`simulate`).
    """

    plant: plant_lib.PlantState
    ctrl: PyTree
    acc: dict[str, ErrorSums]
    image: Float[Array, "H W"] | None = None
    reading: Obs | None = None


def _zero_acc(dtype) -> dict:
    acc = {}
    for name, k in ERRORS.items():
        acc[name] = {
            "n": jnp.zeros((3,), dtype),
            "sum": jnp.zeros((3,), dtype),
            "sq": jnp.zeros((3,), dtype),
            "absmax": jnp.zeros((3,), dtype),
        }
        del k
    return acc


def _accumulate(entry: dict, err: jax.Array, phase_mask: jax.Array, valid) -> dict:
    """Add one sample of an error vector to the per-phase sums (mask: (3,) bool)."""
    w = (phase_mask & valid).astype(entry["n"].dtype)
    k = err.size
    return {
        "n": entry["n"] + w * k,
        "sum": entry["sum"] + w * jnp.sum(err),
        "sq": entry["sq"] + w * jnp.sum(err**2),
        "absmax": jnp.maximum(entry["absmax"], w * jnp.max(jnp.abs(err))),
    }


def _block_sizes(tm: Timing, slow_every: int) -> int:
    """Check the slow period against the log period; returns the slow period (0 = none)."""
    if slow_every <= 0:
        return 0
    big, small = max(slow_every, tm.log_every), min(slow_every, tm.log_every)
    if big % small:
        raise ValueError(
            f"controller period {slow_every} ticks must divide or be a multiple of the "
            f"log period {tm.log_every} ticks"
        )
    if tm.n_steps % big:
        raise ValueError(f"n_steps {tm.n_steps} is not a multiple of {big} ticks")
    return slow_every


def simulate(
    *,
    plant: plant_lib.Plant,
    controller: Controller,
    tm: Timing,
    params: PyTree,
    dist: plant_lib.Disturbance,
    key: Array,
    model: mjx.Model,
    goals: Goal,
    q0: Float[Array, "7"],
    camera: Callable[[Array], Array] | None = None,
    log: bool = True,
    carry: Carry | None = None,
) -> tuple[Carry, dict[str, Array] | None]:
    """Run one arm through the protocol (keyword arguments only).

    Args:
        plant: the static plant.
        controller: the controller.
        tm: the protocol's timing (static).
        params: the controller's params.
        dist: this arm's disturbance.
        key: this arm's PRNG key (sensor noise).
        model: the MJX model to step.
        goals: the goal sequence, a leading goal axis (G, ...).
        q0: (7,) rad, the start configuration.
        camera: ``q -> (H, W)`` image, for a controller with the image sense.
        log: record log rows.
        carry: the initial Carry (default :func:`initial_carry`).

    Returns:
        ``(final Carry, logs or None)``; ``logs`` has one row per log tick: ``t`` (),
        ``q`` (7,), ``tau`` (7,), ``goal`` () index, plus the controller's readout entries
        of rank <= 1.
    """
    dtype = model.opt.timestep.dtype
    senses = controller.senses
    tick_senses = tuple(s for s in senses if s != "image")
    wants_image = "image" in senses
    slow = _block_sizes(tm, controller.slow_every)
    if wants_image and not slow:
        raise ValueError("a controller with the image sense must set slow_every (the camera rate)")
    if wants_image and camera is None:
        raise ValueError("the controller needs images: pass a camera to the rollout")
    n_goals = goals.q.shape[0]

    def read(c: Carry, image):
        return c.reading._replace(image=image) if wants_image else c.reading

    def segment(tick):
        seg = jnp.minimum(tick // tm.hold_steps, n_goals - 1)
        in_seg = tick - seg * tm.hold_steps
        transient = in_seg < tm.transient_steps
        return seg, jnp.stack([jnp.asarray(True), transient, ~transient])

    def goal_at(tick):
        seg, _ = segment(tick)
        return jax.tree.map(lambda g: g[seg], goals)

    def control_tick(c: Carry, _):
        ps = c.plant
        obs = read(c, c.image)
        _, mask = segment(ps.tick)
        goal = goal_at(ps.tick)
        cs, tau = controller.step(params, c.ctrl, obs, goal)
        q_true, _ = plant_lib.true_state(ps)
        acc = dict(c.acc)
        acc["goal"] = _accumulate(acc["goal"], q_true - goal.q, mask, True)
        ps = plant_lib.step(plant, model, dist, ps, tau)
        # The next tick's readings, made here and carried across the loop boundary: made at
        # their point of use, XLA:CPU fused the sensor-noise draw (an erf_inv polynomial)
        # into the controller's wide fusions (MAIC-GP's 500-point kernel) and recomputed it
        # for every element: ~250 us a tick.
        reading = plant_lib.observe(dist, ps, tick_senses)
        return c._replace(plant=ps, ctrl=cs, acc=acc, reading=reading), None

    def ticks(c: Carry, n: int) -> Carry:
        return jax.lax.scan(control_tick, c, None, length=n)[0]

    def frame_and_slow_step(c: Carry) -> Carry:
        """The camera frame (held until the next) and the controller's slow update."""
        image = camera(plant_lib.true_state(c.plant)[0]) if wants_image else c.image
        cs = c.ctrl
        if controller.slow_step is not None:
            cs = controller.slow_step(params, cs, read(c, image), goal_at(c.plant.tick))
        return c._replace(ctrl=cs, image=image)

    def slow_block(c: Carry, n: int) -> Carry:
        """Camera frame and slow controller update, then ``n`` control ticks."""
        return ticks(frame_and_slow_step(c), n)

    def log_row(c: Carry):
        ps = c.plant
        obs = read(c, c.image)
        seg, mask = segment(ps.tick)
        ro = controller.readout(params, c.ctrl, obs)
        q_true, _ = plant_lib.true_state(ps)
        acc = dict(c.acc)
        errs = {}
        if "mu_q" in ro:
            errs["mu_q"] = ro["mu_q"] - q_true
        if "ee" in ro:
            errs["ee"] = jnp.linalg.norm(ro["ee"] - kinematics.flange_position(q_true))[None]
        if "image_err" in ro:
            errs["image_err"] = jnp.reshape(ro["image_err"], (1,))
        for key, err in errs.items():
            kind = READOUT_ERRORS[key]
            acc[kind] = _accumulate(acc[kind], err, mask, True)
        row = None
        if log:
            row = {
                "t": ps.tick.astype(dtype) * model.opt.timestep,
                "q": q_true,
                "tau": ps.tau,
                "goal": seg,
                **{k: v for k, v in ro.items() if jnp.ndim(v) <= 1},
            }
        return c._replace(acc=acc), row

    def log_period(c: Carry, _):
        if not slow:
            c = ticks(c, tm.log_every)
        elif slow <= tm.log_every:
            c = jax.lax.scan(
                lambda c, _: (slow_block(c, slow), None), c, None, length=tm.log_every // slow
            )[0]
        else:
            c = ticks(c, tm.log_every)
        return log_row(c)

    if carry is None:
        carry = initial_carry(plant, controller, params, dist, key, model, q0, camera)
    if slow > tm.log_every:
        # blocks of `slow` ticks, each holding slow // log_every log periods
        def block(c: Carry, _):
            c = frame_and_slow_step(c)
            return jax.lax.scan(log_period, c, None, length=slow // tm.log_every)

        carry, logs = jax.lax.scan(block, carry, None, length=tm.n_steps // slow)
        if logs is not None:
            logs = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), logs)
    else:
        carry, logs = jax.lax.scan(log_period, carry, None, length=tm.n_logs)
    return carry, logs


def initial_carry(
    plant: plant_lib.Plant,
    controller: Controller,
    params: PyTree,
    dist: plant_lib.Disturbance,
    key: Array,
    model: mjx.Model,
    q0: Float[Array, "7"],
    camera: Callable[[Array], Array] | None = None,
) -> Carry:
    """One arm's state at t = 0: plant at ``q0``, the controller's ``init`` on its first
    readings (and first camera frame), zero error sums.

    Args:
        plant: the static plant.
        controller: the controller.
        params: its params.
        dist: this arm's disturbance.
        key: this arm's PRNG key (sensor noise).
        model: the MJX model.
        q0: (7,) start configuration, rad.
        camera: ``q -> (H, W)`` image, for a controller with the image sense.

    Returns:
        The :class:`Carry` at t = 0.
    """
    dtype = model.opt.timestep.dtype
    wants_image = "image" in controller.senses
    tick_senses = tuple(s for s in controller.senses if s != "image")
    ps = plant_lib.init(plant, model, q0, key)
    image0 = camera(q0) if wants_image else None
    reading = plant_lib.observe(dist, ps, tick_senses)
    cs = controller.init(params, reading._replace(image=image0) if wants_image else reading)
    return Carry(ps, cs, _zero_acc(dtype), image0, reading)


class Flags(NamedTuple):
    """Per-arm safety flags, each with the arm axis A.

    n_bad_torque: ticks whose commanded torque was non-finite. over_limit: a joint left its
    range (a reflex stop: the arm was held from then on). diverged: the simulation became
    non-finite.
    """

    n_bad_torque: Int[Array, " A"]
    over_limit: Bool[Array, " A"]
    diverged: Bool[Array, " A"]


class Result(NamedTuple):
    """Batched outcome of a runner, every leaf with the arm axis A first.

    acc: error kind -> :data:`ErrorSums` with shapes (A, 3). flags: name -> (A,) flags
    (the fields of :class:`Flags`). logs: name -> (A, n_logs, ...) or None
    (:func:`simulate`). final_ctrl: the controllers' final states. final: the whole final
    :class:`Carry` or None (``make_runner(keep_final=...)``).
    """

    acc: dict[str, ErrorSums]
    flags: dict[str, Array]
    logs: dict[str, Array] | None
    final_ctrl: PyTree
    final: Carry | None


def make_runner(
    plant: plant_lib.Plant,
    controller: Controller,
    tm: Timing,
    *,
    params_in_axes=None,
    model_in_axes=None,
    camera: Callable | None = None,
    log: bool = True,
    keep_final: bool = False,
    arm_chunk: int | None = None,
    **removed: object,
) -> Callable[..., Result]:
    """A jitted batched rollout ``(params, dists, keys, model, goals, q0) -> Result``.

    ``dists`` and ``keys`` carry the arm axis (0); ``params`` and ``model`` are shared
    unless their ``in_axes`` say otherwise (a gain sweep: ``params_in_axes=0``; domain
    randomisation: ``model_in_axes=scenarios.model_in_axes(model)``). ``model=None`` runs
    ``plant.model`` as constants of the compiled program, which XLA can fold into MJX's
    step: 7% faster on the CPU than the model passed as an argument, but 10% slower on an
    H100 (``bench/loop_overhead.py``); :func:`model_arg` gives the backend's better choice.
    An arm that fails (a joint out of range, a diverged state) is held at rest from then on
    (:func:`maic_jax.plant.step`).

    Args:
        plant: the static plant.
        controller: the controller.
        tm: the protocol's timing.
        params_in_axes: ``in_axes`` of the params (None: shared; 0: one set per arm).
        model_in_axes: ``in_axes`` of the model (None: shared).
        camera: ``q -> (H, W)`` image, for a controller with the image sense.
        log: record log rows (``Result.logs``).
        keep_final: return the whole final Carry (the MJX data of every arm) in
            ``Result.final``; off, XLA drops the loop's carried MJX fields that nothing
            reads, which saves their memory traffic.
        arm_chunk: run the arms ``arm_chunk`` at a time inside the one compiled program
            (a ``jax.lax.map`` over chunks, each chunk vmapped as above, the remainder
            vmapped once more). Every intermediate array is then a chunk's, not the
            batch's: the device holds the whole batch's inputs and results but only one
            chunk's working state, and XLA compiles chunk-sized kernels. For batches past
            what one vmapped program compiles or fits in GPU memory, and on a CPU for speed
            at tens of thousands of arms, where a chunk's working state stays in cache
            (``python -m bench --only arm_chunk`` measures chunk sizes against one vmap).
            Each arm's arithmetic is unchanged; XLA may fuse a chunk's shapes differently,
            so results agree to rounding (1e-12 relative in float64). Needs
            ``model_in_axes=None`` and ``params_in_axes`` None or 0.

    Returns:
        The jitted runner; its ``model`` argument is ``plant.model``, a batched model, or
        None (see above).
    """
    if removed:
        raise TypeError(
            f"make_runner() got {sorted(removed)}: the plant always stops a failed arm "
            "(a reflex stop at the joint limits); drop the argument"
        )
    if arm_chunk is not None:
        if isinstance(arm_chunk, bool) or not isinstance(arm_chunk, int) or arm_chunk < 1:
            raise ValueError(f"arm_chunk must be a positive int or None, got {arm_chunk!r}")
        if model_in_axes is not None or params_in_axes not in (None, 0):
            raise ValueError(
                "arm_chunk needs model_in_axes=None and params_in_axes None or 0, got "
                f"{model_in_axes!r} and {params_in_axes!r}"
            )

    def resolve(model):
        return plant.model if model is None else model

    def init(params, dist, key, model, goals, q0):
        model = resolve(model)
        return initial_carry(plant, controller, params, dist, key, model, q0, camera)

    static = dict(plant=plant, controller=controller, tm=tm, camera=camera, log=log)

    def one(params, dist, key, model, goals, q0, carry):
        arrays = dict(params=params, dist=dist, key=key, model=resolve(model), goals=goals, q0=q0)
        carry, logs = simulate(**static, **arrays, carry=carry)
        ps = carry.plant
        flags = Flags(ps.n_bad_torque, ps.over_limit, ps.diverged)._asdict()
        final = carry if keep_final else None
        return Result(acc=carry.acc, flags=flags, logs=logs, final_ctrl=carry.ctrl, final=final)

    axes = (params_in_axes, 0, 0, model_in_axes, None, None)

    def batched(params, dist, key, model, goals, q0):
        # The initial carries are made by a vmap of their own, so that every carry leaf
        # enters the rollout's scans batched. Built inside the rollout's vmap, leaves such
        # as the tick counter and the error sums start unbatched and become batched in the
        # body; vmap's scan rule then batches the body twice to find that fixed point, at
        # every level of the nested scans (log period, camera block, ticks): most of the
        # rollout's tracing time.
        if model is None and model_in_axes is not None:
            raise ValueError("model_in_axes is set: pass the batched model, not None")
        carry = jax.vmap(init, in_axes=axes)(params, dist, key, model, goals, q0)
        return jax.vmap(one, in_axes=axes + (0,))(params, dist, key, model, goals, q0, carry)

    if arm_chunk is None:
        return jax.jit(batched)

    def chunked(params, dist, key, model, goals, q0):
        # The per-arm arguments are split into chunks; the shared ones are closed over.
        # Written out rather than lax.map(batch_size=...), which vmaps a one-arm function:
        # `batched` must see a chunk, to keep its separate vmap of the initial carries.
        per_arm = (params, dist, key) if params_in_axes == 0 else (dist, key)

        def run(xs):
            p, d, k = xs if params_in_axes == 0 else (params, *xs)
            return batched(p, d, k, model, goals, q0)

        n = jax.tree_util.tree_leaves(key)[0].shape[0]
        n_full = n - n % arm_chunk
        if n_full == 0:
            return run(per_arm)
        head = jax.tree_util.tree_map(
            lambda x: x[:n_full].reshape(n_full // arm_chunk, arm_chunk, *x.shape[1:]), per_arm
        )
        out = jax.tree_util.tree_map(
            lambda y: y.reshape(n_full, *y.shape[2:]), jax.lax.map(run, head)
        )
        if n_full == n:
            return out
        tail = run(jax.tree_util.tree_map(lambda x: x[n_full:], per_arm))
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), out, tail)

    return jax.jit(chunked)


def fold_model_default() -> bool:
    """Whether the plant's model runs folded into a compiled rollout by default: on a CPU
    backend (7% faster), not on a GPU (10% slower on an H100; ``bench/loop_overhead.py``).

    Returns:
        True on a CPU backend, False otherwise.
    """
    return jax.default_backend() == "cpu"


def model_arg(plant: plant_lib.Plant, fold: bool | None = None) -> Any:
    """The runner's ``model`` argument that runs ``plant.model``: None (folded in as
    constants) where ``fold``, else the model itself (passed as an argument); ``fold=None``
    takes :func:`fold_model_default`.

    Args:
        plant: the plant.
        fold: fold the model into the program (None: :func:`fold_model_default`).

    Returns:
        None or ``plant.model``.
    """
    if fold is None:
        fold = fold_model_default()
    return None if fold else plant.model


def run(
    controller: Controller,
    sc: scen.Scenario,
    *,
    params=None,
    n_arms: int = 1,
    seed: int = 0,
    duration_s: float | None = None,
    log_every: int = 10,
    log: bool = True,
    camera: Callable | None = None,
    plant: plant_lib.Plant | None = None,
):
    """Convenience: run ``n_arms`` arms of one scenario (seeded) and return a Result.

    Args:
        controller: the controller.
        sc: the scenario.
        params: the controller's params (default: its ``default_params()``), validated.
        n_arms: arms, each with its own seeded disturbance and sensor noise.
        seed: the seed of the arms' keys.
        duration_s: the protocol's length, s (default: the scenario's).
        log_every: ticks between log rows.
        log: record log rows.
        camera: ``q -> (H, W)`` image, for a controller with the image sense.
        plant: the plant (default: :func:`maic_jax.scenarios.build_plant` of ``sc``).

    Returns:
        The batched :class:`Result` (arm axis first): error sums, flags, logs.
    """
    plant = scen.build_plant(sc) if plant is None else plant
    dtype = plant.model.opt.timestep.dtype
    params = controller.default_params() if params is None else params
    if controller.validate is not None:
        params = controller.validate(params)
    tm = timing(sc, plant.dt, duration_s, log_every, controller.slow_every)
    keys = jax.random.split(jax.random.PRNGKey(seed), 2 * n_arms)
    dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys[:n_arms])
    goals = make_goals(sc, controller.senses, dtype, camera)
    runner = make_runner(plant, controller, tm, camera=camera, log=log)
    q0 = jnp.asarray(sc.start, dtype)
    return runner(params, dists, keys[n_arms:], model_arg(plant), goals, q0)
