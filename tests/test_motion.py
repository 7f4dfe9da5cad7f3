"""blurbench.motion: constant velocity between timestamped poses, exposure poses from the real time between frames,
and the two discretisations of an exposure — against closed forms on constant-velocity (constant body twist)
trajectories ``T(t) = T_a · exp(t · ξ)``."""

from __future__ import annotations

import numpy as np
import pytest

from blurbench.errors import ConfigError
from blurbench.geometry import invert_T, make_T, rotation_exp, se3_exp, se3_log
from blurbench.motion import (ExposurePoses, exposure_instants, exposure_poses, exposure_relative_poses,
                              frame_period_s, interval_s, predict_pose, subframe_poses, twist_between, velocity)

XI = np.array([0.45, -0.12, 0.2, 0.3, 0.9, -0.25])  # body twist per second (m/s, rad/s)
T_A = make_T(rotation_exp(np.array([0.3, -0.2, 1.0])), np.array([1.0, 2.0, 0.5]))


def pose(t: float) -> np.ndarray:
    """The camera on a constant-velocity trajectory at time ``t`` (s)."""
    return T_A @ se3_exp(t * XI)


def test_prediction_at_irregular_timestamps_is_the_analytic_pose():
    t0, t1 = 10.000, 10.031  # 31 ms, then 69 ms: a dropped frame, or a stride
    for t_new in (10.100, 10.064, 10.2):
        np.testing.assert_allclose(predict_pose(pose(t0), pose(t1), t0, t1, t_new), pose(t_new), atol=1e-10)
    # the old rule (one frame interval ahead, whatever the times) would be off by the 38 ms difference
    assert np.abs(predict_pose(pose(t0), pose(t1)) - pose(10.100)).max() > 0.01


def test_prediction_fallbacks_and_invariance():
    np.testing.assert_array_equal(predict_pose(None, pose(1.0)), pose(1.0))  # one pose: no motion known
    evenly = pose(1.2)  # missing or non-increasing times: evenly spaced frames (one interval ahead)
    np.testing.assert_allclose(predict_pose(pose(1.0), pose(1.1)), evenly, atol=1e-10)
    np.testing.assert_allclose(predict_pose(pose(1.0), pose(1.1), None, 1.1, 1.3), evenly, atol=1e-10)
    np.testing.assert_allclose(predict_pose(pose(1.0), pose(1.1), 1.1, 1.1, 1.3), evenly, atol=1e-10)
    np.testing.assert_allclose(predict_pose(pose(1.0), pose(1.1), 1.0, 1.1, float("nan")), evenly, atol=1e-10)
    # independent of the world frame: a change of origin on the left moves the prediction with it
    G = make_T(rotation_exp(np.array([0.0, 1.0, 0.4])), np.array([5.0, -3.0, 2.0]))
    np.testing.assert_allclose(predict_pose(G @ pose(0), G @ pose(0.05), 0, 0.05, 0.12), G @ pose(0.12), atol=1e-10)
    # the product as typeset in Algorithm 1, T1·T1·T0⁻¹, is not the same motion model
    assert np.abs(pose(1.1) @ pose(1.1) @ invert_T(pose(1.0)) - pose(1.2)).max() > 0.1


def test_velocity_and_time_helpers():
    np.testing.assert_allclose(velocity(pose(2.0), pose(2.04), 0.04), XI, atol=1e-10)
    np.testing.assert_allclose(twist_between(pose(2.0), pose(2.5)), 0.5 * XI, atol=1e-12)
    with pytest.raises(ConfigError, match="> 0"):
        velocity(pose(0), pose(1), 0.0)
    ts = 100.0 + np.cumsum([0, 0.033, 0.034, 0.033, 0.067, 0.033, 0.034])  # one dropped frame
    assert frame_period_s(ts) == pytest.approx(0.0335)
    assert frame_period_s([5.0]) == pytest.approx(1 / 30) and frame_period_s([1.0, 1.0, 1.1]) == pytest.approx(0.1)
    assert interval_s(1.0, 1.25, 0.1) == pytest.approx(0.25)
    assert interval_s(1.0, 1.0, 0.1) == 0.1 and interval_s(None, 1.0, 0.1) == 0.1


