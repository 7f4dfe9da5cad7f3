"""Camera RAW files (format ``raw``, detection priority 20): a folder of them (or one file), developed to linear
RGB with rawpy / LibRaw."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import ConfigError, DataFormatError, DataMissingError
from ..io import natural_key
from .base import Frame, Intrinsics, Sequence
from .common import (DEFAULT_FPS, MissingDependencyError, any_entry, camera_for_size, check_fps,
                     synthetic_timestamp)
from .registry import register_reader

log = logging.getLogger(__name__)

RAW_EXTENSIONS = (".dng", ".cr2", ".nef", ".arw", ".raf", ".orf", ".rw2")


def _import_rawpy():
    try:
        import rawpy  # noqa: F401
    except ImportError:
        raise MissingDependencyError("reading camera RAW files needs the rawpy package (LibRaw): pip install rawpy (or blurbench[raw])") \
            from None
    return rawpy


def _is_raw_name(name: str) -> bool:
    return Path(name).suffix.lower() in RAW_EXTENSIONS and not name.startswith(".")


def is_raw(path: Path) -> bool:
    if path.is_file():
        return _is_raw_name(path.name)
    return path.is_dir() and any_entry(path, lambda e: _is_raw_name(e.name))


RAW_COLOR_SPACES = ("srgb", "raw")


def _raw_linear_loader(path: Path, color_space: str, half_size: bool) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        rawpy = _import_rawpy()
        if not path.is_file():
            raise DataMissingError(f"RAW file not found: {path}")
        space = rawpy.ColorSpace.sRGB if color_space == "srgb" else rawpy.ColorSpace.raw
        try:
            with rawpy.imread(str(path)) as r:
                out = r.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                    output_color=space, half_size=half_size)
        except (rawpy.LibRawError, rawpy.NotSupportedError) as e:
            raise DataFormatError(path, f"LibRaw cannot decode the file ({e})", expected="a camera RAW file") from None
        return (out.astype(np.float32) / np.float32(65535.0))

    return load


def _raw_size(path: Path, half_size: bool) -> tuple[int, int]:
    """Output ``(width, height)`` of LibRaw's development, from the file's metadata (no raw data unpacked)."""
    rawpy = _import_rawpy()
    r = rawpy.RawPy()
    try:
        r.open_file(str(path))
        s = r.sizes
        w, h = int(s.width), int(s.height)
        flip = int(s.flip)
    except (rawpy.LibRawError, rawpy.NotSupportedError) as e:
        raise DataFormatError(path, f"LibRaw cannot read the file ({e})", expected="a camera RAW file") from None
    finally:
        r.close()
    if half_size:
        w, h = (w + 1) // 2, (h + 1) // 2
    if flip in (5, 6):  # 90° orientations: LibRaw rotates the developed image
        w, h = h, w
    return w, h


@register_reader("raw", "camera RAW files (.dng .cr2 .nef .arw .raf .orf .rw2), linear RGB via rawpy", is_raw,
                 priority=20)
def read_raw(path: str | Path, color_space: str = "srgb", half_size: bool = False, fps: float = DEFAULT_FPS,
             intrinsics: Intrinsics | dict | None = None, name: str | None = None) -> Sequence:
    """Open a folder of camera RAW files (or one file), sorted naturally.

    ``Frame.linear_loader`` develops a file with LibRaw and returns linear RGB ``[H, W, 3] float32`` in [0, 1]
    with NO tone curve: ``postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True)``
    divided by 65535 (demosaiced, black level subtracted, camera white balance, scaled so the white level is 1).
    ``color_space="srgb"`` (default) applies the camera's colour matrix to linear sRGB / Rec. 709 primaries —
    what ``Frame.rgb()`` encodes with the sRGB curve, so colours are right; ``"raw"`` keeps the camera's native
    primaries (then ``rgb()`` is for viewing only). ``half_size`` develops at half resolution (fast). Camera:
    ``intrinsics`` or a guess from the first file's size. Timestamps: index / ``fps``. Requires rawpy.
    """
    _import_rawpy()  # fail early with the install hint
    p = Path(path)
    if not p.exists():
        raise DataMissingError(f"RAW file or folder not found: {p}")
    if color_space not in RAW_COLOR_SPACES:
        raise ConfigError(f"color_space must be one of {RAW_COLOR_SPACES}, got {color_space!r}")
    fps = check_fps(fps)
    if p.is_file():
        files, root = [p], p.parent
    else:
        root = p
        files = sorted((q for q in p.iterdir() if _is_raw_name(q.name) and q.is_file()), key=natural_key)
    if not files:
        raise DataMissingError(f"no RAW files ({', '.join(RAW_EXTENSIONS)}) in {p}")
    w, h = _raw_size(files[0], half_size)
    K, cam = camera_for_size(intrinsics, w, h, p)
    frames = [Frame(index=i, timestamp_s=synthetic_timestamp(i, fps), intrinsics=K, name=f.stem,
                    linear_loader=_raw_linear_loader(f, color_space, half_size), rgb_path=f)
              for i, f in enumerate(files)]
    return Sequence(name or (p.stem if p.is_file() else p.name), "raw", frames, root, meta={
        "camera": cam, "color_space": "linear sRGB (Rec. 709 primaries)" if color_space == "srgb" else
        "camera raw primaries", "development": "rawpy postprocess(gamma=(1,1), no_auto_bright=True, output_bps=16, "
        "use_camera_wb=True) / 65535, no tone curve", "half_size": bool(half_size),
        "timestamps": f"synthetic: index / {fps:g} Hz"})
