"""OpenCV's RGB-D odometry chained frame to frame: the baseline the SLAM benchmark compares against.

``cv2.Odometry`` (OpenCV 5.x, ``OdometryType_RGB_DEPTH``: photometric + ICP terms, its default settings) is run
between consecutive frames. ``Odometry.compute(src, dst)`` returns ``Rt`` with ``Rt · p_src = p_dst`` (points of
the previous camera mapped into the current one), i.e. ``Rt = T_cur_prev``, so ``T_wc_cur = T_wc_prev · Rt⁻¹``.
A step that OpenCV reports as failed, or whose ``Rt`` is not a finite rigid transform, is replaced by the
constant-velocity prediction (:func:`blurbench.motion.predict_pose` from the last two poses and their timestamps)
and counted.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import cv2
import numpy as np

from ..color import linear_to_srgb8
from ..errors import BlurbenchError
from ..geometry import invert_T, nearest_rotation, rigid_problem
from ..motion import predict_pose
from .tracking import frame_arrays

log = logging.getLogger(__name__)


def _opencv_frame(rgb_linear: np.ndarray, depth_m: np.ndarray) -> "cv2.OdometryFrame":
    """An ``OdometryFrame`` from linear-light RGB ``[H, W, 3]`` (sRGB-encoded to 8-bit grey, as OpenCV expects
    camera images) and depth ``[H, W]`` float32 metres (0 = invalid)."""
    grey = cv2.cvtColor(linear_to_srgb8(rgb_linear), cv2.COLOR_RGB2GRAY)
    return cv2.OdometryFrame(np.ascontiguousarray(depth_m, dtype=np.float32), grey)


def _valid_rigid(Rt: Any) -> bool:
    """OpenCV's ``Rt`` is a finite ``[4, 4]`` rigid transform (:func:`blurbench.geometry.rigid_problem`)."""
    return Rt is not None and np.shape(Rt) == (4, 4) and rigid_problem(Rt) is None


def opencv_rgbd_odometry(seq: Any, width: int = 320, height: int = 240, max_frames: int | None = None,
                         stats: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Chain ``cv2.Odometry`` (RGB + depth) frame to frame over ``seq`` at ``width × height``.

    Frames are resized as in :func:`blurbench.slam.tracking.frame_arrays` (colour by area in linear light, depth
    without mixing invalid pixels). The trajectory starts at the first frame's ground-truth pose when it has one
    (identity otherwise). Returns ``(timestamps_s [N], T_wc [N, 4, 4] float64)``. ``stats`` (optional dict)
    receives ``frames``, ``failures`` (steps replaced by constant velocity) and ``seconds_per_frame``.
    """
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    if n == 0:
        raise BlurbenchError("opencv_rgbd_odometry: the sequence has no frames")
    if not seq[0].has_depth:
        raise BlurbenchError(f"opencv_rgbd_odometry: sequence {getattr(seq, 'name', '?')} has no depth; "
                             "cv2.Odometry RGB_DEPTH needs depth for every frame")
    ts = np.array([seq[i].timestamp_s for i in range(n)], dtype=np.float64)
    T = np.zeros((n, 4, 4))
    T[0] = seq[0].T_wc if seq[0].T_wc is not None else np.eye(4)
    t_start = time.perf_counter()
    rgb, d, K = frame_arrays(seq[0], width, height)
    settings = cv2.OdometrySettings()
    settings.setCameraMatrix(K.astype(np.float32))
    odo = cv2.Odometry(cv2.OdometryType_RGB_DEPTH, settings, cv2.OdometryAlgoType_COMMON)
    prev = _opencv_frame(rgb, d)
    failures = 0
    for i in range(1, n):
        rgb, d, _ = frame_arrays(seq[i], width, height)
        if d is None:
            raise BlurbenchError(f"opencv_rgbd_odometry: frame {i} of {getattr(seq, 'name', '?')} has no depth")
        cur = _opencv_frame(rgb, d)
        odo.prepareFrames(prev, cur)
        try:
            ok, Rt = odo.compute(prev, cur)
        except cv2.error as exc:  # OpenCV raises on degenerate systems in some builds
            log.debug("opencv_rgbd_odometry: frame %d: %s", i, exc)
            ok, Rt = False, None
        if ok and _valid_rigid(Rt):
            Rt = np.asarray(Rt, dtype=np.float64).copy()
            Rt[:3, :3] = nearest_rotation(Rt[:3, :3])
            T[i] = T[i - 1] @ invert_T(Rt)
        else:
            failures += 1
            T[i] = predict_pose(T[i - 2] if i >= 2 else None, T[i - 1], ts[i - 2] if i >= 2 else None, ts[i - 1],
                                ts[i])
        T[i, :3, :3] = nearest_rotation(T[i, :3, :3])  # keep the chained product exactly rigid
        prev = cur
    if failures:
        log.info("opencv_rgbd_odometry: %d of %d steps failed (constant velocity used)", failures, n - 1)
    if stats is not None:
        stats.update({"frames": n, "failures": failures,
                      "seconds_per_frame": (time.perf_counter() - t_start) / max(n - 1, 1)})
    return ts, T
