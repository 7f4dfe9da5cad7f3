"""Logging set-up and progress bars (tqdm on stderr; off with ``-q`` or ``enabled=False``)."""

from __future__ import annotations

import logging
import sys
from typing import Iterable, TypeVar

T = TypeVar("T")

_PROGRESS_ENABLED = True


def setup_logging(verbosity: int = 0) -> None:
    """``verbosity``: −1 quiet (warnings only, no progress bars), 0 info, ≥ 1 debug."""
    global _PROGRESS_ENABLED
    level = logging.WARNING if verbosity < 0 else (logging.INFO if verbosity == 0 else logging.DEBUG)
    _PROGRESS_ENABLED = verbosity >= 0
    root = logging.getLogger("blurbench")
    root.setLevel(level)
    if not any(getattr(h, "_blurbench", False) for h in root.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s" if verbosity > 0
                                         else "%(levelname)s: %(message)s"))
        h._blurbench = True  # type: ignore[attr-defined]
        root.addHandler(h)
    for h in root.handlers:
        h.setLevel(level)


def progress_bar(it: Iterable[T], desc: str = "", unit: str = "it", enabled: bool = True, total: int | None = None):
    """Wrap ``it`` in a tqdm bar on stderr unless progress is disabled (``-q``) or ``enabled`` is False."""
    if not (enabled and _PROGRESS_ENABLED):
        return it
    from tqdm import tqdm

    return tqdm(it, desc=desc, unit=unit, total=total, file=sys.stderr, dynamic_ncols=True, leave=False)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        pass

    def __enter__(self) -> "_NoBar":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def close(self) -> None:
        pass


def progress_counter(total: int, desc: str = "", unit: str = "it", enabled: bool = True):
    """A bar advanced by hand (``update(n)``, ``close()``), for work that completes out of order."""
    if not (enabled and _PROGRESS_ENABLED):
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True, leave=False)