def test_exposure_poses_from_the_real_interval_lie_on_the_trajectory():
    t, E = 3.0, 0.016  # a 16 ms exposure centred on the frame
    ex = exposure_poses(pose(t), pose(t - 0.033), E, 0.033)
    assert isinstance(ex, ExposurePoses)
    np.testing.assert_allclose(ex.T_wc_start, pose(t - E / 2), atol=1e-10)
    np.testing.assert_allclose(ex.T_wc_end, pose(t + E / 2), atol=1e-10)
    np.testing.assert_allclose(ex.T_wc_mid, pose(t), atol=1e-12)
    np.testing.assert_allclose(ex.T_c_start_c_mid, invert_T(ex.T_wc_start) @ pose(t), atol=1e-10)
    np.testing.assert_allclose(ex.T_c_end_c_mid, invert_T(ex.T_wc_end) @ pose(t), atol=1e-10)
    # the previous processed frame 2 or 3 frame periods back (a stride, dropped frames): the same exposure
    for dt in (0.066, 0.1, 0.0123):
        np.testing.assert_allclose(exposure_poses(pose(t), pose(t - dt), E, dt).T_wc_end, pose(t + E / 2),
                                   atol=1e-10)
    # central difference over uneven intervals: the same on a constant velocity
    exc = exposure_poses(pose(t), pose(t - 0.05), E, 0.05, T_wc_next=pose(t + 0.02), next_interval=0.02)
    np.testing.assert_allclose(exc.T_wc_start, pose(t - E / 2), atol=1e-10)
    # units: a twist per frame period with an exposure fraction is the same model
    np.testing.assert_allclose(exposure_poses(pose(t), pose(t - 0.033), 0.5, 1.0).T_wc_end, pose(t + 0.033 / 4),
                               atol=1e-10)
    np.testing.assert_allclose(exposure_poses(pose(t), pose(t - 1), 0.0, 1.0).T_c_start_c_mid, np.eye(4),
                               atol=1e-12)
    Ts, Te = exposure_relative_poses(XI, 0.5)
    np.testing.assert_allclose(se3_log(invert_T(Ts)), -0.25 * XI, atol=1e-12)
    np.testing.assert_allclose(se3_log(invert_T(Te)), 0.25 * XI, atol=1e-12)


def test_exposure_poses_reject_bad_inputs_naming_them():
    bad = pose(1.0)
    bad[1, 3] = np.nan
    with pytest.raises(ConfigError, match=r"exposure_poses: T_wc_prev is not a rigid transform: non-finite"):
        exposure_poses(pose(1.1), bad, 0.01, 0.1)
    with pytest.raises(ConfigError, match=r"predict_pose: T_wc_prev1 .*NaN"):
        predict_pose(pose(1.0), bad, 1.0, 1.1, 1.2)
    with pytest.raises(ConfigError, match="interval must be > 0"):
        exposure_poses(pose(1.1), pose(1.0), 0.01, 0.0)
    with pytest.raises(ConfigError, match="next_interval"):
        exposure_poses(pose(1.1), pose(1.0), 0.01, 0.1, T_wc_next=pose(1.2))
    with pytest.raises(ConfigError, match="exposure must be"):
        exposure_poses(pose(1.1), pose(1.0), -0.01, 0.1)


def test_the_two_exposure_discretisations():
    np.testing.assert_array_equal(exposure_instants(4), [0.125, 0.375, 0.625, 0.875])
    np.testing.assert_array_equal(exposure_instants(3, "endpoints"), [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(exposure_instants(1, "endpoints"), [0.5])
    np.testing.assert_array_equal(exposure_instants(1), [0.5])
    with pytest.raises(ConfigError, match="unknown rule"):
        exposure_instants(3, "trapezoid")
    with pytest.raises(ConfigError, match="at least 1"):
        exposure_instants(0)
    # sub-camera poses: on the constant-velocity path, through the mid-exposure pose, ends on the exposure's ends
    E = 0.02
    Ts, Te = exposure_relative_poses(XI, E)
    for rule in ("midpoint", "endpoints"):
        sub = subframe_poses(Ts, Te, 5, rule)
        assert sub.shape == (5, 4, 4)
        np.testing.assert_array_equal(sub[2], np.eye(4))
        for T_c_s_c_mid, u in zip(sub, exposure_instants(5, rule)):
            # SLERP + lerp on each half is the screw motion to second order in the (small) exposure motion
            np.testing.assert_allclose(T_c_s_c_mid, invert_T(se3_exp((u - 0.5) * E * XI)), atol=1e-5)
    ends = subframe_poses(Ts, Te, 3, "endpoints")
    np.testing.assert_array_equal(ends[0], Ts)
    np.testing.assert_array_equal(ends[2], Te)
