"""Batched closed loop (plant + controller) arm-steps/s against batch size.

For AIC, MAIC-GP and MAIC-VAE (with in-loop images at its camera rate), through
``rollout.make_runner`` (``log=False``: metrics reduced on device). Baseline measured in
the same run: C MuJoCo ``mj_step`` with the AIC written in numpy (Pezzato's laws) and the
FCI emulation, one arm in a Python loop, on the plant's own C model; the ratio is reported
per row, and the AIC's best row is checked against the target of :data:`TARGET_RATIO`
(``target`` in the result).

    python -m bench --only closed_loop --controllers aic --batches 131072,1048576 --steps 100
"""

from __future__ import annotations

import os
import re
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from bench.common import call_times, kernels_per_run, save_partial
from maic_jax import controllers as registry
from maic_jax import experiments, panda, rollout
from maic_jax import plant as plant_lib
from maic_jax import scenarios as scen

#: The GPU target (one H100): plant + AIC through ``rollout.make_runner`` at this many times
#: the arm-steps/s of the C MuJoCo + numpy loop of the same run.
TARGET_RATIO = 1000.0


def numpy_aic_baseline(n_steps: int, repeats: int = 1) -> float:
    """Arm-steps/s of C MuJoCo + numpy AIC (var q 1, dq 1, mu 5, mu' 10, k_mu 11.67, k_a 200),
    on the plant's C model (the same constraint rows as the MJX plant it is compared with);
    the fastest of ``repeats`` runs of ``n_steps`` ticks from home."""
    m = plant_lib.make_plant().mj_model
    runs = call_times(lambda: _numpy_aic_loop(m, n_steps), n=repeats, warm=0)
    return n_steps / float(np.min(runs.seconds))


def _numpy_aic_loop(m: mujoco.MjModel, n_steps: int) -> None:
    d = mujoco.MjData(m)
    d.qpos[:] = panda.HOME
    pq, pdq, pmu, pdmu, k_mu, k_a, dt = 1.0, 1.0, 0.2, 0.1, 11.67, 200.0, 1e-3
    mu, dmu, ddmu, u, tau = d.qpos.copy(), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7)
    goal = panda.GOALS[0]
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


#: Pseudo-controllers, the floors under every closed-loop row of the same plant and batch:
#: bare ``mjx.step`` in a scan; ``plant.step`` with zero torque (adds the torque interface,
#: friction, band and push forces and the failed-arm checks); and that plus the readings of
#: every tick (``plant.observe``: the noise draw). The closed loop adds the controller and
#: the error sums.
BARE = "mjx-step"
PLANT_ONLY = (BARE, "plant-step", "plant-step+readings")
#: A controller's name with one of these suffixes (``aic+model-arg``) runs the same rollout
#: with the plant's model passed to the runner as an argument, or folded in as constants
#: (``rollout.model_arg(plant, fold)``); without one, the library's default for the
#: backend (folded on a CPU, passed on a GPU: ``rollout.model_arg``).
MODEL_SUFFIXES = {"+model-arg": False, "+model-folded": True}


def _split_model_suffix(name: str) -> tuple[str, bool | None]:
    """(controller name, fold_model) of a case name."""
    for suffix, fold in MODEL_SUFFIXES.items():
        if name.endswith(suffix):
            return name.removesuffix(suffix), fold
    return name, None


