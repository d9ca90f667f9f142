"""Griffe extension for the API reference: the docstrings' reST idioms as Markdown.

- ``:func:`~maic_jax.rollout.run``` and the other Sphinx roles become cross-references
  (``[`run`][maic_jax.rollout.run]``) when the target is rendered on the site, else code;
  names are looked up from the docstring's object outwards, as Sphinx does.
- a paragraph ending in ``::`` before an indented block ends in ``:`` (the block renders
  as code either way).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:func|meth|class|mod|data|attr|obj|exc|const):`(~?)([^`<]+)`")
LITERAL = re.compile(r"(\S)::\n(\s*\n)")

#: modules with a page in docs/api (their public members are rendered)
DOCUMENTED = {
    "maic_jax.free_energy",
    "maic_jax.types",
    "maic_jax.controllers",
    "maic_jax.controllers.aic",
    "maic_jax.controllers.uaic",
    "maic_jax.controllers.impedance",
    "maic_jax.controllers.maic_gp",
    "maic_jax.controllers.maic_vae",
    "maic_jax.controllers.mpc",
    "maic_jax.controllers.validation",
    "maic_jax.controllers.online_precision",
    "maic_jax.plant",
    "maic_jax.scenarios",
    "maic_jax.rollout",
    "maic_jax.metrics",
    "maic_jax.sweep",
    "maic_jax.sweep.problem",
    "maic_jax.sweep.batch",
    "maic_jax.sweep.sharding",
    "maic_jax.sweep.tables",
    "maic_jax.sweep.monte_carlo",
    "maic_jax.sweep.chunked_csv",
    "maic_jax.sweep.params_files",
    "maic_jax.sweep.gradients",
    "maic_jax.export",
    "maic_jax.export_loader",
    "maic_jax.senses.gp",
    "maic_jax.senses.mvae",
    "maic_jax.senses.camera",
    "maic_jax.reproduce",
    "maic_jax.reproduce.run",
    "maic_jax.reproduce.draws",
    "maic_jax.reproduce.report",
    "maic_jax.reproduce.paper",
    "maic_jax.reproduce.statistics",
    "maic_jax.reproduce.verdicts",
}
#: packages whose pages list no members (their names are re-exports)
NO_MEMBERS = {"maic_jax.sweep", "maic_jax.reproduce"}


class RstRoles(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        self.pkg = pkg
        for obj in self._walk(pkg):
            if obj.docstring is not None:
                text = ROLE.sub(lambda m, o=obj: self._role(o, m), obj.docstring.value)
                obj.docstring.value = LITERAL.sub(r"\1:\n\2", text)

    def _walk(self, obj: Any):
        yield obj
        for member in obj.members.values():
            if not member.is_alias:
                yield from self._walk(member)

    def _lookup(self, path: str, depth: int = 0) -> Any:
        parts = path.split(".")
        if parts[0] != self.pkg.name or depth > 10:
            return None
        obj = self.pkg
        for part in parts[1:]:
            if obj.is_alias:
                obj = self._lookup(obj.target_path, depth + 1)
                if obj is None:
                    return None
            obj = obj.members.get(part)
            if obj is None:
                return None
        return self._lookup(obj.target_path, depth + 1) if obj.is_alias else obj

    def _rendered(self, obj: Any) -> bool:
        mod = obj.module.path
        inside = obj.path[len(mod) + 1 :].split(".") if obj.path != mod else []
        if mod not in DOCUMENTED or any(p.startswith("_") for p in inside):
            return False
        return not (mod in NO_MEMBERS and inside)

    def _role(self, obj: Any, m: re.Match) -> str:
        tilde, name = m.group(1), m.group(2).strip()
        shown = f"`{name.rsplit('.', 1)[-1] if tilde else name}`"
        scopes = [obj] + list(_parents(obj))
        for scope in scopes:
            if not (scope.is_module or scope.is_class):
                continue
            target = self._lookup(f"{scope.path}.{name}")
            if target is not None:
                break
        else:
            target = self._lookup(name)
        if target is None or not self._rendered(target):
            return shown
        return f"[{shown}][{target.path}]"


def _parents(obj: Any):
    while obj.parent is not None:
        obj = obj.parent
        yield obj
