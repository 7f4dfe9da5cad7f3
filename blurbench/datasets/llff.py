"""LLFF scenes and the Deblur-NeRF data sets in that layout (Ma et al., CVPR 2022): detection, reader and layout
check (format ``llff``, detection priority 40): ``poses_bounds.npy`` and ``images/`` or ``images_<factor>/``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataFormatError, DataMissingError
from ..io import IMAGE_EXTENSIONS
from .base import Frame, Intrinsics, Sequence
from .common import (DEFAULT_FPS, Check, check_fps, frame_count_check, image_size, pose_problem, rgb_loader,
                     synthetic_timestamp)
from .registry import register_reader

log = logging.getLogger(__name__)


def llff_to_opencv_c2w(m3x5: np.ndarray) -> np.ndarray:
    """One LLFF pose ``[3, 5]`` (``[R | t | hwf]``, rotation columns = the camera's down, right, backwards axes in
    world coordinates) -> ``[4, 4]`` OpenCV camera-to-world (columns right, down, forward)."""
    m = np.asarray(m3x5, dtype=np.float64).reshape(3, 5)
    R = np.stack([m[:, 1], m[:, 0], -m[:, 2]], axis=1)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = m[:, 3]
    return T


def is_llff(path: Path) -> bool:
    return (path / "poses_bounds.npy").is_file()


def _llff_image_dir(root: Path, factor: int | None) -> tuple[Path, str]:
    if factor is not None:
        f = int(factor)
        cands = [root / f"images_{f}"] + ([root / "images"] if f == 1 else [])
        for c in cands:
            if c.is_dir():
                return c, f"factor={f}"
        raise DataMissingError(f"{root} has no images_{f}/ folder",
                               hint="available: " + ", ".join(sorted(p.name for p in root.glob("images*") if p.is_dir())))
    if (root / "images").is_dir():
        return root / "images", "default: images/"
    dirs = []
    for p in root.glob("images_*"):
        m = re.match(r"^images_(\d+)$", p.name)
        if m and p.is_dir():
            dirs.append((int(m.group(1)), p))
    if not dirs:
        raise DataMissingError(f"{root} has poses_bounds.npy but no images/ or images_<factor>/ folder")
    f, p = min(dirs)
    return p, f"default: images/ absent, the smallest factor {p.name}/"


def _llff_images(img_dir: Path) -> list[Path]:
    """The images of an LLFF image folder, in LLFF's order (file name, lexicographic)."""
    return sorted((p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS
                   and not p.name.startswith(".")), key=lambda p: p.name)


def verify_llff(path: Path, rgb_frames: int | None = None) -> list[Check]:
    """Layout check of an LLFF / Deblur-NeRF scene, as :func:`read_llff` reads it with its defaults (no image
    decoded): ``poses_bounds.npy`` an ``[N, 17]`` array (only its header is read) and the image folder the reader
    picks (``images/``, else the smallest ``images_<factor>/``) holding N images; every ``images*/`` folder is
    listed. ``rgb_frames``: the expected number of views."""
    pb = path / "poses_bounds.npy"
    n_poses = None
    try:
        arr = np.load(pb, mmap_mode="r", allow_pickle=False)
        ok = arr.ndim == 2 and arr.shape[1] == 17
        n_poses = int(arr.shape[0]) if ok else None
        checks: list[Check] = [("poses_bounds.npy", ok, f"{arr.shape[0]} poses" if ok else f"shape {arr.shape}, "
                                "expected [N, 17]")]
        del arr
    except FileNotFoundError:
        checks = [("poses_bounds.npy", False, f"file {pb} not found")]
    except Exception as e:  # numpy raises ValueError / OSError / EOFError for bad files
        checks = [("poses_bounds.npy", False, f"cannot read the .npy array ({e})")]
    dirs = sorted(p for p in path.glob("images*") if p.is_dir())
    if not dirs:
        return checks + [("images*/", False, f"no images*/ folder in {path}")]
    counts = {d.name: len(_llff_images(d)) for d in dirs}
    detail = ", ".join(f"{k}/: {v} images" for k, v in counts.items())
    try:
        chosen, _ = _llff_image_dir(path, None)
    except DataMissingError as e:
        return checks + [("images*/", False, f"{detail}; {e}")]
    n = counts[chosen.name]
    ok = n > 0 and (n_poses is None or n == n_poses)
    checks.append(("images*/", ok, detail + (f"; {chosen.name}/ (read by default) has {n} images for {n_poses} "
                                             "poses" if n_poses is not None and n != n_poses else "")))
    return checks + frame_count_check(n, rgb_frames)


@register_reader("llff", "LLFF / Deblur-NeRF: poses_bounds.npy + images[_<factor>]/ (every hold-th view sharp)",
                 is_llff, priority=40, verify=verify_llff)
