"""The reproduction statistics: bootstrap intervals, rankings, the paper's tables as data and
the claim verdicts (numpy only, no rollouts)."""

import math

import numpy as np
import pytest

from maic_jax.reproduce import paper, statistics, verdicts
from maic_jax.reproduce.statistics import CellStats

# -- bootstrap ---------------------------------------------------------------------------------


@pytest.mark.parametrize("level, lo, hi", [(0.95, 0.88, 0.99), (0.5, 0.35, 0.65)])
def test_bootstrap_coverage_near_nominal(level, lo, hi):
    rng = np.random.default_rng(123)
    mu, sigma, n, reps = 1.5, 2.0, 30, 200
    hits = 0
    for r in range(reps):
        x = rng.normal(mu, sigma, n)
        est, a, b = statistics.bootstrap_ci(x, level=level, seed=r)
        assert a <= est <= b
        hits += a <= mu <= b
    assert lo <= hits / reps <= hi


def test_bootstrap_excludes_nan_and_edge_sizes():
    x = np.array([1.0, 2.0, 4.0, 8.0])
    with_nan = np.array([np.nan, 1.0, 2.0, np.inf, 4.0, np.nan, 8.0])
    assert statistics.bootstrap_ci(with_nan) == statistics.bootstrap_ci(x)
    assert statistics.bootstrap_ci(x)[0] == pytest.approx(3.75)
    assert statistics.bootstrap_ci(np.array([np.nan, 0.3])) == (0.3, 0.3, 0.3)
    assert all(math.isnan(v) for v in statistics.bootstrap_ci(np.array([np.nan])))
    assert all(math.isnan(v) for v in statistics.bootstrap_ci(np.array([])))
    # same seed, same interval; a statistic without ``axis`` gives the vectorised result
    assert statistics.bootstrap_ci(x, seed=4) == statistics.bootstrap_ci(x, seed=4)
    med = statistics.bootstrap_ci(x, stat=np.median, seed=2)
    assert statistics.bootstrap_ci(x, stat=lambda a: float(np.median(a)), seed=2) == med


def test_cell_summary_excludes_failed_arms():
    failed = np.array([False, True, False, False, True])
    per_arm = {
        "goal_rmse_full": np.array([1.0, 100.0, 2.0, 3.0, np.nan]),
        "perception_rmse_full": np.full(5, np.nan),  # a controller without this error
        "failed": failed,
    }
    s = statistics.cell_summary(per_arm)
    assert list(s) == ["goal_rmse_full", "perception_rmse_full"]
    g = s["goal_rmse_full"]
    assert (g.mean, g.n, g.n_failed) == (2.0, 3, 2)
    assert g.lo < 2.0 < g.hi <= 3.0
    p = s["perception_rmse_full"]
    assert p.n == 0 and p.n_failed == 2 and math.isnan(p.mean)
    # an explicit ``failed`` overrides the key
    assert statistics.cell_summary(per_arm, np.zeros(5, bool))["goal_rmse_full"].n == 4


def test_metric_names_match_arm_metrics():
    from maic_jax import metrics, rollout

    names = tuple(
        f"{e}_{s}_{p}" for e in rollout.ERRORS for s in metrics.STATS[e] for p in rollout.PHASES
    )
    assert statistics.METRIC_NAMES == names
    assert paper.PHASES == rollout.PHASES


# -- rankings ----------------------------------------------------------------------------------


def test_rank_ascending_nan_last_stable():
    assert statistics.rank({"a": 3.0, "b": float("nan"), "c": 1.0, "d": 3.0, "e": None}) == [
        "c",
        "a",
        "d",
        "b",
        "e",
    ]


def test_kendall_tau():
    order = ["ic", "aic", "uaic", "maic-gp", "maic-vae", "mpc"]
    assert statistics.kendall_tau(order, order) == pytest.approx(1.0)
    assert statistics.kendall_tau(order, order[::-1]) == pytest.approx(-1.0)
    # one adjacent swap among four items: (5 - 1) / 6
    assert statistics.kendall_tau(list("abcd"), list("bacd")) == pytest.approx(4 / 6)
    # only the common items count
    assert statistics.kendall_tau(list("abcx"), list("yabc")) == pytest.approx(1.0)
    assert math.isnan(statistics.kendall_tau(list("ab"), list("bc")))


# -- the paper's tables ------------------------------------------------------------------------


