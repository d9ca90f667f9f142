"""Render docs/benchmarks.md from bench/results/*.json (tables + a throughput plot).

One section per benchmark module with one compact table: a row per case, its ``result``
(the file's name ``<name>[_<tag>]`` without the platform and a card tag such as ``_h100``)
and its ``device`` (the card). Of each result name only the latest file of each device kind
is rendered (an older one is named, not rendered). Under the table, per file: the card,
date, command, the baseline of the same run where the JSON has one, its out-of-memory and
other errors, and its note.
"""

from __future__ import annotations

import ast
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent

HEADER = """# Benchmarks

Rendered by `python -m bench` from the JSON files in `bench/results/` (do not edit by hand;
`PYTHONPATH=. python -m bench --render-only` re-renders it). Why the library is fast, and
what each design choice buys, is `docs/performance.md`.

Per benchmark, the latest result on each device kind: the card is named in every row
(`CPU` is the project's 2-core x86 VM, float64; the GPUs are one NVIDIA H100 80GB HBM3 or
one NVIDIA H200, float32; GPU results dated up to 2026-12-21 multiplied float32 matrices in
TF32, XLA's default on those cards then, where `maic_jax/precision.py` now asks for full
float32 but in the MVAE's image decoder, which multiplies in TF32 by default,
`mvae.Model.image_precision`), its command is under the table, and a ratio (`x ...`) is always
against a baseline measured in the same run on the same host, never across runs. The
closed-loop baseline is C MuJoCo stepping the same C model one arm at a time in a Python
loop with the AIC written in numpy. Timings on the CPU vary by about 1.5x between runs, so
only figures of the same run are compared. Rows with `plant` `table` ran the plant that kept
MuJoCo's joint-limit constraint rows; `sweep` is the plant without them, the one plant the
library runs now (`docs/plant.md`). Commands recorded before the benchmarks' options became
flags give them as environment variables (`BENCH_BATCHES=1024` is `--batches 1024`) and name
`bench/gpu_suite.sh` parts by former names, for each of which the suite names the current
part.
"""


def _num(v) -> str:
    if isinstance(v, bool) or v is None:
        return "-" if v is None else str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, (int, float)):
        a = abs(v)
        if a >= 1e9:
            return f"{v / 1e9:.4g}G"
        if a >= 1e6:
            return f"{v / 1e6:.4g}M"
        if a >= 1e4:
            return f"{v / 1e3:.4g}k"
        return f"{v:.4g}"
    return str(v).replace("\n", " ").replace("|", "/")


def _gb(v) -> str:
    return "-" if v is None else f"{v / 1e9:.3g}"


def _us(d) -> float | None:
    return d["median_us"] if isinstance(d, dict) and "median_us" in d else None


def _card(res: dict) -> str:
    kind = str(res.get("device_kind", "?"))
    if kind == "cpu":
        return "CPU"
    m = re.search(r"\b([A-Z]\d{3})\b", kind)
    return m.group(1) if m else kind


def _rows_closed_loop(res):
    for r in res.get("throughput", []):
        yield {
            "controller": r.get("controller"),
            "plant": r.get("plant"),
            "arms": r.get("batch"),
            "chunk": r.get("arm_chunk"),
            "ticks": r.get("n_steps", res.get("n_steps")),
            "arm-steps/s": r.get("arm_steps_per_s"),
            "x baseline": r.get("ratio_vs_c_mujoco_numpy_aic"),
            "GB": _gb(r.get("device_bytes")) if "device_bytes" in r else None,
            "compile s": r.get("compile_s"),
        }


def _rows_arm_chunk(res):
    for r in res.get("by_chunk", []):
        yield {
            "controller": r.get("controller"),
            "plant": r.get("plant"),
            "arms": r.get("batch"),
            "chunk": r.get("arm_chunk") or "one vmap",
            "ticks": r.get("n_steps", res.get("n_steps")),
            "arm-steps/s": r.get("arm_steps_per_s"),
            "x one vmap": r.get("ratio_vs_one_vmap"),
            "page faults a call": r.get("minor_page_faults_per_call"),
        }