def read_llff(path: str | Path, factor: int | None = None, hold: int = 8, fps: float = DEFAULT_FPS,
              name: str | None = None) -> Sequence:
    """Open an LLFF scene (also the Deblur-NeRF datasets).

    ``poses_bounds.npy`` is ``[N, 17]``: per image a 3x5 matrix flattened row-major, ``[R | t | hwf]`` with R's
    columns the camera's (down, right, backwards) axes (camera-to-world), and ``hwf`` = (height, width, focal)
    of the full-resolution image; then the near and far depth bounds. Poses are converted to OpenCV
    camera-to-world (x = right = column 1, y = down = column 0, z = forward = −column 2). Images: ``images/`` or
    ``images_<factor>/`` (``factor``), sorted by file name as LLFF does (lexicographically); their count must
    equal N. Camera: fx = fy = focal rescaled to the folder's image size (from the first image header),
    cx = w/2, cy = h/2 (the LLFF/NeRF convention). ``hold`` (LLFF's ``llffhold``, default 8): frames with
    ``index % hold == 0`` are the held-out test views (sharp in Deblur-NeRF: ``blur_label="sharp"``,
    ``extra["role"]="test"``), the others ``"blurry"`` / ``"train"``; ``hold=0`` makes every frame a training
    frame with no blur label. ``extra["bounds"] = (near, far)``. Timestamps: synthetic, index / ``fps``.
    """
    root = Path(path)
    pb = root / "poses_bounds.npy"
    if not pb.is_file():
        raise DataMissingError(f"{root} is not an LLFF scene: poses_bounds.npy not found")
    fps = check_fps(fps)
    hold = int(hold)
    if hold < 0:
        raise ConfigError(f"hold must be >= 0 (0 disables the test split), got {hold}")
    expected = "an [N, 17] float array: 3x5 [R|t|hwf] row-major + near, far per image"
    try:
        arr = np.load(pb, allow_pickle=False)
    except Exception as e:  # numpy raises ValueError / OSError / EOFError / UnpicklingError for bad files
        raise DataFormatError(pb, f"cannot read the .npy array ({e})", expected=expected) from None
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise DataFormatError(pb, f"array of shape {arr.shape}", expected=expected)
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        bad = int(np.nonzero(~np.all(np.isfinite(arr), axis=1))[0][0])
        raise DataFormatError(pb, f"row {bad} has a NaN or infinite value", expected=expected)
    img_dir, dir_choice = _llff_image_dir(root, factor)
    files = _llff_images(img_dir)
    if len(files) != len(arr):
        raise DataFormatError(pb, f"{len(arr)} poses but {len(files)} images in {img_dir}",
                              expected="one poses_bounds.npy row per image")
    if not files:
        raise DataMissingError(f"no images in {img_dir}")
    w_img, h_img = image_size(files[0])
    frames = []
    for i, (row, fp) in enumerate(zip(arr, files)):
        m = row[:15].reshape(3, 5)
        h0, w0, focal = m[:, 4]
        if h0 <= 0 or w0 <= 0 or focal <= 0:
            raise DataFormatError(pb, f"row {i}: hwf = ({h0:g}, {w0:g}, {focal:g}) is not positive", expected=expected)
        T = llff_to_opencv_c2w(m)
        problem = pose_problem(T)
        if problem:
            raise DataFormatError(pb, f"row {i}: {problem}", expected=expected)
        K = Intrinsics(w_img, h_img, focal * w_img / w0, focal * h_img / h0, w_img / 2.0, h_img / 2.0)
        test = hold > 0 and i % hold == 0
        label = None if hold == 0 else ("sharp" if test else "blurry")
        near, far = float(row[15]), float(row[16])
        frames.append(Frame(
            index=i, timestamp_s=synthetic_timestamp(i, fps), intrinsics=K, name=fp.stem,
            rgb_loader=rgb_loader(fp, (w_img, h_img)), rgb_path=fp, T_wc=T, blur_label=label,
            extra={"role": "test" if test else "train", "bounds": (near, far), "hwf": (float(h0), float(w0),
                                                                                       float(focal))},
        ))
    return Sequence(name or root.name, "llff", frames, root, meta={
        "image_dir": img_dir.name, "image_dir_choice": dir_choice, "hold": hold,
        "hold_note": ("disabled: every frame is a training frame" if hold == 0 else
                      f"index % {hold} == 0: held-out test views (sharp in Deblur-NeRF), the others blurry training "
                      "views"),
        "test_frames": sum(1 for f in frames if f.extra["role"] == "test"),
        "poses": "LLFF (down, right, backwards) converted to OpenCV camera-to-world",
        "camera": "hwf from poses_bounds.npy, rescaled to the image size; cx = w/2, cy = h/2",
        "timestamps": f"synthetic: index / {fps:g} Hz (LLFF views have no timestamps)",
    })
