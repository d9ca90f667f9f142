"""The ``maic`` CLI: outputs, one-line errors, nothing half-written."""

import json

import pytest

from maic_jax import cli


def _run(capsys, *argv):
    with pytest.raises(SystemExit) as e:
        raise SystemExit(cli.main(list(argv)))
    err = capsys.readouterr().err.strip().splitlines()
    return e.value.code, err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", "--controller", "nope", "--scenario", "vanilla"], "unknown controller"),
        (["run", "--controller", "ic", "--scenario", "nope"], "unknown scenario"),
        (["run", "--controller", "ic", "--scenario", "vanilla", "--goal", "0,1"], "shape"),
        (
            ["run", "--controller", "ic", "--scenario", "vanilla", "--goal", "nan,0,0,-1,0,1,0"],
            "NaN",
        ),  # fmt: skip
        (["run", "--controller", "ic", "--scenario", "vanilla", "--duration", "-1"], "positive"),
        (["table", "--controllers", "ic,zzz"], "unknown controller"),
    ],
)
def test_bad_input_gives_one_error_line(capsys, tmp_path, argv, needle):
    out = tmp_path / "out"
    code, err = _run(capsys, *argv, "--out", str(out))
    assert code == 2
    assert len(err) == 1 and needle in err[0] and err[0].startswith("maic")
    assert not out.exists() or not any(out.iterdir())


def test_unwritable_output_directory(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = _run(capsys, "run", "--controller", "ic", "--scenario", "vanilla",
                     "--out", str(blocker / "sub"))  # fmt: skip
    assert code == 2 and len(err) == 1 and "not writable" in err[0]


def test_run_writes_metrics_csv_table_and_plot(capsys, tmp_path):
    out = tmp_path / "run"
    code = cli.main(["run", "--controller", "ic", "--scenario", "vanilla", "--quick",
                     "--duration", "1.0", "--out", str(out)])  # fmt: skip
    assert code == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["goal_error_vanilla.png", "metrics.csv", "metrics.json", "table.md"]
    m = json.loads((out / "metrics.json").read_text())
    r = m["results"]["ic"]["vanilla"]
    assert r["n_arms"] == 1 and r["n_failed"] == 0
    # goal 1 is 0.2-0.3 rad from home: after 1 s the error is still large but finite
    assert 0.01 < r["goal_rmse_full"] < 0.5
    assert "| full | ic |" in (out / "table.md").read_text()


def test_every_command_has_help(capsys):
    for argv in (["--help"], ["run", "--help"], ["table", "--help"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 0
        assert "usage" in capsys.readouterr().out
