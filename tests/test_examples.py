"""The tutorials in ``examples/`` run (in this process, on tiny horizons) and are on the site.

Each script's ``main(argv)`` is called with options for a short run: a compile plus a
hundred-odd ticks each, which keeps the file near a minute on a 2-core CPU.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SCRIPTS = sorted(p.stem for p in EXAMPLES.glob("*.py"))


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"examples_{name}", EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", SCRIPTS)
def test_example_is_documented_and_short(name):
    mod = _load(name)
    assert mod.__doc__ and "What you learn" in mod.__doc__, f"{name}: module docstring"
    assert len((EXAMPLES / f"{name}.py").read_text().splitlines()) <= 120
    pages = (ROOT / "docs" / "tutorials").glob("*.md")
    assert any(f'--8<-- "examples/{name}.py"' in p.read_text() for p in pages), (
        f"no docs/tutorials page includes examples/{name}.py"
    )


def test_run_and_plot(tmp_path):
    out = tmp_path / "goal_error.png"
    summary = _load("run_and_plot").main(["--duration", "0.1", "--arms", "1", "--out", str(out)])
    assert out.stat().st_size > 0
    assert summary["n_failed"] == 0 and math.isfinite(summary["goal_rmse_full"])


def test_new_sense():
    m = _load("new_sense").main(["--duration", "0.1", "--arms", "1"])
    assert m["n_failed"] == 0
    assert math.isfinite(m["goal_rmse_full"]) and math.isfinite(m["ee_mean_full"])


def test_gain_search_then_learned_precisions():
    out = _load("gain_search_then_learned_precisions").main(["--n", "2", "--duration", "0.1"])
    assert math.isfinite(out["search_loss"]) and math.isfinite(out["online_loss"])


def test_monte_carlo():
    out = _load("monte_carlo").main(["--n", "2", "--duration", "0.1", "--no-payload"])
    assert out["success_rate"] == 1.0 and math.isfinite(out["median_rmse"])


def test_export_and_loop(tmp_path):
    out = _load("export_and_loop").main(["--ticks", "200", "--out", str(tmp_path / "art")])
    assert (tmp_path / "art" / "metadata.json").is_file()
    assert math.isfinite(out["final_error"]) and out["p50_us"] > 0
