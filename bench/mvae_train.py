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
    later = times[1:] if len(times) > 1 else times
    n_train = int(meta["n_train"])
    s_epoch = sum(later) / len(later)
    out.update(
        config=name,
        n_samples=n,
        n_train=n_train,
        batch=tc.batch,
        epochs=epochs,
        n_params=int(meta["n_params"]),
        train_wall_s=wall,
        epoch_s=times,
        s_per_epoch=s_epoch,
        s_per_epoch_includes_compile=len(times) == 1,
        samples_per_s=n_train / s_epoch,
        steps_per_epoch=int(meta["steps_per_epoch"]),
    )
    return out
