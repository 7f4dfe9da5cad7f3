"""Dense RGB-D tracking (``blurbench.slam.tracking``) and the OpenCV baseline (``blurbench.slam.baseline``).

Known answers: exact demo renders at a known motion, a real 7-Scenes frame forward-warped by a known motion,
real 7-Scenes pairs against their ground truth, closed-form robust weights, analytic Jacobians against finite
differences, pyramid intrinsics against ``Intrinsics.scaled`` and a brute-force depth reduction.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from blurbench.datasets import open_sequence
from blurbench.datasets.base import Frame, Sequence
from blurbench.errors import BlurbenchError, ConfigError, DataFormatError
from blurbench.evaluation.trajectory_metrics import evaluate_trajectory
from blurbench.geometry import invert_T, make_T, rotation_angle_deg, rotation_exp
from blurbench.slam import tracking as tr
from blurbench.slam.baseline import opencv_rgbd_odometry
from blurbench.slam.tracking import (TrackingConfig, chain_odometry, downsample_depth, downsample_intensity,
                                     frame_arrays, prepare_frame, pyramid_intrinsics, resize_depth, robust_cost,
                                     robust_weights, track)
from blurbench.trajectory import Trajectory

W, H = 320, 240


def _motion(t_m, axis, angle_deg) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    return make_T(rotation_exp(np.deg2rad(angle_deg) * axis / np.linalg.norm(axis)), np.asarray(t_m, dtype=float))


KNOWN = _motion([0.02, -0.015, 0.015], [0.3, 0.8, 0.5], 2.0)  # ≈ 2.9 cm and 2°


def _err(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error in m, rotation error in degrees) of ``T_gt⁻¹ T_est``."""
    E = invert_T(T_gt) @ T_est
    return float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3])


@pytest.fixture(scope="module")
def demo_pair():
    """Exact demo renders at frame 0's pose and at that pose moved by ``KNOWN`` (T_ref_cur)."""
    seq = open_sequence("demo", num_frames=2)
    f = seq[0]
    rgb0, d0 = (x.copy() for x in seq.render_at(f.T_wc))
    rgb1, d1 = (x.copy() for x in seq.render_at(f.T_wc @ KNOWN))
    return rgb0, d0, rgb1, d1, f.intrinsics.K


@pytest.fixture(scope="module")
def kitchen(shared_data):
    p = shared_data / "7scenes_redkitchen"
    if not p.is_dir():
        pytest.skip(f"7-Scenes redkitchen not available: {p}")
    return open_sequence(str(p))


@pytest.fixture(scope="module")
def kitchen_frames(kitchen):
    """Prepared 320x240 frames 0, 5, 100, 105, 200, 205, 300 of redkitchen (arrays and TrackFrames)."""
    arrays = {i: frame_arrays(kitchen[i], W, H) for i in (0, 5, 100, 105, 200, 205, 300)}
    return arrays, {i: prepare_frame(*a, 3) for i, a in arrays.items()}


# ---------------------------------------------------------------------------------------------------------------
# known motions


def test_demo_exact_known_motion(demo_pair):
    rgb0, d0, rgb1, d1, K = demo_pair
    res = track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3))
    et, er = _err(res.T_ref_cur, KNOWN)
    assert et < 1e-3 and er < 0.05, (et, er)
    assert res.ok and res.converged and res.reason == ""
    assert res.inlier_ratio > 0.95 and res.valid_ratio > 0.8
    # the reverse direction is the inverse motion
    back = track(prepare_frame(rgb1, d1, K, 3), prepare_frame(rgb0, d0, K, 3))
    et, er = _err(back.T_ref_cur, invert_T(KNOWN))
    assert et < 1e-3 and er < 0.05, (et, er)