def _rows_compile_scaling(res):
    for r in res.get("compile", []):
        yield {
            "controller": r.get("controller"),
            "arms": r.get("batch"),
            "ticks": r.get("n_steps"),
            "compile s": r.get("compile_s"),
            "bytes an arm": r.get("bytes_per_arm"),
            "largest array, elements an arm": r.get("largest_array_elements_per_arm"),
        }


def _rows_plant(res):
    for r in res.get("throughput", res.get("rows", [])):
        yield {
            "dtype": r.get("dtype"),
            "arms": r.get("batch"),
            "arm-steps/s": r.get("arm_steps_per_s"),
            "x baseline": r.get("ratio_vs_c_mujoco"),
        }


def _rows_inertial_solver(res):
    for r in res.get("rows", []):
        yield {
            "arms": r.get("batch"),
            "arm-steps/s, capped": r.get("capped_arm_steps_per_s"),
            "arm-steps/s, MuJoCo default": r.get("default_arm_steps_per_s"),
            "x baseline": r.get("speedup"),
            "max abs difference, arm joint rad": r.get("max_abs_dq_arm_rad"),
            "max abs difference, water m": r.get("max_abs_dwater_m"),
            "max abs difference, arm rad or water m": r.get(
                "max_abs_dqpos", r.get("max_abs_dq_rad")
            ),
        }


def _rows_step_latency(res):
    for name, c in res.get("controllers", {}).items():
        yield {
            "controller": name,
            "step us": _us(c.get("step")),
            "packed us": _us(c.get("step_packed")),
            "packed, sync us": _us(c.get("step_packed_sync")),
            "tick us": _us(c.get("step_tick")),
            "tick, sync us": _us(c.get("step_tick_sync")),
            "tick, numpy I/O us": _us(c.get("step_tick_host_io")),
            "in a scan us": c.get("in_scan_us_per_step"),
        }


def _rows_vae(res):
    keys = (
        ("fast step us", "fast_step_us"),
        ("visual update us", "slow_step_us"),
        ("update in a cond us", "slow_step_in_cond_us"),
        ("sub-pixel us", "slow_step_subpixel_us"),
        ("dilated us", "slow_step_dilated_us"),
        ("camera us", "camera_us"),
        ("camera + update + step us", "tick_with_vision_us"),
    )
    yield {"latent": res.get("latent"), **{label: res.get(k) for label, k in keys}}
    for arms, b in res.get("batched", {}).items():  # bench.vae --batches=...
        yield {
            "latent": res.get("latent"),
            "arms": int(arms),
            "camera ms": b.get("camera_ms"),
            "1 kHz step ms": b.get("fast_step_ms"),
            "visual update ms": b.get("slow_step_ms"),
            "visual update, TF32 ms": b.get("slow_step_tf32_ms"),
            "TF32 drive rel. diff (max)": b.get("tf32_drive_rel_err"),
            "TF32 drive rel. diff (median)": b.get("tf32_drive_rel_err_median"),
        }


def _rows_vae_tf32(res):
    d = res.get("drive", {})
    yield {
        "what": f"visual drive, {d.get('batch')} arms",
        "rel. diff (median)": d.get("rel_err_median"),
        "rel. diff (max)": d.get("rel_err_max"),
    }
    for r in res.get("rows", []):
        yield {
            "what": f"{r['experiment']} {r['metric']}, {res.get('arms_per_cell')} arms",
            "float32 mean": r.get("exact_mean"),
            "TF32 mean": r.get("tf32_mean"),
            "largest arm diff": r.get("max_abs_diff"),
            "rel. diff (max)": r.get("max_rel_diff"),
        }


def _rows_mpc(res):
    lapack = res.get("batched_lapack", {})
    for arms, b in res.get("batched", {}).items():
        yield {
            "arms": int(arms),
            "ms a call": b.get("median_ms"),
            "plans/s": b.get("plans_per_s"),
            "plans/s, jax.scipy.linalg": lapack.get(arms, {}).get("plans_per_s"),
            "compile s": b.get("compile_s"),
        }


