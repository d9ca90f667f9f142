"""Statistics over the arms of one table cell: bootstrap intervals, rankings, rank agreement.

Numpy (and :func:`scipy.stats.kendalltau`) only; every random draw comes from a seeded
``numpy.random.Generator``, so the same inputs give the same intervals.

A *cell* is one controller in one experiment: ``n`` arms (seeds), each with the per-arm
metrics of :func:`maic_jax.metrics.arm_metrics` (keys ``f"{error}_{stat}_{phase}"``, see
:data:`METRIC_NAMES`) and a ``failed`` flag. Failed arms, and arms whose metric is NaN (a
controller that does not provide that error), are excluded from every statistic and counted.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import numpy as np
import scipy.stats

#: error signals, the two statistics reported for each, and the phases
#: (as :data:`maic_jax.metrics.STATS` and :data:`maic_jax.rollout.PHASES`)
ERROR_STATS: dict[str, tuple[str, str]] = {
    "goal": ("rmse", "std"),
    "perception": ("rmse", "std"),
    "ee": ("mean", "max"),
    "image": ("mean", "max"),
}
PHASES: tuple[str, ...] = ("full", "transient", "steady")

#: the per-arm metric names, ``f"{error}_{stat}_{phase}"`` (e.g. ``goal_rmse_steady``)
METRIC_NAMES: tuple[str, ...] = tuple(
    f"{err}_{stat}_{phase}"
    for err, stats in ERROR_STATS.items()
    for stat in stats
    for phase in PHASES
)


class CellStats(NamedTuple):
    """One metric of one cell: estimate, confidence interval and arm counts.

    Attributes:
        mean: the mean over the arms used (NaN when none).
        lo: lower end of the confidence interval (NaN when no arm was used).
        hi: upper end of the confidence interval.
        n: arms used (not failed, finite value).
        n_failed: arms that failed (excluded).
    """

    mean: float
    lo: float
    hi: float
    n: int
    n_failed: int


def _apply(stat: Callable, samples: np.ndarray) -> np.ndarray:
    """``stat`` of each row of ``samples`` (B, n) -> (B,), vectorised when it takes ``axis``."""
    try:
        out = np.asarray(stat(samples, axis=-1), dtype=np.float64)
        if out.shape == samples.shape[:-1]:
            return out
    except TypeError:
        pass
    return np.array([stat(row) for row in samples], dtype=np.float64)


def bootstrap_ci(
    x: np.ndarray,
    *,
    stat: Callable = np.mean,
    level: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Percentile-bootstrap confidence interval of a statistic of the finite values of ``x``.

    With the finite values ``x_1..x_n`` (NaN and inf dropped: failed arms come in as NaN),
    draw ``B = n_boot`` resamples ``x*_b = (x_{I_b1}, ..., x_{I_bn})``, ``I_bi ~ U{1..n}``
    i.i.d., and take the empirical quantiles of the resampled statistic::

        theta_hat = stat(x)
        theta*_b  = stat(x*_b),                  b = 1..B
        lo, hi    = Q_{(1-level)/2}(theta*), Q_{(1+level)/2}(theta*)

    ``n == 1`` gives ``lo == hi == theta_hat == x_1``; ``n == 0`` gives NaNs.

    Args:
        x: (n,) per-arm values.
        stat: the statistic; called as ``stat(a, axis=-1)`` on a (B, n) array when it
            accepts ``axis`` (``np.mean``, ``np.median``), else row by row.
        level: the interval's nominal coverage, in (0, 1).
        n_boot: bootstrap resamples B.
        seed: seed of the resampling generator.

    Returns:
        ``(estimate, lo, hi)`` as floats.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    v = np.asarray(x, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    n = v.size
    if n == 0:
        return float("nan"), float("nan"), float("nan")
    est = float(stat(v))
    if n == 1:
        return est, est, est
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_boot, n))  # (B, n)
    boot = _apply(stat, v[idx])  # (B,)
    lo, hi = np.quantile(boot, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return est, float(lo), float(hi)


def rank(values: Mapping[str, float]) -> list[str]:
    """Names ordered by ascending error; NaN (and missing values given as None) last.

    Ties keep the mapping's order (a stable sort).

    Args:
        values: name -> error.

    Returns:
        The names, best (lowest) first.
    """

    def key(name: str) -> tuple[int, float]:
        v = values[name]
        v = float("nan") if v is None else float(v)
        return (1, 0.0) if np.isnan(v) else (0, v)

    return sorted(values, key=key)


def kendall_tau(order_a: Sequence[str], order_b: Sequence[str]) -> float:
    """Kendall's rank correlation of two orderings over their common items.

    With the common items' positions ``r_a``, ``r_b`` (no ties: both are orderings), over the
    ``n (n - 1) / 2`` pairs ``i < j``::

        tau = (concordant - discordant) / (n (n - 1) / 2)

    (:func:`scipy.stats.kendalltau`, its tau-b, equal to tau-a without ties): 1 for the same
    order, -1 for the reversed one.

    Args:
        order_a: names, best first.
        order_b: names, best first.

    Returns:
        tau in [-1, 1]; NaN with fewer than two common items.
    """
    pos_b = {name: i for i, name in enumerate(order_b)}
    common = [name for name in order_a if name in pos_b]
    if len(common) < 2:
        return float("nan")
    ra = np.arange(len(common))
    rb = np.array([pos_b[name] for name in common])
    return float(scipy.stats.kendalltau(ra, rb).statistic)


def cell_stats(
    x: np.ndarray,
    failed: np.ndarray | None = None,
    *,
    level: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> CellStats:
    """Mean and percentile-bootstrap CI of one metric over the arms that did not fail.

    Args:
        x: (n,) per-arm values.
        failed: (n,) bool, arms to exclude; None for none.
        level: the interval's nominal coverage.
        n_boot: bootstrap resamples.
        seed: resampling seed.

    Returns:
        The :class:`CellStats` (``n``: arms used, ``n_failed``: ``failed.sum()``).
    """
    v = np.asarray(x, dtype=np.float64).ravel()
    bad = np.zeros(v.shape, bool) if failed is None else np.asarray(failed, bool).ravel()
    if bad.shape != v.shape:
        raise ValueError(f"failed has shape {bad.shape}, values {v.shape}")
    ok = v[~bad]
    ok = ok[np.isfinite(ok)]
    mean, lo, hi = bootstrap_ci(ok, level=level, n_boot=n_boot, seed=seed)
    return CellStats(mean, lo, hi, int(ok.size), int(bad.sum()))


def cell_summary(
    per_arm: Mapping[str, np.ndarray],
    failed: np.ndarray | None = None,
    *,
    level: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, CellStats]:
    """:func:`cell_stats` of every metric of one cell.

    Args:
        per_arm: metric name -> (n,) per-arm values, as from
            :func:`maic_jax.metrics.arm_metrics` (its ``failed`` key is not a metric).
        failed: (n,) bool; None takes ``per_arm["failed"]`` (no arm failed when absent).
        level: the intervals' nominal coverage.
        n_boot: bootstrap resamples.
        seed: resampling seed (the same for every metric).

    Returns:
        metric name -> :class:`CellStats`, the metrics of :data:`METRIC_NAMES` first (in that
        order), then any other numeric keys.
    """
    if failed is None:
        failed = per_arm.get("failed")
    keys = [k for k in METRIC_NAMES if k in per_arm]
    keys += [
        k
        for k in per_arm
        if k not in METRIC_NAMES
        and k != "failed"
        and np.issubdtype(np.asarray(per_arm[k]).dtype, np.number)
    ]
    return {k: cell_stats(per_arm[k], failed, level=level, n_boot=n_boot, seed=seed) for k in keys}
