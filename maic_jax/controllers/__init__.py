"""Controller registry: name -> :class:`~maic_jax.types.Controller`.

Every controller module exposes ``default_params()``, ``init``, ``step`` and optionally
``readout``, ``validate_params`` and ``SENSES``. A registry entry names the module and the
params factory, so a variant (e.g. an ablation) is a preset, not a copy.
"""

from __future__ import annotations

import importlib

from maic_jax.types import Controller, no_readout

#: name -> (module, params factory)
REGISTRY: dict[str, tuple[str, str]] = {
    "ic": ("maic_jax.controllers.impedance", "default_params"),
    "aic": ("maic_jax.controllers.aic", "default_params"),
    "uaic": ("maic_jax.controllers.uaic", "default_params"),
    "maic-gp": ("maic_jax.controllers.maic_gp", "default_params"),
    "maic-gp-ablated": ("maic_jax.controllers.maic_gp", "ablated_params"),
    "maic-vae": ("maic_jax.controllers.maic_vae", "default_params"),
    "maic-vae-ablated": ("maic_jax.controllers.maic_vae", "ablated_params"),
    "mpc": ("maic_jax.controllers.mpc", "default_params"),
}


def register(name: str, module: str, params_factory: str = "default_params") -> None:
    """Add a controller to the registry (used by later modules and by users)."""
    REGISTRY[name] = (module, params_factory)


def names(available_only: bool = True) -> list[str]:
    """Registered names (by default only those whose module is present)."""
    import importlib.util

    if not available_only:
        return list(REGISTRY)
    return [n for n, (mod, _) in REGISTRY.items() if importlib.util.find_spec(mod) is not None]


def get(name: str) -> Controller:
    """The controller registered under ``name``."""
    if name not in REGISTRY:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(REGISTRY)}")
    module_name, factory = REGISTRY[name]
    mod = importlib.import_module(module_name)
    return Controller(
        name=name,
        default_params=getattr(mod, factory),
        init=mod.init,
        step=mod.step,
        readout=getattr(mod, "readout", no_readout),
        # a preset may drop a sense (an ablation needs no camera): SENSES_BY_FACTORY
        senses=tuple(
            getattr(mod, "SENSES_BY_FACTORY", {}).get(factory, getattr(mod, "SENSES", ()))
        ),
        validate=getattr(mod, "validate_params", None),
        slow_every=int(getattr(mod, "SLOW_EVERY", 0)),
        slow_step=getattr(mod, "slow_step", None),
    )
