"""Export a controller and run the artifact in a paced 1 kHz loop against a MuJoCo plant.

What you learn: the path from the library to a robot's control loop. `maic_jax.export`
serialises the controller's ``init`` and ``step`` (StableHLO, params baked in) into a
directory with a copy of `maic_jax/export_loader.py`; that one file, which needs only jax
and numpy, checks and loads the artifact. The loop below is what a robot-side process runs
every millisecond: read q and dq, call ``step`` (batch of one arm), send the torque. The
plant is C MuJoCo stepping the bundled Panda behind an FCI emulation (non-finite -> 0,
clip to tau_max, the 1000 Nm/s rate limit; gravity compensated by the model), as in
``demo/realtime_demo.py``, which also splits the loop over two processes and a socket.

    python examples/export_and_loop.py                      # AIC, 2 s (2000 ticks)
    python examples/export_and_loop.py --controller ic --ticks 500 --no-pace

The report: the controller's compute time per tick (p50 / p99 / max), the ticks whose call
overran the 1 ms period, and the joint error to the goal at the end.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import maic_jax  # noqa: F401  (sets the XLA CPU flag before jax starts)


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="aic", help="a controller without images")
    ap.add_argument("--ticks", type=int, default=2000, help="1 ms ticks")
    ap.add_argument("--out", default="runs/examples/artifact", help="the artifact directory")
    ap.add_argument("--no-pace", action="store_true", help="run as fast as possible")
    a = ap.parse_args(argv)

    import mujoco
    import numpy as np

    from maic_jax import export, panda

    art = export.export(a.controller, a.out, platforms=("cpu",))  # lowered for this CPU only
    # load it with the copy of the loader beside the artifact, as a robot process would
    spec = importlib.util.spec_from_file_location("export_loader", Path(art) / "export_loader.py")
    loader = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loader)
    ctrl = loader.load(art)
    if "image" in ctrl.readings:
        raise SystemExit(f"{ctrl.name} needs camera images; pick a controller without")
    fdt = np.dtype(ctrl.dtype)

    m = panda.mj_model()  # the model the artifact was exported for (hash in its metadata)
    d = mujoco.MjData(m)
    dt = float(m.opt.timestep)  # 1 ms
    tau_max = np.asarray(ctrl.torque_limits["tau_max"])
    max_delta = float(ctrl.torque_limits["tau_rate_max"]) * dt
    d.qpos[:7] = panda.HOME
    mujoco.mj_forward(m, d)
    goal_q = panda.GOALS[0]
    flange = m.site("flange").id

    def reading() -> dict:  # the arm's readings, batch of one: (1, 7) each
        obs = {"q": d.qpos[:7][None].astype(fdt), "dq": d.qvel[:7][None].astype(fdt)}
        if "ee" in ctrl.readings:
            obs["ee"] = d.site_xpos[flange][None].astype(fdt)
        return obs

    goal = {"q": goal_q[None].astype(fdt)}
    if "ee" in ctrl.goal_fields:
        d2 = mujoco.MjData(m)
        d2.qpos[:7] = goal_q
        mujoco.mj_kinematics(m, d2)
        goal["ee"] = d2.site_xpos[flange][None].astype(fdt)

    state = ctrl.init(reading())
    for _ in range(3):  # the first calls compile; run them before the clock starts
        ctrl.step(state, reading(), goal)

    applied = np.zeros(7)
    compute, overruns = [], 0
    t0 = time.perf_counter()
    for k in range(a.ticks):
        if not a.no_pace:  # wait for this tick's slot t0 + k dt
            while time.perf_counter() < t0 + k * dt:
                pass
        c0 = time.perf_counter()
        obs = reading()
        if ctrl.slow_step is not None and k % ctrl.slow_every == 0:
            state = ctrl.slow_step(state, obs, goal)  # the slow update comes first
        state, tau = ctrl.step(state, obs, goal)
        cmd = np.asarray(tau, np.float64)[0]  # (7,) Nm, before the FCI
        compute.append(time.perf_counter() - c0)
        overruns += compute[-1] > dt
        # the FCI: non-finite -> 0, clip, rate limit; the model compensates gravity
        cmd = np.clip(np.where(np.all(np.isfinite(cmd)), cmd, 0.0), -tau_max, tau_max)
        applied = applied + np.clip(cmd - applied, -max_delta, max_delta)
        d.ctrl[:7] = applied
        mujoco.mj_step(m, d)
        if "ee" in ctrl.readings:  # the flange site for the next reading
            mujoco.mj_kinematics(m, d)

    us = np.percentile(np.asarray(compute) * 1e6, [50, 99, 100])
    err = float(np.max(np.abs(d.qpos[:7] - goal_q)))
    print(
        f"{ctrl.name} from {art}: {a.ticks} ticks in {time.perf_counter() - t0:.2f} s; "
        f"compute p50 {us[0]:.0f} us, p99 {us[1]:.0f} us, max {us[2]:.0f} us; "
        f"{overruns} ticks over 1 ms; max |q - q_goal| {err:.4f} rad at the end"
    )
    return {"p50_us": float(us[0]), "overruns": overruns, "final_error": err}


if __name__ == "__main__":
    main()
