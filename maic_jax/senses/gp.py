"""Gaussian-process end-effector sense g_ee(mu): joints -> flange position.

Model (paper section "MAIC-GP", "Learning"; appendix "GP training"). Squared-exponential
kernel with one length scale per joint (Theta = diag(l)^-2) plus white noise::

    k(a, b) = sigma_f^2 exp(-1/2 (a - b)^T Theta (a - b)) + sigma_n^2 delta_ab

Three outputs (x, y, z) share the kernel; each output is standardised (mean m_j, std s_j)
before fitting, as sklearn's ``normalize_y`` does. The posterior mean, the paper's g_ee, is::

    g_ee(mu) = m + k(mu, X) alpha,     alpha = K^-1 Y  (the std folded in: (M, 3))

with ``X`` the (M, 7) basis inputs. Its Jacobian, which the paper derives by hand as
``-Theta (mu - X)^T [k(mu, X)^T . alpha]``, comes from autodiff here (:func:`jacobian`;
the tests check it against that closed form and finite differences).

Fitting (:func:`fit`):

- hyperparameters (log length scales, log sigma_f^2, log sigma_n^2) by maximising the
  exact marginal likelihood with optax Adam on a seeded random subset of ``n_hyper``
  training points (default 300; a Cholesky of the full 7409-point set per step would take
  seconds; with the subset's hyperparameters the exact GP on all points is no more
  accurate than M = 125 basis points, docs/gp.md), with a floor :data:`NOISE_FLOOR` on
  sigma_n^2 (conditioning and float32 evaluation);
- weights: ``method="exact"``: alpha = (K_XX + sigma_n^2 I)^-1 Y by Cholesky on all the
  points given; ``method="dtc"``: the projected-process / DTC mean with M basis points
  Z (a seeded random subset) that still uses every training point::

      alpha_Z = (sigma_n^2 K_ZZ + K_ZX K_XZ)^-1 K_ZX Y
              = L^-T (sigma_n^2 I + V V^T)^-1 V Y,   K_ZZ = L L^T,  V = L^-1 K_ZX

  (the second form by Cholesky is the numerically stable one). A step of MAIC-GP costs
  O(M); M = 500 basis points (the default) are as accurate on the test split as the exact
  GP on all 7409 points, and evaluate in float32 within 1 mm (bench/gp.py, docs/gp.md).

Why not a GP library: ``tinygp`` and ``gpjax`` both fit this model, but at run time the
controller needs only ``m + k(mu, X) alpha`` inside a jitted 1 kHz step with the weights as
plain arrays in the params pytree (so export, vmap and sweeps see them); the exact
marginal likelihood is ten lines of ``jax.scipy.linalg``; and neither library is a
dependency of this project. So the GP is written here, on jax + optax only.

File format (:func:`save` / :func:`load`): one ``.npz`` read with ``allow_pickle=False``:
the arrays of :class:`GP` plus ``header``, a JSON string: ``format`` ("maic_jax.gp"),
``version`` (:data:`FORMAT_VERSION`), ``model_hash`` (:func:`maic_jax.panda.model_hash`),
``n_joints``, ``kernel`` ("se-ard"), ``n_basis``, ``method`` and training facts. A GP made
for another model file or joint count is refused.
"""

from __future__ import annotations

import io
import json
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.linalg import cho_solve, solve_triangular
from jaxtyping import Array, Float

from maic_jax import cache, panda
from maic_jax.files import write_bytes_atomic

FORMAT = "maic_jax.gp"
FORMAT_VERSION = 1
KERNEL = "se-ard"
#: Command that makes the recommended GP file (quoted in error messages).
MAKE_COMMAND = "python train/make_gp_data.py && python train/train_gp.py"
#: Where the trained GP lives in a checkout (``train/train_gp.py`` writes it).
REPO_GP = Path(__file__).resolve().parents[2] / "data" / "gp" / "gp.npz"


