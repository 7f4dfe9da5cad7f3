"""The map's blur-handling switches (issue 15: fallback, sub-frame rendering, exposure, class weights, re-judging)
and the exposure model per scale of the colour loss: each switch changes what its help says, on small known cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blurbench.config import build_config, iter_options, parse_set_pairs
from blurbench.errors import ConfigError
from blurbench.geometry import make_T
from blurbench.slam import mapping as mapping_mod
from blurbench.slam.config import MappingConfig, SlamConfig
from blurbench.slam.frames import SlamFrame
from blurbench.slam.gaussians import GaussianMap, GrowthConfig
from blurbench.slam.keyframes import KeyframeInput, blur_frame_model, build_keyframe
from blurbench.slam.mapping import (Keyframe, Mapper, SharpFrameModel, SubframeModel, colour_loss,
                                    image_pyramid)

W, H = 64, 48
pytestmark = pytest.mark.usefixtures("one_torch_thread")


SWITCHES = {"fallback": "false", "subframe_render": "false", "exposure": "false", "exposure_model": "per_scale",
            "loss_scales": "2", "class_weights": "false", "rejudge_keyframes": "false"}


def _scene():
    """A textured plane 2 m in front of the camera: ``(rgb [H, W, 3] float, depth [H, W], K [3, 3])``."""
    f = 50.0
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    yy, xx = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    rgb = torch.stack([0.5 + 0.4 * torch.sin(xx / 3), 0.5 + 0.4 * torch.cos(yy / 4),
                       0.5 + 0.2 * torch.sin((xx + yy) / 5)], -1)
    return rgb, torch.full((H, W), 2.0), K


def _frame(rgb, depth, K) -> SlamFrame:
    return SlamFrame(index=0, timestamp_s=0.0, rgb=(rgb * 255).round().byte().numpy(), depth_m=depth.numpy(),
                     K=K.double().numpy(), name="f0")


EXPOSURE_START = make_T(np.eye(3), np.array([-0.02, 0.0, 0.0]))  # T_c_mid_c_start: a 4 cm horizontal exposure
EXPOSURE_END = make_T(np.eye(3), np.array([0.02, 0.0, 0.0]))


def _keyframe(frame_class: str, **mapping):
    rgb, depth, K = _scene()
    cfg = SlamConfig(width=W, height=H, n_sub=5, mapping=MappingConfig(**mapping))
    inp = KeyframeInput(frame_class=frame_class, deblurred=None if frame_class != "deblurred" else
                        np.zeros((H, W, 3), np.uint8), T_mid_start=EXPOSURE_START, T_mid_end=EXPOSURE_END)
    return build_keyframe(0, _frame(rgb, depth, K), np.eye(4), inp, cfg, "cpu"), cfg


def _renders_per_loss(kf, mcfg: MappingConfig, monkeypatch) -> int:
    rgb, depth, K = _scene()
    m = GaussianMap()
    m.add_from_rgbd(rgb, depth, K, torch.eye(4), 0, None, GrowthConfig(stride=4))
    calls = []
    real = mapping_mod._render
    monkeypatch.setattr(mapping_mod, "_render", lambda *a, **k: calls.append(1) or real(*a, **k))
    Mapper(mcfg, K, W, H).loss(m, kf, None)
    return len(calls)


def test_every_switch_is_listed_with_help_and_reachable_by_set():
    opts = {o.key: o for o in iter_options(SlamConfig)}
    for name, value in SWITCHES.items():
        o = opts[f"mapping.{name}"]
        assert o.help
        cfg = build_config(SlamConfig, {}, parse_set_pairs([f"mapping.{name}={value}"]))
        assert getattr(cfg.mapping, name) != getattr(MappingConfig(), name)
    with pytest.raises(ConfigError, match="exposure_model"):
        build_config(SlamConfig, {}, parse_set_pairs(["mapping.exposure_model=per_frame"]))
    with pytest.raises(ConfigError, match="loss_scales"):
        MappingConfig(loss_scales=0)
    with pytest.raises(ConfigError, match="loss_scales=4 at 64x48"):  # 48 / 8 = 6 px: too small for SSIM
        Mapper(MappingConfig(loss_scales=4), _scene()[2], W, H)


def test_fallback_off_maps_a_failed_keyframe_through_one_render(monkeypatch):
    kf, cfg = _keyframe("failed")
    assert isinstance(kf.model, SubframeModel) and len(kf.model.poses(kf.T_wc)) == 5
    assert _renders_per_loss(kf, cfg.mapping, monkeypatch) == 5
    kf, cfg = _keyframe("failed", fallback=False)
    assert isinstance(kf.model, SharpFrameModel) and kf.frame_class == "failed"
    assert _renders_per_loss(kf, cfg.mapping, monkeypatch) == 1
    assert torch.equal(kf.target_rgb, _keyframe("failed")[0].target_rgb)  # still the observation
    # fallback concerns failed frames only: a deblurred frame mapped through its blur model keeps it
    kf, _ = _keyframe("deblurred", fallback=False)
    assert isinstance(kf.model, SharpFrameModel)  # deblurred_target=deblurred (default): one render anyway
    cfg = SlamConfig(width=W, height=H, deblurred_target="blur_model", mapping=MappingConfig(fallback=False))
    assert isinstance(blur_frame_model(EXPOSURE_START, EXPOSURE_END, cfg), SubframeModel)


def test_subframe_render_off_renders_blur_modelled_keyframes_once_at_the_mid_pose(monkeypatch):
    rgb, depth, K = _scene()
    for cls, extra in (("failed", {}), ("deblurred", {"deblurred_target": "blur_model"})):
        cfg_on = SlamConfig(width=W, height=H, n_sub=5, **extra)
        cfg_off = SlamConfig(width=W, height=H, n_sub=5, mapping=MappingConfig(subframe_render=False), **extra)
        inp = KeyframeInput(frame_class=cls, deblurred=np.zeros((H, W, 3), np.uint8) if cls == "deblurred" else None,
                            T_mid_start=EXPOSURE_START, T_mid_end=EXPOSURE_END)
        on = build_keyframe(0, _frame(rgb, depth, K), np.eye(4), inp, cfg_on, "cpu")
        off = build_keyframe(0, _frame(rgb, depth, K), np.eye(4), inp, cfg_off, "cpu")
        assert isinstance(on.model, SubframeModel) and isinstance(off.model, SharpFrameModel), cls
        assert off.model.poses(off.T_wc)[0] is off.T_wc  # the mid-exposure (keyframe) pose
        assert torch.equal(on.target_rgb, off.target_rgb)  # the target is the observation either way
        assert _renders_per_loss(on, cfg_on.mapping, monkeypatch) == 5
        assert _renders_per_loss(off, cfg_off.mapping, monkeypatch) == 1


def _fit(target_gain: float, target_offset: float, iterations: int = 20, **mapping):
    """A map seeded from the scene, a keyframe whose target is its own render with an exposure change applied."""
    rgb, depth, K = _scene()
    m = GaussianMap()
    m.add_from_rgbd(rgb, depth, K, torch.eye(4), 0, None, GrowthConfig(stride=4))
    kf = Keyframe(kf_id=0, frame_index=0, timestamp_s=0.0, T_wc=np.eye(4), target_rgb=rgb, depth_m=depth,
                  frame_class="sharp", model=SharpFrameModel())
    with torch.no_grad():
        render = SharpFrameModel().predict(m, kf, K, W, H, None, MappingConfig())[0]
    kf.target_rgb = (target_gain * render + target_offset).clamp(0, 1)
    cfg = MappingConfig(iterations=iterations, densify_every=0, lr_exposure=2e-2, **mapping)
    stats = Mapper(cfg, K, W, H).optimize(m, [kf], fixed_kf_ids=set())
    return kf, stats


def test_exposure_off_keeps_the_affine_at_identity():
    kf, _ = _fit(0.8, 0.05)
    a, b = kf.exposure
    assert float(a.mean()) < -0.05 and float(b.mean()) > 0.005  # on: darker gain, positive offset learned
    kf, _ = _fit(0.8, 0.05, exposure=False)
    assert torch.equal(kf.exposure, torch.zeros(2, 3)) and not kf.exposure.requires_grad


def test_class_weights_off_weighs_every_class_one():
    rgb, depth, K = _scene()
    m = GaussianMap()
    m.add_from_rgbd(rgb, depth, K, torch.eye(4), 0, None, GrowthConfig(stride=4))
    losses = {}
    for on in (True, False):
        mapper = Mapper(MappingConfig(lambda_scale=0.0, class_weights=on), K, W, H)
        for cls in ("sharp", "deblurred", "failed"):
            kf = Keyframe(kf_id=0, frame_index=0, timestamp_s=0.0, T_wc=np.eye(4), target_rgb=rgb * 0.9,
                          depth_m=depth * 1.01, frame_class=cls, model=SharpFrameModel())
            with torch.no_grad():
                losses[on, cls] = float(mapper.loss(m, kf, None)[0])
    c = MappingConfig()
    assert losses[True, "failed"] / losses[True, "sharp"] == pytest.approx(c.w_fail / c.w_sharp, rel=1e-5)
    assert losses[True, "deblurred"] / losses[True, "sharp"] == pytest.approx(c.w_deblur / c.w_sharp, rel=1e-5)
    assert losses[False, "failed"] == pytest.approx(losses[False, "sharp"], rel=1e-6)
    assert losses[False, "sharp"] == pytest.approx(losses[True, "sharp"] / c.w_sharp, rel=1e-5)


class _Frames(list):
    """The part of a Sequence the motion prior reads: frames with timestamps, ``timestamps_s``, ``name``."""

    name = "three frames at 30 Hz"

    @property
    def timestamps_s(self):
        return np.array([f.timestamp_s for f in self])


def _rejudge(**mapping):
    """A back end with one keyframe routed sharp (sharpness 0.2) whose threshold is now 0.5, re-judged."""
    from types import SimpleNamespace

    from blurbench.slam.backend import MapBackend
    from blurbench.slam.prior import MotionPrior
    from blurbench.slam.records import FrameRecord

    frames = [SimpleNamespace(timestamp_s=k / 30.0) for k in range(3)]  # what the motion prior reads: 30 Hz
    seq = _Frames(frames)
    rgb, depth, K = _scene()
    cfg = SlamConfig(width=W, height=H, mapping=MappingConfig(**mapping))
    b = MapBackend.__new__(MapBackend)
    b.cfg, b.device, b.detector, b.threshold = cfg, "cpu", object(), 0.5
    b.prior = MotionPrior(seq, [0, 1, 2], 0.5)
    fr = _frame(rgb, depth, K)
    b.keyframes = [Keyframe(kf_id=0, frame_index=0, timestamp_s=0.0, T_wc=np.eye(4), target_rgb=rgb,
                            depth_m=depth, frame_class="sharp", model=SharpFrameModel())]
    b.kf_frames = {0: fr}
    recs = [FrameRecord(index=k, timestamp_s=float(k), name=str(k), detector_score=0.2, sharpness=0.2,
                        threshold=0.1, frame_class="sharp", laplacian_ratio=None, tracked=True, track_ok=True,
                        track_residual=None, inlier_ratio=None, keyframe=k == 0, ref_kf=0,
                        T_kf_frame=make_T(np.eye(3), np.array([0.01 * k, 0, 0])), time_s=0.0) for k in range(3)]
    return b.reclassify_keyframes(recs), b.keyframes[0]


def test_rejudge_keyframes_off_keeps_the_first_class():
    changed, kf = _rejudge()
    assert changed == 1 and kf.frame_class == "deblurred" and isinstance(kf.model, SubframeModel)
    changed, kf = _rejudge(subframe_render=False)  # re-judged, but rendered once at its pose
    assert changed == 1 and kf.frame_class == "deblurred" and isinstance(kf.model, SharpFrameModel)
    changed, kf = _rejudge(rejudge_keyframes=False)
    assert changed == 0 and kf.frame_class == "sharp" and isinstance(kf.model, SharpFrameModel)


# ------------------------------------------------------------------------------------------ exposure per scale
A_TRUE = torch.tensor([[-0.20, 0.10, 0.05], [0.15, -0.10, 0.00], [0.05, 0.20, -0.15]])  # a per scale, channel
B_TRUE = torch.tensor([[0.05, -0.02, 0.00], [-0.04, 0.03, 0.02], [0.00, 0.05, -0.03]])  # b


def _recover(exposure_model: str, steps: int = 300):
    """Adam on :func:`colour_loss` (the mapper's colour term) over the exposures only, for a render pyramid and
    targets made with a known ``(a_s, b_s)`` at each scale; the step size decays from 5e-2 to 5e-4 (the L1 term's
    gradient does not shrink near the optimum, so a fixed step would hover around it)."""
    g = torch.Generator().manual_seed(0)
    render = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 2 * H, 2 * W, generator=g), 2)[0].permute(1, 2, 0)
    levels = image_pyramid(render, 3)
    targets = [torch.exp(A_TRUE[s]) * levels[s] + B_TRUE[s] for s in range(3)]
    cfg = MappingConfig(exposure_model=exposure_model, loss_scales=3)
    kf = Keyframe(kf_id=0, frame_index=0, timestamp_s=0.0, T_wc=np.eye(4), target_rgb=targets[0],
                  depth_m=torch.zeros(H, W), frame_class="sharp", model=SharpFrameModel(),
                  exposure=torch.zeros(2, 3, requires_grad=True),
                  exposure_scales=torch.zeros(2, 2, 3, requires_grad=True))
    mapper = Mapper(cfg, _scene()[2], W, H)
    params = [kf.exposure] + ([kf.exposure_scales] if exposure_model == "per_scale" else [])
    opt = torch.optim.Adam(params, lr=5e-2, eps=1e-15)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.01 ** (1 / steps))
    for _ in range(steps):
        opt.zero_grad()
        colour_loss(levels, targets, mapper.scale_exposures(kf), cfg.ssim_weight)[0].backward()
        opt.step()
        sched.step()
    return torch.stack([e.detach() for e in mapper.scale_exposures(kf)])  # [S, 2, 3]


def test_per_scale_exposure_recovers_a_known_gain_and_offset_at_each_scale():
    got = _recover("per_scale")
    assert torch.allclose(got[:, 0], A_TRUE, atol=3e-3), got[:, 0] - A_TRUE
    assert torch.allclose(got[:, 1], B_TRUE, atol=1.5e-3), got[:, 1] - B_TRUE
    shared = _recover("affine", steps=100)  # one (a, b) for all three scales cannot fit three different ones
    assert torch.equal(shared[0], shared[1]) and (shared[:, 0] - A_TRUE).abs().max() > 0.1


def test_image_pyramid_and_single_scale_colour_loss():
    x = torch.arange(2 * 5 * 3, dtype=torch.float32).reshape(2, 5, 3)
    lv = image_pyramid(x, 2)
    assert lv[0] is x and lv[1].shape == (1, 2, 3)
    assert torch.allclose(lv[1][0, 0], x[:2, :2].reshape(-1, 3).mean(0))
    r, t = torch.rand(20, 24, 3), torch.rand(20, 24, 3)
    loss, l1 = colour_loss([r], [t], None, 0.0)
    assert torch.equal(loss, (r - t).abs().mean()) and torch.equal(l1, loss)


def test_mapper_learns_coarse_scale_exposures_only_per_scale():
    kf, _ = _fit(0.8, 0.05, loss_scales=2, exposure_model="per_scale")
    assert kf.exposure_scales.shape == (1, 2, 3) and float(kf.exposure_scales[0, 0].mean()) < -0.03
    kf, _ = _fit(0.8, 0.05, loss_scales=2)
    assert kf.exposure_scales.shape == (0, 2, 3) and float(kf.exposure[0].mean()) < -0.03
