"""Gain search: any controller's params on a scenario protocol, sharded, chunked, resumable.

    python sweeps/gain_search.py                      # small default: a few minutes on 2 CPUs
    python sweeps/gain_search.py --controller ic --method grid --n 27 --full
    python sweeps/gain_search.py --method grad --steps 30 --lr 0.1
    python sweeps/gain_search.py --method grad --init runs/gain_search/aic/best_params.json
    python sweeps/gain_search.py --controller mine --dim gain=1:100 --dim var_x=0.1:10

Methods: ``grid`` (k^d points), ``random``, ``sobol``, ``halton`` (vmapped over params, the
arm axis sharded over all devices) and ``grad`` (Adam through the differentiable MJX
rollout, see :mod:`maic_jax.sweep.gradients`). Objective: ``loss`` = mean squared joint goal error
over the protocol (rad^2). Outputs in ``--out`` (default ``runs/gain_search/<controller>``):
``trials.csv`` (every trial, appended per chunk; a killed run resumes), ``best_params.json``
(load with ``maic_jax.sweep.load_params``), ``summary.json`` and ``search.png``.
Several hosts: ``--coordinator host:port --num-processes N --process-id i`` on each.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _script

METHODS = ("sobol", "halton", "random", "grid", "grad")


def parse() -> argparse.ArgumentParser:
    ap = _script.parser(__doc__, "runs/gain_search/<controller>", resumable=True, distributed=True)
    ap.add_argument("--controller", default=None, help="default: aic if present, else ic")
    ap.add_argument("--scenario", default="vanilla")
    ap.add_argument("--method", default="sobol", choices=METHODS)
    ap.add_argument("--n", type=int, default=64, help="trials (grid: k^d <= n points)")
    ap.add_argument("--chunk", type=int, default=32, help="trials per chunk (one batch)")
    ap.add_argument(
        "--dim", action="append", default=[], help="FIELD=LOW:HIGH[:lin|log][:value|scale]"
    )
    ap.add_argument("--fields", default="", help="comma-separated fields to search (default all)")
    g = ap.add_argument_group("gradient search (--method grad)")
    g.add_argument("--init", default=None, help="params JSON to start from (default: defaults)")
    g.add_argument("--steps", type=int, default=10)
    g.add_argument("--lr", type=float, default=0.1, help="Adam step in search coordinates")
    g.add_argument("--clip", type=float, default=1.0, help="global-norm gradient clip")
    g.add_argument("--grad-arms", type=int, default=1, help="noise seeds averaged per step")
    g.add_argument("--window", type=int, default=1000, help="ticks per checkpointed window")
    g.add_argument("--truncate", action="store_true", help="truncated backprop at windows")
    g.add_argument("--grad-mode", default="reverse", choices=("reverse", "forward"))
    return ap


def main(argv=None) -> int:
    return _script.main(parse(), run, argv)


def run(a: argparse.Namespace) -> int:
    import numpy as np

    from maic_jax import controllers as registry
    from maic_jax import scenarios as scen
    from maic_jax import search_space as ss
    from maic_jax import sweep

    name = a.controller or ("aic" if "aic" in registry.names() else "ic")
    ctrl = registry.get(name)
    sc = scen.get(a.scenario)
    if a.n < 1 or a.chunk < 1 or a.steps < 0:
        raise ValueError("--n and --chunk must be >= 1, --steps >= 0")
    base = sweep.load_params(a.init, ctrl) if a.init else ctrl.default_params()
    only = [f for f in a.fields.split(",") if f]
    space = ss.space_for(name, base, a.dim, only)
    space = ss.validate(space, base, name, ctrl.validate)
    out = Path(a.out or f"runs/gain_search/{name}")
    protocol = "full" if a.full else "quick"
    problem = sweep.make_problem(
        ctrl, sc, quick=not a.full, duration_s=a.duration, seed=a.seed, base_params=base
    )
    t0 = time.perf_counter()
    cols = [d.column for d in space]
    if a.method == "grad":
        init = np.array(
            [1.0 if d.mode == "scale" else float(np.mean(getattr(base, d.name))) for d in space]
        )
        lo, hi = np.array([d.low for d in space]), np.array([d.high for d in space])
        init = np.clip(init, lo, hi)
        rows = []

        def log(rec):
            rows.append(rec)
            print(
                f"step {rec.it:3d}  loss {rec.loss:.4e}  |g| {rec.grad_norm:.2e}"
                + ("  (failed)" if rec.failed else ""),
                flush=True,
            )

        sweep.grad_search(
            problem,
            space,
            init,
            steps=a.steps,
            lr=a.lr,
            clip=a.clip,
            n_arms=a.grad_arms,
            window=a.window,
            truncate=a.truncate,
            mode=a.grad_mode,
            callback=log,
        )
        # re-evaluate the first and every iterate with the standard rollout (full solver)
        vals = np.stack([r.values for r in rows])
        p = ss.to_params(space, base, vals, broadcast=False)
        res = sweep.evaluate(
            problem, np.arange(len(rows)), params=p, batched_fields=[d.name for d in space]
        )
        table = {
            "trial": np.arange(len(rows)),
            **{c: vals[:, j] for j, c in enumerate(cols)},
            "grad_loss": np.array([r.loss for r in rows]),
            "grad_norm": np.array([r.grad_norm for r in rows]),
            **res,
        }
        if sweep.is_writer():
            out.mkdir(parents=True, exist_ok=True)
            _write_table(out / "grad.csv", table)
        csv_name = "grad.csv"
    else:
        unit = ss.points(space, a.method, a.n, a.seed)
        values = ss.from_unit(space, unit)

        searched = [d.name for d in space]

        def eval_chunk(ids):
            p = ss.to_params(space, base, values[ids], broadcast=False)
            res = sweep.evaluate(problem, ids, params=p, batch_to=a.chunk, batched_fields=searched)
            return {**{c: values[ids, j] for j, c in enumerate(cols)}, **res}

        meta = {
            "kind": "gain_search",
            "controller": name,
            "scenario": sc.name,
            "protocol": protocol,
            "duration": a.duration,
            "method": a.method,
            "n": len(values),
            "seed": a.seed,
            "chunk": a.chunk,
            "space": [list(d) for d in space],
            "base": {f: v.tolist() for f, v in ss.array_fields(base).items()},
        }
        # the starting params (the controller's defaults or --init), same compiled shape
        p0 = ss.replace(base, **{f: np.asarray(getattr(base, f))[None] for f in searched})
        start = sweep.evaluate(
            problem, np.zeros(1, int), params=p0, batch_to=a.chunk, batched_fields=searched
        )
        start_loss = None if start["failed"][0] else float(start["loss"][0])
        table = sweep.run_chunked(
            out / "trials.csv", len(values), a.chunk, eval_chunk, meta, fresh=a.fresh
        )
        csv_name = "trials.csv"
    if not sweep.is_writer():
        return 0
    seconds = time.perf_counter() - t0
    i = sweep.best_trial(table)
    best_vals = np.array([table[c][i] for c in cols])
    best = ss.at(space, base, best_vals)
    info = {
        "scenario": sc.name,
        "protocol": protocol,
        "method": a.method,
        "loss": float(table["loss"][i]),
        "trial": int(table["trial"][i]),
        "goal_rmse_full": float(table["goal_rmse_full"][i]),
    }
    sweep.save_params(out / "best_params.json", name, best, **info)
    if a.method == "grad":
        start_loss = None if table["failed"][0] else float(table["loss"][0])
    summ = {
        "controller": name,
        **info,
        "seconds": seconds,
        "csv": str(out / csv_name),
        "best": {c: float(v) for c, v in zip(cols, best_vals, strict=True)},
        "start_loss": start_loss,
        "trials": sweep.summary(
            table, ["loss", "goal_rmse_full", "goal_rmse_steady", "goal_std_steady"]
        ),
    }
    _script.write_json(out / "summary.json", summ)
    if not a.no_plot:
        _plot(out / "search.png", table, cols, space, name, a.method)
    n_failed = int(np.sum(table["failed"]))
    print(
        f"{name} on {sc.name} ({protocol}): {len(table['trial'])} trials, {n_failed} failed, "
        f"{seconds:.0f} s; best loss {info['loss']:.4e} rad^2 "
        f"(goal RMSE {info['goal_rmse_full']:.4f} rad) at "
        + ", ".join(f"{c}={v:.4g}" for c, v in zip(cols, best_vals, strict=True))
        + "; starting params: loss "
        + ("failed" if start_loss is None else f"{start_loss:.4e}")
        + f"\n-> {out / 'best_params.json'}"
    )
    return 0


def _write_table(path: Path, table: dict) -> None:
    import csv

    import numpy as np

    names = list(table)
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(names)
        for i in range(len(table[names[0]])):
            w.writerow([repr(float(np.asarray(table[c][i]))) for c in names])


def _plot(path: Path, table: dict, cols: list, space, name: str, method: str) -> None:
    import numpy as np

    plt = _script.pyplot()

    ok = ~np.asarray(table["failed"], bool)
    if method == "grad":
        fig, ax = plt.subplots(1, 1, figsize=(5, 3.5))
        ax.semilogy(table["trial"], table["loss"], "o-", label="rollout loss")
        ax.semilogy(table["trial"], table["grad_loss"], "x--", label="differentiable loss")
        ax.set_xlabel("Adam step")
        ax.set_ylabel("mean sq. goal error [rad$^2$]")
        ax.legend()
    else:
        k = len(cols)
        ncol = min(k, 3)
        nrow = -(-k // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 3.2 * nrow), squeeze=False)
        for j, (c, d) in enumerate(zip(cols, space, strict=True)):
            ax = axes[j // ncol][j % ncol]
            ax.scatter(table[c][ok], table["loss"][ok], s=10, label="ok")
            if np.any(~ok):
                top = np.nanmax(table["loss"][ok]) if ok.any() else 1.0
                ax.scatter(
                    table[c][~ok],
                    np.full((~ok).sum(), top),
                    marker="x",
                    c="r",
                    s=14,
                    label="failed",
                )
            ax.set_yscale("log")
            if d.log:
                ax.set_xscale("log")
            ax.set_xlabel(c)
            ax.set_ylabel("loss [rad$^2$]")
        for j in range(k, nrow * ncol):
            axes[j // ncol][j % ncol].axis("off")
        axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{name}: {method} search")
    _script.save_figure(fig, path)


if __name__ == "__main__":
    _script.run_script("gain_search", main)
