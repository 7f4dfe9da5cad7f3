"""The Gaussian map (growth, deformation, PLY) and the mapper, on known answers and the demo scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blurbench.geometry import invert_T, make_T, rotation_exp
from blurbench.slam.gaussians import GaussianMap, GrowthConfig, read_gaussian_ply, quat_multiply_wxyz
from blurbench.slam.mapping import Keyframe, Mapper, MappingConfig, SharpFrameModel, SubframeModel


def _plane_frame(W=64, H=48, z=2.0):
    f = 50.0
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    depth = torch.full((H, W), z)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    rgb = torch.stack([xx / W, yy / H, 0.5 + 0 * xx], -1).float()
    return rgb, depth, K


def test_seeding_back_projects_onto_the_depth():
    rgb, depth, K = _plane_frame()
    T_wc = make_T(rotation_exp(np.array([0.1, -0.2, 0.05])), np.array([0.3, -0.1, 1.0]))
    m = GaussianMap()
    n = m.add_from_rgbd(rgb, depth, K, torch.as_tensor(T_wc), 0, None, GrowthConfig(stride=4, scale_factor=1.0))
    assert n == (48 // 4) * (64 // 4) == len(m)
    # every Gaussian lies at depth 2 in the camera and projects onto its seeding pixel centre
    p_c = (m.means.double() - torch.as_tensor(T_wc[:3, 3])) @ torch.as_tensor(T_wc[:3, :3])
    assert torch.allclose(p_c[:, 2], torch.full((n,), 2.0, dtype=torch.float64), atol=1e-5)
    u = K[0, 0] * p_c[:, 0] / p_c[:, 2] + K[0, 2]
    off = (u - 2) / 4
    assert torch.allclose(off, off.round(), atol=1e-4)
    # the scale is the footprint of a 4x4 block at 2 m (scale_factor 1), and scales with scale_factor
    assert torch.allclose(m.log_scales.exp(), torch.full((n, 3), 4 * 2.0 / 50.0), rtol=1e-5)
    m2 = GaussianMap()
    m2.add_from_rgbd(rgb, depth, K, torch.as_tensor(T_wc), 0, None, GrowthConfig(stride=4, scale_factor=0.6))
    assert torch.allclose(m2.log_scales.exp(), 0.6 * m.log_scales.exp(), rtol=1e-5)


def test_seed_mask_only_where_the_map_is_empty_or_behind():
    m = GaussianMap()
    rgb, depth, K = _plane_frame()
    m.add_from_rgbd(rgb, depth, K, torch.eye(4), 0, None, GrowthConfig(stride=8))
    alpha = torch.ones_like(depth)
    alpha[:, :10] = 0.2
    rendered = torch.full_like(depth, 2.0)
    obs = depth.clone()
    obs[:5, 30:] = 1.0  # something new in front
    mask = m.seed_mask(obs, alpha, rendered, GrowthConfig())
    assert mask[:, :10].all() and mask[:5, 30:].all()
    assert not mask[10:, 10:].any()


def test_pose_correction_moves_anchored_gaussians_rigidly():
    rgb, depth, K = _plane_frame()
    m = GaussianMap()
    m.add_from_rgbd(rgb, depth, K, torch.eye(4), 0, None, GrowthConfig(stride=8))
    m.add_from_rgbd(rgb, depth, K, torch.as_tensor(make_T(np.eye(3), np.array([5.0, 0, 0]))), 1, None,
                    GrowthConfig(stride=8))
    m.quats[:] = torch.tensor([0.9, 0.1, -0.3, 0.2])
    before = m.means.clone()
    C = make_T(rotation_exp(np.array([0.0, 0.3, 0.1])), np.array([0.2, 0.0, -0.1]))
    assert m.apply_pose_corrections({1: C}) == int((m.anchor == 1).sum())
    a0, a1 = m.anchor == 0, m.anchor == 1
    assert torch.equal(m.means[a0], before[a0])
    Ct = torch.as_tensor(C, dtype=torch.float32)
    assert torch.allclose(m.means[a1], before[a1] @ Ct[:3, :3].T + Ct[:3, 3], atol=1e-5)
    # rotation composes: R(q') = C_R R(q)
    from blurbench.raster.reference import quat_to_rotmat_wxyz

    R_new = quat_to_rotmat_wxyz(m.quats[a1][:1])[0]
    R_old = quat_to_rotmat_wxyz(torch.tensor([[0.9, 0.1, -0.3, 0.2]]))[0]
    assert torch.allclose(R_new, Ct[:3, :3] @ R_old, atol=1e-5)


def test_quaternion_product_matches_rotation_product():
    from blurbench.raster.reference import quat_to_rotmat_wxyz

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(5, 4, generator=g), torch.randn(5, 4, generator=g)
    a, b = a / a.norm(dim=1, keepdim=True), b / b.norm(dim=1, keepdim=True)
    assert torch.allclose(quat_to_rotmat_wxyz(quat_multiply_wxyz(a, b)),
                          quat_to_rotmat_wxyz(a) @ quat_to_rotmat_wxyz(b), atol=1e-5)


def test_ply_round_trip_and_layout(tmp_path):
    rgb, depth, K = _plane_frame()
    m = GaussianMap()
    m.add_from_rgbd(rgb, depth, K, torch.eye(4), 0, None, GrowthConfig(stride=8))
    m.write_ply(tmp_path / "map.ply")
    raw = (tmp_path / "map.ply").read_bytes()
    header = raw[: raw.index(b"end_header")].decode()
    assert f"element vertex {len(m)}" in header
    for p in ("f_dc_0", "f_rest_44", "opacity", "scale_2", "rot_3"):
        assert f"property float {p}" in header
    back = read_gaussian_ply(tmp_path / "map.ply")
    assert np.allclose(back["means"], m.means.numpy(), atol=1e-6)
    assert np.allclose(back["colors"], m.colors.numpy(), atol=1e-5)
    assert np.allclose(back["log_scales"], m.log_scales.numpy())
    (tmp_path / "bad.ply").write_bytes(raw[:-7])
    from blurbench.errors import DataFormatError

    with pytest.raises(DataFormatError):
        read_gaussian_ply(tmp_path / "bad.ply")


def _demo_keyframe(seq, i, kf_id, W, H):
    fr = seq[i]
    rgb = torch.as_tensor(fr.rgb()).float() / 255
    return Keyframe(kf_id=kf_id, frame_index=i, timestamp_s=fr.timestamp_s, T_wc=fr.T_wc.copy(), target_rgb=rgb,
                    depth_m=torch.as_tensor(fr.depth_m()), frame_class="sharp", model=SharpFrameModel())


# Keyframe pose refinement through the map (MappingConfig.optimize_poses), 40 iterations on two exact demo keyframes
# at 80x60, starting at the true pose: refined, keyframe 1 moved 8.4-8.6 mm (0.15-0.17 deg), measured over torch
# threads 1 / 2 and mapper seeds 0-2 (spread +-2 %). Kept within 1.5x the largest measured move: 13 mm, two thirds of
# the footprint of one pixel (19 mm at the scene's median depth of 1.25 m, fx = 65.6 px), so refinement that really
# wanders off fails. At least 1 mm, two Adam steps of lr_pose = 5e-4 (of the 20 it takes on keyframe 1, the other
# iterations draw keyframe 0, the fixed gauge), so refinement that silently does nothing fails too.
POSE_REFINE_MAX_MOVE_M = 0.013
POSE_REFINE_MIN_MOVE_M = 1e-3


def _fit_demo_keyframes(optimize_poses: bool):
    from blurbench.datasets import open_sequence

    seq = open_sequence("demo:80x60", num_frames=8)
    K = torch.as_tensor(seq.intrinsics.K, dtype=torch.float32)
    kfs = [_demo_keyframe(seq, 0, 0, 80, 60), _demo_keyframe(seq, 6, 1, 80, 60)]
    m = GaussianMap()
    for kf in kfs:
        m.add_from_rgbd(kf.target_rgb, kf.depth_m, K, torch.as_tensor(kf.T_wc), kf.kf_id, None, GrowthConfig(stride=2))
    mapper = Mapper(MappingConfig(iterations=40, densify_every=20), K, 80, 60)
    stats = mapper.optimize(m, kfs, optimize_poses=optimize_poses)
    return seq, kfs, stats


def test_mapping_fits_the_demo_keyframes():
    """A few dozen iterations on two exact demo keyframes reduce the colour error; keyframe poses stay exactly put
    without pose refinement, and with it move, but stay near the truth (the off-check can fail: the on-run moves)."""
    seq, kfs, stats = _fit_demo_keyframes(optimize_poses=False)
    assert stats["iterations"] == 40 and stats["l1_last"] < 0.7 * stats["l1_first"]
    assert np.array_equal(kfs[1].T_wc, seq[6].T_wc)  # refinement off: the pose is not touched at all
    assert np.array_equal(kfs[0].T_wc, seq[0].T_wc)  # the gauge keyframe is fixed
    seq, kfs, stats = _fit_demo_keyframes(optimize_poses=True)
    assert stats["l1_last"] < 0.7 * stats["l1_first"]
    moved = float(np.linalg.norm(kfs[1].T_wc[:3, 3] - seq[6].T_wc[:3, 3]))
    assert POSE_REFINE_MIN_MOVE_M < moved < POSE_REFINE_MAX_MOVE_M, moved  # measured 8.4-8.6 mm
    assert np.array_equal(kfs[0].T_wc, seq[0].T_wc)  # the gauge keyframe is fixed with refinement on too


def test_subframe_model_equals_sharp_render_without_motion_and_averages_with_it():
    from blurbench.datasets import open_sequence

    seq = open_sequence("demo:64x48", num_frames=2)
    K = torch.as_tensor(seq.intrinsics.K, dtype=torch.float32)
    kf = _demo_keyframe(seq, 0, 0, 64, 48)
    m = GaussianMap()
    m.add_from_rgbd(kf.target_rgb, kf.depth_m, K, torch.as_tensor(kf.T_wc), 0, None, GrowthConfig(stride=2))
    cfg = MappingConfig()
    with torch.no_grad():
        sharp = SharpFrameModel().predict(m, kf, K, 64, 48, None, cfg)[0]
        still = SubframeModel(np.eye(4), np.eye(4), 3).predict(m, kf, K, 64, 48, None, cfg)[0]
        T_s = make_T(np.eye(3), np.array([-0.03, 0, 0]))
        moving = SubframeModel(T_s, invert_T(T_s), 5).predict(m, kf, K, 64, 48, None, cfg)[0]
    assert torch.allclose(still, sharp.clamp(0, 1), atol=1e-5)
    # a horizontal exposure smears the image horizontally: horizontal gradients drop, vertical ones barely
    gx = lambda x: (x[:, 1:] - x[:, :-1]).abs().mean()  # noqa: E731
    gy = lambda x: (x[1:] - x[:-1]).abs().mean()  # noqa: E731
    assert gx(moving) < 0.8 * gx(sharp) and gy(moving) > 0.8 * gy(sharp)