def _rows_mpaif(res):
    period = res.get("budget", {}).get("plan_period_ms")
    for name, key in (("mpaif", "single"), ("mpaif-gp", "single_gp")):
        d = res.get(key)
        if d:
            yield {
                "case": f"{name} plan, 1 arm",
                "ms (median)": d.get("median_ms"),
                "ms (p90)": d.get("p90_ms"),
                "share of the plan period": d["median_ms"] / period if period else None,
                "compile s": d.get("compile_s"),
            }
    for arms, b in res.get("batched", {}).items():
        yield {
            "case": f"mpaif plans, {arms} arms",
            "ms (median)": b.get("median_ms"),
            "ms (p90)": b.get("p90_ms"),
            "plans/s": b.get("plans_per_s"),
            "compile s": b.get("compile_s"),
        }
    tick = res.get("tick", {})
    if tick:
        yield {
            "case": "mpaif tick between plans",
            "us (median)": tick.get("mpaif", {}).get("median_us"),
            "x AIC tick": tick.get("ratio_median"),
        }


def _rows_xla_flags(res):
    base = {
        r["plant"]: r["us_per_tick"]
        for r in res.get("rows", [])
        if r.get("flags") == "default" and "us_per_tick" in r
    }
    for r in res.get("rows", []):
        us = r.get("us_per_tick")
        yield {
            "plant": r.get("plant"),
            "flags": r.get("flags"),
            "us a tick": us,
            "x default (speed)": base[r["plant"]] / us if us and r.get("plant") in base else None,
            "arm-steps/s": r.get("arm_steps_per_s"),
            "first call s": r.get("first_call_s"),
            "max abs dq vs default": r.get("max_abs_dq_rad"),
            "error": _short_error(r["error"]) if r.get("error") else None,
        }


def _rows_sweeps(res):
    for r in res.get("rows", []):
        yield {
            "controller": r.get("controller"),
            "ticks": r.get("n_steps"),
            "arms": r.get("batch"),
            "trials/s": r.get("trials_per_s"),
            "arm-steps/s": r.get("arm_steps_per_s"),
            "x batch 1": r.get("speedup_vs_batch1"),
            "first call s": r.get("first_call_s"),
        }


def _rows_gain_search(res):
    yield {
        "points": res.get("n_points"),
        "ticks": res.get("n_steps"),
        "chunk": res.get("chunk"),
        "wall s": res.get("seconds"),
        "first chunk s": res.get("first_chunk_s"),
        "trials/s": res.get("trials_per_s"),
        "failed": res.get("n_failed"),
        "best loss": res.get("best_loss"),
    }


def _rows_loop_overhead(res):
    for r in res.get("rows", []):
        yield {
            "case": r.get("case"),
            "arms": r.get("batch"),
            "us an arm-step": r.get("us_per_arm_step"),
            "x hand-written": r.get("vs_hand"),
        }


def _rows_gp(res):
    for r in res.get("sizes", []):
        yield {
            "method": r.get("method"),
            "basis": r.get("n_basis"),
            "weights fit s": r.get("weights_fit_s"),
            "test mean mm": None if r.get("test_mean_m") is None else r["test_mean_m"] * 1e3,
            "step us": _us(r.get("step")),
            "baked, sync us": _us(r.get("step_fixed_params_sync")),
            "meets 100 us": r.get("meets_target"),
        }


def _rows_export(res):
    for name, r in res.get("results", {}).items():
        yield {
            "controller": name,
            "library us": r.get("library", {}).get("median_us"),
            "exported us": r.get("exported_raw", {}).get("median_us"),
            "loader us": r.get("exported_loader", {}).get("median_us"),
            "x library": r.get("raw_over_library_median"),
            "artifact kB": r.get("artifact_kB"),
        }


def _rows_mvae_train(res):
    epochs = res.get("epoch_s") or [None]
    yield {
        "config": res.get("config"),
        "train samples": res.get("n_train"),
        "batch": res.get("batch"),
        "s an epoch": res.get("s_per_epoch"),
        "first epoch s": epochs[0],
        "samples/s": res.get("samples_per_s"),
    }


def _rows_table(res):
    yield {
        "protocol s": res.get("protocol_s"),
        "wall s": res.get("table_wall_s"),
        **{f"{k} s": v for k, v in res.get("per_controller_s", {}).items()},
    }


