"""Replica renders: NICE-SLAM's Replica and ReplicaBlurry (detection, readers and layout checks).

``replica`` [priority 40]
    Replica as rendered for NICE-SLAM: ``results/frameXXXXXX.jpg``, ``results/depthXXXXXX.png`` (16-bit,
    6553.5 units per metre), ``traj.txt`` (one 4x4 row-major camera-to-world pose per line, OpenCV camera axes).
``replica_blurry`` [priority 40]
    ReplicaBlurry: ``<scene>/blur_<N>/rgb_<k>.png`` blurry frames (each the average of N sharp renders),
    ``<scene>/blur_<N>/traj.txt`` with two 4x4 row-major camera-to-world poses per blurry frame (exposure start,
    exposure end), sharp renders ``<scene>/results/rgb/rgb_<j>.png`` and optional ``results/depth/depth_<j>.png``.
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path
from typing import Any, Iterable

from ..errors import ConfigError, DataFormatError, DataMissingError
from ..geometry import interpolate_pose
from .base import Frame, Intrinsics, Sequence, depth_png_loader
from .common import (DEFAULT_FPS, Check, any_entry, as_intrinsics, check_fps, frame_count_check, listed,
                     nonempty_file, read_pose_lines, rgb_loader, scan_numbered, synthetic_timestamp)
from .registry import register_reader

log = logging.getLogger(__name__)

REPLICA_CAMERA = Intrinsics(1200, 680, 600.0, 600.0, 599.5, 339.5)
REPLICA_DEPTH_SCALE = 6553.5  # raw units per metre


def _replica_camera(roots: Iterable[Path], intrinsics: Intrinsics | dict | None = None,
                    depth_scale: float | None = None) -> tuple[Intrinsics, float, str]:
    """Camera and depth scale: the given overrides, else the first ``cam_params.json`` among ``roots``
    (NICE-SLAM writes ``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``), else the Replica defaults."""
    K, scale, source = _replica_camera_file(roots)
    if intrinsics is not None:
        K, source = as_intrinsics(intrinsics), "given"
    return K, (float(depth_scale) if depth_scale is not None else scale), source


def _replica_camera_file(roots: Iterable[Path]) -> tuple[Intrinsics, float, str]:
    for r in roots:
        p = r / "cam_params.json"
        if not p.is_file():
            continue
        expected = '{"camera": {"w": ..., "h": ..., "fx": ..., "fy": ..., "cx": ..., "cy": ..., "scale": ...}}'
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise DataFormatError(p, f"not valid JSON ({e})", expected=expected) from None
        cam = d.get("camera", d) if isinstance(d, dict) else None
        try:
            k = Intrinsics(int(cam.get("w", cam.get("width"))), int(cam.get("h", cam.get("height"))),
                           float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]))
            scale = float(cam.get("scale", REPLICA_DEPTH_SCALE))
        except (AttributeError, KeyError, TypeError, ValueError):
            raise DataFormatError(p, "missing or invalid camera fields", expected=expected) from None
        return k, scale, str(p)
    return REPLICA_CAMERA, REPLICA_DEPTH_SCALE, "Replica default (1200x680, fx=fy=600, cx=599.5, cy=339.5)"


_REPLICA_FRAME = re.compile(r"^frame(\d+)\.(jpe?g|png)$", re.IGNORECASE)
_REPLICA_DEPTH = re.compile(r"^depth(\d+)\.png$", re.IGNORECASE)


def is_replica(path: Path) -> bool:
    return ((path / "traj.txt").is_file() and
            any_entry(path / "results", lambda e: bool(_REPLICA_FRAME.match(e.name))))


def _replica_depth_path(res: Path, cname: str, num: int, depth: dict[int, str]) -> Path:
    """The depth map paired with colour file ``cname`` (number ``num``): the ``depth*`` file of the same number,
    else ``depth<the colour file's digits>.png``."""
    return res / depth[num] if num in depth else res / f"depth{_REPLICA_FRAME.match(cname).group(1)}.png"


