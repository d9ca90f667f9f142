"""Train the multimodal VAE (:mod:`maic_jax.senses.mvae`) on a data set of make_image_data.py.

    python train/train_mvae.py                         # CPU default: minutes, 2k samples
    python train/train_mvae.py --config full --data data/images_50k.npz --out checkpoints/mvae-full

Checkpoints (``--out``, a directory): ``model.msgpack`` (flax msgpack: params + data stats),
``train_state.msgpack`` (optimizer state, step, RNG key) and ``meta.json`` (image size,
latent size, architecture, hashes, settings, per-epoch evaluation history). Run the same
command again after a kill: it resumes from the last checkpoint and ends where an
uninterrupted run would. ``--beta`` weights the KL term (0: the authors' autoencoder).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

import maic_jax  # noqa: F401  (XLA CPU flag before jax initialises)
from maic_jax.senses import mvae

#: Named configurations: (architecture, training settings).
CONFIGS: dict[str, tuple[mvae.Config, mvae.TrainConfig]] = {
    # small enough to train in minutes on 2 CPU cores
    "cpu": (
        mvae.Config(
            image_size=128,
            latent=16,
            enc_channels=(8, 16, 32, 32),
            dec_channels=(32, 16, 8, 8),
            dec_s0=8,
            hidden=128,
        ),
        mvae.TrainConfig(epochs=8, batch=32, lr=2e-3, save_every=100),
    ),
    # the GPU configuration (50k samples)
    "full": (
        mvae.Config(
            image_size=128,
            latent=32,
            enc_channels=(32, 64, 128, 128),
            dec_channels=(64, 32, 16, 8),
            dec_s0=8,
            hidden=256,
        ),
        mvae.TrainConfig(epochs=15, batch=128, lr=1e-3, save_every=500),
    ),
    "tiny": (mvae.TINY, mvae.TrainConfig(epochs=2, batch=16, lr=3e-3, save_every=10)),
}


def figures(ckpt: str, data: dict, out_dir: str, n: int = 6) -> list[Path]:
    """Reconstructions of evaluation samples and the per-epoch evaluation curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model = mvae.load_model(ckpt)
    meta = mvae.read_meta(ckpt)
    tc = mvae.TrainConfig(
        **{**meta["train"], "weights": mvae.LossWeights(**meta["train"]["weights"])}
    )
    _, ev = mvae.split(len(data["q"]), tc.eval_frac, tc.seed)
    idx = ev[:n]
    x = data["images"][idx] / 255.0
    both, qb = mvae.reconstruct(model, x, data["q"][idx])
    jonly, _ = mvae.reconstruct(model, x, data["q"][idx], use_image=False)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, n, figsize=(1.7 * n, 5.4))
    for j in range(n):
        for r, (img, title) in enumerate(
            ((x[j], "camera"), (both[j], "g_v(z), both"), (jonly[j], "g_v(z), joints only"))
        ):
            axes[r, j].imshow(np.asarray(img), cmap="gray", vmin=0, vmax=1)
            axes[r, j].axis("off")
            if j == 0:
                axes[r, j].set_title(title, fontsize=8, loc="left")
        err = float(np.sqrt(np.sum((np.asarray(both[j]) - x[j]) ** 2)))
        axes[1, j].text(2, 124, f"|e|_F={err:.1f}", color="w", fontsize=7)
    fig.tight_layout()
    rec = out / "mvae_reconstructions.png"
    fig.savefig(rec, dpi=110)
    plt.close(fig)
    h = meta["history"]
    ep = [e["epoch"] for e in h]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3))
    for tag in ("both", "joints_only", "image_only"):
        ax[0].plot(ep, [e["eval"][tag]["image_fro_mean"] for e in h], "o-", label=tag)
        ax[1].plot(ep, [e["eval"][tag]["joint_rmse"] for e in h], "o-", label=tag)
    ax[0].set(xlabel="epoch", ylabel="mean ||x - g_v(z)||_F", title="image error (eval)")
    ax[1].set(xlabel="epoch", ylabel="RMS joint error (rad)", title="joints error (eval)")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    curve = out / "mvae_training.png"
    fig.savefig(curve, dpi=110)
    plt.close(fig)
    return [rec, curve]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", choices=list(CONFIGS), default="cpu")
    ap.add_argument("--data", default="data/images_2k.npz")
    ap.add_argument("--out", default="checkpoints/mvae")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--beta", type=float, default=None, help="KL weight (default 0)")
    ap.add_argument("--w-q", type=float, default=None, help="joints MSE weight (default 1)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--sweep-beta",
        default=None,
        help="comma-separated KL weights: train one model each into OUT/beta_<b>, write "
        "OUT/kl_sweep.json with their evaluation metrics",
    )
    ap.add_argument("--figures", default=None, help="only draw figures of --out into this dir")
    args = ap.parse_args(argv)
    if args.figures:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from make_image_data import load

        for f in figures(args.out, load(args.data), args.figures):
            print("wrote", f)
        return 0
    if args.sweep_beta:
        summary = {}
        for b in [float(x) for x in args.sweep_beta.split(",")]:
            out = str(Path(args.out) / f"beta_{b:g}")
            run = ["--config", args.config, "--data", args.data, "--beta", str(b), "--out", out]
            for flag, v in (("--epochs", args.epochs), ("--seed", args.seed), ("--w-q", args.w_q)):
                run += [flag, str(v)] if v is not None else []
            main(run + (["--no-progress"] if args.no_progress else []))
            meta = mvae.read_meta(out)
            summary[f"{b:g}"] = {"history": meta["history"], "wall_s": meta.get("train_wall_s")}
        (Path(args.out) / "kl_sweep.json").write_text(json.dumps(summary, indent=1))
        return 0

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from make_image_data import load  # the data set's reader, next to this script

    cfg, tc = CONFIGS[args.config]
    w = tc.weights
    w = w._replace(
        beta=w.beta if args.beta is None else args.beta,
        w_q=w.w_q if args.w_q is None else args.w_q,
    )
    tc = tc._replace(
        weights=w,
        epochs=tc.epochs if args.epochs is None else args.epochs,
        seed=tc.seed if args.seed is None else args.seed,
    )
    data = load(args.data)
    size = data["images"].shape[1]
    if size != cfg.image_size:
        raise SystemExit(
            f"data set {args.data} has {size}x{size} images, config {args.config!r} expects "
            f"{cfg.image_size}x{cfg.image_size}"
        )
    t0 = time.perf_counter()
    epoch_ends: list[float] = []  # wall time (s since start) of each epoch this run finished

    def log(msg: str) -> None:
        if msg.startswith("epoch"):
            epoch_ends.append(round(time.perf_counter() - t0, 2))
            msg += f" ({epoch_ends[-1]:.1f} s)"
        print(msg, flush=True)

    model, history = mvae.fit(
        data["images"],
        data["q"],
        data["image_var"],
        cfg,
        tc,
        args.out,
        progress=not args.no_progress,
        log=log,
    )
    wall = time.perf_counter() - t0
    meta = mvae.read_meta(args.out)
    meta["train_wall_s"] = round(wall, 1)
    # the first epoch includes compilation; resumed runs count from their own start
    meta["epoch_end_s_this_run"] = epoch_ends
    meta["device"] = jax.devices()[0].device_kind
    meta["dataset"] = {"path": args.data, **data["meta"]}
    (Path(args.out) / mvae.META_FILE).write_text(json.dumps(meta, indent=1))
    last = history[-1]["eval"] if history else {}
    n_dec = mvae.param_count(model.params["dec_v"])
    print(
        f"trained {args.config} in {wall:.0f} s on {meta['device']}: "
        f"{mvae.param_count(model.params)} params ({n_dec} in g_v); "
        f"eval {json.dumps(last.get('both', {}))}"
    )
    print("model size", f"{(Path(args.out) / mvae.MODEL_FILE).stat().st_size / 2**20:.2f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