def prepare_bare(batch: int, n_steps: int, kind: str = BARE):
    """The lowered scan of one of :data:`PLANT_ONLY` at ``batch`` arms, a function making its
    arguments, and its ticks."""
    sc = scen.get("vanilla")
    plant = scen.build_plant(sc)
    model = plant.model
    dtype = model.opt.timestep.dtype
    zero = jnp.zeros((panda.N_JOINTS,), dtype)

    # the model closed over, as constants: as a CPU's rollouts run it; a GPU's pass it, so
    # a GPU's floors compare with the ``+model-folded`` cases
    def run(keys, dists):
        def one(key, dist):
            # distinct starts: arms that did not depend on the batched input would be
            # computed once by vmap
            q0 = jnp.asarray(panda.HOME, dtype) + 1e-3 * jax.random.normal(key, (7,), dtype)
            if kind == BARE:
                d = mjx.make_data(model).replace(qpos=q0)
                d = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), d, None, n_steps)[0]
                return {"goal": {"sq": d.qpos}}  # shaped like a rollout's acc for measure()

            def tick(c, _):
                s, read = c
                s = plant_lib.step(plant, model, dist, s, zero)
                if kind == "plant-step+readings":  # summed into the output: not dead code
                    read = read + plant_lib.observe(dist, s).q
                return (s, read), None

            c0 = (plant_lib.init(plant, model, q0, key), jnp.zeros((panda.N_JOINTS,), dtype))
            s, read = jax.lax.scan(tick, c0, None, n_steps)[0]
            return {"goal": {"sq": s.data.qpos[: panda.N_JOINTS] + read}}

        return _Acc(jax.vmap(one)(keys, dists))

    def make_args():
        return _arms(sc, plant, batch, dtype)

    return jax.jit(run).lower(*jax.eval_shape(make_args)), make_args, n_steps


def _arms(sc: scen.Scenario, plant: plant_lib.Plant, batch: int, dtype) -> tuple:
    """(keys, disturbances) of ``batch`` arms of ``sc``, seed 0."""
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    return keys, jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys)


class _Acc(NamedTuple):
    acc: dict


def prepare(name: str, batch: int, n_steps: int, arm_chunk: int | None = None):
    """The lowered batched rollout of ``name`` at ``batch`` arms, a function making its
    arguments, and its ticks; one of :data:`PLANT_ONLY` for a plant alone. ``arm_chunk``:
    arms a chunk (``make_runner(arm_chunk=...)``), ``None`` for one vmap over every arm;
    ignored for a plant alone."""
    if name in PLANT_ONLY:
        return prepare_bare(batch, n_steps, name)
    base, fold = _split_model_suffix(name)
    ctrl = registry.get(base)
    sc = scen.get("vanilla")
    plant = scen.build_plant(sc)
    dtype = plant.model.opt.timestep.dtype
    camera = experiments._camera_for(ctrl, plant)
    tm = rollout.timing(sc, plant.dt, n_steps * plant.dt, block=ctrl.slow_every)
    params = ctrl.default_params()
    goals = rollout.make_goals(sc, ctrl.senses, dtype, camera)
    runner = rollout.make_runner(plant, ctrl, tm, camera=camera, log=False, arm_chunk=arm_chunk)
    model = rollout.model_arg(plant, fold)  # None: folded in as constants
    start = jnp.asarray(sc.start, dtype)

    def make_args():
        keys, dists = _arms(sc, plant, batch, dtype)
        return params, dists, keys, model, goals, start

    # lowered from shapes: the arms' arrays are made only when the case runs, so the cases
    # waiting for their turn hold no device memory (the memory limit is one case's)
    return runner.lower(*jax.eval_shape(make_args)), make_args, tm.n_steps


def hlo_kernels(compiled, n_steps: int) -> dict | None:
    """Kernel launches of a compiled rollout per tick (:func:`bench.common.kernels_per_run`
    over ``n_steps`` ticks; on a CPU the "kernels" are XLA:CPU's, not comparable with a
    GPU's). ``None`` where the runtime gives no HLO text."""
    try:
        text = compiled.as_text()
    except Exception:  # noqa: BLE001  (not every runtime provides it)
        return None
    return {"kernels_per_tick": kernels_per_run(text) / n_steps,
            "fusions_in_module": len(re.findall(r"\sfusion\(", text))}  # fmt: skip


def memory_footprint(compiled, batch: int) -> dict | None:
    """Device memory a compiled rollout asks for (XLA's ``memory_analysis``: arguments,
    outputs and temporaries, less what outputs alias), in all and per arm, known before it
    runs; ``None`` where the runtime gives no analysis."""
    try:
        m = compiled.memory_analysis()
        total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                 - m.alias_size_in_bytes)  # fmt: skip
    except Exception:  # noqa: BLE001  (not every runtime provides it)
        return None
    return {"device_bytes": int(total), "bytes_per_arm": total / batch}


