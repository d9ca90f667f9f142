"""Disturbance Monte Carlo: success rate and distributions of the Table 1 metrics.

    python sweeps/monte_carlo.py                                # every controller, quick protocol
    python sweeps/monte_carlo.py --controllers aic,uaic --n 256 --full
    python sweeps/monte_carlo.py --params aic=runs/gain_search/aic/best_params.json

Each trial draws scenario parameters (:class:`maic_jax.sweep.MCRanges`): payload (bottle and
water mass, slosh stiffness and damping), band stiffness, push size, duration and timing,
joint noise, friction scale, link mass and armature mismatch. Every controller sees the
same draws (trial i is the same world for all). A trial succeeds when it did not fail
(diverged, left its joint range, non-finite torque) and its steady-state goal RMSE is below
``--tol`` rad. Outputs in ``--out`` (default ``runs/monte_carlo``): ``<controller>.csv``
(chunked, resumable), ``summary.json``, ``metrics.png`` (distributions) and
``success.png``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import _script

METRICS = ("goal_rmse_transient", "goal_rmse_steady", "goal_std_transient", "goal_std_steady")


def parse() -> argparse.ArgumentParser:
    ap = _script.parser(__doc__, "runs/monte_carlo", resumable=True, distributed=True)
    ap.add_argument("--controllers", default="", help="comma-separated (default: all present)")
    ap.add_argument("--n", type=int, default=32, help="trials per controller")
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--tol", type=float, default=0.05, help="steady goal RMSE for success (rad)")
    ap.add_argument("--no-payload", action="store_true", help="the bare arm (no bottle)")
    ap.add_argument("--params", action="append", default=[], help="NAME=FILE params to use")
    return ap


def main(argv=None) -> int:
    return _script.main(parse(), run, argv)


def run(a: argparse.Namespace) -> int:
    import numpy as np

    from maic_jax import controllers as registry
    from maic_jax import sweep

    if a.n < 1 or a.chunk < 1:
        raise ValueError("--n and --chunk must be >= 1")
    if not (np.isfinite(a.tol) and a.tol > 0):
        raise ValueError(f"--tol must be > 0, got {a.tol}")
    names = [c for c in a.controllers.split(",") if c] or [
        n for n in registry.names() if "image" not in registry.get(n).senses
    ]
    ctrls = [registry.get(n) for n in names]
    files = dict(kv.split("=", 1) for kv in a.params)
    params = {n: sweep.load_params(f, n) for n, f in files.items()}
    sc = sweep.MC_SCENARIO if not a.no_payload else sweep.MC_SCENARIO._replace(bottle=None)
    out = Path(a.out or "runs/monte_carlo")
    results, tables = {}, {}
    for ctrl in ctrls:
        t0 = time.perf_counter()
        try:
            problem = sweep.make_problem(
                ctrl,
                sc,
                quick=not a.full,
                duration_s=a.duration,
                seed=a.seed,
                common_noise=False,
                base_params=params.get(ctrl.name),
            )
        except (ValueError, OSError, FileNotFoundError) as e:  # e.g. a learned sense not trained
            print(f"monte_carlo: skipping {ctrl.name}: {e}", file=sys.stderr)
            continue

        def eval_chunk(ids, problem=problem):
            dist, model, drawn = sweep.draw_scenarios(problem, ids)
            res = sweep.evaluate(problem, ids, dists=dist, model=model, batch_to=a.chunk)
            return {**drawn, **res}

        meta = {
            "kind": "monte_carlo",
            "controller": ctrl.name,
            "payload": sc.bottle is not None,
            "full": a.full,
            "duration": a.duration,
            "n": a.n,
            "seed": a.seed,
            "chunk": a.chunk,
            "ranges": sweep.MCRanges()._asdict(),
            "params": files.get(ctrl.name),
        }
        table = sweep.run_chunked(
            out / f"{ctrl.name}.csv", a.n, a.chunk, eval_chunk, meta, fresh=a.fresh
        )
        if not sweep.is_writer():
            continue
        ok = ~table["failed"] & (table["goal_rmse_steady"] < a.tol)
        s = sweep.summary(table, list(METRICS) + ["loss"])
        s["success_rate"] = float(ok.mean())
        s["seconds"] = time.perf_counter() - t0
        results[ctrl.name], tables[ctrl.name] = s, table
        print(
            f"{ctrl.name}: success {s['success_rate']:.0%} of {s['n']} "
            f"({s['n_failed']} failed), steady RMSE median "
            f"{_get(s, 'goal_rmse_steady', 'median')} rad, {s['seconds']:.0f} s"
        )
    if not sweep.is_writer() or not results:
        return 0 if results or not sweep.is_writer() else 1
    doc = {
        "tol": a.tol,
        "protocol": "full" if a.full else "quick",
        "payload": sc.bottle is not None,
        "ranges": sweep.MCRanges()._asdict(),
        "results": results,
    }
    _script.write_json(out / "summary.json", doc)
    if not a.no_plot:
        _plot(out, tables, results, a.tol)
    return 0


def _get(s, k, stat):
    v = s.get(k)
    return "-" if v is None else f"{v[stat]:.4f}"


def _plot(out: Path, tables: dict, results: dict, tol: float) -> None:
    import numpy as np

    plt = _script.pyplot()

    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.3))
    for ax, m in zip(axes, METRICS, strict=True):
        data, labels = [], []
        for name, t in tables.items():
            v = np.asarray(t[m])[~t["failed"]]
            v = v[np.isfinite(v)]
            if v.size:
                data.append(v)
                labels.append(name)
        if data:
            ax.boxplot(data, tick_labels=labels)
        ax.set_yscale("log")
        ax.set_title(m.replace("_", " "), fontsize=9)
        if "steady" in m and "rmse" in m:
            ax.axhline(tol, ls="--", c="k", lw=0.8)
    axes[0].set_ylabel("rad")
    _script.save_figure(fig, out / "metrics.png")
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.bar(list(results), [r["success_rate"] for r in results.values()])
    ax.set_ylim(0, 1)
    ax.set_ylabel(f"success rate (steady RMSE < {tol} rad)")
    _script.save_figure(fig, out / "success.png")


if __name__ == "__main__":
    _script.run_script("monte_carlo", main)
