"""``maic reproduce``: the paper's Tables 1 and 2 as cells of many arms, resumable by cell.

A *cell* is one controller in one experiment, run for N arms: arm 0 is the nominal
experiment (exactly ``maic table --arms 1 --seed K``'s arm), arms 1..N-1 draw the
experiment's disturbance around it (:mod:`maic_jax.reproduce.draws`). The protocol is the
paper's by default (four goals held 20 s each; transient 0-10 s and steady 10-20 s after
each switch); ``quick`` holds each goal 5 s (:func:`maic_jax.scenarios.quick`).

Batching: as :mod:`maic_jax.experiments`, the experiments that share a plant structure run as
one compiled rollout per controller (all but ``inertial``, whose bottle adds degrees of
freedom), their cells' arms side by side; ``inertial`` passes its per-arm model (the drawn
bottle) as a batched argument, the others the plant's model as
:func:`maic_jax.rollout.model_arg` chooses for the backend. On an accelerator the
controllers without the camera (all but MAIC-VAE) also share one rollout per group of
experiments (:mod:`maic_jax.controllers.combined`, ``combine``), each controller computing
on its own arms: a tick there costs its kernel launches, most of them the plant's, which
the combined controllers then launch once.

Resume: each finished cell is written to ``OUT/cells/<controller>__<experiment>.json``
(per-arm metrics, drawn values, the error curve's quartiles over arms) with the hash of the
run's configuration (:func:`run_config`: protocol, arms, seed, draw ranges, the scenarios'
definitions, precision, backend and versions; not the lists of controllers and
experiments, so a run can be extended). A rerun skips the cells already written with the
same hash and made among the controllers they would share a rollout with now
(:func:`resumable`); a different configuration in the same folder is an error unless
``fresh``.
Files are written atomically (a temporary file, then ``os.replace``).

The statistics, rankings, verdicts and files are :mod:`maic_jax.reproduce.report`'s.

One module for one concept, a resumable run: its configuration hash, the cell files that
carry it, the batched runner that makes them and the command line that resumes them share
one folder layout and one notion of "the same run".
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import shlex
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from maic_jax.cache import enable_compilation_cache
from maic_jax.files import write_text_atomic
from maic_jax.reproduce import draws as draws_lib
from maic_jax.reproduce.draws import DrawRanges

#: version of the cell files and of the configuration they are hashed with
FORMAT = 1
#: the default controllers: Table 1's six, then Table 2's ablations
DEFAULT_CONTROLLERS: tuple[str, ...] = (
    "ic",
    "aic",
    "uaic",
    "maic-gp",
    "maic-vae",
    "mpc",
    "maic-gp-ablated",
    "maic-vae-ablated",
)
DEFAULT_EXPERIMENTS: tuple[str, ...] = ("vanilla", "inertial", "constraint", "human", "noisy")
#: arms per cell by default: the CPU's small run, under 20 min on 2 cores. From an empty
#: cache in float64 the whole protocol took 18.4 min at 3 arms and 23.0 min at 4
#: (``bench/results/reproduce_default-cpu.json``, ``reproduce-cpu.json``): MAIC-VAE's camera
#: and image decoder at 50 Hz are half of it and its time goes with the arms. A GPU run asks
#: for more (``--arms 256``).
DEFAULT_ARMS = 3
DEFAULT_OUT = "runs/reproduce"
#: the error curves keep at most this many time points (every k-th log tick)
MAX_CURVE_POINTS = 2000
#: log period of the rollouts, ticks (100 Hz at 1 kHz)
LOG_EVERY = 10
#: ``autotune`` policies: XLA:GPU's autotuners for every rollout, none, or by controller
AUTOTUNE = ("auto", "on", "off")


class Cell(NamedTuple):
    """One controller in one experiment, N arms.

    Attributes:
        controller: registry name.
        experiment: scenario name.
        arms: per-arm metrics, :func:`maic_jax.metrics.arm_metrics` keys -> (N,) (``failed``
            bool).
        draws: drawn quantity -> (N,) values (arm 0 nominal; empty for vanilla and noisy).
        curve: ``t`` (T,) s and the quartiles ``q25``, ``median``, ``q75`` (T,) over the arms
            that did not fail of the mean absolute joint goal error
            ``e(t) = 1/7 sum_j |q_j(t) - q_goal,j(t)|`` [rad], at the log rate thinned to at
            most :data:`MAX_CURVE_POINTS` points.
        group: the experiments run in the same compiled rollout.
        seconds: the group's ``build`` (draws, tracing, lowering), ``compile`` and ``run``
            wall times (s).
        rollout: the controllers whose arms ran in the same compiled rollout (side by side,
            :func:`run_group`; this one's name alone if none other); empty in cell files
            that predate it.
    """

    controller: str
    experiment: str
    arms: dict[str, np.ndarray]
    draws: dict[str, np.ndarray]
    curve: dict[str, np.ndarray]
    group: tuple[str, ...]
    seconds: dict[str, float]
    rollout: tuple[str, ...] = ()

    @property
    def n_arms(self) -> int:
        return int(np.asarray(self.arms["failed"]).size)


class ReproductionResult(NamedTuple):
    """What :func:`reproduce` made.

    Attributes:
        config: the hashed configuration (:func:`run_config`).
        config_hash: its hash.
        cells: controller -> experiment -> :class:`Cell`, in the order asked for.
        analysis: statistics, rankings and verdicts (:class:`~maic_jax.reproduce.report.Analysis`).
        run: facts of this invocation (command, device, wall time, cells run and resumed).
        out: the output folder.
        files: the files written (reports, CSV, figures).
    """

    config: dict
    config_hash: str
    cells: dict[str, dict[str, Cell]]
    analysis: Any
    run: dict
    out: Path
    files: tuple[Path, ...]


# -- configuration ---------------------------------------------------------------------------


def run_config(
    *,
    n_arms: int,
    seed: int,
    quick: bool,
    duration_s: float | None,
    ranges: DrawRanges,
    autotune: str = "auto",
    combine: bool = False,
) -> dict:
    """Everything that determines a cell's numbers besides its controller and experiment.

    Args:
        n_arms: arms per cell.
        seed: the run's seed.
        quick: the short protocol.
        duration_s: simulated seconds (None: the whole protocol).
        ranges: the draw ranges.
        autotune: the :data:`AUTOTUNE` policy (an accelerator's: the kernels it picks round
            differently; the CPU has no autotuners, so it is not in a CPU configuration).
        combine: controllers side by side in one rollout (:func:`run_group`); on an
            accelerator in the configuration, since a rollout's shapes set its float32
            rounding.

    Returns:
        A JSON-able dict (hashed by :func:`config_hash`).
    """
    import jax

    import maic_jax
    from maic_jax import scenarios as scen
    from maic_jax.senses import mvae

    extra = {}
    if jax.default_backend() != "cpu":  # XLA's CPU products are full precision whatever it says
        extra["matmul_precision"] = str(jax.config.jax_default_matmul_precision)
        # in float64 on the CPU the bottle's solve stops early, within the cap (the same
        # trajectory under any cap it fits); in float32 on a GPU it ran to the cap, which
        # then sets the cells' rounding
        extra["bottle_solver"] = [scen.BOTTLE_SOLVER_ITERATIONS, scen.BOTTLE_SOLVER_LS_ITERATIONS]
        extra["autotune"] = autotune
        # the products of the MVAE's image decoder (TF32 by default, mvae.Model)
        extra["mvae_image_precision"] = mvae.DEFAULT_IMAGE_PRECISION
        extra["combine"] = bool(combine)
        if combine:  # which controllers share a rollout sets their cells' rounding too
            from maic_jax import controllers as registry
            from maic_jax.controllers import combined

            extra["combined"] = [
                n for n in DEFAULT_CONTROLLERS if combined.can_combine(registry.get(n))
            ]
    return {
        **extra,
        "format": FORMAT,
        "n_arms": int(n_arms),
        "seed": int(seed),
        "quick": bool(quick),
        "duration_s": None if duration_s is None else float(duration_s),
        "log_every": LOG_EVERY,
        "draw_ranges": {k: [float(x) for x in v] for k, v in ranges._asdict().items()},
        "scenarios": {name: sc._asdict() for name, sc in scen.SCENARIOS.items()},
        "precision": "float64" if jax.config.jax_enable_x64 else "float32",
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "maic_jax": maic_jax.__version__,
    }


def config_hash(config: Mapping) -> str:
    """A short stable hash (16 hex digits of SHA-256) of a JSON-able configuration.

    Args:
        config: as from :func:`run_config`.

    Returns:
        The hash.
    """
    text = json.dumps(config, sort_keys=True, default=list, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def params_fingerprint(params: object) -> str:
    """A short hash (16 hex digits of SHA-256) of a controller's parameters: the pytree's
    structure and every leaf's values as float32 (integers as int64).

    A cell depends on its controller's parameters besides the run's configuration (a preset,
    a learned model such as the MVAE at ``$MAIC_JAX_MVAE``); a cell is resumed only when this
    matches, so a run with another checkpoint or preset in the same folder reruns those cells
    instead of mixing them. Float32, because the precision is already in the configuration.

    Args:
        params: the controller's (validated) parameters.

    Returns:
        The hash.
    """
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(params)
    h = hashlib.sha256(str(treedef).encode())
    for leaf in leaves:
        a = np.asarray(jax.device_get(leaf))
        a = a.astype(np.int64 if np.issubdtype(a.dtype, np.integer) else np.float32)
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _check_positive_int(value: object, name: str) -> None:
    """Raise the one-line error of a count option ``--name`` that is not an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"the number of {name} (--{name}) must be a positive integer, got {value}")