def test_paper_table1_complete_and_spot_values():
    t = paper.load_paper_tables()
    for c in paper.CONTROLLERS:
        for e in paper.EXPERIMENTS:
            for p in paper.PHASES:
                rmse, std = paper.table1(c, e, p)
                assert np.isfinite([rmse, std]).all() and rmse > 0 and std > 0, (c, e, p)
    assert len(t.table1) == 6 * 5 * 3
    # row "Full Experiment / MAIC-GP", column "Vanilla Experiment": 3.09E-03, 1.71E-02
    assert paper.table1("maic-gp", "vanilla", "full") == (3.09e-3, 1.71e-2)
    # row "Steady-state / uAIC", column "Human disturbances Exp": 3.201E-05, 3.32E-05
    assert paper.table1("uaic", "human", "steady") == (3.201e-5, 3.32e-5)
    # row "Transient / MPC", column "Inertial Experiment": 7.04E-02, 2.47E-02
    assert paper.table1("mpc", "inertial", "transient") == (7.04e-2, 2.47e-2)
    cell = t.table1[("uaic", "human", "steady")]
    assert (cell.row, cell.column, cell.table) == (
        "Steady-state / uAIC",
        "Human disturbances Exp",
        "tab:comparison_exp",
    )
    assert t.names["controllers"]["uAIC"] == "uaic"
    assert t.names["experiments"]["Human disturbances Exp"] == "human"
    assert t.names["phases"]["Steady-state"] == "steady"
    assert "tab:comparison_exp" in t.sources["table1"]


def test_paper_table2():
    # row "Full Experiment / MAIC-GP-ablated": 4.04E-03, 4.84E-03
    assert paper.table2("maic-gp-ablated") == (4.04e-3, 4.84e-3)
    assert paper.table2("maic-vae-ablated") == (3.21e-3, 1.36e-2)
    for model, _ in paper.ABLATIONS:  # the full models' rows repeat Table 1's vanilla cells
        assert paper.table2(model) == paper.table1(model, "vanilla", "full")
    with pytest.raises(KeyError):
        paper.table2("maic-gp", "noisy")


def test_paper_marks_match_the_numbers_but_one():
    t = paper.load_paper_tables().table1
    mismatched = []
    for e in paper.EXPERIMENTS:
        for p in paper.PHASES:
            order = paper.paper_ranking(e, p)
            marks = {t[(c, e, p)].mark: c for c in paper.CONTROLLERS if t[(c, e, p)].mark}
            if marks != {"first": order[0], "second": order[1]}:
                mismatched.append((e, p))
    # human / full: MAIC-VAE (3.62E-03) is marked second, uAIC's 3.32E-03 is lower
    assert mismatched == [("human", "full")]
    assert paper.paper_ranking("vanilla") == ["maic-gp", "maic-vae", "uaic", "aic", "ic", "mpc"]
    assert paper.paper_ranking("vanilla", metric="std")[0] == "aic"


def test_verdicts_on_the_papers_own_numbers():
    v = {x.claim: x.outcome for x in verdicts.all_verdicts(paper.paper_results())}
    assert v == {
        "C1": "confirmed",
        "C2": "mixed",  # AIC's full-run error grows 79 % with the inertial change
        "C3": "confirmed",
        "C4": "confirmed",
        "C5": "confirmed",
        "C6": "mixed",  # MAIC-GP-ablated is 31 % above MAIC-GP
        "C7": "confirmed",
    }
    md = verdicts.verdicts_markdown(verdicts.all_verdicts(paper.paper_results()))
    assert "| C6 | mixed |" in md and "+30.7%" in md


# -- verdict rules on synthetic cells ----------------------------------------------------------

ALL = paper.CONTROLLERS + tuple(a for _, a in paper.ABLATIONS)


def _grid(default: float = 5.0, h: float = 0.05) -> dict:
    return {
        c: {e: {p: CellStats(default, default - h, default + h, 30, 0) for p in paper.PHASES}
            for e in paper.EXPERIMENTS}
        for c in ALL
    }  # fmt: skip


def _set(r: dict, c: str, e: str, p: str, m: float, h: float = 0.05, n_failed: int = 0):
    r[c][e][p] = CellStats(m, m - h, m + h, 30, n_failed)


def _all_overlap() -> dict:
    r = _grid(h=0.5)
    for i, c in enumerate(ALL):
        for e in paper.EXPERIMENTS:
            for p in paper.PHASES:
                _set(r, c, e, p, 1.0 + 0.01 * i, h=0.5)
    return r


def _c1(case):
    if case == "overlap":
        return _all_overlap()
    r = _grid()
    if case == "win":
        _set(r, "maic-gp", "vanilla", "full", 1.0)
        _set(r, "maic-vae", "vanilla", "full", 2.0)
    else:
        _set(r, "aic", "vanilla", "full", 1.0)
    return r


def _c2(case):
    r = _grid()
    h = 0.5 if case == "overlap" else 0.05
    for c in verdicts.AIF:
        _set(r, c, "vanilla", "full", 1.0, h)
        _set(r, c, "inertial", "full", {"win": 1.0, "loss": 3.0, "overlap": 1.5}[case], h)
    for c in ("ic", "mpc"):
        _set(r, c, "vanilla", "steady", 1.0, h)
        _set(r, c, "inertial", "steady", {"win": 3.0, "loss": 0.3, "overlap": 1.2}[case], h)
    return r


def _lowest_case(case, winners, cells):
    if case == "overlap":
        return _all_overlap()
    r = _grid()
    for e, p in cells:
        for c, m in winners:
            _set(r, c if case == "win" else "ic", e, p, m)
    return r


