"""A robot run's metrics, loop statistics, figures and files.

Goal-error metrics are ``maic run``'s (Table 1): the joint goal error ``q - q_goal`` of
every 1 kHz tick, per phase (full; transient = the first ``transient_s`` of each goal;
steady = the rest), summed as :mod:`maic_jax.rollout` sums it and reduced by
:func:`maic_jax.metrics.arm_metrics`. The stop phase after the goal sequence is not scored.

Loop statistics, from the 1 kHz log:

- rate: commands per second of the host's clock (``ticks / wall time``), beside the
  robot's own clock (``sum(period)``);
- period: libfranka's ``Duration`` since the last state; a period of ``n`` ms means
  ``n - 1`` missed cycles (the robot held the last command);
- latency: the time from ``readOnce`` returning the state to ``writeOnce`` returning,
  p50 / p99 / max; compute: the controller call alone;
- ``control_command_success_rate``: the robot's share of commands received in its last
  100 cycles (mean and min over the run; 0 before the first command arrives).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from maic_jax.robot.loop import DT, RunResult, write_log


def goal_error_sums(
    q: np.ndarray, goal_idx: np.ndarray, goals: np.ndarray, hold_ticks: int, transient_ticks: int
) -> dict[str, dict[str, np.ndarray]]:
    """Per-phase sums of the joint goal error, in :func:`maic_jax.metrics.arm_metrics`'s form.

    Args:
        q: (T, 7) joint angles at 1 kHz, rad.
        goal_idx: (T,) the goal of each tick.
        goals: (G, 7) the goals, rad.
        hold_ticks: ticks per goal.
        transient_ticks: ticks of each goal's transient phase.

    Returns:
        Error kind -> ``n``, ``sum``, ``sq``, ``absmax``, each (1, 3) over (full, transient,
        steady); kinds other than ``goal`` have ``n = 0`` (NaN metrics).
    """
    from maic_jax.rollout import ERRORS

    e = q - goals[goal_idx]
    k = np.arange(len(q))
    transient = (k % hold_ticks) < transient_ticks
    masks = (np.ones_like(transient), transient, ~transient)
    acc: dict[str, dict[str, np.ndarray]] = {}
    for name in ERRORS:
        acc[name] = {s: np.zeros((1, 3)) for s in ("n", "sum", "sq", "absmax")}
    g = acc["goal"]
    for i, m in enumerate(masks):
        em = e[m]
        g["n"][0, i] = em.size
        g["sum"][0, i] = em.sum()
        g["sq"][0, i] = (em**2).sum()
        g["absmax"][0, i] = np.abs(em).max() if em.size else 0.0
    return acc


def table_metrics(
    q: np.ndarray,
    goal_idx: np.ndarray,
    goals: np.ndarray,
    hold_s: float,
    transient_s: float | None = None,
    failed: bool = False,
) -> dict[str, float]:
    """``maic run``'s aggregate metrics of one arm's 1 kHz trajectory.

    Args:
        q: (T, 7) joint angles, rad.
        goal_idx: (T,) goal of each tick.
        goals: (G, 7) goals, rad.
        hold_s: seconds per goal.
        transient_s: transient phase per goal, s (default ``hold_s / 2``).
        failed: flag the arm as failed (a reflex or guard stop).

    Returns:
        :func:`maic_jax.metrics.aggregate` of the arm (``goal_rmse_full``, ...).
    """
    from maic_jax import metrics

    hold = int(round(hold_s / DT))
    tr = int(round((hold_s / 2 if transient_s is None else transient_s) / DT))
    acc = goal_error_sums(q, goal_idx, goals, hold, tr)
    flags = {"diverged": np.array([False]), "over_limit": np.array([failed]),
             "n_bad_torque": np.array([0])}  # fmt: skip
    return metrics.aggregate(metrics.arm_metrics(acc, flags))


def mean_goal_error(q: np.ndarray, goal_idx: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Mean over joints of ``|q - q_goal|`` per tick (the curve of ``maic run``'s figures).

    Args:
        q: (T, 7) joint angles, rad.
        goal_idx: (T,) goal of each tick.
        goals: (G, 7) goals, rad.

    Returns:
        (T,) rad.
    """
    return np.abs(q - goals[goal_idx]).mean(axis=1)


