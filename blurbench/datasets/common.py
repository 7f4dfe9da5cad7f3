"""What every dataset family module shares: pose files, numbered file scans, image headers, lazy colour loaders,
synthetic timestamps, camera guesses, and the pieces of a layout check (``verify``).

Conventions of every reader's output (see :mod:`blurbench.datasets.base`):

- ``Frame.T_wc``: ``[4, 4]`` float64 camera-to-world, OpenCV camera frame (x right, y down, z forward), metres;
- ``depth_m()``: ``[H, W]`` float32 metres, 0 = invalid; ``rgb()``: ``[H, W, 3]`` uint8 sRGB;
- ``timestamp_s``: seconds. Datasets without timestamps get synthetic ones (frame number / ``fps``), and
  ``Sequence.meta["timestamps"]`` says so.

A family's ``verify(path, rgb_frames=None) -> list[Check]`` checks a folder's layout the way its reader reads it
(same file-name patterns, same pairing rules) without decoding any image; ``Check`` is ``(name, passed, detail)``.
"""

from __future__ import annotations

import logging
import os
import re
import stat
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from ..errors import ConfigError, DataFormatError, DataMissingError, MissingDependencyError  # noqa: F401 (re-exported)
from ..geometry import RIGID_TOLERANCE, check_rigid, rigid_problem
from ..io import read_rgb
from .base import Intrinsics

log = logging.getLogger(__name__)

# a pose read from a file is validated by geometry.rigid_problem (tolerance geometry.RIGID_TOLERANCE, one for every
# rigid transform in the package) and stored projected onto SO(3) with an exact 0 0 0 1 bottom row
POSE_ORTHONORMAL_TOL = POSE_LAST_ROW_TOL = RIGID_TOLERANCE  # the old names, still importable from datasets.readers
POSE_FORMAT = "a 4x4 camera-to-world matrix: 16 finite numbers, last row 0 0 0 1, orthonormal rotation"

DEFAULT_FPS = 30.0
GUESS_FOCAL_FACTOR = 1.2  # guessed focal length = 1.2 * max(width, height) pixels (about a 45° horizontal FOV)

Check = tuple[str, bool, str]
"""One layout check: ``(name, passed, detail)``."""


def synthetic_timestamp(index: int, fps: float) -> float:
    """``index / fps`` rounded to the microsecond, the resolution of the TUM text files, so that a sequence
    written in the TUM layout and read back has exactly the same timestamps."""
    return round(index / fps, 6)


def check_fps(fps: float) -> float:
    try:
        f = float(fps)
    except (TypeError, ValueError):
        raise ConfigError(f"fps must be a number, got {fps!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise ConfigError(f"fps must be positive, got {fps!r}")
    return f


def as_intrinsics(value: Intrinsics | dict[str, Any] | None) -> Intrinsics | None:
    """An ``intrinsics=`` option: an :class:`Intrinsics`, a dict as written by ``Intrinsics.to_dict``, or None."""
    if value is None or isinstance(value, Intrinsics):
        return value
    if isinstance(value, dict):
        try:
            return Intrinsics.from_dict(value)
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"intrinsics option {value!r} is incomplete or invalid ({e}); expected keys width, "
                              "height, fx, fy, cx, cy") from None
    raise ConfigError(f"intrinsics must be an Intrinsics or a dict, got {type(value).__name__}")


