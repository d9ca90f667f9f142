"""Griffe extension for the API reference: the docstrings' reST idioms as Markdown.

- ``:func:`~maic_jax.rollout.run``` and the other Sphinx roles become cross-references
  (``[`run`][maic_jax.rollout.run]``) when the target is rendered on the site, else code;
  names are looked up from the docstring's object outwards, as Sphinx does.
- a paragraph ending in ``::`` before an indented block ends in ``:`` (the block renders
  as code either way).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:func|meth|class|mod|data|attr|obj|exc|const):`(~?)([^`<]+)`")
LITERAL = re.compile(r"(\S)::\n(\s*\n)")

#: modules with a page in docs/api (their public members are rendered): read from the
#: pages' ``::: module`` blocks, so the API pages are the one list
DOCUMENTED = {
    m.group(1)
    for page in (Path(__file__).resolve().parent / "api").rglob("*.md")
    for m in re.finditer(r"^::: ([\w.]+)", page.read_text(), re.M)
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
