"""Per-trial tables: the loss and Table 1 metrics of every arm, and statistics over them.

Loss. The search objective is the mean squared joint goal error over the protocol::

    L = 1 / (7 T) sum_{t < T} sum_j (q_j(t) - q_goal,j(t))^2       (rad^2, T = n_steps)

read from the rollout's on-device sums (``loss`` column, :func:`arm_table`) or computed by
:func:`maic_jax.sweep.gradients.rollout_loss` for gradients.

Failures. An arm that diverged, left its joint range or commanded a non-finite torque, or
whose metrics are not finite, is ``failed`` (:func:`maic_jax.metrics.arm_metrics`); it stays
in the table (flagged) and is excluded from summaries and from the choice of the best trial.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from maic_jax import metrics, rollout


def arm_table(acc: Mapping, flags: Mapping) -> dict[str, np.ndarray]:
    """Per-arm ``loss`` (mean squared joint goal error, the full protocol), the Table 1
    metrics of :func:`maic_jax.metrics.arm_metrics` and the raw flags.

    Args:
        acc: ``Result.acc`` with the arm axis: error kind -> per-phase sums, each (A, 3).
        flags: ``Result.flags``: each (A,).

    Returns:
        Column -> (A,) array: ``loss`` (rad^2), the metrics of the errors the controller provides,
        ``n_bad_torque``, ``over_limit``, ``diverged`` and ``failed``.
    """
    g = {k: np.asarray(v, np.float64) for k, v in acc["goal"].items()}
    with np.errstate(invalid="ignore", divide="ignore"):
        loss = np.where(g["n"][:, 0] > 0, g["sq"][:, 0] / g["n"][:, 0], np.nan)
    with np.errstate(all="ignore"):  # failed arms' sums may be inf or NaN
        per = metrics.arm_metrics(acc, flags)
    failed = np.asarray(per.pop("failed"), bool) | ~np.isfinite(loss)
    out = {"loss": loss}
    # the errors this controller provides (sample counts do not depend on the values, so
    # the column set is the same in every chunk)
    provided = [e for e in rollout.ERRORS if np.any(np.asarray(acc[e]["n"])[:, 0] > 0)]
    out.update({k: v for k, v in per.items() if k.split("_")[0] in provided})
    out["n_bad_torque"] = np.asarray(flags["n_bad_torque"], np.int64)
    out["over_limit"] = np.asarray(flags["over_limit"], bool)
    out["diverged"] = np.asarray(flags["diverged"], bool)
    out["failed"] = failed
    return out


def summary(table: Mapping[str, np.ndarray], keys: Sequence[str] | None = None) -> dict:
    """Statistics of the arms that did not fail: n, n_failed, success rate, and per metric
    mean / std / quantiles (None when no arm succeeded: never NaN from a failed arm).

    Args:
        table: an :func:`arm_table` (or any columns with ``failed``).
        keys: the columns to summarise (default: ``loss`` and the goal, perception and ee metrics).

    Returns:
        ``n``, ``n_failed``, ``success_rate`` and, per key, ``mean``, ``std``, ``p05``,
        ``median``, ``p95`` (None when no arm succeeded; a key missing from the table is left
        out).
    """
    failed = np.asarray(table["failed"], bool)
    ok = ~failed
    out: dict[str, Any] = {
        "n": int(failed.size),
        "n_failed": int(failed.sum()),
        "success_rate": float(ok.mean()) if failed.size else None,
    }
    keys = (
        [k for k in table if k.startswith(("goal_", "perception_", "ee_", "loss"))]
        if (keys is None)
        else keys
    )
    for k in keys:
        if k not in table:
            continue
        v = np.asarray(table[k], np.float64)[ok]
        v = v[np.isfinite(v)]
        if v.size == 0:
            out[k] = None
            continue
        q = np.quantile(v, [0.05, 0.5, 0.95])
        out[k] = {
            "mean": float(v.mean()),
            "std": float(v.std()),
            "p05": float(q[0]),
            "median": float(q[1]),
            "p95": float(q[2]),
        }
    return out


def best_trial(table: Mapping[str, np.ndarray], key: str = "loss") -> int:
    """Row index of the best (lowest ``key``) trial that did not fail.

    Args:
        table: an :func:`arm_table`.
        key: the column to minimise.

    Returns:
        The row index.

    Raises:
        ValueError: every trial failed.
    """
    v = np.where(np.asarray(table["failed"], bool), np.inf, np.asarray(table[key], np.float64))
    v = np.where(np.isfinite(v), v, np.inf)
    if not np.any(np.isfinite(v)):
        raise ValueError("every trial failed; no best parameters (widen or move the range)")
    return int(np.argmin(v))
