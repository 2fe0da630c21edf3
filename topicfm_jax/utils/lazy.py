"""Lazy exports of a package (PEP 562): its public names are imported from their modules on first use, so that
importing the package stays light. `topicfm_jax` and `topicfm_jax.sfm` export this way."""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str], namespace: dict):
    """(__getattr__, __dir__) for the package `package` whose public names are `exports` ({name: module});
    `namespace` is the package's globals(), where a name is kept once loaded (later look-ups skip
    `__getattr__`). Each name is the object of its module."""

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__


__all__ = ["lazy_exports"]
