"""``maic reproduce``: cells, draws, resume, report (quick protocol cut at 3 s, 2 arms).

One module-scoped run of the must-show command serves most tests; the module's later runs
load their compiled rollouts from a private persistent compilation cache.
"""

import json
import time

import jax
import numpy as np
import pytest

from maic_jax import cli, experiments
from maic_jax import scenarios as scen
from maic_jax.reproduce import draws, report, run, statistics

DURATION = "3"  # s: past the quick protocol's transient (2.5 s), so every phase has samples
ARGS = ["--arms", "2", "--controllers", "aic,ic", "--scenarios", "vanilla,inertial", "--quick"]
ARGS += ["--duration", DURATION]
PHASES = ("full", "transient", "steady")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    from jax.experimental.compilation_cache import compilation_cache as cc

    names = (
        "jax_compilation_cache_dir",
        "jax_enable_compilation_cache",
        "jax_persistent_cache_min_compile_time_secs",
    )
    before = {n: getattr(jax.config, n) for n in names}
    mp = pytest.MonkeyPatch()
    mp.setenv("MAIC_JAX_CACHE", str(tmp_path_factory.mktemp("jax-cache")))
    mp.delenv("MAIC_JAX_NO_CACHE", raising=False)
    yield
    mp.undo()
    for n, v in before.items():
        jax.config.update(n, v)
    cc.reset_cache()


@pytest.fixture(scope="module")
def full_run(cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "run"
    assert cli.main(["reproduce", *ARGS, "--out", str(out)]) == 0
    return out


def _main(argv):
    """``maic`` with ``argv``: its exit status, also when argparse exits."""
    try:
        return cli.main(argv)
    except SystemExit as e:
        return e.code


def _cells(out):
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))}


def _without(doc, *keys):
    return {k: v for k, v in doc.items() if k not in keys}


# -- the must-show command -------------------------------------------------------------------