def test_7scenes_forward_warped_known_motion(kitchen_frames):
    from blurbench.synth.warp import forward_warp

    arrays, frames = kitchen_frames
    rgb, d, K = arrays[0]
    Kt = torch.as_tensor(K)
    rgb1, d1, valid = forward_warp(torch.from_numpy(rgb), torch.from_numpy(d), Kt, Kt,
                                   torch.from_numpy(invert_T(KNOWN)))  # T_cur_ref
    assert 0.6 < float(valid.float().mean()) < 0.95  # real holes: disocclusions and invalid Kinect depth
    res = track(frames[0], prepare_frame(rgb1.numpy(), d1.numpy(), K, 3))
    et, er = _err(res.T_ref_cur, KNOWN)
    assert et < 1e-3 and er < 0.05, (et, er)
    assert res.ok


@pytest.mark.parametrize("pair", [(100, 105), (200, 205), (0, 5)])
def test_real_pair_against_ground_truth(kitchen, kitchen_frames, pair):
    """Bound: 7-Scenes ground truth is KinectFusion's, whose frame-to-frame poses jitter by ~2 mm (consecutive
    ground-truth steps reverse direction at 30 Hz), and colour and depth come from two unregistered cameras,
    which biases any RGB-D alignment by a few mm and a few tenths of a degree (cv2.Odometry is off by
    12 mm / 0.70° on 100->105, we measured 9 mm / 0.63°); 1.5 cm / 1° over 5 frames leaves room for both."""
    i, j = pair
    _, frames = kitchen_frames
    gt = invert_T(kitchen[i].T_wc) @ kitchen[j].T_wc
    res = track(frames[i], frames[j])
    et, er = _err(res.T_ref_cur, gt)
    et0, er0 = _err(np.eye(4), gt)
    assert res.ok, res.reason
    assert et < 0.015 and er < 1.0, (et, er)
    if et0 > 0.02:  # a pair with real motion: far better than standing still
        assert et < 0.3 * et0 and er < 0.5 * er0, (et, er, et0, er0)


def test_frame_to_model_reference_with_empty_map(demo_pair):
    """A rendered reference whose depth is 0 where the map is empty (here the left 40 % and a hole)."""
    rgb0, d0, rgb1, d1, K = demo_pair
    d_model = d0.copy()
    d_model[:, : int(0.4 * W)] = 0.0
    d_model[100:160, 200:280] = 0.0
    rgb_model = rgb0.copy()
    rgb_model[d_model == 0] = 0.0  # the renderer's background
    res = track(prepare_frame(rgb_model, d_model, K, 3), prepare_frame(rgb1, d1, K, 3))
    et, er = _err(res.T_ref_cur, KNOWN)
    assert et < 1e-3 and er < 0.05, (et, er)
    assert res.ok


def test_photometric_only_without_current_depth(demo_pair):
    rgb0, d0, rgb1, _, K = demo_pair
    res = track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, None, K, 3))
    et, er = _err(res.T_ref_cur, KNOWN)
    assert et < 2e-3 and er < 0.05, (et, er)
    assert np.isnan(res.residual_rms["depth"][0])


def test_student_t_kernel_and_no_affine(demo_pair):
    rgb0, d0, rgb1, d1, K = demo_pair
    a, b = prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3)
    # Student-t's redescending weights converge more slowly on the coarsest level: 30 iterations there (the
    # default 20 stop it 2 mm short on this 2.9 cm motion; it has converged by 30)
    for cfg in (TrackingConfig(kernel="student_t", iterations=(10, 15, 30)), TrackingConfig(affine_brightness=False)):
        et, er = _err(track(a, b, cfg=cfg).T_ref_cur, KNOWN)
        assert et < 1e-3 and er < 0.05, (cfg, et, er)