def measure(
    name: str,
    batch: int,
    compiled,
    args,
    n_steps: int,
    compile_s: float,
    arm_chunk: int | None = None,
    repeats: int = 1,
) -> dict:
    """First call (warm-up) then ``repeats`` timed calls of a compiled rollout, the fastest
    giving ``arm_steps_per_s``; the row carries ``arm_chunk`` where it was compiled in
    chunks."""
    calls = call_times(lambda: compiled(*args).acc, n=repeats)
    ok = bool(np.all(np.isfinite(np.asarray(calls.carry["goal"]["sq"]))))
    return {"controller": name, "batch": batch,
            "arm_steps_per_s": batch * n_steps / float(np.min(calls.seconds)),
            "n_steps": n_steps, "compile_s": compile_s, "first_run_s": calls.first_s,
            **({"timed_s": calls.seconds.tolist()} if repeats > 1 else {}), "finite": ok,
            **({"arm_chunk": arm_chunk} if arm_chunk else {}),
            **(hlo_kernels(compiled, n_steps) or {}),
            **(memory_footprint(compiled, batch) or {})}  # fmt: skip


def compile_timed(low) -> tuple:
    """(compiled rollout or the exception raised, seconds)."""
    t0 = time.perf_counter()
    try:
        return low.compile(), time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001  (reported per case)
        return e, time.perf_counter() - t0


