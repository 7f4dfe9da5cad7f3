"""The final refinement as the paper describes it (issue 15 part 4): coarse-to-fine stages (``final_scales``: the
first at 1/2^(S-1) of the mapping resolution, intrinsics scaled, targets and depth shrunk by area means) whose
iterations add up to ``final_iterations``, and the poses of keyframes classed ``failed`` re-estimated through the
map (``final_refine_failed_poses``) while every other keyframe's pose stays exactly where it was. Both off, the pass
is the one before the options. A map of sharp demo views at their true poses, one failed keyframe a few cm and
degrees off its true pose."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blurbench.color import linear_to_srgb, srgb_to_linear
from blurbench.config import build_config, iter_options
from blurbench.errors import ConfigError
from blurbench.geometry import invert_T, se3_exp
from blurbench.slam import mapping as mapping_module
from blurbench.slam.backend import MapBackend, final_stage_plan
from blurbench.slam.config import MappingConfig, SlamConfig
from blurbench.slam.gaussians import GaussianMap, GrowthConfig
from blurbench.slam.mapping import (Keyframe, Mapper, SharpFrameModel, SubframeModel, downsample_view,
                                    scale_intrinsics)
from blurbench.slam.records import Stopwatch

W, H = 64, 48
FRAMES = (2, 5, 8, 11, 13)
FAILED = 8  # the failed keyframe (the middle one: drawn as often as the others, not every other iteration)
PERTURB = np.array([0.03, -0.02, 0.01, 0.02, -0.015, 0.01])  # se(3): 3.7 cm and 1.5° off the true pose


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene():
    """``(K, true poses, views, map state)``: the demo renderer's sRGB views and depths at ``FRAMES``, the map seeded
    from and fitted to the sharp ones at their true poses (the failed keyframe's view takes no part)."""
    from blurbench.datasets import open_sequence

    torch.set_num_threads(1)
    seq = open_sequence("demo", width=W, height=H, num_frames=14, supersample=1)
    k = seq.intrinsics
    K = torch.tensor([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1.0]], dtype=torch.float32)
    poses = {f: seq[f].T_wc.copy() for f in FRAMES}
    views = {}
    for f in FRAMES:
        rgb, d = seq.render_at(poses[f])
        views[f] = (torch.tensor(linear_to_srgb(rgb)).float(), torch.tensor(d).float())
    m = GaussianMap()
    sharp = []
    for i, f in enumerate(FRAMES):
        if f != FAILED:
            m.add_from_rgbd(*views[f], K, torch.as_tensor(poses[f]), i, None, GrowthConfig(stride=2))
            sharp.append(Keyframe(kf_id=i, frame_index=f, timestamp_s=0.0, T_wc=poses[f].copy(),
                                  target_rgb=views[f][0], depth_m=views[f][1], frame_class="sharp",
                                  model=SharpFrameModel()))
    Mapper(MappingConfig(iterations=100, densify_every=0), K, W, H).optimize(m, sharp, fixed_kf_ids=set(range(5)))
    return K, poses, views, m.state_dict()


def _backend(scene, with_failed: bool = True, **options) -> MapBackend:
    """A back end holding the scene's map and keyframes (fresh copies), the failed one ``PERTURB`` off its pose."""
    K, poses, views, state = scene
    cfg = build_config(SlamConfig, {"width": W, "height": H, "loop_closure": False, "mapping.densify_every": 0,
                                    "final_iterations": 60, **options})
    b = MapBackend(cfg, K.numpy().astype(np.float64), K, "cpu", Stopwatch(), None, None, None)
    b.gmap = GaussianMap.from_state_dict(state)
    for i, f in enumerate(FRAMES):
        failed = with_failed and f == FAILED
        kf = Keyframe(kf_id=i, frame_index=f, timestamp_s=0.0,
                      T_wc=poses[f] @ invert_T(se3_exp(PERTURB)) if failed else poses[f].copy(),
                      target_rgb=views[f][0], depth_m=views[f][1], frame_class="failed" if failed else "sharp",
                      model=SubframeModel(np.eye(4), np.eye(4), 3) if failed else SharpFrameModel())
        b.keyframes.append(kf)
        b.graph.add_node(kf.T_wc)
    return b