class GP(NamedTuple):
    """A trained GP (a pytree of arrays).

    X: (M, 7) basis inputs (rad). alpha: (M, 3) weights (m). lengthscale: (7,) rad.
    signal_var: () sigma_f^2 (standardised units; folded into alpha's scale). y_mean: (3,) m.
    noise_var: () sigma_n^2 (standardised units; informational at prediction time).
    """

    X: Float[Array, "M 7"]
    alpha: Float[Array, "M 3"]
    lengthscale: Float[Array, "7"]
    signal_var: Float[Array, ""]
    y_mean: Float[Array, "3"]
    noise_var: Float[Array, ""]


class Hyper(NamedTuple):
    """Unconstrained hyperparameters: log length scales (7,), log sigma_f^2, log sigma_n^2."""

    log_ls: Float[Array, "7"]
    log_sf2: Float[Array, ""]
    log_sn2: Float[Array, ""]


class GPFileError(ValueError):
    """A GP file is missing, unreadable, of another format or made for another model."""


#: Default noise-variance floor (standardised units). The data are noise-free, so the
#: likelihood drives sigma_n^2 to ~1e-7; the floor keeps K well conditioned and the weights
#: small enough for float32 evaluation (the GPU policy). Measured (M = 500, test split):
#: floor 1e-6: error mean/max 0.017/0.11 mm in float64 but float32 evaluation off by up
#: to 40 mm; 1e-4: 0.06/0.31 mm, float32 off by 2.3 mm; 1e-3: 0.18/0.94 mm, float32 off
#: by 0.8 mm. 1e-3 keeps both precisions well under the 3 mm target.
NOISE_FLOOR = 1e-3


# --------------------------------------------------------------------------- prediction


def kernel(a: Float[Array, "n 7"], b: Float[Array, "m 7"], ls, sf2) -> Float[Array, "n m"]:
    """SE-ARD kernel matrix sigma_f^2 exp(-1/2 |(a_i - b_j) / l|^2) (no noise term).

    Args:
        a: (n, 7) inputs, rad.
        b: (m, 7) inputs, rad.
        ls: (7,) length scales, rad.
        sf2: () signal variance sigma_f^2.

    Returns:
        (n, m) the kernel matrix.
    """
    a, b = a / ls, b / ls
    ab = jnp.dot(a, b.T, precision=jax.lax.Precision.HIGHEST)  # not TF32: d2 cancels
    d2 = jnp.sum(a**2, 1)[:, None] + jnp.sum(b**2, 1)[None, :] - 2.0 * ab
    return sf2 * jnp.exp(-0.5 * jnp.maximum(d2, 0.0))


def predict(gp: GP, mu: Float[Array, "7"]) -> Float[Array, "3"]:
    """g_ee(mu) = m + k(mu, X) alpha: the GP's posterior mean, the flange position in m.

    Args:
        gp: the GP.
        mu: (7,) joint angles, rad.

    Returns:
        (3,) the predicted flange position, m.
    """
    d = (mu[None, :] - gp.X) / gp.lengthscale  # (M, 7)
    k = gp.signal_var * jnp.exp(-0.5 * jnp.sum(d * d, axis=1))  # (M,)
    # full float32 products: in TF32 (NVIDIA's default for float32 matmuls) this sum of
    # cancelling terms is off by up to a metre (see maic_jax.precision)
    return gp.y_mean + jnp.dot(k, gp.alpha, precision=jax.lax.Precision.HIGHEST)


def jacobian(gp: GP, mu: Float[Array, "7"]) -> Float[Array, "3 7"]:
    """d g_ee / d mu by autodiff (the paper's closed form is checked in the tests).

    Args:
        gp: the GP.
        mu: (7,) joint angles, rad.

    Returns:
        (3, 7) d g_ee / d mu, m/rad.
    """
    return jax.jacfwd(predict, argnums=1)(gp, mu)


def predict_batch(gp: GP, q: Float[Array, "N 7"], chunk: int = 4096) -> np.ndarray:
    """(N, 3) predictions (numpy), evaluated in chunks.

    Args:
        gp: the GP.
        q: (N, 7) joint angles, rad.
        chunk: configurations per jitted call.

    Returns:
        (N, 3) predicted flange positions, m.
    """
    f = jax.jit(jax.vmap(predict, in_axes=(None, 0)))
    return np.concatenate([np.asarray(f(gp, q[i : i + chunk])) for i in range(0, len(q), chunk)])