def test_affine_brightness_recovered(demo_pair):
    """The current image made darker by 0.7 in linear light: tracked in linear intensity the affine model is
    exact (a = 0.7, b = 0, up to the renders' resampling differences); in sRGB-encoded intensity it is an approximation (a gain near 0.7^(1/2.4) ≈ 0.86
    with a small offset) and the pose must still be exact."""
    rgb0, d0, rgb1, d1, K = demo_pair
    res = track(prepare_frame(rgb0, d0, K, 3, encoding="linear"), prepare_frame(rgb1 * 0.7, d1, K, 3, encoding="linear"))
    et, er = _err(res.T_ref_cur, KNOWN)
    assert et < 1e-3 and er < 0.05, (et, er)
    a, b = res.affine
    # a and b are correlated (the image mean is ~0.15); the predicted brightness over the image's range is exact
    lo, hi = np.quantile(rgb0 @ np.array(tr.LUMA_WEIGHTS), [0.1, 0.9])
    for y in np.linspace(lo, hi, 5):
        assert abs(a * y + b - 0.7 * y) < 0.005, (res.affine, y)
    res = track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1 * 0.7, d1, K, 3))
    et, er = _err(res.T_ref_cur, KNOWN)
    assert et < 1e-3 and er < 0.05, (et, er)
    assert 0.75 < res.affine[0] < 0.9 and res.ok
    off = track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1 * 0.7, d1, K, 3),
                cfg=TrackingConfig(affine_brightness=False))
    assert off.residual_rms["photometric"][0] > 2 * res.residual_rms["photometric"][0]


# ---------------------------------------------------------------------------------------------------------------
# failure detection and basin


def test_unrelated_images_fail(kitchen_frames):
    arrays, frames = kitchen_frames
    far = track(frames[0], frames[300])  # 52 cm and 18° away, a different part of the kitchen
    assert not far.ok and "inlier ratio" in far.reason
    rgb, d, K = arrays[5]
    perm = np.random.default_rng(0).permutation(W * H)
    shuffled = prepare_frame(rgb.reshape(-1, 3)[perm].reshape(rgb.shape), d.reshape(-1)[perm].reshape(d.shape), K, 3)
    res = track(frames[0], shuffled)
    assert not res.ok and res.reason
    assert track(frames[0], frames[5]).ok  # the same reference against its real neighbour is fine


def test_large_initial_error_recovers(kitchen, kitchen_frames):
    _, frames = kitchen_frames
    gt = invert_T(kitchen[100].T_wc) @ kitchen[105].T_wc
    ref = track(frames[100], frames[105])
    for bad in (_motion([0.08, 0.0, 0.0], [0, 1, 0], 5.0), _motion([0.0, 0.05, 0.05], [1, 0, 0], 8.0)):
        init = gt @ bad
        res = track(frames[100], frames[105], init)
        assert res.ok, res.reason
        et, er = _err(res.T_ref_cur, ref.T_ref_cur)  # the same solution as from the identity
        assert et < 1e-3 and er < 0.05, (et, er)
        assert _err(res.T_ref_cur, gt)[0] < 0.015


def test_single_level_has_a_small_basin(demo_pair):
    """Coarse-to-fine matters: the finest level alone does not recover a 2° rotation to the same accuracy."""
    rgb0, d0, rgb1, d1, K = demo_pair
    a, b = prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3)
    et1, _ = _err(track(a, b, cfg=TrackingConfig(levels=1)).T_ref_cur, KNOWN)
    et3, _ = _err(track(a, b).T_ref_cur, KNOWN)
    assert et3 < 1e-3 < et1


# ---------------------------------------------------------------------------------------------------------------
# components


