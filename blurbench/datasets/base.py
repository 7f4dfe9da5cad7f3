"""The one sequence interface every reader returns.

A :class:`Sequence` is a list of :class:`Frame` records holding metadata and *loaders*; pixels are read
only when a frame's ``rgb()`` / ``depth_m()`` / ``sharp()`` is called, so a 5,000-frame sequence costs a
few megabytes until it is iterated.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..color import linear_to_srgb8, srgb8_to_linear
from ..geometry import interpolate_trajectory, intrinsics_matrix
from ..io import read_depth_png, read_rgb
from ..trajectory import Trajectory


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera in pixels for an image of ``width × height``; ``distortion`` in OpenCV order
    ``(k1, k2, p1, p2, k3)`` (empty tuple: none / already undistorted)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()

    @property
    def K(self) -> np.ndarray:
        """``[3, 3]`` intrinsic matrix."""
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics for the same camera resized to ``width × height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, self.distortion)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Intrinsics":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]),
                   float(d["cy"]), tuple(float(v) for v in d.get("distortion", ())))


def depth_png_loader(path: Path, scale_units_per_m: float, shape_hw: tuple[int, int] | None,
                     invalid_raw: tuple[int, ...] = (0,)) -> Callable[[], np.ndarray]:
    """A loader returning ``[H, W] float32`` metres from a 16-bit PNG; ``invalid_raw`` values become 0 (invalid)."""

    def load() -> np.ndarray:
        raw = read_depth_png(path, expected_shape=shape_hw)
        d = raw.astype(np.float32) / np.float32(scale_units_per_m)
        for v in invalid_raw:
            if v != 0:
                d[raw == v] = 0.0
        return d

    return load


@dataclass
class Frame:
    """One frame of a sequence.

    Attributes (all optional ones are ``None`` when the dataset does not provide them):
      index: position in the sequence (0-based);
      timestamp_s: seconds;
      intrinsics: camera of the colour image;
      name: a file-name-safe identifier (used for outputs);
      T_wc: ``[4, 4]`` float64 ground-truth camera-to-world pose (metres);
      T_wc_exposure_start / T_wc_exposure_end: camera-to-world poses at the start and end of the exposure;
      blur_label: ``"sharp"`` / ``"blurry"`` / dataset-specific label; blur_amount: a dataset-specific amount;
      rgb_path, depth_path, sharp_path: where the pixels come from (informational).
    Pixels come from the loaders: ``rgb()`` sRGB ``[H, W, 3] uint8``; ``rgb_linear()`` linear ``float32``;
    ``depth_m()`` ``[H, W] float32`` metres with 0 = invalid; ``sharp()`` the sharp ground truth ``uint8``.
    """

    index: int
    timestamp_s: float
    intrinsics: Intrinsics
    name: str
    rgb_loader: Callable[[], np.ndarray] | None = None
    linear_loader: Callable[[], np.ndarray] | None = None  # RAW: linear sensor RGB, no tone curve
    depth_loader: Callable[[], np.ndarray] | None = None
    sharp_loader: Callable[[], np.ndarray] | None = None
    T_wc: np.ndarray | None = None
    T_wc_exposure_start: np.ndarray | None = None
    T_wc_exposure_end: np.ndarray | None = None
    blur_label: str | None = None
    blur_amount: float | None = None
    rgb_path: Path | None = None
    depth_path: Path | None = None
    sharp_path: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def rgb(self) -> np.ndarray:
        """``[H, W, 3] uint8`` sRGB codes, as stored (RAW frames: the sRGB encoding of the linear image)."""
        if self.rgb_loader is not None:
            return self.rgb_loader()
        if self.linear_loader is not None:
            return linear_to_srgb8(self.linear_loader())
        raise RuntimeError(f"frame {self.name} has no colour image")

    def rgb_linear(self) -> np.ndarray:
        """``[H, W, 3] float32`` linear light in [0, 1] (sRGB decoded with IEC 61966-2-1; RAW: as read)."""
        if self.linear_loader is not None:
            return self.linear_loader()
        return srgb8_to_linear(self.rgb())

    @property
    def has_depth(self) -> bool:
        return self.depth_loader is not None

    def depth_m(self) -> np.ndarray | None:
        return None if self.depth_loader is None else self.depth_loader()

    @property
    def has_sharp(self) -> bool:
        return self.sharp_loader is not None

    def sharp(self) -> np.ndarray | None:
        return None if self.sharp_loader is None else self.sharp_loader()

    @property
    def is_linear(self) -> bool:
        """True when the native colour data is linear (RAW)."""
        return self.linear_loader is not None and self.rgb_loader is None


def rgb_file_loader(path: Path) -> Callable[[], np.ndarray]:
    return lambda: read_rgb(path)


DATA_KINDS = ("synthetic", "semi-synthetic", "real")
"""What a sequence's images are: rendered (``synthetic``), real frames with synthesized blur (``semi-synthetic``), or
camera footage (``real``). Leaderboards never rank one kind against another."""


def data_kind(seq: "Sequence") -> str:
    """:data:`DATA_KINDS` of ``seq``: the demo scene is synthetic; a folder written by ``blurbench synthesize`` is
    synthetic when its input was the demo, else semi-synthetic; anything else is real."""
    if seq.format == "demo":
        return "synthetic"
    if seq.root is not None:
        man = Path(seq.root) / "manifest.json"
        if man.is_file():
            import json

            try:
                m = json.loads(man.read_text())
            except (OSError, ValueError):
                m = {}
            if m.get("tool") == "blurbench synthesize":
                return "synthetic" if (m.get("input") or {}).get("format") == "demo" else "semi-synthetic"
    return "real"


class Sequence:
    """An ordered, lazily loaded list of frames plus sequence-level metadata.

    ``dense_trajectory``: an optional ground-truth trajectory sampled more densely than the frames
    (TUM's 100 Hz motion capture); :meth:`pose_at` interpolates it (else the frames' own poses).
    """

    def __init__(self, name: str, fmt: str, frames: list[Frame], root: Path | None = None,
                 dense_trajectory: Trajectory | None = None, meta: dict[str, Any] | None = None):
        self.name = name
        self.format = fmt
        self.frames = frames
        self.root = root
        self.dense_trajectory = dense_trajectory
        self.meta = dict(meta or {})
        # how the sequence was opened (set by open_sequence; lets worker processes reopen it), or None
        self.open_spec: dict[str, Any] | None = None
        self._frame_traj: Trajectory | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        return self.frames[i]

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    @property
    def intrinsics(self) -> Intrinsics:
        return self.frames[0].intrinsics

    @property
    def has_depth(self) -> bool:
        return bool(self.frames) and all(f.has_depth for f in self.frames)

    @property
    def has_poses(self) -> bool:
        return bool(self.frames) and all(f.T_wc is not None for f in self.frames)

    @property
    def timestamps_s(self) -> np.ndarray:
        return np.array([f.timestamp_s for f in self.frames], dtype=np.float64)

    def trajectory(self) -> Trajectory:
        """The frames' ground-truth poses (frames without a pose are left out)."""
        sel = [f for f in self.frames if f.T_wc is not None]
        return Trajectory(np.array([f.timestamp_s for f in sel]), np.stack([f.T_wc for f in sel]) if sel
                          else np.zeros((0, 4, 4)))

    def pose_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Ground-truth ``T_wc`` at time(s) ``t_s``: ``[4, 4]`` or ``[M, 4, 4]`` (SLERP + linear interpolation)."""
        traj = self.dense_trajectory
        if traj is None:
            if self._frame_traj is None:
                self._frame_traj = self.trajectory()
            traj = self._frame_traj
        if len(traj) == 0:
            raise ValueError(f"sequence {self.name} has no ground-truth poses")
        out = interpolate_trajectory(traj.timestamps_s, traj.T_wc, np.atleast_1d(t_s))
        return out[0] if np.ndim(t_s) == 0 else out

    def metering_luminance(self, i: int, step: int = 4) -> float:
        """Mean linear luminance (Rec. 709) of frame ``i`` on a grid every ``step`` pixels: what a camera's
        exposure meter reads (the synthesis's auto-exposure model uses it)."""
        from ..color import LUMA_WEIGHTS

        lin = np.asarray(self.frames[i].rgb_linear(), dtype=np.float64)[::step, ::step]
        return float((lin @ np.asarray(LUMA_WEIGHTS)).mean())

    def subset(self, start: int = 0, stop: int | None = None, stride: int = 1) -> "Sequence":
        """Frames ``start:stop:stride`` (re-indexed from 0), sharing loaders and the dense trajectory."""
        frames = [dataclasses.replace(f, index=k) for k, f in enumerate(self.frames[start:stop:stride])]
        sub = copy.copy(self)  # keeps what subclasses add (the demo scene's renderer)
        sub.frames = frames
        sub.meta = dict(self.meta)
        sub._frame_traj = None
        if self.open_spec is not None:
            sub.open_spec = {**self.open_spec, "subsets": self.open_spec.get("subsets", []) + [(start, stop, stride)]}
        return sub

    def info(self) -> dict[str, Any]:
        """A JSON-friendly summary (no pixels are read)."""
        k = self.intrinsics if self.frames else None
        ts = self.timestamps_s
        return {
            "name": self.name,
            "format": self.format,
            "root": str(self.root) if self.root else None,
            "frames": len(self),
            "duration_s": float(ts[-1] - ts[0]) if len(ts) > 1 else 0.0,
            "resolution": [k.width, k.height] if k else None,
            "intrinsics": k.to_dict() if k else None,
            "depth": self.has_depth,
            "poses": self.has_poses,
            "exposure_poses": bool(self.frames) and all(f.T_wc_exposure_start is not None for f in self.frames),
            "sharp_ground_truth": bool(self.frames) and all(f.has_sharp for f in self.frames),
            **self.meta,
        }
