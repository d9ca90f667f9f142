"""The same exported artifact in our MJX FR3 plant, for the sim-to-sim check against
``franka-sim`` driven through libfranka.

Both sides step the same MJCF (``assets/fr3.xml``) at 1 ms with gravity compensated and no
friction, from the same start (the robot's first reading), through the same goal sequence
with the same artifact. What differs is the loop: in MJX the torque computed from tick
k's reading acts on tick k's step, in one XLA program; through libfranka it goes over UDP
to a server whose physics thread applies whatever command it holds at its next step, in
another MuJoCo release (franka-sim pins mujoco < 3.3), and our 900 Nm/s rate limit sits in
between (the MJX plant has the FCI's 1000 Nm/s). The curves' difference measures that.

    d(t) = e_libfranka(t) - e_mjx(t),   e(t) = mean_j |q_j(t) - q_goal,j(t)|

reported as max |d|, RMS d and the end-of-hold errors of both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from maic_jax import fr3
from maic_jax.robot.loop import DT
from maic_jax.robot.outputs import mean_goal_error
from maic_jax.robot.sources import load_artifact_loader


def simulate(
    artifact: str | Path,
    q0: np.ndarray,
    goals: np.ndarray,
    hold_s: float,
    dq0: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Run an exported artifact (readings ``q``, ``dq``) in the MJX FR3 plant.

    Args:
        artifact: the artifact directory.
        q0: (7,) start angles, rad.
        goals: (G, 7) goals, rad, each held ``hold_s``.
        hold_s: seconds per goal.
        dq0: (7,) start velocities, rad/s (default 0).

    Returns:
        ``t`` (T,) s, ``q`` (T, 7) the reading of each tick, rad, ``goal`` (T,) goal index,
        ``tau`` (T, 7) the plant's applied torque, Nm.

    Raises:
        ValueError: an artifact whose readings are not exactly ``q, dq``.
    """
    import jax
    import jax.numpy as jnp

    from maic_jax import plant as plant_lib

    ctrl = load_artifact_loader(artifact).load(artifact, platform="cpu")
    if list(ctrl.readings) != ["q", "dq"] or list(ctrl.goal_fields) != ["q"]:
        raise ValueError(f"{artifact}: the MJX check takes q, dq controllers, not {ctrl.readings}")
    dtype = jnp.dtype(ctrl.dtype)
    init_call = ctrl.functions["init"].exported.call
    step_call = ctrl.functions["step"].exported.call
    plant = plant_lib.make_plant(fr3.mj_model())
    model = plant.model
    if jnp.dtype(model.opt.timestep.dtype) != dtype:
        raise ValueError(
            f"{artifact}: a {dtype} artifact, a {model.opt.timestep.dtype} plant; run under the "
            "matching precision (maic_jax.precision.configure)"
        )
    dist = plant_lib.no_disturbance(1, dtype)
    goals_j = jnp.asarray(goals, dtype)
    hold = int(round(hold_s / DT))
    n = hold * len(goals)
    dq0 = np.zeros(7) if dq0 is None else dq0

    @jax.jit
    def roll(q0, dq0):
        ps = plant_lib.init(plant, model, q0, jax.random.PRNGKey(0), dq0)
        cs = tuple(init_call(q0[None], dq0[None]))

        def tick(carry, k):
            ps, cs = carry
            obs = plant_lib.observe(dist, ps)
            gi = jnp.minimum(k // hold, len(goals) - 1)
            out = step_call(*cs, obs.q[None], obs.dq[None], goals_j[gi][None])
            ps2 = plant_lib.step(plant, model, dist, ps, out[-1][0])
            return (ps2, tuple(out[:-1])), (obs.q, gi, ps2.tau)

        _, (q, gi, tau) = jax.lax.scan(tick, (ps, cs), jnp.arange(n))
        return q, gi, tau

    q, gi, tau = roll(jnp.asarray(q0, dtype), jnp.asarray(dq0, dtype))
    return {
        "t": np.arange(n) * DT,
        "q": np.asarray(q),
        "goal": np.asarray(gi),
        "tau": np.asarray(tau),
    }


def compare(
    robot_log: dict[str, np.ndarray], mjx: dict[str, np.ndarray], goals: np.ndarray, hold_s: float
) -> dict[str, Any]:
    """The goal-error curves of the two runs and their difference.

    Args:
        robot_log: the robot run's 1 kHz log (``q``, ``goal``).
        mjx: :func:`simulate`'s output.
        goals: (G, 7) the goals, rad.
        hold_s: seconds per goal.

    Returns:
        ``t``, ``e_robot``, ``e_mjx`` (T,) rad and ``summary``: ``max_abs_diff``,
        ``rms_diff`` (rad), per goal the end-of-hold errors of both and their difference.
    """
    n = min(len(robot_log["q"]), len(mjx["q"]))
    e_r = mean_goal_error(robot_log["q"][:n], robot_log["goal"][:n], goals)
    e_m = mean_goal_error(mjx["q"][:n], mjx["goal"][:n], goals)
    d = e_r - e_m
    hold = int(round(hold_s / DT))
    ends = []
    for g in range(len(goals)):
        i = min((g + 1) * hold, n) - 1
        if i >= g * hold:
            ends.append(
                {
                    "goal": g + 1,
                    "t_s": float((i + 1) * DT),
                    "e_robot": float(e_r[i]),
                    "e_mjx": float(e_m[i]),
                    "diff": float(d[i]),
                }  # fmt: skip
            )
    summary = {
        "ticks": int(n),
        "max_abs_diff": float(np.abs(d).max()),
        "t_max_abs_diff_s": float(np.argmax(np.abs(d)) * DT),
        "rms_diff": float(np.sqrt(np.mean(d**2))),
        "end_of_hold": ends,
    }
    return {"t": np.arange(n) * DT, "e_robot": e_r, "e_mjx": e_m, "summary": summary}


def figure(cmp: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """Overlay of the two goal-error curves (log scale) above their difference.

    Args:
        cmp: :func:`compare`'s output.
        path: the PNG file.
        title: the figure title.

    Returns:
        The path written.
    """
    from maic_jax.plots import plt, save_figure  # the file-only Agg backend

    t = cmp["t"]
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 4.6), dpi=120, sharex=True,
                               gridspec_kw={"height_ratios": [2, 1]})  # fmt: skip
    a.plot(t, cmp["e_mjx"], lw=1.2, label="MJX FR3 plant (our rollout)")
    a.plot(t, cmp["e_robot"], lw=1.0, ls="--", label="franka-sim via libfranka (pylibfranka)")
    a.set_yscale("log")
    a.set_ylabel("mean |q - q_goal| [rad]")
    a.grid(alpha=0.3)
    a.legend(fontsize=7)
    b.plot(t, (cmp["e_robot"] - cmp["e_mjx"]) * 1e3, lw=0.8, color="k")
    b.set_ylabel("difference [mrad]")
    b.set_xlabel("time [s]")
    b.grid(alpha=0.3)
    if title:
        a.set_title(title, fontsize=9)
    return save_figure(fig, path)