def test_huber_and_student_t_weights_closed_form():
    x = torch.linspace(-6, 6, 1201, dtype=torch.float64)
    k = 1.345
    w = robust_weights(x, "huber", k)
    expected = torch.where(x.abs() <= k, torch.ones_like(x), k / x.abs())
    assert torch.allclose(w, expected)
    nu = 5.0
    assert torch.allclose(robust_weights(x, "student_t", nu=nu), (nu + 1) / (nu + x * x))
    # IRLS weights are ρ'(x) / x for both kernels (autograd of the costs)
    for kernel in ("huber", "student_t"):
        xx = x.clone().requires_grad_(True)
        robust_cost(xx, kernel, k, nu).sum().backward()
        nz = x.abs() > 1e-3
        assert torch.allclose((xx.grad / x)[nz], robust_weights(x, kernel, k, nu)[nz], atol=1e-9)
    # Huber cost is continuous at the threshold and quadratic inside
    c = robust_cost(torch.tensor([k - 1e-9, k + 1e-9, 0.5], dtype=torch.float64), "huber", k)
    assert abs(float(c[0] - c[1])) < 1e-8 and abs(float(c[2]) - 0.125) < 1e-12
    with pytest.raises(ConfigError):
        robust_weights(x, "cauchy")


def test_robust_scale_mad():
    r = torch.from_numpy(np.random.default_rng(1).normal(0.0, 0.02, 200000))
    assert abs(tr.robust_scale(r, 1e-6) - 0.02) < 5e-4
    assert tr.robust_scale(torch.zeros(10), 1e-3) == 1e-3


