"""Load a controller exported by ``maic export``: jax, numpy and the standard library only.

This one file never imports ``maic_jax``; copy it next to an artifact (``maic export``
does) and use it alone::

    import export_loader
    ctrl = export_loader.load("artifact_dir")          # checks metadata and hashes
    state = ctrl.init({"q": q, "dq": dq})              # arrays of shape (b, 7)
    for k in ticks:
        if ctrl.slow_every and k % ctrl.slow_every == 0:
            state = ctrl.slow_step(state, obs, goal)
        state, tau = ctrl.step(state, obs, goal)       # tau (b, 7) Nm, before the FCI

``obs`` and ``goal`` are mappings of arrays with a leading batch axis ``b`` (1 or many arms):
``q``, ``dq`` (rad, rad/s) and the controller's extra readings (``ee`` m, ``image``
grey), and the goal's ``q`` (+ ``ee``, ``image``). ``state`` is an opaque tuple of arrays
that goes back in unchanged. With params passed as inputs (``maic export --pass-params``)
every call takes ``params=`` (a tuple of arrays; default: the exported values,
``ctrl.params``).

Refusals (:class:`ExportError`, a ``ValueError`` with a one-line message): missing or
malformed metadata, an artifact whose SHA-256 differs from the metadata (corrupted or
altered), a jax version outside the metadata's window, a platform the artifact was not
lowered for, and inputs of the wrong shape, batch size or dtype.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

FORMAT = "maic-jax-export/1"
METADATA_FILE = "metadata.json"


class ExportError(ValueError):
    """A refused artifact or call (one-line message)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def _version(v: str) -> tuple[int, ...]:
    """Leading numeric release of a version string: '0.10.2.dev1' -> (0, 10, 2)."""
    nums = []
    for part in str(v).split("."):
        m = re.match(r"\d+", part)
        if m is None:
            break
        nums.append(int(m.group()))
    return tuple(nums)


def current_platform() -> str:
    """The default backend as jax.export names platforms (cpu, cuda, rocm, tpu).

    Returns:
        ``"cpu"``, ``"cuda"``, ``"rocm"`` or ``"tpu"``.
    """
    backend = jax.default_backend()
    if backend in ("gpu", "cuda", "rocm"):
        version = str(getattr(jax.devices()[0].client, "platform_version", "")).lower()
        return "rocm" if "rocm" in version else "cuda"
    return backend


def _sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise ExportError(f"cannot read {what} {path}: {e.strerror or e}") from e


def _check_hash(blob: bytes, expected: str, path: Path) -> None:
    got = _sha256(blob)
    if got != expected:
        raise ExportError(
            f"{path.name}: SHA-256 {got[:16]}... does not match the metadata's "
            f"{str(expected)[:16]}...: the artifact is corrupted or was altered"
        )


class Function:
    """One exported function: checked call ``fn(*arrays)`` and unchecked ``fn.call``."""

    def __init__(self, name: str, spec: dict, exported: Any, device: Any):
        self.name = name
        self.inputs: list[dict] = spec["inputs"]
        self.outputs: list[dict] = spec["outputs"]
        self.exported = exported
        self._device = device
        #: The jitted exported call without input checks (flat arrays in, flat tuple out).
        self.call = jax.jit(exported.call)
        # per input: (shape with -1 on batch axes, dtype, batch axes), for a fast check
        self._expect = [
            (
                tuple(-1 if isinstance(d, str) else int(d) for d in i["shape"]),
                np.dtype(i["dtype"]),
                tuple(k for k, d in enumerate(i["shape"]) if isinstance(d, str)),
            )
            for i in self.inputs
        ]

    def check(self, args: Sequence[Any]) -> None:
        """Refuse arguments whose count, shapes (one batch size ``b``) or dtypes differ.

        Args:
            args: the flat input arrays of a call.

        Raises:
            ExportError: naming the input and what was expected.
        """
        if len(args) != len(self._expect):
            raise ExportError(
                f"{self.name}: got {len(args)} input arrays, expected {len(self.inputs)} "
                f"({', '.join(i['name'] for i in self.inputs)})"
            )
        batch = None
        for arg, (shape_want, dtype_want, batch_axes), spec in zip(
            args, self._expect, self.inputs, strict=True
        ):
            shape = arg.shape
            if batch_axes and len(shape) == len(shape_want):
                if batch is None:
                    batch = shape[batch_axes[0]]
                shape_want = tuple(
                    batch if i in batch_axes else d for i, d in enumerate(shape_want)
                )
            if shape != shape_want or (batch is not None and batch < 1):
                b = "" if batch is None else f" with b = {batch}"
                raise ExportError(
                    f"{self.name}: input {spec['name']} has shape {tuple(shape)}, expected "
                    f"({', '.join(map(str, spec['shape']))}){b}"
                )
            if arg.dtype != dtype_want:
                raise ExportError(
                    f"{self.name}: input {spec['name']} has dtype {arg.dtype}, expected "
                    f"{spec['dtype']} (the artifact's dtype)"
                )

    def __call__(self, *args: Any) -> tuple:
        args = tuple(a if hasattr(a, "dtype") else np.asarray(a) for a in args)
        self.check(args)
        if self._device is None:
            return self.call(*args)
        with jax.default_device(self._device):
            return self.call(*args)


