"""Paired (image, joints) data set for the MVAE (paper appendix "Multimodal VAE training").

As the paper: an impedance controller (``ic``, :mod:`maic_jax.controllers.impedance`) drives
the arm around the workspace of the GP data set, and (image, joints) pairs are recorded on
the way. Targets are random joint configurations near the paper's four goals whose flange
(DH forward kinematics) falls inside the workspace box ``WORKSPACE`` (the GP helper's box);
each simulated arm visits ``targets`` of them in turn, ``hold_s`` seconds each, starting from
home, and the true joint angles are sampled every ``sample_every`` ticks. The plant is the
bundled Panda in MJX (friction on, as in the experiments); all arms run in one
``jit(vmap(scan))``. Images come from the in-loop camera (:func:`maic_jax.senses.camera.
make_camera`, runs on CPU or GPU) or, with ``--renderer``, from MuJoCo's OpenGL renderer.

Stored compactly in one ``.npz``: ``images`` uint8 (N, H, W), ``q`` float32 (N, 7),
``image_var`` float32 (H, W) the per-pixel variance of the images in [0, 1] (the paper's
precision mask is formed from it), ``image_mean`` float32 (H, W), and ``meta`` (JSON).

    python train/make_image_data.py                      # CPU default: 2,000 samples
    python train/make_image_data.py --n 50000 --out data/images_50k.npz   # the full set
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import maic_jax  # noqa: E402,F401  (XLA CPU flag before jax initialises)
from maic_jax import kinematics, panda, precision  # noqa: E402
from maic_jax import plant as plant_lib  # noqa: E402
from maic_jax.controllers import impedance  # noqa: E402
from maic_jax.senses import camera as camera_lib  # noqa: E402
from maic_jax.types import Goal  # noqa: E402

#: Flange workspace box (m, base frame): x, y, z ranges of the GP data set.
WORKSPACE = ((0.3, 0.6), (-0.25, 0.45), (0.2, 0.7))
#: Joint targets are drawn uniformly within +-SPREAD rad of a random paper goal.
SPREAD = 0.5


def sample_targets(n: int, seed: int, spread: float = SPREAD) -> np.ndarray:
    """``n`` joint targets near the paper's goals with the flange inside ``WORKSPACE``."""
    rng = np.random.default_rng(seed)
    fk = jax.jit(jax.vmap(kinematics.flange_position))
    lo = np.array([w[0] for w in WORKSPACE])
    hi = np.array([w[1] for w in WORKSPACE])
    margin = 0.05
    out = []
    while sum(len(o) for o in out) < n:
        g = panda.GOALS[rng.integers(0, len(panda.GOALS), 4 * n)]
        q = g + rng.uniform(-spread, spread, g.shape)
        q = np.clip(q, panda.Q_MIN + margin, panda.Q_MAX - margin)
        x = np.asarray(fk(jnp.asarray(q)))
        ok = np.all((x >= lo) & (x <= hi), axis=1)
        out.append(q[ok])
    return np.concatenate(out)[:n]


def drive(
    targets: np.ndarray, hold_s: float, sample_every: int, seed: int
) -> tuple[np.ndarray, float]:
    """Run the impedance controller through ``targets`` (A, K, 7); returns the sampled joint
    angles (A * K * hold_ticks / sample_every, 7) and the wall time of the rollout."""
    plant = plant_lib.make_plant()
    dtype = plant.model.opt.timestep.dtype
    n_arms, n_targets, _ = targets.shape
    hold = int(round(hold_s / plant.dt))
    if hold % sample_every:
        raise ValueError(f"hold ({hold} ticks) must be a multiple of sample_every {sample_every}")
    params = impedance.default_params()
    dist = plant_lib.no_disturbance(1, dtype)._replace(friction=jnp.asarray(1.0, dtype))

    def one_arm(tg, key):
        ps = plant_lib.init(plant, plant.model, jnp.asarray(panda.HOME, dtype), key)
        cs = impedance.init(params, plant_lib.observe(dist, ps))

        def tick(c, goal_q):
            ps, cs = c
            obs = plant_lib.observe(dist, ps)
            cs, tau = impedance.step(params, cs, obs, Goal(q=goal_q))
            return (plant_lib.step(plant, plant.model, dist, ps, tau), cs), None

        def sample(c, goal_q):
            c, _ = jax.lax.scan(lambda c, _: tick(c, goal_q), c, None, length=sample_every)
            return c, plant_lib.true_state(c[0])[0]

        def target(c, goal_q):
            n_s = hold // sample_every
            return jax.lax.scan(lambda c, _: sample(c, goal_q), c, None, length=n_s)

        _, qs = jax.lax.scan(target, (ps, cs), tg)  # (K, S, 7)
        return qs.reshape(-1, panda.N_JOINTS)

    run = jax.jit(jax.vmap(one_arm))
    keys = jax.random.split(jax.random.PRNGKey(seed), n_arms)
    t0 = time.perf_counter()
    qs = np.asarray(run(jnp.asarray(targets, dtype), keys))
    return qs.reshape(-1, panda.N_JOINTS), time.perf_counter() - t0


