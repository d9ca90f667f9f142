"""The benchmark record of a ``maic reproduce`` folder: its invocations' wall times, the cells
done, and each rollout's build, compile and run seconds, as bench/results JSON.

    python scripts/reproduce_record.py RUN_DIR --out bench/results/reproduce-gpu.json \
        --device "NVIDIA H200" [--previous OLD.json] [--limit-s 520 --limit-command "..."]
        [--note "..."]

A reproduce run is not a ``bench/`` module (it takes many minutes and resumes across device
calls); this reads what the run wrote. ``--limit-s`` records an invocation stopped at that
time limit (it logs nothing itself): its command, the limit as its wall time, and the cells it
left (those not logged by another invocation), placed before the logged invocations (the
ones that resumed it); repeat the pair for several, in the order they ran. ``--previous``
prepends the invocations of an earlier record (cells made in another folder and copied in).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from maic_jax.reproduce.run import DEFAULT_CONTROLLERS, DEFAULT_EXPERIMENTS


def record(
    run_dir: Path,
    *,
    device: str,
    limits: list[tuple[float, str]] = (),
    previous: list[dict] = (),
    note: str | None = None,
) -> dict:
    """The record of ``run_dir`` (see the module docstring).

    Args:
        run_dir: a folder written by ``maic reproduce``.
        device: the device, in words (e.g. the card).
        limits: (time limit, command) of each invocation stopped at its limit.
        previous: invocations of an earlier record, put first.
        note: a sentence on the run.

    Returns:
        The JSON-able record.
    """
    saved = json.loads((run_dir / "config.json").read_text())
    config = saved["config"]
    cells = [json.loads(p.read_text()) for p in sorted((run_dir / "cells").glob("*.json"))]
    cells = [c for c in cells if c.get("config_hash") == saved["hash"]]
    inv_path = run_dir / "invocations.jsonl"
    invocations = [
        json.loads(line) for line in inv_path.read_text().splitlines() if line.strip()
    ] if inv_path.exists() else []  # fmt: skip
    # a stopped invocation logs nothing and the next one resumes its cells, so the stopped
    # ones go before the logged ones, in the order given
    stopped = [{"command": c, "wall_s": float(t), "timed_out": True} for t, c in limits]
    if len(stopped) == 1 and not previous:  # the cells not logged are that invocation's
        stopped[0]["cells_run"] = len(cells) - sum(i.get("cells_run", 0) for i in invocations)
    invocations = [*previous, *stopped, *invocations]
    rollouts = {}
    for c in cells:  # one rollout per controller (or controllers side by side) and group
        key = f"{' + '.join(c.get('rollout') or [c['controller']])}: {', '.join(c['group'])}"
        rollouts[key] = {k: round(float(v), 1) for k, v in c["seconds"].items()}
    n_total = len(DEFAULT_CONTROLLERS) * len(DEFAULT_EXPERIMENTS)
    out = {
        "platform": "gpu" if config["backend"] != "cpu" else "cpu",
        "device_kind": device,
        "jax_version": config["jax"],
        "x64": config["precision"] == "float64",
        "date": time.strftime("%Y-%m-%d"),
        "command": " ; ".join(dict.fromkeys(i["command"] for i in invocations if i["command"])),
        "invocations": invocations,
        "wall_s": round(sum(i["wall_s"] for i in invocations), 1),
        "arms_per_cell": config["n_arms"],
        "cells": n_total,
        "cells_done": len(cells),
        "complete": len(cells) == n_total,
        "rollouts_s": rollouts,
    }
    if note:
        out["note"] = note
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the JSON file to write")
    p.add_argument("--device", required=True, help="the device, in words (e.g. the card)")
    p.add_argument("--limit-s", type=float, action="append", default=[])
    p.add_argument("--limit-command", action="append", default=[])
    p.add_argument("--previous", type=Path, default=None, help="an earlier record's JSON")
    p.add_argument("--note", default=None)
    p.add_argument("--cpu-count", type=int, default=16, help="the run machine's CPUs (16)")
    a = p.parse_args(argv)
    if not (a.run_dir / "config.json").exists():
        p.error(f"{a.run_dir} is not a maic reproduce folder (no config.json)")
    if len(a.limit_s) != len(a.limit_command):
        p.error("give one --limit-command per --limit-s")
    previous = json.loads(a.previous.read_text())["invocations"] if a.previous else []
    rec = record(
        a.run_dir, device=a.device, limits=list(zip(a.limit_s, a.limit_command, strict=True)),
        previous=previous, note=a.note,
    )  # fmt: skip
    rec["host"] = os.environ.get("BENCH_HOST", "device machine")
    rec["cpu_count"] = a.cpu_count
    a.out.write_text(json.dumps(rec, indent=1) + "\n")
    print(f"wrote {a.out}: {rec['cells_done']}/{rec['cells']} cells, {rec['wall_s']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