def test_command_writes_report_json_csv_and_figures(full_run):
    md = (full_run / "reproduction.md").read_text()
    assert "maic reproduce --arms 2 --controllers aic,ic --scenarios vanilla,inertial" in md
    assert "CPU" in md and "float64" in md
    for section in ("## Disturbance draws", "## Verdicts", "### vanilla", "### inertial"):
        assert section in md
    doc = json.loads((full_run / "reproduction.json").read_text())
    assert set(doc["cells"]) == {"aic", "ic"}
    assert set(doc["cells"]["aic"]) == {"vanilla", "inertial"}
    assert doc["config"]["n_arms"] == 2 and doc["config"]["quick"] is True
    rows = (full_run / "arms.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2 * 2 * 2  # header + controllers x experiments x arms
    assert "bottle_mass" in rows[0]
    pngs = sorted(p.name for p in full_run.glob("*.png"))
    assert pngs == [
        "repro_goal_error_inertial.png",
        "repro_goal_error_vanilla.png",
        "repro_verdicts.png",
    ]
    assert all((full_run / p).stat().st_size < 200_000 for p in pngs)


def test_every_cell_finite_or_counted_failed(full_run):
    cells = _cells(full_run)
    assert sorted(cells) == ["aic__inertial", "aic__vanilla", "ic__inertial", "ic__vanilla"]
    for doc in cells.values():
        failed = np.asarray(doc["arms"]["failed"], bool)
        assert failed.size == 2
        for p in PHASES:
            for stat in ("rmse", "std"):
                v = np.asarray(doc["arms"][f"goal_{stat}_{p}"], dtype=float)
                assert np.all(np.isfinite(v) | failed), (doc["controller"], doc["experiment"], p)
        assert len(doc["curve"]["t"]) == len(doc["curve"]["median"]) > 0


def test_every_claim_has_a_verdict_or_not_run(full_run):
    doc = json.loads((full_run / "reproduction.json").read_text())
    ran = {f"{c}/{e}" for c, per in doc["cells"].items() for e in per}
    assert [v["claim"] for v in doc["verdicts"]] == [f"C{i}" for i in range(1, 8)]
    for v in doc["verdicts"]:
        # aic and ic on vanilla and inertial decide no claim: each names a missing cell
        assert v["outcome"] == "not run"
        missing = {m.rsplit("/", 1)[0] for m in v["numbers"]["missing"]}
        assert missing and not missing & ran


def test_arm0_is_the_table_arm_and_other_arms_are_drawn(full_run):
    table = experiments.run_table(
        ["aic"], ["vanilla", "inertial"], quick=True, n_arms=1, duration_s=float(DURATION)
    )
    cells = _cells(full_run)
    for row in table.rows:
        arms = cells[f"aic__{row['scenario']}"]["arms"]
        assert arms["failed"][0] == row["failed"]
        for k in statistics.METRIC_NAMES:
            ours, theirs = arms[k][0], row[k]
            if theirs is None or not np.isfinite(theirs):
                assert ours is None
            else:
                assert ours == pytest.approx(theirs, rel=1e-9, abs=1e-15), (row["scenario"], k)
    # vanilla: deterministic, both arms alike; inertial: arm 1 has its own bottle
    van, ine = cells["aic__vanilla"]["arms"], cells["aic__inertial"]["arms"]
    assert van["goal_rmse_full"][1] == pytest.approx(van["goal_rmse_full"][0], rel=1e-12)
    assert ine["goal_rmse_full"][1] != pytest.approx(ine["goal_rmse_full"][0], rel=1e-6)
    b = cells["ic__inertial"]["draws"]
    assert b["bottle_mass"][0] == pytest.approx(scen.Bottle().bottle_mass)
    assert b == cells["aic__inertial"]["draws"]  # common random numbers


def test_resumed_run_equals_uninterrupted(full_run, tmp_path):
    out = tmp_path / "resumed"
    limited = [a if a != "aic,ic" else "aic" for a in ARGS]  # the first run: aic's cells only
    assert cli.main(["reproduce", *limited, "--out", str(out)]) == 0
    assert sorted(_cells(out)) == ["aic__inertial", "aic__vanilla"]
    assert cli.main(["reproduce", *ARGS, "--out", str(out)]) == 0
    a = json.loads((full_run / "reproduction.json").read_text())
    b = json.loads((out / "reproduction.json").read_text())
    assert b["run"]["cells_resumed"] == ["aic/inertial", "aic/vanilla"]
    assert _without(a, "run") == _without(b, "run")
    ca, cb = _cells(full_run), _cells(out)
    assert {k: _without(v, "seconds") for k, v in ca.items()} == {
        k: _without(v, "seconds") for k, v in cb.items()
    }
    assert not list((out / "cells").glob(".*"))  # no temporary files left
    # a third run has nothing to do
    t0 = time.perf_counter()
    assert cli.main(["reproduce", *ARGS, "--out", str(out)]) == 0
    assert json.loads((out / "reproduction.json").read_text())["run"]["cells_run"] == []
    assert time.perf_counter() - t0 < 30


def test_a_cell_of_other_controller_parameters_is_not_resumed(full_run):
    from maic_jax import controllers
    from maic_jax.reproduce import run

    cfg = json.loads((full_run / "config.json").read_text())
    fp = {c: run.params_fingerprint(run.controller_params(c)) for c in ("aic", "ic")}
    assert fp["aic"] != fp["ic"]
    assert _cells(full_run)["aic__vanilla"]["params_fingerprint"] == fp["aic"]
    exps = ("vanilla", "inertial")
    assert len(run._load_cells(full_run, ["aic", "ic"], exps, cfg["hash"], fp)) == 4
    # another gain (as another preset or MVAE checkpoint would be) reruns aic's cells only
    other = controllers.aic.default_params()._replace(k_a=controllers.aic.default_params().k_a + 1)
    fp2 = {**fp, "aic": run.params_fingerprint(other)}
    assert sorted(run._load_cells(full_run, ["aic", "ic"], exps, cfg["hash"], fp2)) == [
        ("ic", "inertial"),
        ("ic", "vanilla"),
    ]


def test_another_configuration_in_the_folder_is_refused(full_run, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in (full_run / "cells").iterdir()}
    t0 = time.perf_counter()
    assert cli.main(["reproduce", *ARGS, "--seed", "1", "--out", str(full_run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("maic: error:") and "--fresh" in err[0]
    assert time.perf_counter() - t0 < 10
    assert {p.name: p.stat().st_mtime_ns for p in (full_run / "cells").iterdir()} == before


# -- bad inputs ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--arms", "0"], "--arms"),
        (["--arms", "two"], "integer"),
        (["--controllers", "aic,nope"], "unknown controller 'nope'"),
        (["--scenarios", "vanilla,space"], "unknown experiment 'space'"),
        (["--duration", "-1"], "duration"),
        (["--seed", "-1"], "--seed"),
        (["--workers", "0"], "--workers"),
        (["--autotune", "maybe"], "--autotune"),
        (["--combine", "maybe"], "--combine"),
    ],
)
def test_bad_input_gives_one_line_before_work(extra, words, tmp_path, capsys):
    out = tmp_path / "out"
    t0 = time.perf_counter()
    rc = _main(["reproduce", "--controllers", "aic", "--out", str(out), *extra])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and words in err[0], err
    assert time.perf_counter() - t0 < 10
    assert not (out / "config.json").exists()


def test_unwritable_out_gives_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["reproduce", "--arms", "1", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not writable" in err[0]


# -- pieces without rollouts -----------------------------------------------------------------


@pytest.fixture(scope="module")
def plants():
    return {name: scen.build_plant(scen.get(name)) for name in ("vanilla", "inertial")}


def test_draws_arm0_nominal_prefix_stable_and_in_range(plants):
    r = draws.DrawRanges()
    for name in ("inertial", "constraint", "human"):
        sc = scen.get(name)
        plant = plants["inertial" if name == "inertial" else "vanilla"]
        dtype = plant.model.opt.timestep.dtype
        big = draws.draw_arms(sc, plant, 3, 3)
        d_keys, a_keys = draws.arm_keys(sc, 1, 3)
        nominal = scen.sample_disturbance(sc, plant, d_keys[0], dtype)
        for got, want in zip(big.dist, nominal, strict=True):
            np.testing.assert_array_equal(np.asarray(got)[0], np.asarray(want))
        np.testing.assert_array_equal(big.keys[0], a_keys[0])
        for k, v in big.values.items():
            if hasattr(r, k):
                assert np.all((getattr(r, k)[0] <= v[1:]) & (v[1:] <= getattr(r, k)[1])), k
        if name == "inertial":
            m = plant.model
            np.testing.assert_array_equal(big.model.body_mass[0], m.body_mass)
            np.testing.assert_array_equal(big.model.body_inertia[0], m.body_inertia)
            assert not np.array_equal(big.model.body_mass[1], m.body_mass)
        if name == "constraint":
            assert len(set(np.asarray(big.dist.band_k).tolist())) == 3
        if name == "human":  # arm i does not depend on N
            small = draws.draw_arms(sc, plant, 2, 3)
            for got, want in zip(big.dist, small.dist, strict=True):
                np.testing.assert_array_equal(np.asarray(got)[:2], np.asarray(want))
    keys = draws.arm_keys(scen.get("noisy"), 4, 3)[1]  # noisy: a fresh noise stream per arm
    assert len({tuple(np.asarray(k).tolist()) for k in keys}) == 4
    with pytest.raises(ValueError, match="band_stiffness"):
        draws.check_ranges(draws.DrawRanges(band_stiffness=(2.0, 1.0)))


def _fake_cells(n=4, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 80.0, 50)
    cells = {}
    for c in run.DEFAULT_CONTROLLERS:
        for e in run.DEFAULT_EXPERIMENTS:
            arms = {k: rng.uniform(1e-3, 1e-2, n) for k in statistics.METRIC_NAMES}
            arms["failed"] = np.arange(n) == (n - 1 if (c, e) == ("mpc", "human") else n)
            curve = {"t": t, "q25": np.exp(-t), "median": 2 * np.exp(-t), "q75": 3 * np.exp(-t)}
            cells.setdefault(c, {})[e] = run.Cell(c, e, arms, {}, curve, (e,), {})
    return cells


def test_report_of_all_cells_decides_every_claim(tmp_path):
    cells = _fake_cells()
    analysis = report.analyse(cells)
    assert all(v.outcome != "not run" for v in analysis.verdicts)
    r = analysis.rankings["vanilla"]["full"]
    assert sorted(r.ours) == sorted(run.DEFAULT_CONTROLLERS)  # the ablations too (Table 2)
    assert -1.0 <= r.tau <= 1.0
    assert len(analysis.rankings["noisy"]["steady"].ours) == 6
    assert analysis.facts["paper_rmse_below_std"]["table1"]["of"] == 90
    config = run.run_config(
        n_arms=4, seed=0, quick=False, duration_s=None, ranges=draws.DrawRanges()
    )
    info = dict(command="maic reproduce", device="cpu", wall_s=1.0, cells_run=[],
                cells_resumed=[], date="today")  # fmt: skip
    files = report.write_all(
        tmp_path, config=config, config_hash="x", cells=cells, analysis=analysis, run=info,
        docs=tmp_path / "docs",
    )  # fmt: skip
    assert len([f for f in files if f.suffix == ".png" and f.parent == tmp_path]) == 6
    md = (tmp_path / "docs" / "reproduction.md").read_text()
    assert "](img/repro_verdicts.png)" in md and (tmp_path / "docs/img/repro_verdicts.png").exists()
    assert "mpc/human (1 of 4)" in md  # failures stated
    assert "1 / 4" in md
    doc = json.loads((tmp_path / "reproduction.json").read_text())
    assert doc["cells"]["mpc"]["human"]["n_failed"] == 1
    assert len((tmp_path / "arms.csv").read_text().strip().splitlines()) == 1 + 8 * 5 * 4
