"""The camera motion model, in one place: constant velocity between timestamped poses, the exposure around a frame,
and the instants (and sub-camera poses) that discretise an exposure.

Synthesis (:mod:`blurbench.synth`) and SLAM (:mod:`blurbench.slam`: the system's prediction, the tracker's odometry
chain, the front end's blur kernels, blur-aware tracking, the mapper's virtual sub-frames, the deblurrer's blur
field) all take their motion from here; this module sits below both (it imports only :mod:`blurbench.geometry` and
:mod:`blurbench.errors`).

**Time.** Every rate is per unit of time and every duration is in the same unit: seconds (timestamps, exposure
times) everywhere in the pipeline; the same formulas hold in camera frame periods (an exposure *fraction* of the
frame interval with a twist per frame). A frame's exposure is the window ``[t − E/2, t + E/2]`` centred on its
timestamp ``t``: its pose ``T_wc(t)`` is the mid-exposure pose (the sharp ground truth's), as in synthesis.

- :func:`frame_period_s` — the camera's frame period: the median step of the sequence's timestamps (what an exposure
  fraction is a fraction of, in synthesis and in SLAM alike, whatever stride SLAM processes the frames at);
- :func:`interval_s` — the time between two processed frames from their timestamps (a fallback when they are
  missing or not increasing);
- :func:`twist_between`, :func:`velocity` — the body twist ``log(T_a⁻¹ T_b)`` between two poses, and per second;
- :func:`predict_pose` — constant-velocity prediction at a new timestamp from the last two poses and their times;
- :func:`exposure_relative_poses`, :func:`exposure_poses` (:class:`ExposurePoses`) — the exposure start / end poses
  of a frame from a velocity and the exposure time;
- :func:`exposure_instants`, :func:`subframe_poses` — the instants (:data:`SUBFRAME_RULES`) and sub-camera poses
  that discretise an exposure.

**Two discretisations of an exposure**, both needed, one function (:func:`exposure_instants`) with a named rule:

- ``"midpoint"``: ``u_k = (k + ½)/N`` — the midpoint rule of the exposure integral, each instant standing for
  ``1/N`` of the exposure. Used wherever an image is *formed* as the average over the exposure: synthesis
  (:func:`blurbench.synth.pipeline.subframe_times`), the blur operator the deblurrer inverts
  (:func:`blurbench.slam.deblur.motion_blur_field`, :func:`~blurbench.slam.deblur.line_kernel`) and the re-blurred
  references of blur-aware tracking (:func:`blurbench.slam.exposure.reblur_candidates`) — so the operator SLAM
  deblurs with is the discretisation the synthetic data was made with.
- ``"endpoints"``: ``u_k = k/(N − 1)`` (``linspace(0, 1, N)``; ``[0.5]`` for ``N = 1``) — virtual sub-frames in
  mapping (:class:`blurbench.slam.mapping.SubframeModel`, BRIEF §4 and the paper's fallback: ``N_sub`` virtual
  cameras *between the exposure start and end poses*, the first and the last on them, with ``N_sub = 3``), and the
  finely sampled path whose image length synthesis reports (``blur_path_*_px``: a path from its start to its end).

Poses: ``T_wc`` camera-to-world ``[4, 4]`` float64; ``T_a_b`` maps frame-b points into frame a. Twists ``[6] = (ρ, ω)``
in the body frame (translation part first), as :func:`blurbench.geometry.se3_exp`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .errors import ConfigError
from .geometry import check_rigid, extrapolate_pose, interpolate_pose, invert_T, se3_exp, se3_log

SUBFRAME_RULES = ("midpoint", "endpoints")
"""How :func:`exposure_instants` places ``N`` instants in an exposure (module docstring: which is used where)."""

DEFAULT_FRAME_PERIOD_S = 1.0 / 30.0
"""Frame period assumed when a sequence's timestamps cannot give one (fewer than two frames): 30 Hz."""


# ----------------------------------------------------------------------------------------------------------------
# time


def frame_period_s(timestamps_s: np.ndarray, default_s: float = DEFAULT_FRAME_PERIOD_S) -> float:
    """The camera's frame period (s): the median of the positive steps between consecutive ``timestamps_s [N]``
    (robust to dropped frames and jitter), ``default_s`` with fewer than two usable timestamps."""
    ts = np.asarray(timestamps_s, dtype=np.float64).ravel()
    d = np.diff(ts[np.isfinite(ts)])
    d = d[d > 0]
    return float(np.median(d)) if d.size else float(default_s)


def interval_s(t_from: float | None, t_to: float | None, fallback_s: float) -> float:
    """Seconds from ``t_from`` to ``t_to``; ``fallback_s`` when either is missing or not finite, or ``t_to`` is not
    after ``t_from`` (repeated timestamps: the time is unknown, not zero)."""
    if t_from is None or t_to is None:
        return float(fallback_s)
    dt = float(t_to) - float(t_from)
    return dt if math.isfinite(dt) and dt > 0 else float(fallback_s)