def make(
    n: int = 2000,
    seed: int = 0,
    size: int = camera_lib.IMAGE_SIZE,
    hold_s: float = 1.0,
    sample_every: int = 40,
    n_arms: int | None = None,
    renderer: bool = False,
    chunk: int | None = None,
) -> dict:
    """Build the data set (see module docstring); returns the arrays and ``meta``."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    per_target = int(round(hold_s * 1000)) // sample_every
    n_visits = -(-n // per_target)
    n_arms = n_arms or max(1, min(256, n_visits // 5))
    k = -(-n_visits // n_arms)
    targets = sample_targets(n_arms * k, seed).reshape(n_arms, k, panda.N_JOINTS)
    qs, t_drive = drive(targets, hold_s, sample_every, seed)
    qs = qs[np.random.default_rng(seed + 1).permutation(len(qs))[:n]].astype(np.float32)
    t0 = time.perf_counter()
    if renderer:
        images = camera_lib.to_uint8(camera_lib.render(qs, size=size))
    else:
        chunk = chunk or (1024 if jax.default_backend() != "cpu" else 32)
        cam = camera_lib.batch(camera_lib.make_camera(size=size))
        images = np.concatenate(
            [camera_lib.to_uint8(cam(jnp.asarray(qs[i : i + chunk]))) for i in range(0, n, chunk)]
        )
    t_img = time.perf_counter() - t0
    s1 = np.zeros(images.shape[1:])
    s2 = np.zeros(images.shape[1:])
    for i in range(0, n, 4096):  # per-pixel moments in chunks (50k float64 images: 6.5 GB)
        x = images[i : i + 4096].astype(np.float64) / 255.0
        s1 += x.sum(0)
        s2 += (x**2).sum(0)
    mean = s1 / n
    var = np.maximum(s2 / n - mean**2, 0.0)
    meta = {
        "n": int(n),
        "seed": seed,
        "image_size": size,
        "camera": panda.CAMERA_NAME,
        "image_path": "mujoco-renderer" if renderer else "in-loop-raycast",
        "controller": "ic",
        "hold_s": hold_s,
        "sample_every_ticks": sample_every,
        "n_arms": n_arms,
        "targets_per_arm": k,
        "workspace": WORKSPACE,
        "spread_rad": SPREAD,
        "mjcf_sha256": panda.model_hash(),
        "drive_s": round(t_drive, 2),
        "images_s": round(t_img, 2),
        "device": jax.devices()[0].device_kind,
    }
    return {
        "images": images,
        "q": qs,
        "image_var": var.astype(np.float32),
        "image_mean": mean.astype(np.float32),
        "meta": meta,
    }


def save(path: str | Path, data: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: v for k, v in data.items() if k != "meta"}
    np.savez_compressed(path, meta=json.dumps(data["meta"]), **arrays)


def load(path: str | Path) -> dict:
    """Read a data set written by :func:`save` (checks the arrays fit together)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no data set at {path}; make one with train/make_image_data.py")
    with np.load(path) as f:
        data = {k: f[k] for k in ("images", "q", "image_var", "image_mean")}
        data["meta"] = json.loads(str(f["meta"]))
    n, h, w = data["images"].shape
    if data["images"].dtype != np.uint8 or data["q"].shape != (n, panda.N_JOINTS):
        raise ValueError(f"{path}: malformed data set")
    if data["image_var"].shape != (h, w):
        raise ValueError(f"{path}: image variance shape {data['image_var'].shape} != {(h, w)}")
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="samples (full set: 50000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=camera_lib.IMAGE_SIZE)
    ap.add_argument("--hold-s", type=float, default=1.0, help="seconds per target")
    ap.add_argument("--sample-every", type=int, default=40, help="ticks between samples")
    ap.add_argument("--renderer", action="store_true", help="MuJoCo OpenGL renderer images")
    ap.add_argument("--out", default="data/images_2k.npz")
    args = ap.parse_args(argv)
    precision.configure()
    data = make(
        args.n, args.seed, args.image_size, args.hold_s, args.sample_every, renderer=args.renderer
    )
    save(args.out, data)
    m = data["meta"]
    print(
        f"wrote {args.out}: {m['n']} samples {m['image_size']}x{m['image_size']} "
        f"({os.path.getsize(args.out) / 2**20:.1f} MiB), drive {m['drive_s']} s, "
        f"images {m['images_s']} s on {m['device']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
