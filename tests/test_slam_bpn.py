"""The Blur Proposal Network (issue 15 part 1, blurbench/slam/bpn.py): near identity at initialisation, never on
sharp keyframes, fits defocus-only and motion-only blur of synthesized demo frames from their sharp ground truth,
helps the mapper fit a blurry keyframe beside a sharp one, its options are validated, and with it off the mapper
is bit-identical."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from blurbench.color import linear_to_srgb_torch, srgb_to_linear_torch
from blurbench.config import build_config, iter_options, parse_set_pairs
from blurbench.errors import ConfigError
from blurbench.slam.bpn import (BlurProposalNetwork, apply_pixel_kernels, apply_pixel_kernels_reference,
                                kernel_size_at)
from blurbench.slam.config import MappingConfig, SlamConfig
from blurbench.slam.gaussians import GaussianMap, GrowthConfig
from blurbench.slam.mapping import Keyframe, Mapper, SharpFrameModel, SubframeModel

W, H = 64, 48
FRAME = 8


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demo():
    from blurbench.datasets import open_sequence

    return open_sequence("demo", width=W, height=H, num_frames=12, supersample=1)


def _synth(demo, tmp_path_factory, name: str, **kw):
    """``(blurred, sharp)`` sRGB ``[H, W, 3]`` in [0, 1] of demo frame ``FRAME`` synthesized with ``kw``."""
    from blurbench.io import list_images, read_rgb
    from blurbench.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp(name)
    shutil.rmtree(out)
    synthesize(demo, SynthConfig(start=FRAME, max_frames=1, preview=False, **kw), out, progress=False)
    img = [torch.tensor(read_rgb(list_images(out / d)[0])).float() / 255 for d in ("rgb", "sharp")]
    return img[0], img[1]


CASES = {  # defocus only (instantaneous exposure; 35 mm f/1.4 focused at 0.5 m) and motion only (no lens blur)
    "defocus": dict(subframes=1, exposure=0.0, defocus=True, focal_length_mm=35.0, f_number=1.4, focus_m=0.5),
    "motion": dict(subframes=5, exposure=1.0),
}


def _intrinsics(demo) -> torch.Tensor:
    k = demo.intrinsics
    return torch.tensor([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1.0]], dtype=torch.float32)


def test_options_are_listed_validated_and_off_by_default():
    opts = {o.key: o for o in iter_options(SlamConfig)}
    for name in ("bpn", "bpn_kernel_sizes", "bpn_switch_iterations", "bpn_embedding_dim", "bpn_hidden",
                 "bpn_downsample", "bpn_frequencies", "bpn_lambda_sparse", "lr_bpn"):
        assert opts[f"mapping.{name}"].help
    c = MappingConfig()
    assert c.bpn is False and c.bpn_kernel_sizes == (3, 5, 9) and c.bpn_switch_iterations == (30, 50)
    assert c.bpn_lambda_sparse == 0.01 and c.bpn_embedding_dim == 32
    cfg = build_config(SlamConfig, {}, parse_set_pairs(["mapping.bpn=true", "mapping.bpn_kernel_sizes=3,7,11",
                                                        "mapping.bpn_switch_iterations=10,20"]))
    assert cfg.mapping.bpn and cfg.mapping.bpn_kernel_sizes == (3, 7, 11)
    assert cfg.mapping.bpn_switch_iterations == (10, 20)
    for bad, match in ((dict(bpn_kernel_sizes=(3, 4, 9)), "bpn_kernel_sizes"),
                       (dict(bpn_kernel_sizes=(5, 3), bpn_switch_iterations=(1,)), "bpn_kernel_sizes"),
                       (dict(bpn_switch_iterations=(30,)), "bpn_switch_iterations"),
                       (dict(bpn_switch_iterations=(50, 30)), "bpn_switch_iterations"),
                       (dict(bpn_embedding_dim=0), "bpn_embedding_dim"), (dict(bpn_hidden=0), "bpn_hidden"),
                       (dict(bpn_downsample=0), "bpn_downsample"),
                       (dict(bpn_lambda_sparse=-1.0), "bpn_lambda_sparse"), (dict(lr_bpn=0.0), "lr_bpn")):
        with pytest.raises(ConfigError, match=match):
            MappingConfig(**bad)
    assert [kernel_size_at(i, (3, 5, 9), (30, 50)) for i in (0, 29, 30, 49, 50, 10 ** 6)] == [3, 3, 5, 5, 9, 9]


def test_pixel_kernels_fast_path_equals_the_unfold_reference_with_gradients():
    g = torch.Generator().manual_seed(1)
    for k in (1, 3, 9):
        rgb = torch.rand(13, 17, 3, generator=g, dtype=torch.float64).requires_grad_(True)
        w = torch.softmax(torch.randn(k * k, 13, 17, generator=g, dtype=torch.float64), 0).requires_grad_(True)
        up = torch.randn(13, 17, 3, generator=g, dtype=torch.float64)
        outs = []
        for fn in (apply_pixel_kernels, apply_pixel_kernels_reference):
            out = fn(rgb, w, k)
            g_rgb, g_w = torch.autograd.grad((out * up).sum(), (rgb, w))
            outs.append((out.detach(), g_rgb, g_w))
        for a, b in zip(*outs):
            assert torch.allclose(a, b, atol=1e-12), k
    rgb = torch.rand(6, 7, 3, dtype=torch.float64, requires_grad=True)
    w = torch.softmax(torch.randn(9, 6, 7, dtype=torch.float64), 0).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: apply_pixel_kernels(a, b, 3), (rgb, w))


def test_pixel_kernels_against_a_direct_sum():
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(7, 9, 3, generator=g)
    w = torch.softmax(torch.randn(25, 7, 9, generator=g), 0)
    out = apply_pixel_kernels(rgb, w, 5)
    pad = torch.nn.functional.pad(rgb.permute(2, 0, 1)[None], (2, 2, 2, 2), mode="replicate")[0].permute(1, 2, 0)
    ref = torch.zeros_like(rgb)
    for y in range(7):
        for x in range(9):
            for dy in range(5):
                for dx in range(5):
                    ref[y, x] += w[dy * 5 + dx, y, x] * pad[y + dy, x + dx]
    assert torch.allclose(out, ref, atol=1e-6)
    delta = torch.zeros(9, 7, 9)
    delta[4] = 1.0
    assert torch.equal(apply_pixel_kernels(rgb, delta, 3), rgb)


def test_starts_near_identity_and_is_seeded(demo):
    rgb_u8, depth = demo[FRAME].rgb(), demo[FRAME].depth_m()
    C = srgb_to_linear_torch(torch.tensor(rgb_u8).float() / 255)
    net = BlurProposalNetwork()
    state = torch.get_rng_state()
    again = BlurProposalNetwork()
    assert torch.equal(state, torch.get_rng_state())  # torch's global random state untouched
    for a, b in zip(net.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)
    for k in (3, 5, 9):
        out, mask = net.blur(C, torch.tensor(depth), torch.zeros(32), k)
        assert float(mask.detach().max()) < 0.011
        assert float((out.detach() - C).abs().max()) < 0.011 * float(C.max())


def test_fits_defocus_only_and_motion_only_blur(demo, tmp_path_factory):
    """The sharp ground truth as "the render", the blurred frame as the target: 300 Adam steps through the
    coarse-to-fine schedule must bring the L1 well below the L1 of the render itself (measured: defocus 0.032 → 0.0022,
    motion 0.050 → 0.025 at lr_bpn 5e-3, one thread; asserted: at most 70 % of it)."""
    c = MappingConfig()
    depth = torch.tensor(demo[FRAME].depth_m())
    for name, kw in CASES.items():
        blurred, sharp = _synth(demo, tmp_path_factory, name, **kw)
        net = BlurProposalNetwork(seed=0)
        emb = torch.zeros(c.bpn_embedding_dim, requires_grad=True)
        opt = torch.optim.Adam(list(net.parameters()) + [emb], lr=c.lr_bpn, eps=1e-15)
        C = srgb_to_linear_torch(sharp)
        before = float((sharp - blurred).abs().mean())
        assert before > 0.02, name  # the synthesized blur is there
        for it in range(300):
            k = kernel_size_at(it, c.bpn_kernel_sizes, c.bpn_switch_iterations)
            out, mask = net.blur(C, depth, emb, k)
            l1 = (linear_to_srgb_torch(out.clamp(0, 1)) - blurred).abs().mean()
            opt.zero_grad()
            (l1 + c.bpn_lambda_sparse * mask.mean()).backward()
            opt.step()
        after = float(l1.detach())
        assert after < 0.7 * before, (name, before, after)


def _two_views(demo, tmp_path_factory):
    blurred, sharp = _synth(demo, tmp_path_factory, "mapper", **CASES["defocus"])
    depth = torch.tensor(demo[FRAME].depth_m())
    return blurred, sharp, depth, demo[FRAME].T_wc.copy(), _intrinsics(demo)


def _map_and_keyframes(sharp, blurred, depth, T, K, blurry_class="deblurred", model=None):
    m = GaussianMap()
    m.add_from_rgbd(sharp, depth, K, torch.as_tensor(T), 0, None, GrowthConfig(stride=1))
    kf_sharp = Keyframe(kf_id=0, frame_index=FRAME, timestamp_s=0.0, T_wc=T.copy(), target_rgb=sharp, depth_m=depth,
                        frame_class="sharp", model=SharpFrameModel())
    kf_blurry = Keyframe(kf_id=1, frame_index=FRAME, timestamp_s=0.0, T_wc=T.copy(), target_rgb=blurred,
                         depth_m=depth, frame_class=blurry_class, model=model or SharpFrameModel())
    return m, kf_sharp, kf_blurry


def test_mapper_fits_a_blurry_keyframe_beside_a_sharp_one_better_with_the_bpn(demo, tmp_path_factory):
    """A sharp and a defocused observation of one view: without the BPN the map must compromise between them; with
    it the blurry keyframe is explained by its kernels (measured after 120 iterations: blurry keyframe's loss 0.034
    without, 0.019 with; the sharp keyframe's L1 0.0113 without, 0.0102 with)."""
    blurred, sharp, depth, T, K = _two_views(demo, tmp_path_factory)
    res = {}
    for bpn in (False, True):
        m, ks, kb = _map_and_keyframes(sharp, blurred, depth, T, K)
        mapper = Mapper(MappingConfig(iterations=120, densify_every=0, bpn=bpn), K, W, H)
        mapper.optimize(m, [ks, kb], fixed_kf_ids={0, 1})
        with torch.no_grad():
            res[bpn] = (float(mapper.loss(m, kb, None)[0]), mapper.loss(m, ks, None)[2])
        assert (mapper.bpn is not None) == bpn and (kb.bpn_embedding is not None) == bpn
        assert ks.bpn_embedding is None and ks.bpn_iterations == 0  # never on a sharp keyframe
        assert kb.bpn_iterations == (120 if bpn else 0)
    assert res[True][0] < 0.8 * res[False][0], res
    assert res[True][1] <= res[False][1] * 1.02, res


def test_sharp_keyframes_untouched_and_failed_subframes_each_blurred(demo, tmp_path_factory, monkeypatch):
    blurred, sharp, depth, T, K = _two_views(demo, tmp_path_factory)
    m, ks, kb = _map_and_keyframes(sharp, blurred, depth, T, K)
    off, on = Mapper(MappingConfig(), K, W, H), Mapper(MappingConfig(bpn=True), K, W, H)
    with torch.no_grad():
        assert torch.equal(off.loss(m, ks, None)[0], on.loss(m, ks, None)[0])
    assert on.bpn is None  # a sharp keyframe never built the network
    calls = []
    real = BlurProposalNetwork.blur
    monkeypatch.setattr(BlurProposalNetwork, "blur", lambda self, *a: calls.append(1) or real(self, *a))
    failed = Keyframe(kf_id=2, frame_index=FRAME, timestamp_s=0.0, T_wc=T.copy(), target_rgb=blurred, depth_m=depth,
                      frame_class="failed", model=SubframeModel(np.eye(4), np.eye(4), 5))
    with torch.no_grad():
        on.loss(m, failed, None)
    assert len(calls) == 5  # once per virtual sub-frame, before the average


def test_off_is_bit_identical_to_the_switch_left_out(demo, tmp_path_factory, monkeypatch):
    """bpn=false (the default) never builds or calls the network; the mapper's result equals that of a config that
    never heard of it (every BPN option at a non-default value changes nothing while bpn is off)."""
    blurred, sharp, depth, T, K = _two_views(demo, tmp_path_factory)
    monkeypatch.setattr(BlurProposalNetwork, "blur", lambda *a: (_ for _ in ()).throw(AssertionError("BPN used")))
    outs = []
    for cfg in (MappingConfig(iterations=25), MappingConfig(iterations=25, bpn_kernel_sizes=(5,),
                                                            bpn_switch_iterations=(), bpn_hidden=8, lr_bpn=1.0)):
        m, ks, kb = _map_and_keyframes(sharp, blurred, depth, T, K)
        mapper = Mapper(cfg, K, W, H)
        stats = mapper.optimize(m, [ks, kb])
        assert mapper.bpn is None and kb.bpn_embedding is None
        outs.append((stats, {n: t.clone() for n, t in m.params().items()}, kb.exposure.clone()))
    assert outs[0][0] == outs[1][0]
    for n in outs[0][1]:
        assert torch.equal(outs[0][1][n], outs[1][1][n]), n
    assert torch.equal(outs[0][2], outs[1][2])
