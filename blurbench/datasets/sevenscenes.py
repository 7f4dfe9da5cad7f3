"""Microsoft 7-Scenes (Shotton et al., CVPR 2013): detection, reader and layout check (format ``7scenes``,
detection priority 40).

Either a flat folder of ``frame-XXXXXX.color.{png,jpg}``, ``frame-XXXXXX.depth.png`` (16-bit millimetres; raw 0
and 65535 are invalid), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world) and an optional ``camera-intrinsics.txt``
(3x3 K); or the official scene folder holding ``seq-01/``, ``seq-02/``, ... of such frames (option ``seq`` picks
one, default the first), or a path to one ``seq-XX`` folder. The official archives hold PNG colour frames; copies
such as the ``redkitchen`` sample under ``shared/data`` hold JPEG, and both are read (and verified) the same way.
Camera: fx = fy = 585, cx = 320, cy = 240, 640x480 (the official values) unless ``camera-intrinsics.txt``.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataFormatError, DataMissingError
from .base import Frame, Intrinsics, Sequence, depth_png_loader
from .common import (DEFAULT_FPS, Check, any_entry, as_intrinsics, check_fps, frame_count_check, listed,
                     nonempty_file, read_numbers, read_pose_file, rgb_loader, scan_numbered, synthetic_timestamp)
from .registry import register_reader

log = logging.getLogger(__name__)

SEVEN_SCENES_CAMERA = Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)
SEVEN_SCENES_DEPTH_SCALE = 1000.0  # raw units (millimetres) per metre
SEVEN_SCENES_INVALID_DEPTH = (0, 65535)


_7S_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpe?g)$", re.IGNORECASE)
_7S_SEQ = re.compile(r"^seq-?(\d+)$", re.IGNORECASE)


def _has_7scenes_frames(folder: Path) -> bool:
    return any_entry(folder, lambda e: bool(_7S_COLOR.match(e.name)))


def _7scenes_seq_dirs(root: Path) -> list[Path]:
    try:
        with os.scandir(root) as it:
            dirs = [Path(e.path) for e in it if _7S_SEQ.match(e.name) and e.is_dir()]
    except (NotADirectoryError, FileNotFoundError, PermissionError):
        return []
    return sorted(dirs, key=lambda p: int(_7S_SEQ.match(p.name).group(1)))


def is_7scenes(path: Path) -> bool:
    if not path.is_dir():
        return False
    return _has_7scenes_frames(path) or any(_has_7scenes_frames(d) for d in _7scenes_seq_dirs(path))


def _frame_folders(root: Path) -> list[Path]:
    """The folders ``read_7scenes`` can open under ``root``: ``root`` itself when it holds the frames, else its
    ``seq-XX`` folders that hold frames (in sequence order)."""
    if _has_7scenes_frames(root):
        return [root]
    return [d for d in _7scenes_seq_dirs(root) if _has_7scenes_frames(d)]


def _frame_files(folder: Path) -> list[tuple[int, Path, Path, Path]]:
    """``(frame number, colour, depth, pose)`` paths of every frame of one frame folder, sorted by number: one frame
    per ``frame-XXXXXX.color.{png,jpg,jpeg}`` (any case); its depth and pose are ``<stem>.depth.png`` and
    ``<stem>.pose.txt`` with the colour file's stem as written (zero padding kept). The paths need not exist."""
    colour = scan_numbered(folder, _7S_COLOR)
    out = []
    for num in sorted(colour):
        cname = colour[num]
        stem = cname[: cname.lower().index(".color.")]
        out.append((num, folder / cname, folder / f"{stem}.depth.png", folder / f"{stem}.pose.txt"))
    return out


