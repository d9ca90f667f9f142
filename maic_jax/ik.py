"""Batched position inverse kinematics of the Panda flange in JAX, and the GP data set.

The solver is damped least squares (DLS) with a null-space posture term, run in parallel
for every (target, start) pair with ``vmap`` and a fixed number of iterations (``lax.scan``)::

    e      = p* - p(q)                                  (3,)   position error, m
    J      = d p / d q                                  (3, 7) (:func:`fk_and_jacobian`)
    dq_t   = J^T (J J^T + lambda^2 I)^-1 e                      DLS task step
    dq_n   = (I - J^+ J) k_n W (q_post - q),  J^+ = J^T (J J^T + lambda_n^2 I)^-1
    q     <- clip(q + s (dq_t + dq_n), q_min + m, q_max - m)    s: step-norm limit

The posture term pulls the 4-dimensional redundancy (7 joints, 3 position constraints)
toward a posture ``q_post`` (default :func:`goal_posture`, a smooth blend of the paper's
goal postures), so neighbouring targets get neighbouring solutions. Joint limits are
respected by the clip (with a margin ``m``). Several starts per target: the posture itself
first, then (for the targets it fails on) seeded random ones; the first start that reaches
the tolerance wins (the posture start wherever it converges: continuity), otherwise the one
with the smallest residual, and the point is flagged as failed.

Written here rather than taken from a library: the only JAX robotics IK packages on PyPI
do not use our DH model, and the solver is ~30 lines. The final residuals are computed with
:func:`maic_jax.kinematics.flange_position`.

The GP data set (:func:`make_dataset`): a ``n x n x n`` Cartesian grid over
:data:`WORKSPACE` (the paper's appendix "GP training": 21 per axis, 9261 points), IK per
point, failures flagged and dropped from an 80/20 train/test split drawn with a fixed seed.
The labels are ``FK(q)`` of the solutions (exact flange positions of the joints stored), so
the data are consistent even where the IK residual is not zero.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from maic_jax import kinematics, panda

#: Workspace box (m, base frame; x forward, z up): the flange positions of the paper's four
#: goals (x ~0.30, y -0.10..0.30, z 0.30..0.57) lie inside with >= 0.10 m margin on every
#: side, and every point of the 21^3 grid is reached (IK success 100%, docs/gp.md). Closer
#: to the base (x 0.15, z 0.20-0.25) the elbow (joint 4) limit makes points unreachable.
WORKSPACE = ((0.20, 0.45), (-0.20, 0.40), (0.20, 0.70))
#: Data format version of the data set files.
DATA_VERSION = 1


class IKConfig(NamedTuple):
    """Static IK settings.

    n_iter: iterations per start with the posture term, n_polish: then without it.
    damping, polish_damping: lambda of the task step (m) in each phase. null_gain: k_n.
    null_damping: lambda_n of the null-space pseudo-inverse. max_step: max norm of a step
    (rad). limit_margin: m (rad) kept from each joint limit. tol: success tolerance on the
    position residual (m). n_random: seeded random starts added to the posture start.
    """

    n_iter: int = 200
    n_polish: int = 30
    damping: float = 0.02
    polish_damping: float = 1e-3
    null_gain: float = 0.2
    null_damping: float = 1e-3
    max_step: float = 0.2
    limit_margin: float = 0.02
    tol: float = 1e-5
    n_random: int = 2
    seed: int = 0


class IKResult(NamedTuple):
    """q: (N, 7) solutions; residual: (N,) |p* - p(q)| m; ok: (N,) residual <= tol;
    start: (N,) index of the winning start."""

    q: Float[Array, "N 7"]
    residual: Float[Array, " N"]
    ok: Bool[Array, " N"]
    start: Int[Array, " N"]


def goal_posture(targets: Float[np.ndarray, "N 3"], power: float = 2.0) -> np.ndarray:
    """(N, 7) posture preference: inverse-distance (Shepard) blend of the paper's four goal
    postures, weighted by the distance of each target to each goal's flange position.

    It equals goal k's posture at goal k's flange position and varies smoothly in between,
    so the data manifold passes through the postures the controllers work at (a single
    posture such as HOME leaves goals 1-3 up to 0.8 rad off the manifold, where a GP has
    no data).
    """
    goals = panda.GOALS
    p_goal = np.stack([panda.dh_flange_pose(g)[:3, 3] for g in goals])
    d2 = np.sum((np.asarray(targets)[:, None, :] - p_goal[None]) ** 2, axis=-1)  # (N, G)
    hit = d2 < 1e-20
    w = np.where(hit, 1.0, 1.0 / np.maximum(d2, 1e-20) ** (power / 2))
    w = np.where(hit.any(axis=1, keepdims=True), hit.astype(float), w)
    w = w / w.sum(axis=1, keepdims=True)
    return w @ goals


def random_starts(cfg: IKConfig) -> np.ndarray:
    """(n_random, 7) seeded uniform starts inside the limits (minus the margin)."""
    rng = np.random.default_rng(cfg.seed)
    lo, hi = panda.Q_MIN + cfg.limit_margin, panda.Q_MAX - cfg.limit_margin
    return rng.uniform(lo, hi, size=(cfg.n_random, panda.N_JOINTS))


def _rot_link(alpha, theta):
    """Rotation RotX(alpha) RotZ(theta) of a modified-DH link (3, 3)."""
    ca, sa, ct, st = jnp.cos(alpha), jnp.sin(alpha), jnp.cos(theta), jnp.sin(theta)
    z = jnp.zeros_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st, z]),
            jnp.stack([st * ca, ct * ca, -sa + z]),
            jnp.stack([st * sa, ct * sa, ca + z]),
        ]
    )


def _matmul3(A, B):
    """3x3 product written elementwise (XLA CPU runs batched tiny dot_generals slowly)."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def fk_and_jacobian(q: Float[Array, "7"]) -> tuple[Float[Array, "3"], Float[Array, "3 7"]]:
    """Flange position and its geometric Jacobian, from the same DH table as
    :mod:`maic_jax.kinematics` (tests check both equal ``flange_position`` and
    ``flange_jacobian``), in one forward pass: for revolute joints
    ``J[:, i] = z_i x (p_F - o_i)`` with z_i, o_i the axis and origin of joint i's frame.
    ``jax.jacfwd`` of the 4x4 chain is ~50 us per point under ``vmap`` on this CPU; this
    is what makes the 9261-point IK take seconds instead of many minutes."""
    dh = jnp.asarray(panda.DH_TABLE, q.dtype)
    R = jnp.eye(3, dtype=q.dtype)
    p = jnp.zeros(3, q.dtype)
    axes, origins = [], []
    for i in range(panda.N_JOINTS):
        a, d, alpha = dh[i, 0], dh[i, 1], dh[i, 2]
        p = p + R @ jnp.stack([a, -d * jnp.sin(alpha), d * jnp.cos(alpha)])
        R = _matmul3(R, _rot_link(alpha, q[i]))
        axes.append(R[:, 2])
        origins.append(p)
    p_f = p + R[:, 2] * panda.FLANGE_DH[1]
    z = jnp.stack(axes)  # (7, 3)
    o = jnp.stack(origins)
    J = jnp.cross(z, p_f[None, :] - o).T
    return p_f, J


