"""Params files: one controller's params as JSON (the CLI's and the table's ``--params``).

``{"controller": name, "params": {field: value}, ...info}``, written by the gain search
(``best_params.json``) and read back validated by :func:`load_params`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from maic_jax import metrics
from maic_jax import search_space as ss
from maic_jax.sweep.problem import get_controller
from maic_jax.types import Controller

PyTree = Any


def _jsonable(x) -> Any:
    a = np.asarray(x)
    return a.item() if a.ndim == 0 else a.tolist()


def save_params(path: str | Path, controller: str, params: PyTree, **info: Any) -> None:
    """Write ``{"controller": name, "params": {field: value}, ...info}`` as JSON (numeric
    array fields only: a nested field such as a learned sense's model keeps its default).

    Args:
        path: the JSON file (parent folders are made).
        controller: the controller's registered name.
        params: its params.
        **info: more entries of the document (e.g. the loss of the trial).
    """
    doc = {
        "controller": controller,
        "params": {f: _jsonable(v) for f, v in ss.array_fields(params).items()},
        **info,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(metrics.to_json(doc) + "\n")


def load_params(path: str | Path, controller: str | Controller) -> PyTree:
    """Params of ``controller`` from a file of :func:`save_params` (validated).

    Fields missing from the file keep their defaults; a file for another controller or a
    field the controller does not have is a ValueError.

    Args:
        path: the JSON file.
        controller: the controller, or its registered name.

    Returns:
        The controller's default params with the file's fields, validated.

    Raises:
        ValueError: an unreadable file, another controller's file, or a field the controller does
            not have.
    """
    ctrl = get_controller(controller)
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read params file {path}: {e}") from None
    if not isinstance(doc, dict) or "params" not in doc:
        raise ValueError(f"{path}: not a params file (needs 'controller' and 'params')")
    if doc.get("controller") != ctrl.name:
        raise ValueError(f"{path} holds params of {doc.get('controller')!r}, not {ctrl.name!r}")
    base = ctrl.default_params()
    names = ss.fields(base)
    unknown = [k for k in doc["params"] if k not in names]
    if unknown:
        raise ValueError(f"{path}: {ctrl.name} has no parameters {unknown}; fields: {names}")
    vals = {
        k: jnp.asarray(v, dtype=np.asarray(getattr(base, k)).dtype)
        for k, v in doc["params"].items()
    }
    p = ss.replace(base, **vals)
    return ctrl.validate(p) if ctrl.validate is not None else p
