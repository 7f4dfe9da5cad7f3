"""Physics and behaviour of ``blurbench synthesize`` (BRIEF §1; issue: correctness shown by tests)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from blurbench.color import linear_to_srgb8, srgb8_to_linear
from blurbench.datasets import open_sequence
from blurbench.datasets.base import Frame, Intrinsics, Sequence
from blurbench.datasets.tum import read_tum
from blurbench.errors import ConfigError
from blurbench.geometry import make_T, rotation_exp
from blurbench.io import read_rgb
from blurbench.synth import SynthConfig, synthesize
from blurbench.trajectory import read_tum_trajectory
from blurbench.synth import pipeline
from blurbench.synth.defocus import ThinLens, apply_defocus, coc_diameter_px, disc_kernel
from blurbench.synth.sources import make_source
from blurbench.synth.warp import fill_holes, forward_warp, forward_warp_reference

SEVEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes_redkitchen"


def lap_var(rgb8: np.ndarray) -> float:
    g = cv2.cvtColor(rgb8, cv2.COLOR_RGB2GRAY).astype(np.float64)
    return float(cv2.Laplacian(g, cv2.CV_64F).var())


def small_demo(n=3, **kw):
    return open_sequence("demo", width=kw.pop("width", 96), height=kw.pop("height", 72), num_frames=n, **kw)


def rgbd_sequence(images, depths, poses, K: Intrinsics, fps=30.0, name="synthetic") -> Sequence:
    """An in-memory RGB-D sequence (loaders return copies of the given arrays)."""
    frames = []
    for i, (im, d, T) in enumerate(zip(images, depths, poses)):
        frames.append(Frame(i, i / fps, K, f"{i:06d}", rgb_loader=(lambda im=im: im.copy()),
                            depth_loader=(lambda d=d: d.copy()), T_wc=T))
    return Sequence(name, "memory", frames)


def texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(base, (w, h), interpolation=cv2.INTER_NEAREST)


# ------------------------------------------------------------------------------------------------ identity


def test_one_subframe_zero_exposure_reproduces_demo_exactly(tmp_path):
    seq = small_demo(3)
    res = synthesize(seq, SynthConfig(subframes=1, exposure=0.0), tmp_path / "o", progress=False)
    for f, rec in zip(seq, res.manifest["frames"]):
        out = read_rgb(tmp_path / "o" / rec["files"][0])
        assert np.array_equal(out, f.rgb())
        assert np.array_equal(read_rgb(tmp_path / "o" / rec["files"][1]), f.rgb())
        assert rec["blur_path_mean_px"] == 0.0


@pytest.mark.skipif(not SEVEN.is_dir(), reason="shared 7-Scenes data not present")
def test_zero_exposure_reprojection_reproduces_real_frames(tmp_path):
    seq = open_sequence(SEVEN).subset(0, 4)
    res = synthesize(seq, SynthConfig(subframes=4, exposure=0.0), tmp_path / "o", progress=False)
    for f, rec in zip(seq, res.manifest["frames"]):
        assert np.array_equal(read_rgb(tmp_path / "o" / rec["files"][0]), f.rgb())


def test_static_camera_produces_no_blur(tmp_path):
    K = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    img = texture(48, 64)
    depth = np.full((48, 64), 1.5, np.float32)
    T = make_T(rotation_exp(np.array([0.1, -0.2, 0.05])), np.array([0.3, 0.1, -0.2]))
    seq = rgbd_sequence([img] * 3, [depth] * 3, [T] * 3, K)
    res = synthesize(seq, SynthConfig(subframes=8, exposure=1.0), tmp_path / "o", progress=False)
    for rec in res.manifest["frames"]:
        assert np.array_equal(read_rgb(tmp_path / "o" / rec["files"][0]), img)
        assert rec["blur_path_max_px"] == pytest.approx(0.0, abs=1e-9)


# ------------------------------------------------------------------------------------------------ radiance


def test_averaging_preserves_mean_linear_radiance(tmp_path):
    seq = small_demo(2)
    cfg = SynthConfig(subframes=6, exposure=1.0, max_frames=1, start=1)
    res = synthesize(seq, cfg, tmp_path / "o", progress=False)
    rec = res.manifest["frames"][0]
    src = make_source(seq)
    times = pipeline.subframe_times(rec["timestamp_s"], rec["exposure_s"], 6)
    subs = [src.latent(1, float(t)).rgb for t in times]
    blur = srgb8_to_linear(read_rgb(tmp_path / "o" / rec["files"][0]))
    # per-pixel: the output is the linear average (up to 8-bit quantisation), not the sRGB-code average
    mean_lin = np.mean(subs, axis=0)
    assert np.abs(blur - mean_lin).max() < 0.004
    assert abs(blur.mean() - np.mean([s.mean() for s in subs])) < 2e-4
    naive = np.mean([linear_to_srgb8(s).astype(np.float64) for s in subs], axis=0)
    assert np.abs(read_rgb(tmp_path / "o" / rec["files"][0]).astype(float) - naive).max() > 1.0  # gamma matters


# ------------------------------------------------------------------------------------------------ warping


def test_forward_warp_matches_reference_on_real_depth():
    if not SEVEN.is_dir():
        pytest.skip("shared 7-Scenes data not present")
    seq = open_sequence(SEVEN)
    f0, f5 = seq[0], seq[5]
    small = (80, 60)
    rgb = cv2.resize(f0.rgb_linear(), small, interpolation=cv2.INTER_AREA)
    depth = cv2.resize(f0.depth_m(), small, interpolation=cv2.INTER_NEAREST)
    K = f0.intrinsics.scaled(*small).K
    T = np.linalg.inv(f5.T_wc) @ f0.T_wc
    fast = forward_warp(torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(K),
                        torch.from_numpy(T))
    ref = forward_warp_reference(rgb, depth, K, K, T)
    assert np.array_equal(fast[2].numpy(), ref[2])
    assert np.array_equal(fast[0].numpy(), ref[0])
    assert np.allclose(fast[1].numpy(), ref[1], atol=1e-5)


def test_pure_rotation_warp_matches_homography():
    """Under a pure rotation the image moves by K R K⁻¹, whatever the depth."""
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    H, W = 96, 128
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 4.0, size=(H, W)).astype(np.float32)
    R = rotation_exp(np.array([0.0, 0.05, 0.0]))
    T = make_T(R, np.zeros(3))  # T_dst_src
    idx = np.arange(H * W, dtype=np.float64).reshape(H, W, 1)
    out, _, valid = forward_warp(torch.from_numpy(idx), torch.from_numpy(depth), torch.from_numpy(K),
                                 torch.from_numpy(K), torch.from_numpy(T))
    Hm = K @ R @ np.linalg.inv(K)
    for v, u in [(10, 10), (47, 63), (80, 100)]:
        p = Hm @ np.array([u, v, 1.0])
        ut, vt = int(round(p[0] / p[2])), int(round(p[1] / p[2]))
        assert valid[vt, ut]
        assert out[vt, ut, 0].item() == v * W + u


def test_blur_path_of_pure_rotation_is_analytic():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    depth = np.full((480, 640), 2.0)
    alpha = np.radians(3.0)
    poses = np.stack([make_T(rotation_exp(np.array([0.0, a, 0.0])), np.zeros(3))
                      for a in np.linspace(-alpha / 2, alpha / 2, 17)])
    T_mid = np.eye(4)
    pl = pipeline.blur_path_lengths(depth, K, T_mid, poses, step_px=8)
    # the point at the image centre (the grid has a sample at (324, 244), near the centre) travels
    # fx·(tan(θ + α/2) − tan(θ − α/2)) with θ its viewing angle
    ys, xs = np.mgrid[4:480:8, 4:640:8]
    theta = np.arctan((xs - 319.5) / 500.0).ravel()
    analytic = 500.0 * (np.tan(theta + alpha / 2) - np.tan(theta - alpha / 2))
    # vertical motion of off-axis rows makes the path slightly curved; compare where it is a straight line
    row = (ys.ravel() == 244)
    assert np.allclose(pl[row], analytic[row], rtol=1e-3)
    assert np.allclose(pl, analytic, rtol=0.05)


def test_fill_holes_uses_background():
    rgb = torch.zeros(5, 5, 1)
    depth = torch.zeros(5, 5)
    valid = torch.zeros(5, 5, dtype=torch.bool)
    rgb[:, :2] = 1.0; depth[:, :2] = 1.0; valid[:, :2] = True      # near surface, value 1
    rgb[:, 3:] = 2.0; depth[:, 3:] = 5.0; valid[:, 3:] = True      # far surface, value 2
    out, d = fill_holes(rgb, depth, valid)
    assert torch.all(out[:, 2, 0] == 2.0) and torch.all(d[:, 2] == 5.0)


# ------------------------------------------------------------------------------------------------ defocus


def test_defocus_identity_at_focus_and_thin_lens_growth():
    lens = ThinLens(focal_length_mm=16, f_number=1.4, focus_m=1.2)
    img = srgb8_to_linear(texture(60, 80, seed=3))
    out, r = apply_defocus(img, np.full((60, 80), 1.2, np.float32), lens, fx_px=500.0)
    assert np.array_equal(out, img) and r.max() < 1e-6  # float32 depth: 1.2 is not exactly 1.2
    d = np.array([0.5, 0.8, 1.2, 2.0, 4.0, 8.0])
    c = coc_diameter_px(d, lens, 500.0)
    f = 0.016
    assert np.allclose(c, 500.0 * f / (1.4 * (1.2 - f)) * np.abs(d - 1.2) / d)
    assert c[2] == 0 and np.all(np.diff(c[2:]) > 0) and np.all(np.diff(c[:3]) < 0)


def test_disc_kernel_second_moment_and_defocus_spread():
    for r in (1.5, 3.0, 6.0):
        k = disc_kernel(r)
        R = k.shape[0] // 2
        y, x = np.mgrid[-R:R + 1, -R:R + 1]
        assert k.sum() == pytest.approx(1.0, abs=1e-6)
        assert (k * (x**2 + y**2)).sum() == pytest.approx(r * r / 2, rel=0.05)  # uniform disc: E[ρ²] = r²/2
    # an impulse at increasing depth behind the focus plane spreads more, as the CoC says
    lens = ThinLens(16, 1.4, 1.0)
    spreads = []
    for depth in (2.0, 4.0, 8.0):
        img = np.zeros((61, 61, 3), np.float32)
        img[30, 30] = 1.0
        out, r = apply_defocus(img, np.full((61, 61), depth, np.float32), lens, fx_px=1500.0)
        y, x = np.mgrid[-30:31, -30:31]
        spreads.append(float((out[..., 0] * (x**2 + y**2)).sum() / out[..., 0].sum()))
        # disc of radius c/2: E[ρ²] = r²/2, plus 1/6 px² from integrating over square pixels
        expect = (coc_diameter_px(np.array([depth]), lens, 1500.0)[0] / 2) ** 2 / 2 + 1 / 6
        assert spreads[-1] == pytest.approx(expect, rel=0.05)
    assert spreads[0] < spreads[1] < spreads[2]


# ------------------------------------------------------------------------------------------------ real data


@pytest.mark.skipif(not SEVEN.is_dir(), reason="shared 7-Scenes data not present")
def test_real_7scenes_blur_lowers_sharpness_and_grows_with_exposure(tmp_path):
    seq = open_sequence(SEVEN).subset(20, 30)
    sharp_scores, stats = {}, {}
    for e in (0.5, 2.0):
        res = synthesize(seq, SynthConfig(subframes=8, exposure=e, start=3, max_frames=4), tmp_path / f"e{e}",
                         progress=False)
        recs = res.manifest["frames"]
        sharp_scores[e] = [lap_var(read_rgb(tmp_path / f"e{e}" / r["files"][0])) for r in recs]
        stats[e] = np.mean([r["blur_path_mean_px"] for r in recs])
        for r in recs:
            src = seq[r["index"]].rgb()
            assert lap_var(read_rgb(tmp_path / f"e{e}" / r["files"][0])) < lap_var(src)
    assert stats[2.0] > stats[0.5] > 0
    assert np.mean(sharp_scores[2.0]) < np.mean(sharp_scores[0.5])
    # read back through the TUM reader: poses to 1e-9, exposure poses attached, sharp ground truth present
    back = read_tum(tmp_path / "e2.0")
    assert len(back) == 4
    gt_written = read_tum_trajectory(tmp_path / "e2.0" / "groundtruth.txt")
    for k, (f, r) in enumerate(zip(back, res.manifest["frames"])):
        assert np.allclose(f.T_wc, seq.pose_at(r["timestamp_s"]), atol=1e-9)
        assert np.allclose(f.T_wc, gt_written.T_wc[k], atol=1e-12)
        assert f.T_wc_exposure_start is not None and f.has_sharp and f.has_depth
        # depth is integrated over the exposure (sensor.depth_integration): the real sensor's holes stay, the
        # values move only where surfaces move during the exposure (edges)
        d, real = f.depth_m(), seq[r["index"]].depth_m()
        assert np.all(d[real == 0] == 0)
        assert np.median(np.abs(d[real > 0] - real[real > 0])) < 0.005


# ------------------------------------------------------------------------------------------------ behaviour


def test_deterministic_for_a_seed(tmp_path):
    seq = small_demo(2)
    cfg = dict(subframes=3, exposure=1.0, noise=True, schedule="random", exposure_min=0.2)
    synthesize(seq, SynthConfig(seed=7, **cfg), tmp_path / "a", progress=False)
    synthesize(seq, SynthConfig(seed=7, **cfg), tmp_path / "b", progress=False)
    synthesize(seq, SynthConfig(seed=8, **cfg), tmp_path / "c", progress=False)
    for name in sorted(p.name for p in (tmp_path / "a" / "rgb").iterdir()):
        a = (tmp_path / "a" / "rgb" / name).read_bytes()
        assert a == (tmp_path / "b" / "rgb" / name).read_bytes()
        assert a != (tmp_path / "c" / "rgb" / name).read_bytes()


def test_resume_after_interruption(tmp_path, monkeypatch):
    seq = small_demo(4)
    cfg = SynthConfig(subframes=2, exposure=0.5)
    synthesize(seq, cfg, tmp_path / "full", progress=False)
    real = pipeline._synthesize_frame
    calls = []

    def flaky(seq_, ctx, cfg_, i, out):
        calls.append(i)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(seq_, ctx, cfg_, i, out)

    monkeypatch.setattr(pipeline, "_synthesize_frame", flaky)
    with pytest.raises(KeyboardInterrupt):
        synthesize(seq, cfg, tmp_path / "part", progress=False)
    with pytest.raises(ConfigError, match="--resume"):
        synthesize(seq, cfg, tmp_path / "part", progress=False)
    with pytest.raises(ConfigError, match="different configuration"):
        synthesize(seq, SynthConfig(subframes=3), tmp_path / "part", resume=True, progress=False)
    calls.clear()
    monkeypatch.setattr(pipeline, "_synthesize_frame", real)
    counted = []
    monkeypatch.setattr(pipeline, "_synthesize_frame", lambda *a: counted.append(a[3]) or real(*a))
    synthesize(seq, cfg, tmp_path / "part", resume=True, progress=False)
    assert counted == [2, 3]
    for sub in ("rgb", "sharp", "depth"):
        for p in sorted((tmp_path / "full" / sub).iterdir()):
            assert p.read_bytes() == (tmp_path / "part" / sub / p.name).read_bytes()
    for txt in ("rgb.txt", "groundtruth.txt", "exposure.txt"):
        assert (tmp_path / "full" / txt).read_text().splitlines()[2:] == \
            (tmp_path / "part" / txt).read_text().splitlines()[2:]


def test_pairs_mode(tmp_path):
    seq = small_demo(4)
    synthesize(seq, SynthConfig(subframes=3, exposure=1.0, pairs=True, seed=3), tmp_path / "p", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "p" / "pairs.csv")))
    assert len(rows) == 4
    assert {r["blur_type"] for r in rows} <= {"motion", "defocus", "mixed"}
    for r in rows:
        assert (tmp_path / "p" / r["sharp"]).is_file() and (tmp_path / "p" / r["blur"]).is_file()
        assert float(r["blur_amount_px"]) >= 0
        if r["blur_type"] == "defocus":
            assert float(r["exposure_s"]) == 0.0
    assert not (tmp_path / "p" / "rgb.txt").exists()
    assert json.loads((tmp_path / "p" / "manifest.json").read_text())["config"]["pairs"] is True


def test_bursts_schedule_mixes_sharp_and_blurry(tmp_path):
    seq = small_demo(6)
    res = synthesize(seq, SynthConfig(subframes=3, exposure=1.0, schedule="bursts", burst_every=3, burst_length=1),
                     tmp_path / "o", progress=False)
    fr = res.manifest["frames"]
    assert [r["exposure_fraction"] > 0 for r in fr] == [True, False, False, True, False, False]
    for r, f in zip(fr, seq):
        same = np.array_equal(read_rgb(tmp_path / "o" / r["files"][0]), f.rgb())
        assert same == (r["exposure_fraction"] == 0)


def test_bursts_phase_from_the_seed_and_exposure_between_bursts():
    rng = np.random.default_rng(0)
    cfg = SynthConfig(exposure=1.0, exposure_min=0.2, schedule="bursts", burst_every=10, burst_length=3, burst_phase=4)
    fr = [pipeline.exposure_fraction(cfg, i, rng) for i in range(20)]
    assert fr == [1.0 if (i - 4) % 10 < 3 else 0.2 for i in range(20)]
    phases = {pipeline.burst_phase(SynthConfig(schedule="bursts", burst_phase=None, seed=s)) for s in range(12)}
    assert len(phases) > 3 and all(0 <= p < 30 for p in phases)  # seeds place bursts differently
    assert pipeline.burst_phase(SynthConfig(schedule="bursts", burst_phase=None, seed=5)) == \
        pipeline.burst_phase(SynthConfig(schedule="bursts", burst_phase=None, seed=5))
    with pytest.raises(ValueError, match="burst"):
        SynthConfig(schedule="bursts", burst_every=4, burst_length=5)


def test_defocus_bursts_defocus_only_the_burst_frames(tmp_path):
    """defocus_schedule=bursts: the burst frames are out of focus and the others are not; with exposure_min =
    exposure no frame gets motion blur of its own beyond the common exposure."""
    seq = small_demo(6)
    cfg = SynthConfig(subframes=1, exposure=0.0, schedule="bursts", burst_every=3, burst_length=1, defocus=True,
                      defocus_schedule="bursts", focal_length_mm=35.0, f_number=1.4, focus_m=0.4)
    res = synthesize(seq, cfg, tmp_path / "o", progress=False)
    fr = res.manifest["frames"]
    assert [r["defocus_radius_mean_px"] > 0.5 for r in fr] == [True, False, False, True, False, False]
    assert [r["blur_type"] for r in fr] == ["defocus", "none", "none", "defocus", "none", "none"]
    for r, f in zip(fr, seq):  # in focus and not exposed: the frame itself
        assert np.array_equal(read_rgb(tmp_path / "o" / r["files"][0]), f.rgb()) == (r["blur_type"] == "none")
    with pytest.raises(ValueError, match="schedule=bursts"):
        SynthConfig(defocus=True, defocus_schedule="bursts")
    with pytest.raises(ValueError, match="defocus_schedule"):
        SynthConfig(defocus=True, defocus_schedule="sometimes")


def test_refuses_to_write_into_input_and_defocus_without_depth(tmp_path):
    seq = small_demo(2)
    synthesize(seq, SynthConfig(subframes=1, exposure=0.0), tmp_path / "o", progress=False)
    tum = read_tum(tmp_path / "o")
    with pytest.raises(ConfigError, match="differ"):
        synthesize(tum, SynthConfig(), tmp_path / "o", progress=False)
    frames = [Frame(i, i / 30, seq.intrinsics, f"{i}", rgb_loader=seq[i].rgb) for i in range(2)]
    video_like = Sequence("v", "memory", frames)
    with pytest.raises(ConfigError, match="depth"):
        synthesize(video_like, SynthConfig(defocus=True), tmp_path / "v", progress=False)


def test_flow_path_interpolates_translation(tmp_path):
    """Plain video: a texture translating by 6 px per frame; the mid-exposure latent at τ=½ is shifted by 3 px."""
    base = texture(80, 120, seed=5)
    shift = 6
    ims = [np.roll(base, shift * k, axis=1) for k in range(3)]
    K = Intrinsics(120, 80, 100, 100, 59.5, 39.5)
    frames = [Frame(i, i / 30, K, f"{i}", rgb_loader=(lambda im=im: im.copy())) for i, im in enumerate(ims)]
    seq = Sequence("v", "memory", frames)
    src = make_source(seq, "flow")
    lat = src.latent(0, 0.5 / 30)
    expect = srgb8_to_linear(np.roll(base, shift // 2, axis=1))
    inner = (slice(10, -10), slice(15, -15))
    assert np.abs(lat.rgb[inner] - expect[inner]).mean() < 0.02
    assert np.array_equal(src.latent(1, 1 / 30).rgb, srgb8_to_linear(ims[1]))
    res = synthesize(seq, SynthConfig(subframes=5, exposure=1.0), tmp_path / "o", progress=False)
    assert res.manifest["source"] == "flow"
    r = res.manifest["frames"][1]
    assert r["blur_path_mean_px"] == pytest.approx(shift, rel=0.2)


@pytest.mark.skipif(not SEVEN.is_dir(), reason="shared 7-Scenes data not present")
def test_tum_input_is_never_modified(tmp_path):
    import hashlib

    from blurbench.datasets.tum import export_tum

    src = export_tum(open_sequence(SEVEN).subset(0, 5), tmp_path / "rgbd_dataset_freiburg1_demo")
    def digest():
        return {p.relative_to(src): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(src.rglob("*"))
                if p.is_file()}
    before = digest()
    seq = open_sequence(src)
    assert seq.format == "tum" and seq.has_depth and seq.has_poses
    res = synthesize(seq, SynthConfig(subframes=4, exposure=1.0, defocus=True, noise=True), tmp_path / "o",
                     progress=False)
    assert digest() == before
    assert res.manifest["source"] == "reprojection" and len(res.manifest["frames"]) == 5
    assert all(r["defocus_radius_max_px"] > 0 for r in res.manifest["frames"])


def test_exposure_in_seconds_and_schedules(tmp_path):
    seq = small_demo(4)
    res = synthesize(seq, SynthConfig(subframes=3, exposure_s=0.01), tmp_path / "a", progress=False)
    assert all(r["exposure_s"] == pytest.approx(0.01) for r in res.manifest["frames"])
    res = synthesize(seq, SynthConfig(subframes=3, exposure=0.8, exposure_min=0.2, schedule="random", seed=1),
                     tmp_path / "b", progress=False)
    fr = [r["exposure_fraction"] for r in res.manifest["frames"]]
    assert all(0.2 - 1e-6 <= f <= 0.8 + 1e-6 for f in fr) and len(set(np.round(fr, 6))) == 4
    with pytest.raises(ValueError):
        SynthConfig(schedule="sometimes")


def test_workers_give_identical_outputs(tmp_path):
    seq = open_sequence("demo", width=64, height=48, num_frames=6).subset(1, 6)
    cfg = dict(subframes=3, exposure=1.0, noise=True, schedule="random", seed=4)
    one = synthesize(seq, SynthConfig(**cfg), tmp_path / "one", progress=False)
    two = synthesize(seq, SynthConfig(workers=2, **cfg), tmp_path / "two", progress=False)
    assert [r["index"] for r in two.manifest["frames"]] == [0, 1, 2, 3, 4]
    for a, b in zip(one.manifest["frames"], two.manifest["frames"]):
        for f in a["files"]:
            assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes()
    assert (tmp_path / "one" / "groundtruth.txt").read_text().splitlines()[2:] == \
        (tmp_path / "two" / "groundtruth.txt").read_text().splitlines()[2:]
    mem = Sequence("m", "memory", list(seq.frames))
    with pytest.raises(ConfigError, match="workers"):
        synthesize(mem, SynthConfig(workers=2, **cfg), tmp_path / "mem", progress=False)