def _rows_reproduce(res):
    walls = [i.get("wall_s") for i in res.get("invocations", [])]
    yield {
        "arms/cell": res.get("arms_per_cell"),
        "cells": f"{res.get('cells_done', res.get('cells'))}/{res.get('cells')}",
        "wall s per invocation": ", ".join(f"{w:.4g}" for w in walls if w is not None) or None,
    }


def _rows_reproduce_rollouts(res):
    for r in res.get("rows", []):
        yield {
            "rollout": (r.get("rollout") or "") + (" (separate)" if r.get("separate") else ""),
            "experiments": ", ".join(r.get("group", [])),
            "arms/cell": r.get("arms_per_cell"),
            "arms": r.get("batch"),
            "lower s": r.get("lower_s"),
            "compile s": r.get("compile_s"),
            "us a tick": r.get("us_per_tick"),
            "alone/combined (time a tick)": r.get("alone_over_combined"),
            "compile s, alone summed": r.get("alone_compile_s"),
        }


def _rows_reproduce_cache(res):
    for case in ("cold", "cached"):
        r = res.get(case) or {}
        yield {
            "invocation": case,
            "arms/cell": res.get("arms_per_cell"),
            "wall s": r.get("wall_s"),
            "compile s (summed)": r.get("compile_s"),
            "run s (summed)": r.get("run_s"),
            "cells run": r.get("cells_run"),
            "same cells": res.get("same_cells"),
        }


def _rows_generic(res):
    row = {k: v for k, v in res.items() if isinstance(v, (int, float, str)) and k not in _META}
    yield dict(list(row.items())[:10])


ROWS: dict[str, Callable] = {
    "arm_chunk": _rows_arm_chunk,
    "closed_loop": _rows_closed_loop,
    "compile_scaling": _rows_compile_scaling,
    "export": _rows_export,
    "gain_search": _rows_gain_search,
    "gp": _rows_gp,
    "inertial_solver": _rows_inertial_solver,
    "loop_overhead": _rows_loop_overhead,
    "mpaif": _rows_mpaif,
    "mpc": _rows_mpc,
    "mvae_train": _rows_mvae_train,
    "plant": _rows_plant,
    "reproduce": _rows_reproduce,
    "reproduce_cache": _rows_reproduce_cache,
    "reproduce_rollouts": _rows_reproduce_rollouts,
    "step_latency": _rows_step_latency,
    "sweeps": _rows_sweeps,
    "table": _rows_table,
    "vae": _rows_vae,
    "vae_tf32": _rows_vae_tf32,
    "xla_flags": _rows_xla_flags,
}

_META = {
    "platform",
    "device_kind",
    "host",
    "cpu_count",
    "jax_version",
    "x64",
    "date",
    "command",
    "note",
    "wall_s",
}


