"""Physically based blur synthesis (``blurbench synthesize``): linear-light sub-frame averaging, thin-lens
defocus from depth, Poisson–Gaussian noise. See ``pipeline.py`` for the recipe."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {"SynthConfig": "config", "SynthResult": "pipeline", "synthesize": "pipeline"}
"""Public name -> the submodule defining it, imported on first access (PEP 562): ``SynthConfig`` comes without
torch (the pipeline imports it), so building the command line stays fast."""

__all__ = list(_EXPORTS)

if TYPE_CHECKING:
    from .config import SynthConfig
    from .pipeline import SynthResult, synthesize


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
