"""The robot bridge against a real libfranka-protocol server (``franka-sim``), and the FR3 model.

One ``franka-sim`` server (MuJoCo FR3, our ``assets/fr3.xml``) serves this module on
127.0.0.1:1337 with ``--enforce-motion-limits --enforce-comm-constraints``; it is started by
PID and stopped by PID in the fixture's teardown. The server tests skip, saying why, only
when pylibfranka or franka-sim is not installed or the server cannot start. The server keeps
the arm where the last test left it, so the tests run in file order (one file, one worker).

Must-show checks: the exported AIC holds a pose and reaches a goal; a deliberate torque step
is refused by our rate limiter, and with our limiter off the server's reflex
(``controller_torque_discontinuity``) is caught and reported in one line with the log kept;
a controller that stalls past the communication limit is stopped and reported; a wrong
address gives one clear line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from maic_jax import fr3, panda
from maic_jax.robot import (
    LoopOptions,
    RobotError,
    connect,
    franka_sim,
    guard_trip,
    limit_torque,
    run,
    write_outputs,
)
from maic_jax.robot.sources import ArtifactSource

SIM = LoopOptions(realtime="ignore")
#: SCHED_FIFO priority of the server where permitted: the CI host runs another test file
#: on its other core, and the server's physics and state threads must keep 1 kHz.
SERVER_RT = 80
#: and of the test's control loop (``run(realtime_priority=...)``): without it, a compile on
#: the other core delayed our commands past libfranka's communication constraints
LOOP_RT = 70
#: Stated accuracy: the AIC artifact from franka-sim's start pose to the paper's home goal
#: (mean |q - q_goal| 0.36 rad at the start) within this mean error after REACH_S seconds.
REACH_S = 3.5
REACH_TOL = 0.03
#: Stated hold: the AIC artifact holding its start pose stays within this (rad, any joint).
HOLD_TOL = 0.005


@pytest.fixture(scope="module")
def plf():
    return pytest.importorskip(
        "pylibfranka", reason="pylibfranka is not installed (pip install 'maic-jax[robot]')"
    )


@pytest.fixture(scope="module")
def server(plf):
    try:
        srv = franka_sim.start(timeout_s=90, rt_priority=SERVER_RT)
    except franka_sim.FrankaSimUnavailable as e:
        pytest.skip(f"franka-sim unavailable: {e}")
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    from maic_jax import export

    return export.export("aic", tmp_path_factory.mktemp("aic") / "aic", platforms=("cpu",))


class Scripted:
    """A test controller: a torque profile over ticks, with an optional stall or NaN."""

    def __init__(self, profile, stall_at=-1, stall_s=0.0, nan_at=-1):
        self.name = "scripted"
        self.profile, self.stall_at, self.stall_s, self.nan_at = profile, stall_at, stall_s, nan_at

    def reset(self, q, dq, goal):
        pass

    def __call__(self, k, q, dq, goal):
        if k == self.stall_at:
            time.sleep(self.stall_s)
        if k == self.nan_at:
            return np.full(7, np.nan)
        return self.profile(k)


def _step(k, at=50, until=250, joint=0, size=4.0):
    tau = np.zeros(7)
    if at <= k < until:
        tau[joint] = size
    return tau


def _one_line(text: str) -> bool:
    return "\n" not in text.strip() and len(text.strip()) > 0


# ------------------------------------------------------------------ no server needed


def test_limit_torque_holds_non_finite_clips_and_limits_the_rate():
    prev = np.array([1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    out, ok = limit_torque(np.full(7, np.nan), prev, fr3.TAU_MAX, 0.9)
    assert not ok and np.array_equal(out, prev)
    out, ok = limit_torque(np.array([200.0, -200, 5, 0, 20, 0, 0]), prev, fr3.TAU_MAX, None)
    assert ok and out[0] == 87.0 and out[1] == -87.0 and out[4] == 12.0
    out, _ = limit_torque(np.array([5.0, -5, 0.3, 0, 0, 0, 0]), prev, fr3.TAU_MAX, 0.9)
    np.testing.assert_allclose(out[:3], [1.9, -1.9, 0.3])


def test_guard_trips_on_position_and_look_ahead():
    lo, hi = LoopOptions().range()
    q = fr3.SIM_START.copy()
    assert guard_trip(q, np.zeros(7), lo, hi, 0.05) == -1
    q6 = q.copy()
    q6[6] = hi[6] - 0.01
    assert guard_trip(q6, np.zeros(7), lo, hi, 0.05) == -1
    dq = np.zeros(7)
    dq[6] = 0.5  # 0.025 rad ahead in 50 ms
    assert guard_trip(q6, dq, lo, hi, 0.05) == 6
    q6[6] = hi[6] + 1e-3
    assert guard_trip(q6, np.zeros(7), lo, hi, 0.05) == 6


def test_fr3_model_matches_the_dh_table_and_loads_as_an_mjx_plant():
    import mujoco

    from maic_jax import plant as plant_lib

    m = fr3.mj_model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site("flange").xpos, panda.dh_flange_pose(q)[:3, 3], atol=1e-9)
    np.testing.assert_allclose(m.jnt_range, np.stack([fr3.Q_MIN, fr3.Q_MAX], 1))
    # franka_description's FR3 link masses (kg), links 1-7
    np.testing.assert_allclose(
        m.body_mass[2:], [2.9274653454, 2.9355370338, 2.2449013699, 2.6155955791,
                          2.3271207594, 1.8170376524, 0.6271432862])  # fmt: skip
    assert plant_lib.make_plant(m).nv == 7
    with pytest.raises(ValueError, match="joint 4 = 0.0000 rad lies outside the FR3 range"):
        fr3.check_joint_goal(np.zeros(7))


def test_wrong_address_is_one_clear_line(plf, tmp_path):
    with pytest.raises(RobotError) as e:
        connect("robot.invalid", "ignore")
    msg = str(e.value)
    assert _one_line(msg) and msg.startswith("cannot connect to a Franka at 'robot.invalid'")
    assert "Host not found" in msg
    p = subprocess.run(
        [sys.executable, "-m", "maic_jax.cli", "robot", "--address", "robot.invalid",
         "--controller", "aic", "--realtime", "ignore", "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert _one_line(p.stderr), p.stderr
    assert p.stderr.startswith("maic: error: cannot connect to a Franka at 'robot.invalid'")
    assert not list((tmp_path / "o").iterdir())  # nothing written


# ------------------------------------------------------------------ against franka-sim


def test_aic_artifact_reaches_a_goal(server, artifact, tmp_path):
    goal = panda.HOME
    res = run(server.host, ArtifactSource(artifact), goal, REACH_S, SIM, realtime_priority=LOOP_RT)
    assert res.status == "completed", res.message
    e = np.abs(res.log["q"][: res.n_ticks_planned] - goal).mean(axis=1)
    assert e[0] > 0.1  # it did have somewhere to go
    assert e[-1] < REACH_TOL, f"mean |q - q_goal| {e[-1]:.4f} rad after {REACH_S} s"
    assert np.abs(np.diff(res.log["tau"], axis=0)).max() <= 0.9 + 1e-9
    files = write_outputs(res, tmp_path)
    report = json.loads(files["report"].read_text())
    assert report["status"] == "completed" and report["loop"]["ticks"] == res.ticks
    assert np.isfinite(report["loop"]["latency_us"]["p99"])
    assert json.loads(files["metrics"].read_text())["results"]
    with np.load(files["log"]) as z:  # states at 100 Hz
        assert z["q"].shape == (len(range(0, res.ticks, 10)), 7)


def test_aic_artifact_holds_its_start_pose(server, artifact):
    res = run(server.host, ArtifactSource(artifact), None, 1.5, SIM, realtime_priority=LOOP_RT)
    assert res.status == "completed", res.message
    drift = np.abs(res.log["q"] - res.log["q"][0]).max()
    assert drift < HOLD_TOL, f"drifted {drift:.4f} rad"


def test_torque_step_is_refused_by_our_rate_limiter(server):
    res = run(server.host, Scripted(_step), None, 0.3, SIM, realtime_priority=LOOP_RT)
    assert res.status == "completed", res.message  # no reflex
    raw, tau = res.log["tau_raw"], res.log["tau"]
    assert np.abs(np.diff(raw[:300, 0])).max() == pytest.approx(4.0)  # the step asked for
    assert np.abs(np.diff(tau, axis=0)).max() <= 0.9 + 1e-9  # what went to the robot
    assert res.n_rate_limited >= 8  # 4 Nm up, 4 Nm down, 0.9 Nm per tick


def test_torque_step_without_our_limiter_is_caught_with_the_log_kept(server, tmp_path):
    opts = LoopOptions(realtime="ignore", rate_limit=None, recover=True)
    # at loop priority, as above: otherwise a busy other core makes the server's first
    # complaint a lost command cycle instead of the torque step this test is about
    res = run(server.host, Scripted(_step), None, 0.3, opts, realtime_priority=LOOP_RT)
    assert res.status == "control_exception"
    assert "controller_torque_discontinuity" in res.robot_errors
    assert _one_line(res.message) and "controller_torque_discontinuity" in res.message
    assert res.recovered
    assert 50 <= res.ticks <= 53  # stopped at the step, not before
    assert np.isfinite(res.log["q"]).all() and len(res.log["q"]) == res.ticks
    files = write_outputs(res, tmp_path)
    report = json.loads(files["report"].read_text())
    assert report["status"] == "control_exception" and report["robot_errors"]
    with np.load(files["log"]) as z:
        assert len(z["latency_1khz"]) == res.ticks


def test_stalled_controller_is_stopped_and_reported(server):
    opts = LoopOptions(realtime="ignore", recover=True)
    stall = Scripted(lambda k: np.zeros(7), stall_at=100, stall_s=0.06)
    res = run(server.host, stall, None, 0.5, opts)
    assert res.status == "control_exception"
    assert "communication_constraints_violation" in res.robot_errors
    assert _one_line(res.message) and "communication_constraints_violation" in res.message
    assert res.recovered and res.ticks >= 100


def test_non_finite_torque_is_held_and_the_joint_guard_ends_cleanly(server):
    q0 = np.array(connect(server.host, "ignore").read_once().q)
    hi = fr3.Q_MAX.copy()
    hi[6] = q0[6] + 0.08  # guarded range ends 0.03 rad above the start
    opts = LoopOptions(realtime="ignore", q_max=tuple(hi))
    push = Scripted(lambda k: np.array([0, 0, 0, 0, 0, 0, 0.5]), nan_at=20)
    res = run(server.host, push, None, 3.0, opts, realtime_priority=LOOP_RT)
    assert res.status == "joint_guard", res.message
    assert res.n_nonfinite_torques == 1
    assert "joint guard: joint 7" in res.message and _one_line(res.message)
    assert res.stop_tick < res.n_ticks_planned
    assert res.log["q"][:, 6].max() < hi[6]  # never reached the narrowed limit
    after = connect(server.host, "ignore").read_once()
    assert not bool(after.current_errors) and str(after.robot_mode).endswith("Idle")


def test_cli_drives_the_artifact(server, artifact, tmp_path):
    env = dict(os.environ)
    p = subprocess.run(
        [sys.executable, "-m", "maic_jax.cli", "robot", "--address", server.host,
         "--artifact", str(artifact), "--goal", "current", "--hold", "0.5",
         "--realtime", "ignore", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=180, env=env,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert "goal sequence done, motion finished" in p.stdout
    for f in ("log.npz", "report.json", "metrics.json", "table.md", "loop.png"):
        assert (Path(tmp_path) / f).is_file(), f


def test_fr3_armature_keeps_franka_sims_idle_servo_stable():
    """franka-sim holds an idle arm with kp = (4500, 4500, 3500, 3500, 2000, 2000, 2000) Nm/rad,
    kd = kp / 10, applied explicitly; MuJoCo's Euler step maps (x, v) linearly, and that map
    must contract (spectral radius < 1) at its start pose: with fr3.xml's armature it does,
    with the Panda model's 0.1 it does not."""
    import mujoco

    kp = np.array([4500.0, 4500, 3500, 3500, 2000, 2000, 2000])
    h, eye = 1e-3, np.eye(7)

    def radius(armature):
        m = fr3.mj_model()
        m.dof_armature[:] = armature
        d = mujoco.MjData(m)
        d.qpos[:] = fr3.SIM_START
        mujoco.mj_forward(m, d)
        mass = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, mass)
        b, a = np.linalg.solve(mass, np.diag(kp)), np.linalg.solve(mass, np.diag(kp / 10))
        step = np.block([[eye - h * h * b, h * (eye - h * a)], [-h * b, eye - h * a]])
        return np.abs(np.linalg.eigvals(step)).max()

    assert radius(fr3.mj_model().dof_armature.copy()) < 1.0 < radius(0.1)
