"""The reader registry: format name -> (detector, opener). ``open_sequence`` resolves names and paths."""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..errors import ConfigError, DataMissingError
from .base import Sequence
from .catalog import DEMO_NAME, CATALOG, fetch_command, find_named, sequence_dir


@dataclass(frozen=True)
class ReaderSpec:
    """``detect(path) -> bool`` recognises the layout; ``open(path, **options) -> Sequence`` reads it.
    ``priority``: detectors run from high to low (specific layouts before generic folders). ``verify(path,
    rgb_frames=None) -> [(check, passed, detail), ...]`` checks a folder's layout the way ``open`` reads it, without
    decoding images (``datasets verify`` / ``download.verify_sequence`` call it); ``None`` for layouts without one."""

    name: str
    description: str
    detect: Callable[[Path], bool]
    open: Callable[..., Sequence]
    priority: int = 0
    verify: Callable[..., list[tuple[str, bool, str]]] | None = None


READERS: dict[str, ReaderSpec] = {}


def register_reader(name: str, description: str, detect: Callable[[Path], bool], priority: int = 0,
                    verify: Callable[..., list[tuple[str, bool, str]]] | None = None):
    """Decorator registering ``open`` for format ``name`` (with the family's layout check ``verify``)."""

    def deco(fn: Callable[..., Sequence]) -> Callable[..., Sequence]:
        READERS[name] = ReaderSpec(name, description, detect, fn, priority, verify)
        return fn

    return deco


def load_builtin_readers() -> None:
    """Register the built-in readers: importing their modules does it (``readers`` imports every dataset family,
    ``demo`` is the embedded scene). Called by :func:`detect_format` and :func:`open_sequence` (and on first access to
    ``blurbench.datasets``' reader names) rather than at import, so that what needs only the catalogue (``blurbench
    datasets list``) imports neither OpenCV nor torch."""
    from . import demo, readers  # noqa: F401


def detect_format(path: Path) -> str | None:
    load_builtin_readers()
    for spec in sorted(READERS.values(), key=lambda s: -s.priority):
        try:
            if spec.detect(path):
                return spec.name
        except OSError:
            continue
    return None


def open_sequence(seq: str | Path, /, data_root: str | Path | None = None, fmt: str | None = None,
                  **options: Any) -> Sequence:
    """Open a sequence by name (``demo``, ``fr1_desk``, ...) or by path in any supported layout.

    ``fmt`` forces a reader (see :data:`READERS`); otherwise the layout is detected. ``options`` go to
    the reader (e.g. ``max_diff_s`` for TUM). A named sequence that is not on disk raises
    :class:`DataMissingError` whose message contains the command that fetches it.
    """
    load_builtin_readers()
    if fmt is not None and fmt not in READERS:
        raise ConfigError(f"unknown format {fmt!r}; known: {', '.join(sorted(READERS))}")
    s = str(seq)
    spec = {"seq": s, "data_root": str(data_root) if data_root else None, "fmt": fmt, "options": dict(options)}
    if s == DEMO_NAME or s.startswith(DEMO_NAME + ":"):
        return _remember(READERS["demo"].open(s, **options), spec)
    path = Path(s).expanduser()
    if not path.exists():
        entry = find_named(s)
        if entry is None:
            names = [DEMO_NAME] + [e.name for e in CATALOG]
            close = difflib.get_close_matches(s, names, n=3)
            hint = f"did you mean {', '.join(close)}?" if close else "see `blurbench datasets list` for names"
            raise DataMissingError(f"no sequence named {s!r} and no such path", hint=hint)
        path = sequence_dir(entry, data_root)
        if not path.exists():
            raise DataMissingError(f"sequence {entry.name} ({entry.description}) is not in {path}",
                                   hint=fetch_command(entry, data_root))
        fmt = fmt or entry.fmt
    fmt = fmt or detect_format(path)
    if fmt is None:
        raise DataMissingError(f"cannot recognise the layout of {path}",
                               hint="pass --format with one of: " + ", ".join(sorted(READERS)))
    return _remember(READERS[fmt].open(path, **options), spec)


def _remember(seq: Sequence, spec: dict[str, Any]) -> Sequence:
    """Record how ``seq`` was opened, so that worker processes can open the same sequence themselves."""
    seq.open_spec = spec
    return seq


def reopen_sequence(spec: dict[str, Any]) -> Sequence:
    """Open again a sequence from its ``open_spec`` (including any ``subset`` calls made on it)."""
    seq = open_sequence(spec["seq"], data_root=spec["data_root"], fmt=spec["fmt"], **spec["options"])
    for start, stop, stride in spec.get("subsets", []):
        seq = seq.subset(start, stop, stride)
    return seq