def _baseline(module: str, res: dict) -> str | None:
    """The same run's baseline, in words, where the JSON has one."""
    by_plant = res.get("baseline_c_mujoco_numpy_aic_steps_per_s_by_plant")
    if by_plant:
        rates = ", ".join(f"{_num(v)} steps/s ({k})" for k, v in by_plant.items())
        return f"C MuJoCo + numpy AIC, one arm in a Python loop: {rates}"
    if "baseline_c_mujoco_numpy_aic_steps_per_s" in res:
        v = res["baseline_c_mujoco_numpy_aic_steps_per_s"]
        return f"C MuJoCo + numpy AIC, one arm in a Python loop: {_num(v)} steps/s"
    if "baseline_c_mujoco_numpy_steps_per_s" in res:
        v = res["baseline_c_mujoco_numpy_steps_per_s"]
        return f"C MuJoCo + a numpy PD law, one arm in a Python loop: {_num(v)} steps/s"
    if module == "arm_chunk":
        return "one vmap over every arm"
    if module == "xla_flags":
        return f"XLA's default flags (the rows `default`), {res.get('batch')} arms"
    if module == "inertial_solver":
        it, ls = res.get("solver_default", ("?", "?"))
        return f"the same rollout, MuJoCo's default solver ({it} iterations, {ls} line-search)"
    if module == "sweeps":
        return "batch 1 (one arm)"
    if module == "reproduce_rollouts":
        text = "each group's first row, every controller side by side in one rollout"
        card = res.get("protocol_card_s")
        if card:  # that row and the separate ones, over the whole protocol
            sums = ", ".join(f"{_num(v)} s at {k} arms a cell" for k, v in card.items())
            text += f"; the full protocol's card time (it and the separate rows): {sums}"
        return text
    if module == "reproduce_cache":
        return f"the cold invocation (empty cache); cached {_num(res.get('wall_ratio'))}x faster"
    if module == "loop_overhead":
        return "a hand-written `lax.scan` of the same pieces"
    if module == "export":
        return "the in-library jitted step"
    if module == "mpc" and "single_speedup_vs_lapack" in res:
        return (
            f"the same plans with `jax.scipy.linalg`; one plan {res['single']['median_ms']:.3g}"
            f" ms, {res['single_speedup_vs_lapack']:.3g}x the `jax.scipy.linalg` plan's speed"
        )
    if module == "mpaif" and "aic" in res.get("tick", {}):
        return (
            f"the AIC's jitted tick, {_num(res['tick']['aic'].get('median_us'))} us (median); "
            f"plans are made every {_num(res.get('budget', {}).get('plan_period_ms'))} ms"
        )
    if module == "step_latency" and "dispatch_floor" in res:
        floors = [("a jitted `x + 1`", "dispatch_floor"), ("the tick's", "dispatch_floor_tick")]
        got = [f"{t} {_num(_us(res[k]))} us" for t, k in floors if _us(res.get(k))]
        return "the call floor: " + ", ".join(got)
    if module == "gp" and "hyper_fit" in res:
        h, floor = res["hyper_fit"], _num(_us(res.get("dispatch_floor")))
        return (
            f"a jitted `x + 1` {floor} us. The GP's hyperparameters fit in {h['time_s']:.3g} s "
            f"({h['steps']} Adam steps on the marginal likelihood of a {h['n_subset']}-point "
            "subset)"
        )
    return None


def _module(stem: str) -> str:
    name = stem.rsplit("-", 1)[0]
    found = [m for m in ROWS if name == m or name.startswith(m + "_")]
    return max(found, key=len) if found else name


def _result_name(stem: str) -> str:
    """``closed_loop_chunk_gp_h100-gpu`` -> ``closed_loop_chunk_gp``: the card tag goes."""
    return re.sub(r"_[a-z]\d{3}$", "", stem.rsplit("-", 1)[0])


def _doc_line(module: str) -> str:
    src = HERE / f"{module}.py"
    if not src.exists():
        return ""
    doc = ast.get_docstring(ast.parse(src.read_text())) or ""
    return " ".join(doc.split("\n\n")[0].split())


def _table(rows: list[dict]) -> list[str]:
    cols = dict.fromkeys(c for r in rows for c in r)
    cols = [c for c in cols if any(r.get(c) is not None for r in rows)]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(_num(r.get(c)) for c in cols) + " |" for r in rows]
    return out


def _short_error(err: str) -> str:
    """An error's gist: from its out-of-memory message on where there is one."""
    err = " ".join(err.split())
    at = min(
        (i for i in (err.find("RESOURCE_EXHAUSTED"), err.find("Out of memory")) if i >= 0),
        default=0,
    )
    err = re.split(r" with allocator| \[|\. ", err[at:])[0].rstrip(".")
    return err[:160]


def _about(f: Path, module: str, res: dict) -> str:
    prec = "float64" if res.get("x64") else "float32" if "x64" in res else res.get("dtype", "")
    card = "CPU" if _card(res) == "CPU" else res.get("device_kind")
    parts = [
        f"- **{card}** (`{f.name}`, {res.get('date')}, jax "
        f"{res.get('jax_version', res.get('jax', '?'))}, {prec}, {res.get('cpu_count')} CPUs): "
        f"`{_num(res.get('command'))}`."
    ]
    base = _baseline(module, res)
    if base:
        parts.append(f"Baseline, same run: {base}.")
    errors = res.get("errors") or {}
    for case, err in errors.items() if isinstance(errors, dict) else ():
        parts.append(f"`{case}`: {_short_error(str(err))}.")
    if res.get("note"):
        parts.append(" ".join(str(res["note"]).split()))
    return " ".join(parts)


