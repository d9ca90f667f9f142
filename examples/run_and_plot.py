"""Run a controller on one of the paper's experiments and plot its joint goal error.

What you learn: the three calls behind ``maic run``: a controller from the registry
(`maic_jax.controllers.get`), an experiment (`maic_jax.scenarios.get`) and the batched
closed loop (`maic_jax.rollout.run`), and how to read its result: the logs (per arm, every
10 ticks) for a figure, and the error sums reduced on the device for the Table 1 metrics
(`maic_jax.metrics.arm_metrics`).

    python examples/run_and_plot.py                       # AIC, vanilla, 4 goals x 5 s
    python examples/run_and_plot.py --controller uaic --scenario human --arms 4
    python examples/run_and_plot.py --duration 0.1        # a smoke run: compile + 100 ticks

The first call compiles the closed loop (10-20 s on a laptop CPU); the 20 s protocol of the
default then runs in a few seconds.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import maic_jax  # noqa: F401  (sets the XLA CPU flag before jax starts)


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="aic", help="a name of controllers.names()")
    ap.add_argument("--scenario", default="vanilla", help="vanilla, inertial, constraint, ...")
    ap.add_argument("--hold", type=float, default=5.0, help="seconds each goal is held")
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: 4 holds)")
    ap.add_argument("--arms", type=int, default=2, help="arms (seeded disturbance draws)")
    ap.add_argument("--out", default="runs/examples/goal_error.png", help="the figure")
    a = ap.parse_args(argv)

    import numpy as np

    from maic_jax import controllers, metrics, plots, precision, rollout, scenarios

    precision.configure()  # float64 on a CPU, float32 on a GPU
    ctrl = controllers.get(a.controller)
    # each goal held `hold` s, its first half the transient phase of the metrics
    sc = scenarios.get(a.scenario, hold_s=a.hold, transient_s=a.hold / 2)
    res = rollout.run(ctrl, sc, n_arms=a.arms, seed=0, duration_s=a.duration)

    # logs: t (arms, T), q (arms, T, 7), goal (arms, T) index into the scenario's goals
    t, err = plots.mean_abs_goal_error(res.logs, sc.goals_array)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plots.goal_error_figure({ctrl.name: (t, err)}, f"{sc.name}", out, windows=sc.push_windows())

    # the Table 1 metrics of every arm, then their mean over the arms that did not fail
    per_arm = metrics.arm_metrics(res.acc, res.flags)
    summary = metrics.aggregate(per_arm)
    print(
        f"{ctrl.name} on {sc.name}, {a.arms} arms, {t[-1]:.2f} s: goal RMSE "
        f"{summary['goal_rmse_full']:.4f} rad (final mean |q - q_goal| {err[-1]:.4f} rad), "
        f"{summary['n_failed']} failed -> {out}"
    )
    assert np.all(np.isfinite(err))
    return summary


if __name__ == "__main__":
    main()
