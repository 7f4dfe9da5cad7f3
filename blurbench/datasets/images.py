"""A plain folder of images (format ``images``, detection priority 10): no depth, no poses, sorted naturally."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import DataMissingError
from ..io import IMAGE_EXTENSIONS, list_images
from .base import Frame, Intrinsics, Sequence
from .common import DEFAULT_FPS, any_entry, camera_for_size, check_fps, image_size, rgb_loader, synthetic_timestamp
from .registry import register_reader

log = logging.getLogger(__name__)


def _has_images(path: Path) -> bool:
    return path.is_dir() and any_entry(
        path, lambda e: Path(e.name).suffix.lower() in IMAGE_EXTENSIONS and not e.name.startswith("."))


def is_image_folder(path: Path) -> bool:
    """Images directly in ``path``, or in its ``rgb/`` sub-folder (a TUM colour folder without ``rgb.txt``)."""
    return _has_images(path) or _has_images(path / "rgb")


def _timestamps_from_names(files: list[Path]) -> np.ndarray | None:
    """Seconds parsed from file stems like TUM's ``1341847980.722988.png``, if every stem is a number and they
    strictly increase; else None."""
    try:
        ts = np.array([float(p.stem) for p in files])
    except ValueError:
        return None
    if not np.all(np.isfinite(ts)) or (len(ts) > 1 and np.any(np.diff(ts) <= 0)):
        return None
    return ts


@register_reader("images", "a plain folder of images (no depth, no poses), natural order", is_image_folder,
                 priority=10)
def read_image_folder(path: str | Path, fps: float = DEFAULT_FPS, intrinsics: Intrinsics | dict | None = None,
                      name: str | None = None) -> Sequence:
    """Open a folder of images as a sequence (sorted naturally: ``img2`` before ``img10``).

    The images may sit in an ``rgb/`` sub-folder (TUM colour images without ``rgb.txt``). Timestamps: parsed
    from the file names when every name is a number (TUM's ``<seconds>.png``), else index / ``fps``. Camera:
    ``intrinsics`` or a guess from the first image's size (a warning is logged and ``meta["camera"]`` states the
    guess). Every image must have the first image's size.
    """
    root = Path(path)
    if not root.is_dir():
        raise DataMissingError(f"image folder not found: {root}")
    fps = check_fps(fps)
    if not _has_images(root) and _has_images(root / "rgb"):
        root = root / "rgb"
    files = list_images(root)
    if not files:
        raise DataMissingError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in {root}")
    w, h = image_size(files[0])
    K, cam = camera_for_size(intrinsics, w, h, root)
    named = _timestamps_from_names(files)
    ts = named if named is not None else [synthetic_timestamp(i, fps) for i in range(len(files))]
    frames = [Frame(index=i, timestamp_s=float(ts[i]), intrinsics=K, name=p.stem, rgb_loader=rgb_loader(p, (w, h)),
                    rgb_path=p) for i, p in enumerate(files)]
    seq_name = name or (root.parent.name if root.name == "rgb" else root.name)
    return Sequence(seq_name, "images", frames, root, meta={
        "camera": cam, "fps": fps,
        "timestamps": "from the file names" if named is not None else f"synthetic: index / {fps:g} Hz"})
