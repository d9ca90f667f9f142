"""Search spaces of controller parameters, declared in one place per controller.

A search space is a tuple of :class:`Dim`. Each dimension sets one field of the
controller's ``Params`` NamedTuple from one search coordinate ``v``:

- ``mode="value"``: ``field = v`` (broadcast to the field's default shape, e.g. one
  variance for all seven joints);
- ``mode="scale"``: ``field = v * default`` (a per-joint vector such as the impedance
  stiffness ``K`` keeps its shape across joints and is scaled as a whole).

A unit point ``u in [0, 1]^d`` (from a grid, uniform random or a scrambled Sobol / Halton
sequence) maps to a value per dimension::

    v = low + u (high - low)                         (linear)
    v = exp(log low + u (log high - log low))        (log-scaled: variances, gains, rates)

Log scaling is the natural choice for positive scale parameters (variances, precisions,
gains and rates span decades). :data:`SPACES` declares the spaces of the controllers we
know; any other controller (a later one, or a user's) gets :func:`auto_space`, built from
its ``Params`` field names (``var_*`` fields are variances; other positive float fields
are scaled around their default by 0.1-10x; ``dt`` and ``use_*`` switches are never
searched), and any field can be
searched by naming it: :func:`parse_dim` reads ``"field=low:high[:lin|log][:value|scale]"``.

:func:`validate` rejects bad input before any work starts: an empty or inverted range, a
field the controller does not have, a log range or a variance that is not positive; it
also runs the controller's own ``validate`` on the corners of the box.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
from jaxtyping import Float

PyTree = Any


class Dim(NamedTuple):
    """One search dimension: field ``name`` of the controller's Params in [low, high]."""

    name: str
    low: float
    high: float
    log: bool = True
    mode: str = "value"  # "value" | "scale"

    @property
    def column(self) -> str:
        """The CSV column of this coordinate (``K_scale`` for a scale dimension)."""
        return f"{self.name}_scale" if self.mode == "scale" else self.name


Space = tuple[Dim, ...]

#: Variances (rad^2 and the like) searched over four decades around the published values
#: (Pezzato et al.: 1, 1, 5, 10; MAIC paper: 3, 3, 5, 5).
_VARIANCES: Space = (
    Dim("var_q", 0.01, 100.0),
    Dim("var_dq", 0.01, 100.0),
    Dim("var_mu", 0.1, 100.0),
    Dim("var_dmu", 0.1, 100.0),
)

#: The declared spaces, one per controller. A controller missing here gets auto_space.
SPACES: dict[str, Space] = {
    # impedance: franka_ros K, D scaled as a whole; the reference filter's bandwidth (rad/s)
    "ic": (
        Dim("K", 0.1, 3.0, mode="scale"),
        Dim("D", 0.1, 3.0, mode="scale"),
        Dim("ref_omega", 0.5, 20.0),
    ),
    # AIC: variances, belief rate k_mu (1/s; published 11.67, 18.67) and action rate k_a
    # (published 9 (paper), 200 (Pezzato, real robot), 900 (MAIC code)).
    "aic": _VARIANCES + (Dim("k_mu", 1.0, 100.0), Dim("k_a", 10.0, 5000.0)),
    # uAIC: variances, k_mu, the PID gains scaled as a whole (per-joint vectors).
    "uaic": _VARIANCES
    + (
        Dim("k_mu", 1.0, 100.0),
        Dim("kp", 0.1, 10.0, mode="scale"),
        Dim("kd", 0.1, 10.0, mode="scale"),
        Dim("ki", 0.01, 100.0, mode="scale"),
    ),
    # MAIC-GP (fields read from maic_jax/controllers/maic_gp.py): the AIC's plus the
    # end-effector sense's variance (m^2; paper 6) and rate (paper 1.4).
    "maic-gp": _VARIANCES
    + (
        Dim("var_ee", 0.1, 100.0),
        Dim("k_mu", 1.0, 100.0),
        Dim("k_ee", 0.1, 100.0),
        Dim("k_a", 10.0, 5000.0),
    ),
    "maic-gp-ablated": _VARIANCES + (Dim("k_mu", 1.0, 100.0), Dim("k_a", 10.0, 5000.0)),
    # MPC (maic_jax/controllers/mpc.py): the cost weights W_goal, W_a scaled as a whole
    # (the model step h must stay SLOW_EVERY ticks; bounds are the robot's).
    "mpc": (Dim("w_goal", 0.1, 10.0, mode="scale"), Dim("w_a", 0.1, 10.0, mode="scale")),
}