def guess_intrinsics(width: int, height: int) -> Intrinsics:
    """A pinhole guess for an uncalibrated camera: fx = fy = 1.2·max(w, h), principal point at the image centre."""
    f = GUESS_FOCAL_FACTOR * max(width, height)
    return Intrinsics(int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def guess_note(k: Intrinsics) -> str:
    return (f"guessed: fx = fy = {GUESS_FOCAL_FACTOR} * max(width, height) = {k.fx:g} px, principal point at the "
            f"image centre ({k.cx:g}, {k.cy:g}); pass intrinsics= for a calibrated camera")


def read_numbers(path: Path, expected: str) -> np.ndarray:
    """All whitespace/comma separated numbers of a small text file as float64 (``nan``/``inf`` allowed)."""
    if not path.is_file():
        raise DataMissingError(f"file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise DataFormatError(path, f"cannot read file ({e})", expected=expected) from None
    tokens = text.replace(",", " ").split()
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_number(t))
        raise DataFormatError(path, f"non-numeric value {bad!r}", expected=expected) from None


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def pose_problem(T: np.ndarray) -> str | None:
    """Why ``T`` is not a valid rigid camera-to-world transform, or None: :func:`blurbench.geometry.rigid_problem`
    (finite, bottom row ``0 0 0 1``, orthonormal rotation, no reflection; tolerance
    :data:`blurbench.geometry.RIGID_TOLERANCE`), under the name the family modules use."""
    return rigid_problem(T)


def checked_pose(values: np.ndarray, path: Path, line: int | None = None, what: str = "pose") -> np.ndarray:
    """16 numbers read from ``path`` (at ``line``) -> ``[4, 4]`` float64 rigid ``T_wc``: a
    :class:`DataFormatError` naming file and line when they are not a rigid transform within
    :data:`~blurbench.geometry.RIGID_TOLERANCE`; otherwise the rotation projected onto SO(3) and the bottom row
    set to exactly ``0 0 0 1`` (stored rotations are orthonormal only to ~1e-5)."""
    if values.size != 16:
        raise DataFormatError(path, f"{what} has {values.size} numbers", line=line, expected=POSE_FORMAT)
    T = values.reshape(4, 4).astype(np.float64)
    problem = rigid_problem(T)
    if problem:
        raise DataFormatError(path, f"{what}: {problem}", line=line, expected=POSE_FORMAT)
    return check_rigid(T, f"{path}: {what}", project=True)  # passes (checked just above); projects


def read_pose_file(path: str | Path) -> np.ndarray:
    """A 4x4 matrix text file (7-Scenes, ScanNet) -> validated ``[4, 4]`` float64 ``T_wc``."""
    path = Path(path)
    return checked_pose(read_numbers(path, POSE_FORMAT), path)


def read_pose_lines(path: str | Path, per_line: int = 16) -> tuple[np.ndarray, list[int]]:
    """A file with one row-major 4x4 matrix (16 numbers) per non-empty line -> (``[N, 4, 4]``, line numbers)."""
    path = Path(path)
    if not path.is_file():
        raise DataMissingError(f"trajectory file not found: {path}")
    expected = f"one camera-to-world 4x4 matrix per line ({per_line} numbers, row-major)"
    poses: list[np.ndarray] = []
    lines: list[int] = []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for lineno, raw in enumerate(f, start=1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            tok = s.replace(",", " ").split()
            if len(tok) != per_line:
                raise DataFormatError(path, f"{len(tok)} numbers", line=lineno, expected=expected)
            try:
                vals = np.array([float(t) for t in tok])
            except ValueError:
                raise DataFormatError(path, "non-numeric value", line=lineno, expected=expected) from None
            poses.append(checked_pose(vals, path, lineno))
            lines.append(lineno)
    if not poses:
        raise DataFormatError(path, "no poses in file", expected=expected)
    return np.stack(poses), lines


def scan_numbered(folder: Path, pattern: re.Pattern[str]) -> dict[int, str]:
    """File names in ``folder`` matching ``pattern`` (group 1 = an integer) -> {integer: file name}."""
    out: dict[int, str] = {}
    with os.scandir(folder) as it:
        for e in it:
            m = pattern.match(e.name)
            if m and not e.name.startswith("."):
                out.setdefault(int(m.group(1)), e.name)
    return out


def any_entry(folder: Path, pred: Callable[[os.DirEntry], bool]) -> bool:
    """True when some entry of ``folder`` satisfies ``pred`` (stops at the first; names only)."""
    try:
        with os.scandir(folder) as it:
            return any(pred(e) for e in it)
    except (NotADirectoryError, FileNotFoundError, PermissionError):
        return False


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image from its header (Pillow; no pixel decoding), else by decoding it."""
    if not path.is_file():
        raise DataMissingError(f"image not found: {path}")
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with imageio / scikit-image
        img = read_rgb(path)
        return img.shape[1], img.shape[0]
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception as e:  # Pillow raises several types (UnidentifiedImageError, OSError, SyntaxError)
        raise DataFormatError(path, f"cannot read the image header ({e})", expected="a PNG/JPEG/TIFF image") from None


def rgb_loader(path: Path, size_wh: tuple[int, int] | None = None,
                resize_to_wh: tuple[int, int] | None = None) -> Callable[[], np.ndarray]:
    """A loader of ``[H, W, 3] uint8`` that checks the size against the camera (``size_wh``) or resizes the
    image to ``resize_to_wh`` (area interpolation)."""

    def load() -> np.ndarray:
        img = read_rgb(path)
        h, w = img.shape[:2]
        if resize_to_wh is not None:
            if (w, h) != tuple(resize_to_wh):
                img = cv2.resize(img, tuple(resize_to_wh), interpolation=cv2.INTER_AREA)
        elif size_wh is not None and (w, h) != tuple(size_wh):
            raise DataFormatError(path, f"image is {w}x{h} but the sequence's camera is {size_wh[0]}x{size_wh[1]}",
                                  expected="every frame of the camera's size")
        return img

    return load


def camera_for_size(intrinsics: Intrinsics | dict | None, w: int, h: int, where: Path) -> tuple[Intrinsics, str]:
    K = as_intrinsics(intrinsics)
    if K is not None:
        if (K.width, K.height) != (w, h):
            raise ConfigError(f"intrinsics are for {K.width}x{K.height} but {where} is {w}x{h}")
        return K, "given"
    K = guess_intrinsics(w, h)
    note = guess_note(K)
    log.warning("%s: no camera calibration; intrinsics %s", where, note)
    return K, note


# --------------------------------------------------------------------------------------------------------------------
# layout checks (``verify``)


def nonempty_file(path: Path) -> bool:
    """``path`` is a regular file (links followed) with at least one byte."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_size > 0


def missing_or_empty(root: Path, names: list[str]) -> list[str]:
    """The ``names`` (relative to ``root``) that are not non-empty regular files."""
    return [n for n in names if not nonempty_file(root / n)]


def count_entries(folder: Path, pred: Callable[[str], bool]) -> int:
    """Number of entries of ``folder`` whose name satisfies ``pred`` (0 when the folder cannot be listed)."""
    try:
        with os.scandir(folder) as it:
            return sum(1 for e in it if pred(e.name))
    except OSError:
        return 0


def frame_count_check(n: int, expected: int | None) -> list[Check]:
    """The ``rgb frame count`` check when the catalog knows the count, else nothing."""
    if expected is None:
        return []
    return [("rgb frame count", n == expected, f"{n} colour frames, expected {expected}")]


def listed(names: list[str], limit: int = 5) -> str:
    return ", ".join(names[:limit]) + (", ..." if len(names) > limit else "")