def render(results_dir: Path, doc: Path) -> None:
    latest: dict[tuple[str, str], tuple[Path, dict]] = {}
    older: dict[tuple[str, str], list[str]] = {}
    for f in sorted(Path(results_dir).glob("*.json")):
        try:
            res = json.loads(f.read_text())
        except json.JSONDecodeError as e:  # one bad file must not hide the others
            print(f"bench.render: skipping {f}: not JSON ({e})", file=sys.stderr)
            continue
        key = (_result_name(f.stem), str(res.get("device_kind")))
        if key in latest:
            prev_f, prev = latest[key]
            if (str(res.get("date")), f.name) < (str(prev.get("date")), prev_f.name):
                older.setdefault(key, []).append(f.name)
                continue
            older.setdefault(key, []).append(prev_f.name)
        latest[key] = (f, res)

    by_module: dict[str, dict[str, list]] = {}
    for (name, _), (f, res) in sorted(latest.items()):
        by_module.setdefault(_module(f.stem), {}).setdefault(name, []).append((f, res))

    parts = [HEADER, "![throughput against batch size](img/throughput.png)\n"]
    curves: dict[str, dict[str, list]] = {}
    for module, names in sorted(by_module.items()):
        parts.append(f"## {module}\n")
        line = _doc_line(module)
        if line:
            parts.append(f"`bench/{module}.py`: {line}\n")
        rows_of = ROWS.get(module, _rows_generic)
        rows, about = [], []
        for name, files in names.items():
            files.sort(key=lambda fr: (fr[1].get("platform") != "cpu", _card(fr[1]), fr[0].name))
            for f, res in files:
                rows += [{"result": name, "device": _card(res), **r} for r in rows_of(res)]
                about.append(_about(f, module, res))
                if (name, str(res.get("device_kind"))) in older:
                    old = ", ".join(older[(name, str(res.get("device_kind")))])
                    about.append(f"  Not rendered (older, same result and device kind): {old}.")
                for r in rows_of(res):
                    if r.get("arms") and r.get("arm-steps/s"):
                        tag = ":".join(
                            str(r[c])
                            for c in ("dtype", "controller", "plant")
                            if r.get(c) is not None and not (c == "plant" and r[c] == "sweep")
                        )
                        label = name + (f":{tag}" if tag else "")
                        curves.setdefault(_card(res), {}).setdefault(label, []).append(
                            (r["arms"], r["arm-steps/s"])
                        )
        if rows:
            parts.append("\n".join(_table(rows)) + "\n")
        parts.append("\n".join(about) + "\n")
    if curves:
        _plot(curves, doc.parent / "img" / "throughput.png")
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text("\n".join(parts).rstrip("\n") + "\n")


def _plot(curves: dict, img: Path) -> None:
    """Throughput against batch size, one panel per device kind, one line per curve of two
    or more batch sizes (single sizes are in the tables); the legends sit under the panels."""
    import itertools

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = {
        p: {n: sorted(pts) for n, pts in c.items() if len({b for b, _ in pts}) >= 2}
        for p, c in sorted(curves.items())
    }
    panels = {p: c for p, c in panels.items() if c}
    if not panels:
        return
    rows = max(len(c) for c in panels.values())
    fig, axes = plt.subplots(
        1, len(panels), figsize=(5.5 * len(panels), 3.6 + 0.16 * rows), dpi=120, squeeze=False
    )
    styles = list(
        itertools.product(("-", "--", ":"), plt.rcParams["axes.prop_cycle"].by_key()["color"])
    )
    for ax, (panel, c) in zip(axes[0], panels.items(), strict=True):
        for (name, pts), (ls, color) in zip(c.items(), itertools.cycle(styles)):
            b, v = zip(*pts, strict=True)
            ax.plot(b, v, marker="o", ms=3, ls=ls, color=color, label=name)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(panel)
        ax.set_xlabel("batch (arms)")
        ax.set_ylabel("arm-steps / s")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=1)
    fig.tight_layout()
    img.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(img, bbox_inches="tight")
    plt.close(fig)