def verify_7scenes(path: Path, rgb_frames: int | None = None) -> list[Check]:
    """Layout check of a 7-Scenes folder, as :func:`read_7scenes` reads it (no image decoded).

    The frame folders are those the reader opens (the folder itself when it holds the frames, else its ``seq-XX``
    folders; a ``seq-XX`` folder without frames fails, and so do ``seq-XX.zip`` archives left unextracted). In
    each, every colour frame ``frame-XXXXXX.color.{png,jpg,jpeg}`` (the official archives hold PNG, some copies
    JPEG) must have a non-empty ``.depth.png`` and ``.pose.txt`` beside it. ``rgb_frames``: the expected number
    of colour frames over all frame folders.
    """
    folders = _frame_folders(path)
    if folders == [path]:
        checks: list[Check] = [("frame folder", True, f"{path.name} holds the frames itself (flat layout)")]
    else:
        seq_dirs = _7scenes_seq_dirs(path)
        zips = sorted(p.name for p in path.glob("seq-*.zip") if not (path / p.name[:-4]).is_dir())
        extra = f"; {len(zips)} seq-XX.zip archive(s) not extracted: {listed(zips)}" if zips else ""
        if not seq_dirs:
            return [("seq-XX folders", False, f"no seq-XX folders and no frame-XXXXXX.color.* files in {path}{extra}")]
        checks = [("seq-XX folders", not zips, f"{len(seq_dirs)} sequences{extra}")]
        checks += [(d.name, False, "no frame-XXXXXX.color.{png,jpg} files") for d in seq_dirs if d not in folders]
    total = 0
    for folder in folders:
        files = _frame_files(folder)
        total += len(files)
        no_depth = [d.name for _, _, d, _ in files if not nonempty_file(d)]
        no_pose = [p.name for _, _, _, p in files if not nonempty_file(p)]
        exts = sorted({c.name.rsplit(".", 1)[-1].lower() for _, c, _, _ in files})
        detail = (f"{len(files)} colour frames (frame-*.color.{'/'.join(exts)}), {len(files) - len(no_depth)} with "
                  f"depth, {len(files) - len(no_pose)} with pose")
        if no_depth:
            detail += f"; missing or empty: {listed(no_depth)}"
        if no_pose:
            detail += f"; missing or empty: {listed(no_pose)}"
        checks.append((folder.name, bool(files) and not no_depth and not no_pose, detail))
    return checks + frame_count_check(total, rgb_frames)


def _read_7scenes_K(path: Path) -> np.ndarray:
    expected = "a 3x3 intrinsic matrix 'fx 0 cx / 0 fy cy / 0 0 1'"
    v = read_numbers(path, expected)
    if v.size != 9 or not np.all(np.isfinite(v)):
        raise DataFormatError(path, f"{v.size} numbers or a non-finite value", expected=expected)
    K = v.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9) or K[1, 0] != 0:
        raise DataFormatError(path, "not a pinhole intrinsic matrix", expected=expected)
    return K


@register_reader("7scenes", "Microsoft 7-Scenes: frame-XXXXXX.{color,depth,pose} (flat, seq-XX/ folders or one seq)",
                 is_7scenes, priority=40, verify=verify_7scenes)
