"""Sweeps: search spaces, chunked resumable CSVs, sharding, several processes, failure
masking, params files and the gradient of the closed-loop loss.

Rollout-based tests share one compiled runner (AIC, 20 ticks of the vanilla protocol);
the sharded run (2 forced host devices) is a subprocess started at fixture time so that
its compilation overlaps the in-process one.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import precision, sweep
from maic_jax import search_space as ss

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
DURATION = 0.02  # s: 20 control ticks
N_TRIALS, CHUNK = 6, 2
OPT = np.array([3.0, 0.2])  # optimum of the synthetic objective (a grid point below)
# 5 x 5 log grid: var_q in {1, 3, 9, 27, 81}, var_dq in 0.2 * {1/27, 1/9, 1/3, 1, 3}
SYN_SPACE = (ss.Dim("var_q", 1.0, 81.0), ss.Dim("var_dq", 0.2 / 27, 0.6))
N_SYN = 25


def _worker(code: str, devices: int = 1, **env) -> subprocess.Popen:
    e = dict(os.environ)
    e["XLA_FLAGS"] = (
        f"--xla_force_host_platform_device_count={devices} --xla_cpu_use_fusion_emitters=false"
    )
    e.update({k: str(v) for k, v in env.items()})
    src = f"import sys; sys.path.insert(0, {str(TESTS)!r}); import test_sweeps as t; {code}"
    return subprocess.Popen(
        [sys.executable, "-c", src],
        cwd=ROOT,
        env=e,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait(p: subprocess.Popen, timeout: float = 400) -> str:
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err[-3000:]
    return out


# ---------------------------------------------------------------------------------------
# a synthetic objective through the same sharded path (cheap: no MJX)


def synthetic_values() -> np.ndarray:
    """The grid; its point (1, 3) is OPT (up to rounding), off the centre."""
    return ss.from_unit(SYN_SPACE, ss.points(SYN_SPACE, "grid", N_SYN))


def synthetic_eval(ids: np.ndarray, values: np.ndarray, sleep: float = 0.0) -> dict:
    """L(v) = sum_j (log v_j - log OPT_j)^2, computed sharded over all devices."""
    mesh = sweep.device_mesh()
    x = sweep.put_batch(values[ids], mesh, sweep.padded(len(ids), mesh.size))
    loss = jax.jit(lambda x: jnp.sum((jnp.log(x) - jnp.log(jnp.asarray(OPT))) ** 2, axis=1))(x)
    loss = sweep.fetch(loss)[: len(ids)]
    time.sleep(sleep)
    return {
        "var_q": values[ids, 0],
        "var_dq": values[ids, 1],
        "loss": loss,
        "failed": ~np.isfinite(loss),
    }


def synthetic_sweep(path: str, chunk: int = 5, sleep: float = 0.0, distributed: bool = False):
    if distributed:
        assert sweep.init_distributed()
        assert jax.process_count() == 2
    precision.configure()
    values = synthetic_values()
    return sweep.run_chunked(
        path,
        len(values),
        chunk,
        lambda ids: synthetic_eval(ids, values, sleep),
        {"kind": "synthetic"},
        progress=False,
    )


def test_grid_search_finds_known_optimum(tmp_path):
    table = synthetic_sweep(str(tmp_path / "s.csv"))
    i = sweep.best_trial(table)
    np.testing.assert_allclose([table["var_q"][i], table["var_dq"][i]], OPT, rtol=1e-9)
    assert table["loss"][i] < 1e-20
    assert list(table["trial"]) == list(range(N_SYN))


def test_points_methods_deterministic_in_box():
    space = ss.SPACES["aic"]
    for method in ("random", "sobol", "halton", "grid"):
        u1, u2 = ss.points(space, method, 64, 3), ss.points(space, method, 64, 3)
        np.testing.assert_array_equal(u1, u2)
        v = ss.from_unit(space, u1)
        lo, hi = np.array([d.low for d in space]), np.array([d.high for d in space])
        assert np.all(v >= lo * (1 - 1e-12)) and np.all(v <= hi * (1 + 1e-12))
    assert ss.points(space, "grid", 64).shape == (64, 6)  # 2^6


def test_killed_sweep_resumes_to_same_csv(tmp_path):
    """SIGKILL a running sweep after its first chunks, resume it, compare with one run."""
    ref = tmp_path / "ref.csv"
    synthetic_sweep(str(ref))
    path = tmp_path / "killed.csv"
    p = _worker(f"t.synthetic_sweep({str(path)!r}, sleep=0.4)")
    deadline = time.time() + 120
    while time.time() < deadline:
        if path.exists() and path.read_text().count("\n") >= 3 or p.poll() is not None:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    n_rows = path.read_text().count("\n") - 1
    assert 0 < n_rows < N_SYN, "the sweep was not stopped part-way"
    with open(path, "a") as f:  # as if killed in the middle of a write
        f.write("17,0.1,0.")
    table = synthetic_sweep(str(path))
    assert path.read_bytes() == ref.read_bytes()
    assert len(table["trial"]) == N_SYN


def test_two_processes_jax_distributed(tmp_path):
    """Two local CPU processes, one global 2-device mesh, process 0 writes the CSV."""
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    path = tmp_path / "mp.csv"
    env = dict(MAIC_COORDINATOR=f"localhost:{port}", MAIC_NUM_PROCESSES=2)
    procs = [
        _worker(f"t.synthetic_sweep({str(path)!r}, distributed=True)", MAIC_PROCESS_ID=i, **env)
        for i in range(2)
    ]
    for p in procs:
        _wait(p, 240)
    ref = tmp_path / "ref.csv"
    synthetic_sweep(str(ref))
    assert path.read_bytes() == ref.read_bytes()


# ---------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(
    "dim, match",
    [
        (ss.Dim("k_a", 5.0, 5.0), "empty"),
        (ss.Dim("k_a", 500.0, 5.0), "inverted"),
        (ss.Dim("gain_x", 1.0, 2.0), "no parameter 'gain_x'"),
        (ss.Dim("var_q", -1.0, 2.0, log=False), "variance must be > 0"),
        (ss.Dim("var_mu", 0.0, 2.0, log=False), "variance must be > 0"),
        (ss.Dim("k_mu", -1.0, 2.0), "log-scaled range must be > 0"),
        (ss.Dim("k_mu", float("nan"), 2.0), "finite"),
    ],
)
def test_bad_space_is_one_clear_error(dim, match):
    from maic_jax.controllers import aic

    base = aic.default_params()
    with pytest.raises(ValueError, match=match):
        ss.validate((dim,), base, "aic", aic.validate_params)


def test_controller_check_runs_on_corners():
    from maic_jax.controllers import aic

    # a linear range through zero for a rate: the controller's own validate rejects it
    with pytest.raises(ValueError, match="k_a must be > 0"):
        ss.validate(
            (ss.Dim("k_a", 0.0, 5.0, log=False),), aic.default_params(), "aic", aic.validate_params
        )


def test_parse_dim_and_unknown_controller_space():
    d = ss.parse_dim("gain=0.5:20:lin:scale")
    assert d == ss.Dim("gain", 0.5, 20.0, False, "scale")
    with pytest.raises(ValueError, match="expected FIELD"):
        ss.parse_dim("gain")
    # a controller with no declared space is searchable from its field names
    from maic_jax.controllers import aic

    auto = ss.auto_space(aic.default_params())
    assert {d.name for d in auto} == {"var_q", "var_dq", "var_mu", "var_dmu", "k_mu", "k_a"}


def test_nested_fields_are_shared_not_searched():
    """A params field holding a pytree (e.g. a learned sense) is never searched or copied."""
    from typing import NamedTuple

    class P(NamedTuple):
        model: dict
        gain: np.ndarray
        var_x: float
        dt: float

    base = P({"w": np.ones((3, 2))}, np.array([1.0, 2.0]), 0.5, 0.001)
    space = ss.auto_space(base)
    assert [(d.name, d.mode) for d in space] == [("gain", "scale"), ("var_x", "value")]
    p = ss.to_params(space, base, np.array([[2.0, 0.1], [4.0, 0.2]]), broadcast=False)
    assert p.model["w"].shape == (3, 2) and p.gain.shape == (2, 2)
    np.testing.assert_allclose(p.gain[1], [4.0, 8.0])
    one = ss.at(space, base, np.array([3.0, 0.3]))
    np.testing.assert_allclose(one.gain, [3.0, 6.0])
    assert float(one.var_x) == pytest.approx(0.3) and one.model is base.model
    axes = sweep.params_axes(p, ["gain", "var_x"])
    assert axes.model["w"] is None and axes.gain == 0


def test_script_bad_input_exits_with_one_line():
    t0 = time.time()
    p = subprocess.run(
        [sys.executable, "sweeps/gain_search.py", "--controller", "aic", "--dim", "var_q=-1:3:lin"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode != 0
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and "warp" not in ln]
    assert len(lines) == 1 and "variance must be > 0" in lines[0], p.stderr
    assert time.time() - t0 < 120


def test_public_names_resolve():
    """Every public name is ``maic_jax.sweep.NAME``; a name that lives elsewhere says where."""
    for name in sweep.__all__:
        assert getattr(sweep, name) is not None, name
    from maic_jax.controllers import online_precision

    assert sweep.online_precisions is online_precision.online_precisions
    with pytest.raises(AttributeError, match="sweeps/_script.py"):
        sweep.run_script  # noqa: B018
    with pytest.raises(AttributeError, match="no attribute 'bogus'"):
        sweep.bogus  # noqa: B018


def test_params_file_roundtrip(tmp_path):
    from maic_jax.controllers import aic

    p = aic.make_params(k_a=321.0, var_q=np.full(7, 0.5))
    sweep.save_params(tmp_path / "p.json", "aic", p, loss=0.1)
    q = sweep.load_params(tmp_path / "p.json", "aic")
    assert float(q.k_a) == 321.0 and np.asarray(q.var_q).shape == (7,)
    with pytest.raises(ValueError, match="not 'ic'"):
        sweep.load_params(tmp_path / "p.json", "ic")
    doc = json.loads((tmp_path / "p.json").read_text())
    doc["params"]["bogus"] = 1.0
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="no parameters"):
        sweep.load_params(tmp_path / "bad.json", "aic")


# ---------------------------------------------------------------------------------------
# the closed loop


def rollout_values() -> np.ndarray:
    space = ss.SPACES["aic"]
    return ss.from_unit(space, ss.points(space, "sobol", N_TRIALS, 1))


def rollout_sweep(path: str, nan_trial: int | None = None, stop_after: int | None = None):
    """AIC gain trials on 20 ticks of the vanilla protocol, sharded over all devices."""
    precision.configure()
    space = ss.SPACES["aic"]
    pb = sweep.make_problem("aic", "vanilla", quick=True, duration_s=DURATION, seed=0)
    values = rollout_values()

    def ev(ids):  # as sweeps/gain_search.py: only the searched fields carry the arm axis
        p = ss.to_params(space, pb.base_params, values[ids], broadcast=False)
        dists = sweep.sample_dists(pb, sweep.trial_keys(pb, ids)[0])
        if nan_trial in ids:  # a non-finite push from t = 0: the simulation diverges
            row = int(np.flatnonzero(ids == nan_trial)[0])
            dists = dists._replace(
                push_force=dists.push_force.at[row].set(np.nan),
                push_t0=dists.push_t0.at[row].set(0.0),
                push_t1=dists.push_t1.at[row].set(1.0),
            )
        res = sweep.evaluate(
            pb, ids, params=p, dists=dists, batch_to=CHUNK, batched_fields=[d.name for d in space]
        )
        return {**{d.column: values[ids, j] for j, d in enumerate(space)}, **res}

    def stop(k):
        if stop_after is not None and k + 1 >= stop_after:
            raise KeyboardInterrupt

    meta = {"kind": "test", "nan": nan_trial}
    return sweep.run_chunked(path, N_TRIALS, CHUNK, ev, meta, progress=False, on_chunk=stop)


@pytest.fixture(scope="module")
def sharded_csv(tmp_path_factory):
    """Start the 2-device run now; collect it when a test asks for it."""
    path = tmp_path_factory.mktemp("sharded") / "sharded.csv"
    p = _worker(
        f"import jax; assert len(jax.devices()) == 2; t.rollout_sweep({str(path)!r})",
        devices=2,
    )
    yield p, path
    if p.poll() is None:
        p.kill()


@pytest.fixture(scope="module")
def unsharded(tmp_path_factory, sharded_csv):
    path = tmp_path_factory.mktemp("unsharded") / "trials.csv"
    assert len(jax.devices()) == 1
    return path, rollout_sweep(str(path))


def test_interrupted_rollout_sweep_resumes_identically(unsharded, tmp_path):
    ref_path, _ = unsharded
    path = tmp_path / "trials.csv"
    with pytest.raises(KeyboardInterrupt):
        rollout_sweep(str(path), stop_after=1)
    assert path.read_text().count("\n") == 1 + CHUNK
    rollout_sweep(str(path))
    assert path.read_bytes() == ref_path.read_bytes()
    # a different sweep into the same file is refused, not mixed in
    with pytest.raises(ValueError, match="different sweep"):
        rollout_sweep(str(path), nan_trial=0)


def test_sharded_equals_unsharded(unsharded, sharded_csv):
    p, path = sharded_csv
    _wait(p)
    a, b = unsharded[1], sweep.read_csv(path)
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-10, atol=1e-14, err_msg=k)
    assert not np.any(a["failed"])


def test_the_model_passed_equals_the_model_folded_in(unsharded, tmp_path, monkeypatch):
    # a GPU's default (rollout.model_arg): the plant's model replicated on the mesh and passed to
    # the rollout instead of folded into it; the same trials to rounding
    from maic_jax import rollout
    from maic_jax.sweep import batch

    monkeypatch.setattr(rollout, "fold_model_default", lambda: False)
    pb = sweep.make_problem("aic", "vanilla", quick=True, duration_s=DURATION, seed=0)
    assert batch._plant_model(pb, sweep.device_mesh()) is not None  # the path under test
    table = rollout_sweep(str(tmp_path / "passed.csv"))
    ref = unsharded[1]
    assert list(table) == list(ref)
    for k in ref:
        np.testing.assert_allclose(table[k], ref[k], rtol=1e-12, atol=1e-14, err_msg=k)


def test_failed_arm_is_masked(unsharded, tmp_path):
    table = rollout_sweep(str(tmp_path / "nan.csv"), nan_trial=3)
    ref = unsharded[1]
    assert table["failed"][3] and table["diverged"][3]
    assert not np.any(np.delete(table["failed"], 3))
    # the other trials are untouched by their failed neighbour in the batch
    np.testing.assert_array_equal(np.delete(table["loss"], 3), np.delete(ref["loss"], 3))
    s = sweep.summary(table)
    assert s["n_failed"] == 1 and s["success_rate"] == pytest.approx(5 / 6)
    ok = np.delete(table["goal_rmse_full"], 3)
    assert s["goal_rmse_full"]["mean"] == pytest.approx(ok.mean())
    assert sweep.best_trial(table) != 3
    # every arm failed: a summary without NaN, and no best trial
    all_failed = dict(table, failed=np.ones(N_TRIALS, bool))
    s = sweep.summary(all_failed)
    assert s["success_rate"] == 0.0 and s["loss"] is None
    with pytest.raises(ValueError, match="every trial failed"):
        sweep.best_trial(all_failed)


def test_loss_gradient_matches_finite_differences():
    """d L / d log k_a through the MJX closed loop vs a central difference (float64)."""
    pb = sweep.make_problem("aic", "vanilla", quick=True, duration_s=0.03, seed=0)
    space = (ss.Dim("k_a", 10.0, 5000.0),)
    f = sweep.make_coord_loss(pb, space, window=10)
    theta = jnp.asarray([np.log(200.0)])
    loss, g, failed = f(theta)
    h = 1e-4
    fd = (f(theta + h)[0] - f(theta - h)[0]) / (2 * h)
    assert not bool(failed) and np.isfinite(float(loss))
    assert abs(float(g[0])) > 0
    np.testing.assert_allclose(float(g[0]), float(fd), rtol=1e-4)
