"""MAIC-VAE speed: single-arm step latency with the 128x128 decoder, in-loop camera frames,
and batched closed-loop throughput with in-loop images.

Figures (median of warm, jitted calls, one arm):

- ``fast_step_us``: the 1 kHz tick (joint-space belief flow through g_q, action).
- ``slow_step_us``: the camera-rate update (VJP of the 128x128 image decoder g_v, in the
  MVAE's default ``image_precision``);
  ``slow_step_subpixel_us`` / ``slow_step_dilated_us``: the same with each form of the
  decoder's transposed convs (``mvae.UPCONV_METHODS``; the default picks one per backend);
  ``*_fixed_params_us``: params baked into the compiled function (a deployed loop);
  ``slow_step_in_cond_us``: the update inside a ``lax.cond`` on the vision switch (which
  ``slow_step`` avoids with a select), to time the conditional itself.
- ``camera_us``: one in-loop 128x128 frame (analytic ray casting); ``camera_mjx_ray_us``:
  the same frame by ``mjx.ray`` (the alternative we did not choose), for comparison.
- ``tick_with_vision_us``: camera + slow step + fast step: the worst tick, i.e. what the
  loop would cost if vision ran every tick (the paper's 120 Hz loop did this).
- ``rollout_arm_steps_per_s`` at each batch size: closed loop (plant + controller +
  in-loop camera every SLOW_EVERY ticks) on the vanilla goals.

- ``batched`` (``--batches=B,..``), per batch of B arms (the reproduction runs 1,024 arms of
  MAIC-VAE for its four-experiment group, 256 for the inertial one): ``camera_ms`` (B frames),
  ``fast_step_ms``, ``slow_step_ms`` (the decoder's products in full float32:
  ``mvae.Model.image_precision = "highest"``), ``slow_step_tf32_ms`` (in TF32, the default:
  inputs rounded to a 10-bit mantissa on NVIDIA cards) and ``tf32_drive_rel_err`` (and
  ``_median``), the largest (median) relative difference of an arm's visual drive (the
  update's output) between the two; with ``slow_every`` these say how a rollout tick's time
  splits between the camera, the decoder's VJP and the 1 kHz step, and what TF32 changes.

Baseline in the same run: the ablated controller (no image sense) in the same rollout.
``run(checkpoint=...)`` uses a given MVAE checkpoint (default: the controller's).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import maic_jax  # noqa: E402,F401  (first: XLA flags, and MJX imported with stdout captured)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from bench.common import call_times, run_meta, save_partial  # noqa: E402
from maic_jax import panda, precision, rollout  # noqa: E402
from maic_jax import plant as plant_lib  # noqa: E402
from maic_jax import scenarios as scen  # noqa: E402
from maic_jax.controllers import get  # noqa: E402
from maic_jax.controllers import maic_vae as mv  # noqa: E402
from maic_jax.senses import camera as camera_lib  # noqa: E402
from maic_jax.senses import mvae  # noqa: E402
from maic_jax.types import Goal, Obs  # noqa: E402


def _median_us(f, *args, n: int = 50) -> float:
    return float(np.median(call_times(lambda: f(*args), n=n).seconds) * 1e6)


def _mjx_ray_camera(mj_model, size: int):
    """The same frame's depth mask by mjx.ray (per-ray vmap) for the speed comparison."""
    geo = camera_lib.camera_geometry(mj_model, size)
    model = mjx.put_model(mj_model)

    def frame(q):
        data = mjx.make_data(model).replace(qpos=jnp.zeros(model.nq, q.dtype).at[:7].set(q))
        data = mjx.kinematics(model, data)
        o = jnp.asarray(geo.origin, q.dtype)
        d = jnp.asarray(geo.ray_dirs, q.dtype)
        dist, _ = jax.vmap(lambda v: mjx.ray(model, data, o, v))(d)
        return (dist >= 0).reshape(size, size)

    return frame