def _pose_error(kf: Keyframe, poses) -> tuple[float, float]:
    """(metres, degrees) between ``kf``'s pose and its true one."""
    D = invert_T(poses[kf.frame_index]) @ kf.T_wc
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))


def test_options_listed_and_validated():
    opts = {o.key: o for o in iter_options(SlamConfig)}
    for name in ("final_scales", "final_scale_fractions", "final_refine_failed_poses", "final_lr_pose"):
        assert opts[name].help
    c = SlamConfig()
    assert c.final_scales == 1 and c.final_refine_failed_poses is False
    with pytest.raises(ConfigError, match="final_scales"):
        SlamConfig(final_scales=0)
    with pytest.raises(ConfigError, match="final_scales.*SSIM"):  # 48 px / 8 = 6 px < the SSIM window
        SlamConfig(width=W, height=H, final_scales=4)
    with pytest.raises(ConfigError, match="final_scales.*loss_scales"):
        build_config(SlamConfig, {"width": W, "height": H, "final_scales": 3, "mapping.loss_scales": 2})
    for bad in ((1.0, 1.0), (1.0, 0.0, 1.0), (1.0, -1.0, 2.0)):
        with pytest.raises(ConfigError, match="final_scale_fractions"):
            SlamConfig(final_scales=3, final_scale_fractions=bad)
    with pytest.raises(ConfigError, match="final_lr_pose"):
        SlamConfig(final_lr_pose=0.0)
    assert build_config(SlamConfig, {"final_scales": 3, "final_scale_fractions": "1,1,2"}).final_scale_fractions \
        == (1.0, 1.0, 2.0)


def test_stage_plan_adds_up_to_final_iterations():
    assert final_stage_plan(200) == [(1, 200)]
    assert final_stage_plan(200, 3) == [(4, 66), (2, 66), (1, 68)]
    assert final_stage_plan(200, 3, (0.15, 0.1, 0.75)) == [(4, 30), (2, 20), (1, 150)]
    assert final_stage_plan(2, 3) == [(1, 2)]  # stages left without iterations are dropped
    for n in (1, 7, 60, 199, 200):
        for fr in (None, (1.0, 1.0, 2.0), (3.0, 0.5, 0.01)):
            assert sum(k for _, k in final_stage_plan(n, 3, fr)) == n


def test_downsample_view_is_an_area_mean():
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(8, 12, 3, generator=g)
    depth = torch.rand(8, 12, generator=g) + 0.5
    depth[0:2, 0:2] = 0.0  # one block with no valid pixel
    depth[2, 3] = 0.0  # one block with 3 of 4
    r, d = downsample_view(rgb, depth, 2)
    assert r.shape == (4, 6, 3) and d.shape == (4, 6)
    lin = srgb_to_linear(rgb.numpy().astype(np.float64))
    ref = linear_to_srgb(lin.reshape(4, 2, 6, 2, 3).mean((1, 3)))
    assert np.allclose(r.numpy(), ref, atol=2e-5)
    assert d[0, 0] == 0.0
    assert np.isclose(float(d[1, 1]), float(depth[2:4, 2:4].sum() / 3), rtol=1e-6)
    assert np.isclose(float(d[3, 5]), float(depth[6:8, 10:12].mean()), rtol=1e-6)
    K = torch.tensor([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]])
    Kq = scale_intrinsics(K, 4)  # the principal point at the image centre stays at the centre of 16 x 12
    assert torch.allclose(Kq, torch.tensor([[12.5, 0, 7.5], [0, 13.0, 5.5], [0, 0, 1]]))