def read_7scenes(path: str | Path, seq: int | str | None = None, intrinsics: Intrinsics | dict | None = None,
                 fps: float = DEFAULT_FPS, name: str | None = None, sequence: int | str | None = None) -> Sequence:
    """Open a 7-Scenes sequence: a flat frame folder, an official scene folder (``seq-XX/`` inside; ``seq`` picks
    one: ``2``, ``"02"`` or ``"seq-02"``, default the first), or a ``seq-XX`` folder itself. Through
    ``open_sequence`` pass it as ``sequence=`` (``seq`` is ``open_sequence``'s own first argument).

    Frames: one per ``frame-XXXXXX.color.*`` (sorted by number). Depth: ``frame-XXXXXX.depth.png`` (mm; raw 0
    and 65535 become 0 = invalid); when a folder has no depth file at all the frames have no depth, when only
    some are missing loading those raises :class:`DataMissingError` naming the file. Poses: ``.pose.txt``
    files, read and validated at open (a malformed one raises :class:`DataFormatError` naming it); a missing
    pose file leaves ``T_wc = None`` (with a warning). Timestamps: 7-Scenes has none; frame number / ``fps``.
    Camera: ``intrinsics``, else ``camera-intrinsics.txt`` (in the frame folder or the scene folder), else the
    official calibration; the image size is 7-Scenes' 640x480 unless ``intrinsics`` says otherwise (frames of
    another size raise :class:`DataFormatError` when loaded). Note that 7-Scenes colour and depth come from the
    Kinect's two cameras and are not registered.
    """
    root = Path(path)
    if not root.is_dir():
        raise DataMissingError(f"7-Scenes folder not found: {root}")
    if sequence is not None:
        if seq is not None and str(seq) != str(sequence):
            raise ConfigError(f"seq={seq!r} and sequence={sequence!r} disagree; give one")
        seq = sequence
    fps = check_fps(fps)
    meta: dict[str, Any] = {}
    if _has_7scenes_frames(root):
        if seq is not None:
            raise ConfigError(f"seq={seq!r} given but {root} holds the frames itself (it is one sequence)")
        folder = root
        is_seq_dir = bool(_7S_SEQ.match(root.name))
        meta["layout"] = "official seq-XX folder" if is_seq_dir else "flat"
        if is_seq_dir:
            meta["seq"] = root.name
        default_name = f"{root.parent.name}_{root.name}" if is_seq_dir else root.name
    else:
        seqs = _7scenes_seq_dirs(root)
        seqs = [d for d in seqs if _has_7scenes_frames(d)]
        if not seqs:
            raise DataMissingError(f"{root} is not a 7-Scenes sequence: no frame-XXXXXX.color.png/jpg files and no "
                                   "seq-XX folders holding them",
                                   hint="point the path at a 7-Scenes scene folder (with seq-01/ ...) or a frame folder")
        names = [d.name for d in seqs]
        if seq is None:
            folder = seqs[0]
            meta["seq_choice"] = (f"default: the first sequence {folder.name} of {len(seqs)} "
                                  f"({', '.join(names)}); pass seq= to pick another")
        else:
            s = str(seq).strip()
            m = _7S_SEQ.match(s) or re.match(r"^(\d+)$", s)
            if not m:
                raise ConfigError(f"seq={seq!r} is not a 7-Scenes sequence id (expected e.g. 2, '02' or 'seq-02')")
            want = int(m.group(1))
            match = [d for d in seqs if int(_7S_SEQ.match(d.name).group(1)) == want]
            if not match:
                raise DataMissingError(f"{root} has no sequence seq-{want:02d}", hint=f"available: {', '.join(names)}")
            folder = match[0]
            meta["seq_choice"] = f"seq={seq!r}"
        meta["layout"] = "official scene folder"
        meta["seq"] = folder.name
        meta["seqs_available"] = names
        default_name = f"{root.name}_{folder.name}"

    # intrinsics
    cam_source = "given"
    K = as_intrinsics(intrinsics)
    if K is None:
        kfile = next((p for p in (folder / "camera-intrinsics.txt", root / "camera-intrinsics.txt") if p.is_file()),
                     None)
        if kfile is not None:
            Km = _read_7scenes_K(kfile)
            K = Intrinsics(SEVEN_SCENES_CAMERA.width, SEVEN_SCENES_CAMERA.height, float(Km[0, 0]), float(Km[1, 1]),
                           float(Km[0, 2]), float(Km[1, 2]))
            cam_source = str(kfile.name)
        else:
            K = SEVEN_SCENES_CAMERA
            cam_source = "official 7-Scenes calibration (fx=fy=585, cx=320, cy=240, 640x480)"

    names_in_folder = set(os.listdir(folder))
    any_depth = any(n.endswith(".depth.png") for n in names_in_folder)
    shape = (K.height, K.width)
    frames: list[Frame] = []
    missing_pose = 0
    for k, (num, cp, dp, pp) in enumerate(_frame_files(folder)):
        stem = dp.name[: -len(".depth.png")]  # frame-XXXXXX as written (keeps the zero padding)
        T = None
        if pp.name in names_in_folder:
            T = read_pose_file(pp)
        else:
            missing_pose += 1
        frames.append(Frame(
            index=k, timestamp_s=synthetic_timestamp(num, fps), intrinsics=K, name=stem,
            rgb_loader=rgb_loader(cp, (K.width, K.height)), rgb_path=cp,
            depth_loader=(depth_png_loader(dp, SEVEN_SCENES_DEPTH_SCALE, shape, SEVEN_SCENES_INVALID_DEPTH)
                          if any_depth else None),
            depth_path=dp if any_depth else None,
            T_wc=T, extra={"frame_number": num},
        ))
    if missing_pose and missing_pose < len(frames):
        log.warning("%s: %d of %d frames have no .pose.txt file; their T_wc is None", folder, missing_pose,
                    len(frames))
    meta.update({
        "camera": cam_source,
        "depth_scale": SEVEN_SCENES_DEPTH_SCALE,
        "depth_invalid_raw": list(SEVEN_SCENES_INVALID_DEPTH),
        "timestamps": f"synthetic: frame number / {fps:g} Hz (7-Scenes has no timestamps)",
        "frames_without_pose": missing_pose,
        "note": "7-Scenes colour and depth come from different Kinect cameras and are not registered",
    })
    return Sequence(name or default_name, "7scenes", frames, folder, meta=meta)