def verify_replica(path: Path, rgb_frames: int | None = None) -> list[Check]:
    """Layout check of a NICE-SLAM Replica scene, as :func:`read_replica` reads it (no image decoded):
    ``results/frameXXXXXX.{jpg,png}`` colour frames, each with its non-empty ``results/depthXXXXXX.png``, and
    ``traj.txt`` parsing to one valid pose per colour frame. ``rgb_frames``: the expected number of frames."""
    checks: list[Check] = []
    res = path / "results"
    nf = None
    if res.is_dir():
        colour = scan_numbered(res, _REPLICA_FRAME)
        depth = scan_numbered(res, _REPLICA_DEPTH)
        nf = len(colour)
        bad = [p.name for p in (_replica_depth_path(res, c, n, depth) for n, c in sorted(colour.items()))
               if not nonempty_file(p)]
        detail = f"{nf} colour frames (frame*.jpg/png), {nf - len(bad)} with depth (depth*.png)"
        checks.append(("results/", nf > 0 and not bad, detail + (f"; missing or empty: {listed(bad)}" if bad else "")))
    else:
        checks.append(("results/", False, f"folder {res} not found"))
    traj = path / "traj.txt"
    try:
        n = len(read_pose_lines(traj)[0])
        ok = not nf or n == nf
        checks.append(("traj.txt", ok, f"{n} poses" + (f" for {nf} frames" if nf else "")))
    except (DataMissingError, DataFormatError) as e:
        checks.append(("traj.txt", False, str(e)))
    return checks + (frame_count_check(nf, rgb_frames) if nf is not None else [])


@register_reader("replica", "Replica (NICE-SLAM render): results/frame*.jpg, results/depth*.png (6553.5/m), traj.txt",
                 is_replica, priority=40, verify=verify_replica)
def read_replica(path: str | Path, intrinsics: Intrinsics | dict | None = None, depth_scale: float | None = None,
                 fps: float = DEFAULT_FPS, name: str | None = None) -> Sequence:
    """Open a NICE-SLAM Replica scene folder (``results/`` + ``traj.txt``).

    Frame i is the i-th ``results/frameXXXXXX.*`` (sorted by number) with ``results/depthXXXXXX.png`` and line
    i of ``traj.txt`` (16 numbers: the 4x4 camera-to-world matrix row-major, OpenCV camera axes). Camera:
    ``cam_params.json`` in the scene folder or its parent, or the ``intrinsics`` option, else the Replica
    default. Timestamps: synthetic, index / ``fps``. A different number of images and poses raises
    :class:`DataFormatError`.
    """
    root = Path(path)
    res = root / "results"
    if not res.is_dir():
        raise DataMissingError(f"{root} is not a Replica scene: results/ not found",
                               hint="point the path at the folder holding results/ and traj.txt")
    fps = check_fps(fps)
    K, scale, cam_source = _replica_camera((root, root.parent), intrinsics, depth_scale)
    colour = scan_numbered(res, _REPLICA_FRAME)
    if not colour:
        raise DataMissingError(f"no results/frameXXXXXX.jpg images in {root}")
    depth = scan_numbered(res, _REPLICA_DEPTH)
    traj_path = root / "traj.txt"
    poses, _ = read_pose_lines(traj_path)
    numbers = sorted(colour)
    if len(poses) != len(numbers):
        raise DataFormatError(traj_path, f"{len(poses)} poses for {len(numbers)} images in {res}",
                              expected="one line of 16 numbers per results/frame*.jpg image")
    shape = (K.height, K.width)
    frames = []
    for k, num in enumerate(numbers):
        cname = colour[num]
        digits = _REPLICA_FRAME.match(cname).group(1)
        cp = res / cname
        dp = _replica_depth_path(res, cname, num, depth)
        frames.append(Frame(
            index=k, timestamp_s=synthetic_timestamp(k, fps), intrinsics=K, name=f"frame{digits}",
            rgb_loader=rgb_loader(cp, (K.width, K.height)), rgb_path=cp,
            depth_loader=depth_png_loader(dp, scale, shape) if depth else None, depth_path=dp if depth else None,
            T_wc=poses[k], extra={"frame_number": num},
        ))
    return Sequence(name or root.name, "replica", frames, root, meta={
        "camera": cam_source, "depth_scale": scale,
        "timestamps": f"synthetic: frame index / {fps:g} Hz (Replica renders have no timestamps)",
    })


_BLUR_DIR = re.compile(r"^blur_(\d+)$")
_RB_RGB = re.compile(r"^rgb_(\d+)\.(png|jpe?g)$", re.IGNORECASE)
_RB_DEPTH = re.compile(r"^depth_(\d+)\.png$", re.IGNORECASE)


