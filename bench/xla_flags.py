"""XLA:GPU flags against the closed loop's per-tick latency: the inertial plant (the bottle's
constraint solve, the reproduction's slowest cells) and the vanilla plant, each under a PD law
toward goal 1, ``--batch`` arms, one process per flag set (XLA reads ``XLA_FLAGS`` once).

At a few hundred arms a tick is bound by kernel launches and the Newton solver's
``while_loop`` (its condition is read back on the host every iteration), not by arithmetic;
CUDA-graph command buffers that take the loops (``WHILE``, ``CONDITIONAL``) can remove both.
Baseline, same run: XLA's default flags. Every row also records the largest joint difference
from the baseline's trajectory (``max_abs_dq_rad``), so a flag that changes the numbers shows.

    python -m bench.xla_flags --out DIR [--batch 256] [--steps 4000]   (xla_flags-gpu.json)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

#: name -> XLA_FLAGS added to the environment's (None: the baseline, XLA's defaults)
FLAG_SETS = {
    "default": None,
    "command_buffers_off": "--xla_gpu_enable_command_buffer=",
    "command_buffers_with_loops": (
        "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
    ),
    "command_buffers_with_loops_min1": (
        "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,"
        "WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
    ),
}


def _child(plant_name: str, batch: int, steps: int, npy: str) -> dict:
    """One measurement in this process: compile, then the best of 3 calls."""
    from maic_jax import precision

    precision.configure()

    from bench.common import call_times
    from bench.inertial_solver import pd_rollout
    from maic_jax import scenarios as scen
    from maic_jax.reproduce import draws

    sc = scen.get(plant_name)
    plant = scen.build_plant(sc)
    drawn = draws.draw_arms(sc, plant, batch, 0)
    axes = draws.model_in_axes(plant.model) if drawn.model is not None else None
    model = drawn.model if drawn.model is not None else plant.model
    f = pd_rollout(plant, axes, steps)
    t0 = time.perf_counter()
    calls = call_times(lambda: f(model, drawn.dist, drawn.keys))
    np.save(npy, np.asarray(calls.carry)[..., :7])
    best = float(np.min(calls.seconds))
    return {
        "first_call_s": calls.first_s,
        "best_s": best,
        "us_per_tick": 1e6 * best / steps,
        "arm_steps_per_s": batch * steps / best,
        "wall_s": time.perf_counter() - t0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--plants", default="inertial,vanilla")
    ap.add_argument("--sets", default=",".join(FLAG_SETS))
    ap.add_argument("--timeout", type=int, default=150, help="seconds per measurement")
    ap.add_argument("--child", nargs=2, metavar=("PLANT", "NPY"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(_child(a.child[0], a.batch, a.steps, a.child[1])))
        return 0
    os.makedirs(a.out, exist_ok=True)
    rows = []
    for plant_name in a.plants.split(","):
        base_q = None
        for name in a.sets.split(","):
            env = dict(os.environ)
            if FLAG_SETS[name]:
                env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + FLAG_SETS[name]).strip()
            npy = os.path.join(a.out, f"q_{plant_name}_{name}.npy")
            cmd = [sys.executable, "-m", "bench.xla_flags", "--out", a.out, "--batch",
                   str(a.batch), "--steps", str(a.steps), "--child", plant_name, npy]  # fmt: skip
            row = {"plant": plant_name, "flags": name, "xla_flags": FLAG_SETS[name]}
            try:
                p = subprocess.run(cmd, env=env, capture_output=True, text=True,
                                   timeout=a.timeout)  # fmt: skip
                if p.returncode == 0:
                    row.update(json.loads(p.stdout.strip().splitlines()[-1]))
                    q = np.load(npy)
                    if base_q is None and name == "default":
                        base_q = q
                    elif base_q is not None:
                        row["max_abs_dq_rad"] = float(np.max(np.abs(q - base_q)))
                else:
                    row["error"] = (p.stderr.strip().splitlines() or ["?"])[-1][:300]
            except subprocess.TimeoutExpired:
                row["error"] = f"timed out after {a.timeout} s"
            print(json.dumps(row), flush=True)
            rows.append(row)
    from maic_jax import precision

    precision.configure()  # as in the children, so the file states their precision
    import jax

    platform = jax.default_backend()
    doc = {
        "rows": rows,
        "batch": a.batch,
        "n_steps": a.steps,
        "platform": platform,
        "device_kind": jax.devices()[0].device_kind,
        "cpu_count": os.cpu_count(),
        "jax_version": jax.__version__,
        "x64": bool(jax.config.jax_enable_x64),
        "date": time.strftime("%Y-%m-%d"),
        "command": "python -m bench.xla_flags " + " ".join(argv or sys.argv[1:]),
    }
    name = f"xla_flags-{'cpu' if platform == 'cpu' else 'gpu'}.json"
    with open(os.path.join(a.out, name), "w") as f:
        json.dump(doc, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