def test_coarse_stages_render_smaller_and_iterations_add_up(scene, monkeypatch):
    """(a) ``final_scales = 3``, 60 iterations in shares 1 : 1 : 2: 15 renders at 16 x 12 with K / 4, 15 at 32 x 24
    with K / 2, then 30 at 64 x 48 with K (every keyframe sharp: one render per iteration)."""
    K = scene[0]
    calls = []
    real = mapping_module.rasterize

    def spy(*args, **kwargs):
        width, height = args[-2], args[-1]
        calls.append((width, height, args[-3].clone()))
        return real(*args, **kwargs)

    monkeypatch.setattr(mapping_module, "rasterize", spy)
    b = _backend(scene, with_failed=False, final_scales=3, final_scale_fractions="1,1,2")
    assert b.final_stages() == [(4, 15), (2, 15), (1, 30)]
    b.final_refinement([])
    assert b.mapper.iterations_done == 60 == len(calls)
    assert [c[:2] for c in calls] == [(16, 12)] * 15 + [(32, 24)] * 15 + [(64, 48)] * 30
    for i, n in ((0, 4), (15, 2), (30, 1)):
        assert torch.allclose(calls[i][2], scale_intrinsics(K, n)), n
    assert torch.equal(calls[30][2], K)
    assert b.sw.totals["final"] == b.sw.totals["global"] > 0


def test_failed_keyframe_moves_towards_its_true_pose_others_do_not_move(scene):
    """(b) The failed keyframe starts 3.7 cm / 1.5° off. Measured (120 iterations, final_scales=3, default
    final_lr_pose 2e-3): 0.8 cm / 0.6°; asserted: at most half the translation error and less rotation error.
    Every sharp keyframe's pose stays bit-identical. With the switch off, no pose moves."""
    poses = scene[1]
    b = _backend(scene, final_iterations=120, final_scales=3, final_refine_failed_poses=True)
    before = {kf.kf_id: kf.T_wc.copy() for kf in b.keyframes}
    failed = b.keyframes[FRAMES.index(FAILED)]
    t0, r0 = _pose_error(failed, poses)
    b.final_refinement([])
    t1, r1 = _pose_error(failed, poses)
    assert t1 < 0.5 * t0 and r1 < r0, ((t0, r0), (t1, r1))
    for kf in b.keyframes:
        if kf.frame_class != "failed":
            assert np.array_equal(kf.T_wc, before[kf.kf_id]), kf.kf_id
    assert np.allclose(b.graph.T_wc[FRAMES.index(FAILED)], failed.T_wc)  # the pose graph has the new pose
    off = _backend(scene, final_iterations=30, final_scales=3)
    off.final_refinement([])
    assert all(np.array_equal(kf.T_wc, before[kf.kf_id]) for kf in off.keyframes)


def _state(b: MapBackend):
    return ({n: t.clone() for n, t in b.gmap.params().items()}, [kf.T_wc.copy() for kf in b.keyframes],
            [kf.exposure.clone() for kf in b.keyframes], b.mapper.iterations_done)


def _same(a, b) -> bool:
    return (a[0].keys() == b[0].keys() and all(torch.equal(a[0][n], b[0][n]) for n in a[0])
            and all(np.array_equal(x, y) for x, y in zip(a[1], b[1]))
            and all(torch.equal(x, y) for x, y in zip(a[2], b[2])) and a[3] == b[3])


def test_both_off_is_the_pass_before_the_options(scene):
    """(c) The defaults run the global adjustment's mapping over all keyframes at the mapping resolution, as the pass
    did before the options; the staged code path at one stage, the failed-pose switch on but no keyframe failed,
    computes the very same map; a second scale changes it."""
    legacy = _backend(scene, final_iterations=30)
    legacy.mapper.optimize(legacy.gmap, list(legacy.keyframes), iterations=30)
    default = _backend(scene, final_iterations=30)
    default.final_refinement([])
    assert _same(_state(legacy), _state(default))
    staged = _backend(scene, final_iterations=30, final_refine_failed_poses=True)
    for kf in staged.keyframes:
        kf.frame_class = "sharp" if kf.frame_class == "failed" else kf.frame_class
    reference = _backend(scene, final_iterations=30)
    for kf in reference.keyframes:
        kf.frame_class = "sharp" if kf.frame_class == "failed" else kf.frame_class
    staged.final_refinement([])
    reference.final_refinement([])
    assert _same(_state(staged), _state(reference))
    two = _backend(scene, final_iterations=30, final_scales=2)
    two.final_refinement([])
    assert not _same(_state(two), _state(default))