def batch_inputs(params: mv.Params, cam, q, b: int) -> tuple:
    """``b`` arms at ``q`` plus 0.05 rad of seeded noise: (their frames' function, the
    readings with their frames, states fitted to them by ``maic_vae.init``)."""
    dtype = q.dtype
    qs = q + 0.05 * jax.random.normal(jax.random.PRNGKey(1), (b, 7), dtype)
    frames = jax.jit(jax.vmap(cam))
    obs = Obs(q=qs, dq=jnp.zeros_like(qs), image=frames(qs).astype(dtype))
    states = jax.jit(jax.vmap(mv.init, in_axes=(None, 0)))(params, obs)
    return frames, obs, states


def _batched(params: mv.Params, cam, q, goal: Goal, b: int, n: int) -> dict:
    """The camera, the 1 kHz step and the camera-rate update over ``b`` arms (module doc)."""
    frames, obs, states = batch_inputs(params, cam, q, b)
    qs = obs.q
    axes = (None, 0, 0, None)

    def ms(f, *args):
        return float(np.median(call_times(lambda: f(*args), n=n).seconds) * 1e3)

    row = {"camera_ms": ms(frames, qs)}
    row["fast_step_ms"] = ms(jax.jit(jax.vmap(mv.step, in_axes=axes)), params, states, obs, goal)
    slow = jax.jit(jax.vmap(mv.slow_step, in_axes=axes))
    drives = {}
    for key, prec in (("slow_step_ms", "highest"), ("slow_step_tf32_ms", "tensorfloat32")):
        p = params._replace(model=params.model.replace(image_precision=prec))
        row[key] = ms(slow, p, states, obs, goal)
        drives[prec] = slow(p, states, obs, goal).drive
    hi, tf = drives["highest"], drives["tensorfloat32"]
    err = jnp.linalg.norm(tf - hi, axis=-1) / jnp.maximum(jnp.linalg.norm(hi, axis=-1), 1e-30)
    row["tf32_drive_rel_err"] = float(jnp.max(err))
    row["tf32_drive_rel_err_median"] = float(jnp.median(err))
    return row


