"""Blur-aware tracking (``blurbench.slam.exposure``): re-blurred references against the blur operator, and the
exposure estimate on an exactly rendered blurry frame of the demo scene."""

from __future__ import annotations

import numpy as np
import pytest

from blurbench.color import linear_to_srgb8, srgb8_to_linear
from blurbench.datasets import open_sequence
from blurbench.geometry import invert_T, se3_log
from blurbench.motion import exposure_relative_poses, twist_between
from blurbench.slam import exposure as EX
from blurbench.slam.tracking import TrackingConfig, prepare_frame, track


def test_exposure_relative_poses_are_symmetric_and_scale_with_the_fraction():
    xi = np.array([0.02, -0.01, 0.005, 0.01, 0.02, -0.03])
    Ts, Te = exposure_relative_poses(xi, 1.0)
    # start and end lie half a frame interval before and after, on the same screw motion
    assert np.allclose(se3_log(invert_T(Ts)), -0.5 * xi, atol=1e-12)
    assert np.allclose(se3_log(invert_T(Te)), 0.5 * xi, atol=1e-12)
    Ts2, _ = exposure_relative_poses(xi, 0.5)
    assert np.allclose(se3_log(invert_T(Ts2)), -0.25 * xi, atol=1e-12)
    assert np.allclose(twist_between(np.eye(4), invert_T(Te)), 0.5 * xi, atol=1e-12)


def test_reblur_candidates_match_the_blur_operator_of_each_exposure():
    import skimage.data
    import cv2

    img = cv2.resize(skimage.data.astronaut(), (160, 120), interpolation=cv2.INTER_AREA)
    depth = np.full((120, 160), 2.0, np.float32)
    depth[30:90, 50:110] = 1.2
    K = np.array([[130.0, 0, 79.5], [0, 130.0, 59.5], [0, 0, 1]])
    xi = np.array([0.03, 0.01, 0.0, 0.01, -0.04, 0.01])
    fr = (0.25, 0.5, 1.0)
    got = EX.reblur_candidates(img, depth, K, xi, fr)
    for f, g in zip(fr, got):
        Ts, Te = exposure_relative_poses(xi, f)
        ref = EX.reblur_reference(img, depth, K, Ts, Te, max_samples=41)
        assert g.shape == (120, 160, 3) and g.dtype == np.float32
        assert np.abs(g - ref).mean() < 3e-3  # the sub-path of the longest exposure vs its own sampling
    # longer exposures blur more (less Laplacian energy)
    energy = [np.var(np.diff(g.mean(-1), 2, axis=1)) for g in got]
    assert energy[0] > energy[1] > energy[2]


def test_blur_aware_tracking_finds_the_exposure_of_a_rendered_blurry_frame():
    seq = open_sequence("demo", width=160, height=120, num_frames=None, fps=10.0, start_s=4.0, supersample=1)
    K = seq.intrinsics.K
    i_ref, i_cur = 0, 2
    ref_rgb, ref_depth = seq[i_ref].rgb(), seq[i_ref].depth_m()
    T_cur = seq[i_cur].T_wc
    T_prev = seq[i_cur - 1].T_wc
    # the blurry frame: 15 exact renders over a whole-interval exposure (0.1 s), averaged in linear light
    t = seq[i_cur].timestamp_s + (np.arange(15) + 0.5) / 15 * 0.1 - 0.05
    subs = [seq.render_at(seq.pose_at(tk))[0] for tk in t]
    blurry = linear_to_srgb8(np.mean(subs, 0))
    cfg = TrackingConfig()
    ref = prepare_frame(ref_rgb, ref_depth, K, cfg.levels)
    cur = prepare_frame(blurry, seq[i_cur].depth_m(), K, cfg.levels)
    T_ref_cur_true = invert_T(seq[i_ref].T_wc) @ T_cur
    plain = track(ref, cur, T_ref_cur_true, cfg)
    T, res, f = EX.track_blur_aware(ref, ref_rgb, ref_depth, cur, K, plain.T_ref_cur, plain,
                                    twist_between(T_prev, T_cur), (0.25, 0.5, 0.75, 1.0), cfg)
    assert f >= 0.75  # the whole interval
    assert res.residual_scale["photometric"] < plain.residual_scale["photometric"]
    err = lambda A: np.linalg.norm((invert_T(T_ref_cur_true) @ A)[:3, 3])  # noqa: E731
    assert err(T) <= err(plain.T_ref_cur) + 5e-4
    # a sharp frame: no re-blurred reference fits better than the sharp one
    sharp = prepare_frame(seq[i_cur].rgb(), seq[i_cur].depth_m(), K, cfg.levels)
    p2 = track(ref, sharp, T_ref_cur_true, cfg)
    _, _, f2 = EX.track_blur_aware(ref, ref_rgb, ref_depth, sharp, K, p2.T_ref_cur, p2,
                                   twist_between(T_prev, T_cur), (0.25, 0.5, 0.75, 1.0), cfg)
    assert f2 <= 0.25
