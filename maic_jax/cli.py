"""The ``maic`` command line.

    maic run   --controller NAME --scenario NAME [--arms N] [--duration S] [--seed K]
               [--goal Q1,...,Q7] [--params FILE] [--quick] [--out DIR]
    maic table [--controllers A,B] [--scenarios X,Y] [--arms N] [--seed K] [--quick] [--out DIR]
    maic compare BEFORE/metrics.json AFTER/metrics.json [--rtol R]
    maic export ...   (see ``maic export --help``)
    maic robot  ...   (see ``maic robot --help`` and docs/robot.md)

Each of ``run`` and ``table`` writes ``metrics.json``, ``metrics.csv``, ``table.md`` and PNG
plots into the output directory. Bad input gives one error line and exit status 2, before
any work starts; files appear only once complete (written to a temporary directory first).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import sys
import tempfile
from pathlib import Path

import maic_jax  # noqa: F401  (XLA flags before jax initialises)

TABLE_CONTROLLERS = ("ic", "aic", "uaic", "maic-gp", "maic-vae", "mpc")
ABLATIONS = (("maic-gp", "maic-gp-ablated"), ("maic-vae", "maic-vae-ablated"))
COMMAND_MODULES = ("maic_jax.export", "maic_jax.reproduce.run")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump): ``maic: error: ...``, exit 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _check_out_dir(path: str) -> Path:
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out, prefix=".maic-probe-", delete=True)
        probe.close()
    except OSError as e:
        raise CliError(f"output directory {out} is not writable: {e.strerror or e}") from e
    return out


class _Staging:
    """Write into a temporary sibling directory; move files into place on success only."""

    def __init__(self, out: Path):
        self.out = out
        self.tmp = Path(tempfile.mkdtemp(prefix=".maic-tmp-", dir=out))

    def path(self, name: str) -> Path:
        return self.tmp / name

    def commit(self) -> None:
        for f in sorted(self.tmp.iterdir()):
            os.replace(f, self.out / f.name)
        self.tmp.rmdir()

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def _setup_jax() -> None:
    from maic_jax import precision

    precision.configure()
    from maic_jax import cache

    cache.enable_compilation_cache()


def _controllers(names: list[str]) -> list[str]:
    from maic_jax import controllers

    known = controllers.names()
    for n in names:
        if n not in known:
            raise CliError(f"unknown controller {n!r}; choose from {', '.join(known)}")
    return names


def _scenarios(names: list[str]) -> list[str]:
    from maic_jax import scenarios

    for n in names:
        if n not in scenarios.SCENARIOS:
            raise CliError(f"unknown scenario {n!r}; choose from {', '.join(scenarios.SCENARIOS)}")
    return names


def _positive(kind, name):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (v > 0) or v != v or v in (float("inf"),):
            raise argparse.ArgumentTypeError(f"{name} must be positive and finite, got {text}")
        return v

    return parse


def _write_outputs(stage: _Staging, table, controllers, scenarios, config) -> None:
    import numpy as np

    from maic_jax import metrics, plots
    from maic_jax import scenarios as scen

    stage.path("metrics.json").write_text(
        metrics.to_json({"config": config, "results": table.results, "seconds": table.seconds})
    )
    stage.path("metrics.csv").write_text(metrics.rows_csv(table.rows))
    md = [f"# maic table\n\nCommand: `{config['command']}`\n", "## Joint goal error [rad]\n"]
    md.append(metrics.table1_markdown(table.results, controllers, scenarios))
    sections = (
        ("perception", "perception_rmse_full", "Joint perception error [rad]"),
        ("ee", "ee_mean_full", "End-effector prediction error |ee_pred - FK(q)| [m]"),
        ("image", "image_mean_full", "Image reconstruction error ||x_v - g_v(z)||_F"),
    )
    for error, key, title in sections:
        if any(np.isfinite(r.get(key, np.nan)) for per in table.results.values()
               for r in per.values()):  # fmt: skip
            md += [f"\n## {title}\n"]
            md.append(metrics.table1_markdown(table.results, controllers, scenarios, error))
    pairs = [p for p in ABLATIONS if p[0] in controllers and p[1] in controllers]
    if pairs and "vanilla" in scenarios:
        md += ["\n## Ablation (vanilla, full experiment)\n", metrics.ablation_markdown(
            table.results, pairs)]  # fmt: skip
    md += ["\n## Failures\n", metrics.failures_markdown(table.results)]
    stage.path("table.md").write_text("\n".join(md))
    for s in scenarios:
        sc = scen.get(s, **(config.get("overrides") or {}))
        windows = sc.push_windows() if sc.pushes is not None else None
        if config.get("quick"):
            windows = scen.quick(sc).push_windows() if sc.pushes is not None else None
        plots.goal_error_figure(table.curves[s], f"{s}", stage.path(f"goal_error_{s}.png"), windows)
    for s, per in (table.strips or {}).items():
        for c, (t, observed, predicted) in per.items():
            title = f"{c}, {s}: camera (top) and predicted image g_v(z) (bottom), arm 0"
            path = stage.path(f"image_strip_{s}_{c}.png")
            plots.image_strip_figure(t, observed, predicted, title, path)


def cmd_table(args) -> int:
    controllers = _controllers(_csv(args.controllers)) if args.controllers else None
    scenarios = _scenarios(_csv(args.scenarios))
    out = _check_out_dir(args.out)
    _setup_jax()
    from maic_jax import controllers as registry

    if controllers is None:
        present = registry.names()
        controllers = [c for c in TABLE_CONTROLLERS if c in present]
    return _run_and_write(args, controllers, scenarios, out, goal=None)


def cmd_run(args) -> int:
    controllers = _controllers([args.controller])
    scenarios = _scenarios([args.scenario])
    goal = None
    if args.goal is not None:
        import numpy as np

        from maic_jax import panda

        try:
            values = [float(v) for v in args.goal.split(",")]
            goal = panda.check_joint_goal(np.asarray(values), "--goal")
        except ValueError as e:
            msg = str(e).replace("could not convert string to float", "bad number")
            raise CliError(msg) from None
        if goal.shape != (7,):
            raise CliError(f"--goal needs 7 joint angles, got {goal.shape[0]}")
    out = _check_out_dir(args.out)
    _setup_jax()
    return _run_and_write(args, controllers, scenarios, out, goal=goal)


def _run_and_write(args, controllers, scenarios, out, goal) -> int:
    from tqdm import tqdm

    from maic_jax import experiments
    from maic_jax import scenarios as scen

    params = {}
    if getattr(args, "params", None):
        from maic_jax import controllers as registry
        from maic_jax import sweep

        params[controllers[0]] = sweep.load_params(args.params, registry.get(controllers[0]))
    overrides = None
    if goal is not None:
        # a single goal held for the whole run
        base = scen.SCENARIOS[scenarios[0]]
        hold = args.duration or base.hold_s
        overrides = dict(goals=(tuple(goal),), hold_s=hold, transient_s=min(base.transient_s, hold))
    n_groups = len(controllers) * (1 + ("inertial" in scenarios and len(scenarios) > 1))
    bar = tqdm(total=n_groups, desc="maic", unit="run", file=sys.stderr)

    def progress(msg):
        bar.set_postfix_str(msg)
        bar.update(1) if bar.n < bar.total else None

    stage = _Staging(out)
    try:
        table = experiments.run_table(
            controllers,
            scenarios,
            quick=args.quick,
            n_arms=args.arms,
            seed=args.seed,
            duration_s=args.duration,
            params=params,
            progress=progress,
            overrides=overrides,
        )
        bar.close()
        config = {
            "command": " ".join(["maic"] + sys.argv[1:]),
            "controllers": controllers,
            "scenarios": scenarios,
            "arms": args.arms,
            "seed": args.seed,
            "quick": args.quick,
            "duration_s": args.duration,
            "overrides": overrides,
        }
        _write_outputs(stage, table, controllers, scenarios, config)
        stage.commit()
    except BaseException:
        bar.close()
        stage.abort()
        raise
    print((out / "table.md").read_text())
    print(f"wrote {out}/metrics.json, metrics.csv, table.md and plots", file=sys.stderr)
    return 0


def cmd_compare(args) -> int:
    """Print the cell-by-cell comparison of two ``metrics.json`` files as markdown."""
    from maic_jax import metrics

    tables = [metrics.load_results(path) for path in (args.before, args.after)]
    rows = metrics.compare_results(*tables, rtol=args.rtol)
    if not rows:
        raise CliError("the two tables have no controller x scenario cell in common")
    print(metrics.comparison_markdown(rows, args.rtol), end="")
    return 0


def cmd_robot(args) -> int:
    """``maic robot``: a controller in pylibfranka's torque loop (:mod:`maic_jax.robot`)."""
    from maic_jax.robot import RobotError
    from maic_jax.robot import cli as robot_cli

    _setup_jax()
    try:
        return robot_cli.run_command(args)
    except RobotError as e:
        raise CliError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="maic", description="Active-inference torque control of a simulated Panda.")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, out_default):
        sp.add_argument(
            "--arms", type=_positive(int, "--arms"), default=1, help="arms per scenario"
        )
        sp.add_argument("--seed", type=int, default=0, help="random seed (pushes, noise)")
        sp.add_argument(
            "--duration", type=_positive(float, "--duration"), default=None,
            help="seconds to simulate (default: the whole protocol)",
        )  # fmt: skip
        sp.add_argument("--quick", action="store_true", help="short protocol: goals held 5 s")
        sp.add_argument("--out", default=out_default, help="output directory")

    r = sub.add_parser("run", help="run one controller on one scenario")
    r.add_argument("--controller", required=True, help="controller name, e.g. aic")
    r.add_argument("--scenario", required=True, help="vanilla|inertial|constraint|human|noisy")
    r.add_argument("--goal", default=None, help="one joint goal (7 comma-separated rad), held")
    r.add_argument("--params", default=None, help="params JSON (e.g. from sweeps/gain_search.py)")
    common(r, "runs/run")
    r.set_defaults(func=cmd_run)

    t = sub.add_parser("table", help="the paper's Table 1 over controllers x scenarios")
    t.add_argument("--controllers", default=None, help="comma list (default: all available)")
    t.add_argument(
        "--scenarios", default="vanilla,inertial,constraint,human,noisy", help="comma list"
    )
    common(t, "runs/table")
    t.set_defaults(func=cmd_table)

    c = sub.add_parser("compare", help="compare two tables' metrics cell by cell")
    c.add_argument("before", help="the reference metrics.json")
    c.add_argument("after", help="the metrics.json to compare with it")
    c.add_argument("--rtol", type=float, default=1e-12, help="relative tolerance (1e-12)")
    c.set_defaults(func=cmd_compare)

    from maic_jax.robot.cli import add_arguments as robot_arguments

    rb = sub.add_parser("robot", help="run a controller on a Franka (libfranka torque loop)")
    robot_arguments(rb).set_defaults(func=cmd_robot)

    for mod in COMMAND_MODULES:
        if importlib.util.find_spec(mod) is not None:
            importlib.import_module(mod).add_cli(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CliError, ValueError, OSError) as e:
        print(f"maic: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("maic: interrupted; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
