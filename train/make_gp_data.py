"""The GP data set (paper appendix "GP training"): a 21 x 21 x 21 Cartesian grid over the
workspace box :data:`maic_jax.ik.WORKSPACE`, joints by batched inverse kinematics
(:func:`maic_jax.ik.solve`), failures flagged and dropped, 80/20 train/test split (seeded).

Writes ``OUT/gp_data.npz`` (arrays, no pickles) and ``OUT/gp_data.json`` (metadata: box,
IK settings, success rate, residuals, split, model hash). Prints the IK report.

    python train/make_gp_data.py                    # -> data/gp/ (about a minute on 2 cores)
    python train/make_gp_data.py --n 11 --out /tmp/gp_small
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import maic_jax  # noqa: F401  (XLA CPU flag before jax initialises)
from maic_jax import ik, precision


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=21, help="grid points per axis (default 21)")
    ap.add_argument("--out", default="data/gp", help="output directory (default data/gp)")
    ap.add_argument("--seed", type=int, default=0, help="split seed (default 0)")
    ap.add_argument("--iters", type=int, default=ik.IKConfig().n_iter, help="IK iterations")
    args = ap.parse_args(argv)
    if args.n < 2:
        ap.error(f"--n must be >= 2, got {args.n}")
    precision.configure(True)  # IK in float64 whatever the device
    t0 = time.perf_counter()
    ds = ik.make_dataset(args.n, cfg=ik.IKConfig(n_iter=args.iters), seed=args.seed)
    path = ik.save_dataset(ds, args.out)
    m = ds.meta
    report = {
        k: m[k]
        for k in (
            "n_points",
            "n_ok",
            "success_rate",
            "residual_mean_m",
            "residual_max_m",
            "n_train",
            "n_test",
            "box",
        )
    }
    report["time_s"] = round(time.perf_counter() - t0, 1)
    report["file"] = str(path)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
