"""The reproduction's statistics and files: per-cell intervals, rankings, verdicts, report.

From the cells of :mod:`maic_jax.reproduce.run` (controller x experiment, N arms each):

- per cell and phase (full, transient, steady): mean and 95 % percentile-bootstrap interval
  over the arms that did not fail of every per-arm metric
  (:func:`~maic_jax.reproduce.statistics.cell_summary`: the joint goal error's RMSE and std,
  the perception error, ...), and the failure count;
- per experiment and phase: the controllers ranked by their mean goal RMSE, the paper's
  ranking of the same controllers (Table 1, and Table 2 for the ablations in vanilla / full)
  and Kendall's tau between the two;
- the claims' verdicts (:func:`~maic_jax.reproduce.verdicts.all_verdicts`) on the goal-RMSE
  cells.

Files (:func:`write_all`): ``reproduction.md`` (the report), ``reproduction.json`` (the same
numbers, machine-readable; per-arm values are in ``arms.csv`` and ``cells/``), ``arms.csv``
(one row per arm), and at most six figures: the goal error over time per experiment
(``repro_goal_error_<experiment>.png``) and the verdict grid (``repro_verdicts.png``).

One module for one concept, the report: every table, figure and file is a view of the one
analysis (:func:`analyse`), and the markdown, JSON and CSV must stay consistent with it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from maic_jax.reproduce import draws as draws_lib
from maic_jax.reproduce import paper as paper_lib
from maic_jax.reproduce import statistics, verdicts
from maic_jax.reproduce.statistics import CellStats

#: the bootstrap of every interval: 95 %, 2000 resamples, seeded
BOOTSTRAP: dict[str, Any] = {"level": 0.95, "n_boot": 2000, "seed": 0}
PHASES = ("full", "transient", "steady")
#: one colour per controller, the same in every figure
COLOURS = {
    "ic": "tab:gray",
    "aic": "tab:blue",
    "uaic": "tab:orange",
    "maic-gp": "tab:green",
    "maic-vae": "tab:red",
    "mpc": "tab:purple",
    "maic-gp-ablated": "tab:olive",
    "maic-vae-ablated": "tab:pink",
}
OUTCOME_COLOURS = {
    "confirmed": "#4caf50",
    "refuted": "#e53935",
    "mixed": "#ffb300",
    "not run": "#bdbdbd",
}
PART_COLOURS = {"holds": "#81c784", "fails": "#ef9a9a", "undecided": "#ffe082"}

Cells = Mapping[str, Mapping[str, Any]]  # controller -> experiment -> run.Cell


class Ranking(NamedTuple):
    """Our ranking and the paper's of the same controllers in one experiment and phase.

    Attributes:
        ours: controllers by our mean goal RMSE, best first (no data last).
        paper: the same controllers by the paper's printed RMSE, best first.
        tau: Kendall's tau between the two (NaN with fewer than two controllers).
    """

    ours: list[str]
    paper: list[str]
    tau: float


class Analysis(NamedTuple):
    """The statistics of a reproduction.

    Attributes:
        summaries: controller -> experiment -> metric -> :class:`CellStats`.
        rankings: experiment -> phase -> :class:`Ranking`.
        verdicts: the claims' :class:`~maic_jax.reproduce.verdicts.Verdict` s, C1 to C7.
        facts: checks of the paper's numbers and ours (see :func:`facts`).
    """

    summaries: dict[str, dict[str, dict[str, CellStats]]]
    rankings: dict[str, dict[str, Ranking]]
    verdicts: list
    facts: dict[str, Any]


def paper_value(controller: str, experiment: str, phase: str) -> tuple[float, float] | None:
    """The paper's (RMSE, std) of a cell: Table 1, else Table 2 (vanilla, full); None if
    the paper has none.

    Args:
        controller: registry name.
        experiment: scenario name.
        phase: ``full``, ``transient`` or ``steady``.

    Returns:
        ``(rmse, std)`` [rad] or None.
    """
    tabs = paper_lib.load_paper_tables()
    for table in (tabs.table1, tabs.table2):
        cell = table.get((controller, experiment, phase))
        if cell is not None:
            return cell.rmse, cell.std
    return None


def facts(cells: Cells) -> dict[str, Any]:
    """Checks that need no claim: the paper's RMSE-below-std cells and our arms' consistency.

    For one set of samples ``RMSE^2 = std^2 + mean^2 >= std^2``, so a printed RMSE below the
    printed std cannot be the two statistics of the same errors.

    Args:
        cells: controller -> experiment -> cell.

    Returns:
        ``paper_rmse_below_std``: {table: [count, cells]} over the paper's cells;
        ``ours_rmse_below_std``: arms (not failed) whose RMSE < std - 1e-12 in some phase;
        ``paper_in_our_interval`` / ``paper_cells_compared``: paper RMSEs inside our 95 %
        interval, of the cells compared; ``ratio_median``, ``ratio_min``, ``ratio_max``: our
        mean goal RMSE / the paper's over those cells.
    """
    tabs = paper_lib.load_paper_tables()
    below = {}
    for name, table in (("table1", tabs.table1), ("table2", tabs.table2)):
        keys = sorted(k for k, c in table.items() if c.rmse < c.std)
        below[name] = {"count": len(keys), "of": len(table), "cells": ["/".join(k) for k in keys]}
    ours_below = 0
    ratios, inside = [], 0
    for c, per in cells.items():
        for e, cell in per.items():
            ok = ~np.asarray(cell.arms["failed"], bool)
            for p in PHASES:
                r = np.asarray(cell.arms[f"goal_rmse_{p}"])[ok]
                s = np.asarray(cell.arms[f"goal_std_{p}"])[ok]
                fin = np.isfinite(r) & np.isfinite(s)
                ours_below += int(np.sum(r[fin] < s[fin] - 1e-12))
                pv = paper_value(c, e, p)
                if pv is None:
                    continue
                st = statistics.cell_stats(cell.arms[f"goal_rmse_{p}"], ~ok, **BOOTSTRAP)
                if st.n == 0:
                    continue
                ratios.append(st.mean / pv[0])
                inside += bool(st.lo <= pv[0] <= st.hi)
    ratios = np.asarray(ratios)
    return {
        "paper_rmse_below_std": below,
        "ours_rmse_below_std": ours_below,
        "paper_cells_compared": int(ratios.size),
        "paper_in_our_interval": inside,
        "ratio_median": float(np.median(ratios)) if ratios.size else math.nan,
        "ratio_min": float(ratios.min()) if ratios.size else math.nan,
        "ratio_max": float(ratios.max()) if ratios.size else math.nan,
        "paper_notes": list(tabs.notes["table1"]) + list(tabs.notes["table2"]),
    }


def analyse(cells: Cells) -> Analysis:
    """Per-cell statistics, rankings against the paper's, the verdicts, the facts.

    Args:
        cells: controller -> experiment -> :class:`~maic_jax.reproduce.run.Cell` (or any
            object with ``arms``: metric -> (N,), ``failed`` included).

    Returns:
        The :class:`Analysis`.
    """
    summaries = {
        c: {e: statistics.cell_summary(cell.arms, **BOOTSTRAP) for e, cell in per.items()}
        for c, per in cells.items()
    }
    experiments = list(dict.fromkeys(e for per in cells.values() for e in per))
    rankings: dict[str, dict[str, Ranking]] = {}
    for e in experiments:
        rankings[e] = {}
        for p in PHASES:
            ran = [c for c in cells if e in cells[c] and paper_value(c, e, p) is not None]
            ours = statistics.rank({c: summaries[c][e][f"goal_rmse_{p}"].mean for c in ran})
            theirs = statistics.rank({c: paper_value(c, e, p)[0] for c in ran})
            rankings[e][p] = Ranking(ours, theirs, statistics.kendall_tau(ours, theirs))
    results = verdicts.results_from_summaries(summaries, "goal_rmse")
    return Analysis(summaries, rankings, verdicts.all_verdicts(results), facts(cells))


# -- formatting ------------------------------------------------------------------------------


def _e(x: float, digits: int = 2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}E}"


def _stats_text(s: CellStats) -> str:
    if s.n == 0:
        return "failed" if s.n_failed else "-"
    if s.lo == s.hi:
        return _e(s.mean)
    return f"{_e(s.mean)} [{_e(s.lo)}, {_e(s.hi)}]"


def _jsonable(x: Any) -> Any:
    if isinstance(x, CellStats):
        return {k: _jsonable(v) for k, v in x._asdict().items()}
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, tuple) and hasattr(x, "_asdict"):
        return {k: _jsonable(v) for k, v in x._asdict().items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def _protocol_text(config: Mapping) -> str:
    if config["quick"]:
        text = "quick: four goals, 5 s each (transient 0-2.5 s, steady 2.5-5 s after each switch)"
    else:
        text = (
            "the paper's: four goals, 20 s each (transient 0-10 s, steady 10-20 s after each "
            "switch), 80 s"
        )
    if config["duration_s"] is not None:
        text += f"; cut at {config['duration_s']:g} s"
    return text


def draws_table(experiments: Sequence[str], ranges: draws_lib.DrawRanges) -> str:
    """The draws of arms 1..N-1 per experiment: quantity, nominal (arm 0), range.

    Args:
        experiments: scenario names.
        ranges: the draw ranges.

    Returns:
        Markdown.
    """
    from maic_jax import scenarios as scen

    lines = [
        "| experiment | arms 1..N-1 draw | quantity | nominal (arm 0) | range |",
        "|---|---|---|---|---|",
    ]
    for e in experiments:
        names = draws_lib.DRAWN.get(e, ())
        nominal = draws_lib.nominal_values(scen.get(e))
        if not names:
            lines.append(f"| {e} | {draws_lib.DESCRIPTION[e]} | - | - | - |")
        for i, name in enumerate(names):
            nom = nominal.get(name)
            nom = f"{nom[0]:g}-{nom[1]:g}" if isinstance(nom, tuple) else f"{nom:g}"
            r = getattr(ranges, name)
            first = f"{e} | {draws_lib.DESCRIPTION[e]}" if i == 0 else " | "
            lines.append(f"| {first} | {name} | {nom} | {r[0]:g}-{r[1]:g} |")
    return "\n".join(lines) + "\n"


def experiment_tables(
    experiment: str, cells: Cells, analysis: Analysis, controllers: Sequence[str]
) -> str:
    """One experiment's tables: goal RMSE and std per phase, ours [95 % CI] beside the
    paper's, failures; then the perception error.

    Args:
        experiment: scenario name.
        cells: controller -> experiment -> cell.
        analysis: the analysis.
        controllers: row order.

    Returns:
        Markdown.
    """
    out = []
    rows = [c for c in controllers if experiment in cells.get(c, {})]
    for stat, title in (("rmse", "RMSE"), ("std", "std")):
        head = "| controller | " + " | ".join(f"{p}: ours | paper" for p in PHASES)
        head += " | failed arms |" if stat == "rmse" else " |"
        lines = [
            f"Joint goal error {title} [rad]: our mean over arms [95 % bootstrap interval], the "
            "paper's printed value beside it.",
            "",
            head,
            "|---|" + "---|---|" * len(PHASES) + ("---|" if stat == "rmse" else ""),
        ]
        for c in rows:
            s = analysis.summaries[c][experiment]
            row = [c]
            for p in PHASES:
                pv = paper_value(c, experiment, p)
                row += [
                    _stats_text(s[f"goal_{stat}_{p}"]),
                    "-" if pv is None else _e(pv[0 if stat == "rmse" else 1]),
                ]
            if stat == "rmse":
                cell = cells[c][experiment]
                row.append(f"{int(np.sum(cell.arms['failed']))} / {cell.n_arms}")
            lines.append("| " + " | ".join(row) + " |")
        out.append("\n".join(lines))
    with_perc = [c for c in rows if analysis.summaries[c][experiment]["perception_rmse_full"].n]
    if with_perc:
        lines = [
            "Joint perception error RMSE |mu_q - q| [rad] (controllers with a belief; the paper "
            "prints none).",
            "",
            "| controller | " + " | ".join(PHASES) + " |",
            "|---|" + "---|" * len(PHASES),
        ]
        for c in with_perc:
            s = analysis.summaries[c][experiment]
            lines.append(
                f"| {c} | " + " | ".join(_stats_text(s[f"perception_rmse_{p}"]) for p in PHASES)
                + " |"
            )  # fmt: skip
        out.append("\n".join(lines))
    return "\n\n".join(out) + "\n"


def ranking_tables(analysis: Analysis, controllers: Sequence[str]) -> str:
    """Per phase: each controller's rank by our mean goal RMSE and the paper's rank
    (``ours (paper)``) per experiment, and Kendall's tau.

    Args:
        analysis: the analysis.
        controllers: row order.

    Returns:
        Markdown.
    """
    exps = list(analysis.rankings)
    out = []
    for p in PHASES:
        lines = [
            f"**{p}**",
            "",
            "| controller | " + " | ".join(exps) + " |",
            "|---|" + "---|" * len(exps),
        ]
        for c in controllers:
            row = []
            for e in exps:
                r = analysis.rankings[e][p]
                row.append(
                    f"{r.ours.index(c) + 1} ({r.paper.index(c) + 1})" if c in r.ours else "-"
                )
            if any(x != "-" for x in row):
                lines.append(f"| {c} | " + " | ".join(row) + " |")
        taus = [analysis.rankings[e][p].tau for e in exps]
        lines.append(
            "| Kendall's tau | "
            + " | ".join("-" if not np.isfinite(t) else f"{t:+.2f}" for t in taus)
            + " |"
        )
        out.append("\n".join(lines))
    return "\n\n".join(out) + "\n"


def _disagreements(cells: Cells, analysis: Analysis, config: Mapping) -> str:
    f = analysis.facts
    t1, t2 = f["paper_rmse_below_std"]["table1"], f["paper_rmse_below_std"]["table2"]
    lines = []
    if config["quick"] or config["duration_s"] is not None:
        lines.append(
            "- **This run's protocol is not the paper's** (quick or cut short): the magnitudes, "
            "rankings and verdicts below describe a shorter experiment, not the paper's."
        )
    lines += [
        f"- **The paper's RMSE and std cannot both be what they say.** For one set of samples "
        f"RMSE^2 = std^2 + mean^2, so RMSE >= std. The paper prints RMSE below std in "
        f"{t1['count']} of Table 1's {t1['of']} cells and {t2['count']} of Table 2's "
        f"{t2['of']}; in ours (computed as defined, `maic_jax/metrics.py`) RMSE >= std in "
        f'every arm and phase ({f["ours_rmse_below_std"]} exceptions). The paper\'s "RMSE" '
        'or "std" is therefore some other statistic, and cell-by-cell magnitudes are not '
        "comparable; rankings and the claims' directions are.",
    ]
    if f["paper_cells_compared"]:
        lines.append(
            f"- **Magnitudes.** Our mean goal RMSE / the paper's: median "
            f"{f['ratio_median']:.2g}, range {f['ratio_min']:.2g} to {f['ratio_max']:.2g} over "
            f"{f['paper_cells_compared']} cells; the paper's value lies inside our 95 % "
            f"interval in {f['paper_in_our_interval']} of them."
        )
    taus = [
        (e, p, r.tau)
        for e, per in analysis.rankings.items()
        for p, r in per.items()
        if np.isfinite(r.tau)
    ]
    if taus:
        agree_best = sum(
            analysis.rankings[e][p].ours[0] == analysis.rankings[e][p].paper[0] for e, p, _ in taus
        )
        lo = min(taus, key=lambda x: x[2])
        lines.append(
            f"- **Rankings.** Kendall's tau between our ranking and the paper's ranges from "
            f"{lo[2]:+.2f} ({lo[0]}, {lo[1]}) to {max(t for *_, t in taus):+.2f}; mean "
            f"{np.mean([t for *_, t in taus]):+.2f} over {len(taus)} experiment x phase "
            f"rankings. The best controller agrees in {agree_best} of {len(taus)}."
        )
    for v in analysis.verdicts:
        if v.outcome in ("refuted", "mixed"):
            failed = [k for k, w in v.parts.items() if w != "holds"]
            lines.append(
                f"- **{v.claim} {v.outcome}**: {v.text} Not supported by our data: "
                + "; ".join(f"{k} ({v.parts[k]})" for k in failed)
                + "."
            )
    fails = [
        f"{c}/{e} ({int(np.sum(cell.arms['failed']))} of {cell.n_arms})"
        for c, per in cells.items()
        for e, cell in per.items()
        if np.any(cell.arms["failed"])
    ]
    if fails:
        lines.append(
            "- **Failed arms** (a joint left its range, or the state diverged; excluded from "
            "the statistics): " + ", ".join(fails) + "."
        )
    lines += ["- The paper's own tables, as transcribed (`paper_tables.json`), note:"]
    lines += [f"  - {n}" for n in f["paper_notes"]]
    return "\n".join(lines) + "\n"


def _mvae_lines(run: Mapping) -> list[str]:
    m = run.get("mvae")
    if not m:
        return []
    size = f"{m['n_params']:,} parameters" if m.get("n_params") else "size unknown"
    data = f", trained on {m['n_train']:,} images" if m.get("n_train") else ""
    sha = f", parameters sha256 `{m['params_sha256'][:12]}`" if m.get("params_sha256") else ""
    return [
        f"- MVAE of the MAIC-VAE controllers: `{m['checkpoint']}` ({size}{data}{sha}; "
        "`MAIC_JAX_MVAE` selects it)"
    ]


def _image_precision_text(config: Mapping, cells: Cells) -> str:
    """Where the MVAE's image decoder multiplied in TF32 (an accelerator's configuration
    records it), the words that say so; else nothing."""
    if config.get("mvae_image_precision") != "tensorfloat32" or "maic-vae" not in cells:
        return ""
    return " (MAIC-VAE's image decoder in TF32 products, `mvae.Model.image_precision`)"


def _invocation_lines(run: Mapping) -> list[str]:
    """The invocations that ran this folder's cells (reruns that only rewrote the report are
    counted)."""
    entries = run.get("invocations") or []
    working = [e for e in entries if e["cells_run"]]
    if not working or (len(entries) == 1):
        return []
    lines = ["- Invocations that ran the cells (a rerun resumes from `cells/`):"]
    lines += [
        f"  - {e['date']}: `{e['command']}`, {e['cells_run']} cells run, {e['cells_resumed']} "
        f"resumed, {e['wall_s'] / 60:.1f} min"
        for e in working
    ]
    if len(entries) > len(working):
        lines.append(f"  - and {len(entries) - len(working)} rerun(s) that only rewrote the report")
    return lines


def report_markdown(
    *,
    config: Mapping,
    config_hash: str,
    cells: Cells,
    analysis: Analysis,
    run: Mapping,
    figures: Mapping[str, str],
) -> str:
    """The report ``reproduction.md``.

    Args:
        config: the run's configuration (:func:`maic_jax.reproduce.run.run_config`).
        config_hash: its hash.
        cells: controller -> experiment -> cell.
        analysis: the analysis.
        run: the invocation's facts (command, device, wall time, ...).
        figures: figure key (an experiment, or ``verdicts``) -> link target.

    Returns:
        Markdown.
    """
    controllers = list(cells)
    experiments = list(dict.fromkeys(e for per in cells.values() for e in per))
    ranges = draws_lib.DrawRanges(**{k: tuple(v) for k, v in config["draw_ranges"].items()})
    n = config["n_arms"]
    resumed = len(run["cells_resumed"])
    counts: dict[str, int] = {}
    for v in analysis.verdicts:
        counts[v.outcome] = counts.get(v.outcome, 0) + 1
    jobs = {
        (cell.rollout or (c,), cell.group): sum(cell.seconds.values())
        for c, per in cells.items() for cell in per.values()
    }  # fmt: skip
    compute_s = sum(jobs.values())
    md = [
        "# Reproduction of the paper's Tables 1 and 2",
        "",
        "Generated by `maic reproduce` (`maic_jax/reproduce/`); do not edit by hand.",
        "",
        f"- Command: `{run['command']}`",
        f"- Device: {run['device']}; JAX {config['jax']} ({config['backend']}), "
        f"{config['precision']}{_image_precision_text(config, cells)}; "
        f"maic_jax {config['maic_jax']}",
        *_mvae_lines(run),
        f"- Arms per cell: {n} (arm 0: the nominal experiment, the arm of "
        f"`maic table --arms 1 --seed {config['seed']}`; arms 1..{n - 1}: drawn, see below); "
        f"seed {config['seed']}",
        f"- Protocol: {_protocol_text(config)}",
        f"- Cells: {len(controllers)} controllers x {len(experiments)} experiments; "
        f"{len(run['cells_run'])} run now, {resumed} resumed from `cells/`; wall time of this "
        f"invocation {run['wall_s'] / 60:.1f} min ({run['date']}); the cells' rollouts took "
        f"{compute_s / 60:.1f} min (build, compile and run summed over {len(jobs)} rollouts, "
        f"which ran {run.get('workers', 2)} at a time); configuration hash `{config_hash}`",
        *_invocation_lines(run),
        f"- Intervals: {BOOTSTRAP['level']:.0%} percentile bootstrap over the arms "
        f"({BOOTSTRAP['n_boot']} resamples, seed {BOOTSTRAP['seed']}); failed arms are "
        "excluded and counted. With all arms alike (vanilla) the interval is a point; with few "
        "arms it is about the range of the arms' values and covers much less than 95 %, so "
        '"separated intervals" in the verdicts then means about "every arm of A below every '
        'arm of B".',
        f"- Verdicts: {', '.join(f'{k} {counts[k]}' for k in verdicts.OUTCOMES if k in counts)}",
        "",
        "## Disturbance draws",
        "",
        "Every controller of a cell sees the same arms (common random numbers): the draws "
        "depend on the seed, the experiment and the arm index only "
        "(`maic_jax/reproduce/draws.py`, `DrawRanges`).",
        "",
        draws_table(experiments, ranges),
        "## Verdicts on the paper's claims",
        "",
    ]
    if "verdicts" in figures:
        md += [f"![verdicts]({figures['verdicts']})", ""]
    md += [verdicts.verdicts_markdown(analysis.verdicts)]
    md += ["## Where our data and the paper differ", ""]
    md += [_disagreements(cells, analysis, config), "## Joint goal error per experiment", ""]
    for e in experiments:
        md += [f"### {e}", ""]
        if e in figures:
            md += [
                f"![goal error, {e}]({figures[e]})",
                "",
                "Mean absolute joint goal error over the 7 joints at 100 Hz: median over the "
                "arms that did not fail (line) and interquartile band"
                + (", push windows shaded." if e == "human" else "."),
                "",
            ]
        md += [experiment_tables(e, cells, analysis, controllers)]
    md += [
        "## Rankings",
        "",
        "Rank by mean goal RMSE, ours (the paper's) among the controllers run that the paper "
        "reports for that experiment and phase (the ablations: vanilla, full only); Kendall's "
        "tau between the two orders.",
        "",
        ranking_tables(analysis, controllers),
        "## Files and how to regenerate",
        "",
        f"In the output folder (`{run.get('out', '.')}`): this report, `reproduction.json` "
        "(every statistic, ranking and verdict), `arms.csv` (one row per arm: metrics and drawn "
        "values), "
        "`cells/<controller>__<experiment>.json` (per-arm metrics and error curves, written as "
        "each cell finishes), `config.json` (the hashed configuration), `invocations.jsonl` "
        "(each invocation's command, date and wall time).",
        "",
        "A rerun of the same command skips the cells already in `cells/` (same configuration "
        "hash) and runs the rest, so an interrupted run resumes; another configuration in the "
        "same folder is refused unless `--fresh`. `--docs docs` also writes this page as "
        "`docs/reproduction.md` with its figures in `docs/img/`. Compiled rollouts are kept in "
        "JAX's persistent compilation cache (`$MAIC_JAX_CACHE/xla`, default "
        "`~/.cache/maic_jax/xla`; off with `--no-cache` or `MAIC_JAX_NO_CACHE=1`). The "
        "paper-scale run is `maic reproduce --arms 256 --out runs/repro-gpu --docs docs` on a "
        "GPU (float32 there by the precision policy); it can be split into several invocations "
        "with `--controllers` and `--scenarios` on the same `--out`.",
        "",
    ]
    return "\n".join(md)


def report_json(
    *,
    config: Mapping,
    config_hash: str,
    cells: Cells,
    analysis: Analysis,
    run: Mapping,
) -> dict:
    """Everything but the per-arm values, machine-readable (NaN as null).

    Args:
        config: the run's configuration.
        config_hash: its hash.
        cells: controller -> experiment -> cell.
        analysis: the analysis.
        run: the invocation's facts (the only part that changes between equal runs).

    Returns:
        The document: ``config``, ``config_hash``, ``draws``, ``cells`` (controller ->
        experiment -> ``n_arms``, ``n_failed``, ``stats`` (metric -> CellStats), ``paper``
        (phase -> [rmse, std])), ``rankings``, ``verdicts``, ``facts``, ``run``.
    """
    experiments = list(dict.fromkeys(e for per in cells.values() for e in per))
    doc_cells: dict = {}
    for c, per in cells.items():
        doc_cells[c] = {}
        for e, cell in per.items():
            doc_cells[c][e] = {
                "n_arms": cell.n_arms,
                "n_failed": int(np.sum(cell.arms["failed"])),
                "stats": analysis.summaries[c][e],
                "paper": {p: paper_value(c, e, p) for p in PHASES},
            }
    from maic_jax import scenarios as scen

    draws_doc = {
        e: {
            "description": draws_lib.DESCRIPTION[e],
            "drawn": list(draws_lib.DRAWN[e]),
            "nominal": draws_lib.nominal_values(scen.get(e)),
        }
        for e in experiments
    }
    return _jsonable(
        {
            "config": config,
            "config_hash": config_hash,
            "bootstrap": BOOTSTRAP,
            "draws": draws_doc,
            "cells": doc_cells,
            "rankings": analysis.rankings,
            "verdicts": [v._asdict() for v in analysis.verdicts],
            "facts": analysis.facts,
            "run": run,
        }
    )


def arms_csv(cells: Cells) -> str:
    """Every arm's metrics and drawn values, one row per arm.

    Args:
        cells: controller -> experiment -> cell.

    Returns:
        CSV text: ``controller``, ``experiment``, ``arm``, ``failed``, the metrics, then the
        drawn values (empty where an experiment does not draw them).
    """
    rows, metric_keys, draw_keys = [], [], []
    for per in cells.values():
        for cell in per.values():
            metric_keys += [k for k in cell.arms if k != "failed" and k not in metric_keys]
            draw_keys += [k for k in cell.draws if k not in draw_keys]
    for c, per in cells.items():
        for e, cell in per.items():
            for i in range(cell.n_arms):
                row = {"controller": c, "experiment": e, "arm": i}
                row["failed"] = bool(cell.arms["failed"][i])
                for k in metric_keys:
                    v = float(cell.arms[k][i]) if k in cell.arms else math.nan
                    row[k] = "" if not np.isfinite(v) else f"{v:.6e}"
                for k in draw_keys:
                    v = cell.draws.get(k)
                    row[k] = "" if v is None else f"{v[i]:.6g}"
                rows.append(row)
    buf = io.StringIO()
    w = csv.DictWriter(
        buf, fieldnames=["controller", "experiment", "arm", "failed"] + metric_keys + draw_keys
    )
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


# -- figures ---------------------------------------------------------------------------------


def _save_small(fig, path: Path) -> None:
    """Save ``fig`` as a 256-colour palette PNG (about a third of the RGBA file's size)."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    img = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    img = img.quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    img.save(path, format="png", optimize=True)


def goal_error_figure(experiment: str, cells: Cells, config: Mapping, path: Path) -> Path:
    """One experiment's goal error over time: per controller the median over arms and the
    interquartile band; the push windows shaded in the human experiment.

    Args:
        experiment: scenario name.
        cells: controller -> experiment -> cell.
        config: the run's configuration (protocol, for the push windows).
        path: the PNG to write.

    Returns:
        ``path``.
    """
    from maic_jax import scenarios as scen
    from maic_jax.plots import plt  # the file-only Agg backend

    fig, ax = plt.subplots(figsize=(7.5, 3.2), dpi=100)
    t_max = 0.0
    for c, per in cells.items():
        cell = per.get(experiment)
        if cell is None:
            continue
        cv = cell.curve
        t = np.asarray(cv["t"])
        t_max = max(t_max, float(t[-1]) if t.size else 0.0)
        n_failed = int(np.sum(cell.arms["failed"]))
        label = c + (f" ({n_failed}/{cell.n_arms} failed)" if n_failed else "")
        colour = COLOURS.get(c)
        ax.plot(t, cv["median"], lw=0.9, color=colour, label=label)
        if cell.n_arms > 1:
            ax.fill_between(t, cv["q25"], cv["q75"], color=colour, alpha=0.2, lw=0)
    sc = scen.get(experiment)
    sc = scen.quick(sc) if config["quick"] else sc
    for a, b in sc.push_windows():
        if a < t_max:
            ax.axvspan(a, min(b, t_max), color="red", alpha=0.1, lw=0)
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean |q - q_goal| [rad]")
    ax.set_title(f"{experiment}: median over {config['n_arms']} arms, interquartile band")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    _save_small(fig, path)
    plt.close(fig)
    return path


def verdict_figure(verdict_list: Sequence, path: Path) -> Path:
    """The verdicts at a glance: one row per claim, its outcome, then its parts.

    Args:
        verdict_list: the :class:`~maic_jax.reproduce.verdicts.Verdict` s.
        path: the PNG to write.

    Returns:
        ``path``.
    """
    from matplotlib.patches import Rectangle

    from maic_jax.plots import plt  # the file-only Agg backend

    n_parts = max([len(v.parts) for v in verdict_list] + [4])
    n = len(verdict_list)
    w_out, w_part = 1.8, 1.6
    fig, ax = plt.subplots(figsize=(10, 0.42 * n + 0.6), dpi=100)
    for i, v in enumerate(verdict_list):
        y = n - 1 - i
        ax.text(-0.1, y + 0.5, v.claim, ha="right", va="center", fontsize=9, weight="bold")
        ax.add_patch(Rectangle((0, y + 0.05), w_out - 0.05, 0.9, color=OUTCOME_COLOURS[v.outcome]))
        ax.text(w_out / 2, y + 0.5, v.outcome, ha="center", va="center", fontsize=8)
        for j, (name, word) in enumerate(v.parts.items()):
            x = w_out + j * w_part
            ax.add_patch(Rectangle((x, y + 0.05), w_part - 0.05, 0.9, color=PART_COLOURS[word]))
            label = name.replace("maic-", "").replace("-ablated", "-abl")
            ax.text(x + w_part / 2, y + 0.5, textwrap.fill(label, 15), ha="center",
                    va="center", fontsize=5.5, linespacing=1.0)  # fmt: skip
    ax.set_xlim(-0.7, w_out + n_parts * w_part)
    ax.set_ylim(0, n)
    ax.axis("off")
    ax.set_title(
        "verdicts: outcome, then each part (green holds, red fails, yellow undecided)",
        fontsize=9,
    )
    fig.tight_layout()
    _save_small(fig, path)
    plt.close(fig)
    return path


def figure_name(key: str) -> str:
    """The PNG name of a figure.

    Args:
        key: an experiment's name, or ``"verdicts"``.

    Returns:
        ``repro_goal_error_<experiment>.png`` or ``repro_verdicts.png``.
    """
    return "repro_verdicts.png" if key == "verdicts" else f"repro_goal_error_{key}.png"


def write_all(
    out: Path,
    *,
    config: Mapping,
    config_hash: str,
    cells: Cells,
    analysis: Analysis,
    run: Mapping,
    docs: str | Path | None = None,
) -> list[Path]:
    """Write the report, JSON, CSV and figures into ``out`` (each atomically).

    Args:
        out: the output folder.
        config: the run's configuration.
        config_hash: its hash.
        cells: controller -> experiment -> cell.
        analysis: the analysis.
        run: the invocation's facts.
        docs: also write ``docs/reproduction.md`` linking ``img/<figure>``, the figures
            copied to ``docs/img/``.

    Returns:
        The files written.
    """
    from maic_jax.files import write_text_atomic

    out = Path(out)
    experiments = list(dict.fromkeys(e for per in cells.values() for e in per))
    files = []
    keys = experiments + ["verdicts"]
    for key in keys:
        path = out / figure_name(key)
        tmp = out / f".{path.name}.tmp.png"
        if key == "verdicts":
            verdict_figure(analysis.verdicts, tmp)
        else:
            goal_error_figure(key, cells, config, tmp)
        tmp.replace(path)
        files.append(path)
    common = dict(config=config, config_hash=config_hash, cells=cells, analysis=analysis, run=run)
    md = report_markdown(**common, figures={k: figure_name(k) for k in keys})
    files.append(write_text_atomic(out / "reproduction.md", md))
    doc = report_json(**common)
    files.append(write_text_atomic(out / "reproduction.json", json.dumps(doc, indent=1)))
    files.append(write_text_atomic(out / "arms.csv", arms_csv(cells)))
    if docs is not None:
        docs = Path(docs)
        (docs / "img").mkdir(parents=True, exist_ok=True)
        for key in keys:
            shutil.copyfile(out / figure_name(key), docs / "img" / figure_name(key))
            files.append(docs / "img" / figure_name(key))
        md = report_markdown(**common, figures={k: f"img/{figure_name(k)}" for k in keys})
        files.append(write_text_atomic(docs / "reproduction.md", md))
    return files