class LoadedController:
    """An exported controller: ``init``, ``step`` and (if any) ``slow_step`` callables."""

    def __init__(self, path: Path, metadata: dict, functions: dict, params: tuple | None):
        self.path = path
        self.metadata = metadata
        self.functions: dict[str, Function] = functions
        self.name: str = metadata["controller"]
        self.dtype: str = metadata["dtype"]
        self.slow_every: int = int(metadata.get("slow_every", 0))
        self.readings: list[str] = list(metadata["readings"])
        self.goal_fields: list[str] = list(metadata["goal"])
        #: Exported params values (``--pass-params`` artifacts), else None.
        self.params = params
        init_in = [i["name"] for i in metadata["functions"]["init"]["inputs"]]
        self.n_params = sum(n.startswith("params") for n in init_in)
        self.n_state = len(metadata["functions"]["init"]["outputs"])
        self.torque_limits: dict = metadata["torque_limits"]
        if "slow_step" not in functions:
            self.slow_step = None  # type: ignore[assignment]

    def _params(self, params: Sequence | None) -> tuple:
        if self.n_params == 0:
            if params is not None:
                raise ExportError(f"{self.name}: params are baked into this artifact")
            return ()
        return tuple(self.params if params is None else params)

    def _fields(self, what: str, d: Mapping[str, Any]) -> tuple:
        names = self.readings if what == "obs" else self.goal_fields
        try:
            if len(d) == len(names):  # the common case: exactly the fields, no None
                return tuple(d[k] for k in names)
        except (KeyError, TypeError):
            pass
        if not isinstance(d, Mapping):
            raise ExportError(f"{self.name}: {what} must be a mapping of arrays, got {type(d)}")
        extra = sorted(k for k, v in d.items() if k not in names and v is not None)
        if extra:
            raise ExportError(f"{self.name}: {what} has unexpected entries {extra}")
        missing = [k for k in names if d.get(k) is None]
        if missing:
            raise ExportError(
                f"{self.name}: {what} lacks {missing} (this controller takes {names})"
            )
        return tuple(d[k] for k in names)

    def _state(self, state: Sequence) -> tuple:
        state = tuple(state)
        if len(state) != self.n_state:
            raise ExportError(
                f"{self.name}: state has {len(state)} arrays, expected {self.n_state} "
                "(pass back what init/step returned)"
            )
        return state

    def init(self, obs: Mapping[str, Any], params: Sequence | None = None) -> tuple:
        """Controller state for arms reading ``obs``.

        Args:
            obs: reading name -> (b, ...) array: ``q``, ``dq`` (rad, rad/s) and the controller's
                senses.
            params: the params as inputs (``--pass-params`` artifacts; default ``ctrl.params``);
                None for baked params.

        Returns:
            The state: a tuple of arrays with the batch axis b, to pass back unchanged.

        Raises:
            ExportError: a missing or unexpected reading, or an input of the wrong shape or dtype.
        """
        return tuple(self.functions["init"](*self._params(params), *self._fields("obs", obs)))

    def step(
        self,
        state: Sequence,
        obs: Mapping[str, Any],
        goal: Mapping[str, Any],
        params: Sequence | None = None,
    ) -> tuple[tuple, Any]:
        """One control tick: ``(state, tau)``, tau (b, 7) Nm before the FCI.

        Args:
            state: the state the last call returned.
            obs: this tick's readings, name -> (b, ...) array.
            goal: the goal, name -> (b, ...) array (``q`` rad [, ``ee``, ``image``]).
            params: the params as inputs (``--pass-params`` artifacts; default ``ctrl.params``);
                None for baked params.

        Returns:
            ``(state, tau)``: the new state and tau (b, 7) Nm.

        Raises:
            ExportError: a wrong state length, a missing or unexpected entry, or an input of the
                wrong shape or dtype.
        """
        out = self.functions["step"](
            *self._params(params),
            *self._state(state),
            *self._fields("obs", obs),
            *self._fields("goal", goal),
        )
        return tuple(out[:-1]), out[-1]

    def slow_step(
        self,
        state: Sequence,
        obs: Mapping[str, Any],
        goal: Mapping[str, Any],
        params: Sequence | None = None,
    ) -> tuple:
        """The slow update, at the start of every block of ``slow_every`` ticks.

        Args:
            state: the state the last call returned.
            obs: this tick's readings (the new camera frame for an image controller).
            goal: the goal.
            params: the params as inputs (``--pass-params`` artifacts; default ``ctrl.params``);
                None for baked params.

        Returns:
            The new state.

        Raises:
            ExportError: as :meth:`step`.
        """
        return tuple(
            self.functions["slow_step"](
                *self._params(params),
                *self._state(state),
                *self._fields("obs", obs),
                *self._fields("goal", goal),
            )
        )