#: Ranges by field name for controllers without a declared space (auto_space): the MAIC
#: paper's end-effector variance 6 and rates k_ee 1.4, k_q 1.5, k_v 0.2 (Meo et al.).
FIELD_HINTS: dict[str, Dim] = {
    **{d.name: d for d in _VARIANCES},
    "var_ee": Dim("var_ee", 0.1, 100.0),
    "var_f": Dim("var_f", 0.1, 100.0),
    "k_mu": Dim("k_mu", 1.0, 100.0),
    "k_a": Dim("k_a", 10.0, 5000.0),
}

#: Fields never searched automatically (the integration step is not a tuning knob).
NOT_SEARCHED = ("dt",)


def is_variance(name: str) -> bool:
    """Fields that hold a variance (must stay > 0)."""
    return name.startswith("var") or name.startswith("sigma")


def fields(params: PyTree) -> tuple[str, ...]:
    """Field names of a Params NamedTuple or (flax struct) dataclass; static dataclass
    fields (``pytree_node=False``) are left out. ValueError for other pytrees."""
    names = getattr(params, "_fields", None)
    if names is not None:
        return tuple(names)
    if dataclasses.is_dataclass(params):
        return tuple(
            f.name for f in dataclasses.fields(params) if f.metadata.get("pytree_node", True)
        )
    raise ValueError(
        f"search needs params with named fields (NamedTuple or dataclass), "
        f"got {type(params).__name__}"
    )


def replace(params: PyTree, **values: Any) -> PyTree:
    """``params`` with fields replaced (NamedTuple or dataclass)."""
    if hasattr(params, "_replace"):
        return params._replace(**values)
    return dataclasses.replace(params, **values)


def is_array_field(value: Any) -> bool:
    """A field holding one numeric array (not a nested pytree such as a learned model)."""
    return isinstance(value, (np.ndarray, jax.Array, float, int, np.number)) and not isinstance(
        value, bool
    )


def array_fields(params: PyTree) -> dict[str, np.ndarray]:
    """The numeric array fields of params, as numpy (for files and descriptions)."""
    return {
        f: np.asarray(getattr(params, f))
        for f in fields(params)
        if is_array_field(getattr(params, f))
    }


def auto_space(params: PyTree) -> Space:
    """A space from the Params field names: FIELD_HINTS, ``var_*`` variances (value, log,
    default / 10 .. default * 10, or scaled 0.1-10x when per-joint), other positive float
    fields scaled 0.1-10x (log); ``dt``, non-float and non-positive fields are left out."""
    dims = []
    for name in fields(params):
        if (
            name in NOT_SEARCHED
            or name.startswith("use_")  # switches and weights in [0, 1], not gains
            or not is_array_field(getattr(params, name))
        ):
            continue
        v = np.asarray(getattr(params, name))
        if not np.issubdtype(v.dtype, np.floating) or v.size == 0 or np.any(v <= 0):
            continue
        if name in FIELD_HINTS and v.size == 1:
            dims.append(FIELD_HINTS[name])
        elif v.size == 1:
            dims.append(Dim(name, float(v) / 10.0, float(v) * 10.0))
        else:
            dims.append(Dim(name, 0.1, 10.0, mode="scale"))
    return tuple(dims)


