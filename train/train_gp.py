"""Fit the end-effector GP (:mod:`maic_jax.senses.gp`) on the GP data set and report its
quality: test-split end-effector error (mean, rms, p95, max), error at the paper's goals and
along the joint-space paths between them, and a heat map of the test error over the
workspace (the paper's appendix figure).

    python train/make_gp_data.py            # the data set -> data/gp/gp_data.npz
    python train/train_gp.py                # DTC, 500 basis points -> data/gp/gp.npz
    python train/train_gp.py --method exact --out data/gp/gp_exact.npz --no-plot

``data/gp/gp.npz`` is what the controllers load by default (``maic_jax.senses.gp.
load_default``); the report goes to ``<out>.json`` and the picture to docs/img/gp_error.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import maic_jax  # noqa: F401  (XLA CPU flag before jax initialises)
from maic_jax import ik, panda, precision
from maic_jax.senses import gp as gp_lib


def goal_paths(n_per_leg: int = 50) -> np.ndarray:
    """(4 n, 7) joint configurations on straight lines home -> goal 1 -> 2 -> 3 -> 4."""
    seq = np.concatenate([panda.HOME[None], panda.GOALS])
    s = np.linspace(0.0, 1.0, n_per_leg, endpoint=False)[:, None]
    return np.concatenate([a + s * (b - a) for a, b in zip(seq[:-1], seq[1:], strict=True)])


def on_task_errors(gp: gp_lib.GP) -> dict:
    """Errors (m) at the four goals and along the joint paths between them."""
    import jax
    import jax.numpy as jnp

    from maic_jax import kinematics

    fk = jax.vmap(kinematics.flange_position)
    out = {}
    for name, q in (("goals", panda.GOALS), ("goal_paths", goal_paths())):
        e = gp_lib.errors(gp, q, np.asarray(fk(jnp.asarray(q))))
        out[name] = {k: v for k, v in e.items() if k != "per_point"}
    return out


def heat_map(ds: ik.Dataset, err: np.ndarray, path: Path, title: str) -> None:
    """3D scatter of the test points at their grid positions, coloured by the error (mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = ds.target[ds.test]
    fig = plt.figure(figsize=(7.0, 5.6))
    ax = fig.add_subplot(projection="3d")
    sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=1e3 * err, cmap="inferno", s=6)
    goals = np.stack([panda.dh_flange_pose(g)[:3, 3] for g in panda.GOALS])
    ax.scatter(*goals.T, c="cyan", s=60, marker="*", label="goals 1-4 (flange)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="end-effector error (mm)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/gp/gp_data.npz", help="data set (make_gp_data.py)")
    ap.add_argument("--out", default="data/gp/gp.npz", help="GP file to write")
    ap.add_argument("--method", choices=("dtc", "exact"), default="dtc")
    d = gp_lib.FitConfig()
    ap.add_argument("--basis", type=int, default=d.n_basis, help="DTC basis points M")
    ap.add_argument("--hyper", type=int, default=d.n_hyper, help="marginal-likelihood subset")
    ap.add_argument("--steps", type=int, default=d.steps, help="Adam steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default="docs/img/gp_error.png", help="heat-map PNG")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    for name in ("basis", "hyper", "steps"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    precision.configure(True)  # fit in float64 whatever the device
    try:
        ds = ik.load_dataset(args.data)
    except ValueError as e:
        print(f"train_gp: {e}", file=sys.stderr)
        return 2
    cfg = gp_lib.FitConfig(
        n_hyper=args.hyper,
        steps=args.steps,
        method=args.method,
        n_basis=args.basis,
        seed=args.seed,
    )
    gp, info = gp_lib.fit(ds.q[ds.train], ds.ee[ds.train], cfg, progress=True)
    test = gp_lib.errors(gp, ds.q[ds.test], ds.ee[ds.test])
    report = {
        "file": args.out,
        "data": args.data,
        "fit": info,
        "test": {k: v for k, v in test.items() if k != "per_point"},
        **on_task_errors(gp),
    }
    gp_lib.save(gp, args.out, {"fit": info, "test": report["test"], "data": args.data})
    Path(args.out).with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    if not args.no_plot:
        t = report["test"]
        title = (
            f"GP end-effector error on the test split ({len(ds.test)} points, "
            f"{info['method']}, M={info['n_basis']}):\nmean {1e3 * t['mean_m']:.3f} mm, "
            f"max {1e3 * t['max_m']:.3f} mm"
        )
        heat_map(ds, test["per_point"], Path(args.plot), title)
        report["plot"] = args.plot
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