def test_pyramid_intrinsics_match_dataset_scaling():
    from blurbench.datasets.base import Intrinsics

    k = Intrinsics(640, 480, 585.0, 580.0, 319.5, 241.25)
    for lvl in range(4):
        s = 2 ** lvl
        assert np.allclose(pyramid_intrinsics(k.K, lvl), k.scaled(640 // s, 480 // s).K)
    K1 = pyramid_intrinsics(k.K, 1)
    assert K1[0, 0] == 292.5 and K1[0, 2] == (319.5 + 0.5) / 2 - 0.5
    # a 3D point projects to the centre of the 2x2 block it covers: u1 = (u0 + 0.5) / 2 - 0.5
    X = np.array([0.3, -0.2, 2.0])
    p0 = k.K @ X / X[2]
    p1 = K1 @ X / X[2]
    assert np.allclose(p1[:2], (p0[:2] + 0.5) / 2 - 0.5)


def test_intensity_pyramid_matches_opencv_area():
    import cv2

    img = np.random.default_rng(2).random((61, 80)).astype(np.float32)
    ours = downsample_intensity(torch.from_numpy(img)).numpy()
    ref = cv2.resize(img[:60], (40, 30), interpolation=cv2.INTER_AREA)
    assert np.allclose(ours, ref, atol=1e-6)


def _depth_block_reference(d: np.ndarray, spread: float) -> np.ndarray:
    h, w = d.shape[0] // 2, d.shape[1] // 2
    out = np.zeros((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            v = [float(d[2 * y + dy, 2 * x + dx]) for dy in (0, 1) for dx in (0, 1)]
            v = [a for a in v if a > 0]
            if v and max(v) - min(v) <= spread * (sum(v) / len(v)):
                out[y, x] = sum(v) / len(v)
    return out


def test_depth_downsampling_ignores_invalid_pixels():
    d = torch.tensor([[1.0, 0.0, 2.0, 2.0, 0.0, 0.0],
                      [0.0, 0.0, 2.0, 0.0, 0.0, 0.0],
                      [1.0, 1.02, 1.0, 3.0, 4.0, 4.0],
                      [1.01, 0.99, 1.0, 3.0, 0.0, 4.0]])
    out = downsample_depth(d)
    expected = torch.tensor([[1.0, 2.0, 0.0],  # a lone valid pixel keeps its value; none valid stays 0
                             [(1.0 + 1.02 + 1.01 + 0.99) / 4, 0.0, 4.0]])  # 1 vs 3: a depth edge -> invalid
    assert torch.allclose(out, expected)
    rng = np.random.default_rng(3)
    dd = rng.uniform(0.5, 4.0, (48, 64)).astype(np.float32)
    dd[rng.random(dd.shape) < 0.3] = 0.0
    dd[10:20] = 2.0 + 0.01 * rng.random((10, 64))  # smooth rows: valid blocks
    assert np.allclose(downsample_depth(torch.from_numpy(dd)).numpy(), _depth_block_reference(dd, 0.1), atol=1e-6)
    # resize_depth on a real-size map: never mixes 0 into a valid value
    big = np.full((480, 640), 2.0, np.float32)
    big[::2, ::2] = 0.0
    small = resize_depth(big, 320, 240)
    assert small.shape == (240, 320) and np.allclose(small, 2.0)


def test_prepare_frame_pyramid_and_invalid_depth(demo_pair):
    rgb0, d0, _, _, K = demo_pair
    d = d0.copy()
    d[50:60, 50:60] = 0.0
    d[0, 0] = np.nan
    f = prepare_frame(rgb0, d, K, 3)
    assert [g.shape for g in f.gray] == [(240, 320), (120, 160), (60, 80)]
    assert all(g.dtype == torch.float32 and float(g.min()) >= 0 and float(g.max()) <= 1 for g in f.gray)
    assert float(f.depth[0][0, 0]) == 0.0  # NaN -> invalid
    assert bool((f.depth[1][25:30, 25:30] == 0).all())  # the hole survives the reduction
    assert np.allclose(f.K[2], pyramid_intrinsics(K, 2))
    # sRGB-encoded luminance of the linear input
    Y = rgb0 @ np.array(tr.LUMA_WEIGHTS, dtype=np.float32)
    from blurbench.color import linear_to_srgb

    assert np.allclose(f.gray[0].numpy(), linear_to_srgb(Y), atol=1e-5)
    # uint8 input is decoded as sRGB: the same frame from its 8-bit codes gives the same intensity to 8-bit accuracy
    from blurbench.color import linear_to_srgb8

    f8 = prepare_frame(linear_to_srgb8(rgb0), d0, K, 1)
    assert float((f8.gray[0] - f.gray[0]).abs().mean()) < 2.0 / 255
    with pytest.raises(DataFormatError):
        prepare_frame(rgb0, d0[:-1], K, 3)
    with pytest.raises(ConfigError):
        prepare_frame(rgb0, d0, K, 8)


def test_float64_matches_float32(demo_pair):
    rgb0, d0, rgb1, d1, K = demo_pair
    r32 = track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3))
    a64 = prepare_frame(rgb0.astype(np.float64), d0.astype(np.float64), K, 3, dtype=torch.float64)
    b64 = prepare_frame(rgb1.astype(np.float64), d1.astype(np.float64), K, 3, dtype=torch.float64)
    assert a64.gray[0].dtype == torch.float64
    r64 = track(a64, b64)
    et, er = _err(r64.T_ref_cur, r32.T_ref_cur)
    assert et < 1e-4 and er < 5e-3
    assert r64.T_ref_cur.dtype == np.float64 and r32.T_ref_cur.dtype == np.float64
    with pytest.raises(ConfigError):
        track(prepare_frame(rgb0, d0, K, 3), b64)


def test_analytic_jacobians_match_finite_differences():
    """On a linear intensity ramp and a slanted plane (inverse depth affine in the pixel coordinates, as it is
    on every plane) the central-difference gradients of the sampled channels are exact, so the analytic Jacobians
    must equal finite differences of the residuals."""
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    img = 0.2 + 0.002 * u + 0.001 * v
    depth = 1.0 / (0.5 + 0.001 * u - 0.0005 * v)  # a plane: inverse depth linear in pixels
    f = prepare_frame(img, depth, K, 1, dtype=torch.float64, encoding="linear")
    cfg = TrackingConfig(levels=1, max_pixels=10000, edge_margin_px=0)
    sel = tr._select_pixels(f, 0, cfg)
    M = _motion([0.01, -0.005, 0.02], [1, 2, 3], 0.5)
    ab = np.array([1.0, 0.0])
    e = tr._evaluate(sel, f, 0, M, ab, cfg, True)
    s = e.samples
    J_I = tr._pose_jac(tr._proj_grad(s[1], s[2], e.P, f.K[0]), e.P)
    m = e.m_I & e.m_D
    J_D = tr._pose_jac(tr._depth_residual_grad(e, m, f.K[0]), e.P[m])
    assert int(m.sum()) > 1000
    from blurbench.geometry import se3_exp

    for k in range(6):
        dv = np.zeros(6)
        dv[k] = 1e-6
        ep = tr._evaluate(sel, f, 0, se3_exp(dv) @ M, ab, cfg, True)
        en = tr._evaluate(sel, f, 0, se3_exp(-dv) @ M, ab, cfg, True)
        num_I = (ep.r_I - en.r_I) / 2e-6
        num_D = (ep.r_D - en.r_D) / 2e-6
        # bilinear sampling of a linear function is exact away from the (measure-zero) cell boundaries
        assert float(torch.median((num_I - J_I[:, k])[m].abs())) < 1e-6
        assert float(torch.median((num_D[m] - J_D[:, k]).abs())) < 1e-6


def test_information_matrix(demo_pair):
    rgb0, d0, rgb1, d1, K = demo_pair
    res = track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3))
    info = res.information
    assert info.shape == (6, 6) and np.allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() > 0
    # fewer pixels -> less information (the same scene, a quarter of the budget)
    few = track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3), cfg=TrackingConfig(max_pixels=1500))
    assert np.trace(few.information) < np.trace(info)


