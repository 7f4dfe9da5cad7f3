"""File I/O with clear errors and atomic writes.

Images are returned as numpy arrays: colour ``[H, W, 3] uint8`` (sRGB codes as stored, RGB order),
16-bit depth ``[H, W] uint16``. Every writer writes to a temporary name in the destination folder
and renames it into place, so an interrupted run never leaves a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .errors import DataFormatError, DataMissingError
from .lazy import lazy_module

cv2 = lazy_module("cv2")  # imported when an image is first read or written (trajectory I/O does not need it)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


@functools.cache
def _file_mode() -> int:
    """Permissions of a new file under the process umask (mkstemp's own 0600 would hide outputs from others)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path`` (atomic on POSIX).

    ``suffix`` is the extension of the temporary file (defaults to that of ``path``) so that
    encoders which choose the format by extension (OpenCV) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp.", suffix=suffix if suffix is not None else path.suffix,
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, _file_mode())
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_rgb(path: str | Path) -> np.ndarray:
    """Read a colour image as ``[H, W, 3] uint8`` sRGB in RGB order. 16-bit images are scaled to 8 bit.

    Raises :class:`DataMissingError` if absent and :class:`DataFormatError` if it cannot be decoded
    (corrupt or truncated file).
    """
    path = Path(path)
    if not path.is_file():
        raise DataMissingError(f"image not found: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise DataFormatError(path, "cannot decode image (corrupt, truncated or unsupported file)",
                              expected="a PNG/JPEG/TIFF colour image")
    if img.dtype == np.uint16:
        img = np.round(img.astype(np.float32) / 257.0).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise DataFormatError(path, f"unsupported sample type {img.dtype}", expected="8- or 16-bit image")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise DataFormatError(path, f"unsupported channel count {img.shape[2]}", expected="1, 3 or 4 channels")
    return np.ascontiguousarray(img)


def read_depth_png(path: str | Path, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG as ``[H, W] uint16`` raw units (caller applies the scale)."""
    path = Path(path)
    if not path.is_file():
        raise DataMissingError(f"depth image not found: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise DataFormatError(path, "cannot decode depth image (corrupt, truncated or unsupported file)",
                              expected="a 16-bit single-channel PNG")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DataFormatError(path, f"depth image has dtype {img.dtype} and shape {img.shape}",
                              expected="a 16-bit single-channel PNG")
    if expected_shape is not None and img.shape != tuple(expected_shape):
        raise DataFormatError(path, f"depth image is {img.shape[1]}x{img.shape[0]}",
                              expected=f"{expected_shape[1]}x{expected_shape[0]}, the size of the colour images")
    return img


def write_image(path: str | Path, img: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write ``[H, W, 3] uint8`` RGB, ``[H, W] uint8`` or ``[H, W] uint16`` atomically (format by extension)."""
    path = Path(path)
    if img.ndim == 3:
        if img.dtype != np.uint8:
            raise ValueError(f"colour images must be uint8, got {img.dtype}")
        out = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    else:
        out = img
    params: list[int] = []
    if path.suffix.lower() in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    ok, buf = cv2.imencode(path.suffix, out, params)
    if not ok:
        raise OSError(f"could not encode image for {path}")
    with atomic_path(path) as tmp:
        buf.tofile(str(tmp))


def list_images(folder: str | Path) -> list[Path]:
    """Image files in ``folder`` (not recursive), sorted naturally (``img2`` before ``img10``)."""
    folder = Path(folder)
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")),
                  key=natural_key)


def natural_key(p: str | Path) -> list[Any]:
    import re

    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(p).name)]
