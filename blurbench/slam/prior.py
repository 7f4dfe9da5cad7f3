"""Stage 1 of the per-frame pipeline, the motion prior: the camera motion model of :mod:`blurbench.motion` applied to
the frames a run processes.

:class:`MotionPrior` (``MotionPrior(seq, indices, exposure_fraction)``) knows the camera's frame period (what exposure
fractions are fractions of) and the time of every processed frame (what velocities divide by):

- :meth:`MotionPrior.predict` — the constant-velocity pose of processed frame ``k`` from the last two estimates;
- :meth:`MotionPrior.interval` — seconds between two processed frames;
- :meth:`MotionPrior.exposure` — the exposure start / end poses of a frame (backward or central difference).
"""

from __future__ import annotations

import logging

import numpy as np

from ..motion import ExposurePoses, exposure_poses, frame_period_s, predict_pose

log = logging.getLogger(__name__)


def frame_times(seq, idx: list[int], period_s: float) -> np.ndarray:
    """Timestamps (s) of the processed frames ``idx``; when they are not finite and strictly increasing (the time
    between two frames unknown), the frames' positions in the sequence × the frame period instead."""
    ts = np.array([seq[i].timestamp_s for i in idx], dtype=np.float64)
    if np.all(np.isfinite(ts)) and np.all(np.diff(ts) > 0):
        return ts
    log.warning("%s: timestamps of the selected frames are not strictly increasing; the motion model takes the "
                "frames as %.6f s apart per sequence index instead", seq.name, period_s)
    return np.asarray(idx, dtype=np.float64) * period_s


class MotionPrior:
    """Constant-velocity prediction and exposure poses over the processed frames ``indices`` of ``seq``."""

    def __init__(self, seq, indices: list[int], exposure_fraction: float):
        # the camera's frame period (s; the median timestamp step of the whole sequence, whatever the stride: what
        # exposure fractions are fractions of) and the time (s) of every processed frame (what velocities divide by)
        self.frame_period_s = frame_period_s(seq.timestamps_s)
        self.times_s = frame_times(seq, indices, self.frame_period_s)
        self.exposure_fraction = float(exposure_fraction)

    def predict(self, recent: list[tuple[int, np.ndarray]], k: int) -> np.ndarray:
        """Constant-velocity prediction of processed frame ``k`` from ``recent``, the last one or two ``(processed
        frame, T_wc)`` estimates, oldest first (:func:`blurbench.motion.predict_pose`; no motion with one pose)."""
        if len(recent) == 1:
            return recent[0][1].copy()
        (k0, T0), (k1, T1) = recent[-2:]
        return predict_pose(T0, T1, self.times_s[k0], self.times_s[k1], self.times_s[k])

    def interval(self, k_from: int, k_to: int) -> float:
        """Seconds from processed frame ``k_from`` to ``k_to`` (> 0)."""
        return float(self.times_s[k_to] - self.times_s[k_from])

    def exposure(self, T_wc: np.ndarray, T_prev: np.ndarray, dt_s: float, fraction: float | None = None,
                 T_next: np.ndarray | None = None, dt_next_s: float | None = None) -> ExposurePoses:
        """The exposure poses of a frame at ``T_wc`` from the pose ``dt_s`` seconds earlier (and ``T_next``,
        ``dt_next_s`` later: central difference): the exposure lasts ``fraction`` (default the configured one) of the
        camera's frame period (:func:`blurbench.motion.exposure_poses`)."""
        f = self.exposure_fraction if fraction is None else float(fraction)
        return exposure_poses(T_wc, T_prev, f * self.frame_period_s, dt_s, T_wc_next=T_next, next_interval=dt_next_s)