def check_inputs(
    controllers: Sequence[str],
    experiments: Sequence[str],
    n_arms: int,
    out: str | Path,
    duration_s: float | None = None,
    seed: int = 0,
) -> Path:
    """Validate a run's inputs before any work (one clear message each).

    Args:
        controllers: registry names (at least one).
        experiments: scenario names (at least one).
        n_arms: arms per cell (>= 1).
        out: the output folder (made if missing; must be writable).
        duration_s: simulated seconds, positive, or None.
        seed: the seed, an integer in [0, 2^32).

    Returns:
        The output folder as a Path.

    Raises:
        ValueError: the first problem found.
    """
    from maic_jax import controllers as registry
    from maic_jax import scenarios as scen

    _check_positive_int(n_arms, "arms")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ValueError(f"the seed (--seed) must be an integer in [0, 2^32), got {seed}")
    if not controllers:
        raise ValueError("no controller asked for (--controllers)")
    if not experiments:
        raise ValueError("no experiment asked for (--scenarios)")
    known = registry.names()
    for c in controllers:
        if c not in known:
            raise ValueError(f"unknown controller {c!r}; choose from {', '.join(known)}")
    for e in experiments:
        if e not in scen.SCENARIOS:
            raise ValueError(f"unknown experiment {e!r}; choose from {', '.join(scen.SCENARIOS)}")
    for kind, names in (("controller", controllers), ("experiment", experiments)):
        dup = sorted({n for n in names if list(names).count(n) > 1})
        if dup:
            raise ValueError(f"{kind} {dup[0]!r} asked for twice")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"the duration must be a positive number of seconds, got {duration_s}")
    out = Path(out)
    _check_writable(out / "cells", out)
    return out