def _avals_match(spec_list: list[dict], avals: Sequence[Any]) -> bool:
    if len(spec_list) != len(avals):
        return False
    for spec, aval in zip(spec_list, avals, strict=True):
        shape = [d if isinstance(d, int) else str(d) for d in aval.shape]
        if shape != spec["shape"] or str(aval.dtype) != spec["dtype"]:
            return False
    return True


def load(
    path: str | Path,
    *,
    platform: str | None = None,
    enable_x64: bool = True,
) -> LoadedController:
    """Check and load the exported controller in directory ``path``.

    ``platform``: where to run (default: jax's default backend). ``enable_x64``: turn on
    ``jax_enable_x64`` for a float64 artifact (otherwise such an artifact is refused when
    x64 is off, since jax would silently make its inputs float32).

    Args:
        path: the artifact directory (``metadata.json`` and the ``.jaxexport`` files).
        platform: where to run (default: :func:`current_platform`).
        enable_x64: turn on ``jax_enable_x64`` for a float64 artifact.

    Returns:
        The :class:`LoadedController`.

    Raises:
        ExportError: missing or malformed metadata, a jax version outside the artifact's window, a
            platform it was not lowered for, a float64 artifact with x64 off and
            ``enable_x64=False``, a file whose SHA-256 differs, or functions that differ from the
            metadata.
    """
    path = Path(path)
    md_path = path / METADATA_FILE
    if not md_path.is_file():
        raise ExportError(f"{path}: no {METADATA_FILE}; not an exported controller directory")
    try:
        md = json.loads(_read(md_path, "metadata"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ExportError(f"{md_path}: not valid JSON ({e})") from e
    if not isinstance(md, dict) or md.get("format") != FORMAT:
        got = md.get("format") if isinstance(md, dict) else None
        raise ExportError(f"{md_path}: format {got!r} is not {FORMAT!r}")
    for key in ("controller", "dtype", "platforms", "functions", "jax_window", "readings", "goal"):
        if key not in md:
            raise ExportError(f"{md_path}: metadata lacks {key!r}")

    win = md["jax_window"]
    have = _version(jax.__version__)
    if have < _version(win["min"]) or have >= _version(win["below"]):
        raise ExportError(
            f"{md['controller']}: jax {jax.__version__} is outside this artifact's window "
            f"[{win['min']}, {win['below']}) (exported with jax {md.get('jax_version')})"
        )

    platform = platform or current_platform()
    if platform not in md["platforms"]:
        raise ExportError(
            f"{md['controller']}: artifact lowered for {', '.join(md['platforms'])}, "
            f"not for {platform}; re-export with --platforms including {platform}"
        )
    try:
        device = jax.devices("gpu" if platform in ("cuda", "rocm") else platform)[0]
    except RuntimeError as e:
        raise ExportError(f"{md['controller']}: no {platform} device here ({e})") from e
    if platform == current_platform():
        device = None  # the default device: no context switch per call

    if md["dtype"] == "float64" and not jax.config.jax_enable_x64:
        if not enable_x64:
            raise ExportError(
                f"{md['controller']}: float64 artifact but jax_enable_x64 is off; enable it "
                "(or re-export with --dtype float32)"
            )
        jax.config.update("jax_enable_x64", True)

    functions = {}
    for name, spec in md["functions"].items():
        file = path / spec["file"]
        blob = _read(file, "artifact")
        _check_hash(blob, spec["sha256"], file)
        try:
            exported = jax.export.deserialize(bytearray(blob))
        except Exception as e:  # any failure to parse is a refusal, with its cause
            raise ExportError(f"{file.name}: cannot deserialize ({type(e).__name__}: {e})") from e
        if platform not in exported.platforms:
            raise ExportError(f"{file.name}: lowered for {exported.platforms}, not {platform}")
        if not (
            _avals_match(spec["inputs"], exported.in_avals)
            and _avals_match(spec["outputs"], exported.out_avals)
        ):
            raise ExportError(f"{file.name}: inputs/outputs differ from the metadata's")
        functions[name] = Function(name, spec, exported, device)
    for needed in ("init", "step"):
        if needed not in functions:
            raise ExportError(f"{md_path}: no {needed!r} function")

    params = None
    pf = md.get("params_file")
    if pf:
        file = path / pf["file"]
        blob = _read(file, "params")
        _check_hash(blob, pf["sha256"], file)
        import io

        with np.load(io.BytesIO(blob)) as z:
            params = tuple(jax.numpy.asarray(z[f"arr_{i}"]) for i in range(len(pf["names"])))
    if md.get("slow_every") and "slow_step" not in functions:
        raise ExportError(f"{md_path}: slow_every is set but there is no slow_step")
    return LoadedController(path, md, functions, params)