def _blur_dirs(scene: Path) -> dict[int, Path]:
    out: dict[int, Path] = {}
    try:
        with os.scandir(scene) as it:
            for e in it:
                m = _BLUR_DIR.match(e.name)
                if m and e.is_dir() and (Path(e.path) / "traj.txt").is_file():
                    out[int(m.group(1))] = Path(e.path)
    except (NotADirectoryError, FileNotFoundError, PermissionError):
        pass
    return out


def is_replica_blurry(path: Path) -> bool:
    if not path.is_dir():
        return False
    if _BLUR_DIR.match(path.name) and (path / "traj.txt").is_file():
        return True
    return bool(_blur_dirs(path))


def verify_replica_blurry(path: Path, rgb_frames: int | None = None) -> list[Check]:
    """Layout check of a ReplicaBlurry scene (or one ``blur_<N>`` folder), as :func:`read_replica_blurry` reads
    it: per ``blur_<N>/`` folder, ``rgb_<k>.{png,jpg}`` blurry frames and a ``traj.txt`` parsing to two poses per
    frame; in the scene, ``results/rgb/rgb_<j>.png`` holding the middle sharp render ``j = i N + N // 2`` of
    every blurry frame i. ``rgb_frames``: the expected number of blurry frames of each ``blur_<N>``."""
    m = _BLUR_DIR.match(path.name)
    dirs = {int(m.group(1)): path} if m and (path / "traj.txt").is_file() else _blur_dirs(path)
    scene = path.parent if m and dirs else path
    if not dirs:
        return [("blur_<N>/", False, f"no blur_<N>/ folder with traj.txt in {path}")]
    sharp_dir = scene / "results" / "rgb"
    sharp = scan_numbered(sharp_dir, _RB_RGB) if sharp_dir.is_dir() else {}
    checks: list[Check] = []
    for N, d in sorted(dirs.items()):
        n = len(scan_numbered(d, _RB_RGB))
        try:
            n_poses = len(read_pose_lines(d / "traj.txt")[0])
            pose_detail = f"{n_poses} poses (2 per frame expected)"
        except (DataMissingError, DataFormatError) as e:
            n_poses, pose_detail = -1, str(e)
        missing = [f"rgb_{i * N + N // 2}" for i in range(n) if i * N + N // 2 not in sharp]
        detail = f"{n} blurry frames, {pose_detail}, {n - len(missing)} with their sharp render in results/rgb/"
        checks.append((d.name, n > 0 and n_poses == 2 * n and not missing,
                       detail + (f"; missing: {listed(missing)}" if missing else "")))
        checks += frame_count_check(n, rgb_frames)
    return checks


@register_reader("replica_blurry", "ReplicaBlurry: blur_<N>/rgb_<k>.png + exposure start/end poses, results/rgb/ sharp",
                 is_replica_blurry, priority=40, verify=verify_replica_blurry)
def read_replica_blurry(path: str | Path, averaged_frames: int | None = None,
                        intrinsics: Intrinsics | dict | None = None, depth_scale: float | None = None,
                        fps: float = DEFAULT_FPS, name: str | None = None) -> Sequence:
    """Open a ReplicaBlurry scene (or one of its ``blur_<N>`` folders).

    Blurry frame i is the i-th ``blur_<N>/rgb_<k>.png`` in order of the integer k; it is the average of the N
    sharp renders ``results/rgb/rgb_<j>.png``, j = i·N … (i+1)·N − 1. ``traj.txt`` holds two lines per blurry
    frame: line 2i the camera-to-world pose at exposure start, line 2i+1 at exposure end (4x4 row-major).
    Frames carry ``T_wc`` = the mid-exposure pose (SLERP/linear halfway), both exposure poses,
    ``blur_label="blurry"``, ``extra["averaged_frames"] = N``; the sharp ground truth (and depth from
    ``results/depth/depth_<j>.png``, when that folder exists) is the middle render j = i·N + N // 2.
    ``averaged_frames`` picks ``blur_<N>`` when a scene has several (default: the smallest N).
    Timestamps: synthetic, i / ``fps``.
    """
    root = Path(path)
    if not root.is_dir():
        raise DataMissingError(f"ReplicaBlurry folder not found: {root}")
    fps = check_fps(fps)
    meta: dict[str, Any] = {}
    m = _BLUR_DIR.match(root.name)
    if m and (root / "traj.txt").is_file():
        blur_dir, N, scene = root, int(m.group(1)), root.parent
        if averaged_frames is not None and int(averaged_frames) != N:
            raise ConfigError(f"averaged_frames={averaged_frames} but {root} is the N={N} folder")
        meta["averaged_frames_choice"] = f"the given folder {root.name}"
    else:
        scene = root
        dirs = _blur_dirs(scene)
        if not dirs:
            raise DataMissingError(f"{root} is not a ReplicaBlurry scene: no blur_<N>/ folder with traj.txt")
        if averaged_frames is None:
            N = min(dirs)
            meta["averaged_frames_choice"] = (f"default: the smallest N of {sorted(dirs)}" if len(dirs) > 1 else
                                              f"the only folder blur_{N}")
            if len(dirs) > 1:
                log.info("%s: several blur_<N> folders %s; using blur_%d (pass averaged_frames=)", scene,
                         sorted(dirs), N)
        else:
            N = int(averaged_frames)
            if N not in dirs:
                raise DataMissingError(f"{scene} has no blur_{N}/ folder",
                                       hint=f"available averaged_frames: {', '.join(map(str, sorted(dirs)))}")
            meta["averaged_frames_choice"] = f"averaged_frames={N}"
        blur_dir = dirs[N]
    if N < 1:
        raise DataFormatError(blur_dir, f"blur_{N}: the number of averaged frames must be at least 1")
    K, scale, cam_source = _replica_camera((scene, scene.parent), intrinsics, depth_scale)

    blurry = scan_numbered(blur_dir, _RB_RGB)
    if not blurry:
        raise DataMissingError(f"no rgb_<k>.png blurry frames in {blur_dir}")
    ks = sorted(blurry)
    traj_path = blur_dir / "traj.txt"
    poses, _ = read_pose_lines(traj_path)
    if len(poses) != 2 * len(ks):
        raise DataFormatError(traj_path, f"{len(poses)} poses for {len(ks)} blurry frames",
                              expected="two lines (exposure start, exposure end) per blurry rgb_<k>.png")
    sharp_dir = scene / "results" / "rgb"
    depth_dir = scene / "results" / "depth"
    sharp = scan_numbered(sharp_dir, _RB_RGB) if sharp_dir.is_dir() else {}
    depth = scan_numbered(depth_dir, _RB_DEPTH) if depth_dir.is_dir() else {}
    if not sharp:
        log.warning("%s: no sharp renders in %s; frames have no sharp ground truth", scene, sharp_dir)
    shape = (K.height, K.width)
    frames = []
    missing_sharp = 0
    for i, k in enumerate(ks):
        j = i * N + N // 2
        T0, T1 = poses[2 * i], poses[2 * i + 1]
        sp = (sharp_dir / sharp[j] if j in sharp else sharp_dir / f"rgb_{j}.png") if sharp else None
        missing_sharp += int(bool(sharp) and j not in sharp)
        dp = (depth_dir / depth[j] if j in depth else depth_dir / f"depth_{j}.png") if depth else None
        cp = blur_dir / blurry[k]
        frames.append(Frame(
            index=i, timestamp_s=synthetic_timestamp(i, fps), intrinsics=K, name=f"rgb_{k}",
            rgb_loader=rgb_loader(cp, (K.width, K.height)), rgb_path=cp,
            depth_loader=depth_png_loader(dp, scale, shape) if dp else None, depth_path=dp,
            sharp_loader=rgb_loader(sp, (K.width, K.height)) if sp else None, sharp_path=sp,
            T_wc=interpolate_pose(T0, T1, 0.5), T_wc_exposure_start=T0, T_wc_exposure_end=T1,
            blur_label="blurry",
            extra={"averaged_frames": N, "sharp_index": j, "sharp_range": (i * N, (i + 1) * N - 1),
                   "file_number": k},
        ))
    if missing_sharp:
        log.warning("%s: %d blurry frames' middle sharp render is missing from %s (loading them will fail)",
                    scene, missing_sharp, sharp_dir)
    meta.update({
        "camera": cam_source, "depth_scale": scale, "averaged_frames": N, "blur_folder": blur_dir.name,
        "pose": "T_wc is the mid-exposure pose (halfway between traj.txt's exposure start and end)",
        "sharp_ground_truth": "results/rgb/rgb_<i*N + N//2>: the middle of the N averaged renders",
        "depth": "results/depth/depth_<i*N + N//2> (6553.5/m)" if depth else "none",
        "missing_sharp": missing_sharp,
        "timestamps": f"synthetic: blurry frame index / {fps:g} Hz",
    })
    return Sequence(name or f"{scene.name}_{blur_dir.name}", "replica_blurry", frames, blur_dir, meta=meta)