def loop_stats(result: RunResult) -> dict[str, Any]:
    """Rate, missed cycles, latency and the robot's command success rate of a run.

    Args:
        result: the run.

    Returns:
        A JSON-able dict (times in microseconds, rate in Hz).
    """
    lg = result.log
    n = result.ticks
    if n == 0:
        return {"ticks": 0}
    per = lg["period"][1:]
    cycles = np.rint(per / DT).astype(int)
    late = cycles > 1
    lat = lg["latency"] * 1e6
    comp = lg["compute"][: result.stop_tick if result.stop_tick > 0 else n] * 1e6
    sr = lg["success_rate"]
    sr_run = sr[min(200, n - 1) :] if n > 200 else sr
    wall = float(lg["wall"][-1] - lg["wall"][0])

    def pct(x, p):
        return float(np.percentile(x, p)) if x.size else float("nan")

    return {
        "ticks": n,
        "wall_s": wall,
        "robot_time_s": float(per.sum()),
        "rate_hz": float((n - 1) / wall) if wall > 0 else float("nan"),
        "late_periods": int(late.sum()),
        "missed_cycles": int((cycles[late] - 1).sum()),
        "max_period_ms": float(per.max() * 1e3) if per.size else float("nan"),
        "latency_us": {"p50": pct(lat, 50), "p99": pct(lat, 99), "max": float(lat.max())},
        "compute_us": {
            "p50": pct(comp, 50),
            "p99": pct(comp, 99),
            "max": float(comp.max()) if comp.size else float("nan"),
        },  # fmt: skip
        "latency_over_1ms": int((lat > 1000).sum()),
        "control_command_success_rate": {
            "mean_after_0.2s": float(sr_run.mean()),
            "min_after_0.2s": float(sr_run.min()),
            "last": float(sr[-1]),
        },
        "max_abs_dtau_nm": float(np.abs(np.diff(lg["tau"], axis=0)).max()) if n > 1 else 0.0,
    }


def loop_figure(results: dict[str, RunResult], path: str | Path, title: str = "") -> Path:
    """Three panels per run: latency histogram, the host's time between states over time (with
    the count of robot periods over 1 ms, i.e. missed cycles), and the robot's command
    success rate over time.

    Args:
        results: label -> run.
        path: the PNG file.
        title: the figure title.

    Returns:
        The path written.
    """
    from maic_jax.plots import plt, save_figure  # the file-only Agg backend

    fig, ax = plt.subplots(1, 3, figsize=(11, 3.0), dpi=120)
    for label, r in results.items():
        lg = r.log
        lat = lg["latency"] * 1e6
        ax[0].hist(lat, bins=np.logspace(1, 4.5, 80), histtype="step", label=label)
        late = int((np.rint(lg["period"][1:] / DT) > 1).sum())
        ax[1].plot(lg["t"][1:], np.diff(lg["wall"]) * 1e3, lw=0.5,
                   label=f"{label}: {late} late robot periods")  # fmt: skip
        ax[2].plot(lg["t"], lg["success_rate"], lw=0.8, label=label)
    ax[0].set_xscale("log")
    ax[0].set_yscale("log")
    ax[0].axvline(1000, color="r", lw=0.8, ls="--")
    ax[0].set_xlabel("state -> command latency [us]")
    ax[0].set_ylabel("ticks")
    ax[1].set_xlabel("time [s]")
    ax[1].set_ylabel("host time between states [ms]")
    ax[1].legend(fontsize=7)
    ax[2].set_xlabel("time [s]")
    ax[2].set_ylabel("control_command_success_rate")
    ax[2].set_ylim(-0.02, 1.02)
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)


