"""The paper's claims as rules over measured cells, each giving a :class:`Verdict`.

Input: ``results[controller][experiment][phase] -> CellStats`` of the joint goal error
(RMSE unless stated), one entry per cell that was run (:func:`results_from_summaries` builds
it from :func:`~maic_jax.reproduce.statistics.cell_summary` outputs; the paper's own numbers
are :func:`maic_jax.reproduce.paper.paper_results`).

Comparisons of two cells A, B (``[lo, hi]`` their confidence intervals):

- *A beats B* iff ``hi_A < lo_B`` (separated intervals). A cell with no successful arm
  (``n == 0``, NaN mean) is beaten by any cell with data.
- *A lower than B* is three-valued: true when A beats B, false when B beats A, undecided
  when the intervals overlap.
- *A similar to B* (reference B) iff ``|mean_A - mean_B| / mean_B <= rel_tol`` (default
  :data:`REL_TOL` = 10 %) or the intervals overlap; false when either has no data.
- *A group G is lowest among others O*: true when some member of G beats every member of O;
  false when some member of O beats every member of G; undecided otherwise.

A claim is split into parts, each true, false or undecided. Outcome: ``confirmed`` when
every part is true, ``refuted`` when every part is false, ``mixed`` otherwise (so a claim
whose only part is undecided, e.g. overlapping intervals, is ``mixed``: the data do not
separate the controllers). ``not run`` when a cell a claim needs is absent: every
controller the claim names, in every experiment and phase it reads. "Lowest" compares with
the other Table 1 controllers present in the results (at least one); ``numbers["compared"]``
lists them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from maic_jax.reproduce.paper import ABLATIONS, CONTROLLERS, EXPERIMENTS
from maic_jax.reproduce.statistics import CellStats

#: relative tolerance of "similar" (|mean_A - mean_B| / mean_B)
REL_TOL = 0.10
#: C4: a steady-phase goal RMSE below this (rad) counts as recovered whatever the vanilla one
RECOVERY_BOUND = 1e-2
OUTCOMES = ("confirmed", "refuted", "mixed", "not run")
AIF = ("aic", "uaic", "maic-gp", "maic-vae")
MAIC = ("maic-gp", "maic-vae")

Results = Mapping[str, Mapping[str, Mapping[str, CellStats]]]


class Verdict(NamedTuple):
    """One claim's outcome.

    Attributes:
        claim: the claim's id (``C1`` ... ``C7``).
        text: the paper's claim, in words.
        outcome: one of :data:`OUTCOMES`.
        numbers: what decided it: ``"controller/experiment/phase"`` -> :class:`CellStats`,
            relative changes, ``compared`` controllers, or ``missing`` cells when not run.
        rule: the rule, as a sentence.
        parts: each part of the claim -> ``holds``, ``fails`` or ``undecided``.
    """

    claim: str
    text: str
    outcome: str
    numbers: dict[str, Any]
    rule: str
    parts: dict[str, str]


# -- comparisons -----------------------------------------------------------------------------


def _has_data(s: CellStats) -> bool:
    return s.n > 0 and bool(np.isfinite(s.mean))


def beats(a: CellStats, b: CellStats) -> bool:
    """A beats B: ``a.hi < b.lo`` (separated intervals), or A has data and B none.

    Args:
        a: cell A.
        b: cell B.

    Returns:
        Whether A's error is clearly lower.
    """
    if not _has_data(a):
        return False
    if not _has_data(b):
        return True
    return bool(a.hi < b.lo)


def lower(a: CellStats, b: CellStats) -> bool | None:
    """A lower than B: True if A beats B, False if B beats A, None (undecided) otherwise.

    Args:
        a: cell A.
        b: cell B.

    Returns:
        True, False or None.
    """
    if beats(a, b):
        return True
    if beats(b, a):
        return False
    return None


def rel_change(a: CellStats, ref: CellStats) -> float:
    """``(mean_A - mean_ref) / |mean_ref|`` (inf when the reference is 0 and A is not).

    Args:
        a: cell A.
        ref: the reference cell.

    Returns:
        The relative change of A's mean from the reference's.
    """
    if a.mean == ref.mean:
        return 0.0
    if ref.mean == 0:
        return float("inf")
    return float((a.mean - ref.mean) / abs(ref.mean))


def similar(a: CellStats, ref: CellStats, rel_tol: float = REL_TOL) -> bool:
    """A similar to the reference: ``|mean_A - mean_ref| / mean_ref <= rel_tol`` or the
    intervals overlap (``lo_A <= hi_ref and lo_ref <= hi_A``); False without data.

    Args:
        a: cell A.
        ref: the reference cell.
        rel_tol: the relative tolerance.

    Returns:
        Whether the two errors are alike.
    """
    if not (_has_data(a) and _has_data(ref)):
        return False
    overlap = a.lo <= ref.hi and ref.lo <= a.hi
    return bool(abs(rel_change(a, ref)) <= rel_tol or overlap)


def lowest(group: Iterable[CellStats], others: Iterable[CellStats]) -> bool | None:
    """Group G lowest among others O: True if some member of G beats every member of O,
    False if some member of O beats every member of G, None (undecided) otherwise.

    Args:
        group: G's cells.
        others: O's cells.

    Returns:
        True, False or None.
    """
    group, others = list(group), list(others)
    if any(all(beats(g, o) for o in others) for g in group):
        return True
    if any(all(beats(o, g) for g in group) for o in others):
        return False
    return None


def outcome(parts: Iterable[bool | None]) -> str:
    """``confirmed`` if every part holds, ``refuted`` if every part fails, else ``mixed``.

    Args:
        parts: each part's truth (None: undecided).

    Returns:
        The outcome; ``not run`` for no parts.
    """
    parts = list(parts)
    if not parts:
        return "not run"
    if all(p is True for p in parts):
        return "confirmed"
    if all(p is False for p in parts):
        return "refuted"
    return "mixed"


# -- claims ----------------------------------------------------------------------------------


def _cell(results: Results, c: str, e: str, p: str) -> CellStats | None:
    return results.get(c, {}).get(e, {}).get(p)


def _missing(
    results: Results, controllers: Sequence[str], experiments: Sequence[str], phases: Sequence[str]
) -> list[str]:
    return [
        f"{c}/{e}/{p}"
        for c in controllers
        for e in experiments
        for p in phases
        if _cell(results, c, e, p) is None
    ]


def _others(results: Results, exclude: Sequence[str], e: str, p: str) -> list[str]:
    return [c for c in CONTROLLERS if c not in exclude and _cell(results, c, e, p) is not None]


def _word(x: bool | None) -> str:
    return {True: "holds", False: "fails", None: "undecided"}[x]


def _not_run(claim: str, text: str, rule: str, missing: Sequence[str]) -> Verdict:
    return Verdict(claim, text, "not run", {"missing": list(missing)}, rule, {})


def _verdict(
    claim: str, text: str, rule: str, parts: dict[str, bool | None], numbers: dict
) -> Verdict:
    return Verdict(
        claim, text, outcome(parts.values()), numbers, rule, {k: _word(v) for k, v in parts.items()}
    )


def _lowest_parts(
    claim: str,
    text: str,
    rule: str,
    results: Results,
    specs: Sequence[tuple[str, Sequence[str], Sequence[str], str, str]],
) -> Verdict:
    """Parts of the form (name, group, excluded from the others, experiment, phase)."""
    missing = [m for _, g, _, e, p in specs for m in _missing(results, g, [e], [p])]
    if missing:
        return _not_run(claim, text, rule, missing)
    parts: dict[str, bool | None] = {}
    numbers: dict[str, Any] = {}
    for name, group, exclude, e, p in specs:
        others = _others(results, list(group) + list(exclude), e, p)
        if not others:
            return _not_run(claim, text, rule, [f"any controller but {list(group)}/{e}/{p}"])
        parts[name] = lowest(
            [_cell(results, c, e, p) for c in group], [_cell(results, c, e, p) for c in others]
        )
        for c in list(group) + others:
            numbers[f"{c}/{e}/{p}"] = _cell(results, c, e, p)
        numbers[f"compared ({name})"] = others
    return _verdict(claim, text, rule, parts, numbers)


_LOWEST_RULE = (
    "'X lowest' holds when X's interval upper bound is below the lower bound of every other "
    "Table 1 controller run, fails when another controller's upper bound is below X's lower "
    "bound, and is undecided otherwise"
)


def claim_c1(results: Results, **_: Any) -> Verdict:
    """C1: in the vanilla experiment MAIC-GP has the lowest full-run error, MAIC-VAE the
    second lowest (parts: maic-gp lowest of all; maic-vae lowest of all but maic-gp).

    Args:
        results: controller -> experiment -> phase ->
            :class:`~maic_jax.reproduce.statistics.CellStats` of the goal RMSE.
        **_: other options of :func:`all_verdicts`, ignored.

    Returns:
        The claim's :class:`Verdict` (``not run`` when a needed cell is missing).
    """
    return _lowest_parts(
        "C1",
        "Vanilla experiment, full run: MAIC-GP has the lowest goal error, MAIC-VAE the second.",
        f"Goal RMSE, vanilla, full phase. {_LOWEST_RULE}. Parts: maic-gp lowest of all; "
        "maic-vae lowest of all but maic-gp.",
        results,
        [
            ("maic-gp lowest", ["maic-gp"], [], "vanilla", "full"),
            ("maic-vae second", ["maic-vae"], ["maic-gp"], "vanilla", "full"),
        ],
    )


def claim_c2(results: Results, *, rel_tol: float = REL_TOL, **_: Any) -> Verdict:
    """C2: the AIF controllers' error does not change with the inertial change, while IC's
    and MPC's steady offsets grow.

    Args:
        results: controller -> experiment -> phase ->
            :class:`~maic_jax.reproduce.statistics.CellStats` of the goal RMSE.
        rel_tol: the relative change within which two errors are similar.
        **_: other options of :func:`all_verdicts`, ignored.

    Returns:
        The claim's :class:`Verdict` (``not run`` when a needed cell is missing).
    """
    text = (
        "Inertial change: the active-inference controllers' (AIC, uAIC, MAIC-GP, MAIC-VAE) "
        "error does not change, while IC's and MPC's offsets grow."
    )
    rule = (
        f"Goal RMSE. For each of {', '.join(AIF)}: its inertial full-run error is similar to "
        f"its vanilla one (relative change within {rel_tol:.0%}, or intervals overlapping). "
        "For ic and mpc: the steady-phase error in inertial is higher than in vanilla with "
        "separated intervals (lower: fails; overlapping: undecided)."
    )
    missing = _missing(results, AIF, ["vanilla", "inertial"], ["full"])
    missing += _missing(results, ["ic", "mpc"], ["vanilla", "inertial"], ["steady"])
    if missing:
        return _not_run("C2", text, rule, missing)
    parts: dict[str, bool | None] = {}
    numbers: dict[str, Any] = {}
    for c in AIF:
        van, ine = _paired(results, numbers, c, "full", ("vanilla", "inertial"))
        parts[f"{c} unchanged"] = similar(ine, van, rel_tol)
    for c in ("ic", "mpc"):
        van, ine = _paired(results, numbers, c, "steady", ("vanilla", "inertial"))
        parts[f"{c} offset grows"] = lower(van, ine)
    return _verdict("C2", text, rule, parts, numbers)


def _paired(
    results: Results, numbers: dict[str, Any], c: str, phase: str, experiments: tuple[str, str]
) -> tuple[CellStats, CellStats]:
    """Controller ``c``'s cells in a (reference, other) pair of experiments at ``phase``,
    recorded in ``numbers`` with their relative change."""
    ref, other = (_cell(results, c, e, phase) for e in experiments)
    numbers |= {f"{c}/{experiments[0]}/{phase}": ref, f"{c}/{experiments[1]}/{phase}": other}
    numbers[f"{c} {experiments[1]}/{experiments[0]} - 1"] = rel_change(other, ref)
    return ref, other


def claim_c3(results: Results, **_: Any) -> Verdict:
    """C3: a MAIC (GP or VAE) is the most accurate under the elastic constraint.

    Args:
        results: controller -> experiment -> phase ->
            :class:`~maic_jax.reproduce.statistics.CellStats` of the goal RMSE.
        **_: other options of :func:`all_verdicts`, ignored.

    Returns:
        The claim's :class:`Verdict` (``not run`` when a needed cell is missing).
    """
    return _lowest_parts(
        "C3",
        "Elastic constraint, full run: MAIC-GP or MAIC-VAE has the lowest goal error.",
        f"Goal RMSE, constraint, full phase. {_LOWEST_RULE}; X is the pair maic-gp, maic-vae "
        "(either one may be lowest; fails when another controller beats both).",
        results,
        [("a MAIC lowest", list(MAIC), [], "constraint", "full")],
    )


def recovers(
    human: CellStats,
    vanilla: CellStats,
    *,
    rel_tol: float = REL_TOL,
    bound: float = RECOVERY_BOUND,
) -> bool:
    """C4's recovery rule for one controller's steady-phase goal RMSE.

    Recovered iff no arm failed in the human experiment and its steady error is similar to
    the vanilla steady error (:func:`similar`) or at most ``bound`` rad.

    Args:
        human: steady-phase cell of the human experiment.
        vanilla: steady-phase cell of the vanilla experiment.
        rel_tol: tolerance of :func:`similar`.
        bound: absolute bound (rad).

    Returns:
        Whether the controller recovered from the pushes.
    """
    if human.n_failed > 0 or not _has_data(human):
        return False
    return similar(human, vanilla, rel_tol) or bool(human.mean <= bound)


def claim_c4(
    results: Results, *, rel_tol: float = REL_TOL, bound: float = RECOVERY_BOUND, **_: Any
) -> Verdict:
    """C4: every controller but MPC recovers from the pushes; MPC does not.

    Args:
        results: controller -> experiment -> phase ->
            :class:`~maic_jax.reproduce.statistics.CellStats` of the goal RMSE.
        rel_tol: the relative change within which two errors are similar.
        bound: a steady error (rad) at or below which a controller counts as recovered.
        **_: other options of :func:`all_verdicts`, ignored.

    Returns:
        The claim's :class:`Verdict` (``not run`` when a needed cell is missing).
    """
    text = "Human disturbances: every controller but MPC fully recovers from the pushes."
    rule = (
        "Steady-phase goal RMSE. A controller recovers when no arm failed in the human "
        f"experiment and its human steady error is similar to its vanilla steady error "
        f"(relative change within {rel_tol:.0%}, or intervals overlapping) or at most "
        f"{bound:g} rad. Parts: each of {', '.join(c for c in CONTROLLERS if c != 'mpc')} "
        "recovers; mpc does not."
    )
    missing = _missing(results, CONTROLLERS, ["vanilla", "human"], ["steady"])
    if missing:
        return _not_run("C4", text, rule, missing)
    parts: dict[str, bool | None] = {}
    numbers: dict[str, Any] = {}
    for c in CONTROLLERS:
        van, hum = _paired(results, numbers, c, "steady", ("vanilla", "human"))
        r = recovers(hum, van, rel_tol=rel_tol, bound=bound)
        parts["mpc does not recover" if c == "mpc" else f"{c} recovers"] = (
            not r if c == "mpc" else r
        )
    return _verdict("C4", text, rule, parts, numbers)


def claim_c5(results: Results, **_: Any) -> Verdict:
    """C5: MAIC (MAIC-VAE per the paper) rejects sensor noise best.

    Args:
        results: controller -> experiment -> phase ->
            :class:`~maic_jax.reproduce.statistics.CellStats` of the goal RMSE.
        **_: other options of :func:`all_verdicts`, ignored.

    Returns:
        The claim's :class:`Verdict` (``not run`` when a needed cell is missing).
    """
    return _lowest_parts(
        "C5",
        "Sensor noise, full run: MAIC rejects noise best, MAIC-VAE lowest.",
        f"Goal RMSE, noisy, full phase. {_LOWEST_RULE}. Parts: the pair maic-gp, maic-vae "
        "lowest (either one); maic-vae lowest of all.",
        results,
        [
            ("a MAIC lowest", list(MAIC), [], "noisy", "full"),
            ("maic-vae lowest", ["maic-vae"], [], "noisy", "full"),
        ],
    )


def claim_c6(results: Results, *, rel_tol: float = REL_TOL, **_: Any) -> Verdict:
    """C6: removing the extra sense leaves the accuracy almost unchanged.

    Args:
        results: controller -> experiment -> phase ->
            :class:`~maic_jax.reproduce.statistics.CellStats` of the goal RMSE.
        rel_tol: the relative change within which two errors are similar.
        **_: other options of :func:`all_verdicts`, ignored.

    Returns:
        The claim's :class:`Verdict` (``not run`` when a needed cell is missing).
    """
    text = "Ablation: removing the extra sense leaves the control accuracy almost unchanged."
    rule = (
        "Full-run goal RMSE. For each pair (maic-gp, maic-gp-ablated), (maic-vae, "
        "maic-vae-ablated) and each experiment where both were run (vanilla required): the "
        f"ablated error is similar to the full model's (relative change within {rel_tol:.0%}, "
        "or intervals overlapping)."
    )
    missing = _missing(results, [c for pair in ABLATIONS for c in pair], ["vanilla"], ["full"])
    if missing:
        return _not_run("C6", text, rule, missing)
    seen = {e for pair in ABLATIONS for c in pair for e in results.get(c, {})}
    experiments = [e for e in EXPERIMENTS if e in seen] + sorted(seen - set(EXPERIMENTS))
    parts: dict[str, bool | None] = {}
    numbers: dict[str, Any] = {}
    for model, ablated in ABLATIONS:
        for e in experiments:
            m, a = _cell(results, model, e, "full"), _cell(results, ablated, e, "full")
            if m is None or a is None:
                continue
            parts[f"{ablated} ~ {model} ({e})"] = similar(a, m, rel_tol)
            numbers |= {f"{model}/{e}/full": m, f"{ablated}/{e}/full": a}
            numbers[f"{ablated}/{model} - 1 ({e})"] = rel_change(a, m)
    return _verdict("C6", text, rule, parts, numbers)


def claim_c7(results: Results, **_: Any) -> Verdict:
    """C7: at steady state AIC is lowest in vanilla and human, uAIC in inertial.

    Args:
        results: controller -> experiment -> phase ->
            :class:`~maic_jax.reproduce.statistics.CellStats` of the goal RMSE.
        **_: other options of :func:`all_verdicts`, ignored.

    Returns:
        The claim's :class:`Verdict` (``not run`` when a needed cell is missing).
    """
    return _lowest_parts(
        "C7",
        "Steady state: AIC has the lowest error in the vanilla and human experiments, uAIC in "
        "the inertial one.",
        f"Goal RMSE, steady phase. {_LOWEST_RULE}. Parts: aic lowest in vanilla; aic lowest "
        "in human; uaic lowest in inertial.",
        results,
        [
            ("aic lowest (vanilla)", ["aic"], [], "vanilla", "steady"),
            ("aic lowest (human)", ["aic"], [], "human", "steady"),
            ("uaic lowest (inertial)", ["uaic"], [], "inertial", "steady"),
        ],
    )


CLAIMS: tuple[Callable[..., Verdict], ...] = (
    claim_c1,
    claim_c2,
    claim_c3,
    claim_c4,
    claim_c5,
    claim_c6,
    claim_c7,
)


def all_verdicts(
    results: Results, *, rel_tol: float = REL_TOL, bound: float = RECOVERY_BOUND
) -> list[Verdict]:
    """Every claim's verdict, C1 to C7.

    Args:
        results: ``results[controller][experiment][phase] -> CellStats`` of the goal RMSE.
        rel_tol: tolerance of "similar" (C2, C4, C6).
        bound: C4's absolute recovery bound (rad).

    Returns:
        The :class:`Verdict` of each claim.
    """
    return [f(results, rel_tol=rel_tol, bound=bound) for f in CLAIMS]


def results_from_summaries(
    summaries: Mapping[str, Mapping[str, Mapping[str, CellStats]]], metric: str = "goal_rmse"
) -> dict[str, dict[str, dict[str, CellStats]]]:
    """The verdicts' input from per-cell summaries.

    Args:
        summaries: ``summaries[controller][experiment]`` = a
            :func:`~maic_jax.reproduce.statistics.cell_summary` output.
        metric: the metric's prefix, ``f"{error}_{stat}"`` (phases appended).

    Returns:
        ``results[controller][experiment][phase] -> CellStats`` for the phases present.
    """
    out: dict[str, dict[str, dict[str, CellStats]]] = {}
    for c, per in summaries.items():
        for e, summ in per.items():
            cells = {
                p: summ[f"{metric}_{p}"]
                for p in ("full", "transient", "steady")
                if f"{metric}_{p}" in summ
            }
            if cells:
                out.setdefault(c, {})[e] = cells
    return out


def _fmt_value(v: Any) -> str:
    if isinstance(v, CellStats):
        if v.n == 0:
            return f"no data ({v.n_failed} failed)"
        s = f"{v.mean:.3E}"
        if v.lo != v.hi:
            s += f" [{v.lo:.3E}, {v.hi:.3E}]"
        s += f" (n={v.n}" + (f", {v.n_failed} failed)" if v.n_failed else ")")
        return s
    if isinstance(v, float):
        if not np.isfinite(v):
            return str(v)
        # a relative change; past +-1000 % the ratio reads better
        return f"{v:+.1%}" if abs(v) < 10 else f"{v:+.3g} (x{1 + v:.3g})"
    if isinstance(v, (list, tuple)):
        return ", ".join(map(str, v))
    return str(v)


def verdicts_markdown(verdicts: Sequence[Verdict]) -> str:
    """A summary table of the verdicts, then each claim's rule and deciding numbers.

    Args:
        verdicts: as from :func:`all_verdicts`.

    Returns:
        Markdown text.
    """
    lines = ["| claim | outcome | paper's claim | parts |", "|---|---|---|---|"]
    for v in verdicts:
        parts = "; ".join(f"{k}: {w}" for k, w in v.parts.items()) or "-"
        lines.append(f"| {v.claim} | {v.outcome} | {v.text} | {parts} |")
    lines.append("")
    for v in verdicts:
        lines += [f"**{v.claim}** ({v.outcome}). Rule: {v.rule}", ""]
        lines += [f"- {k}: {_fmt_value(x)}" for k, x in v.numbers.items()]
        lines.append("")
    return "\n".join(lines)
