"""Batched closed loop (plant + controller) arm-steps/s against batch size.

For AIC, MAIC-GP and MAIC-VAE (with in-loop images at its camera rate), through
``rollout.make_runner`` (``log=False``: metrics reduced on device). Baseline measured in
the same run: C MuJoCo ``mj_step`` with the AIC written in numpy (Pezzato's laws) and the
FCI emulation, one arm in a Python loop; the ratio is reported per row.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from maic_jax import controllers as registry
from maic_jax import experiments, panda, rollout
from maic_jax import scenarios as scen


def numpy_aic_baseline(n_steps: int) -> float:
    """Arm-steps/s of C MuJoCo + numpy AIC (var q 1, dq 1, mu 5, mu' 10, k_mu 11.67, k_a 200)."""
    m = panda.mj_model()
    d = mujoco.MjData(m)
    d.qpos[:] = panda.HOME
    pq, pdq, pmu, pdmu, k_mu, k_a, dt = 1.0, 1.0, 0.2, 0.1, 11.67, 200.0, 1e-3
    mu, dmu, ddmu, u, tau = d.qpos.copy(), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7)
    goal = panda.GOALS[0]
    t = time.perf_counter()
    for _ in range(n_steps):
        q, dq = d.qpos.copy(), d.qvel.copy()
        e_q, e_dq, e_mu, e_dmu = q - mu, dq - dmu, dmu + mu - goal, ddmu + dmu
        mu_dot = dmu - k_mu * (-pq * e_q + pmu * e_mu)
        dmu_dot = ddmu - k_mu * (-pdq * e_dq + pmu * e_mu + pdmu * e_dmu)
        ddmu_dot = -k_mu * pdmu * e_dmu
        mu, dmu, ddmu = mu + dt * mu_dot, dmu + dt * dmu_dot, ddmu + dt * ddmu_dot
        u = np.clip(
            u - dt * k_a * (pdq * (dq - dmu) + pq * (q - mu)), -panda.TAU_MAX, panda.TAU_MAX
        )
        tau = tau + np.clip(u - tau, -1.0, 1.0)
        d.ctrl[:] = tau
        mujoco.mj_step(m, d)
    return n_steps / (time.perf_counter() - t)


def throughput(name: str, batch: int, n_steps: int) -> dict:
    ctrl = registry.get(name)
    sc = scen.get("vanilla")
    plant = scen.build_plant(sc)
    dtype = plant.model.opt.timestep.dtype
    camera = experiments._camera_for(ctrl, plant)
    tm = rollout.timing(sc, plant.dt, n_steps * plant.dt, block=ctrl.slow_every)
    params = ctrl.default_params()
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys)
    goals = rollout.make_goals(sc, ctrl.senses, dtype, camera)
    runner = rollout.make_runner(plant, ctrl, tm, camera=camera, log=False)
    args = (params, dists, keys, plant.model, goals, jnp.asarray(sc.start, dtype))
    t0 = time.perf_counter()
    jax.block_until_ready(runner(*args).acc)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = jax.block_until_ready(runner(*args).acc)
    dt = time.perf_counter() - t0
    ok = bool(np.all(np.isfinite(np.asarray(res["goal"]["sq"]))))
    return {"controller": name, "batch": batch, "arm_steps_per_s": batch * tm.n_steps / dt,
            "first_call_s": compile_s, "finite": ok}  # fmt: skip


def run(quick: bool = False, controllers=("aic", "maic-gp", "maic-vae"), batches=None) -> dict:
    gpu = jax.default_backend() != "cpu"
    if batches is None:
        batches = [1, 8] if quick else ([1, 8192, 131072] if gpu else [1, 16, 128])
    n_steps = 200 if quick else 1000
    base = numpy_aic_baseline(2000 if quick else 10000)
    rows, errors = [], {}
    present = registry.names()
    for name in controllers:
        if name not in present:
            continue
        for b in batches + ([1024] if gpu and name == "maic-vae" else []):
            # images cost far more than the plant: cap the image batch on CPU
            if name == "maic-vae" and b > (1024 if gpu else 16):
                continue
            try:
                r = throughput(name, b, n_steps)
            except Exception as e:  # out of memory at the top batch sizes, a missing model
                errors[f"{name}@{b}"] = f"{type(e).__name__}: {str(e)[:200]}"
                break
            r["ratio_vs_c_mujoco_numpy_aic"] = r["arm_steps_per_s"] / base
            rows.append(r)
    return {"throughput": rows, "baseline_c_mujoco_numpy_aic_steps_per_s": base,
            "errors": errors, "n_steps": n_steps}  # fmt: skip
