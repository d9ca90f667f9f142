"""The paper's evaluation measures (Results section), from the rollout's on-device sums.

For an error signal e (joint goal error ``q - q_goal`` per joint, every 1 kHz tick;
perception error ``mu_q - q_obs`` per joint, end-effector reconstruction error
``|ee_pred - FK(q_obs)|`` and image reconstruction error (Frobenius norm), at the log rate)
and a phase P (full; transient = first ``transient_s`` of each goal; steady = the rest)::

    RMSE_P = sqrt( sum_{t in P, j} e_j(t)^2 / N_P )
    std_P  = sqrt( sum e^2 / N_P - (sum e / N_P)^2 )      (population std of the same samples)

Note: the paper's Table 1 reports RMSE below std in several cells, which cannot hold for
these definitions (RMSE^2 = std^2 + mean^2), so its "RMSE" must be some other statistic; our
numbers are the standard ones and are not directly comparable cell by cell.

An arm *failed* when its simulation diverged, a joint left its range, a commanded torque was
non-finite, or its goal error is not finite. Failed arms are excluded from aggregates.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from maic_jax.rollout import ERRORS, PHASES

#: per error: the statistics reported
STATS = {"goal": ("rmse", "std"), "perception": ("rmse", "std"), "ee": ("mean", "max"),
         "image": ("mean", "max")}  # fmt: skip


def arm_metrics(acc: Mapping, flags: Mapping) -> dict[str, np.ndarray]:
    """Per-arm metrics from a batched ``Result`` (``acc`` sums with leading arm axis).

    Keys ``f"{error}_{stat}_{phase}"`` (e.g. ``goal_rmse_steady``), NaN where a controller
    does not provide that error, and ``failed`` (bool).

    Args:
        acc: ``Result.acc``: error kind -> per-phase sums ``n``, ``sum``, ``sq``, ``absmax``, each
            (A, 3).
        flags: ``Result.flags``: ``n_bad_torque``, ``over_limit``, ``diverged``, each (A,).

    Returns:
        Metric name -> (A,) float64 values, and ``failed`` -> (A,) bool.
    """
    out: dict[str, np.ndarray] = {}
    for err in ERRORS:
        a = {k: np.asarray(v, dtype=np.float64) for k, v in acc[err].items()}
        n = a["n"]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(n > 0, a["sum"] / n, np.nan)
            ms = np.where(n > 0, a["sq"] / n, np.nan)
            values = {
                "rmse": np.sqrt(ms),
                "std": np.sqrt(np.maximum(ms - mean**2, 0.0)),
                "mean": mean,
                "max": np.where(n > 0, a["absmax"], np.nan),
            }
        for stat in STATS[err]:
            for i, phase in enumerate(PHASES):
                out[f"{err}_{stat}_{phase}"] = values[stat][..., i]
    failed = (
        np.asarray(flags["diverged"], bool)
        | np.asarray(flags["over_limit"], bool)
        | (np.asarray(flags["n_bad_torque"]) > 0)
        | ~np.isfinite(out["goal_rmse_full"])
    )
    out["failed"] = failed
    return out


def aggregate(per_arm: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Mean of every metric over the arms that did not fail (NaN-free when any succeeded).

    Args:
        per_arm: :func:`arm_metrics` of a batch.

    Returns:
        ``n_arms``, ``n_failed``, ``success_rate`` and the mean of every metric over the arms that
        did not fail (NaN where none did).
    """
    failed = np.asarray(per_arm["failed"], bool)
    ok = ~failed
    out: dict[str, float] = {
        "n_arms": int(failed.size),
        "n_failed": int(failed.sum()),
        "success_rate": float(ok.mean()) if failed.size else float("nan"),
    }
    for k, v in per_arm.items():
        if k == "failed":
            continue
        v = np.asarray(v, dtype=np.float64)[ok]
        v = v[np.isfinite(v)]
        out[k] = float(v.mean()) if v.size else float("nan")
    return out


def _fmt(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.2E}"