def run(
    quick: bool = False,
    checkpoint: str | None = None,
    rollouts: bool = True,
    command: str = "python -m bench --only vae",
    batches: tuple[int, ...] = (),
) -> dict:
    precision.configure()
    dtype = precision.float_dtype()
    if checkpoint is not None:
        os.environ["MAIC_JAX_MVAE"] = checkpoint
    try:
        params = mv.default_params()
    except mvae.CheckpointError as e:
        return {"skipped": str(e), "platform": jax.default_backend()}
    size = params.model.cfg.image_size
    plant = plant_lib.make_plant()
    cam = camera_lib.make_camera(plant.mj_model, size)
    q = jnp.asarray(panda.HOME, dtype)
    obs = Obs(q=q, dq=jnp.zeros(7, dtype), image=cam(q).astype(dtype))
    gq = jnp.asarray(panda.GOALS[0], dtype)
    goal = Goal(q=gq, image=cam(gq).astype(dtype))
    state = jax.jit(mv.init)(params, obs)
    n = 20 if quick else 100
    out: dict = run_meta(command) | {
        "dtype": str(jnp.dtype(dtype)),
        "image_size": size,
        "latent": params.model.cfg.latent,
        "mvae_params": mvae.param_count(params.model.params),
        "image_decoder_params": mvae.param_count(params.model.params["dec_v"]),
        "slow_every": mv.SLOW_EVERY,
    }
    out["fast_step_us"] = _median_us(jax.jit(mv.step), params, state, obs, goal, n=n)
    out["slow_step_us"] = _median_us(jax.jit(mv.slow_step), params, state, obs, goal, n=n)

    # the same update inside a lax.cond on the vision switch (slow_step uses a select):
    # the cond's own cost, against slow_step_us in this run
    def in_cond(p, s, o, g):
        on = jnp.asarray(p.use_image) > 0
        return jax.lax.cond(on, mv.slow_step, mv.slow_step, p, s, o, g)

    out["slow_step_in_cond_us"] = _median_us(jax.jit(in_cond), params, state, obs, goal, n=n)
    # the decoder's two transposed-conv forms (mvae.UPCONV_METHODS; "auto" picks one)
    for m in ("subpixel", "dilated"):
        pm = params._replace(model=params.model.replace(upconv=m))
        out[f"slow_step_{m}_us"] = _median_us(jax.jit(mv.slow_step), pm, state, obs, goal, n=n)
    # params baked into the compiled function, as a deployed fixed-gain loop has them
    # (maic_jax.realtime): no per-call argument handling of the decoder's weights
    for key, f in (("fast", mv.step), ("slow", mv.slow_step)):
        baked = jax.jit(lambda s, o, g, f=f: f(params, s, o, g))
        out[f"{key}_step_fixed_params_us"] = _median_us(baked, state, obs, goal, n=n)
    out["camera_us"] = _median_us(jax.jit(cam), q, n=n)
    out["camera_mjx_ray_us"] = _median_us(
        jax.jit(_mjx_ray_camera(plant.mj_model, size)), q, n=max(5, n // 10)
    )

    def full_tick(p, s, o, g):
        o = o._replace(image=cam(o.q).astype(o.q.dtype))
        return mv.step(p, mv.slow_step(p, s, o, g), o, g)

    out["tick_with_vision_us"] = _median_us(jax.jit(full_tick), params, state, obs, goal, n=n)
    save_partial("vae", out)
    for b in batches:
        out.setdefault("batched", {})[str(b)] = _batched(params, cam, q, goal, b, max(5, n // 10))
        save_partial("vae", out)

    if not rollouts:
        return out
    sc = scen.quick(scen.get("vanilla"))
    dur = 0.2 if quick else 1.0
    batches = (1, 8) if quick else ((1, 16) if out["platform"] == "cpu" else (1024,))
    thr = {}
    for name in ("maic-vae", "maic-vae-ablated"):
        ctrl = get(name)
        p = params if name == "maic-vae" else params._replace(use_image=0.0)
        tm = rollout.timing(sc, plant.dt, dur, 10, ctrl.slow_every)
        runner = rollout.make_runner(plant, ctrl, tm, camera=cam, log=False)
        goals = rollout.make_goals(sc, ctrl.senses, dtype, cam)
        thr[name] = {}
        for b in batches:
            keys = jax.random.split(jax.random.PRNGKey(0), 2 * b)
            dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys[:b])
            q0 = jnp.asarray(sc.start, dtype)
            args = (p, dists, keys[b:], plant.model, goals, q0)
            call = call_times(lambda f=runner, a=args: f(*a))
            thr[name][str(b)] = {
                "arm_steps_per_s": b * tm.n_steps / float(call.seconds[0]),
                "first_call_s": call.first_s,
                "diverged": int(np.sum(np.asarray(call.carry.flags["diverged"]))),
            }
            save_partial("vae", out | {"rollout": thr})
    out["rollout"] = thr
    out["rollout_duration_s"] = dur
    return out


if __name__ == "__main__":
    import json
    import sys

    print(
        json.dumps(
            run(
                command="python -m bench.vae " + " ".join(sys.argv[1:]),
                quick="--quick" in sys.argv,
                rollouts="--no-rollouts" not in sys.argv,
                checkpoint=next(
                    (a.split("=", 1)[1] for a in sys.argv if a.startswith("--checkpoint=")), None
                ),
                batches=next(
                    (
                        tuple(int(x) for x in a.split("=", 1)[1].split(","))
                        for a in sys.argv
                        if a.startswith("--batches=")
                    ),
                    (),
                ),
            ),
            indent=1,
        )
    )
