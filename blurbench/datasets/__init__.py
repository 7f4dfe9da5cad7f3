"""``blurbench.datasets``: one lazy :class:`Sequence` interface over many dataset layouts.

``open_sequence(name_or_path)`` returns a :class:`Sequence` of :class:`Frame` records. Readers register
themselves in :data:`READERS` (see ``registry.py``); named sequences and download locations are in
``catalog.py``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# The catalogue is plain Python (what `blurbench datasets list` needs); everything else is imported on first access
# (PEP 562 __getattr__ below): the readers pull in OpenCV and the demo scene torch.
from .catalog import CATALOG, NamedSequence, find_named, resolve_data_root, sequence_dir

_EXPORTS = {"Frame": "base", "Intrinsics": "base", "Sequence": "base", "READERS": "registry",
            "ReaderSpec": "registry", "detect_format": "registry", "open_sequence": "registry",
            "register_reader": "registry"}

if TYPE_CHECKING:
    from .base import Frame, Intrinsics, Sequence
    from .registry import READERS, ReaderSpec, detect_format, open_sequence, register_reader


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
        if module.__name__.endswith(".registry"):
            # every dataset family's module registers its reader (and layout check) on import; readers imports
            # them all, demo adds the embedded scene
            module.load_builtin_readers()
        value = getattr(module, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

__all__ = ["Frame", "Intrinsics", "Sequence", "CATALOG", "NamedSequence", "find_named", "resolve_data_root",
           "sequence_dir", "READERS", "ReaderSpec", "detect_format", "open_sequence", "register_reader"]
