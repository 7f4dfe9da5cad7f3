"""ScanNet (Dai et al., CVPR 2017) as exported by its SensReader: detection, reader and layout check (format
``scannet``, detection priority 40): ``color/<i>.jpg``, ``depth/<i>.png`` (millimetres), ``pose/<i>.txt``,
``intrinsic/intrinsic_{color,depth}.txt``.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from ..errors import DataFormatError, DataMissingError
from .base import Frame, Intrinsics, Sequence, depth_png_loader
from .common import (DEFAULT_FPS, POSE_FORMAT, Check, check_fps, checked_pose, frame_count_check, image_size, listed,
                     missing_or_empty, read_numbers, rgb_loader, scan_numbered, synthetic_timestamp)
from .registry import register_reader

log = logging.getLogger(__name__)

SCANNET_DEPTH_SCALE = 1000.0  # millimetres
SCANNET_COLOR_SIZE = (1296, 968)  # (width, height), used only when an image header cannot be read
SCANNET_DEPTH_SIZE = (640, 480)


_NUMBERED = re.compile(r"^(\d+)\.(jpe?g|png)$", re.IGNORECASE)
_DEPTH = re.compile(r"^(\d+)\.png$", re.IGNORECASE)
_POSE = re.compile(r"^(\d+)\.txt$", re.IGNORECASE)
_INTRINSIC_FILES = ("intrinsic_depth.txt", "intrinsic_color.txt")


def is_scannet(path: Path) -> bool:
    return (path / "color").is_dir() and (path / "intrinsic").is_dir()


def _read_scannet_K(path: Path) -> np.ndarray:
    expected = "a 4x4 intrinsic matrix (fx 0 cx 0 / 0 fy cy 0 / 0 0 1 0 / 0 0 0 1)"
    if not path.is_file():
        raise DataMissingError(f"ScanNet intrinsics not found: {path}",
                               hint="export them with SensReader --export_intrinsics")
    v = read_numbers(path, expected)
    if v.size != 16 or not np.all(np.isfinite(v)):
        raise DataFormatError(path, f"{v.size} numbers or a non-finite value", expected=expected)
    K = v.reshape(4, 4)[:3, :3]
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataFormatError(path, "non-positive focal length", expected=expected)
    return K


def verify_scannet(path: Path, rgb_frames: int | None = None) -> list[Check]:
    """Layout check of a SensReader export, as :func:`read_scannet` reads it (no image decoded): ``color/<i>.jpg``
    colour frames, ``depth/<i>.png`` and ``pose/<i>.txt`` for every one of them (by the number ``i``), and
    ``intrinsic/intrinsic_depth.txt`` + ``intrinsic_color.txt``. ``rgb_frames``: the expected number of frames."""
    checks: list[Check] = []
    colour = scan_numbered(path / "color", _NUMBERED) if (path / "color").is_dir() else None
    for sub, pattern in (("color", _NUMBERED), ("depth", _DEPTH), ("pose", _POSE)):
        d = path / sub
        if not d.is_dir():
            checks.append((f"{sub}/", False, f"folder {d} not found"))
            continue
        found = scan_numbered(d, pattern)
        if sub == "color" or colour is None:
            checks.append((f"{sub}/", bool(found), f"{len(found)} files"))
            continue
        missing = [f"{n}.{'png' if sub == 'depth' else 'txt'}" for n in sorted(colour) if n not in found]
        checks.append((f"{sub}/", bool(found) and not missing, f"{len(found)} files for {len(colour)} colour frames"
                       + (f"; missing: {listed(missing)}" if missing else "")))
    idir = path / "intrinsic"
    bad = missing_or_empty(idir, list(_INTRINSIC_FILES))
    checks.append(("intrinsic/", not bad, f"missing or empty: {', '.join(bad)}" if bad else
                   ", ".join(_INTRINSIC_FILES) + " present"))
    if colour is not None:
        checks += frame_count_check(len(colour), rgb_frames)
    return checks


@register_reader("scannet", "ScanNet SensReader export: color/ depth/ (mm) pose/ intrinsic/", is_scannet, priority=40,
                 verify=verify_scannet)
def read_scannet(path: str | Path, resize_color_to_depth: bool = True, fps: float = DEFAULT_FPS,
                 name: str | None = None) -> Sequence:
    """Open a ScanNet scene exported by SensReader.

    Frames: ``color/<i>.jpg`` sorted by the integer i, with ``depth/<i>.png`` (16-bit mm) and ``pose/<i>.txt``
    (4x4 camera-to-world). ScanNet marks frames where tracking failed with ``-inf``/``nan`` poses: these get
    ``T_wc = None`` and are counted in ``meta["invalid_poses"]`` (with a warning); other malformed pose files
    raise :class:`DataFormatError`. With ``resize_color_to_depth`` (default) colour is resized (area
    interpolation) to the depth resolution and the camera is ``intrinsic_depth.txt``; otherwise colour keeps
    its native resolution with ``intrinsic_color.txt`` and depth stays at its own resolution. Image sizes come
    from the first colour / depth image headers. Timestamps: synthetic, i / ``fps``.
    """
    root = Path(path)
    cdir, ddir, pdir, idir = root / "color", root / "depth", root / "pose", root / "intrinsic"
    if not cdir.is_dir():
        raise DataMissingError(f"{root} is not a ScanNet export: color/ not found",
                               hint="export the .sens file with SensReader (--export_color_images ...)")
    fps = check_fps(fps)
    colour = scan_numbered(cdir, _NUMBERED)
    if not colour:
        raise DataMissingError(f"no <i>.jpg colour images in {cdir}")
    numbers = sorted(colour)
    depth = scan_numbered(ddir, _DEPTH) if ddir.is_dir() else {}
    color_wh = image_size(cdir / colour[numbers[0]])
    depth_wh = image_size(ddir / depth[min(depth)]) if depth else SCANNET_DEPTH_SIZE
    if resize_color_to_depth:
        Km = _read_scannet_K(idir / "intrinsic_depth.txt")
        cam_wh, cam_source = depth_wh, "intrinsic/intrinsic_depth.txt (colour resized to the depth resolution)"
    else:
        Km = _read_scannet_K(idir / "intrinsic_color.txt")
        cam_wh, cam_source = color_wh, "intrinsic/intrinsic_color.txt (native colour resolution)"
    K = Intrinsics(int(cam_wh[0]), int(cam_wh[1]), float(Km[0, 0]), float(Km[1, 1]), float(Km[0, 2]),
                   float(Km[1, 2]))
    have_poses = pdir.is_dir()
    pose_names = set(os.listdir(pdir)) if have_poses else set()
    frames = []
    invalid: list[int] = []
    missing_pose = 0
    for k, num in enumerate(numbers):
        cp = cdir / colour[num]
        dp = ddir / depth.get(num, f"{num}.png")
        T = None
        if have_poses:
            pp = pdir / f"{num}.txt"
            if pp.name in pose_names:
                v = read_numbers(pp, POSE_FORMAT)
                if v.size == 16 and not np.all(np.isfinite(v)):
                    invalid.append(num)
                else:
                    T = checked_pose(v, pp)
            else:
                missing_pose += 1
        frames.append(Frame(
            index=k, timestamp_s=synthetic_timestamp(num, fps), intrinsics=K, name=f"{num:06d}",
            rgb_loader=(rgb_loader(cp, resize_to_wh=depth_wh) if resize_color_to_depth else
                        rgb_loader(cp, color_wh)), rgb_path=cp,
            depth_loader=(depth_png_loader(dp, SCANNET_DEPTH_SCALE, (depth_wh[1], depth_wh[0])) if depth else None),
            depth_path=dp if depth else None, T_wc=T, extra={"frame_number": num},
        ))
    if invalid:
        log.warning("%s: %d of %d ScanNet poses are invalid (-inf/nan, tracking lost), e.g. pose/%d.txt; their "
                    "T_wc is None", root, len(invalid), len(frames), invalid[0])
    if missing_pose:
        log.warning("%s: %d frames have no pose/<i>.txt; their T_wc is None", root, missing_pose)
    return Sequence(name or root.name, "scannet", frames, root, meta={
        "camera": cam_source, "color_size": list(color_wh), "depth_size": list(depth_wh),
        "resize_color_to_depth": bool(resize_color_to_depth), "depth_scale": SCANNET_DEPTH_SCALE,
        "invalid_poses": len(invalid), "invalid_pose_frames": invalid, "frames_without_pose": missing_pose,
        "timestamps": f"synthetic: frame number / {fps:g} Hz",
    })