def write_outputs(
    result: RunResult, out: str | Path, transient_s: float | None = None, command: str = ""
) -> dict[str, Path]:
    """Write a run's files into ``out``: ``log.npz`` (states at 100 Hz, timing at 1 kHz),
    ``report.json`` (status, message, robot errors, loop statistics), ``metrics.json`` and
    ``table.md`` (``maic run``'s Table 1 metrics), ``goal_error_robot.png`` and ``loop.png``.

    Args:
        result: the run.
        out: the directory (created).
        transient_s: transient phase per goal for the metrics (default half a hold).
        command: the command line, recorded.

    Returns:
        File kind -> path.
    """
    from maic_jax import metrics, plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"log": write_log(result, out / "log.npz")}
    stats = loop_stats(result)
    n_score = min(result.ticks, result.n_ticks_planned)
    if result.stop_tick >= 0:
        n_score = min(n_score, result.stop_tick)
    lg = result.log
    agg = (
        table_metrics(
            lg["q"][:n_score], lg["goal"][:n_score], result.goals, result.hold_s, transient_s,
            failed=result.status != "completed",
        )
        if n_score > 0
        else {}
    )  # fmt: skip
    report = {
        "command": command,
        "address": result.address,
        "controller": result.controller,
        "status": result.status,
        "message": result.message,
        "robot_errors": result.robot_errors,
        "recovered": result.recovered,
        "ticks": result.ticks,
        "n_ticks_planned": result.n_ticks_planned,
        "stop_tick": result.stop_tick,
        "n_nonfinite_readings": result.n_nonfinite_readings,
        "n_nonfinite_torques": result.n_nonfinite_torques,
        "n_rate_limited": result.n_rate_limited,
        "realtime_priority": result.realtime_priority,
        "loop": stats,
        "goals": result.goals.tolist(),
        "hold_s": result.hold_s,
    }
    files["report"] = out / "report.json"
    files["report"].write_text(metrics.to_json(report) + "\n")
    results = {result.controller: {"robot": agg}}
    files["metrics"] = out / "metrics.json"
    files["metrics"].write_text(
        metrics.to_json(
            {"config": {"command": command, "address": result.address}, "results": results}
        )
        + "\n"  # fmt: skip
    )
    files["table"] = out / "table.md"
    table = metrics.table1_markdown(results, [result.controller], ["robot"]) if agg else ""
    files["table"].write_text(
        f"# maic robot\n\nCommand: `{command}`\n\n## Joint goal error [rad]\n\n{table}\n"
        f"Status: {result.status}. {result.message}\n"
    )
    if n_score > 1:
        t = lg["t"][:n_score]
        err = mean_goal_error(lg["q"][:n_score], lg["goal"][:n_score], result.goals)
        files["goal_error"] = plots.goal_error_figure(
            {result.controller: (t, err)}, f"robot {result.address}", out / "goal_error_robot.png"
        )
    if result.ticks > 1:
        files["loop"] = loop_figure({result.controller: result}, out / "loop.png")
    return files


def summary_line(result: RunResult, files: dict[str, Path] | None = None) -> str:
    """One line for the terminal: the run's message, its final goal error and its loop.

    Args:
        result: the run.
        files: the files written (the log's path is named).

    Returns:
        The line.
    """
    s = loop_stats(result)
    parts = [result.message]
    if result.ticks > 1:
        n = min(result.ticks, result.n_ticks_planned)
        err = mean_goal_error(result.log["q"][:n], result.log["goal"][:n], result.goals)
        lat = s["latency_us"]
        parts.append(
            f"final mean |q - q_goal| {err[-1]:.4f} rad; {s['rate_hz']:.0f} Hz, "
            f"{s['missed_cycles']} missed cycles, latency p50/p99/max "
            f"{lat['p50']:.0f}/{lat['p99']:.0f}/{lat['max']:.0f} us"
        )
    if files and "log" in files:
        parts.append(f"log kept in {files['log']}")
    return "; ".join(parts)


def load_report(path: str | Path) -> dict[str, Any]:
    """A ``report.json`` written by :func:`write_outputs`.

    Args:
        path: the file or its directory.

    Returns:
        The report dict.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "report.json"
    return json.loads(path.read_text())
