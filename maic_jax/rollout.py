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
``mu_q - q_obs``, the end-effector reconstruction error ``|ee_pred - FK(q_obs)|`` and the
image reconstruction error, when the controller's ``readout`` provides them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from maic_jax import kinematics, panda
from maic_jax import plant as plant_lib
from maic_jax import scenarios as scen
from maic_jax.types import Controller, Goal, Obs

PHASES = ("full", "transient", "steady")
#: Errors accumulated per phase: name -> number of components per sample.
ERRORS = {"goal": 7, "perception": 7, "ee": 1, "image": 1}


class Timing(NamedTuple):
    """Static timing of a protocol, in ticks."""

    n_steps: int
    hold_steps: int
    transient_steps: int
    log_every: int

    @property
    def n_logs(self) -> int:
        return self.n_steps // self.log_every


def timing(sc: scen.Scenario, dt: float, duration_s: float | None = None, log_every: int = 10):
    duration_s = sc.duration_s if duration_s is None else duration_s
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration_s}")
    if log_every < 1:
        raise ValueError(f"log_every must be >= 1, got {log_every}")
    n_steps = int(round(duration_s / dt))
    n_steps = max(log_every, n_steps - n_steps % log_every)
    return Timing(
        n_steps=n_steps,
        hold_steps=int(round(sc.hold_s / dt)),
        transient_steps=int(round(sc.transient_s / dt)),
        log_every=log_every,
    )


def make_goals(
    sc: scen.Scenario, senses: tuple[str, ...], dtype, camera: Callable | None = None
) -> Goal:
    """The scenario's goals as a Goal pytree with a leading goal axis (G, ...)."""
    q = jnp.asarray(sc.goals_array, dtype)
    ee = jax.vmap(kinematics.flange_position)(q) if "ee" in senses else None
    image = None
    if "image" in senses:
        if camera is None:
            raise ValueError("goal images need a camera")
        image = jax.vmap(camera)(q)
    return Goal(q=q, ee=ee, image=image)


class Carry(NamedTuple):
    plant: plant_lib.PlantState
    ctrl: Any
    acc: dict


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