def errors(gp: GP, q: np.ndarray, ee: np.ndarray) -> dict:
    """End-effector errors |g_ee(q) - ee| (m): mean, rms, p95, max and the per-point array.

    Args:
        gp: the GP.
        q: (N, 7) joint angles, rad.
        ee: (N, 3) true flange positions, m.

    Returns:
        ``mean_m``, ``rms_m``, ``p95_m``, ``max_m`` (floats, m) and ``per_point`` (N,).
    """
    e = np.linalg.norm(predict_batch(gp, jnp.asarray(q)) - ee, axis=1)
    return {
        "mean_m": float(e.mean()),
        "rms_m": float(np.sqrt((e**2).mean())),
        "p95_m": float(np.percentile(e, 95)),
        "max_m": float(e.max()),
        "per_point": e,
    }


# --------------------------------------------------------------------------- fitting


def neg_log_marginal_likelihood(
    h: Hyper, X: Array, Y: Array, noise_floor: float = NOISE_FLOOR
) -> Array:
    """-log p(Y | X, h), summed over the (standardised) outputs sharing the kernel::

    1/2 tr(Y^T K^-1 Y) + n_out sum log diag L + n n_out / 2 log 2 pi,  K = L L^T

    Args:
        h: the hyperparameters.
        X: (n, 7) inputs, rad.
        Y: (n, 3) standardised outputs.
        noise_floor: added to sigma_n^2 (standardised units).

    Returns:
        () the negative log marginal likelihood.
    """
    ls, sf2, sn2 = jnp.exp(h.log_ls), jnp.exp(h.log_sf2), jnp.exp(h.log_sn2) + noise_floor
    K = kernel(X, X, ls, sf2) + sn2 * jnp.eye(X.shape[0], dtype=X.dtype)
    L = jnp.linalg.cholesky(K)
    alpha = cho_solve((L, True), Y)
    n, d = Y.shape
    return (
        0.5 * jnp.sum(Y * alpha)
        + d * jnp.sum(jnp.log(jnp.diag(L)))
        + 0.5 * n * d * jnp.log(2 * jnp.pi)
    )


class FitConfig(NamedTuple):
    """n_hyper: subset size for the marginal likelihood; steps, lr: Adam; method: "exact"
    or "dtc"; n_basis: M for "dtc" (ignored for "exact"); seed: subsets' seed.
    init_ls, init_sn2: initial length scale (rad) and noise variance (standardised).
    noise_floor: added to sigma_n^2 (standardised; see :data:`NOISE_FLOOR`)."""

    n_hyper: int = 300
    steps: int = 200
    lr: float = 0.08
    method: str = "dtc"
    n_basis: int = 500
    seed: int = 0
    init_ls: float = 1.0
    init_sn2: float = 1e-4
    noise_floor: float = NOISE_FLOOR


def fit_hyper(
    X: np.ndarray, Y: np.ndarray, cfg: FitConfig, progress: bool = False
) -> tuple[Hyper, list[float]]:
    """Adam on the negative log marginal likelihood over a random subset (seeded).

    Args:
        X: (N, 7) inputs, rad.
        Y: (N, 3) standardised outputs.
        cfg: the fit's settings (subset size, steps, learning rate, seed, initial values).
        progress: show a tqdm bar.

    Returns:
        ``(hyper, losses)``: the fitted :class:`Hyper` and the loss of every step.
    """
    rng = np.random.default_rng(cfg.seed)
    n = min(cfg.n_hyper, len(X))
    idx = rng.choice(len(X), size=n, replace=False)
    Xs, Ys = jnp.asarray(X[idx]), jnp.asarray(Y[idx])
    h = Hyper(
        log_ls=jnp.full((X.shape[1],), np.log(cfg.init_ls)),
        log_sf2=jnp.asarray(0.0),
        log_sn2=jnp.asarray(np.log(cfg.init_sn2)),
    )
    opt = optax.adam(cfg.lr)
    state = opt.init(h)

    @jax.jit
    def update(h, state):
        loss, g = jax.value_and_grad(neg_log_marginal_likelihood)(h, Xs, Ys, cfg.noise_floor)
        upd, state = opt.update(g, state, h)
        return optax.apply_updates(h, upd), state, loss

    losses = []
    it = range(cfg.steps)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="GP hyperparameters", unit="step")
    for _ in it:
        h, state, loss = update(h, state)
        losses.append(float(loss))
    return h, losses


