"""Lazy attribute export for package roots (keeps ``import pgm`` fast and acyclic)."""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str], submodules: tuple[str, ...] = ()):
    """Return ``(__getattr__, __dir__)`` for the package ``package``.

    ``__getattr__(name)`` resolves ``name`` on first use as the attribute ``name`` of the module
    ``exports[name]`` (a module path, e.g. ``"pgm.models.program"``, or a package with its own
    lazy table, e.g. ``"pgm.models"``), and a name in ``submodules`` as the submodule
    ``package.name`` itself; the value is then cached in the package's namespace."""

    def __getattr__(name: str):
        if name in submodules:
            return importlib.import_module(f"{package}.{name}")
        try:
            module = exports[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(importlib.import_module(module), name)
        globals_ = importlib.import_module(package).__dict__
        globals_[name] = value
        return value

    def __dir__():
        return sorted(set(exports) | set(submodules) | set(importlib.import_module(package).__dict__))

    return __getattr__, __dir__