def simulate(
    plant: plant_lib.Plant,
    controller: Controller,
    tm: Timing,
    params,
    dist: plant_lib.Disturbance,
    key: jax.Array,
    model: mjx.Model,
    goals: Goal,
    q0: jax.Array,
    camera: Callable | None = None,
    log: bool = True,
):
    """Run one arm through the protocol. Returns (final Carry, logs or None).

    ``logs`` (one row per log tick): ``t`` (), ``q`` (7,), ``tau`` (7,), ``goal`` () index,
    plus the controller's readout entries.
    """
    dtype = model.opt.timestep.dtype
    senses = controller.senses
    n_goals = goals.q.shape[0]
    ps = plant_lib.init(plant, model, q0, key)
    obs0 = plant_lib.observe(dist, ps, senses, camera)
    cs = controller.init(params, obs0)

    def segment(tick):
        seg = jnp.minimum(tick // tm.hold_steps, n_goals - 1)
        in_seg = tick - seg * tm.hold_steps
        transient = in_seg < tm.transient_steps
        return seg, jnp.stack([jnp.asarray(True), transient, ~transient])

    def control_tick(c: Carry, _):
        ps = c.plant
        obs = plant_lib.observe(dist, ps, senses, camera)
        seg, mask = segment(ps.tick)
        goal = jax.tree.map(lambda g: g[seg], goals)
        cs, tau = controller.step(params, c.ctrl, obs, goal)
        q_true, _ = plant_lib.true_state(ps)
        acc = dict(c.acc)
        acc["goal"] = _accumulate(acc["goal"], q_true - goal.q, mask, True)
        ps = plant_lib.step(plant, model, dist, ps, tau)
        return Carry(ps, cs, acc), None

    def log_tick(c: Carry, _):
        c, _ = jax.lax.scan(control_tick, c, None, length=tm.log_every)
        ps = c.plant
        obs = plant_lib.observe(dist, ps, senses, camera)
        seg, mask = segment(ps.tick)
        ro = controller.readout(params, c.ctrl, obs)
        acc = dict(c.acc)
        if "mu_q" in ro:
            acc["perception"] = _accumulate(acc["perception"], ro["mu_q"] - obs.q, mask, True)
        if "ee" in ro:
            ee_obs = kinematics.flange_position(obs.q)
            err = jnp.linalg.norm(ro["ee"] - ee_obs)[None]
            acc["ee"] = _accumulate(acc["ee"], err, mask, True)
        if "image_err" in ro:
            acc["image"] = _accumulate(acc["image"], jnp.reshape(ro["image_err"], (1,)), mask, True)
        row = None
        if log:
            q_true, _ = plant_lib.true_state(ps)
            row = {
                "t": ps.tick.astype(dtype) * model.opt.timestep,
                "q": q_true,
                "tau": ps.tau,
                "goal": seg,
                **{k: v for k, v in ro.items() if jnp.ndim(v) <= 1},
            }
        return Carry(ps, c.ctrl, acc), row

    carry = Carry(ps, cs, _zero_acc(dtype))
    carry, logs = jax.lax.scan(log_tick, carry, None, length=tm.n_logs)
    return carry, logs


class Result(NamedTuple):
    """Batched outcome: ``acc`` per-arm error sums, ``flags`` per-arm safety flags,
    ``logs`` (arms, n_logs, ...) or None, ``final`` the final Carry."""

    acc: dict
    flags: dict
    logs: dict | None
    final: Carry


def make_runner(
    plant: plant_lib.Plant,
    controller: Controller,
    tm: Timing,
    *,
    params_in_axes=None,
    model_in_axes=None,
    camera: Callable | None = None,
    log: bool = True,
):
    """A jitted batched rollout ``(params, dists, keys, model, goals, q0) -> Result``.

    ``dists`` and ``keys`` carry the arm axis (0); ``params`` and ``model`` are shared
    unless their ``in_axes`` say otherwise (a gain sweep: ``params_in_axes=0``; domain
    randomisation: ``model_in_axes=scenarios.model_in_axes(model)``).
    """

    def one(params, dist, key, model, goals, q0):
        carry, logs = simulate(
            plant, controller, tm, params, dist, key, model, goals, q0, camera, log
        )
        ps = carry.plant
        flags = {
            "n_bad_torque": ps.n_bad_torque,
            "over_limit": ps.over_limit,
            "diverged": ps.diverged,
        }
        return Result(acc=carry.acc, flags=flags, logs=logs, final=carry)

    batched = jax.vmap(one, in_axes=(params_in_axes, 0, 0, model_in_axes, None, None))
    return jax.jit(batched)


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
    """Convenience: run ``n_arms`` arms of one scenario (seeded) and return a Result."""
    plant = scen.build_plant(sc) if plant is None else plant
    dtype = plant.model.opt.timestep.dtype
    params = controller.default_params() if params is None else params
    if controller.validate is not None:
        params = controller.validate(params)
    tm = timing(sc, plant.dt, duration_s, log_every)
    keys = jax.random.split(jax.random.PRNGKey(seed), 2 * n_arms)
    dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys[:n_arms])
    goals = make_goals(sc, controller.senses, dtype, camera)
    runner = make_runner(plant, controller, tm, camera=camera, log=log)
    q0 = jnp.asarray(sc.start, dtype)
    return runner(params, dists, keys[n_arms:], plant.model, goals, q0)


def q0_array(sc: scen.Scenario, dtype) -> jax.Array:
    return jnp.asarray(sc.start, dtype)


__all__ = [
    "ERRORS",
    "PHASES",
    "Result",
    "Timing",
    "make_goals",
    "make_runner",
    "run",
    "simulate",
    "timing",
    "Obs",
    "panda",
]
