"""Frames at the processing resolution: resized, undistorted, with depth from the sensor or a depth prior."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..datasets.base import Frame, Intrinsics
from ..errors import DataMissingError


@dataclass
class SlamFrame:
    """One input frame as the SLAM system uses it (processing resolution ``H x W``, pinhole, undistorted)."""

    index: int
    """Position in the (sub-sampled) input sequence."""
    timestamp_s: float
    rgb: np.ndarray
    """``[H, W, 3]`` uint8 sRGB."""
    depth_m: np.ndarray
    """``[H, W]`` float32 metres, 0 = invalid."""
    K: np.ndarray
    """``[3, 3]`` float64 pinhole intrinsics at ``W x H``."""
    name: str
    sharp: np.ndarray | None = None
    """``[H, W, 3]`` uint8 sharp ground truth when the sequence has it (synthesized blur)."""
    track_image: np.ndarray | None = None
    """Keyframes: the image tracking aligns to (the deblurred one for deblurred frames)."""
    pyramid: Any = None
    """Keyframes: the tracker's pyramid of ``track_image`` (built on first use)."""


class FrameLoader:
    """Loads frames at ``width x height``: area-resampled colour, nearest-neighbour depth (no mixing of invalid
    pixels into valid ones), OpenCV undistortion (bilinear colour, nearest depth) when the camera has distortion
    coefficients. Depth comes from the sequence, else from ``depth_prior`` (a callable ``rgb uint8 -> depth m``),
    else a :class:`DataMissingError` saying what to do."""

    def __init__(self, width: int, height: int, intrinsics: Intrinsics, depth_prior=None, sequence_name: str = ""):
        self.width, self.height = int(width), int(height)
        self.intr = intrinsics.scaled(width, height)  # distortion kept: it is in normalised coordinates
        self.K = self.intr.K
        self.depth_prior = depth_prior
        self.sequence_name = sequence_name
        self._maps = None
        dist = np.asarray(self.intr.distortion or (), dtype=np.float64)
        if dist.size and np.any(dist != 0):
            self._maps = cv2.initUndistortRectifyMap(self.K, dist, None, self.K, (self.width, self.height),
                                                     cv2.CV_32FC1)

    def _resize(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        if img.shape[1] == self.width and img.shape[0] == self.height:
            return img
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
        return cv2.resize(img, (self.width, self.height), interpolation=interp)

    def _undistort(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        if self._maps is None:
            return img
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(img, self._maps[0], self._maps[1], interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def load(self, frame: Frame, index: int) -> SlamFrame:
        rgb = self._undistort(self._resize(frame.rgb(), False), False)
        depth = frame.depth_m() if frame.has_depth else None
        if depth is None:
            if self.depth_prior is None:
                raise DataMissingError(
                    f"frame {frame.name} of {self.sequence_name or 'the sequence'} has no depth: blurbench slam is "
                    "an RGB-D system",
                    hint="use an RGB-D sequence, or give a metric monocular depth network with --depth-prior "
                         "model.onnx (see blurbench.slam.depth_prior)")
            depth = self.depth_prior(rgb)
        else:
            depth = self._undistort(self._resize(np.asarray(depth, dtype=np.float32), True), True)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        sharp = None
        if frame.has_sharp:
            sharp = self._undistort(self._resize(frame.sharp(), False), False)
        return SlamFrame(index=index, timestamp_s=float(frame.timestamp_s), rgb=np.ascontiguousarray(rgb),
                         depth_m=depth, K=self.K.copy(), name=frame.name, sharp=sharp)
