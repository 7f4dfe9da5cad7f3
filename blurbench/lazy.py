"""``lazy_module("scipy.ndimage")``: a module imported on first attribute access, so that modules which only
*register* things (the metric panel, the command line) can be imported without paying for their heavy
dependencies. ``blurbench metrics list`` registers every metric without importing scipy, OpenCV or torch."""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any


class _LazyModule:
    __slots__ = ("_name", "_module")

    def __init__(self, name: str):
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attr: str) -> Any:
        if self._module is None:
            self._module = importlib.import_module(self._name)
        return getattr(self._module, attr)

    def __repr__(self) -> str:
        state = "imported" if self._module is not None else "not imported yet"
        return f"<lazy module {self._name!r} ({state})>"


def lazy_module(name: str) -> Any:
    """A stand-in for ``import name`` that imports ``name`` when one of its attributes is first read."""
    return _LazyModule(name)


def lazy_exports(package: str, exports: dict[str, str], namespace: dict[str, Any]):
    """PEP 562 hooks for a package whose public names live in submodules imported on first access:
    ``__getattr__, __dir__ = lazy_exports(__name__, {"Name": "submodule", ...}, globals())``."""

    def __getattr__(name: str) -> Any:
        if name in exports:
            value = getattr(importlib.import_module(f".{exports[name]}", package), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