def table1_markdown(
    results: Mapping[str, Mapping[str, Mapping[str, float]]],
    controllers: Sequence[str],
    scenarios: Sequence[str],
    error: str = "goal",
) -> str:
    """The layout of the paper's Table 1: phases x controllers rows, experiments x (RMSE, std).

    Args:
        results: controller -> scenario -> :func:`aggregate` metrics (``metrics.json``'s
            ``results``).
        controllers: the rows' controllers, in order.
        scenarios: the columns' experiments, in order.
        error: the error kind (a key of :data:`STATS`).

    Returns:
        The markdown table (a cell whose every arm failed reads ``failed``; a missing value ``-``).
    """
    s1, s2 = STATS[error]
    head = "| phase | controller | " + " | ".join(f"{s} {s1} | {s} {s2}" for s in scenarios) + " |"
    sep = "|" + "---|" * (2 + 2 * len(scenarios))
    lines = [head, sep]
    for phase in PHASES:
        for c in controllers:
            cells = []
            for s in scenarios:
                r = results.get(c, {}).get(s, {})
                if r and r.get("n_failed") == r.get("n_arms"):
                    cells += ["failed", "failed"]
                    continue
                cells += [
                    _fmt(r.get(f"{error}_{s1}_{phase}", np.nan)),
                    _fmt(r.get(f"{error}_{s2}_{phase}", np.nan)),
                ]
            lines.append(f"| {phase} | {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def ablation_markdown(
    results: Mapping[str, Mapping[str, Mapping[str, float]]],
    pairs: Sequence[tuple[str, str]],
    scenario: str = "vanilla",
) -> str:
    """The layout of the paper's Table 2: full-experiment RMSE and std, each model and its
    ablation.

    Args:
        results: controller -> scenario -> :func:`aggregate` metrics (``metrics.json``'s
            ``results``).
        pairs: (model, ablation) controller names.
        scenario: the experiment.

    Returns:
        The markdown table (controllers missing from ``results`` are left out).
    """
    lines = ["| controller | RMSE [rad] | std [rad] |", "|---|---|---|"]
    for full, ablated in pairs:
        for c in (full, ablated):
            r = results.get(c, {}).get(scenario)
            if r is None:
                continue
            lines.append(f"| {c} | {_fmt(r['goal_rmse_full'])} | {_fmt(r['goal_std_full'])} |")
    return "\n".join(lines) + "\n"