def _inv3(A: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Inverse of a 3x3 matrix by its adjugate (elementwise: far faster than batched LAPACK
    calls under ``vmap`` on CPU). Only used on J J^T + lambda^2 I, which is SPD."""
    c = jnp.cross
    r0, r1, r2 = A[0], A[1], A[2]
    adj_t = jnp.stack([c(r1, r2), c(r2, r0), c(r0, r1)])  # rows: cofactor rows
    det = jnp.dot(r0, adj_t[0])
    return adj_t.T / det


def _solve_one(target, q0, q_post, w, cfg: IKConfig):
    """DLS + null-space posture iterations from one start (see the module docstring),
    then ``n_polish`` plain DLS iterations that remove what the posture term leaves."""
    lo = jnp.asarray(panda.Q_MIN + cfg.limit_margin, q0.dtype)
    hi = jnp.asarray(panda.Q_MAX - cfg.limit_margin, q0.dtype)
    eye3 = jnp.eye(3, dtype=q0.dtype)
    eye7 = jnp.eye(panda.N_JOINTS, dtype=q0.dtype)

    def body(null_gain, damping):
        def f(q, _):
            p, J = fk_and_jacobian(q)
            e = target - p
            JJt = _matmul3(J, J.T)
            dq_t = J.T @ (_inv3(JJt + damping**2 * eye3) @ e)
            J_pinv = J.T @ _inv3(JJt + cfg.null_damping**2 * eye3)
            dq_n = (eye7 - J_pinv @ J) @ (null_gain * w * (q_post - q))
            dq = dq_t + dq_n
            n = jnp.linalg.norm(dq)
            dq = dq * jnp.minimum(1.0, cfg.max_step / jnp.maximum(n, 1e-12))
            return jnp.clip(q + dq, lo, hi), None

        return f

    q, _ = jax.lax.scan(body(cfg.null_gain, cfg.damping), q0, None, length=cfg.n_iter)
    q, _ = jax.lax.scan(body(0.0, cfg.polish_damping), q, None, length=cfg.n_polish)
    return q


def solve(
    targets: Float[Array, "N 3"],
    cfg: IKConfig = IKConfig(),
    q_post: Float[Array, "N 7"] | None = None,
    starts: Float[Array, "S 7"] | None = None,
    posture_weight: Float[Array, "7"] | None = None,
    chunk: int = 4096,
) -> IKResult:
    """Position IK for every target (batched; ``chunk`` targets per jitted call).

    q_post: (N, 7) or (7,) posture preference (default :func:`goal_posture`). Starts: the
    target's posture first, then ``starts`` (default: ``n_random`` seeded uniform ones).
    Raises ValueError on targets that are not (N, 3) finite, or postures/starts outside
    the limits.
    """
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 2 or targets.shape[1] != 3 or not np.all(np.isfinite(targets)):
        raise ValueError(f"IK targets must be a finite (N, 3) array, got shape {targets.shape}")
    n = len(targets)
    q_post = goal_posture(targets) if q_post is None else np.asarray(q_post, float)
    q_post = np.broadcast_to(q_post, (n, panda.N_JOINTS))
    panda.check_joint_goal(q_post, "IK posture")
    starts = random_starts(cfg) if starts is None else np.asarray(starts, float)
    starts = starts.reshape(-1, panda.N_JOINTS)
    if len(starts):
        panda.check_joint_goal(starts, "IK starts")
    w = np.ones(panda.N_JOINTS) if posture_weight is None else np.asarray(posture_weight, float)
    # pass 1: the posture start only; pass 2: the failures again with all starts
    q, r, s = _run(targets, q_post, np.zeros((0, panda.N_JOINTS)), w, cfg, chunk)
    bad = np.flatnonzero(r > cfg.tol)
    if len(bad) and len(starts):
        q2, r2, s2 = _run(targets[bad], q_post[bad], starts, w, cfg, chunk)
        q[bad], r[bad], s[bad] = q2, r2, s2
    return IKResult(q=q, residual=r, ok=r <= cfg.tol, start=s)


def _pad(x: np.ndarray, size: int) -> np.ndarray:
    """Pad rows to ``size`` by repeating the first row."""
    return np.concatenate([x, np.repeat(x[:1], size - len(x), axis=0)])


def _run(targets, q_post, starts, w, cfg: IKConfig, chunk: int):
    dtype = jnp.result_type(float)
    fn = _solver(cfg)
    out_q, out_r, out_s = [], [], []
    for i in range(0, len(targets), chunk):
        t, qp = targets[i : i + chunk], q_post[i : i + chunk]
        # pad to a power of two (>= 32) so that few shapes are ever compiled
        size = min(chunk, max(32, 1 << (len(t) - 1).bit_length()))
        q, r, s = fn(
            jnp.asarray(_pad(t, size), dtype),
            jnp.asarray(starts, dtype),
            jnp.asarray(_pad(qp, size), dtype),
            jnp.asarray(w, dtype),
        )
        out_q.append(np.asarray(q)[: len(t)])
        out_r.append(np.asarray(r)[: len(t)])
        out_s.append(np.asarray(s)[: len(t)])
    return tuple(np.concatenate(x) for x in (out_q, out_r, out_s))


@functools.lru_cache(maxsize=8)
def _solver(cfg: IKConfig):
    """The jitted batched solver for one (hashable, static) config, built once."""

    @jax.jit
    def fn(targets, starts, q_post, w):
        def per_target(t, qp):
            s = jnp.concatenate([qp[None], starts], axis=0)
            return jax.vmap(_solve_one, in_axes=(None, 0, None, None, None))(t, s, qp, w, cfg)

        qs = jax.vmap(per_target)(targets, q_post)  # (N, S, 7)
        p = jax.vmap(jax.vmap(kinematics.flange_position))(qs)
        res = jnp.linalg.norm(p - targets[:, None, :], axis=-1)  # (N, S)
        # the first converged start in order (the posture start first: continuity across
        # neighbouring targets), else the one with the smallest residual
        order = jnp.arange(qs.shape[1], dtype=res.dtype)
        score = jnp.where(res <= cfg.tol, order, qs.shape[1] + res)
        best = jnp.argmin(score, axis=1)
        q_best = jnp.take_along_axis(qs, best[:, None, None], axis=1)[:, 0]
        return q_best, jnp.take_along_axis(res, best[:, None], axis=1)[:, 0], best

    return fn


# --------------------------------------------------------------------------- data set


def grid(n: int = 21, box=WORKSPACE) -> Float[np.ndarray, "n3 3"]:
    """(n^3, 3) Cartesian grid over ``box`` ((xmin, xmax), (ymin, ymax), (zmin, zmax))."""
    if n < 2:
        raise ValueError(f"grid needs n >= 2 points per axis, got {n}")
    axes = [np.linspace(lo, hi, n) for lo, hi in box]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


class Dataset(NamedTuple):
    """The GP data set. target: (N, 3) grid points; q: (N, 7) IK joints; ee: (N, 3) FK(q);
    residual, ok: IK outcome per point; train, test: indices into the ok points' rows."""

    target: np.ndarray
    q: np.ndarray
    ee: np.ndarray
    residual: np.ndarray
    ok: np.ndarray
    train: np.ndarray
    test: np.ndarray
    meta: dict


def make_dataset(
    n: int = 21,
    box=WORKSPACE,
    cfg: IKConfig = IKConfig(),
    train_frac: float = 0.8,
    seed: int = 0,
) -> Dataset:
    """Grid, IK, failures flagged, seeded ``train_frac`` / rest split of the successes."""
    if not 0.0 < train_frac < 1.0:
        raise ValueError(f"train_frac must lie in (0, 1), got {train_frac}")
    target = grid(n, box)
    q_post = goal_posture(target)
    res = solve(target, cfg, q_post=q_post)
    q = np.asarray(res.q)
    ee = np.asarray(jax.vmap(kinematics.flange_position)(jnp.asarray(q)))
    ok = np.asarray(res.ok)
    good = np.flatnonzero(ok)
    perm = np.random.default_rng(seed).permutation(good)
    n_train = int(round(train_frac * len(good)))
    train, test = np.sort(perm[:n_train]), np.sort(perm[n_train:])
    r = np.asarray(res.residual)
    meta = {
        "format": "maic_jax.gp_data",
        "version": DATA_VERSION,
        "model_hash": panda.model_hash(),
        "n_joints": panda.N_JOINTS,
        "grid_n": n,
        "box": [list(map(float, b)) for b in box],
        "ik": cfg._asdict(),
        "posture": "goal_posture: inverse-distance blend of the paper's 4 goal postures",
        "n_points": int(len(target)),
        "n_ok": int(ok.sum()),
        "success_rate": float(ok.mean()),
        "residual_mean_m": float(r.mean()),
        "residual_max_m": float(r.max()),
        "residual_max_ok_m": float(r[ok].max()) if ok.any() else None,
        "train_frac": train_frac,
        "split_seed": seed,
        "n_train": int(len(train)),
        "n_test": int(len(test)),
        "labels": "ee = FK(q) of the IK solution",
    }
    return Dataset(target, q, ee, r, ok, train, test, meta)


def save_dataset(ds: Dataset, out_dir: str | Path) -> Path:
    """Write ``gp_data.npz`` (allow_pickle-free arrays) and ``gp_data.json`` (metadata)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "gp_data.npz"
    arrays = {k: np.asarray(getattr(ds, k)) for k in Dataset._fields if k != "meta"}
    np.savez(path, **arrays, meta=np.asarray(json.dumps(ds.meta)))
    (out / "gp_data.json").write_text(json.dumps(ds.meta, indent=2) + "\n")
    return path


def load_dataset(path: str | Path) -> Dataset:
    """Read a data set written by :func:`save_dataset` (checks format and model hash)."""
    path = Path(path)
    hint = f"make it with `python train/make_gp_data.py --out {path.parent}`"
    if not path.is_file():
        raise ValueError(f"GP data set {path} not found; {hint}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in Dataset._fields if k != "meta"}
            meta = json.loads(str(z["meta"]))
    except Exception as e:  # noqa: BLE001 - any read failure is a corrupt file
        raise ValueError(f"GP data set {path} is unreadable ({e}); {hint}") from e
    if meta.get("format") != "maic_jax.gp_data" or meta.get("version") != DATA_VERSION:
        raise ValueError(f"GP data set {path} has an unknown format/version; {hint}")
    if meta.get("model_hash") != panda.model_hash():
        raise ValueError(f"GP data set {path} was made for another robot model; {hint}")
    return Dataset(**arrays, meta=meta)
