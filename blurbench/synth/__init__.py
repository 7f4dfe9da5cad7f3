"""Physically based blur synthesis (``blurbench synthesize``): linear-light sub-frame averaging, thin-lens
defocus from depth, Poisson–Gaussian noise. See ``pipeline.py`` for the recipe."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_exports

_EXPORTS = {"SynthConfig": "config", "SynthResult": "pipeline", "synthesize": "pipeline"}
"""Public name -> the submodule defining it, imported on first access (PEP 562): ``SynthConfig`` comes without
torch (the pipeline imports it), so building the command line stays fast."""

__all__ = list(_EXPORTS)

if TYPE_CHECKING:
    from .config import SynthConfig
    from .pipeline import SynthResult, synthesize


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
