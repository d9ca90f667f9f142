"""Controller export: a jit-compiled controller that runs without this library.

``maic export --controller NAME --out DIR`` serialises a controller's ``init`` and ``step``
(and ``slow_step`` when it has one) with :func:`jax.export.export` (StableHLO, the format
``jax.export`` keeps loadable across jax releases) into ``DIR``:

- ``init.jaxexport``, ``step.jaxexport`` [, ``slow_step.jaxexport``]: the serialised
  functions, lowered for every platform asked for (default ``cpu`` and ``cuda``; lowering
  for CUDA needs no GPU);
- ``metadata.json``: controller, params (values), model hash
  (:func:`maic_jax.panda.model_hash`), jax version and the version window the loader
  accepts, platforms, dtype, every input and output (name, shape, dtype, unit), the torque
  limits, the slow period, and the SHA-256 of every artifact file;
- ``params.npz`` (only with ``--pass-params``): the params leaves the functions take;
- ``export_loader.py``: a copy of :mod:`maic_jax.export_loader`, the one-file loader that
  imports only jax, numpy and the standard library.

Calling convention. Every exported function takes and returns *flat tuples of arrays* (no
library pytree types cross the boundary, so the loader needs none of our classes). With a
symbolic batch dimension ``b`` (:func:`jax.export.symbolic_shape`) one artifact serves 1 or
many arms; the functions are ``vmap`` of the library's per-arm functions::

    init(     [P...],        O...)       -> S...            S = state leaves (b, ...)
    step(     [P...], S...,  O..., G...) -> (S..., tau)     tau (b, 7) Nm
    slow_step([P...], S...,  O..., G...) -> S...            (controllers with slow_every > 0)

``O`` are the readings ``q, dq`` (b, 7) [, ``ee`` (b, 3)] [, ``image`` (b, H, W)] in the
controller's senses, ``G`` the goal ``q`` (b, 7) [, ``ee``] [, ``image``] and ``P`` the
params' array leaves in tree order, shared by all arms (only with ``pass_params``;
otherwise the params, learned models such as GP or MVAE weights included, are constants
inside the artifact). Python scalars in params (static settings such as a horizon) are
always baked in. ``tau`` is the command *before* the FCI (clip to ``TAU_MAX``, 1000 Nm/s
rate limit, gravity compensation by the robot), exactly what the library's ``step``
returns.

Multi-rate controllers (``slow_every`` > 0, e.g. the MPC at 10 Hz): the caller calls
``slow_step`` at the start of every block of ``slow_every`` ticks, before that tick's
``step``, with the same readings and goal (tick 0 included), as
:func:`maic_jax.rollout.simulate` does.

One module for one concept, the artifact: what is lowered, the calling convention, the
metadata that describes it and the command line that writes it must change together, or
an artifact and its loader disagree.

Precision: the artifact is traced in one dtype (``float64`` by the CPU policy of
:mod:`maic_jax.precision`, ``float32`` for GPUs with ``--dtype float32``), recorded in
the metadata; the loader checks every input's dtype.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import maic_jax
from maic_jax import panda
from maic_jax.files import write_text_atomic
from maic_jax.types import Controller, Goal, Obs

#: Format tag written to (and checked by) the metadata.
FORMAT = "maic-jax-export/1"
METADATA_FILE = "metadata.json"
PARAMS_FILE = "params.npz"
LOADER_FILE = "export_loader.py"
SUFFIX = ".jaxexport"
BATCH = "b"
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
#: Units of the readings, goals and torque (state leaves are opaque controller state).
UNITS = {
    "q": "rad",
    "dq": "rad/s",
    "ee": "m (flange position, base frame)",
    "image": "grey level in [0, 1]",
    "tau": "Nm (command before the FCI clip and rate limit; the robot adds gravity)",
}
#: Params leaves with more elements than this are summarised in the metadata (shape, dtype,
#: SHA-256) instead of listed: learned weights are inside the artifact or params.npz.
MAX_LISTED = 1024

PyTree = Any


class ExportedController(NamedTuple):
    """An export in memory: ``metadata`` (JSON-able), ``files`` (file name -> bytes)."""

    metadata: dict
    files: dict[str, bytes]


# ----------------------------------------------------------------------------- params


def _is_array(x: Any) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


def cast_params(params: PyTree, dtype) -> PyTree:
    """Floating array leaves to ``dtype``, other array leaves to jax arrays; Python scalars
    (static settings) unchanged. Call under the x64 setting of the export.

    Args:
        params: a params pytree.
        dtype: the float dtype (``"float64"`` or ``"float32"``).

    Returns:
        The pytree with its array leaves cast.
    """

    def cast(x):
        if not _is_array(x):
            return x
        a = np.asarray(x)
        if np.issubdtype(a.dtype, np.floating):
            return jnp.asarray(a, dtype)
        return jnp.asarray(a)

    return jax.tree.map(cast, params)


def _fields(obj: Any) -> list[str] | None:
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return list(obj._fields)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [f.name for f in dataclasses.fields(obj)]
    if isinstance(obj, Mapping):
        return list(obj)
    return None


def _replace(obj: Any, **kw: Any) -> Any:
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return obj._replace(**kw)
    if dataclasses.is_dataclass(obj):
        return dataclasses.replace(obj, **kw)
    return {**obj, **kw}


def _like(old: Any, new: Any, where: str) -> Any:
    """JSON value ``new`` converted like ``old`` (array dtype, Python scalar or tuple type)."""
    if isinstance(new, Mapping):
        return override_params(old, new, where)
    try:
        if _is_array(old):
            return jnp.asarray(np.asarray(new, dtype=np.asarray(old).dtype))
        if isinstance(old, bool):
            return bool(new)
        if isinstance(old, int):
            if float(new) != int(new):
                raise ValueError
            return int(new)
        if isinstance(old, float):
            return float(new)
        if isinstance(old, tuple):
            return tuple(new)
    except (TypeError, ValueError) as e:
        raise ValueError(f"params: {where} = {new!r} does not fit {old!r}") from e
    raise ValueError(f"params: {where} cannot be set from JSON (a {type(old).__name__})")


def override_params(params: PyTree, values: Mapping[str, Any], where: str = "") -> PyTree:
    """``params`` with the fields named in ``values`` replaced (nested mappings for nested
    params). Unknown names raise ValueError listing the fields.

    Args:
        params: a params pytree of named fields (NamedTuple, dataclass or mapping).
        values: field -> value (JSON values; a mapping for a nested field).
        where: the path prefix of the fields, for messages.

    Returns:
        The params with those fields replaced, each converted like the value it replaces.

    Raises:
        ValueError: an unknown field or a value that does not fit.
    """
    fields = _fields(params)
    if fields is None:
        raise ValueError(f"params: {where or 'params'} has no named fields to set")
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(
            f"params: unknown field(s) {unknown} in {where or 'params'}; fields: {fields}"
        )
    get = params.__getitem__ if isinstance(params, Mapping) else lambda k: getattr(params, k)
    new = {k: _like(get(k), v, f"{where}{k}") for k, v in values.items()}
    return _replace(params, **new)


def params_from_json(ctrl: Controller, path: str | Path) -> PyTree:
    """Default params of ``ctrl`` overridden by a JSON file (e.g. a sweep's best point).

    Accepted: ``{"k_a": 300, ...}`` or ``{"controller": NAME, "params": {...}}``.

    Args:
        ctrl: the controller.
        path: the JSON file.

    Returns:
        The controller's default params with the file's fields.

    Raises:
        ValueError: an unreadable file, invalid JSON, another controller's file, or a field
            :func:`override_params` refuses.
    """
    try:
        obj = json.loads(Path(path).read_text())
    except OSError as e:
        raise ValueError(f"cannot read params file {path}: {e.strerror or e}") from e
    except json.JSONDecodeError as e:
        raise ValueError(f"params file {path} is not valid JSON: {e}") from e
    if not isinstance(obj, dict):
        raise ValueError(f"params file {path} must hold a JSON object")
    if "params" in obj:
        if obj.get("controller", ctrl.name) != ctrl.name:
            raise ValueError(
                f"params file {path} is for controller {obj['controller']!r}, not {ctrl.name!r}"
            )
        obj = obj["params"]
        if not isinstance(obj, dict):
            raise ValueError(f"params file {path}: 'params' must be a JSON object")
    return override_params(ctrl.default_params(), obj)


def _sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def describe(tree: PyTree) -> Any:
    """A JSON-able description of a params pytree: small arrays as values, large ones (learned
    weights) as ``{"shape", "dtype", "sha256"}``, Python scalars as they are.

    Args:
        tree: a params pytree.

    Returns:
        Nested dicts and lists of JSON values.
    """
    if _is_array(tree):
        a = np.asarray(tree)
        if a.size <= MAX_LISTED:
            return a.tolist()
        b = np.ascontiguousarray(a)
        return {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": _sha256(b.tobytes())}
    fields = _fields(tree)
    if fields is not None:
        get = tree.__getitem__ if isinstance(tree, Mapping) else lambda k: getattr(tree, k)
        return {k: describe(get(k)) for k in fields}
    if isinstance(tree, (list, tuple)):
        return [describe(v) for v in tree]
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return tree
    return repr(tree)


# ----------------------------------------------------------------------------- export


def reading_shapes(
    ctrl: Controller, image_shape: tuple[int, int] | None = None
) -> dict[str, tuple[int, ...]]:
    """Per-arm shapes of the readings the controller takes (``q``, ``dq`` + its senses).

    Args:
        ctrl: the controller.
        image_shape: (H, W) of the image sense (default: the camera's 128 x 128).

    Returns:
        Reading name -> per-arm shape: ``q`` (7,), ``dq`` (7,) [, ``ee`` (3,)] [, ``image`` (H, W)].
    """
    shapes: dict[str, tuple[int, ...]] = {"q": (panda.N_JOINTS,), "dq": (panda.N_JOINTS,)}
    if "ee" in ctrl.senses:
        shapes["ee"] = (3,)
    if "image" in ctrl.senses:
        if image_shape is None:
            from maic_jax.senses import camera

            image_shape = (camera.IMAGE_SIZE, camera.IMAGE_SIZE)
        shapes["image"] = tuple(int(s) for s in image_shape)
    return shapes


def default_jax_window(version: str = jax.__version__) -> dict[str, str]:
    """Versions the loader accepts: from the exporting jax up to (excluding) two minor
    releases later (jax.export keeps artifacts loadable by later releases for >= 6 months).

    Args:
        version: the exporting jax's version.

    Returns:
        ``{"min": version, "below": "major.minor+2"}``.
    """
    parts = [int("".join(c for c in p if c.isdigit()) or 0) for p in version.split(".")[:2]]
    major, minor = (parts + [0, 0])[:2]
    return {"min": version, "below": f"{major}.{minor + 2}"}


def _spec_list(names: list[str], avals, units: dict[str, str]) -> list[dict]:
    out = []
    for name, aval in zip(names, avals, strict=True):
        shape = [d if isinstance(d, int) else str(d) for d in aval.shape]
        out.append(
            {"name": name, "shape": shape, "dtype": str(aval.dtype), "unit": units.get(name, "")}
        )
    return out


def export_controller(
    ctrl: Controller | str,
    params: PyTree | None = None,
    *,
    platforms: tuple[str, ...] = ("cpu", "cuda"),
    pass_params: bool = False,
    dtype: str | None = None,
    image_shape: tuple[int, int] | None = None,
    jax_window: dict[str, str] | None = None,
) -> ExportedController:
    """Serialise ``ctrl``'s init, step (and slow_step) with ``params`` (default: its
    defaults) baked in, or taken as inputs when ``pass_params``. See the module docstring
    for the calling convention. ``dtype``: ``"float64"`` or ``"float32"`` (default: the
    precision policy of this machine, float64 on CPU).

    Args:
        ctrl: a Controller or a registered name.
        params: its params (default: its defaults), validated.
        platforms: the lowering platforms, among :data:`PLATFORMS`.
        pass_params: take the params' array leaves as inputs instead of baking them in.
        dtype: ``"float64"`` or ``"float32"``.
        image_shape: (H, W) of the image sense (default: the camera's).
        jax_window: the jax versions the loader accepts (default :func:`default_jax_window`).

    Returns:
        The :class:`ExportedController` (metadata and serialised files).

    Raises:
        ValueError: unknown platforms or dtype, or params the controller rejects.
    """
    from maic_jax import controllers, precision

    ctrl = controllers.get(ctrl) if isinstance(ctrl, str) else ctrl
    platforms = tuple(platforms)
    bad = [p for p in platforms if p not in PLATFORMS]
    if not platforms or bad:
        raise ValueError(f"export: platforms must be among {PLATFORMS}, got {platforms}")
    dtype = dtype or ("float64" if precision.default_x64() else "float32")
    if dtype not in ("float64", "float32"):
        raise ValueError(f"export: dtype must be float64 or float32, got {dtype!r}")
    with jax.enable_x64(dtype == "float64"):
        return _export(ctrl, params, platforms, pass_params, dtype, image_shape, jax_window)


def _export(ctrl, params, platforms, pass_params, dtype, image_shape, jax_window):
    fdt = jnp.dtype(dtype)
    params = ctrl.default_params() if params is None else params
    if ctrl.validate is not None:
        params = ctrl.validate(params)
    params = cast_params(params, fdt)
    p_paths, p_def = jax.tree_util.tree_flatten_with_path(params)
    p_leaves = [leaf for _, leaf in p_paths]
    p_idx = [i for i, leaf in enumerate(p_leaves) if _is_array(leaf)] if pass_params else []
    p_names = ["params" + jax.tree_util.keystr(p_paths[i][0]) for i in p_idx]
    p_specs = [jax.ShapeDtypeStruct(p_leaves[i].shape, p_leaves[i].dtype) for i in p_idx]

    (b,) = jax.export.symbolic_shape(BATCH)
    shapes = reading_shapes(ctrl, image_shape)
    fields = list(shapes)  # readings, in Obs order
    g_fields = [f for f in fields if f != "dq"]  # goal: q [, ee] [, image], in Goal order
    o_specs = [jax.ShapeDtypeStruct((b, *shapes[f]), fdt) for f in fields]
    g_specs = [jax.ShapeDtypeStruct((b, *shapes[f]), fdt) for f in g_fields]

    def assemble(p_in) -> PyTree:
        leaves = list(p_leaves)
        for i, v in zip(p_idx, p_in, strict=True):
            leaves[i] = v
        return jax.tree.unflatten(p_def, leaves)

    def obs_of(vals) -> Obs:
        return Obs(**dict(zip(fields, vals, strict=True)))

    def goal_of(vals) -> Goal:
        return Goal(**dict(zip(g_fields, vals, strict=True)))

    state_shape = jax.eval_shape(
        lambda *o: jax.vmap(lambda ob: ctrl.init(params, ob))(obs_of(o)), *o_specs
    )
    s_paths, s_def = jax.tree_util.tree_flatten_with_path(state_shape)
    s_specs = [leaf for _, leaf in s_paths]
    s_names = ["state" + jax.tree_util.keystr(path) for path, _ in s_paths]
    n_p, n_s, n_o = len(p_specs), len(s_specs), len(o_specs)

    def split(args):
        p = assemble(args[:n_p])
        s = jax.tree.unflatten(s_def, args[n_p : n_p + n_s])
        o = obs_of(args[n_p + n_s : n_p + n_s + n_o])
        g = goal_of(args[n_p + n_s + n_o :])
        return p, s, o, g

    def flat_state(state, what: str) -> tuple:
        leaves, treedef = jax.tree.flatten(state)
        if treedef != s_def:
            raise ValueError(f"export: {ctrl.name}.{what} returned a state of another structure")
        return tuple(leaves)

    def init_flat(*args):
        p = assemble(args[:n_p])
        return flat_state(jax.vmap(lambda o: ctrl.init(p, o))(obs_of(args[n_p:])), "init")

    def step_flat(*args):
        p, s, o, g = split(args)
        s2, tau = jax.vmap(lambda s_, o_, g_: ctrl.step(p, s_, o_, g_))(s, o, g)
        return (*flat_state(s2, "step"), tau)

    def slow_flat(*args):
        p, s, o, g = split(args)
        s2 = jax.vmap(lambda s_, o_, g_: ctrl.slow_step(p, s_, o_, g_))(s, o, g)
        return flat_state(s2, "slow_step")

    o_names = [f"obs/{f}" for f in fields]
    g_names = [f"goal/{f}" for f in g_fields]
    units = {f"obs/{f}": UNITS[f] for f in fields} | {f"goal/{f}": UNITS[f] for f in g_fields}
    units["tau"] = UNITS["tau"]
    units.update({n: "controller state (opaque: pass back unchanged)" for n in s_names})
    units.update({n: "controller parameter" for n in p_names})
    todo: list[tuple[str, Callable, list, list[str], list[str]]] = [
        ("init", init_flat, p_specs + o_specs, p_names + o_names, s_names),
        (
            "step",
            step_flat,
            p_specs + s_specs + o_specs + g_specs,
            p_names + s_names + o_names + g_names,
            s_names + ["tau"],
        ),
    ]
    if ctrl.slow_step is not None:
        todo.append(
            (
                "slow_step",
                slow_flat,
                p_specs + s_specs + o_specs + g_specs,
                p_names + s_names + o_names + g_names,
                s_names,
            )
        )

    files: dict[str, bytes] = {}
    functions: dict[str, dict] = {}
    calling_convention = None
    for fname, fn, specs, in_names, out_names in todo:
        exp = jax.export.export(jax.jit(fn), platforms=platforms)(*specs)
        blob = bytes(exp.serialize())
        calling_convention = exp.calling_convention_version
        files[fname + SUFFIX] = blob
        functions[fname] = {
            "file": fname + SUFFIX,
            "sha256": _sha256(blob),
            "bytes": len(blob),
            "inputs": _spec_list(in_names, exp.in_avals, units),
            "outputs": _spec_list(out_names, exp.out_avals, units),
        }

    params_file = None
    if pass_params:
        buf = io.BytesIO()
        np.savez(buf, *[np.asarray(p_leaves[i]) for i in p_idx])
        files[PARAMS_FILE] = buf.getvalue()
        params_file = {"file": PARAMS_FILE, "sha256": _sha256(files[PARAMS_FILE]), "names": p_names}

    tick_s = float(panda.mj_model().opt.timestep)
    metadata = {
        "format": FORMAT,
        "controller": ctrl.name,
        "maic_jax_version": maic_jax.__version__,
        "params_mode": "input" if pass_params else "baked",
        "params": describe(params),
        "params_file": params_file,
        "model_hash": panda.model_hash(),
        "model_file": "maic_jax/assets/panda.xml",
        "jax_version": jax.__version__,
        "jax_window": jax_window or default_jax_window(),
        "calling_convention_version": calling_convention,
        "platforms": list(platforms),
        "dtype": dtype,
        "batch_dim": BATCH,
        "senses": list(ctrl.senses),
        "readings": fields,
        "goal": g_fields,
        "tick_s": tick_s,
        "slow_every": int(ctrl.slow_every) if ctrl.slow_step is not None else 0,
        "torque_limits": {
            "tau_max": panda.TAU_MAX.tolist(),
            "tau_rate_max": float(panda.TAU_RATE_MAX),
            "unit": "Nm, Nm/s",
            "note": "tau from step is the command; the FCI (or the plant) clips it to "
            "+-tau_max and limits its rate to tau_rate_max",
        },
        "joint_limits": {"q_min": panda.Q_MIN.tolist(), "q_max": panda.Q_MAX.tolist()},
        "functions": functions,
        "usage": (
            "state = init(obs); every tick k: [if slow_every and k % slow_every == 0: "
            "state = slow_step(state, obs, goal)]; state, tau = step(state, obs, goal)"
        ),
    }
    return ExportedController(metadata=metadata, files=files)


def save(exported: ExportedController, out: str | Path) -> Path:
    """Write an export into directory ``out`` (created) with a copy of the loader; the
    metadata is written last, so an interrupted save is refused by the loader.

    Args:
        exported: the export.
        out: the directory (created).

    Returns:
        ``out`` as a Path.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stale = out / METADATA_FILE
    if stale.exists():
        stale.unlink()
    for name, blob in exported.files.items():
        (out / name).write_bytes(blob)
    shutil.copyfile(Path(__file__).with_name(LOADER_FILE), out / LOADER_FILE)
    write_text_atomic(out / METADATA_FILE, json.dumps(exported.metadata, indent=1) + "\n")
    return out


def export(name: str, out: str | Path, params: PyTree | None = None, **kw: Any) -> Path:
    """Export controller ``name`` into ``out`` (see :func:`export_controller`).

    Args:
        name: a registered controller name.
        out: the directory (created).
        params: its params (default: its defaults).
        **kw: the options of :func:`export_controller` (``platforms``, ``pass_params``, ``dtype``,
            ...).

    Returns:
        The directory written.
    """
    return save(export_controller(name, params, **kw), out)


def loader_module():
    """The one-file loader imported from its file under the name ``export_loader``, as the
    copy written beside an artifact is imported (for tests and benchmarks in-process).

    Returns:
        The module ``export_loader`` (a fresh import of ``maic_jax/export_loader.py``).
    """
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "export_loader", Path(__file__).with_name("export_loader.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def standalone_sys_path() -> list[str]:
    """``sys.path`` entries holding jax and its dependencies (numpy, ml_dtypes, scipy,
    opt_einsum, flatbuffers), for a child process that must run the loader without
    ``maic_jax``: start it with ``python -I -S`` (no site hooks, hence no editable-install
    path hook) and put these entries on its ``sys.path``.

    Returns:
        The directories, without duplicates.
    """
    import importlib.util

    paths: list[str] = []
    for mod in ("jax", "jaxlib", "numpy", "ml_dtypes", "scipy", "opt_einsum", "flatbuffers"):
        spec = importlib.util.find_spec(mod)
        if spec is None or not spec.submodule_search_locations:
            continue
        parent = str(Path(list(spec.submodule_search_locations)[0]).parent)
        if parent not in paths:
            paths.append(parent)
    return paths


# ----------------------------------------------------------------------------- CLI


def cmd_export(args: argparse.Namespace) -> int:
    """``maic export``: write an exported controller into ``args.out``.

    Args:
        args: the parsed options of :func:`add_cli`.

    Returns:
        The exit status, 0.

    Raises:
        ValueError: an unknown controller or bad options (the CLI prints one line).
    """
    from maic_jax import controllers, precision

    precision.configure()
    if args.controller not in controllers.names():
        raise ValueError(
            f"unknown or unavailable controller {args.controller!r}; "
            f"available: {', '.join(controllers.names())}"
        )
    ctrl = controllers.get(args.controller)
    platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
    params = params_from_json(ctrl, args.params) if args.params else None
    window = None
    if args.jax_below:
        window = {"min": jax.__version__, "below": args.jax_below}
    exported = export_controller(
        ctrl,
        params,
        platforms=platforms,
        pass_params=args.pass_params,
        dtype=args.dtype,
        image_shape=None if args.image_size is None else (args.image_size, args.image_size),
        jax_window=window,
    )
    out = save(exported, args.out)
    md = exported.metadata
    sizes = ", ".join(f"{k} {v['bytes'] / 1e3:.0f} kB" for k, v in md["functions"].items())
    print(
        f"exported {md['controller']} ({md['params_mode']} params, {md['dtype']}, "
        f"{'+'.join(md['platforms'])}) to {out}: {sizes}"
    )
    return 0


def add_cli(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``export`` subcommand to the ``maic`` command line.

    Args:
        subparsers: the ``maic`` parser's subparsers.

    Returns:
        The ``export`` subparser.
    """
    p = subparsers.add_parser(
        "export",
        help="serialise a controller (jax.export) to run without maic_jax",
        description=(
            "Serialise a controller's init, step (and slow_step) with jax.export for "
            "loading by export_loader.py (jax + numpy only). See docs/export.md."
        ),
    )
    p.add_argument("--controller", required=True, help="registered controller name")
    p.add_argument("--params", default=None, help="JSON file of params overrides (optional)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--platforms", default="cpu,cuda", help="comma list (default: cpu,cuda)")
    p.add_argument(
        "--pass-params",
        action="store_true",
        help="take params as inputs (written to params.npz) instead of baking them in",
    )
    p.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default=None,
        help="float dtype of the artifact (default: the precision policy, float64 on CPU)",
    )
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="side of the square images of an image-sensing controller (default: the camera's)",
    )
    p.add_argument(
        "--jax-below",
        default=None,
        help="first jax version the loader refuses (default: two minor releases later)",
    )
    p.set_defaults(func=cmd_export)
    return p