def _check_writable(path: Path, name: Path | None = None) -> None:
    """Make ``path`` (and parents) and write a probe file in it, or raise ValueError."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as e:
        where = path if name is None else name
        raise ValueError(f"output folder {where} is not writable: {e.strerror or e}") from None


# -- cell files ------------------------------------------------------------------------------


def cell_path(out: Path, controller: str, experiment: str) -> Path:
    """Where a finished cell is stored.

    Args:
        out: the reproduction's output folder.
        controller: the controller's registered name.
        experiment: the experiment's name.

    Returns:
        ``out/cells/<controller>__<experiment>.json``.
    """
    return Path(out) / "cells" / f"{controller}__{experiment}.json"


def _num_list(x: np.ndarray) -> list:
    x = np.asarray(x)
    if x.dtype == bool:
        return [bool(v) for v in x]
    if np.issubdtype(x.dtype, np.integer):
        return [int(v) for v in x]
    return [float(v) if np.isfinite(v) else None for v in x.astype(np.float64)]


def _from_list(v: list) -> np.ndarray:
    if v and all(isinstance(x, bool) for x in v):
        return np.asarray(v, bool)
    if v and all(isinstance(x, int) and not isinstance(x, bool) for x in v):
        return np.asarray(v, np.int64)
    return np.asarray([np.nan if x is None else x for x in v], np.float64)


def cell_to_json(cell: Cell, hash_: str, fingerprint: str | None = None) -> dict:
    """A cell as the JSON document of its file (NaN as null).

    Args:
        cell: the cell.
        hash_: the run's configuration hash.
        fingerprint: its controller's :func:`params_fingerprint`.

    Returns:
        The document.
    """
    return {
        "format": FORMAT,
        "config_hash": hash_,
        "params_fingerprint": fingerprint,
        "controller": cell.controller,
        "experiment": cell.experiment,
        "n_arms": cell.n_arms,
        "group": list(cell.group),
        "rollout": list(cell.rollout),
        "seconds": cell.seconds,
        "arms": {k: _num_list(v) for k, v in cell.arms.items()},
        "draws": {k: _num_list(v) for k, v in cell.draws.items()},
        "curve": {k: _num_list(v) for k, v in cell.curve.items()},
    }


def cell_from_json(doc: Mapping) -> Cell:
    """The inverse of :func:`cell_to_json`.

    Args:
        doc: a document written by :func:`cell_to_json`.

    Returns:
        The :class:`Cell`.
    """
    return Cell(
        controller=doc["controller"],
        experiment=doc["experiment"],
        arms={k: _from_list(v) for k, v in doc["arms"].items()},
        draws={k: _from_list(v) for k, v in doc["draws"].items()},
        curve={k: _from_list(v) for k, v in doc["curve"].items()},
        group=tuple(doc["group"]),
        seconds=dict(doc["seconds"]),
        rollout=tuple(doc.get("rollout", ())),
    )


def _prepare_out(out: Path, config: dict, hash_: str, fresh: bool) -> None:
    """Check ``out`` against this configuration; with ``fresh`` drop every cell there."""
    cfg_file = out / "config.json"
    cells = sorted((out / "cells").glob("*.json"))
    old = None
    if cfg_file.exists():
        try:
            old = json.loads(cfg_file.read_text())["hash"]
        except (OSError, ValueError, KeyError, TypeError):
            old = "unreadable"
    else:
        for f in cells:
            try:
                h = json.loads(f.read_text()).get("config_hash")
            except (OSError, ValueError, AttributeError):
                h = "unreadable"
            if h != hash_:
                old = h
                break
    if old is not None and old != hash_ and not fresh:
        raise ValueError(
            f"{out} holds a run with another configuration (hash {old}, this run {hash_}: "
            "arms, seed, protocol, draw ranges, precision or versions differ); pass "
            "--fresh to discard its cells, or choose another --out"
        )
    if fresh:
        for f in cells:
            f.unlink()
        (out / "invocations.jsonl").unlink(missing_ok=True)
    write_text_atomic(
        cfg_file, json.dumps({"hash": hash_, "config": config}, indent=1, default=list)
    )


def _log_invocation(out: Path, run: Mapping) -> list[dict]:
    """Append this invocation to ``out/invocations.jsonl``; returns every logged one."""
    path = out / "invocations.jsonl"
    entry = {
        "command": run["command"],
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "device": run["device"],
        "wall_s": round(run["wall_s"], 1),
        "cells_run": len(run["cells_run"]),
        "cells_resumed": len(run["cells_resumed"]),
    }
    with path.open("a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
    entries = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            entries.append(json.loads(line))
        except ValueError:
            continue  # a line cut by a crash
    return entries


def _load_cells(
    out: Path,
    controllers: Sequence[str],
    experiments: Sequence[str],
    hash_: str,
    fingerprints: Mapping[str, str],
) -> dict[tuple[str, str], Cell]:
    """The cells in ``out`` of this configuration and these controllers' parameters."""
    done = {}
    for c in controllers:
        for e in experiments:
            path = cell_path(out, c, e)
            if not path.exists():
                continue
            try:
                doc = json.loads(path.read_text())
            except (OSError, ValueError):
                continue  # unreadable: run it again
            if (
                doc.get("config_hash") == hash_
                and doc.get("format") == FORMAT
                and doc.get("params_fingerprint") == fingerprints[c]
            ):
                done[(c, e)] = cell_from_json(doc)
    return done


# -- rollouts --------------------------------------------------------------------------------


