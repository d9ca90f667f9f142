"""Run every benchmark, write JSON, render docs/benchmarks.md.

    python -m bench [--quick] [--only plant,step_latency] [--out bench/results] [--render-only]

Each module ``bench/<name>.py`` with ``run(quick: bool) -> dict`` is one benchmark. Results go
to ``<out>/<name>-<platform>.json`` (a GPU run brought back from the device machine lands
beside the CPU ones); ``docs/benchmarks.md`` is rendered from every JSON file there.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import time
import traceback
from pathlib import Path

import maic_jax  # noqa: F401  (XLA flags first)

HERE = Path(__file__).resolve().parent
SKIP = {"__main__", "render", "common", "gpu_partial"}


def modules() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules([str(HERE)]) if m.name not in SKIP)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI-sized)")
    ap.add_argument("--only", default=None, help="comma list of benchmark names")
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--render-only", action="store_true")
    ap.add_argument(
        "--docs",
        default=None,
        help="page to render (default: docs/benchmarks.md for the default --out, else "
        "<out>/benchmarks.md, so a scratch run never overwrites the project's page)",
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.docs is None:
        default_out = out.resolve() == (HERE / "results").resolve()
        args.docs = str(
            HERE.parent / "docs" / "benchmarks.md" if default_out else out / "benchmarks.md"
        )
    if not args.render_only:
        from maic_jax import precision

        precision.configure()
        import jax

        names = args.only.split(",") if args.only else modules()
        unknown = set(names) - set(modules())
        if unknown:
            print(f"bench: error: unknown benchmark(s) {sorted(unknown)}", file=sys.stderr)
            return 2
        from bench.common import run_meta

        plat = jax.default_backend()
        for name in names:
            print(f"[bench] {name} ...", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            try:
                res = importlib.import_module(f"bench.{name}").run(quick=args.quick)
            except Exception:  # a broken benchmark must not hide the others
                traceback.print_exc()
                res = {"error": traceback.format_exc(limit=3)}
            wall = time.perf_counter() - t0
            meta = run_meta("python -m bench " + " ".join(argv or sys.argv[1:]))
            for key in ("platform", "device_kind"):  # a module may name its own
                res.setdefault(key, meta.pop(key))
            res.update(meta, wall_s=wall)
            (out / f"{name}-{plat}.json").write_text(json.dumps(res, indent=2, default=float))
    from bench import render

    render.render(out, Path(args.docs))
    print(f"[bench] wrote {args.docs}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
