"""MAIC-GP on CPU: single-arm jitted step latency vs GP size, GP fitting time, accuracy.

One run: the GP data set (``data/gp/gp_data.npz`` when present, else made here and timed),
hyperparameters fitted once on the default subset (timed), then for each size M of the DTC
basis (and the exact GP on the whole training split, full run only): weight-fitting time,
test-split end-effector error (mean / max), error along the joint paths between the paper's
goals, the float32 evaluation error of the same GP, and the median latency of one jitted
``maic_gp.step`` (state fed back, ``block_until_ready`` per call) with params as arguments
and with params baked in, each with jax's default asynchronous CPU dispatch and, in a
child process, with ``jax_cpu_enable_async_dispatch = False`` (``*_sync``: the call runs on the
calling thread; what a 1 kHz loop wants). Measured on the loaded 2-core machine: with async
dispatch, any computation above a small size (a few thousand elements; the GP's (M, 7)
arrays qualify) is handed to a worker thread and the hand-off cost ~80 us per call, the
bulk of MAIC-GP's step; synchronous dispatch removes it. Baseline in the same run: the AIC
step with the same values (``aic`` preset ``maic-code``: MAIC-GP without the GP) and the
jitted ``x + 1`` dispatch floor.

Target (issue 4): median step <= 100 us on CPU for the default size (M = 500); judged on
the synchronous figure (``meets_target``).
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import maic_jax  # noqa: F401  (XLA CPU flag before jax initialises)
from maic_jax import precision

if __name__ == "__main__" and sys.argv[1:2] == ["--sync-child"]:
    import jax

    # read when the CPU backend starts: set it before anything touches the backend
    jax.config.update("jax_cpu_enable_async_dispatch", False)
precision.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as `python bench/gp.py` too
from bench.common import call_times, time_calls  # noqa: E402
from maic_jax import ik, kinematics, panda  # noqa: E402
from maic_jax.controllers import aic, maic_gp  # noqa: E402
from maic_jax.senses import gp as gp_lib  # noqa: E402
from maic_jax.types import Goal, Obs  # noqa: E402

TARGET_US = 100.0
DATA = Path(__file__).resolve().parents[1] / "data" / "gp" / "gp_data.npz"


def _step_latency(step_mod, params, n: int, warm: int) -> dict:
    q = jnp.asarray(panda.HOME)
    obs = Obs(q=q, dq=jnp.zeros(7), ee=kinematics.flange_position(q))
    gq = jnp.asarray(panda.GOALS[0])
    goal = Goal(q=gq, ee=kinematics.flange_position(gq))
    s0 = step_mod.init(params, obs)
    step = jax.jit(step_mod.step)
    fixed = jax.jit(lambda s: step_mod.step(params, s, obs, goal))
    return {
        "step": time_calls(lambda s: step(params, s, obs, goal)[0], s0, n, warm),
        "step_fixed_params": time_calls(lambda s: fixed(s)[0], s0, n, warm),
    }


def _sync_latencies(paths: list[str], n: int, warm: int) -> dict:
    """The same latencies in a fresh process with ``jax_cpu_enable_async_dispatch = False``
    (read when the CPU backend starts, so it cannot be switched in this one)."""
    # as a module from the repo root, so it imports this checkout whether or not it is installed
    cmd = [sys.executable, "-m", "bench.gp", "--sync-child", str(n), str(warm), *paths]
    root = Path(__file__).resolve().parent.parent
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
    if res.returncode != 0:
        raise RuntimeError(f"sync-dispatch child failed: {res.stderr[-500:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _sync_child(argv: list[str]) -> None:
    n, warm, paths = int(argv[0]), int(argv[1]), argv[2:]
    assert not jax.config.values["jax_cpu_enable_async_dispatch"]
    out = {"aic": _step_latency(aic, aic.make_params("maic-code"), n, warm)}
    for p in paths:
        out[p] = _step_latency(maic_gp, maic_gp.make_params(gp=gp_lib.load(p)), n, warm)
    print(json.dumps(out))


def _f32_error(gp: gp_lib.GP, q: np.ndarray) -> float:
    """max |g_ee^f32 - g_ee^f64| (m) over q: the GP evaluated in float32 (GPU policy)."""
    f64 = gp_lib.predict_batch(gp, jnp.asarray(q))
    gp32 = jax.tree.map(lambda x: np.asarray(x, np.float32), gp)
    f = jax.jit(jax.vmap(gp_lib.predict, in_axes=(None, 0)))
    f32 = np.asarray(f(gp32, jnp.asarray(q, jnp.float32)), np.float64)
    return float(np.abs(f32 - f64).max())


def run(quick: bool = False) -> dict:
    """Figures for the sizes tried (JSON-able)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    from train_gp import goal_paths

    n, warm = (300, 30) if quick else (2000, 200)
    cpu = jax.devices("cpu")[0]
    out: dict = {
        "platform": platform.platform(),
        "device_kind": jax.devices()[0].device_kind,
        "timed_on": cpu.device_kind,
        "jax": jax.__version__,
        "x64": bool(jax.config.jax_enable_x64),
        "quick": quick,
        "target_us": TARGET_US,
    }
    with jax.default_device(cpu):
        if DATA.is_file() and not quick:
            ds = ik.load_dataset(DATA)
            out["data"] = {"file": str(DATA), "made_here": False}
        else:
            made = call_times(lambda: ik.make_dataset(11 if quick else 21), warm=0)
            ds = made.carry
            out["data"] = {"made_here": True, "ik_time_s": float(made.seconds[0])}
        out["data"].update({k: ds.meta[k] for k in ("grid_n", "n_points", "success_rate")})
        q_tr, ee_tr = ds.q[ds.train], ds.ee[ds.train]
        q_te, ee_te = ds.q[ds.test], ds.ee[ds.test]
        paths = goal_paths()
        ee_paths = np.asarray(jax.vmap(kinematics.flange_position)(jnp.asarray(paths)))
        cfg = gp_lib.FitConfig(steps=60 if quick else gp_lib.FitConfig().steps)
        y = (ee_tr - ee_tr.mean(0)) / ee_tr.std(0)
        fit = call_times(lambda: gp_lib.fit_hyper(q_tr, y, cfg), warm=0)
        hyper, losses = fit.carry
        out["hyper_fit"] = {
            "time_s": float(fit.seconds[0]),
            "n_subset": min(cfg.n_hyper, len(q_tr)),
            "steps": cfg.steps,
            "nlml_first": losses[0],
            "nlml_last": losses[-1],
        }
        aic_params = aic.make_params("maic-code")
        out["baseline_aic_maic_code"] = _step_latency(aic, aic_params, n, warm)
        floor = jax.jit(lambda v: v + 1)
        out["dispatch_floor"] = time_calls(floor, jnp.zeros(7), n, warm)
        if quick:
            ds = ds._replace(test=ds.test[:300])
            q_te, ee_te = ds.q[ds.test], ds.ee[ds.test]
        sizes = [("dtc", m) for m in ((125, 500) if quick else (125, 250, 500, 1000, 2000))]
        if not quick:
            sizes.append(("exact", len(q_tr)))
        rows = []
        tmp = tempfile.mkdtemp()
        gp_files = []
        for method, m in sizes:
            c = cfg._replace(method=method, n_basis=m)
            fit = call_times(lambda c=c: gp_lib.fit(q_tr, ee_tr, c, hyper=hyper)[0], warm=0)
            gp, fit_s = fit.carry, float(fit.seconds[0])
            test = gp_lib.errors(gp, q_te, ee_te)
            on_paths = gp_lib.errors(gp, paths, ee_paths)
            params = maic_gp.make_params(gp=gp)
            lat = _step_latency(maic_gp, params, n if m <= 2000 else max(n // 10, 50), warm)
            rows.append(
                {
                    "method": method,
                    "n_basis": int(len(gp.X)),
                    "weights_fit_s": fit_s,
                    "test_mean_m": test["mean_m"],
                    "test_max_m": test["max_m"],
                    "paths_mean_m": on_paths["mean_m"],
                    "paths_max_m": on_paths["max_m"],
                    "float32_max_dev_m": _f32_error(gp, q_te[:500]),
                    **lat,
                }
            )
            gp_files.append(str(gp_lib.save(gp, Path(tmp) / f"{method}{m}.npz")))
        sync = _sync_latencies(gp_files, n, warm)
        out["baseline_aic_maic_code_sync"] = sync["aic"]
        for row, p in zip(rows, gp_files, strict=True):
            row["step_sync"] = sync[p]["step"]
            row["step_fixed_params_sync"] = sync[p]["step_fixed_params"]
            row["meets_target"] = row["step_sync"]["median_us"] <= TARGET_US
        out["sizes"] = rows
        default = [r for r in rows if r["method"] == "dtc" and r["n_basis"] == 500]
        out["default_n_basis"] = 500
        out["default_meets_target"] = bool(default and default[0]["meets_target"])
    return out


if __name__ == "__main__":
    if sys.argv[1:2] == ["--sync-child"]:
        _sync_child(sys.argv[2:])
    else:
        print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
