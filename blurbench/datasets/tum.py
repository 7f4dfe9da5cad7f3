"""TUM RGB-D benchmark layout: detection, reader, layout check (:func:`verify_tum`) and writer (format ``tum``,
detection priority 50).

Layout (Sturm et al., IROS 2012)::

    rgb.txt          timestamp rgb/<ts>.png
    depth.txt        timestamp depth/<ts>.png       (16-bit PNG, 5000 units per metre, 0 = invalid)
    groundtruth.txt  timestamp tx ty tz qx qy qz qw (T_wc, motion capture, ~100 Hz)

Colour and depth are associated by nearest timestamp with a maximum difference (default 0.02 s, as
TUM's associate.py) or read from a given association file. Camera intrinsics: the official calibration
of the freiburg1/2/3 Kinects (chosen from the folder name), or ``intrinsics.json`` beside ``rgb.txt``
(written by :class:`TumWriter`), or given explicitly.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..errors import DataFormatError, DataMissingError
from ..io import write_image, write_json_atomic, write_text_atomic
from ..trajectory import (Trajectory, associate_nearest, format_tum_rows, read_association_list,
                          read_file_list, read_tum_trajectory)
from .base import Frame, Intrinsics, Sequence, depth_png_loader, rgb_file_loader
from .common import Check, frame_count_check, listed, missing_or_empty
from .registry import register_reader

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 5000.0  # raw units per metre
TUM_ASSOCIATION_MAX_DIFF_S = 0.02  # colour-depth pairing, seconds: the TUM tools' associate.py --max_difference default

# Official calibration from the TUM RGB-D benchmark's "file formats" page (640x480; distortion k1 k2 p1 p2 k3).
TUM_CAMERAS: dict[str, Intrinsics] = {
    "freiburg1": Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": Intrinsics(640, 480, 520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": Intrinsics(640, 480, 535.4, 539.2, 320.1, 247.6, ()),
    "ros_default": Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5, ()),
}


def is_tum(path: Path) -> bool:
    return (path / "rgb.txt").is_file()


def camera_for_path(path: Path) -> tuple[str, Intrinsics]:
    """The official TUM camera for a sequence folder, from ``freiburgN`` / ``frN_`` in the folder's own name
    (``rgbd_dataset_freiburg1_desk``, ``fr1_desk``); parent folders are not looked at."""
    name = path.resolve().name.lower()
    for n in ("1", "2", "3"):
        if f"freiburg{n}" in name or name.startswith(f"fr{n}_") or name == f"fr{n}":
            return f"freiburg{n}", TUM_CAMERAS[f"freiburg{n}"]
    return "ros_default", TUM_CAMERAS["ros_default"]


def _files_check(label: str, listfile: str, root: Path, names: list[str]) -> Check:
    bad = missing_or_empty(root, names)
    if not bad:
        return (label, True, f"all {len(names)} files listed in {listfile} present and non-empty")
    return (label, False, f"{len(bad)} of {len(names)} files listed in {listfile} missing or empty: {listed(bad)}")


def verify_tum(path: Path, rgb_frames: int | None = None) -> list[Check]:
    """Layout check of a TUM RGB-D sequence folder (no image decoded): ``rgb.txt`` and ``depth.txt`` parse (as
    :func:`read_tum` parses them) with at least one entry, every file they list exists and is non-empty,
    ``groundtruth.txt`` parses, and the number of colour frames is ``rgb_frames`` when given."""
    checks: list[Check] = []
    rgb_names: list[str] | None = None
    for listfile, label in (("rgb.txt", "rgb files"), ("depth.txt", "depth files")):
        try:
            _, names, _ = read_file_list(path / listfile)
        except (DataMissingError, DataFormatError) as e:
            checks.append((listfile, False, str(e)))
            continue
        ok = bool(names)
        checks.append((listfile, ok, f"{len(names)} entries" if ok else "no entries"))
        checks.append(_files_check(label, listfile, path, names))
        if listfile == "rgb.txt":
            rgb_names = names
    try:
        gt = read_tum_trajectory(path / "groundtruth.txt")
        checks.append(("groundtruth.txt", True, f"{len(gt)} poses"))
    except (DataMissingError, DataFormatError) as e:
        checks.append(("groundtruth.txt", False, str(e)))
    if rgb_names is not None:
        checks += frame_count_check(len(rgb_names), rgb_frames)
    return checks


@register_reader("tum", "TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt (depth 5000/m)", is_tum, priority=50,
                 verify=verify_tum)
def read_tum(path: str | Path, max_diff_s: float = TUM_ASSOCIATION_MAX_DIFF_S,
             association_file: str | Path | None = None, intrinsics: Intrinsics | None = None,
             require_depth: bool = True, strict: bool = False,
             name: str | None = None) -> Sequence:
    """Open a TUM RGB-D sequence folder. Frames are the colour images (with their associated depth when
    ``depth.txt`` exists; colour images with no depth within ``max_diff_s`` are dropped when
    ``require_depth``). Frame poses: ground truth interpolated at the colour timestamp when a ground-truth
    sample lies within ``max_diff_s`` of it, else ``None``."""
    root = Path(path)
    if not (root / "rgb.txt").is_file():
        raise DataMissingError(f"{root} is not a TUM RGB-D sequence: rgb.txt not found",
                               hint="point --seq at the folder that holds rgb.txt, depth.txt and groundtruth.txt")
    cam_source = "given"
    if intrinsics is None:
        side = root / "intrinsics.json"
        if side.is_file():
            intrinsics = Intrinsics.from_dict(json.loads(side.read_text()))
            cam_source = "intrinsics.json"
        else:
            cam_source, intrinsics = camera_for_path(root)
            if cam_source == "ros_default":
                log.warning("%s: camera not recognised from the folder name (freiburg1/2/3); using the ROS default "
                            "intrinsics fx=fy=525", root)

    pairs: list[tuple[float, str, str | None]]
    if association_file is not None:
        pairs = [(a, rf, df) for a, rf, _, df in read_association_list(association_file)]
    else:
        rgb_t, rgb_f, _ = read_file_list(root / "rgb.txt")
        if (root / "depth.txt").is_file():
            dep_t, dep_f, _ = read_file_list(root / "depth.txt")
            assoc = dict(associate_nearest(rgb_t, dep_t, max_diff_s))
            pairs = []
            for i in range(len(rgb_t)):
                if i in assoc:
                    pairs.append((rgb_t[i], rgb_f[i], dep_f[assoc[i]]))
                elif not require_depth:
                    pairs.append((rgb_t[i], rgb_f[i], None))
            if not pairs:
                raise DataFormatError(root / "depth.txt", f"no depth timestamp within {max_diff_s} s of any colour "
                                      "timestamp", expected="overlapping rgb.txt and depth.txt")
        else:
            pairs = [(t, f, None) for t, f in zip(rgb_t, rgb_f)]

    gt: Trajectory | None = None
    gt_path = root / "groundtruth.txt"
    if gt_path.is_file():
        gt = read_tum_trajectory(gt_path, strict=strict)

    shape = (intrinsics.height, intrinsics.width)
    poses: list[np.ndarray | None] = [None] * len(pairs)
    if gt is not None and pairs:
        from ..geometry import interpolate_trajectory

        t_rgb = np.array([p[0] for p in pairs])
        j = np.clip(np.searchsorted(gt.timestamps_s, t_rgb), 0, len(gt) - 1)
        near = np.minimum(np.abs(gt.timestamps_s[j] - t_rgb), np.abs(gt.timestamps_s[np.maximum(j - 1, 0)] - t_rgb))
        ok = near <= max_diff_s
        if ok.any():
            interp = interpolate_trajectory(gt.timestamps_s, gt.T_wc, t_rgb[ok])
            for k, T in zip(np.nonzero(ok)[0], interp):
                poses[k] = T
    frames = []
    for k, (t, rf, df) in enumerate(pairs):
        rp = root / rf
        dp = root / df if df else None
        T = poses[k]
        frames.append(Frame(
            index=k, timestamp_s=float(t), intrinsics=intrinsics, name=f"{t:.6f}",
            rgb_loader=rgb_file_loader(rp), rgb_path=rp,
            depth_loader=depth_png_loader(dp, TUM_DEPTH_SCALE, shape) if dp else None, depth_path=dp,
            T_wc=T,
        ))
    sharp_dir = root / "sharp"
    if sharp_dir.is_dir():  # a blurbench-synthesized sequence: sharp/<same name as rgb>
        for f in frames:
            sp = sharp_dir / f.rgb_path.name
            if sp.is_file():
                f.sharp_loader, f.sharp_path = rgb_file_loader(sp), sp
    exposure = root / "exposure.txt"
    if exposure.is_file():
        _attach_exposure(exposure, frames)
    return Sequence(name or root.name, "tum", frames, root, dense_trajectory=gt,
                    meta={"camera": cam_source, "depth_scale": TUM_DEPTH_SCALE, "max_diff_s": max_diff_s})


EXPOSURE_FORMAT = "'timestamp  tx ty tz qx qy qz qw (start)  tx ty tz qx qy qz qw (end)' (15 numbers)"


def _attach_exposure(path: Path, frames: list[Frame]) -> None:
    from ..geometry import pose_from_tum

    by_ts = {round(f.timestamp_s, 6): f for f in frames}
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        try:
            vals = np.array([float(v) for v in tok])
        except ValueError:
            raise DataFormatError(path, "non-numeric field", line=lineno, expected=EXPOSURE_FORMAT) from None
        if len(vals) != 15 or not np.all(np.isfinite(vals)):
            raise DataFormatError(path, f"{len(vals)} fields or non-finite value", line=lineno, expected=EXPOSURE_FORMAT)
        f = by_ts.get(round(vals[0], 6))
        if f is not None:
            f.T_wc_exposure_start = pose_from_tum(vals[1:8])
            f.T_wc_exposure_end = pose_from_tum(vals[8:15])


class TumWriter:
    """Write any sequence of frames in the TUM layout (plus ``intrinsics.json``), so every SLAM system that
    reads TUM can read it. Image files are written atomically as they come; the text files are written by
    :meth:`finalize` (atomically). Depth is stored as 16-bit PNG at 5000 units per metre (clipped to 13.1 m).
    """

    def __init__(self, out_dir: str | Path, intrinsics: Intrinsics, rgb_ext: str = ".png"):
        self.out = Path(out_dir)
        self.intrinsics = intrinsics
        self.rgb_ext = rgb_ext
        self.rows: dict[float, dict] = {}

    @staticmethod
    def file_stem(timestamp_s: float) -> str:
        return f"{timestamp_s:.6f}"

    def add(self, timestamp_s: float, rgb: np.ndarray | None, depth_m: np.ndarray | None, T_wc: np.ndarray | None,
            write_pixels: bool = True) -> dict:
        """Register (and unless ``write_pixels`` is False, write) one frame. Returns its row."""
        stem = self.file_stem(timestamp_s)
        row = {"t": float(timestamp_s), "rgb": f"rgb/{stem}{self.rgb_ext}", "depth": None, "T_wc": T_wc}
        if write_pixels and rgb is not None:
            write_image(self.out / row["rgb"], rgb)
        if depth_m is not None or (not write_pixels and (self.out / f"depth/{stem}.png").exists()):
            row["depth"] = f"depth/{stem}.png"
            if write_pixels and depth_m is not None:
                write_image(self.out / row["depth"], depth_to_png16(depth_m))
        self.rows[row["t"]] = row
        return row

    def finalize(self, header: str = "written by blurbench") -> None:
        rows = [self.rows[t] for t in sorted(self.rows)]
        write_text_atomic(self.out / "rgb.txt", f"# color images\n# {header}\n# timestamp filename\n" +
                          "".join(f"{r['t']:.6f} {r['rgb']}\n" for r in rows))
        drows = [r for r in rows if r["depth"]]
        if drows:
            write_text_atomic(self.out / "depth.txt", f"# depth maps\n# {header}\n# timestamp filename\n" +
                              "".join(f"{r['t']:.6f} {r['depth']}\n" for r in drows))
            write_text_atomic(self.out / "associations.txt",
                              "".join(f"{r['t']:.6f} {r['rgb']} {r['t']:.6f} {r['depth']}\n" for r in drows))
        prows = [r for r in rows if r["T_wc"] is not None]
        if prows:
            lines = format_tum_rows(np.array([r["t"] for r in prows]), np.stack([r["T_wc"] for r in prows]))
            write_text_atomic(self.out / "groundtruth.txt", f"# ground truth trajectory (T_wc)\n# {header}\n"
                              "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")
        write_json_atomic(self.out / "intrinsics.json", self.intrinsics.to_dict())


def depth_to_png16(depth_m: np.ndarray, scale: float = TUM_DEPTH_SCALE) -> np.ndarray:
    """``[H, W]`` metres (0 or non-finite = invalid) -> ``uint16`` raw units, rounded, clipped to the range."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * scale), 0, 65535).astype(np.uint16)


def export_tum(seq: Sequence, out_dir: str | Path, progress: bool = False) -> Path:
    """Write ``seq`` in the TUM layout (colour, depth if present, ground truth if present). Refuses a
    non-empty ``out_dir`` and the input folder itself."""
    from ..errors import ConfigError
    from ..progress import progress_bar

    out = Path(out_dir)
    if seq.root is not None and out.resolve() == Path(seq.root).resolve():
        raise ConfigError("the export folder must differ from the input folder (inputs are never modified)")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"export folder {out} exists and is not empty; choose another")
    w = TumWriter(out, seq.intrinsics)
    for f in progress_bar(seq, desc="export", unit="frame", enabled=progress):
        w.add(f.timestamp_s, f.rgb(), f.depth_m(), f.T_wc)
    w.finalize(header=f"exported from {seq.format} sequence {seq.name}")
    return Path(out_dir)