def _c4(case):
    r = _grid()
    for c in paper.CONTROLLERS:
        van, hum, h = {
            ("win", False): (1e-3, 1e-3, 1e-4),
            ("win", True): (0.05, 0.5, 0.01),
            ("loss", False): (1e-3, 0.5, 1e-4),
            ("loss", True): (0.05, 0.05, 0.01),
            ("overlap", False): (0.3, 0.5, 0.3),
            ("overlap", True): (0.3, 0.5, 0.3),
        }[(case, c == "mpc")]
        _set(r, c, "vanilla", "steady", van, h)
        _set(r, c, "human", "steady", hum, h)
    return r


def _c6(case):
    r = _grid()
    h = 0.5 if case == "overlap" else 0.05
    for model, ablated in paper.ABLATIONS:
        for e in paper.EXPERIMENTS:
            _set(r, model, e, "full", 1.0, h)
            _set(r, ablated, e, "full", {"win": 1.02, "loss": 3.0, "overlap": 1.5}[case], h)
    return r


def _c7(case):
    if case == "overlap":
        return _all_overlap()
    r = _grid()
    who = (lambda c: c) if case == "win" else (lambda c: "ic")
    _set(r, who("aic"), "vanilla", "steady", 1.0)
    _set(r, who("aic"), "human", "steady", 1.0)
    _set(r, who("uaic"), "inertial", "steady", 1.0)
    return r


CASES = {
    # claim: (results builder, outcome with overlapping intervals, a controller it needs)
    "C1": (_c1, "mixed", "maic-vae"),
    "C2": (_c2, "mixed", "mpc"),
    "C3": (
        lambda k: _lowest_case(k, [("maic-gp", 1.0)], [("constraint", "full")]),
        "mixed",
        "maic-gp",
    ),
    "C4": (_c4, "mixed", "ic"),
    "C5": (
        lambda k: _lowest_case(k, [("maic-vae", 1.0)], [("noisy", "full")]),
        "mixed",
        "maic-vae",
    ),
    "C6": (_c6, "confirmed", "maic-gp-ablated"),
    "C7": (_c7, "mixed", "uaic"),
}


def _verdict(claim, results):
    (v,) = [x for x in verdicts.all_verdicts(results) if x.claim == claim]
    return v


@pytest.mark.parametrize("claim", sorted(CASES))
def test_verdict_rules(claim):
    build, overlap_outcome, needed = CASES[claim]
    win = _verdict(claim, build("win"))
    assert win.outcome == "confirmed", win
    assert set(win.parts.values()) == {"holds"}
    loss = _verdict(claim, build("loss"))
    assert loss.outcome == "refuted", loss
    assert set(loss.parts.values()) == {"fails"}
    assert _verdict(claim, build("overlap")).outcome == overlap_outcome
    missing = build("win")
    del missing[needed]
    v = _verdict(claim, missing)
    assert v.outcome == "not run" and any(m.startswith(f"{needed}/") for m in v.numbers["missing"])
    assert v.claim in verdicts.verdicts_markdown([win, loss, v])


def test_verdict_edge_rules():
    a = CellStats(1.0, 0.9, 1.1, 30, 0)
    b = CellStats(1.05, 0.95, 1.15, 30, 0)
    failed = CellStats(float("nan"), float("nan"), float("nan"), 0, 30)
    assert verdicts.lower(a, b) is None and verdicts.similar(a, b)
    assert verdicts.beats(a, failed) and not verdicts.beats(failed, a)
    assert not verdicts.similar(failed, a)
    # separated intervals but within 10 %: similar; beyond 10 %: not
    c = CellStats(1.08, 1.07, 1.09, 30, 0)
    d = CellStats(1.0, 0.99, 1.01, 30, 0)
    assert verdicts.beats(d, c) and verdicts.similar(c, d)
    assert not verdicts.similar(CellStats(1.2, 1.19, 1.21, 30, 0), d)
    # C4: a failed arm in the human experiment is no recovery, however small the error
    ok = CellStats(1e-4, 1e-4, 1e-4, 29, 0)
    assert verdicts.recovers(ok, ok) and not verdicts.recovers(ok._replace(n_failed=1), ok)
    assert verdicts.outcome([True, None]) == "mixed" and verdicts.outcome([]) == "not run"
    # a missing experiment is "not run" too
    r = _c4("win")
    for c in r:
        del r[c]["human"]
    assert _verdict("C4", r).outcome == "not run"


def test_results_from_summaries():
    per_arm = {"goal_rmse_full": np.array([1.0, 2.0]), "goal_rmse_steady": np.array([0.1, 0.3])}
    summ = {"aic": {"vanilla": statistics.cell_summary(per_arm)}}
    res = verdicts.results_from_summaries(summ)
    assert set(res["aic"]["vanilla"]) == {"full", "steady"}
    assert res["aic"]["vanilla"]["steady"].mean == pytest.approx(0.2)
