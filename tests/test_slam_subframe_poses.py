"""Virtual sub-frame trajectory optimisation (issue 15 part 3, ``mapping.subframe_poses``): the exposure start / end
poses of a keyframe mapped through virtual sub-frames are refined through the map. On the demo, a map made from
sharp frames and one blurry frame synthesized with a known exposure, a wrongly initialised (too short) exposure
converges towards the true one; with the switch off nothing moves and the mapper is unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blurbench.color import linear_to_srgb
from blurbench.config import iter_options
from blurbench.errors import ConfigError
from blurbench.geometry import invert_T, se3_exp, se3_log
from blurbench.motion import subframe_poses
from blurbench.slam.config import MappingConfig, SlamConfig
from blurbench.slam.gaussians import GaussianMap, GrowthConfig
from blurbench.slam.mapping import Keyframe, Mapper, SharpFrameModel, SubframeModel

W, H = 64, 48
N_SUB = 7
FRAME = 8
# the true exposure: start / end cameras in the mid-exposure camera frame (T_c_mid_c_start = exp(ξ)), about 5 cm
# and 1.2° to each side (≈ 3 px at 52 px focal length and 1 m)
XI_START = np.array([-0.04, 0.01, 0.0, 0.0, 0.02, 0.005])
XI_END = np.array([0.05, -0.01, 0.01, 0.0, -0.02, 0.0])
FROZEN = dict(lr_means=0.0, lr_quats=0.0, lr_log_scales=0.0, lr_opacity=0.0, lr_colors=0.0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene():
    """``(map, K, T_wc of the blurry frame, blurry sRGB target, its depth)``: the map fitted to 3 sharp demo views
    (frames 4, 8, 11), the target the exact linear-light average of the demo renderer at the true exposure's 7
    sub-frame poses."""
    from blurbench.datasets import open_sequence

    torch.set_num_threads(1)
    seq = open_sequence("demo", width=W, height=H, num_frames=12, supersample=1)
    k = seq.intrinsics
    K = torch.tensor([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1.0]], dtype=torch.float32)

    def view(T):
        rgb, d = seq.render_at(T)
        return torch.tensor(linear_to_srgb(rgb)).float(), torch.tensor(d).float()

    T = seq[FRAME].T_wc.copy()
    rgb, depth = view(T)
    m = GaussianMap()
    m.add_from_rgbd(rgb, depth, K, torch.as_tensor(T), 0, None, GrowthConfig(stride=1))
    kfs = []
    for i, fi in enumerate((4, FRAME, 11)):
        r, d = view(seq[fi].T_wc)
        kfs.append(Keyframe(kf_id=i, frame_index=fi, timestamp_s=0.0, T_wc=seq[fi].T_wc.copy(), target_rgb=r,
                            depth_m=d, frame_class="sharp", model=SharpFrameModel()))
    Mapper(MappingConfig(iterations=150, densify_every=0), K, W, H).optimize(m, kfs, fixed_kf_ids={0, 1, 2})
    sub = subframe_poses(invert_T(se3_exp(XI_START)), invert_T(se3_exp(XI_END)), N_SUB, "endpoints")
    lin = np.mean([seq.render_at(T @ invert_T(s))[0] for s in sub], 0)
    return m, K, T, torch.tensor(linear_to_srgb(lin)).float(), depth


def _errors(model: SubframeModel) -> list[float]:
    """‖log(T_est⁻¹ T_true)‖ of the start and the end camera (metres and radians together)."""
    return [float(np.linalg.norm(se3_log(invert_T(A) @ se3_exp(x))))
            for A, x in ((model.T_mid_start, XI_START), (model.T_mid_end, XI_END))]


def _failed_keyframe(scene, scale: float) -> Keyframe:
    m, K, T, target, depth = scene
    model = SubframeModel(se3_exp(scale * XI_START), se3_exp(scale * XI_END), N_SUB)
    return Keyframe(kf_id=3, frame_index=FRAME, timestamp_s=0.0, T_wc=T.copy(), target_rgb=target, depth_m=depth,
                    frame_class="failed", model=model)


def test_options_listed_and_validated():
    opts = {o.key: o for o in iter_options(SlamConfig)}
    for name in ("subframe_poses", "lr_subframe_pose", "lambda_subframe_prior"):
        assert opts[f"mapping.{name}"].help
    assert MappingConfig().subframe_poses is False
    with pytest.raises(ConfigError, match="lr_subframe_pose"):
        MappingConfig(lr_subframe_pose=0.0)
    with pytest.raises(ConfigError, match="lambda_subframe_prior"):
        MappingConfig(lambda_subframe_prior=-1.0)


def test_a_too_short_exposure_converges_towards_the_true_one(scene):
    """Gaussians frozen (their learning rates 0), the exposure initialised at a quarter of the true one: 150
    iterations at the default lr_subframe_pose / lambda_subframe_prior. Measured: start error 0.035 → 0.013, end
    error 0.042 → 0.006 (63 % and 85 % smaller); asserted: each at most half of where it started."""
    m, K, T, target, depth = scene
    kf = _failed_keyframe(scene, 0.25)
    before = _errors(kf.model)
    prior = (kf.model.T_mid_start.copy(), kf.model.T_mid_end.copy())
    cfg = MappingConfig(iterations=150, densify_every=0, subframe_poses=True, local_map=False, **FROZEN)
    stats = Mapper(cfg, K, W, H).optimize(m, [kf], fixed_kf_ids={3})
    after = _errors(kf.model)
    assert all(a < 0.5 * b for a, b in zip(after, before)), (before, after)
    assert stats["l1_last"] < stats["l1_first"]
    # the tracker's estimate is kept as the prior, the keyframe (mid-exposure) pose is not moved
    assert np.array_equal(kf.model.T_mid_start_prior, prior[0]) and np.array_equal(kf.model.T_mid_end_prior, prior[1])
    assert np.array_equal(kf.T_wc, T)
    # the prior term pulls back towards the tracker's estimate: a strong one keeps the exposure where it was
    kf_strong = _failed_keyframe(scene, 0.25)
    strong = MappingConfig(iterations=40, densify_every=0, subframe_poses=True, local_map=False,
                           lambda_subframe_prior=1e4, **FROZEN)
    Mapper(strong, K, W, H).optimize(m, [kf_strong], fixed_kf_ids={3})
    assert max(abs(e - b) for e, b in zip(_errors(kf_strong.model), before)) < 0.1 * (before[0] - after[0])


def test_switch_off_is_the_previous_behaviour(scene):
    m, K, T, target, depth = scene
    outs = []
    for cfg in (MappingConfig(iterations=20, densify_every=0, **FROZEN),
                MappingConfig(iterations=20, densify_every=0, lr_subframe_pose=1.0, lambda_subframe_prior=0.0,
                              **FROZEN)):
        kf = _failed_keyframe(scene, 0.25)
        start, end = kf.model.T_mid_start.copy(), kf.model.T_mid_end.copy()
        stats = Mapper(cfg, K, W, H).optimize(m, [kf], fixed_kf_ids={3})
        assert np.array_equal(kf.model.T_mid_start, start) and np.array_equal(kf.model.T_mid_end, end)
        outs.append((stats, kf.exposure.clone()))
    assert outs[0][0] == outs[1][0] and torch.equal(outs[0][1], outs[1][1])


def test_fold_and_delta_weights():
    model = SubframeModel(se3_exp(XI_START), se3_exp(XI_END), 5)
    assert model.delta_weights() == [(0, 1.0), (0, 0.5), (0, 0.0), (1, 0.5), (1, 1.0)]
    assert np.allclose(model.prior_twists(), 0.0)
    d = torch.tensor([[0.01, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0.02, 0]], dtype=torch.float32)
    model.fold(d)
    assert torch.equal(d, torch.zeros(2, 6))
    # T_c_start_c_mid' = exp(ξ) · T_c_start_c_mid
    assert np.allclose(invert_T(model.T_mid_start), se3_exp([0.01, 0, 0, 0, 0, 0]) @ invert_T(se3_exp(XI_START)),
                       atol=1e-7)
    assert np.allclose(model.prior_twists()[0], [0.01, 0, 0, 0, 0, 0], atol=1e-6)
    rebuilt = SubframeModel(*model.state())
    assert np.array_equal(rebuilt.T_mid_end, model.T_mid_end)
    assert np.array_equal(rebuilt.T_mid_end_prior, model.T_mid_end_prior)
