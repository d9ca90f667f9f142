"""MVAE training speed: seconds per epoch and samples per second.

The configuration of the platform (``cpu`` on CPU, ``full`` on a GPU, as in
``train/train_mvae.py``), trained from scratch for ``epochs`` epochs on the image data set
``data/images_2k.npz`` (made here with ``train/make_image_data.py``'s defaults and timed
when absent), in a fresh checkpoint directory (checkpoint writes and the per-epoch
evaluation included, as in a real run). The first epoch includes compilation;
``s_per_epoch`` is the mean of the later ones (with one epoch only: the first, compile
included, flagged).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import maic_jax  # noqa: F401  (XLA flags before jax starts)
from maic_jax import precision

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data" / "images_2k.npz"


def run(quick: bool = False) -> dict:
    precision.configure()
    import jax

    sys.path.insert(0, str(ROOT / "train"))
    import make_image_data
    import train_mvae

    from maic_jax.senses import mvae

    out: dict = {}
    if DATA.is_file():
        data = make_image_data.load(DATA)
        out["data"] = {"file": str(DATA.relative_to(ROOT)), "made_here": False}
    else:
        t0 = time.perf_counter()
        data = make_image_data.make(256 if quick else 2000)
        out["data"] = {"made_here": True, "make_s": time.perf_counter() - t0}
    n = int(data["images"].shape[0])
    gpu = jax.default_backend() != "cpu"
    name = "full" if gpu and not quick else "cpu"
    cfg, tc = train_mvae.CONFIGS[name]
    if data["images"].shape[1] != cfg.image_size:
        raise ValueError(
            f"{out['data']} has {data['images'].shape[1]}-pixel images, config {name!r} "
            f"expects {cfg.image_size}"
        )
    epochs = 1 if quick else 2
    tc = tc._replace(epochs=epochs)
    times: list[float] = []
    t_last = [time.perf_counter()]

    def log(msg: str) -> None:  # fit logs one line per finished epoch
        if msg.startswith("epoch"):
            now = time.perf_counter()
            times.append(now - t_last[0])
            t_last[0] = now

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        images, q, var = data["images"], data["q"], data["image_var"]
        mvae.fit(images, q, var, cfg, tc, tmp, progress=False, log=log)
        wall = time.perf_counter() - t0
        meta = mvae.read_meta(tmp)
    out.update(
        config=name,
        n_samples=n,
        batch=tc.batch,
        epochs=epochs,
        train_wall_s=wall,
        **_epoch_figures(times, meta),
    )
    return out


def _epoch_figures(times: list[float], meta: dict) -> dict:
    """Per-epoch figures from the epochs' wall times (the first includes compilation) and the
    run's ``meta.json``."""
    later = times[1:] if len(times) > 1 else times
    s_epoch = sum(later) / len(later)
    n_train = int(meta["n_train"])
    return {
        "n_train": n_train,
        "n_params": int(meta["n_params"]),
        "epoch_s": times,
        "s_per_epoch": s_epoch,
        "s_per_epoch_includes_compile": len(times) == 1,
        "samples_per_s": n_train / s_epoch,
        "steps_per_epoch": int(meta["steps_per_epoch"]),
    }


def _config_name(arch: dict) -> str | None:
    """The name in ``train/train_mvae.py``'s CONFIGS of the architecture ``arch`` (as
    ``meta.json`` stores it), or None for another one."""
    sys.path.insert(0, str(ROOT / "train"))
    import train_mvae

    for name, (cfg, _) in train_mvae.CONFIGS.items():
        if {k: list(v) if isinstance(v, tuple) else v for k, v in cfg._asdict().items()} == arch:
            return name
    return None


def from_meta(meta: dict, command: str) -> dict:
    """The same figures from a finished training run's ``meta.json`` (``train/train_mvae.py``
    records each epoch's end, seconds since the run started, in ``epoch_end_s_this_run``):
    how a GPU run of the full configuration on the device machine is reported, where the
    training itself is the measurement."""
    ends = [float(t) for t in meta["epoch_end_s_this_run"]]
    times = [ends[0]] + [b - a for a, b in zip(ends, ends[1:], strict=False)]
    device = str(meta.get("device", ""))
    return {
        "platform": "cpu" if device.lower() == "cpu" else "gpu",
        "device_kind": device,
        "data": {"n": meta["dataset"]["n"], "image_path": meta["dataset"]["image_path"]},
        "config": _config_name(meta["config"]),
        "n_samples": int(meta["dataset"]["n"]),
        "batch": int(meta["train"]["batch"]),
        "epochs": len(times),
        "train_wall_s": float(meta["train_wall_s"]),
        **_epoch_figures(times, meta),
        "eval_last": meta["history"][-1]["eval"]["both"],
        "command": command,
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.mvae_train --from-meta META --out FILE``: write :func:`from_meta`."""
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m bench.mvae_train", description=main.__doc__)
    ap.add_argument("--from-meta", required=True, help="meta.json of a finished training run")
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--command", default="train/train_mvae.py --config full (meta.json)")
    ap.add_argument("--jax-version", default=None, help="jax version of the training run")
    ap.add_argument("--date", default=None, help="date of the training run")
    args = ap.parse_args(argv)
    res = from_meta(json.loads(Path(args.from_meta).read_text()), args.command)
    for key, v in (("jax_version", args.jax_version), ("date", args.date)):
        if v:
            res[key] = v
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}: {res['s_per_epoch']:.2f} s/epoch on {res['device_kind']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
