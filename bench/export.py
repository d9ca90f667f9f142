"""Exported controller step latency against the in-library jitted step (issue 8).

Single arm (batch 1), warm, one tick per call with the state carried from the previous
call, inputs already on the device, output waited for (``block_until_ready``). Three ways
of calling the same step, interleaved in blocks of :data:`BLOCK` calls so that machine load
hits them alike:

- ``library``: ``jax.jit(jax.vmap(ctrl.step, in_axes=(None, 0, 0, 0)))(params, ...)``;
- ``exported_raw``: the deserialised artifact's ``jax.jit(exported.call)`` (flat arrays);
- ``exported_loader``: ``export_loader.LoadedController.step`` (input checks included).

The compiled code is the same StableHLO, so ``library`` and ``exported_raw`` should be
equal up to dispatch noise; the loader adds its shape and dtype checks.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import maic_jax  # noqa: F401  (XLA flags before jax initialises)

#: Calls of one way in a row before the next way's (a block's own loop is the tight one of
#: ``bench.common.call_times``; blocks of a few ms keep the machine's load alike for all).
BLOCK = 50


def _loader():
    from maic_jax import export

    return export.loader_module()


def bench_one(name: str, n_calls: int, workdir: Path) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench.common import call_times, latency_stats
    from maic_jax import controllers, export
    from maic_jax.types import Goal, Obs

    L = _loader()
    ctrl = controllers.get(name)
    params = ctrl.default_params()
    art = L.load(export.export(name, workdir / name, params, platforms=("cpu", "cuda")))
    fdt = jnp.dtype(art.dtype)
    p = export.cast_params(params, fdt)
    rng = np.random.default_rng(0)
    home = np.array([0.31, -0.47, 0.38, -2.16, 0.14, 1.71, 1.28])
    obs = {"q": jnp.asarray(home[None], fdt), "dq": jnp.zeros((1, 7), fdt)}
    init_in = art.metadata["functions"]["init"]["inputs"][-len(art.readings) :]
    for f, spec in zip(art.readings, init_in, strict=True):
        if f not in obs:
            shape = [1 if isinstance(d, str) else d for d in spec["shape"]]
            obs[f] = jnp.asarray(rng.uniform(0, 1, shape), fdt)
    goal = {f: obs[f] for f in art.goal_fields}
    goal["q"] = jnp.asarray((home + 0.1)[None], fdt)

    lib_init = jax.jit(jax.vmap(ctrl.init, in_axes=(None, 0)))
    lib_step = jax.jit(jax.vmap(ctrl.step, in_axes=(None, 0, 0, 0)))
    o, g = Obs(**obs), Goal(**goal)
    s_lib = lib_init(p, o)
    s_exp = art.init(obs)
    raw = art.functions["step"].call
    flat_og = [obs[f] for f in art.readings] + [goal[f] for f in art.goal_fields]
    state = {"lib": s_lib, "raw": tuple(s_exp), "loader": tuple(s_exp)}

    def call_lib():
        state["lib"], tau = lib_step(p, state["lib"], o, g)
        tau.block_until_ready()

    def call_raw():
        out = raw(*state["raw"], *flat_og)
        out[-1].block_until_ready()
        state["raw"] = out[:-1]

    def call_loader():
        state["loader"], tau = art.step(state["loader"], obs, goal)
        tau.block_until_ready()

    calls = {"library": call_lib, "exported_raw": call_raw, "exported_loader": call_loader}
    for f in calls.values():  # compile and warm
        call_times(f, n=0, warm=20)
    times: dict[str, list] = {k: [] for k in calls}
    for start in range(0, n_calls, BLOCK):
        for k, f in calls.items():
            times[k].extend(call_times(f, n=min(BLOCK, n_calls - start), warm=0).seconds)
    res = {k: latency_stats(v) for k, v in times.items()}
    res["raw_over_library_median"] = res["exported_raw"]["median_us"] / res["library"]["median_us"]
    res["artifact_kB"] = art.metadata["functions"]["step"]["bytes"] / 1e3
    return res


def run(quick: bool = False) -> dict:
    import jax

    from maic_jax import controllers, precision

    precision.configure()
    names = controllers.names()
    if quick:
        names = [n for n in ("aic", "ic") if n in names][:1]
    n_calls = 300 if quick else 2000
    results, skipped = {}, {}
    with tempfile.TemporaryDirectory(prefix="maic-bench-export-") as tmp:
        for name in names:
            try:
                controllers.get(name).default_params()
            except ValueError as e:  # e.g. a learned model not trained in this checkout
                skipped[name] = str(e)
                continue
            results[name] = bench_one(name, n_calls, Path(tmp))
    return {
        "platform": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "dtype": "float64" if jax.config.jax_enable_x64 else "float32",
        "batch": 1,
        "n_calls": n_calls,
        "load_average": list(os.getloadavg()),
        "results": results,
        "skipped": skipped,
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
