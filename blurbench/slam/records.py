"""What a SLAM run records per frame and per stage: :class:`FrameRecord` (one row of ``frames.csv``, also the
checkpoint's record of the frame) and :class:`Stopwatch` (seconds per stage, ``runtime.json``'s ``stage_s``).

Build a :class:`FrameRecord` by keyword: its fields are many and several share a type.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class FrameRecord:
    """What ``frames.csv`` holds for one frame."""

    index: int
    timestamp_s: float
    name: str
    detector_score: float | None
    sharpness: float | None
    threshold: float | None
    frame_class: str
    laplacian_ratio: float | None
    tracked: bool
    track_ok: bool
    track_residual: float | None
    inlier_ratio: float | None
    keyframe: bool
    ref_kf: int
    T_kf_frame: np.ndarray
    time_s: float
    stage_s: dict[str, float] = field(default_factory=dict)
    exposure_fraction: float | None = None
    """The exposure / the camera's frame period the blur of this frame was modelled with (estimated for blurry frames
    with ``blur_aware_tracking``, else the configured value; None for sharp frames)."""


class Stopwatch:
    """Seconds spent per stage over the run (``runtime.json``'s ``stage_s``)."""

    def __init__(self):
        self.totals: dict[str, float] = {}

    def add(self, name: str, seconds: float) -> None:
        self.totals[name] = self.totals.get(name, 0.0) + seconds

    @contextlib.contextmanager
    def time(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)
