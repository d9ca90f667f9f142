"""MAIC-VAE with its image decoder in TF32, emulated on the CPU: the visual drive and the
closed-loop cells against full float32 products.

On NVIDIA cards ``mvae.Model.image_precision = "tensorfloat32"`` multiplies the decoder's
convolutions and matrices with inputs rounded to TF32 (8 exponent bits, 10 mantissa bits)
and float32 sums. A CPU has no TF32, so :func:`tf32_emulated` rewrites a function's jaxpr:
every ``dot_general`` and ``conv_general_dilated`` gets its float32 operands rounded to
TF32 (``lax.reduce_precision``, round to nearest) and computes the rest in full precision.
It rounds the products of the decoder's VJP too (they are in the traced jaxpr), as the
card does. The card's sums run in another order, which this does not imitate: it measures
the rounding of the inputs only. The rest computes as the CPU's precision policy has it
(float64, the decoder in float32: ``mvae.Model.image_dtype``); XLA:CPU ignores the model's
``image_precision``, so the unemulated run is the full-precision one.

Figures (``bench/results/vae_tf32-cpu.json``):

- ``drive``: the visual drive of ``maic-vae``'s slow step at the batch of ``bench/vae.py``'s
  batched rows (arms near HOME, belief fitted to the first frame), emulated against exact:
  the median and largest relative difference per arm, to set beside the card's own
  ``tf32_drive_rel_err`` (``vae_full_batched-gpu.json``);
- ``rows``: the reproduction's cells of ``maic-vae`` run twice, exact and emulated (the
  same arms, draws and seed, :func:`maic_jax.reproduce.run.run_group`): per experiment and
  phase, the mean RMSE over arms of both and the largest difference of one arm's RMSE.

Run: ``python -m bench --only vae_tf32`` (4 arms a cell, vanilla and human, the quick
protocol; ``MAIC_JAX_MVAE`` selects the MVAE, by default the repository's
``checkpoints/mvae-full``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jex_core

from maic_jax import precision

#: Primitives whose float32 operands TF32 rounds.
PRODUCTS = ("dot_general", "conv_general_dilated")
#: The cells' metrics compared (per arm; see :func:`maic_jax.metrics.arm_metrics`).
METRICS = (
    "goal_rmse_full", "goal_rmse_transient", "goal_rmse_steady", "perception_rmse_full",
    "image_mean_full",
)  # fmt: skip
FULL_MVAE = Path(__file__).resolve().parents[1] / "checkpoints" / "mvae-full"


def to_tf32(x: jax.Array) -> jax.Array:
    """x rounded to TF32 (10 mantissa bits, float32's exponent), if float32; else x."""
    if jnp.result_type(x) != jnp.float32:
        return x
    return lax.reduce_precision(x, exponent_bits=8, mantissa_bits=10)


def _sub_jaxpr(params: dict):
    for k in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        if k in params:
            return params[k]
    return None


def _eval(jaxpr, consts, args):
    env: dict = {}

    def read(v):
        return v.val if isinstance(v, jex_core.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts, strict=True):
        env[v] = x
    for v, x in zip(jaxpr.invars, args, strict=True):
        env[v] = x
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        sub = _sub_jaxpr(eqn.params)
        if name in PRODUCTS:
            outs = eqn.primitive.bind(*[to_tf32(x) for x in ins], **eqn.params)
        elif sub is not None and name in ("pjit", "jit", "closed_call", "custom_jvp_call",
                                           "custom_vjp_call", "checkpoint", "remat"):  # fmt: skip
            # inline the call: its products are rounded like the others (a custom rule's
            # own derivative is not needed, nothing differentiates the result)
            inner = sub.jaxpr if hasattr(sub, "jaxpr") else sub
            inner_consts = sub.consts if hasattr(sub, "consts") else []
            outs = _eval(inner, inner_consts, ins)
        elif name in ("scan", "while", "cond"):
            raise NotImplementedError(f"tf32_emulated: no rounding inside {name}")
        else:
            with eqn.ctx.manager:
                outs = eqn.primitive.bind(*ins, **eqn.primitive.get_bind_params(eqn.params))
        if not eqn.primitive.multiple_results:
            outs = [outs]
        for v, x in zip(eqn.outvars, outs, strict=True):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


def tf32_emulated(fun: Callable) -> Callable:
    """``fun`` with every float32 matrix product and convolution taking TF32-rounded inputs.

    Traces ``fun`` at each call (inside ``jit``/``vmap``/``scan`` too) and evaluates its
    jaxpr with the products' operands rounded; calls are inlined, loops and conditionals
    inside ``fun`` are refused (none in a controller's slow step).

    Args:
        fun: a function of pytrees of arrays.

    Returns:
        The function with the same signature and outputs' structure.
    """

    def wrapped(*args):
        closed, shapes = jax.make_jaxpr(fun, return_shape=True)(*args)
        outs = _eval(closed.jaxpr, closed.consts, jax.tree.leaves(args))
        return jax.tree.unflatten(jax.tree.structure(shapes), outs)

    return wrapped


def drive_figures(params, batch: int = 256) -> dict:
    """The visual drive's relative difference per arm, emulated TF32 against exact."""
    from bench.vae import batch_inputs
    from maic_jax import panda
    from maic_jax import plant as plant_lib
    from maic_jax.controllers import maic_vae as mv
    from maic_jax.senses import camera as camera_lib
    from maic_jax.types import Goal

    dtype = precision.float_dtype()
    cam = camera_lib.make_camera(plant_lib.make_plant().mj_model, params.model.cfg.image_size)
    gq = jnp.asarray(panda.GOALS[0], dtype)
    goal = Goal(q=gq, image=cam(gq).astype(dtype))
    _, obs, states = batch_inputs(params, cam, jnp.asarray(panda.HOME, dtype), batch)
    axes = (None, 0, 0, None)
    exact = jax.jit(jax.vmap(mv.slow_step, in_axes=axes))(params, states, obs, goal).drive
    emu = jax.jit(jax.vmap(tf32_emulated(mv.slow_step), in_axes=axes))
    tf = emu(params, states, obs, goal).drive
    err = np.linalg.norm(np.asarray(tf - exact), axis=-1) / np.maximum(
        np.linalg.norm(np.asarray(exact), axis=-1), 1e-30
    )
    return {
        "batch": batch,
        "rel_err_median": float(np.median(err)),
        "rel_err_max": float(np.max(err)),
        "drive_norm_median": float(np.median(np.linalg.norm(np.asarray(exact), axis=-1))),
    }


def cell_figures(
    experiments: list[str], n_arms: int, duration_s: float | None, seed: int = 0
) -> dict:
    """maic-vae's cells exact and emulated: mean RMSE per experiment and phase, and the
    largest difference of one arm's RMSE between the two."""
    from maic_jax import controllers as registry
    from maic_jax.reproduce import draws as draws_lib
    from maic_jax.reproduce import run as run_lib

    ctrl = registry.get("maic-vae")
    params = run_lib.controller_params("maic-vae")
    emulated = ctrl._replace(slow_step=tf32_emulated(ctrl.slow_step))
    scs = run_lib._protocol(experiments, quick=True)
    out: dict = {}
    cells = {}
    for label, c in (("exact", ctrl), ("tf32", emulated)):
        t0 = time.perf_counter()
        cells[label] = run_lib.run_group(
            [c], [params], scs, n_arms=n_arms, seed=seed, duration_s=duration_s,
            ranges=draws_lib.DrawRanges(),
        )  # fmt: skip
        out[f"{label}_s"] = time.perf_counter() - t0
    rows = []
    for sc in scs:
        a = cells["exact"][("maic-vae", sc.name)].arms
        b = cells["tf32"][("maic-vae", sc.name)].arms
        for key in METRICS:
            x, y = np.asarray(a[key], float), np.asarray(b[key], float)
            rows.append({
                "experiment": sc.name,
                "metric": key,
                "exact_mean": float(np.mean(x)),
                "tf32_mean": float(np.mean(y)),
                "max_abs_diff": float(np.max(np.abs(x - y))),
                "max_rel_diff": float(np.max(np.abs(x - y) / np.maximum(np.abs(x), 1e-30))),
            })  # fmt: skip
        out["failed"] = out.get("failed", 0) + int(np.sum(b["failed"]) - np.sum(a["failed"]))
    out["rows"] = rows
    return out


def run(quick: bool = False) -> dict:
    """The drive's figures and the cells of 4 arms on vanilla and human (quick protocol);
    ``quick``: 2 arms, vanilla, the first 2 s of the quick protocol."""
    precision.configure()
    if "MAIC_JAX_MVAE" not in os.environ and FULL_MVAE.exists():
        os.environ["MAIC_JAX_MVAE"] = str(FULL_MVAE)
    from maic_jax.controllers import maic_vae as mv

    params = mv.default_params()
    arms, experiments = (2, ["vanilla"]) if quick else (4, ["vanilla", "human"])
    result = {
        "mvae": os.environ.get("MAIC_JAX_MVAE", str(mv.DEFAULT_CHECKPOINT)),
        "protocol": "quick",
        "arms_per_cell": arms,
        "drive": drive_figures(params, 16 if quick else 256),
    }
    return result | cell_figures(experiments, arms, 2.0 if quick else None)
