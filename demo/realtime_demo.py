"""Soft-real-time demo: an exported controller and a C MuJoCo plant in two processes, 1 kHz.

    python demo/realtime_demo.py --controller ic --seconds 10 [--artifact DIR] [--out FILE]

Three processes:

- this launcher: exports the controller with :mod:`maic_jax.export` (unless ``--artifact``
  names an export), starts the other two, and prints and writes the report;
- the **controller** (``--role controller``): ``python -I -S`` with only jax's
  site-packages and the artifact directory on ``sys.path`` (no site hooks, so not even the
  editable install of ``maic_jax`` is importable; the process checks it): it loads the
  artifact with the copied ``export_loader.py`` and answers every reading with a torque;
- the **plant** (``--role plant``): C MuJoCo stepping ``maic_jax/assets/panda.xml`` (its
  hash checked against the artifact's metadata) behind an FCI emulation: gravity by the
  model's ``gravcomp``, a non-finite command replaced by 0, clip to ``tau_max`` and the
  1000 Nm/s rate limit, all read from the metadata. No jax in this process.

They talk over loopback UDP (as libfranka talks to the robot). Each tick k the plant, paced
by the wall clock at ``t_k = t_0 + k dt``, sends (k, q, dq, goal) and waits for the torque
of tick k until ``t_k + dt - margin``; a torque that is not back by then is a deadline miss
and the FCI holds the last command (late replies are discarded). Then it applies the torque
and steps the model. The controller calls ``slow_step`` itself on ticks ``k % slow_every
== 0`` before ``step`` (the library's order), inside the same deadline.

The report: round-trip latency (send to matching reply, plant side) and controller compute
time, p50 / p99 / max; deadline misses; wake-up lateness of the plant's clock; the torque
checks (every applied torque within ``tau_max`` and every change within the rate limit);
the joint error at the end of each goal hold.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

INIT, TICK, STOP = 0, 1, 2
N = 7


def _pct(xs) -> dict:
    import numpy as np

    a = np.asarray(xs, dtype=float) * 1e6
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def _realtime(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` (> 0) if allowed; returns whether it took effect."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except OSError:
        return False


# ----------------------------------------------------------------------------- controller


def role_controller(args: argparse.Namespace) -> int:
    """Runs under ``python -I -S``: only the given paths, no maic_jax."""
    sys.path[:0] = json.loads(args.paths)
    import importlib.util

    if importlib.util.find_spec("maic_jax") is not None:
        print("controller: maic_jax is importable; refusing (the demo runs without it)")
        return 3
    import export_loader
    import numpy as np

    rt = _realtime(args.rt)
    import jax

    # run each call in this thread: no hand-off to a dispatch thread (lower latency)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    ctrl = export_loader.load(args.artifact)
    dtype = np.dtype(ctrl.dtype)
    has_ee = "ee" in ctrl.readings
    if "image" in ctrl.readings:
        print("controller: image readings do not fit a UDP packet in this demo")
        return 2
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    print(f"PORT {sock.getsockname()[1]}", flush=True)

    def unpack(msg):
        q = msg[2 : 2 + N].astype(dtype)[None]
        dq = msg[2 + N : 2 + 2 * N].astype(dtype)[None]
        gq = msg[2 + 2 * N : 2 + 3 * N].astype(dtype)[None]
        obs, goal = {"q": q, "dq": dq}, {"q": gq}
        if has_ee:
            obs["ee"] = msg[2 + 3 * N : 5 + 3 * N].astype(dtype)[None]
            goal["ee"] = msg[5 + 3 * N : 8 + 3 * N].astype(dtype)[None]
        return obs, goal

    compute, slow_compute, compute_ticks = [], [], []
    state = None
    while True:
        data, addr = sock.recvfrom(65536)
        t_recv = time.perf_counter()
        msg = np.frombuffer(data, np.float64)
        kind, seq = int(msg[0]), int(msg[1])
        if kind == STOP:
            break
        obs, goal = unpack(msg)
        if kind == INIT:
            state = ctrl.init(obs)
            for _ in range(args.warmup):  # compile and warm caches; results discarded
                s = ctrl.slow_step(state, obs, goal) if ctrl.slow_every else state
                np.asarray(ctrl.step(s, obs, goal)[1], np.float64)[0]
            sock.sendto(np.zeros(2 + N).tobytes(), addr)
            continue
        slow = ctrl.slow_every and seq % ctrl.slow_every == 0
        if slow:
            state = ctrl.slow_step(state, obs, goal)
        state, tau = ctrl.step(state, obs, goal)
        tau = np.asarray(tau, np.float64)[0]  # numpy indexing: no jax op (no compile)
        dt = time.perf_counter() - t_recv
        (slow_compute if slow else compute).append(dt)
        if not slow:
            compute_ticks.append(seq)
        sock.sendto(np.concatenate([[seq, dt], tau]).tobytes(), addr)
    result = {
        "compute": _pct(compute),
        "compute_slow_ticks": _pct(slow_compute),
        "compute_over_5ms_ticks": [
            t for t, c in zip(compute_ticks, compute, strict=True) if c > 5e-3
        ],
        "maic_jax_imported": "maic_jax" in sys.modules,
        "maic_jax_importable": importlib.util.find_spec("maic_jax") is not None,
        "jax_version": sys.modules["jax"].__version__,
        "platform": export_loader.current_platform(),
        "realtime_priority": rt,
    }
    Path(args.result).write_text(json.dumps(result))
    return 0


# ----------------------------------------------------------------------------- plant


def _wait_until(t: float) -> None:
    """Sleep to ~250 us before ``t`` (the OS timer overshoots), then spin."""
    while True:
        r = t - time.perf_counter()
        if r <= 0:
            return
        if r > 3e-4:
            time.sleep(r - 2.5e-4)


def role_plant(args: argparse.Namespace) -> int:
    import mujoco
    import numpy as np

    md = json.loads((Path(args.artifact) / "metadata.json").read_text())
    model_bytes = Path(args.model).read_bytes()
    if hashlib.sha256(model_bytes).hexdigest() != md["model_hash"]:
        print(f"plant: {args.model} is not the model the controller was exported for")
        return 2
    if "image" in md["readings"]:
        print("plant: image readings do not fit a UDP packet in this demo")
        return 2
    has_ee = "ee" in md["readings"]
    m = mujoco.MjModel.from_xml_path(args.model)
    d = mujoco.MjData(m)
    dt = float(m.opt.timestep)
    goals = np.asarray(json.loads(args.goals), float)
    start = np.asarray(json.loads(args.start), float)
    tau_max = np.asarray(md["torque_limits"]["tau_max"], float)
    max_delta = float(md["torque_limits"]["tau_rate_max"]) * dt
    flange = m.site("flange").id
    d.qpos[:N] = start
    mujoco.mj_forward(m, d)
    scratch = mujoco.MjData(m)
    goal_ee = []
    for g in goals:
        scratch.qpos[:N] = g
        mujoco.mj_kinematics(m, scratch)
        goal_ee.append(scratch.site_xpos[flange].copy())

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    ctrl_addr = ("127.0.0.1", args.port)
    n_ticks = int(round(args.seconds / dt))
    hold = max(1, int(round(args.hold / dt)))

    def packet(kind, seq, gi):
        parts = [[kind, seq], d.qpos[:N], d.qvel[:N], goals[gi]]
        if has_ee:
            parts += [d.site_xpos[flange], goal_ee[gi]]
        return np.concatenate(parts).tobytes()

    sock.settimeout(300.0)  # the controller imports jax and compiles first
    sock.sendto(packet(INIT, -1, 0), ctrl_addr)
    sock.recv(65536)

    margin = args.margin_us * 1e-6
    latency, lateness = [], []
    misses, stale, n_clipped, overruns = 0, 0, 0, 0
    rt = _realtime(args.rt)
    applied = np.zeros(N)
    cmd = np.zeros(N)
    max_ratio, max_rate, bad_torque = 0.0, 0.0, 0
    seg_err: dict[int, float] = {}
    log_q, log_tau = [], []
    t0 = time.perf_counter() + 0.05
    for k in range(n_ticks):
        t_k = t0 + k * dt
        _wait_until(t_k)
        gi = min(k // hold, len(goals) - 1)
        t_send = time.perf_counter()
        lateness.append(t_send - t_k)
        if t_send - t_k > dt:  # the plant itself overran (OS scheduling): re-anchor the clock
            overruns += 1
            t0 += t_send - t_k
            t_k = t_send
        sock.sendto(packet(TICK, k, gi), ctrl_addr)
        deadline = t_k + dt - margin
        got = None
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            sock.settimeout(remaining)
            try:
                msg = np.frombuffer(sock.recv(65536), np.float64)
            except TimeoutError:
                break
            if int(msg[0]) == k:
                got = msg
                break
            stale += 1  # a late reply to an earlier tick
        if got is None:
            misses += 1  # the FCI holds the last command
        else:
            latency.append(time.perf_counter() - t_send)
            cmd = got[2 : 2 + N]
        # FCI emulation: non-finite -> 0, clip, rate limit; gravity by the model's gravcomp
        c = np.where(np.all(np.isfinite(cmd)), cmd, 0.0)
        bad_torque += int(not np.all(np.isfinite(cmd)))
        n_clipped += int(np.any(np.abs(c) > tau_max))
        c = np.clip(c, -tau_max, tau_max)
        new = applied + np.clip(c - applied, -max_delta, max_delta)
        max_rate = max(max_rate, float(np.max(np.abs(new - applied))) / dt)
        applied = new
        max_ratio = max(max_ratio, float(np.max(np.abs(applied) / tau_max)))
        d.ctrl[:N] = applied
        mujoco.mj_step(m, d)
        if has_ee:
            mujoco.mj_kinematics(m, d)
        if (k + 1) % hold == 0 or k == n_ticks - 1:
            seg_err[gi] = float(np.max(np.abs(d.qpos[:N] - goals[gi])))
        if k % 10 == 0:
            log_q.append(d.qpos[:N].tolist())
            log_tau.append(applied.tolist())
    sock.sendto(np.asarray([STOP, -1], np.float64).tobytes(), ctrl_addr)
    result = {
        "ticks": n_ticks,
        "dt": dt,
        "latency_roundtrip": _pct(latency),
        "wake_lateness": _pct(lateness),
        "deadline_misses": misses,
        "late_replies_discarded": stale,
        "plant_overruns": overruns,
        "plant_realtime_priority": rt,
        "margin_us": args.margin_us,
        "torque": {
            "max_abs_over_limit": max_ratio,
            "within_limits": bool(max_ratio <= 1.0 + 1e-12),
            "max_rate_nm_s": max_rate,
            "within_rate_limit": bool(max_rate <= md["torque_limits"]["tau_rate_max"] + 1e-6),
            "ticks_command_clipped": n_clipped,
            "ticks_command_non_finite": bad_torque,
        },
        "goal_error_end_of_hold_rad": {str(k): v for k, v in sorted(seg_err.items())},
        "log_q_100hz": log_q,
        "log_tau_100hz": log_tau,
    }
    Path(args.result).write_text(json.dumps(result))
    return 0


# ----------------------------------------------------------------------------- launcher


def launch(args: argparse.Namespace) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import maic_jax  # noqa: F401  (only the launcher uses the library: export, model, goals)
    from maic_jax import export, panda, precision

    precision.configure()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="maic-rt-"))
    work.mkdir(parents=True, exist_ok=True)
    artifact = Path(args.artifact) if args.artifact else work / f"export-{args.controller}"
    if not args.artifact:
        export.export(args.controller, artifact, platforms=("cpu",))
    me = str(Path(__file__).resolve())
    ctrl_res, plant_res = work / "controller.json", work / "plant.json"
    cproc = subprocess.Popen(
        [sys.executable, "-I", "-S", me, "--role", "controller", "--artifact", str(artifact)]
        + ["--paths", json.dumps([str(artifact), *export.standalone_sys_path()])]
        + ["--result", str(ctrl_res), "--warmup", str(args.warmup), "--rt", str(args.rt)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=work,
    )
    line = cproc.stdout.readline().strip()
    if not line.startswith("PORT "):
        cproc.wait(timeout=30)
        raise RuntimeError(f"controller process failed to start: {line!r}")
    port = int(line.split()[1])
    goals = panda.GOALS.tolist()
    cmd = [sys.executable, "-I", me, "--role", "plant", "--artifact", str(artifact)]
    cmd += ["--model", str(panda.model_path()), "--port", str(port)]
    cmd += ["--seconds", str(args.seconds), "--hold", str(args.hold)]
    cmd += ["--goals", json.dumps(goals), "--start", json.dumps(panda.HOME.tolist())]
    cmd += ["--result", str(plant_res), "--margin-us", str(args.margin_us), "--rt", str(args.rt)]
    prc = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
    if prc.returncode != 0:
        cproc.kill()
        raise RuntimeError(f"plant process failed: {prc.stdout.strip()} {prc.stderr[-2000:]}")
    rc = cproc.wait(timeout=60)
    if rc != 0:
        raise RuntimeError(f"controller process exited with {rc}")
    plant = json.loads(plant_res.read_text())
    ctrl = json.loads(ctrl_res.read_text())
    md = json.loads((artifact / "metadata.json").read_text())
    report = {
        "controller": md["controller"],
        "artifact_dtype": md["dtype"],
        "seconds": args.seconds,
        "rate_hz": 1.0 / plant["dt"],
        "ticks": plant["ticks"],
        "latency_roundtrip": plant["latency_roundtrip"],
        "controller_compute": ctrl["compute"],
        "controller_compute_slow_ticks": ctrl["compute_slow_ticks"],
        "controller_compute_over_5ms_ticks": ctrl["compute_over_5ms_ticks"],
        "deadline_misses": plant["deadline_misses"],
        "late_replies_discarded": plant["late_replies_discarded"],
        "plant_overruns": plant["plant_overruns"],
        "realtime_priority": {
            "plant": plant["plant_realtime_priority"],
            "controller": ctrl["realtime_priority"],
        },
        "wake_lateness": plant["wake_lateness"],
        "torque": plant["torque"],
        "goal_error_end_of_hold_rad": plant["goal_error_end_of_hold_rad"],
        "controller_process": {
            k: ctrl[k] for k in ("maic_jax_imported", "maic_jax_importable", "jax_version")
        },
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "command": "python demo/realtime_demo.py " + " ".join(sys.argv[1:]),
    }
    if args.log:
        report["log_q_100hz"] = plant["log_q_100hz"]
        report["log_tau_100hz"] = plant["log_tau_100hz"]
    return report


def _print(report: dict) -> None:
    def row(name, p):
        if not p.get("n"):
            return f"  {name:<28} (none)"
        return (
            f"  {name:<28} p50 {p['p50_us']:8.1f} us   p99 {p['p99_us']:8.1f} us   "
            f"max {p['max_us']:8.1f} us   (n {p['n']})"
        )

    t = report["torque"]
    print(
        f"{report['controller']} at {report['rate_hz']:.0f} Hz for {report['seconds']} s "
        f"({report['ticks']} ticks, {report['artifact_dtype']}):"
    )
    print(row("round trip (plant side)", report["latency_roundtrip"]))
    print(row("controller compute", report["controller_compute"]))
    print(row("  on slow_step ticks", report["controller_compute_slow_ticks"]))
    print(row("plant wake-up lateness", report["wake_lateness"]))
    print(
        f"  deadline misses {report['deadline_misses']} of {report['ticks']} (plant overruns "
        f"{report['plant_overruns']}, SCHED_FIFO {report['realtime_priority']}); "
        f"torques within limits: {t['within_limits']} (max |tau|/tau_max "
        f"{t['max_abs_over_limit']:.3f}), rate within {t['within_rate_limit']} "
        f"(max {t['max_rate_nm_s']:.0f} Nm/s); commands clipped on "
        f"{t['ticks_command_clipped']} ticks"
    )
    errs = ", ".join(f"{v:.4f}" for v in report["goal_error_end_of_hold_rad"].values())
    print(f"  max joint error at the end of each goal hold (rad): {errs}")
    print(f"  controller process imported maic_jax: {report['controller_process']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--role", choices=("launch", "controller", "plant"), default="launch")
    p.add_argument("--controller", default="ic")
    p.add_argument("--artifact", default=None, help="an exported controller directory")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--hold", type=float, default=2.5, help="seconds per goal")
    p.add_argument("--margin-us", type=float, default=100.0, help="plant step reserve")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument(
        "--rt", type=int, default=0, help="SCHED_FIFO priority for both processes (0: off)"
    )
    p.add_argument("--workdir", default=None)
    p.add_argument("--out", default=None, help="write the report JSON here")
    p.add_argument("--log", action="store_true", help="include 100 Hz q and tau logs")
    # internal (child roles)
    p.add_argument("--paths", default="[]")
    p.add_argument("--result", default=None)
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--model", default=None)
    p.add_argument("--goals", default="[]")
    p.add_argument("--start", default="[]")
    args = p.parse_args(argv)
    if args.role == "controller":
        return role_controller(args)
    if args.role == "plant":
        return role_plant(args)
    if not (args.seconds > 0):
        p.error("--seconds must be > 0")
    report = launch(args)
    _print(report)
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    ok = report["torque"]["within_limits"] and report["torque"]["within_rate_limit"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
