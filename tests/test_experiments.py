"""run_table's job pool: the table does not depend on the number of workers or on the order
in which jobs finish, and image controllers start first. The rollouts are replaced by fakes
that finish in an order unlike the job order (building and running real rollouts is
covered by the CLI and benchmark tests; here only the scheduling is under test)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from maic_jax import experiments

CONTROLLERS = ["ic", "aic", "maic-vae"]
SCENARIOS = ["vanilla", "inertial", "noisy"]


@pytest.fixture
def fake_rollouts(monkeypatch):
    started: list[str] = []
    lock = threading.Lock()

    def prepare_group(ctrl, params, scs, *, n_arms, seed, duration_s, log=True):
        with lock:
            started.append(ctrl.name)
        lowered = SimpleNamespace(compile=lambda: None)
        return SimpleNamespace(controller=ctrl, scenarios=tuple(scs), lowered=lowered)

    def finish_group(prep, compiled):
        # the first jobs sleep longest, so jobs finish out of order
        time.sleep(0.05 * (len(CONTROLLERS) - CONTROLLERS.index(prep.controller.name)))
        out = {}
        for sc in prep.scenarios:
            v = CONTROLLERS.index(prep.controller.name) + 0.1 * SCENARIOS.index(sc.name)
            per_arm = {"failed": np.zeros(1, bool), "goal_rmse_full": np.array([v])}
            q, t = np.full((1, 3, 7), v), np.zeros((1, 3))
            logs = {"q": q, "goal": np.zeros((1, 3), int), "t": t}
            out[sc.name] = (per_arm, logs, None)
        return out

    monkeypatch.setattr(experiments, "prepare_group", prepare_group)
    monkeypatch.setattr(experiments, "finish_group", finish_group)
    return started


def test_table_does_not_depend_on_workers(fake_rollouts):
    one = experiments.run_table(CONTROLLERS, SCENARIOS, workers=1)
    fake_rollouts.clear()
    three = experiments.run_table(CONTROLLERS, SCENARIOS, workers=3)
    assert fake_rollouts[0] == "maic-vae"  # the image controller's jobs start first
    assert one.results == three.results
    assert list(three.results) == CONTROLLERS
    assert list(three.results["aic"]) == SCENARIOS  # the order asked for
    assert one.rows == three.rows
    # rows: per controller, the scenarios of one plant structure, then the bottle's
    by_group = ["vanilla", "noisy", "inertial"]
    assert [(r["controller"], r["scenario"]) for r in three.rows] == [
        (c, s) for c in CONTROLLERS for s in by_group
    ]
    assert three.results["aic"]["noisy"]["goal_rmse_full"] == pytest.approx(1.2)
    for s in SCENARIOS:
        for c in CONTROLLERS:
            np.testing.assert_array_equal(one.curves[s][c][1], three.curves[s][c][1])


def test_bad_workers_is_refused():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        experiments.run_table(["ic"], ["vanilla"], workers=0)
