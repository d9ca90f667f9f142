"""Shared checks of controller parameters and presets (one copy for every controller).

Each controller's ``validate_params`` states its rules as data::

    check_fields("aic", p, positive=Params._fields, shapes=JOINT_SHAPES)

and keeps only what is its own (a GP's structure, the MPC's bound feasibility) in code.
Every message starts with the controller's name and names the parameter, e.g.
``"aic: parameter var_q must be > 0, got 0.0"``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from maic_jax import panda, search_space
from maic_jax.types import Controller

#: A scalar or one value per joint: the shapes of most gains and variances.
JOINT_SHAPES: tuple[tuple[int, ...], ...] = ((), (panda.N_JOINTS,))

Shape = tuple[Any, ...]  # ints, optionally led by ``...`` (any leading dimensions)


def param_fields(params: Any) -> tuple[str, ...]:
    """Array field names of a Params NamedTuple or flax struct dataclass (static fields,
    ``pytree_node=False``, left out; :func:`maic_jax.search_space.fields`).

    Args:
        params: a Params NamedTuple or flax struct dataclass.

    Returns:
        The names of its array fields, in declaration order.
    """
    return search_space.fields(params)


def _shape_ok(shape: tuple[int, ...], allowed: Shape) -> bool:
    if allowed[:1] == (Ellipsis,):
        tail = tuple(allowed[1:])
        return len(shape) >= len(tail) and shape[len(shape) - len(tail) :] == tail
    return shape == tuple(allowed)


def _describe(allowed: Sequence[Shape]) -> str:
    def one(s: Shape) -> str:
        if tuple(s) == ():
            return "a scalar"
        if s[:1] == (Ellipsis,):
            return f"an array of shape (..., {', '.join(map(str, s[1:]))})"
        return f"a {tuple(s)} vector" if len(s) == 1 else f"an array of shape {tuple(s)}"

    return " or ".join(one(s) for s in allowed)


def check_fields(
    controller: str,
    params: Any,
    *,
    fields: Sequence[str] | None = None,
    positive: Collection[str] = (),
    nonnegative: Collection[str] = (),
    within: Mapping[str, tuple[float, float]] | None = None,
    choices: Mapping[str, tuple[float, ...]] | None = None,
    shapes: Sequence[Shape] | Mapping[str, Sequence[Shape]] | None = None,
) -> None:
    """Raise ValueError unless every checked field is finite, of an allowed shape and in range.

    Args:
        controller: the name the messages start with (``"aic"``).
        params: a Params NamedTuple or flax struct dataclass.
        fields: the fields to check (default: every array field, :func:`param_fields`).
            Each must be finite.
        positive: fields that must be > 0 (every component).
        nonnegative: fields that must be >= 0.
        within: field -> (lo, hi): the field must lie in the closed interval.
        choices: field -> allowed values (e.g. ``{"use_image": (0, 1)}``).
        shapes: allowed shapes, for every checked field (a sequence of shapes) or per field
            (a mapping; a field not in it has no shape rule). A shape led by ``...``, e.g.
            ``(..., 7)``, allows any leading dimensions. None: no shape rule.

    Raises:
        ValueError: naming the controller, the parameter and the rule it breaks.
    """
    names = param_fields(params) if fields is None else tuple(fields)
    within = within or {}
    choices = choices or {}
    for name in names:
        v = np.asarray(getattr(params, name), dtype=float)
        allowed = shapes.get(name) if isinstance(shapes, Mapping) else shapes
        if allowed is not None and not any(_shape_ok(v.shape, s) for s in allowed):
            raise ValueError(
                f"{controller}: parameter {name} must be {_describe(allowed)}, got shape {v.shape}"
            )
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{controller}: parameter {name} must be finite, got {v}")
        if name in positive and np.any(v <= 0):
            raise ValueError(f"{controller}: parameter {name} must be > 0, got {v}")
        if name in nonnegative and np.any(v < 0):
            raise ValueError(f"{controller}: parameter {name} must be >= 0, got {v}")
        if name in within:
            lo, hi = within[name]
            if np.any(v < lo) or np.any(v > hi):
                raise ValueError(
                    f"{controller}: parameter {name} must lie in [{lo:g}, {hi:g}], got {v}"
                )
        if name in choices and not np.all(np.isin(v, choices[name])):
            allowed_values = " or ".join(f"{c:g}" for c in choices[name])
            raise ValueError(f"{controller}: parameter {name} must be {allowed_values}, got {v}")


def check_preset(
    controller: str,
    preset: str,
    presets: Collection[str],
    overrides: Collection[str],
    fields: Collection[str],
) -> None:
    """Raise ValueError for a preset not in ``presets`` or an override not in ``fields``.

    Args:
        controller: the name the messages start with.
        preset: the requested preset.
        presets: the controller's preset names.
        overrides: the names of the overridden fields.
        fields: the fields an override may name.

    Raises:
        ValueError: listing the choices.
    """
    if preset not in presets:
        raise ValueError(
            f"{controller}: unknown preset {preset!r}; choose from {', '.join(presets)}"
        )
    unknown = set(overrides) - set(fields)
    if unknown:
        raise ValueError(
            f"{controller}: unknown parameters {sorted(unknown)}; fields: {tuple(fields)}"
        )


def from_preset(
    controller: str,
    cls: Callable[..., Any],
    presets: Mapping[str, Mapping[str, Any]],
    preset: str,
    overrides: Mapping[str, Any],
) -> Any:
    """``cls(**{**presets[preset], **overrides})`` with every value as a JAX array (not yet
    validated).

    Args:
        controller: the name the messages start with.
        cls: the Params class (a NamedTuple).
        presets: preset name -> field values.
        preset: the requested preset.
        overrides: field -> value replacing the preset's.

    Returns:
        ``cls`` instance with every field a JAX array.

    Raises:
        ValueError: an unknown preset or field (:func:`check_preset`).
    """
    check_preset(controller, preset, presets, overrides, cls._fields)
    values = {**presets[preset], **overrides}
    return cls(**{k: jnp.asarray(v) for k, v in values.items()})


class PresetFactory:
    """``controller(preset, **overrides) -> Controller`` for one controller module.

    ``template`` is the module's Controller at its default preset; a request replaces its
    ``default_params`` with ``make_params(preset, **overrides)`` (validated when called) and,
    for a preset added by :meth:`add_variant`, its other fields (an ablation's name and
    senses). Without overrides, the default preset and each variant use their module's
    params function itself.

    Equal requests give equal Controllers: runners are cached on the Controller (it is a
    static jit argument and a dict key) and its functions compare by identity, so results
    are memoised on hashable overrides. Overrides that cannot be hashed (arrays, pytrees)
    build a fresh Controller each call. The key holds each value's type, so ``k_a=1`` and
    ``k_a=1.0`` (whose params differ in dtype) are two entries.

    Args:
        template: the Controller of the default preset.
        presets: the preset names.
        fields: the fields an override may name.
        make_params: ``(preset, **overrides) -> params``.
        default_preset: the template's preset.
    """

    def __init__(
        self,
        template: Controller,
        presets: Collection[str],
        fields: Collection[str],
        make_params: Callable[..., Any],
        default_preset: str,
    ) -> None:
        self.template = template
        self.presets = tuple(presets)
        self.fields = tuple(fields)
        self.make_params = make_params
        self.named_params: dict[str, Callable[[], Any]] = {default_preset: template.default_params}
        self.variants: dict[str, dict[str, Any]] = {}
        self._cached = functools.lru_cache(maxsize=256)(self._from_key)

    def add_variant(self, preset: str, params: Callable[[], Any], **fields: Any) -> None:
        """Make ``preset`` a variant: ``params`` without overrides, ``fields`` of the
        Controller replaced (e.g. ``name="maic-gp-ablated"``).

        Args:
            preset: one of the factory's presets.
            params: the zero-argument params function of that preset.
            **fields: Controller fields to replace for it (``name``, ``senses``).

        Raises:
            ValueError: ``preset`` is not one of the factory's presets.
        """
        if preset not in self.presets:
            raise ValueError(f"{self.template.name}: {preset!r} is not a preset")
        self.named_params[preset] = params
        self.variants[preset] = fields
        self._cached.cache_clear()

    def _build(self, preset: str, overrides: dict[str, Any]) -> Controller:
        if not overrides and preset in self.named_params:
            params_fn = self.named_params[preset]
        else:
            params_fn = functools.partial(self.make_params, preset, **overrides)
        return self.template._replace(default_params=params_fn, **self.variants.get(preset, {}))

    def _from_key(self, preset: str, key: tuple) -> Controller:
        return self._build(preset, {k: v for k, _, v in key})

    def __call__(self, preset: str, **overrides: Any) -> Controller:
        """The Controller of ``preset`` with parameter fields overridden.

        Args:
            preset: a preset name.
            **overrides: parameter fields replacing the preset's values.

        Returns:
            The Controller; its ``default_params()`` is ``make_params(preset, **overrides)``
            (validated when called). Equal hashable arguments return the same object.

        Raises:
            ValueError: an unknown preset or parameter name.
        """
        check_preset(self.template.name, preset, self.presets, overrides, self.fields)
        key = tuple(sorted((k, type(v), v) for k, v in overrides.items()))
        try:
            hash(key)
        except TypeError:
            return self._build(preset, dict(overrides))
        return self._cached(preset, key)
