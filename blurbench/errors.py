"""Domain exceptions. Every message names the file (and line) and what was expected."""

from __future__ import annotations

from pathlib import Path


class BlurbenchError(Exception):
    """Base class of every error blurbench raises on purpose (the CLI prints these without a traceback)."""


class DataFormatError(BlurbenchError, ValueError):
    """A file exists but its content is not what the format says.

    ``path`` and ``line`` (1-based, optional) locate the problem; ``expected`` says what the format wants.
    """

    def __init__(self, path: str | Path, message: str, line: int | None = None, expected: str | None = None):
        self.path = Path(path)
        self.line = line
        self.expected = expected
        where = f"{self.path}" + (f", line {line}" if line is not None else "")
        text = f"{where}: {message}"
        if expected:
            text += f" (expected: {expected})"
        super().__init__(text)


class DataMissingError(BlurbenchError, FileNotFoundError):
    """A file or sequence that should be there is not. ``hint`` is the command or action that fixes it."""

    def __init__(self, message: str, hint: str | None = None):
        self.hint = hint
        super().__init__(message + (f"\n  fix: {hint}" if hint else ""))


class ConfigError(BlurbenchError, ValueError):
    """An invalid configuration value or option combination."""


class DownloadError(BlurbenchError):
    """A download failed or its checksum did not match."""


class MissingDependencyError(BlurbenchError, ImportError):
    """An optional package that the requested path needs is not installed; the message says what to install."""