# ----------------------------------------------------------------------------------------------------------------
# velocity and constant-velocity prediction


def twist_between(T_wc_a: np.ndarray, T_wc_b: np.ndarray) -> np.ndarray:
    """Body twist ``log(T_a⁻¹ T_b)`` ``[6]`` (ρ, ω): the camera's motion from pose ``a`` to pose ``b``."""
    return se3_log(invert_T(np.asarray(T_wc_a, np.float64)) @ np.asarray(T_wc_b, np.float64))


def velocity(T_wc_prev: np.ndarray, T_wc_cur: np.ndarray, dt_s: float) -> np.ndarray:
    """Constant body velocity ``[6]`` (ρ m/s, ω rad/s) that carries ``T_wc_prev`` to ``T_wc_cur`` in ``dt_s``
    seconds (> 0)."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"velocity: the time between the poses must be > 0 s, got {dt_s}")
    return twist_between(T_wc_prev, T_wc_cur) / float(dt_s)


def predict_pose(T_wc_prev2: np.ndarray | None, T_wc_prev1: np.ndarray, t_prev2: float | None = None,
                 t_prev1: float | None = None, t_new: float | None = None) -> np.ndarray:
    """Constant-velocity prediction of the pose at ``t_new`` (BRIEF §3, paper Algorithm 1).

    With ``T0 = T_wc_prev2`` at ``t_prev2`` and ``T1 = T_wc_prev1`` at ``t_prev1``, the body velocity
    ``log(T0⁻¹ T1) / (t1 − t0)`` is continued for ``t_new − t1``: ``T1 · exp((t_new − t1)/(t1 − t0) · log(T0⁻¹ T1))``
    — screw motion (rotation along the SO(3) geodesic, as SLERP, translation coupled), independent of where the
    world origin is. For evenly spaced frames that is ``T1 · T0⁻¹ · T1``, the world-frame velocity ``(T1 T0⁻¹)``
    applied to ``T1``; Algorithm 1 typesets ``T_{t−1} · (T_{t−1} · T_{t−2}⁻¹)``, a product that depends on the
    world origin, so the invariant form is used.

    Fallbacks: no earlier pose (``T_wc_prev2`` None): ``T_wc_prev1`` (no motion known). Timestamps missing, not
    finite or not increasing (``t_prev1 ≤ t_prev2``): the new frame is taken one interval after the last, as the
    last is after the one before (evenly spaced frames).
    """
    T1 = check_rigid(T_wc_prev1, "predict_pose: T_wc_prev1")
    if T_wc_prev2 is None:
        return T1
    T0 = check_rigid(T_wc_prev2, "predict_pose: T_wc_prev2")
    steps = 1.0
    if t_prev2 is not None and t_prev1 is not None and t_new is not None:
        d01, d1n = float(t_prev1) - float(t_prev2), float(t_new) - float(t_prev1)
        if math.isfinite(d01) and math.isfinite(d1n) and d01 > 0:
            steps = d1n / d01
    return extrapolate_pose(T0, T1, 1.0 + steps)


# ----------------------------------------------------------------------------------------------------------------
# the exposure


class ExposurePoses(NamedTuple):
    """The exposure of one frame: ``T_wc_start``, ``T_wc_mid``, ``T_wc_end`` (camera-to-world ``[4, 4]``) and the
    relative poses the blur field takes, ``T_c_start_c_mid = T_wc_start⁻¹ T_wc_mid`` and ``T_c_end_c_mid``."""

    T_wc_start: np.ndarray
    T_wc_mid: np.ndarray
    T_wc_end: np.ndarray
    T_c_start_c_mid: np.ndarray
    T_c_end_c_mid: np.ndarray


def exposure_relative_poses(velocity: np.ndarray, exposure: float) -> tuple[np.ndarray, np.ndarray]:
    """``(T_c_start_c_mid, T_c_end_c_mid)`` of an exposure lasting ``exposure`` centred on the frame, the camera moving
    with the constant body twist ``velocity [6]`` (ρ, ω) per unit of time: ``T_mid_start = exp(−E/2 · ξ)``,
    ``T_mid_end = exp(+E/2 · ξ)``. Units: a velocity per second with an exposure in seconds, or a twist per frame
    period with an exposure fraction of it."""
    xi = np.asarray(velocity, dtype=np.float64)
    if xi.shape != (6,) or not np.all(np.isfinite(xi)):
        raise ConfigError(f"exposure_relative_poses: the velocity must be a finite [6] twist, got {xi!r}")
    e = float(exposure)
    if not (math.isfinite(e) and e >= 0):
        raise ConfigError(f"exposure_relative_poses: the exposure must be ≥ 0, got {exposure}")
    return invert_T(se3_exp(-0.5 * e * xi)), invert_T(se3_exp(0.5 * e * xi))


def exposure_poses(T_wc_mid: np.ndarray, T_wc_prev: np.ndarray, exposure: float, interval: float,
                   T_wc_next: np.ndarray | None = None, next_interval: float | None = None) -> ExposurePoses:
    """Exposure start / mid / end poses of a frame from its neighbours' poses and the real time between them.

    T_wc_mid: the frame's (mid-exposure) pose; T_wc_prev: the pose ``interval`` earlier (the previous *processed*
    frame: with a stride, dropped frames or uneven timestamps that is not one frame period); exposure: the exposure
    time. ``interval`` and ``exposure`` in one unit — seconds in the pipeline (``t_mid − t_prev`` from the timestamps,
    the exposure time), or frame periods. The body velocity ``ξ = log(T_prev⁻¹ T_mid) / interval`` is taken as
    constant over the exposure, centred on the frame: ``T_start = T_mid · exp(−E/2 · ξ)``, ``T_end = T_mid ·
    exp(+E/2 · ξ)``. With ``T_wc_next`` (``next_interval`` after the frame; available when the frame's neighbours are
    both known) the velocity is the central difference ``(log(T_prev⁻¹ T_mid) + log(T_mid⁻¹ T_next)) / (interval +
    next_interval)``, which follows a turning camera better than the backward one.
    """
    Tm = check_rigid(T_wc_mid, "exposure_poses: T_wc_mid")
    Tp = check_rigid(T_wc_prev, "exposure_poses: T_wc_prev")
    if not (math.isfinite(interval) and interval > 0):
        raise ConfigError(f"exposure_poses: interval must be > 0 (the time from the previous pose), got {interval}")
    xi = twist_between(Tp, Tm)
    if T_wc_next is None:
        xi = xi / float(interval)
    else:
        Tn = check_rigid(T_wc_next, "exposure_poses: T_wc_next")
        if next_interval is None or not (math.isfinite(next_interval) and next_interval > 0):
            raise ConfigError(f"exposure_poses: next_interval must be > 0 with T_wc_next, got {next_interval}")
        xi = (xi + twist_between(Tm, Tn)) / (float(interval) + float(next_interval))
    T_c_start_c_mid, T_c_end_c_mid = exposure_relative_poses(xi, exposure)
    return ExposurePoses(Tm @ invert_T(T_c_start_c_mid), Tm.copy(), Tm @ invert_T(T_c_end_c_mid), T_c_start_c_mid,
                         T_c_end_c_mid)


# ----------------------------------------------------------------------------------------------------------------
# discretising the exposure


def exposure_instants(n: int, rule: str = "midpoint") -> np.ndarray:
    """``[n]`` instants ``u`` in the exposure, 0 = start, 0.5 = mid-exposure, 1 = end, by ``rule``
    (:data:`SUBFRAME_RULES`): ``"midpoint"`` ``(k + ½)/n``; ``"endpoints"`` ``k/(n − 1)`` (``[0.5]`` for one).
    The module docstring says which is used where and why. An instant at ``t`` of a frame at ``t_mid`` exposed
    for ``E``: ``t = t_mid + (u − ½) · E``."""
    n = int(n)
    if n < 1:
        raise ConfigError(f"exposure_instants: need at least 1 instant, got {n}")
    if rule == "midpoint":
        return (np.arange(n) + 0.5) / n
    if rule == "endpoints":
        return np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
    raise ConfigError(f"exposure_instants: unknown rule {rule!r} (known: {', '.join(SUBFRAME_RULES)})")


def subframe_poses(T_c_start_c_mid: np.ndarray, T_c_end_c_mid: np.ndarray, n: int, rule: str = "midpoint"
                   ) -> np.ndarray:
    """``[n, 4, 4]`` float64 poses ``T_c_s_c_mid`` (points mid-exposure camera → sub-camera ``s``) of the sub-cameras
    at :func:`exposure_instants` ``(n, rule)``.

    The path runs start (u = 0) → mid (u = ½, the identity) → end (u = 1), each half interpolated with SLERP on
    rotation and linear translation (:func:`blurbench.geometry.interpolate_pose`), so it passes exactly through
    the mid-exposure pose even when the motion is not symmetric. Sub-camera poses in the world:
    ``T_wc_mid · T_c_s_c_mid⁻¹``.
    """
    T0 = check_rigid(T_c_start_c_mid, "subframe_poses: T_c_start_c_mid")
    T1 = check_rigid(T_c_end_c_mid, "subframe_poses: T_c_end_c_mid")
    eye = np.eye(4)
    u_all = exposure_instants(n, rule)
    out = np.empty((len(u_all), 4, 4))
    for s, u in enumerate(u_all):
        out[s] = eye if u == 0.5 else (interpolate_pose(T0, eye, 2 * u) if u < 0.5 else
                                       interpolate_pose(eye, T1, 2 * u - 1))
    return out