def fit(
    q: np.ndarray,
    ee: np.ndarray,
    cfg: FitConfig = FitConfig(),
    progress: bool = False,
    hyper: Hyper | None = None,
) -> tuple[GP, dict]:
    """Fit a GP to (q (N, 7), ee (N, 3)); returns the GP and a dict of fitting facts.

    ``hyper``: use these hyperparameters instead of fitting them (e.g. to compare sizes).

    Args:
        q: (N, 7) joint angles, rad.
        ee: (N, 3) flange positions, m.
        cfg: the fit's settings.
        progress: show a tqdm bar for the hyperparameters.
        hyper: hyperparameters to use instead of fitting them.

    Returns:
        ``(gp, info)``: the :class:`GP` and the fit's facts (method, sizes, likelihoods, times,
        hyperparameters, seed).

    Raises:
        ValueError: data of the wrong shapes or not finite, or an unknown method.
    """
    q, ee = np.asarray(q, float), np.asarray(ee, float)
    if q.ndim != 2 or q.shape[1] != panda.N_JOINTS or ee.shape != (len(q), 3):
        raise ValueError(f"GP fit needs q (N, 7) and ee (N, 3), got {q.shape}, {ee.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(ee))):
        raise ValueError("GP fit: the data contain NaN or Inf")
    if cfg.method not in ("exact", "dtc"):
        raise ValueError(f"GP fit: method must be 'exact' or 'dtc', got {cfg.method!r}")
    t0 = time.perf_counter()
    y_mean, y_std = ee.mean(0), ee.std(0)
    Y = (ee - y_mean) / y_std
    h, losses = fit_hyper(q, Y, cfg, progress) if hyper is None else (hyper, [])
    t1 = time.perf_counter()
    ls, sf2 = jnp.exp(h.log_ls), jnp.exp(h.log_sf2)
    sn2 = jnp.exp(h.log_sn2) + cfg.noise_floor
    X, Yj = jnp.asarray(q), jnp.asarray(Y)
    if cfg.method == "exact":
        basis = X
        alpha = _exact_weights(X, Yj, ls, sf2, sn2)
    else:
        m = min(cfg.n_basis, len(q))
        idx = np.sort(np.random.default_rng(cfg.seed + 1).choice(len(q), size=m, replace=False))
        basis = X[idx]
        alpha = _dtc_weights(basis, X, Yj, ls, sf2, sn2)
    alpha = np.asarray(alpha) * y_std[None, :]
    t2 = time.perf_counter()
    gp = GP(
        X=np.asarray(basis),
        alpha=alpha,
        lengthscale=np.asarray(ls),
        signal_var=np.asarray(sf2),
        y_mean=y_mean,
        noise_var=np.asarray(sn2),
    )
    info = {
        "method": cfg.method,
        "n_train": int(len(q)),
        "n_basis": int(len(basis)),
        "n_hyper": int(min(cfg.n_hyper, len(q))),
        "steps": cfg.steps,
        "nlml_first": losses[0] if losses else None,
        "nlml_last": losses[-1] if losses else None,
        "hyper_time_s": t1 - t0,
        "weights_time_s": t2 - t1,
        "lengthscale": np.asarray(ls).tolist(),
        "signal_var": float(sf2),
        "noise_var": float(sn2),
        "y_std": y_std.tolist(),
        "seed": cfg.seed,
    }
    return gp, info


@jax.jit
def _exact_weights(X, Y, ls, sf2, sn2):
    K = kernel(X, X, ls, sf2) + sn2 * jnp.eye(X.shape[0], dtype=X.dtype)
    return cho_solve((jnp.linalg.cholesky(K), True), Y)


@jax.jit
def _dtc_weights(Z, X, Y, ls, sf2, sn2):
    m = Z.shape[0]
    Kzz = kernel(Z, Z, ls, sf2) + 1e-10 * sf2 * jnp.eye(m, dtype=Z.dtype)
    L = jnp.linalg.cholesky(Kzz)
    V = solve_triangular(L, kernel(Z, X, ls, sf2), lower=True)  # (M, N)
    B = sn2 * jnp.eye(m, dtype=Z.dtype) + V @ V.T
    w = cho_solve((jnp.linalg.cholesky(B), True), V @ Y)
    return solve_triangular(L.T, w, lower=False)


# --------------------------------------------------------------------------- files


def save(gp: GP, path: str | Path, extra: dict | None = None) -> Path:
    """Write ``gp`` to ``path`` (.npz, no pickles) with its JSON header.

    Args:
        gp: the GP.
        path: the .npz file (parent folders are made; written atomically).
        extra: more header entries.

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "model_hash": panda.model_hash(),
        "n_joints": int(np.shape(gp.X)[1]),
        "kernel": KERNEL,
        "n_basis": int(np.shape(gp.X)[0]),
        **(extra or {}),
    }
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in gp._asdict().items()}
    buf = io.BytesIO()
    np.savez(buf, **arrays, header=np.asarray(json.dumps(header)))
    return write_bytes_atomic(path, buf.getvalue())


def read_header(path: str | Path) -> dict:
    """The JSON header of a GP file (raises :class:`GPFileError` like :func:`load`).

    Args:
        path: the GP file.

    Returns:
        The header dict (format, version, model hash, joints, kernel, basis size, extras).
    """
    return _read(Path(path))[1]


def _read(path: Path) -> tuple[dict, dict]:
    hint = f"make it with `{MAKE_COMMAND}` (or delete it to retrain the cached default)"
    if not path.is_file():
        raise GPFileError(f"GP file {path} not found; make it with `{MAKE_COMMAND}`")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            arrays = {k: np.asarray(z[k]) for k in GP._fields}
    except Exception as e:  # noqa: BLE001 - any failure to read means a corrupt file
        raise GPFileError(f"GP file {path} is unreadable or corrupt ({e}); {hint}") from e
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise GPFileError(f"GP file {path} is not a maic_jax GP file; {hint}")
    if header.get("version") != FORMAT_VERSION:
        raise GPFileError(
            f"GP file {path} has format version {header.get('version')}, this maic_jax "
            f"reads version {FORMAT_VERSION}; {hint}"
        )
    return arrays, header


def load(path: str | Path, n_joints: int = panda.N_JOINTS, model_hash: str | None = None) -> GP:
    """Read a GP file; refuse one of another format, model hash or joint count.

    ``model_hash``: the model it must have been trained for (default: the bundled Panda's).

    Args:
        path: the GP file.
        n_joints: the joints it must map.
        model_hash: the model it must have been trained for (default: the bundled Panda's).

    Returns:
        The :class:`GP`, its arrays in the default float dtype.

    Raises:
        GPFileError: a missing, unreadable or foreign file, another model or joint count, bad shapes
            or values.
    """
    path = Path(path)
    arrays, header = _read(path)
    hint = f"retrain it with `{MAKE_COMMAND}`"
    want = panda.model_hash() if model_hash is None else model_hash
    if header.get("model_hash") != want:
        raise GPFileError(
            f"GP file {path} was trained for robot model {str(header.get('model_hash'))[:12]}"
            f", not this one ({want[:12]}); {hint}"
        )
    if header.get("n_joints") != n_joints or arrays["X"].shape[1:] != (n_joints,):
        raise GPFileError(
            f"GP file {path} is for {header.get('n_joints')} joints, not {n_joints}; {hint}"
        )
    m = arrays["X"].shape[0]
    shapes = {
        "alpha": (m, 3),
        "lengthscale": (n_joints,),
        "signal_var": (),
        "y_mean": (3,),
        "noise_var": (),
    }
    for k, s in shapes.items():
        if arrays[k].shape != s:
            raise GPFileError(f"GP file {path}: {k} has shape {arrays[k].shape}, not {s}; {hint}")
    if not all(np.all(np.isfinite(v)) for v in arrays.values()):
        raise GPFileError(f"GP file {path} contains NaN or Inf; {hint}")
    if np.any(arrays["lengthscale"] <= 0) or arrays["signal_var"] <= 0:
        raise GPFileError(f"GP file {path}: length scales and signal variance must be > 0")
    dtype = jnp.result_type(float)
    return GP(**{k: jnp.asarray(v, dtype) for k, v in arrays.items()})


# --------------------------------------------------------------------------- default


class DefaultSpec(NamedTuple):
    """The small default GP trained when no file exists: the paper's 21^3 grid over
    :data:`maic_jax.ik.WORKSPACE`, 80/20 split, DTC with 500 basis points."""

    grid_n: int = 21
    fit: FitConfig = FitConfig()


DEFAULT_SPEC = DefaultSpec()


def cache_dir() -> Path:
    """The folder of the default GP's cached fit, :func:`maic_jax.cache.root`.

    Returns:
        ``$MAIC_JAX_CACHE``, else ``~/.cache/maic_jax`` (it may not exist).
    """
    return cache.root()


def default_cache_path(spec: DefaultSpec | None = None) -> Path:
    """The cache file of the default GP for ``spec`` (default :data:`DEFAULT_SPEC`).

    Args:
        spec: the default GP's settings.

    Returns:
        The path, keyed by the settings and the model hash.
    """
    spec = DEFAULT_SPEC if spec is None else spec
    f = spec.fit
    key = f"n{spec.grid_n}_{f.method}{f.n_basis}_f{f.noise_floor:g}_s{f.seed}"
    return cache_dir() / f"gp_default_v{FORMAT_VERSION}_{key}_{panda.model_hash()[:12]}.npz"


def train_default(spec: DefaultSpec | None = None, progress: bool = True) -> tuple[GP, dict]:
    """Make the data set and fit the default GP (what ``train/*.py`` do with defaults).

    Args:
        spec: the default GP's settings (default :data:`DEFAULT_SPEC`).
        progress: show progress bars.

    Returns:
        ``(gp, info)``: the GP and :func:`fit`'s facts with the data set and test errors.
    """
    from maic_jax import ik

    spec = DEFAULT_SPEC if spec is None else spec
    ds = ik.make_dataset(spec.grid_n)
    gp, info = fit(ds.q[ds.train], ds.ee[ds.train], spec.fit, progress=progress)
    test = errors(gp, ds.q[ds.test], ds.ee[ds.test])
    info = {
        **info,
        "data": {k: ds.meta[k] for k in ("grid_n", "box", "success_rate")},
        "test_mean_m": test["mean_m"],
        "test_max_m": test["max_m"],
    }
    return gp, info


def load_default(path: str | Path | None = None, progress: bool = True) -> GP:
    """The GP the controllers use by default.

    Order: ``path`` if given; else ``$MAIC_JAX_GP``; else the checkout's trained
    ``data/gp/gp.npz`` (``train/train_gp.py``); else the cached small default
    (:func:`default_cache_path`), trained here (about a minute on 2 CPU cores, with a
    progress bar) and cached when missing. An explicit path that is missing or bad raises
    :class:`GPFileError`; so does a bad file at the other places (no silent retraining).

    Args:
        path: a GP file to read (first in the order above).
        progress: say so and show a progress bar when training.

    Returns:
        The :class:`GP`.

    Raises:
        GPFileError: a missing or bad file at an explicit path, or a bad file at the other places.
    """
    if path is None:
        path = os.environ.get("MAIC_JAX_GP") or None
    if path is not None:
        return load(path)
    if REPO_GP.is_file():
        return load(REPO_GP)
    cached = default_cache_path()
    if cached.is_file():
        return load(cached)
    if progress:
        print(
            f"maic_jax: no trained GP found; training the default GP into {cached}",
            file=sys.stderr,
        )
    with jax.enable_x64(True):  # fit in float64 whatever the run's precision
        gp, info = train_default(progress=progress)
    save(gp, cached, {"trained_by": "maic_jax.senses.gp.load_default", **info})
    return load(cached)