def figure_many(cmps: dict[str, dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """:func:`figure` for several robot runs against their MJX twins: the MJX curve of the
    first, every robot curve, and each run's difference.

    Args:
        cmps: label -> :func:`compare`'s output.
        path: the PNG file.
        title: the figure title.

    Returns:
        The path written.
    """
    from maic_jax.plots import plt, save_figure  # the file-only Agg backend

    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 4.8), dpi=120, sharex=True,
                               gridspec_kw={"height_ratios": [2, 1]})  # fmt: skip
    first = next(iter(cmps.values()))
    a.plot(first["t"], first["e_mjx"], lw=1.6, color="k", alpha=0.5,
           label="MJX FR3 plant (our rollout)")  # fmt: skip
    for label, c in cmps.items():
        s = c["summary"]
        a.plot(c["t"], c["e_robot"], lw=0.9, ls="--", label=f"franka-sim via libfranka, {label}")
        b.plot(c["t"], (c["e_robot"] - c["e_mjx"]) * 1e3, lw=0.8,
               label=f"{label}: max |d| {s['max_abs_diff'] * 1e3:.2f} mrad")  # fmt: skip
    a.set_yscale("log")
    a.set_ylabel("mean |q - q_goal| [rad]")
    a.grid(alpha=0.3)
    a.legend(fontsize=7)
    b.set_ylabel("d = robot - MJX [mrad]")
    b.set_xlabel("time [s]")
    b.grid(alpha=0.3)
    b.legend(fontsize=7)
    if title:
        a.set_title(title, fontsize=9)
    return save_figure(fig, path)