def arm_curves(logs: Mapping, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-arm mean absolute joint goal error at the log rate.

    ``e_a(t) = 1/7 sum_j |q_aj(t) - q_goal,j(t)|``, the goal that of the log tick's segment.

    Args:
        logs: batched rollout logs: ``t`` (A, T), ``q`` (A, T, 7), ``goal`` (A, T) int.
        goals: (G, 7) the goal sequence [rad].

    Returns:
        ``(t (T,), e (A, T))``.
    """
    q = np.asarray(logs["q"], np.float64)
    seg = np.asarray(logs["goal"])
    return np.asarray(logs["t"], np.float64)[0], np.abs(q - goals[seg]).mean(axis=-1)


def curve_quartiles(t: np.ndarray, e: np.ndarray, failed: np.ndarray) -> dict[str, np.ndarray]:
    """Quartiles over the arms that did not fail, thinned to :data:`MAX_CURVE_POINTS`.

    Args:
        t: (T,) times [s].
        e: (A, T) per-arm errors.
        failed: (A,) bool.

    Returns:
        ``t``, ``q25``, ``median``, ``q75``, each (T',); NaN quartiles when every arm failed.
    """
    stride = max(1, math.ceil(t.size / MAX_CURVE_POINTS))
    ok = e[~np.asarray(failed, bool)]
    if ok.shape[0]:
        q25, med, q75 = np.quantile(ok, [0.25, 0.5, 0.75], axis=0)
    else:
        q25 = med = q75 = np.full(t.shape, np.nan)
    return {"t": t[::stride], "q25": q25[::stride], "median": med[::stride], "q75": q75[::stride]}


def _check_autotune(autotune: object) -> None:
    if autotune not in AUTOTUNE:
        raise ValueError(f"autotune must be one of {', '.join(AUTOTUNE)}, got {autotune!r}")


def compiler_options(controller, autotune: str = "auto") -> dict[str, object]:
    """The XLA options a rollout of ``controller`` compiles with under an :data:`AUTOTUNE`
    policy.

    On a GPU, XLA's autotuners compile and time candidate kernels for the matrix products
    and convolutions while compiling. ``"auto"`` turns them off
    (``xla_gpu_autotune_level=0``, XLA's default kernels) for the controllers without a
    camera and keeps them for those with one: there they pick the image decoder's kernels,
    which run several times slower without them (``docs/performance.md``), while the other
    rollouts' products are small and latency-bound, and their candidates cost the compile
    minutes (MAIC-GP's inertial rollout on an H100: 228 s with them, 17 s without;
    ``bench/results/reproduce_256_separate-gpu.json``, ``reproduce_256_autotune-gpu.json``).
    The CPU has no autotuners: no options.

    Args:
        controller: the :class:`~maic_jax.types.Controller`.
        autotune: ``"auto"``, ``"on"`` (XLA's default) or ``"off"``.

    Returns:
        Options for ``jax.stages.Lowered.compile``.
    """
    import jax

    _check_autotune(autotune)
    if jax.default_backend() != "gpu":
        return {}
    return {"xla_gpu_autotune_level": 0} if _autotuners_off(controller.senses, autotune) else {}


def _autotuners_off(senses: Sequence[str], autotune: str) -> bool:
    """Whether a rollout on ``senses`` compiles with XLA:GPU's autotuners off under the
    :data:`AUTOTUNE` policy ``autotune`` (on a GPU; see :func:`compiler_options`)."""
    return autotune == "off" or (autotune == "auto" and "image" not in senses)


class CompileOnce:
    """Compiles each distinct program once among threads.

    Rollouts whose controllers differ in their params only (``maic-gp`` and
    ``maic-gp-ablated``) lower to the same program; started side by side, both would compile
    it (the persistent cache holds a program only once it is compiled). The first caller of a
    program (its StableHLO text and options) compiles it, later callers wait for it.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._programs: dict[str, Future] = {}

    def __call__(self, lowered, options: Mapping[str, object]):
        """The compiled program of ``lowered`` with ``options``.

        Args:
            lowered: a ``jax.stages.Lowered``.
            options: XLA options (:func:`compiler_options`).

        Returns:
            The ``jax.stages.Compiled``.
        """
        text = lowered.as_text() + json.dumps(dict(options), sort_keys=True)
        key = hashlib.sha256(text.encode()).hexdigest()
        with self._lock:
            fut = self._programs.get(key)
            first = fut is None
            if first:
                fut = self._programs[key] = Future()
        if first:
            try:
                fut.set_result(lowered.compile(dict(options)))
            except BaseException as e:  # the waiting threads get the error too
                fut.set_exception(e)
                raise
        return fut.result()


class InTurn:
    """A lock its callers hold one at a time in the order they ask for it (first come, first
    served; ``threading.Lock`` does not promise an order), as a context manager."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._issued = 0
        self._serving = 0

    def __enter__(self) -> InTurn:
        with self._cond:
            ticket = self._issued
            self._issued += 1
            self._cond.wait_for(lambda: self._serving == ticket)
        return self

    def __exit__(self, *exc: object) -> None:
        with self._cond:
            self._serving += 1
            self._cond.notify_all()


class RunGate:
    """Holds every rollout's run until its holders (job keys) have all released it: the
    rollouts whose compiles need the device (see :func:`_run_cells`) release it once
    compiled, and the others wait for them. Releasing twice, or a key that holds nothing,
    changes nothing, so a job can release it again when it ends, however it ends."""

    def __init__(self, holders: Iterable[int] = ()) -> None:
        self._cond = threading.Condition()
        self._holders = set(holders)

    def release(self, key: int) -> None:
        """Let go of the gate for ``key``.

        Args:
            key: the job that no longer holds the runs back.
        """
        with self._cond:
            self._holders.discard(key)
            self._cond.notify_all()

    def wait(self) -> None:
        """Block until no holder is left (at once when none ever was)."""
        with self._cond:
            self._cond.wait_for(lambda: not self._holders)


class Turns(NamedTuple):
    """How one rollout of :func:`_run_cells` takes its turns: it builds holding
    ``build_lock``, then releases ``gate`` for ``key`` and waits on it before it runs."""

    build_lock: InTurn
    gate: RunGate
    key: int


class GroupRollout(NamedTuple):
    """A lowered rollout of :func:`run_group` (what :func:`lower_group` makes).

    Attributes:
        controller: the controller run (several combined into one).
        lowered: the rollout, lowered (``jax.stages.Lowered``).
        args: its arguments.
        drawn: the experiments' :class:`~maic_jax.reproduce.draws.ArmDraws`, in order.
        dtype: the float dtype.
    """

    controller: Any
    lowered: Any
    args: tuple
    drawn: list
    dtype: Any


def lower_group(
    controllers: Sequence,
    params: Sequence,
    scs: Sequence,
    *,
    n_arms: int,
    seed: int,
    duration_s: float | None,
    ranges: DrawRanges,
) -> GroupRollout:
    """Draw, trace and lower :func:`run_group`'s rollout, without compiling or running it.

    Args:
        controllers: as :func:`run_group`.
        params: their params.
        scs: the scenarios, one plant structure and timing.
        n_arms: arms per cell.
        seed: the run's seed.
        duration_s: simulated seconds (None: the whole protocol).
        ranges: the draw ranges.

    Returns:
        The :class:`GroupRollout`: the (combined) controller, the lowered rollout, its
        arguments, the draws.
    """
    import jax
    import jax.numpy as jnp

    from maic_jax import experiments, rollout
    from maic_jax import scenarios as scen
    from maic_jax.controllers import combined

    controllers, params = list(controllers), list(params)
    if len(controllers) == 1:
        controller, run_params, params_axes = controllers[0], params[0], None
    else:
        counts = [len(scs) * n_arms]  # controller-major blocks, as `per_arm` lays them out
        controller = combined.combine(controllers, counts)
        run_params = combined.combined_params(params, counts)
        params_axes = combined.PARAMS_IN_AXES
    n_ctrl = len(controllers)
    plant = scen.build_plant(scs[0])
    dtype = plant.model.opt.timestep.dtype
    camera = experiments._camera_for(controller, plant)
    tm = rollout.timing(scs[0], plant.dt, duration_s, LOG_EVERY, block=controller.slow_every)
    drawn = [draws_lib.draw_arms(sc, plant, n_arms, seed, ranges) for sc in scs]

    def per_arm(*xs):  # the experiments' arms, then the same again for each controller
        return jnp.concatenate(list(xs) * n_ctrl)

    dist = jax.tree.map(per_arm, *(d.dist for d in drawn))
    keys = per_arm(*(d.keys for d in drawn))
    axes = None
    model = rollout.model_arg(plant)
    if any(d.model is not None for d in drawn):
        axes = draws_lib.model_in_axes(plant.model)
        models = [plant.model if d.model is None else d.model for d in drawn]

        def stack(ax, *xs):
            if ax is None:
                return xs[0]
            return per_arm(
                *[x if m is not plant.model else jnp.broadcast_to(x, (n_arms,) + x.shape)
                  for x, m in zip(xs, models, strict=True)]
            )  # fmt: skip

        model = jax.tree.map(stack, axes, *models, is_leaf=lambda x: x is None)
    goals = rollout.make_goals(scs[0], controller.senses, dtype, camera)
    runner = rollout.make_runner(
        plant, controller, tm, camera=camera, params_in_axes=params_axes, model_in_axes=axes,
        log=True,
    )  # fmt: skip
    args = (run_params, dist, keys, model, goals, jnp.asarray(scs[0].start, dtype))
    return GroupRollout(controller, runner.lower(*args), args, drawn, dtype)


def run_group(
    controllers: Sequence,
    params: Sequence,
    scs: Sequence,
    *,
    n_arms: int,
    seed: int,
    duration_s: float | None,
    ranges: DrawRanges,
    autotune: str = "auto",
    compile_once: CompileOnce | None = None,
    turns: Turns | None = None,
) -> dict[tuple[str, str], Cell]:
    """Run the cells of some controllers on experiments of one plant structure, one batch.

    The batch holds ``len(controllers) * len(scs) * n_arms`` arms, controller-major, then
    experiment-major; every controller's arms see the same draws. Several controllers run
    side by side in one program (:func:`maic_jax.controllers.combined.combine`), each arm
    driven by its own. A model batched per arm (the bottle's draws) is passed with its
    ``in_axes``; otherwise the plant's model as :func:`maic_jax.rollout.model_arg` picks.

    Args:
        controllers: the :class:`~maic_jax.types.Controller` s (several: each
            :func:`~maic_jax.controllers.combined.can_combine`).
        params: their params (validated), in the same order.
        scs: the scenarios (as run: after ``quick``), one plant structure and timing.
        n_arms: arms per cell.
        seed: the run's seed.
        duration_s: simulated seconds (None: the whole protocol).
        ranges: the draw ranges.
        autotune: the :data:`AUTOTUNE` policy (:func:`compiler_options`).
        compile_once: shares compiled programs with other groups (None: compile here).
        turns: the build lock held while drawing, tracing and lowering, and the gate
            released once compiled and waited on before the run (None: neither); see
            :func:`_run_cells`.

    Returns:
        (controller, experiment) -> :class:`Cell`.
    """
    import jax

    from maic_jax import metrics, rollout
    from maic_jax.controllers import combined

    controllers, params = list(controllers), list(params)
    with turns.build_lock if turns else contextlib.nullcontext():
        t0 = time.perf_counter()  # the build's own time, not the wait for the lock
        g = lower_group(
            controllers, params, scs, n_arms=n_arms, seed=seed, duration_s=duration_s,
            ranges=ranges,
        )  # fmt: skip
    t1 = time.perf_counter()
    options = compiler_options(g.controller, autotune)
    compiled = (compile_once or CompileOnce())(g.lowered, options)
    t2 = time.perf_counter()
    if turns:  # the wait, like the build lock's, is in none of the seconds
        turns.gate.release(turns.key)
        turns.gate.wait()
    t3 = time.perf_counter()
    res = jax.device_get(compiled(*g.args)._replace(final_ctrl=None))
    t4 = time.perf_counter()
    seconds = {"build": t1 - t0, "compile": t2 - t1, "run": t4 - t3}
    group = tuple(sc.name for sc in scs)
    names = tuple(c.name for c in controllers)
    out = {}
    for k, (ctrl, p) in enumerate(zip(controllers, params, strict=True)):
        # a combined run accumulated every arm's readout keys; an arm keeps the error
        # kinds its own controller reports, the others as never accumulated
        has = combined.readout_keys(ctrl, p, g.dtype) if len(controllers) > 1 else None
        dropped = [] if has is None else [
            kind for key, kind in rollout.READOUT_ERRORS.items() if key not in has
        ]  # fmt: skip
        for i, (sc, d) in enumerate(zip(scs, g.drawn, strict=True)):
            lo = (k * len(scs) + i) * n_arms
            sl = slice(lo, lo + n_arms)
            pick = lambda tree, sl=sl: jax.tree.map(lambda x: np.asarray(x)[sl], tree)  # noqa: E731
            acc = pick(res.acc)
            for kind in dropped:
                acc[kind] = {name: np.zeros_like(v) for name, v in acc[kind].items()}
            arm = metrics.arm_metrics(acc, pick(res.flags))
            t, e = arm_curves(pick(res.logs), sc.goals_array)
            out[(ctrl.name, sc.name)] = Cell(
                controller=ctrl.name,
                experiment=sc.name,
                arms={name: np.asarray(v) for name, v in arm.items()},
                draws=dict(d.values),
                curve=curve_quartiles(t, e, arm["failed"]),
                group=group,
                seconds=seconds,
                rollout=names,
            )
    return out


def _protocol(experiments: Sequence[str], quick: bool) -> list:
    from maic_jax import scenarios as scen

    scs = [scen.get(e) for e in experiments]
    return [scen.quick(s) for s in scs] if quick else scs


def controller_params(name: str) -> object:
    """The parameters a cell of controller ``name`` runs with: its defaults, validated.

    Args:
        name: a registered controller.

    Returns:
        The Params pytree.
    """
    from maic_jax import controllers as registry

    ctrl = registry.get(name)
    p = ctrl.default_params()
    return p if ctrl.validate is None else ctrl.validate(p)


def plan_jobs(
    pending: Sequence[tuple[str, str]],
    *,
    quick: bool,
    params: Mapping[str, object],
    combine: bool,
) -> list[tuple[list, list, list]]:
    """The rollouts that make the ``pending`` (controller, experiment) cells.

    One per controller and group of experiments of one plant structure
    (:func:`maic_jax.experiments._group`); with ``combine``, the controllers that
    :func:`~maic_jax.controllers.combined.can_combine` and have the same pending group share
    one.

    Args:
        pending: the cells to make.
        quick: the short protocol.
        params: controller name -> its params.
        combine: run combinable controllers side by side.

    Returns:
        ``(controllers, their params, scenarios)`` per rollout, in the order first met.
    """
    from maic_jax import controllers as registry
    from maic_jax import experiments as exp_lib
    from maic_jax.controllers import combined

    by_ctrl: dict[str, list[str]] = {}
    for c, e in pending:
        by_ctrl.setdefault(c, []).append(e)
    jobs: list[tuple[list, list, list]] = []
    shared: dict[tuple[str, ...], tuple[list, list, list]] = {}
    for name, exps in by_ctrl.items():
        ctrl = registry.get(name)
        together = combine and combined.can_combine(ctrl)
        for g in exp_lib._group(_protocol(exps, quick)):
            key = tuple(sc.name for sc in g)
            if together and key in shared:
                shared[key][0].append(ctrl)
                shared[key][1].append(params[name])
                continue
            jobs.append(([ctrl], [params[name]], g))
            if together:
                shared[key] = jobs[-1]
    return jobs


def resumable(
    done: Mapping[tuple[str, str], Cell],
    experiments: Sequence[str],
    *,
    quick: bool,
    params: Mapping[str, object],
    combine: bool,
) -> dict[tuple[str, str], Cell]:
    """The cells of ``done`` made among the controllers this run makes them with.

    Side by side, a cell's float32 rounding depends on which controllers shared its rollout,
    so a cell from another set (a run of other ``--controllers``, or with ``combine`` set
    otherwise) is made again. The plan is :func:`plan_jobs` of every cell of the run, none
    done; a cell file that predates :attr:`Cell.rollout` (empty) is kept.

    Args:
        done: (controller, experiment) -> the cell found in the folder.
        experiments: the run's experiments.
        quick: the short protocol.
        params: controller name -> its params, for every controller of the run.
        combine: run combinable controllers side by side.

    Returns:
        The cells of ``done`` to keep.
    """
    every = [(c, e) for c in params for e in experiments]
    planned = {
        (c.name, sc.name): tuple(x.name for x in ctrls)
        for ctrls, _, group in plan_jobs(every, quick=quick, params=params, combine=combine)
        for c in ctrls
        for sc in group
    }
    return {k: cell for k, cell in done.items() if cell.rollout in ((), planned[k])}


def _run_cells(
    pending: Sequence[tuple[str, str]],
    *,
    quick: bool,
    n_arms: int,
    seed: int,
    duration_s: float | None,
    ranges: DrawRanges,
    workers: int,
    params: Mapping[str, object],
    on_cells: Callable[[dict[tuple[str, str], Cell], float], None],
    autotune: str = "auto",
    combine: bool = False,
) -> None:
    """Run the pending cells, grouped by controller and plant structure, ``workers`` jobs at a
    time (tracing holds the GIL, XLA's compiles and runs release it), each controller with
    ``params[name]``, each distinct program compiled once (:class:`CompileOnce`); with
    ``combine`` the controllers that can (:func:`~maic_jax.controllers.combined.can_combine`)
    run side by side, one job per group of experiments. ``on_cells`` gets each job's cells
    (in the calling thread) as it finishes.

    The jobs build (draw, trace, lower) one at a time, in the order they start: tracing holds
    the GIL, so builds side by side only share it and all end late, while one at a time the
    first job's build ends after its own time and its compile (which releases the GIL)
    overlaps the next builds; the first rollout starts sooner, and the device (or the
    cores) idle less at the start.

    On an accelerator the rollouts' runs take turns on the one device, and a compile with
    XLA:GPU's autotuners (MAIC-VAE's, :func:`compiler_options`) times its candidate kernels
    on it, behind whatever runs there: on an H100 MAIC-VAE's inertial program compiled in
    269 s while the combined rollouts ran, ending as the card freed, and its four-experiment
    program started ~20 s after the card had emptied (``reproduce_256_sliced-gpu.json``). So
    the autotuned rollouts start first and the other rollouts' runs wait until those that
    started with them have compiled (:class:`RunGate`): then the card idles at the start
    only, while they compile, and never at the end."""
    jobs = plan_jobs(pending, quick=quick, params=params, combine=combine)
    compile_once = CompileOnce()
    build_lock = InTurn()

    def autotuned(i: int) -> bool:  # compiled with XLA:GPU's autotuners
        senses = [s for c in jobs[i][0] for s in c.senses]
        return on_gpu and not _autotuners_off(senses, autotune)

    def order(i: int) -> tuple:
        """On the CPU longest first, so that no core idles at the end: the image controllers,
        then the bigger groups (time goes with arms). On an accelerator the autotuned
        rollouts first (see above), then the others, the bottle's group first in each (of
        MAIC-VAE's programs the bottle's took the longer to compile on an H100, 50 s against
        39 s, ``reproduce_rollouts-gpu.json``, and the gate opens when both are done)."""
        ctrls, _, group = jobs[i]
        bottle = any(sc.bottle is not None for sc in group)
        if on_cpu:
            image = any("image" in c.senses for c in ctrls)
            return (not image, -len(group) * len(ctrls), i)
        return (not autotuned(i), not bottle, i)

    import jax

    on_cpu = jax.default_backend() == "cpu"
    on_gpu = jax.default_backend() == "gpu"
    started = sorted(range(len(jobs)), key=order)
    # the jobs that start at once: later ones would wait for a worker the gate holds
    gate = RunGate(i for i in started[: max(1, workers)] if autotuned(i))

    def job(i: int):
        ctrls, ps, group = jobs[i]
        t0 = time.perf_counter()
        try:
            cells = run_group(
                ctrls, ps, group, n_arms=n_arms, seed=seed, duration_s=duration_s,
                ranges=ranges, autotune=autotune, compile_once=compile_once,
                turns=Turns(build_lock, gate, i),
            )  # fmt: skip
        finally:  # a job that fails before its compile holds no run back
            gate.release(i)
        return cells, time.perf_counter() - t0

    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        futures = {pool.submit(job, i): i for i in started}
        for fut in as_completed(futures):
            cells, seconds = fut.result()
            on_cells(cells, seconds)
    finally:  # on an error or interrupt, jobs not yet started are dropped
        pool.shutdown(wait=False, cancel_futures=True)


# -- the entry point -------------------------------------------------------------------------


def _mvae_description(params: Mapping[str, object]) -> dict | None:
    """The MVAE checkpoint that the MAIC-VAE controllers among ``params`` (name -> their
    params) read (the ablation too: its belief is the MVAE's latent), from its
    ``meta.json``; None when none of them reads one."""
    from maic_jax.controllers import maic_vae

    if not any(isinstance(p, maic_vae.Params) for p in params.values()):
        return None
    path = maic_vae.checkpoint_path()
    try:  # the repository's own checkpoints by their path in it, not this machine's
        shown = str(path.resolve().relative_to(Path(__file__).resolve().parents[2]))
    except ValueError:
        shown = str(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError):
        meta = {}
    return {
        "checkpoint": shown,
        "n_params": meta.get("n_params"),
        "n_train": meta.get("n_train"),
        "params_sha256": meta.get("params_sha256"),
    }


def device_description() -> str:
    """The device JAX runs on, in words.

    Returns:
        E.g. ``"2-core CPU (x86_64, AMD EPYC ...)"``, or the GPU's kind.
    """
    import platform

    import jax

    d = jax.devices()[0]
    if d.platform == "cpu":
        model = ""
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    model = ", " + line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        return f"{os.cpu_count()}-core CPU ({platform.machine()}{model})"
    n = jax.device_count()
    return f"{d.device_kind}" + (f" (x{n}; the run uses one)" if n > 1 else "")


def default_workers() -> int:
    """Rollouts at once by default: 2 on the CPU (each compiled program already uses the
    cores), 4 on an accelerator. There the programs' runs take turns on the card, so more
    at once only hide compiles behind runs, while with 8 at once the concurrent tracing and
    compiles slowed each compile about 16-fold (319 s against 19.8 s alone on an H100,
    ``docs/performance.md``). With the defaults a reproduction on a GPU is four rollouts
    (``plan_jobs``), all at once with 4: 439 s for 256 arms a cell on an H100
    (``bench/results/reproduce_256-gpu.json``); other counts are not timed with them.

    Returns:
        The number of worker threads.
    """
    import jax

    return 2 if jax.default_backend() == "cpu" else 4


def reproduce(
    controllers: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    *,
    n_arms: int = DEFAULT_ARMS,
    seed: int = 0,
    out: str | Path = DEFAULT_OUT,
    quick: bool = False,
    duration_s: float | None = None,
    ranges: DrawRanges = DrawRanges(),
    fresh: bool = False,
    cache: bool = True,
    docs: str | Path | None = None,
    workers: int | None = None,
    autotune: str = "auto",
    combine: bool | None = None,
    progress: Callable[[str], None] | None = None,
    command: str | None = None,
) -> ReproductionResult:
    """Run (or resume) every controller x experiment cell and write the report.

    Writes into ``out``: ``cells/*.json`` (as each finishes), ``config.json``,
    ``reproduction.md``, ``reproduction.json``, ``arms.csv`` and the figures
    (:func:`maic_jax.reproduce.report.write_all`). Inputs are checked before any work.

    Args:
        controllers: registry names (default :data:`DEFAULT_CONTROLLERS`).
        scenarios: experiments (default :data:`DEFAULT_EXPERIMENTS`).
        n_arms: arms per cell N (arm 0 the nominal experiment).
        seed: the seed K of the disturbances and arm keys.
        out: output folder.
        quick: the short protocol (goals held 5 s).
        duration_s: simulated seconds (None: the whole protocol), e.g. for tests.
        ranges: the draw ranges of arms 1..N-1.
        fresh: discard the cells in ``out`` (of any configuration) and run every cell.
        cache: use JAX's persistent compilation cache (:func:`enable_compilation_cache`).
        docs: also write ``docs/reproduction.md`` with its figures in ``docs/img/``.
        workers: rollouts built, compiled and run at once (threads; default
            :func:`default_workers`); the numbers do not depend on it.
        autotune: XLA:GPU's autotuners, an :data:`AUTOTUNE` policy (:func:`compiler_options`);
            on a GPU it is part of the configuration, on the CPU it does nothing.
        combine: run the controllers that can side by side in one rollout per group of
            experiments (:func:`run_group`; None: on an accelerator, whose rollouts are bound
            by the plant's kernel launches; not on the CPU, whose default run's time
            (``bench/results/reproduce_default-cpu.json``) is measured with each controller
            alone).
        progress: called with a line per finished group.
        command: the command line shown in the report (default: this function's call).

    Returns:
        The :class:`ReproductionResult`.

    Raises:
        ValueError: bad input, an unwritable ``out``, or another configuration in ``out``.
    """
    from maic_jax.reproduce import report

    controllers = list(DEFAULT_CONTROLLERS if controllers is None else controllers)
    scenarios = list(DEFAULT_EXPERIMENTS if scenarios is None else scenarios)
    workers = default_workers() if workers is None else workers
    _check_positive_int(workers, "workers")
    _check_autotune(autotune)
    if combine is None:
        import jax

        combine = jax.default_backend() != "cpu"
    out = check_inputs(controllers, scenarios, n_arms, out, duration_s, seed)
    draws_lib.check_ranges(ranges)
    if docs is not None:
        _check_writable(Path(docs) / "img")
    t_start = time.perf_counter()
    cache_path = enable_compilation_cache(cache)
    config = run_config(
        n_arms=n_arms, seed=seed, quick=quick, duration_s=duration_s, ranges=ranges,
        autotune=autotune, combine=combine,
    )  # fmt: skip
    hash_ = config_hash(config)
    _prepare_out(out, config, hash_, fresh)
    if command is None:
        command = (
            f"reproduce({controllers}, {scenarios}, n_arms={n_arms}, seed={seed}, "
            f"out={str(out)!r}, quick={quick}"
            + (f", duration_s={duration_s}" if duration_s is not None else "")
            + ")"
        )

    params = {c: controller_params(c) for c in controllers}  # each built (and loaded) once
    fingerprints = {c: params_fingerprint(p) for c, p in params.items()}
    done = _load_cells(out, controllers, scenarios, hash_, fingerprints)
    done = resumable(done, scenarios, quick=quick, params=params, combine=combine)
    resumed = sorted(f"{c}/{e}" for c, e in done)
    pending = [(c, e) for c in controllers for e in scenarios if (c, e) not in done]
    if progress and done:
        progress(f"resuming: {len(done)} cell(s) already in {out / 'cells'}")

    def on_cells(cells: dict[tuple[str, str], Cell], seconds: float) -> None:
        for (c, e), cell in cells.items():
            doc = cell_to_json(cell, hash_, fingerprints[c])
            write_text_atomic(cell_path(out, c, e), json.dumps(doc))
            done[(c, e)] = cell
        if progress:
            names = ", ".join(dict.fromkeys(c for c, _ in cells))
            exps = ", ".join(dict.fromkeys(e for _, e in cells))
            progress(
                f"[{len(done)}/{len(controllers) * len(scenarios)}] {names}: {exps} "
                f"({seconds:.1f} s)"
            )

    _run_cells(
        pending,
        quick=quick,
        n_arms=n_arms,
        seed=seed,
        duration_s=duration_s,
        ranges=ranges,
        workers=workers,
        params=params,
        on_cells=on_cells,
        autotune=autotune,
        combine=combine,
    )
    cells = {c: {e: done[(c, e)] for e in scenarios} for c in controllers}
    analysis = report.analyse(cells)
    import jax

    run = {
        "command": command,
        "device": device_description(),
        "backend": jax.default_backend(),
        "precision": config["precision"],
        "wall_s": time.perf_counter() - t_start,
        "workers": workers,
        "autotune": autotune,
        "combine": combine,
        "cells_run": [f"{c}/{e}" for c, e in pending],
        "cells_resumed": resumed,
        "compilation_cache": None if cache_path is None else str(cache_path),
        "params_fingerprints": fingerprints,
        "mvae": _mvae_description(params),
        "date": time.strftime("%Y-%m-%d"),
        "out": str(out),
    }
    run["invocations"] = _log_invocation(out, run)
    files = report.write_all(
        out, config=config, config_hash=hash_, cells=cells, analysis=analysis, run=run,
        docs=docs,
    )  # fmt: skip
    return ReproductionResult(config, hash_, cells, analysis, run, out, tuple(files))


def report_only(
    out: str | Path = DEFAULT_OUT,
    controllers: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    *,
    docs: str | Path | None = None,
) -> ReproductionResult:
    """Write the report of the finished cells in ``out`` again, running nothing.

    The cells are read as they are, of the configuration in ``out/config.json`` (a run made on
    another machine, e.g. a GPU run's cells unpacked on a laptop); the facts of the run
    (command, device, invocations) come from ``out/reproduction.json`` when it is there.

    Args:
        out: a folder written by :func:`reproduce`.
        controllers: registry names (default :data:`DEFAULT_CONTROLLERS`).
        scenarios: experiments (default :data:`DEFAULT_EXPERIMENTS`).
        docs: also write ``docs/reproduction.md`` with its figures in ``docs/img/``.

    Returns:
        The :class:`ReproductionResult`.

    Raises:
        ValueError: ``out`` holds no configuration, or a cell asked for is missing.
    """
    from maic_jax.reproduce import report

    controllers = list(DEFAULT_CONTROLLERS if controllers is None else controllers)
    scenarios = list(DEFAULT_EXPERIMENTS if scenarios is None else scenarios)
    out = Path(out)
    try:
        saved = json.loads((out / "config.json").read_text())
        config, hash_ = saved["config"], saved["hash"]
    except (OSError, ValueError, KeyError, TypeError):
        raise ValueError(f"{out} holds no run of maic reproduce (no config.json)") from None
    done: dict[tuple[str, str], Cell] = {}
    for c in controllers:
        for e in scenarios:
            try:
                doc = json.loads(cell_path(out, c, e).read_text())
            except (OSError, ValueError):
                continue
            if doc.get("config_hash") == hash_ and doc.get("format") == FORMAT:
                done[(c, e)] = cell_from_json(doc)
    missing = [f"{c}/{e}" for c in controllers for e in scenarios if (c, e) not in done]
    if missing:
        raise ValueError(
            f"{out} lacks {len(missing)} cell(s) of this configuration ({', '.join(missing[:4])}"
            + (", ..." if len(missing) > 4 else "")
            + "); run maic reproduce with the same options to make them"
        )
    if docs is not None:
        _check_writable(Path(docs) / "img")
    try:
        run = dict(json.loads((out / "reproduction.json").read_text())["run"])
    except (OSError, ValueError, KeyError, TypeError):
        run = {"command": f"maic reproduce --out {out}", "device": "unknown", "wall_s": 0.0,
               "date": time.strftime("%Y-%m-%d")}  # fmt: skip
    run.setdefault("cells_run", [])
    run.setdefault("cells_resumed", sorted(f"{c}/{e}" for c, e in done))
    path = out / "invocations.jsonl"
    if path.exists():
        run["invocations"] = [
            json.loads(line) for line in path.read_text().splitlines() if line.strip()
        ]
    cells = {c: {e: done[(c, e)] for e in scenarios} for c in controllers}
    analysis = report.analyse(cells)
    files = report.write_all(
        out, config=config, config_hash=hash_, cells=cells, analysis=analysis, run=run,
        docs=docs,
    )  # fmt: skip
    return ReproductionResult(config, hash_, cells, analysis, run, out, tuple(files))


# -- the command line ------------------------------------------------------------------------


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def canonical_command(args: argparse.Namespace) -> str:
    """The command line of parsed ``maic reproduce`` arguments (what the report shows).

    Args:
        args: the parsed arguments.

    Returns:
        ``maic reproduce --arms N ...`` with the options that change the numbers or files.
    """
    parts = ["maic", "reproduce", "--arms", str(args.arms)]
    if os.environ.get("MAIC_JAX_MVAE"):  # the image controllers' MVAE (see maic_vae)
        parts.insert(0, f"MAIC_JAX_MVAE={os.environ['MAIC_JAX_MVAE']}")
    for flag, value in (("--controllers", args.controllers), ("--scenarios", args.scenarios)):
        if value:
            parts += [flag, ",".join(_csv(value))]
    if args.seed:
        parts += ["--seed", str(args.seed)]
    parts += ["--out", str(args.out)]
    if args.quick:
        parts.append("--quick")
    if args.duration is not None:
        parts += ["--duration", f"{args.duration:g}"]
    if args.autotune != "auto":
        parts += ["--autotune", args.autotune]
    if args.combine != "auto":
        parts += ["--combine", args.combine]
    if args.docs:
        parts += ["--docs", str(args.docs)]
    return " ".join(shlex.quote(p) for p in parts)


def cmd_reproduce(args: argparse.Namespace) -> int:
    """``maic reproduce``: run or resume the cells, print where the report is.

    Args:
        args: the options parsed by the parser of :func:`add_cli`.

    Returns:
        The exit status (0; errors raise ``ValueError``, which ``maic`` prints as one line).
    """
    from maic_jax import precision

    precision.configure()

    def progress(msg: str) -> None:
        print(f"maic reproduce: {msg}", file=sys.stderr, flush=True)

    if args.report_only:
        res = report_only(
            args.out,
            _csv(args.controllers) if args.controllers else None,
            _csv(args.scenarios) if args.scenarios else None,
            docs=args.docs,
        )
        n = sum(len(per) for per in res.cells.values())
        print(f"wrote {res.out / 'reproduction.md'} from {n} cells (nothing run)",
              file=sys.stderr)  # fmt: skip
        return 0
    try:
        res = reproduce(
            _csv(args.controllers) if args.controllers else None,
            _csv(args.scenarios) if args.scenarios else None,
            n_arms=args.arms,
            seed=args.seed,
            out=args.out,
            quick=args.quick,
            duration_s=args.duration,
            fresh=args.fresh,
            cache=not args.no_cache,
            docs=args.docs,
            workers=args.workers,
            autotune=args.autotune,
            combine={"auto": None, "on": True, "off": False}[args.combine],
            progress=progress,
            command=canonical_command(args),
        )
    except KeyboardInterrupt:
        print(
            f"maic reproduce: interrupted; the finished cells stay in {Path(args.out) / 'cells'}"
            ", and the same command resumes",
            file=sys.stderr,
            flush=True,
        )
        os._exit(130)  # a rollout still running in a worker thread would hold up the exit
    counts = {}
    for v in res.analysis.verdicts:
        counts[v.outcome] = counts.get(v.outcome, 0) + 1
    summary = ", ".join(f"{n} {k}" for k, n in counts.items())
    print(
        f"wrote {res.out / 'reproduction.md'} ({len(res.run['cells_run'])} cell(s) run, "
        f"{len(res.run['cells_resumed'])} resumed, {res.run['wall_s']:.0f} s; verdicts: "
        f"{summary})",
        file=sys.stderr,
    )
    return 0


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None


def add_cli(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``reproduce`` subcommand to the ``maic`` command line.

    Args:
        subparsers: the ``maic`` parser's subparsers.

    Returns:
        The ``reproduce`` subparser.
    """
    p = subparsers.add_parser(
        "reproduce",
        help="the paper's Tables 1-2 over many arms: statistics, verdicts, report",
        description=(
            "Run every controller x experiment cell for N arms (arm 0 the nominal experiment, "
            "arms 1..N-1 drawn around it), with bootstrap intervals, rankings against the "
            "paper's, the claims' verdicts and a markdown report. Resumes by cell. See "
            "docs/reproduction.md."
        ),
    )
    p.add_argument(
        "--arms", type=_int, default=DEFAULT_ARMS, help=f"arms per cell (default {DEFAULT_ARMS})"
    )
    p.add_argument(
        "--controllers", default=None, help="comma list (default: all eight, with the ablations)"
    )
    p.add_argument("--scenarios", default=None, help="comma list (default: all five)")
    p.add_argument("--seed", type=_int, default=0, help="seed of the draws and arm keys")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--quick", action="store_true", help="short protocol: goals held 5 s")
    p.add_argument(
        "--duration", type=_float, default=None,
        help="seconds to simulate (default: the whole protocol; for tests)",
    )  # fmt: skip
    p.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    p.add_argument(
        "--workers", type=_int, default=None,
        help="rollouts built, compiled and run at once (threads; default 2 on the CPU, 4 on "
        "a GPU); the numbers do not depend on it",
    )  # fmt: skip
    p.add_argument(
        "--autotune", choices=AUTOTUNE, default="auto",
        help="XLA:GPU's autotuners: on, off, or auto (off but for the camera controllers, "
        "whose image decoder needs them); nothing on the CPU",
    )  # fmt: skip
    p.add_argument(
        "--combine", choices=("auto", "on", "off"), default="auto",
        help="run the controllers without the camera (all but maic-vae) side by side, one "
        "rollout per group of experiments (auto: on an accelerator, not on the CPU)",
    )  # fmt: skip
    p.add_argument(
        "--fresh",
        action="store_true",
        help="discard the cells in --out (also another configuration's) and run every cell",
    )
    p.add_argument(
        "--docs", default=None,
        help="also write DIR/reproduction.md with its figures in DIR/img/ (e.g. docs)",
    )  # fmt: skip
    p.add_argument(
        "--report-only", action="store_true",
        help="write the report of the cells in --out again (of its own configuration), run nothing",
    )  # fmt: skip
    p.set_defaults(func=cmd_reproduce)
    return p