def space_for(
    controller: str, params: PyTree, extra: Sequence[str] = (), only: Sequence[str] = ()
) -> Space:
    """The search space of ``controller``: declared (:data:`SPACES`) or :func:`auto_space`,
    with dimensions from ``extra`` specs (:func:`parse_dim`) added or replacing those of the
    same field, then restricted to the fields in ``only`` (when given)."""
    base = SPACES.get(controller)
    space = list(auto_space(params) if base is None else base)
    for spec in extra:
        d = parse_dim(spec)
        space = [x for x in space if x.name != d.name] + [d]
    if only:
        names = [x.name for x in space]
        missing = [n for n in only if n not in names]
        if missing:
            raise ValueError(
                f"{controller}: no search dimension for {missing}; declared: {names} "
                "(add one with --dim FIELD=LOW:HIGH)"
            )
        space = [x for x in space if x.name in only]
    return tuple(space)


def parse_dim(spec: str) -> Dim:
    """``"field=low:high[:lin|log][:value|scale]"`` -> Dim (default log, value)."""
    if "=" not in spec:
        raise ValueError(f"bad dimension {spec!r}: expected FIELD=LOW:HIGH[:lin|log][:value|scale]")
    name, rest = spec.split("=", 1)
    parts = rest.split(":")
    if len(parts) < 2:
        raise ValueError(f"bad dimension {spec!r}: expected FIELD=LOW:HIGH[:lin|log][:value|scale]")
    try:
        low, high = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"bad dimension {spec!r}: LOW and HIGH must be numbers") from None
    log, mode = True, "value"
    for opt in parts[2:]:
        if opt in ("lin", "log"):
            log = opt == "log"
        elif opt in ("value", "scale"):
            mode = opt
        else:
            raise ValueError(f"bad dimension {spec!r}: unknown option {opt!r}")
    return Dim(name.strip(), low, high, log, mode)


def validate(
    space: Space,
    params: PyTree,
    controller: str,
    check: Callable[[PyTree], PyTree] | None = None,
) -> Space:
    """Reject a bad space before any work starts (ValueError with one clear line)."""
    if not space:
        raise ValueError(f"{controller}: the search space is empty")
    names = fields(params)
    seen = set()
    for d in space:
        where = f"{controller}: search range of {d.name}"
        if d.name not in names:
            raise ValueError(
                f"{controller} has no parameter {d.name!r}; its parameters: {', '.join(names)}"
            )
        if d.name in seen:
            raise ValueError(f"{where}: declared twice")
        seen.add(d.name)
        if d.mode not in ("value", "scale"):
            raise ValueError(f"{where}: mode must be 'value' or 'scale', got {d.mode!r}")
        if not (np.isfinite(d.low) and np.isfinite(d.high)):
            raise ValueError(f"{where} must be finite, got [{d.low}, {d.high}]")
        if d.low >= d.high:
            kind = "empty" if d.low == d.high else "inverted"
            raise ValueError(f"{where} is {kind}: low {d.low} must be < high {d.high}")
        if is_variance(d.name) and d.low <= 0:
            raise ValueError(f"{where}: a variance must be > 0, got low {d.low}")
        if d.log and d.low <= 0:
            raise ValueError(f"{where}: a log-scaled range must be > 0, got low {d.low}")
        if d.mode == "scale" and d.low <= 0:
            raise ValueError(f"{where}: a scale factor must be > 0, got low {d.low}")
        if not is_array_field(getattr(params, d.name)):
            raise ValueError(f"{where}: field is not a numeric array")
        v = np.asarray(getattr(params, d.name))
        if not np.issubdtype(v.dtype, np.floating):
            raise ValueError(f"{where}: field is not a float array (dtype {v.dtype})")
    if check is not None:
        for corner in (0.0, 1.0):
            check(at(space, params, from_unit(space, np.full((1, len(space)), corner))[0]))
    return tuple(space)


