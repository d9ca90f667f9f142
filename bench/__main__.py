"""Run every benchmark, write JSON, render docs/benchmarks.md.

    python -m bench [--quick] [--only plant,step_latency] [--out bench/results] [--render-only]
    python -m bench --only closed_loop --controllers aic --batches 1024,131072 --steps 100

Each module ``bench/<name>.py`` with ``run(quick: bool, **options) -> dict`` is one
benchmark; the options below are passed to ``run`` as keyword arguments where given (each
module's ``run`` says which it takes, and a benchmark asked for an option it does not take
is an error). Results go to ``<out>/<name>[_<tag>]-<platform>.json`` (a GPU run brought
back from the device machine lands beside the CPU ones); ``docs/benchmarks.md`` is
rendered from every JSON file there.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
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


def _positive(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return n


def _positives(text: str) -> list[int]:
    return [_positive(v) for v in text.split(",")]


def _names(text: str) -> list[str]:
    return [v for v in text.split(",") if v]


#: The benchmarks' options: flag, ``run`` keyword, parser, help.
OPTIONS = (
    ("--controllers", "controllers", _names, "comma list of controllers (or plant floors)"),
    ("--batches", "batches", _positives, "comma list of batch sizes (arms)"),
    ("--steps", "steps", _positive, "ticks per rollout"),
    ("--arm-chunk", "arm_chunk", _positive, "arms a chunk of one rollout program"),
    ("--arm-chunks", "arm_chunks", _positives, "comma list of chunk sizes to compare"),
    ("--repeats", "repeats", _positive, "timed calls (or rounds) per case"),
    ("--points", "points", _positive, "gain-search points"),
)


def parse(argv=None) -> argparse.Namespace:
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
    ap.add_argument("--tag", default="", help="results to <name>_<tag>-<platform>.json")
    for flag, dest, kind, text in OPTIONS:
        ap.add_argument(flag, dest=dest, type=kind, default=None, help=text)
    return ap.parse_args(argv)


def options_for(run, args: argparse.Namespace) -> dict:
    """The options given on the command line, as ``run``'s keyword arguments; ValueError
    naming the first one ``run`` does not take."""
    given = {dest: getattr(args, dest) for _, dest, _, _ in OPTIONS}
    given = {k: v for k, v in given.items() if v is not None}
    takes = inspect.signature(run).parameters
    for flag, dest, _, _ in OPTIONS:
        if dest in given and dest not in takes:
            raise ValueError(f"{flag} is not an option of {run.__module__}")
    return given


#: Environment variables that options used to be read from -> the flag that replaced them.
RETIRED_ENV = {
    "BENCH_CONTROLLERS": "--controllers",
    "BENCH_BATCHES": "--batches",
    "BENCH_STEPS": "--steps",
    "BENCH_ARM_CHUNK": "--arm-chunk",
    "BENCH_ARM_CHUNKS": "--arm-chunks",
    "BENCH_REPEATS": "--repeats",
    "BENCH_PLANTS": "nothing (there is one plant)",
}


def main(argv=None) -> int:
    for name, flag in RETIRED_ENV.items():
        if name in os.environ:
            print(f"python -m bench: error: {name} is not read; use {flag}", file=sys.stderr)
            return 2
    args = parse(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.docs is None:
        default_out = out.resolve() == (HERE / "results").resolve()
        args.docs = str(
            HERE.parent / "docs" / "benchmarks.md" if default_out else out / "benchmarks.md"
        )
    if not args.render_only:
        from bench import common

        common.TAG = args.tag
        try:
            rc = run_benchmarks(args, "python -m bench " + " ".join(argv or sys.argv[1:]), out)
        finally:
            common.TAG = ""
        if rc:
            return rc
    from bench import render

    render.render(out, Path(args.docs))
    print(f"[bench] wrote {args.docs}", file=sys.stderr)
    return 0


def run_benchmarks(args: argparse.Namespace, command: str, out: Path) -> int:
    """Run the benchmarks asked for, each result to its JSON file in ``out``; 2 where the
    command line asks for an unknown benchmark or an option one does not take."""
    from maic_jax import precision

    precision.configure()
    import jax

    from bench import common

    names = args.only.split(",") if args.only else modules()
    unknown = set(names) - set(modules())
    if unknown:
        print(f"bench: error: unknown benchmark(s) {sorted(unknown)}", file=sys.stderr)
        return 2
    runs, broken = {}, {}
    for name in names:
        try:
            runs[name] = importlib.import_module(f"bench.{name}").run
        except Exception:  # reported as its result; the others still run
            traceback.print_exc()
            broken[name] = {"error": traceback.format_exc(limit=3)}
    try:
        options = {name: options_for(run, args) for name, run in runs.items()}
    except ValueError as e:
        print(f"bench: error: {e}", file=sys.stderr)
        return 2
    plat = jax.default_backend()
    for name in names:
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            res = broken.get(name) or runs[name](quick=args.quick, **options[name])
        except Exception:  # a broken benchmark must not hide the others
            traceback.print_exc()
            res = {"error": traceback.format_exc(limit=3)}
        wall = time.perf_counter() - t0
        meta = common.run_meta(command)
        for key in ("platform", "device_kind"):  # a module may name its own
            res.setdefault(key, meta.pop(key))
        res.update(meta, wall_s=wall)
        path = out / f"{common.result_name(name)}-{plat}.json"
        path.write_text(json.dumps(res, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
