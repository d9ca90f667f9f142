"""Small GPU measurements that fit a short device call.

    python -m bench.gpu_partial latency maic-vae aic     # -> step_latency_partial-<platform>.json
    python -m bench.gpu_partial mpc                      # -> mpc_partial-<platform>.json
    python -m bench.gpu_partial plant 131072 524288      # -> plant_partial-<platform>.json

Each part calls the same functions as its full benchmark (``bench.step_latency.measure``,
``bench.mpc._single`` / ``_batched``, ``bench.plant.mjx_throughput``) with fewer calls and
sizes, and rewrites its JSON after every item, so a call cut short keeps what it measured.
``--out DIR`` (default ``$OUT`` or ``bench/results``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import maic_jax  # noqa: F401  (XLA flags before jax starts)
from bench.common import run_meta
from maic_jax import precision


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.gpu_partial", description=__doc__)
    ap.add_argument("part", choices=["latency", "mpc", "plant"])
    ap.add_argument("items", nargs="*", help="controller names (latency) or batch sizes (plant)")
    ap.add_argument("--out", default=os.environ.get("OUT", "bench/results"))
    args = ap.parse_args(argv)
    precision.configure()
    import jax

    dtype = precision.float_dtype()
    cmd = "python -m bench.gpu_partial " + " ".join(argv if argv is not None else sys.argv[1:])
    out = run_meta(cmd)
    name = "step_latency" if args.part == "latency" else args.part
    path = Path(args.out) / f"{name}_partial-{jax.default_backend()}.json"
    path.parent.mkdir(parents=True, exist_ok=True)

    def save() -> None:
        path.write_text(json.dumps(out, indent=1, default=float))
        print(json.dumps(out, default=float), flush=True)

    if args.part == "latency":
        from bench import step_latency

        out["n_calls"] = 300
        for name in args.items or ["aic"]:
            t = time.perf_counter()
            try:
                out[name] = step_latency.measure(name, 300, 30)
            except Exception as e:  # noqa: BLE001  (report, go on with the others)
                out[name] = {"error": repr(e)[:300]}
            out[name + "_wall_s"] = time.perf_counter() - t
            save()
    elif args.part == "mpc":
        from bench import mpc as bench_mpc
        from maic_jax.controllers import mpc

        p = mpc.default_params()
        out["single"] = bench_mpc._single(p, 20, dtype)
        save()
        out["batched"] = bench_mpc._batched(p, (8192,), 5, dtype)
        save()
    else:
        from bench import plant as bench_plant

        out["n_steps"] = 200
        out["rows"] = []
        for n in [int(v) for v in args.items] or [131072]:
            sps = bench_plant.mjx_throughput(n, 200, dtype)
            out["rows"].append({"batch": n, "arm_steps_per_s": sps})
            save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