def from_unit(space: Space, u: Float[np.ndarray, "n d"]) -> Float[np.ndarray, "n d"]:
    """Map unit points to search values (linear or log per dimension)."""
    u = np.asarray(u, dtype=np.float64)
    lo = np.array([np.log(d.low) if d.log else d.low for d in space])
    hi = np.array([np.log(d.high) if d.log else d.high for d in space])
    x = lo + u * (hi - lo)
    is_log = np.array([d.log for d in space])
    return np.where(is_log, np.exp(x), x)


def to_coords(space: Space, values: np.ndarray) -> np.ndarray:
    """Search values -> unconstrained-ish coordinates (log for log dims), for gradients."""
    is_log = np.array([d.log for d in space])
    values = np.asarray(values, dtype=np.float64)
    return np.where(is_log, np.log(np.where(is_log, values, 1.0)), values)


def coord_bounds(space: Space) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the coordinates of :func:`to_coords`."""
    lo = np.array([np.log(d.low) if d.log else d.low for d in space])
    hi = np.array([np.log(d.high) if d.log else d.high for d in space])
    return lo, hi


def points(space: Space, method: str, n: int, seed: int = 0) -> Float[np.ndarray, "n d"]:
    """``n`` unit points of a method: ``grid`` (k points per dimension with k^d <= n,
    endpoints included, k >= 2), ``random`` (uniform), ``sobol`` / ``halton`` (scrambled
    low-discrepancy sequences of scipy.stats.qmc). Deterministic given ``seed``."""
    d = len(space)
    if n < 1:
        raise ValueError(f"number of trials must be >= 1, got {n}")
    if method == "grid":
        k = max(2, int(np.floor(n ** (1.0 / d) + 1e-9)))
        axes = np.meshgrid(*([np.linspace(0.0, 1.0, k)] * d), indexing="ij")
        return np.stack([a.ravel() for a in axes], axis=1)
    if method == "random":
        return np.random.default_rng(seed).random((n, d))
    if method in ("sobol", "halton"):
        from scipy.stats import qmc  # scipy is a dependency of jax

        eng = (
            qmc.Sobol(d, scramble=True, seed=seed)
            if method == "sobol"
            else qmc.Halton(d, scramble=True, seed=seed)
        )
        if method == "sobol":
            m = int(np.ceil(np.log2(n)))
            return eng.random_base2(m)[:n]  # a power-of-two prefix keeps the balance
        return eng.random(n)
    raise ValueError(f"unknown search method {method!r}; choose grid, random, sobol or halton")


def to_params(
    space: Space, base: PyTree, values: Float[np.ndarray, "n d"], broadcast: bool = True
) -> PyTree:
    """Batched Params: the searched fields set from ``values`` with a leading axis n; the
    other fields broadcast to (n, ...) too (``broadcast=True``) or left as in ``base``
    (``broadcast=False``: pass ``batched_fields`` to :func:`maic_jax.sweep.evaluate`)."""
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[0]
    out = {}
    if broadcast:
        for name in fields(base):
            out[name] = jax.tree.map(
                lambda b: np.broadcast_to(np.asarray(b), (n,) + np.shape(b)).copy(),
                getattr(base, name),
            )
    for j, d in enumerate(space):
        b0 = np.asarray(getattr(base, d.name))
        b = b0.astype(np.float64)
        v = values[:, j].reshape((n,) + (1,) * b.ndim)
        val = v * b if d.mode == "scale" else np.broadcast_to(v, (n,) + b.shape)
        out[d.name] = val.astype(b0.dtype)
    return replace(base, **out)


def at(space: Space, base: PyTree, row: Float[np.ndarray, " d"]) -> PyTree:
    """Unbatched Params at one point of the space."""
    p = to_params(space, base, np.asarray(row)[None], broadcast=False)
    return replace(p, **{d.name: np.asarray(getattr(p, d.name))[0] for d in space})


__all__ = [
    "Dim",
    "array_fields",
    "at",
    "FIELD_HINTS",
    "SPACES",
    "Space",
    "auto_space",
    "coord_bounds",
    "from_unit",
    "parse_dim",
    "points",
    "replace",
    "space_for",
    "to_coords",
    "to_params",
    "validate",
]