def test_config_and_input_errors(demo_pair):
    rgb0, d0, rgb1, d1, K = demo_pair
    with pytest.raises(ConfigError):
        TrackingConfig(kernel="cauchy")
    with pytest.raises(ConfigError):
        TrackingConfig(min_depth_m=2.0, max_depth_m=1.0)
    with pytest.raises(ConfigError):
        TrackingConfig(photometric_weight=0.0, depth_weight=0.0)
    a, b = prepare_frame(rgb0, d0, K, 2), prepare_frame(rgb1, d1, K, 2)
    with pytest.raises(ConfigError, match="levels"):
        track(a, b)  # default cfg wants 3 levels
    with pytest.raises(BlurbenchError, match="no depth"):
        track(prepare_frame(rgb0, None, K, 3), prepare_frame(rgb1, d1, K, 3))
    bad = np.eye(4)
    bad[:3, :3] *= 1.1
    with pytest.raises(ConfigError):
        track(prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3), bad)


def test_track_time_at_320x240(kitchen_frames):
    """Well under 0.3 s per call on one CPU core (median of 3; timings on this shared machine are noisy)."""
    _, frames = kitchen_frames
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            track(frames[100], frames[105])
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(torch_threads)
    assert float(np.median(times)) < 0.3, times


# ---------------------------------------------------------------------------------------------------------------
# chained odometry and the OpenCV baseline


# ATE bounds of odometry on ten exact demo renders (demo_sequence_10, 320x240). Measured: OpenCV RGB-D odometry
# 16.1 um, chain_odometry 6.7 um RMSE, bit-for-bit the same at 1 and 2 threads (no run-to-run spread). Bounds ~3x the
# measured values, rounded up: 50 um and 20 um, 1/95 and 1/240 of one pixel's footprint (4.8 mm at the scene's median
# depth of about 1.25 m, fx = 262.5 px), where the old 2 mm / 1 mm were half and a fifth of a pixel.
OPENCV_DEMO_ATE_BOUND_M = 5e-5
CHAIN_DEMO_ATE_BOUND_M = 2e-5


@pytest.fixture(scope="module")
def demo_sequence_10():
    """Ten demo frames rendered once and held in memory (a plain Sequence with exact depth and poses)."""
    seq = open_sequence("demo", num_frames=10)
    frames = []
    for f in seq:
        rgb, d = (x.copy() for x in seq.render_at(f.T_wc))
        frames.append(Frame(index=f.index, timestamp_s=f.timestamp_s, intrinsics=f.intrinsics, name=f.name,
                            linear_loader=(lambda a=rgb: a), depth_loader=(lambda a=d: a), T_wc=f.T_wc))
    return Sequence("demo10", "demo", frames)