def _compile_all(lowered: dict) -> dict:
    """{case: a future of :func:`compile_timed` of it}, compiled in threads, several at once. For
    a GPU host: the XLA compiles (CPU work, tens of seconds each for an MJX rollout) are most
    of a time-boxed device call, and the host has many idle cores. Tracing stays in the main
    thread (``lower``), only ``compile`` is threaded. Nothing waits for all of them: each
    case runs as soon as its own compile ends (:func:`_compiled_in_turn`), so one slow
    compile (a program past the memory limit, slow in rematerialization) cannot end a time
    box with no row."""
    from concurrent.futures import ThreadPoolExecutor

    workers = max(1, min(len(lowered), (os.cpu_count() or 2) // 2))
    ex = ThreadPoolExecutor(max_workers=workers)
    futs = {k: ex.submit(compile_timed, v) for k, v in lowered.items()}
    ex.shutdown(wait=False)  # queued compiles still run; nothing waits for all of them
    return futs


def run(
    quick: bool = False,
    controllers=None,
    batches=None,
    steps: int | None = None,
    arm_chunk: int | None = None,
    repeats: int = 1,
) -> dict:
    """Rows per (controller, batch). Defaults: AIC, MAIC-GP and MAIC-VAE at the sizes below,
    1,000 ticks (200 with ``quick``), one vmap over every arm, one timed call after the
    first. ``arm_chunk``: the arms that many at a time inside one program (:func:`chunk_for`;
    rows then carry ``arm_chunk``). ``repeats``: timed calls a row (the fastest counts), and
    runs of the baseline (the fastest counts). Sizes asked for are all run (a size that
    runs out of memory is reported in ``errors``, and larger ones of that case are not run,
    and say so there); the default sizes cap MAIC-VAE's image batch. Each row's ratio is
    against the baseline measured in the same run."""
    gpu = jax.default_backend() != "cpu"
    controllers = list(controllers or ("aic", "maic-gp", "maic-vae"))
    chosen = batches is not None  # sizes asked for are all run, up to the memory limit
    if batches is None:
        batches = [1, 8] if quick else ([1, 8192, 131072] if gpu else [1, 16, 128])
    n_steps = steps or (200 if quick else 1000)
    base = numpy_aic_baseline(2000 if quick else 10000, repeats)
    rows, errors = [], {}
    present = (*registry.names(), *PLANT_ONLY)
    cases = []
    for name in controllers:
        if _split_model_suffix(name)[0] not in present:
            continue
        extra = [1024] if gpu and name == "maic-vae" and not chosen else []
        for b in list(batches) + extra:
            # images cost far more than the plant: the default sizes cap the image batch
            if name == "maic-vae" and not chosen and b > (1024 if gpu else 16):
                continue
            cases.append((name, b))
    lowered, make_args, ticks, chunks = {}, {}, {}, {}
    for case in cases:
        try:
            name, b = case
            chunks[case] = chunk_for(b, name, arm_chunk)
            lowered[case], make_args[case], ticks[case] = prepare(name, b, n_steps, chunks[case])
        except Exception as e:  # a missing model
            errors[case_name(case)] = error_text(e)
    order = {case: i for i, case in enumerate(cases)}  # rows in the cases' order, as asked
    failed = {}  # name -> the smallest batch that failed
    for case, (comp, c_s) in _compiled_in_turn(lowered, gpu):
        name, b = case
        try:
            if b > failed.get(name, b):  # out of memory at a smaller size: so would this
                errors[case_name(case)] = f"not run: {name} failed at {failed[name]} arms"
                continue
            if isinstance(comp, Exception):
                raise comp
            args = make_args.pop(case)()
            r = measure(name, b, comp, args, ticks[case], c_s, chunks[case], repeats)
            r["compile_parallel"] = gpu
            r["ratio_vs_c_mujoco_numpy_aic"] = r["arm_steps_per_s"] / base
            rows.append(r)
            rows.sort(key=lambda row: order[(row["controller"], row["batch"])])
        except Exception as e:  # out of memory at the top batch sizes
            errors[case_name(case)] = error_text(e)
            failed[name] = min(b, failed.get(name, b))
        finally:
            # after every case, a row or an error alike: a time box may end before the next
            # one finishes, and an out-of-memory error is the figure a memory-limit call is after
            save_partial("closed_loop", _result(rows, base, errors, n_steps))
    return _result(rows, base, errors, n_steps)


def _compiled_in_turn(lowered: dict, gpu: bool):
    """Yield (case, (compiled or exception, seconds)). CPU: one at a time in the cases'
    order, each compiled just before use (the 2 cores are the measurement). GPU: compiled
    in parallel (:func:`_compile_all`), each case yielded as soon as its own compile ends,
    so a slow compile (a program past the memory limit) holds up no case that is ready. A
    GPU case may then run while others compile on the host's CPU; its rollout is one
    dispatch of a scan, so the busy host costs it little."""
    if not gpu:
        for case, low in lowered.items():
            yield case, compile_timed(low)
        return
    from concurrent.futures import as_completed

    futs = _compile_all(lowered)
    case_of = {f: case for case, f in futs.items()}
    for f in as_completed(futs.values()):
        yield case_of[f], f.result()


def chunk_for(batch: int, name: str, arm_chunk: int | None) -> int | None:
    """Arms a chunk of ``name``'s rollout of ``batch`` arms runs (``make_runner(arm_chunk=
    ...)``): ``arm_chunk`` where it is smaller than ``batch``, else ``None`` (one vmap over
    every arm; always for :data:`PLANT_ONLY`, not chunked)."""
    if arm_chunk is None or name in PLANT_ONLY or arm_chunk >= batch:
        return None
    return arm_chunk


def error_text(e: BaseException) -> str:
    """How a failed case is reported in ``errors``: its type and the start of its message."""
    return f"{type(e).__name__}: {str(e)[:200]}"


def case_name(case: tuple) -> str:
    """A case's key in results: ``name@batch``."""
    name, b = case
    return f"{name}@{b}"


def _result(rows: list, base: float, errors: dict, n_steps: int) -> dict:
    out = {"throughput": rows, "errors": errors, "n_steps": n_steps,
           "baseline_c_mujoco_numpy_aic_steps_per_s": base}  # fmt: skip
    aic = [r for r in rows if r["controller"] == "aic"]
    if aic:
        best = max(aic, key=lambda r: r["arm_steps_per_s"])
        out["target"] = {
            "controller": "aic", "ratio_vs_c_mujoco_numpy_aic": TARGET_RATIO,
            "best_batch": best["batch"], "best_arm_steps_per_s": best["arm_steps_per_s"],
            "best_ratio": best["ratio_vs_c_mujoco_numpy_aic"],
            "met": best["ratio_vs_c_mujoco_numpy_aic"] >= TARGET_RATIO,
        }  # fmt: skip
    return out
