"""Render docs/benchmarks.md from bench/results/*.json (tables + a throughput plot)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

HEADER = """# Benchmarks

Rendered by `python -m bench` from the JSON files in `bench/results/` (do not edit by hand).
The first part, targets, attempts and floors, is `docs/performance.md` included verbatim; the
rest is one section per JSON file. Every figure names its machine and device; ratios are
against a baseline measured in the same run.
"""

NARRATIVE = Path(__file__).resolve().parent.parent / "docs" / "performance.md"


def _flat(d, prefix=""):
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _flat(v, key + ".")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            continue  # tables are rendered separately
        elif isinstance(v, (list, tuple)) and len(v) > 12:
            continue
        else:
            yield key, v


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)) and v and all(isinstance(x, float) for x in v):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"  # e.g. timed rounds
    return str(v).replace("\n", " ")[:200]


def _table(rows: list[dict]) -> str:
    cols = list(dict.fromkeys(c for r in rows for c in r))  # every row's keys, first seen first
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def _is_row_dict(v) -> bool:
    """A dict of >= 2 dicts (controllers, batch sizes): one table row per key."""
    return isinstance(v, dict) and len(v) >= 2 and all(isinstance(x, dict) for x in v.values())


def _row_table(d: dict) -> str:
    rows = [{"name": k, **dict(_flat(v))} for k, v in d.items()]
    cols = list(dict.fromkeys(c for r in rows for c in r))
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def render(results_dir: Path, doc: Path) -> None:
    files = sorted(Path(results_dir).glob("*.json"))
    parts = [HEADER]
    if NARRATIVE.exists():
        parts.append(NARRATIVE.read_text())
        parts.append("\n# Measured figures, one section per JSON file\n")
    plot_at = len(parts)
    curves = {}
    for f in files:
        try:
            res = json.loads(f.read_text())
        except json.JSONDecodeError as e:  # one bad file must not hide the others
            print(f"bench.render: skipping {f}: not JSON ({e})", file=sys.stderr)
            continue
        parts.append(f"\n## {f.stem}\n")
        parts.append(
            f"Machine: {res.get('platform')} / {res.get('device_kind')} on {res.get('host')} "
            f"({res.get('cpu_count')} CPUs), jax {res.get('jax_version')}, "
            f"x64={res.get('x64')}, {res.get('date')}. Command: `{res.get('command')}`\n"
        )
        for k, v in res.items():
            if _is_row_dict(v):
                parts.append(f"\n**{k}**\n\n" + _row_table(v) + "\n")
            if isinstance(v, list) and v and isinstance(v[0], dict):
                parts.append(f"\n**{k}**\n\n" + _table(v) + "\n")
                if all("batch" in r and "arm_steps_per_s" in r for r in v):
                    for r in v:  # one curve per dtype / controller where rows mix them
                        tag = ":".join(
                            str(r[c])
                            for c in ("dtype", "controller", "plant")
                            if c in r and not (c == "plant" and r[c] == "table")
                        )
                        name = f"{f.stem}:{k}" + (f":{tag}" if tag else "")
                        panel = "GPU" if res.get("platform") == "gpu" else "CPU"
                        pts = curves.setdefault(panel, {}).setdefault(name, [])
                        pts.append((r["batch"], r["arm_steps_per_s"]))
        scalars = [
            (k, v)
            for k, v in _flat({k: v for k, v in res.items() if not _is_row_dict(v)})
            if k
            not in (
                "platform",
                "device_kind",
                "host",
                "cpu_count",
                "jax_version",
                "x64",
                "date",
                "command",
            )  # fmt: skip
        ]
        if scalars:
            parts.append("\n| figure | value |\n|---|---|")
            parts += [f"| {k} | {_fmt(v)} |" for k, v in scalars]
            parts.append("")
    if curves:
        _plot(curves, doc.parent / "img" / "throughput.png")
        parts.insert(plot_at, "\n![throughput against batch size](img/throughput.png)\n")
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text("\n".join(parts) + "\n")


def _plot(curves: dict, img: Path) -> None:
    """Throughput against batch size, one panel per platform, one line per curve of two or
    more batch sizes (single sizes are in the tables); the legends sit under the panels."""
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