def test_opencv_baseline_on_demo(demo_sequence_10):
    stats = {}
    ts, T = opencv_rgbd_odometry(demo_sequence_10, stats=stats)
    assert T.shape == (10, 4, 4) and np.allclose(T[0], demo_sequence_10[0].T_wc)
    ev = evaluate_trajectory(demo_sequence_10.trajectory(), Trajectory(ts, T), "se3")
    assert ev.ate["rmse"] < OPENCV_DEMO_ATE_BOUND_M, ev.ate["rmse"]  # measured 16.1 um
    assert stats["failures"] == 0 and stats["frames"] == 10


def test_chain_odometry_on_demo(demo_sequence_10):
    stats = {}
    ts, T = chain_odometry(demo_sequence_10, stats=stats)
    assert np.allclose(ts, demo_sequence_10.timestamps_s) and T.shape == (10, 4, 4)
    ev = evaluate_trajectory(demo_sequence_10.trajectory(), Trajectory(ts, T), "se3")
    assert ev.ate["rmse"] < CHAIN_DEMO_ATE_BOUND_M, ev.ate["rmse"]  # measured 6.7 um
    assert stats["failures"] == 0
    # every chained pose stays exactly rigid
    R = T[:, :3, :3]
    assert np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() < 1e-12


def test_chain_falls_back_to_constant_velocity(demo_sequence_10):
    """A frame whose image is replaced by noise fails and takes the constant-velocity pose."""
    frames = list(demo_sequence_10.frames)
    noise = np.random.default_rng(4).random((H, W, 3)).astype(np.float32)
    depth5 = frames[5].depth_m()
    import dataclasses

    frames[5] = dataclasses.replace(frames[5], linear_loader=lambda: noise,
                                    depth_loader=lambda: np.random.default_rng(5).permutation(depth5.ravel()).reshape(depth5.shape))
    seq = Sequence("demo10-noise", "demo", frames[:7])
    stats = {}
    ts, T = chain_odometry(seq, stats=stats)
    assert stats["failures"] >= 1 and stats["ok"][4] is False  # step 4 -> 5
    from blurbench.geometry import extrapolate_pose

    u = 1.0 + (ts[5] - ts[4]) / (ts[4] - ts[3])
    assert np.allclose(T[5], extrapolate_pose(T[3], T[4], u), atol=1e-9)


def test_depth_residual_is_exact_on_a_slanted_plane_at_the_true_motion():
    """The current depth is sampled as inverse depth, which is affine in the pixel coordinates on a plane, so at
    the true motion the depth residual of a strongly slanted plane vanishes (sampling depth itself leaves a
    curvature error of up to 0.017 mm here, a bias that does not average out)."""
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    n = np.array([0.6, -0.3, 1.0])
    n /= np.linalg.norm(n)
    d = 1.5  # plane n·X = d in the reference camera
    M = _motion([0.03, -0.01, 0.02], [0.2, 1.0, -0.4], 3.0)  # T_cur_ref
    n_c = M[:3, :3] @ n
    d_c = d + n_c @ M[:3, 3]
    depth_ref, depth_cur = d / (rays @ n), d_c / (rays @ n_c)
    img = 0.3 + 0.001 * u + 0.002 * v
    ref_f = prepare_frame(img, depth_ref, K, 1, dtype=torch.float64, encoding="linear")
    cur_f = prepare_frame(img, depth_cur, K, 1, dtype=torch.float64, encoding="linear")
    cfg = TrackingConfig(levels=1, max_pixels=20000)
    e = tr._evaluate(tr._select_pixels(ref_f, 0, cfg), cur_f, 0, M, np.array([1.0, 0.0]), cfg, True)
    assert int(e.m_D.sum()) > 5000
    assert float(e.r_D[e.m_D].abs().max()) < 1e-9