def failures_markdown(results: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """The cells with failed arms, as a markdown table.

    Args:
        results: controller -> scenario -> :func:`aggregate` metrics (``metrics.json``'s
            ``results``).

    Returns:
        The table, or one line saying that no arm failed.
    """
    rows = [
        f"| {c} | {s} | {r['n_failed']} / {r['n_arms']} |"
        for c, per in results.items()
        for s, r in per.items()
        if r["n_failed"]
    ]
    if not rows:
        return "No arm failed (diverged, left its joint range or got a non-finite torque).\n"
    return "| controller | scenario | failed arms |\n|---|---|---|\n" + "\n".join(rows) + "\n"


def rows_csv(per_arm_rows: Sequence[Mapping[str, object]]) -> str:
    """CSV text of per-arm rows (``controller``, ``scenario``, ``arm`` + metric columns).

    Args:
        per_arm_rows: :func:`per_arm_rows` of one or more cells.

    Returns:
        The CSV text with a header row (floats as ``%.6e``); empty for no rows.
    """
    if not per_arm_rows:
        return ""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(per_arm_rows[0].keys()))
    w.writeheader()
    for r in per_arm_rows:
        w.writerow({k: (f"{v:.6e}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def per_arm_rows(controller: str, scenario: str, per_arm: Mapping[str, np.ndarray]):
    """One row per arm of a cell: ``controller``, ``scenario``, ``arm`` and every metric.

    Args:
        controller: the controller's name.
        scenario: the experiment's name.
        per_arm: :func:`arm_metrics` of the cell.

    Returns:
        A list of dicts, one per arm (``failed`` a bool, the metrics floats).
    """
    n = np.asarray(per_arm["failed"]).size
    return [
        {"controller": controller, "scenario": scenario, "arm": i}
        | {k: (bool(v[i]) if k == "failed" else float(v[i])) for k, v in per_arm.items()}
        for i in range(n)
    ]


def to_json(obj) -> str:
    """JSON text of ``obj`` with NaN and inf as null and numpy scalars as Python numbers.

    Args:
        obj: dicts, lists, tuples, numbers and strings.

    Returns:
        The JSON text, indented by 2.
    """

    def clean(x):
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (float, np.floating)):
            return None if not np.isfinite(x) else float(x)
        if isinstance(x, np.integer):
            return int(x)
        return x

    return json.dumps(clean(obj), indent=2)


def load_results(path: str | Path) -> dict[str, dict[str, dict[str, object]]]:
    """The ``results`` table of a ``metrics.json`` written by ``maic run`` or ``maic table``.

    Args:
        path: the ``metrics.json`` file.

    Returns:
        Its ``results``: controller -> scenario -> metric -> value.

    Raises:
        ValueError: the file is missing, not JSON, or holds no results table.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no file {path}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read {path} as JSON: {e}") from e
    results = doc.get("results") if isinstance(doc, dict) else None
    if not isinstance(results, dict):
        raise ValueError(f"{path} has no 'results' table (a maic run/table metrics.json)")
    return results


def compare_results(
    before: Mapping[str, Mapping[str, Mapping[str, object]]],
    after: Mapping[str, Mapping[str, Mapping[str, object]]],
    rtol: float = 1e-12,
) -> list[dict[str, object]]:
    """Cell-by-cell comparison of two tables' aggregate metrics (``metrics.json``'s
    ``results``: controller -> scenario -> metric -> value).

    A metric agrees when both values are missing (None or NaN) or
    ``|a - b| <= rtol * max(|a|, |b|)``. Cells present in only one table are skipped.

    Args:
        before: the reference table's results.
        after: the table to compare with it.
        rtol: the relative tolerance.

    Returns:
        One row per common cell: ``controller``, ``scenario``, ``failed_before``,
        ``failed_after`` (failed arms), ``max_rel_diff`` (over the metrics both give),
        ``changed`` (the names of the metrics that disagree, sorted).
    """
    if not (np.isfinite(rtol) and rtol >= 0):
        raise ValueError(f"rtol must be a finite number >= 0, got {rtol}")
    rows = []
    for ctrl, scenarios in before.items():
        for sc, m_a in scenarios.items():
            m_b = after.get(ctrl, {}).get(sc)
            if m_b is None:
                continue
            worst, changed = 0.0, []
            for name in sorted(set(m_a) | set(m_b)):
                a, b = m_a.get(name), m_b.get(name)
                a = np.nan if a is None else float(a)
                b = np.nan if b is None else float(b)
                if np.isnan(a) and np.isnan(b):
                    continue
                scale = max(abs(a), abs(b))
                rel = abs(a - b) / scale if scale > 0 else 0.0
                if np.isnan(rel):  # one side missing
                    rel = np.inf
                worst = max(worst, rel)
                if rel > rtol:
                    changed.append(name)
            rows.append(
                {
                    "controller": ctrl,
                    "scenario": sc,
                    "failed_before": int(m_a.get("n_failed", 0) or 0),
                    "failed_after": int(m_b.get("n_failed", 0) or 0),
                    "max_rel_diff": worst,
                    "changed": changed,
                }
            )
    return rows


def comparison_markdown(rows: Sequence[Mapping[str, object]], rtol: float) -> str:
    """:func:`compare_results` rows as a markdown table (one line per cell).

    Args:
        rows: :func:`compare_results` rows.
        rtol: the tolerance they were compared with (shown in the header).

    Returns:
        The markdown table.
    """
    lines = [
        f"| controller | scenario | failed arms before / after | max relative change | "
        f"metrics changed (> {rtol:g}) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        changed = ", ".join(r["changed"]) if r["changed"] else "none"
        lines.append(
            f"| {r['controller']} | {r['scenario']} | {r['failed_before']} / "
            f"{r['failed_after']} | {r['max_rel_diff']:.1e} | {changed} |"
        )
    return "\n".join(lines) + "\n"
