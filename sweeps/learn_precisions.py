"""Learned precisions vs the hand-tuned variances, on the paper's five experiments.

    python sweeps/learn_precisions.py                      # AIC, quick protocol
    python sweeps/learn_precisions.py --controller uaic --steps 20 --rate 0.5

(a) online: the controller descends F in its log-precisions while it runs
    (:func:`maic_jax.controllers.online_precision.online_precisions`; the 1/2 log|Sigma|
    terms of F make the minimum Sigma = E[eps^2] instead of Sigma -> infinity);
(b) offline: Adam on the log-variances by gradients of the task loss (mean squared joint
    goal error) through the MJX rollout of the vanilla protocol
    (:func:`maic_jax.sweep.grad_search`).

Both are compared with the hand-tuned defaults (the controller's default preset) on every
experiment (Table 1 metrics). Outputs in ``--out`` (default
``runs/learn_precisions/<controller>``): ``summary.json`` (with the final online
variances of (a)), ``table.md``, ``learned_params.json`` (b) and ``compare.png``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _script

COLUMNS = ("goal_rmse_transient", "goal_rmse_steady", "goal_std_steady", "perception_rmse_full")


def parse() -> argparse.ArgumentParser:
    ap = _script.parser(__doc__, "runs/learn_precisions/<controller>")
    ap.add_argument("--controller", default="aic")
    ap.add_argument("--scenarios", default="vanilla,inertial,constraint,human,noisy")
    ap.add_argument("--rate", type=float, default=0.2, help="(a) rate of d log Pi / dt")
    ap.add_argument("--steps", type=int, default=8, help="(b) Adam steps")
    ap.add_argument("--lr", type=float, default=0.3, help="(b) Adam step in log-variance")
    ap.add_argument(
        "--grad-duration",
        type=float,
        default=None,
        help="(b) seconds of the vanilla protocol to train on (default: protocol)",
    )
    ap.add_argument("--truncate", action="store_true", help="(b) truncated backprop")
    ap.add_argument("--window", type=int, default=1000)
    ap.add_argument("--skip", default="", help="comma-separated: online, grad")
    return ap


def main(argv=None) -> int:
    return _script.main(parse(), run, argv)


def run(a: argparse.Namespace) -> int:
    import numpy as np

    from maic_jax import controllers as registry
    from maic_jax import metrics, sweep
    from maic_jax import search_space as ss
    from maic_jax.controllers.online_precision import online_precisions

    ctrl = registry.get(a.controller)
    base = ctrl.default_params()
    var_fields = [f for f in ss.fields(base) if f.startswith("var_")]
    if not var_fields:
        raise ValueError(f"{ctrl.name} has no variance fields (var_*) to learn")
    if a.rate < 0 or a.steps < 0:
        raise ValueError("--rate and --steps must be >= 0")
    scenarios = [s for s in a.scenarios.split(",") if s]
    skip = set(a.skip.split(","))
    out = Path(a.out or f"runs/learn_precisions/{ctrl.name}")
    out.mkdir(parents=True, exist_ok=True)
    doc: dict = {
        "controller": ctrl.name,
        "protocol": "full" if a.full else "quick",
        "hand_tuned": {f: ss.array_fields(base)[f].tolist() for f in var_fields},
    }
    sets = {"hand-tuned": base}
    t0 = time.perf_counter()
    if "grad" not in skip:
        space = tuple(
            d for d in ss.SPACES.get(ctrl.name, ss.auto_space(base)) if d.name in var_fields
        )
        pb = sweep.make_problem(
            ctrl, "vanilla", quick=not a.full, duration_s=a.grad_duration or a.duration, seed=a.seed
        )
        init = np.array([float(np.mean(getattr(base, d.name))) for d in space])
        trace = sweep.grad_search(
            pb,
            space,
            init,
            steps=a.steps,
            lr=a.lr,
            window=a.window,
            truncate=a.truncate,
            callback=lambda r: print(f"(b) step {r.it}: loss {r.loss:.4e}", flush=True),
        )
        ok = [r for r in trace if not r.failed and np.isfinite(r.loss)]
        best = min(ok, key=lambda r: r.loss) if ok else trace[0]
        learned = ss.at(space, base, best.values)
        sets["task-gradient"] = learned
        sweep.save_params(
            out / "learned_params.json",
            ctrl.name,
            learned,
            method="task-loss gradient",
            loss=best.loss,
        )
        doc["task_gradient"] = {
            "trace": [
                {
                    "step": r.it,
                    "loss": r.loss,
                    "grad_norm": r.grad_norm,
                    "values": dict(zip([d.name for d in space], r.values.tolist(), strict=True)),
                }
                for r in trace
            ],
            "learned": {d.name: float(v) for d, v in zip(space, best.values, strict=True)},
        }
    print(f"(b) done in {time.perf_counter() - t0:.0f} s", flush=True)
    results = sweep.evaluate_experiments(
        ctrl, sets, scenarios, quick=not a.full, duration_s=a.duration, seed=a.seed
    )
    if "online" not in skip:
        online = online_precisions(ctrl, rate=a.rate)
        res = sweep.evaluate_experiments(
            online,
            {"online-F": base},
            scenarios,
            quick=not a.full,
            duration_s=a.duration,
            seed=a.seed,
        )
        results.update(res)
        doc["online"] = {
            "rate": a.rate,
            "final_variances": {
                s: {f: np.asarray(t[f"learned_{f}"][0]).tolist() for f in var_fields}
                for s, t in res["online-F"].items()
            },
        }
    doc["seconds"] = time.perf_counter() - t0
    agg = {
        lab: {
            s: metrics.aggregate(
                {k: v for k, v in t.items() if not k.startswith("learned_") and np.ndim(v) == 1}
            )
            for s, t in per.items()
        }
        for lab, per in results.items()
    }
    doc["results"] = agg
    _script.write_json(out / "summary.json", doc)
    md = _table(agg, scenarios)
    (out / "table.md").write_text(md)
    print(md)
    if not a.no_plot:
        _plot(out / "compare.png", agg, scenarios, ctrl.name)
    return 0


def _table(agg: dict, scenarios: list) -> str:
    lines = [
        "| variances | scenario | " + " | ".join(COLUMNS) + " | failed |",
        "|---|---|" + "---|" * (len(COLUMNS) + 1),
    ]
    for lab, per in agg.items():
        for s in scenarios:
            r = per[s]
            cells = [("-" if r.get(c) is None or r[c] != r[c] else f"{r[c]:.4f}") for c in COLUMNS]
            lines.append(f"| {lab} | {s} | " + " | ".join(cells) + f" | {r['n_failed']} |")
    return "\n".join(lines) + "\n"


def _plot(path: Path, agg: dict, scenarios: list, name: str) -> None:
    import numpy as np

    plt = _script.pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    labels = list(agg)
    w = 0.8 / len(labels)
    for ax, col in zip(axes, ("goal_rmse_transient", "goal_rmse_steady"), strict=True):
        positive = False
        for i, lab in enumerate(labels):
            v = np.array([agg[lab][s].get(col) for s in scenarios], float)  # None -> NaN
            positive |= bool(np.any(v > 0))
            ax.bar(np.arange(len(scenarios)) + i * w, v, w, label=lab)
        ax.set_xticks(np.arange(len(scenarios)) + 0.4 - w / 2, scenarios, fontsize=8)
        if positive:  # a protocol too short for a steady phase has no values to log-scale
            ax.set_yscale("log")
        ax.set_ylabel(f"{col.replace('_', ' ')} [rad]")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{name}: hand-tuned vs learned variances")
    _script.save_figure(fig, path)


if __name__ == "__main__":
    _script.run_script("learn_precisions", main)
