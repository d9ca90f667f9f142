"""Plant throughput: MJX plant + a PD law, arm-steps/s against batch size.

Baseline in the same run: C MuJoCo (``mj_step``) with the same model and the same PD law and
FCI emulation (clip, rate limit) in numpy, one arm in a Python loop: what a user would
otherwise run. Also float32 against float64 MJX on this backend (the precision policy).

    python -m bench --only plant [--batches 1,8192,131072] [--steps 1000]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from bench.common import call_times
from maic_jax import panda
from maic_jax import plant as P

K = np.array([600.0, 600, 600, 600, 250, 150, 50])
D = np.array([50.0, 50, 50, 20, 20, 20, 10])


def _cast(tree, dtype):
    f = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a  # noqa: E731
    return jax.tree.map(f, tree)


def mjx_throughput(batch: int, n_steps: int, dtype) -> float:
    plant = P.make_plant()
    model = _cast(plant.model, dtype)
    goal = jnp.asarray(panda.GOALS[0], dtype)
    dist = _cast(P.no_disturbance(dtype=dtype)._replace(friction=jnp.asarray(1.0, dtype)), dtype)
    kk, dd = jnp.asarray(K, dtype), jnp.asarray(D, dtype)

    def one(key):
        # a distinct start per arm: arms that did not depend on the batched input would be
        # computed once by vmap (unbatched) and the throughput would be fake
        q0 = jnp.asarray(panda.HOME, dtype) + 1e-3 * jax.random.normal(key, (7,), dtype)
        st = P.init(plant, model, q0, key)

        def body(s, _):
            q, dq = P.true_state(s)
            return P.step(plant, model, dist, s, kk * (goal - q) - dd * dq), None

        return jax.lax.scan(body, st, None, length=n_steps)[0].data.qpos

    f = jax.jit(jax.vmap(one))
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    return batch * n_steps / float(call_times(lambda: f(keys)).seconds[0])


def c_mujoco_baseline(n_steps: int) -> float:
    """Steps/s of the C loop on the plant's own C model (the same constraint rows)."""
    m = P.make_plant().mj_model
    return n_steps / float(call_times(lambda: _c_loop(m, n_steps), warm=0).seconds[0])


def _c_loop(m: mujoco.MjModel, n_steps: int) -> None:
    d = mujoco.MjData(m)
    d.qpos[:] = panda.HOME
    tau = np.zeros(7)
    fi1, fi2, fi3 = panda.FRICTION_FI
    for _ in range(n_steps):
        cmd = np.clip(K * (panda.GOALS[0] - d.qpos) - D * d.qvel, -panda.TAU_MAX, panda.TAU_MAX)
        tau = tau + np.clip(cmd - tau, -1.0, 1.0)
        dq = d.qvel
        d.qfrc_applied[:] = -(
            fi1 / (1 + np.exp(-fi2 * (dq + fi3))) - fi1 / (1 + np.exp(-fi2 * fi3))
        )
        d.ctrl[:] = tau
        mujoco.mj_step(m, d)


def mjx_rows(batches, n_steps) -> list[dict]:
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    rows = []
    for b in batches:
        try:
            r = mjx_throughput(b, n_steps, dtype)
        except Exception as e:  # out of device memory at the top sizes: stop, report it
            rows.append({"dtype": jnp.dtype(dtype).name, "batch": b, "error": str(e)[:200]})
            break
        rows.append({"dtype": jnp.dtype(dtype).name, "batch": b, "arm_steps_per_s": r})
    return rows


def run(quick: bool = False, batches=None, steps: int | None = None) -> dict:
    gpu = jax.default_backend() != "cpu"
    n_steps = steps or (200 if quick else 1000)
    if batches is not None:
        batches = list(batches)
    elif quick:
        batches = [1, 16]
    elif gpu:
        batches = [1, 8192, 131072, 524288]
    else:
        batches = [1, 16, 128, 1024]
    rows = mjx_rows(batches, n_steps)
    if not gpu and jax.config.jax_enable_x64:
        # float32 in a fresh process: x64 is a process-wide switch
        code = (
            "import json, maic_jax; from maic_jax import precision; precision.configure(False);"
            f"from bench.plant import mjx_rows; print(json.dumps(mjx_rows({batches}, {n_steps})))"
        )
        env = dict(os.environ, MAIC_JAX_X64="0")
        root = Path(__file__).resolve().parent.parent
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
            cwd=root,
        )  # fmt: skip
        rows += json.loads(out.stdout.strip().splitlines()[-1])
    base = c_mujoco_baseline(2000 if quick else 10000)
    best = max(r["arm_steps_per_s"] for r in rows)
    for r in rows:
        r["ratio_vs_c_mujoco"] = r["arm_steps_per_s"] / base
    return {
        "throughput": rows,
        "baseline_c_mujoco_numpy_steps_per_s": base,
        "best_arm_steps_per_s": best,
        "best_ratio_vs_baseline": best / base,
        "n_steps_per_rollout": n_steps,
    }
