"""blurbench.slam.frontend: the detector file, threshold policies, routing into sharp / deblurred / failed on real
photographs and the real GoPro pair, the failure rule, the blur field from exposure poses (the motion model itself:
tests/test_motion.py)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from blurbench.color import linear_to_srgb8, srgb8_to_linear
from blurbench.errors import ConfigError, DataFormatError, DataMissingError
from blurbench.geometry import make_T, rotation_exp
from blurbench.metrics import MetricUnavailable
from blurbench.slam import deblur as D
from blurbench.slam import frontend as FE
from blurbench.motion import exposure_poses
from blurbench.slam.frontend import (Detector, FrontendConfig, RelativeThreshold, Router, deblur_failed, laplacian_ratio,
                                     scaled_toward_zero)

ROOT = FE._REPO_DETECTOR.parents[2]


def _photo(name: str, w: int = 320, h: int = 240) -> np.ndarray:
    import skimage.data

    img = getattr(skimage.data, name)()
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _line_blur(img8: np.ndarray, length: float, angle_deg: float):
    """Blur in linear light through our forward model with a uniform linear motion; returns (blurry, field)."""
    H, W = img8.shape[:2]
    n = D.auto_samples(length, max_samples=99)  # about one sample per pixel of motion
    t = (np.arange(n) + 0.5) / n - 0.5
    a = math.radians(angle_deg)
    field = D.uniform_field(H, W, np.stack([length * t * math.cos(a), length * t * math.sin(a)], -1))
    return linear_to_srgb8(D.blur_with_field(srgb8_to_linear(img8), field).numpy()), field


# -- detector -------------------------------------------------------------------------------------------------------


def test_default_detector_is_the_committed_study_result_and_the_package_copy_matches():
    det = Detector.default()
    committed = json.loads((ROOT / "reports" / "study" / "detector.json").read_text())
    packaged = json.loads((ROOT / "blurbench" / "data" / "detector_default.json").read_text())
    assert committed == packaged  # the lead ships the copy as package data: keep them equal
    assert det.metric == committed["metric"] and det.threshold == committed["threshold"]
    assert det.sharpness_threshold == committed["threshold"] and not det.lower_better
    img = _photo("astronaut")
    from blurbench.metrics import create_metric

    assert det.score(img) == create_metric(committed["metric"])(img)


def test_default_detector_falls_back_to_the_package_copy(monkeypatch, tmp_path):
    monkeypatch.setattr(FE, "_REPO_DETECTOR", tmp_path / "not-a-checkout" / "detector.json")
    det = Detector.default()
    assert det.source.endswith("detector_default.json") and det.metric == Detector.default().metric


def test_detector_file_errors(tmp_path):
    with pytest.raises(DataMissingError, match="rank-metrics"):
        Detector.from_json(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(DataFormatError, match="bad.json"):
        Detector.from_json(bad)
    good = {"schema": FE.DETECTOR_SCHEMA, "metric": "s3", "lower_better": False, "threshold": 0.3,
            "blurry_when": "below"}
    for change, msg in (({"schema": "other"}, "schema"), ({"threshold": "x"}, "threshold"),
                        ({"metric": "s33"}, "did you mean s3"), ({"lower_better": True}, "lower_better"),
                        ({"blurry_when": "above"}, "contradicts"), ({"blurry_when": "under"}, "blurry_when")):
        p = tmp_path / "d.json"
        p.write_text(json.dumps({**good, **change}))
        with pytest.raises(DataFormatError, match=msg) as e:
            Detector.from_json(p)
        assert "d.json" in str(e.value)
    # a deep metric whose package / weights are not here: say which files and where
    p.write_text(json.dumps({**good, "metric": "pyiqa:arniqa-csiq"}))
    from blurbench.metrics.deep import _pyiqa_available

    if _pyiqa_available("arniqa-csiq")[0]:
        pytest.skip("pyiqa and the ARNIQA weights are installed here")
    with pytest.raises(MetricUnavailable, match="ARNIQA.pth") as e:
        Detector.from_json(p)
    assert "d.json" in str(e.value)


def test_lower_is_better_detector_normalises_polarity():
    det = Detector("blur_effect", lower_better=True, threshold=0.35, blurry_when="above")
    sharp = _photo("camera")
    blurry, _ = _line_blur(sharp, 15, 20)
    s_sharp, s_blur = det.score(sharp), det.score(blurry)
    assert s_blur > s_sharp  # blur effect grows with blur
    assert det.sharpness(s_sharp) > det.sharpness(s_blur) and det.sharpness_threshold == -0.35
    assert det.is_blurry(s_blur) == (s_blur > 0.35) and det.is_blurry(s_sharp) == (s_sharp > 0.35)
    # severe level on this scale: 0.35 + (1 - 0.45/0.81)·0.35 in native units
    r = Router(FrontendConfig(), detector=det, deblurrer=D.NoDeblurrer())
    assert -r.fail_threshold(det.sharpness_threshold) == pytest.approx(0.35 * (2 - 0.45 / 0.81))


# -- routing --------------------------------------------------------------------------------------------------------


S3_THRESHOLD = 0.3342000825986075
"""The first study's S3 threshold: the routing tests use that detector at its fixed threshold (what they check is
the routing, not the committed detector, whose threshold policy is relative: see the policy tests below)."""


def _s3(threshold: float = S3_THRESHOLD) -> Detector:
    return Detector("s3", False, threshold)


def test_router_on_a_photograph_sharp_deblurred_and_failed():
    sharp = _photo("astronaut")
    router = Router(FrontendConfig(threshold_policy="fixed"), detector=_s3())
    d = router.route(sharp)
    assert d.frame_class == "sharp" and d.deblurred is None and d.laplacian_ratio is None
    assert d.sharpness >= d.threshold == pytest.approx(S3_THRESHOLD)

    blurry, field = _line_blur(sharp, 15, 30)  # known kernel
    d = router.route(blurry, field=field)
    assert d.blurry and d.score < d.threshold
    assert d.frame_class == "deblurred" and d.laplacian_ratio < 0.99
    assert d.deblurred.dtype == np.uint8 and d.deblurred.shape == sharp.shape
    assert router.detector.score(d.deblurred) > d.score  # deblurring made it sharper by the detector, too
    assert {"score", "field", "deblur", "check", "total"} <= set(d.timings)

    # severely blurred and a deblurrer that cannot help: failed (ratio 1 > 0.99, score below the severe level)
    severe, _ = _line_blur(_photo("chelsea"), 15, 30)
    r0 = Router(FrontendConfig(deblurrer="none", threshold_policy="fixed"), detector=_s3())
    d = r0.route(severe)
    assert d.laplacian_ratio == pytest.approx(1.0) and d.sharpness < d.fail_threshold
    assert d.frame_class == "failed" and not d.tracked
    assert d.fail_threshold == pytest.approx(scaled_toward_zero(S3_THRESHOLD, 0.45 / 0.81))
    # ...the same frame with its kernel known is deblurred
    severe, field = _line_blur(_photo("chelsea"), 15, 30)
    assert Router(FrontendConfig(threshold_policy="fixed"), detector=_s3()).route(
        severe, field=field).frame_class == "deblurred"


class _NoiseAmplifier:
    """A 'deblurrer' that only amplifies noise: it adds pixel noise and sharpens nothing."""

    def __init__(self, sigma: float = 0.01):
        self.rng = np.random.default_rng(0)
        self.sigma = sigma

    def deblur(self, rgb_linear, field=None, depth_m=None):
        x = np.asarray(rgb_linear, dtype=np.float32)
        return np.clip(x + self.rng.normal(0, self.sigma, x.shape).astype(np.float32), 0, 1)


def test_success_test_fails_a_deblurrer_that_only_amplifies_noise():
    severe, field = _line_blur(_photo("chelsea"), 15, 30)
    noisy = _NoiseAmplifier()
    paper = Router(FrontendConfig(success_test="paper"), deblurrer=noisy)
    d = paper.route(severe, field=field)
    assert d.laplacian_ratio < 0.99 and d.frame_class == "deblurred"  # the raw ratio takes noise for sharpening
    robust = Router(FrontendConfig(), deblurrer=_NoiseAmplifier())
    d = robust.route(severe, field=field)
    assert d.laplacian_ratio > 0.9 and d.sharpness < d.fail_threshold and d.frame_class == "failed"
    # a real deblurrer with the true kernel still passes both tests
    for test in ("robust", "paper"):
        d = Router(FrontendConfig(success_test=test)).route(severe, field=field)
        assert d.frame_class == "deblurred" and d.laplacian_ratio < 0.8
    # and a deblurrer that does nothing fails both
    for test in ("robust", "paper"):
        d = Router(FrontendConfig(success_test=test, deblurrer="none")).route(severe, field=field)
        assert d.frame_class == "failed"
    with pytest.raises(ConfigError, match="success_test"):
        FrontendConfig(success_test="magic")


def test_robust_laplacian_ratio_ignores_pixel_noise():
    img = _photo("astronaut")
    rng = np.random.default_rng(1)
    noisy = np.clip(img.astype(np.float64) + rng.normal(0, 8, img.shape), 0, 255).astype(np.uint8)
    assert laplacian_ratio(img, noisy) < 0.7  # the paper's ratio: noise looks like sharpening
    assert laplacian_ratio(img, noisy, sigma_px=2.0) == pytest.approx(1.0, abs=0.05)
    blurry, _ = _line_blur(img, 9, 0)
    assert laplacian_ratio(blurry, img, sigma_px=2.0) < 0.6  # real sharpening still shows


def test_router_on_the_real_gopro_pair(shared_data):
    from blurbench.io import read_rgb

    folder = shared_data / "gopro_pairs"
    if not folder.is_dir():
        pytest.skip("gopro_pairs not available")
    sharp = read_rgb(folder / "sharp" / "Flower1.png")[200:440, 480:800]  # native-resolution 320x240 crop
    blurry = read_rgb(folder / "blur" / "Flower1.png")[200:440, 480:800]
    router = Router()
    ds, db = router.route(sharp), router.route(blurry)
    assert ds.frame_class == "sharp"
    assert db.blurry and db.score < ds.score
    # no motion estimate: the non-blind deblurrer keeps the image; the frame is not severely blurred, so it is
    # still tracked (class deblurred) as in the authors' rule
    assert db.laplacian_ratio == pytest.approx(1.0) and db.sharpness > db.fail_threshold
    assert db.frame_class == "deblurred"
    assert laplacian_ratio(blurry, sharp) < 0.5  # the real sharp frame is what a perfect deblurrer would give


def test_ablation_modes():
    sharp = _photo("astronaut")
    off = Router(FrontendConfig(blur_handling="off"))
    assert off.detector is None and off.deblurrer is None
    d = off.route(_line_blur(sharp, 25, 0)[0])
    assert d.frame_class == "sharp" and d.score is None
    allr = Router(FrontendConfig(blur_handling="all"))
    assert allr.detector is None
    d = allr.route(sharp)  # even a sharp frame is deblurred (here with no kernel known: unchanged)
    assert d.frame_class == "deblurred" and d.score is None and d.deblurred is not None
    blurry, field = _line_blur(sharp, 11, 60)
    d = allr.route(blurry, field=field)
    assert d.frame_class == "deblurred" and d.laplacian_ratio < 0.99
    with pytest.raises(ConfigError, match="blur_handling"):
        FrontendConfig(blur_handling="some")


def test_router_builds_the_field_from_exposure_poses():
    sharp = _photo("astronaut")
    K = np.array([[260.0, 0, 159.5], [0, 260, 119.5], [0, 0, 1]])
    depth = np.full((240, 320), 1.5, np.float32)
    T_prev = np.eye(4)
    T_mid = make_T(rotation_exp(np.array([0.02, 0.08, 0.0])), np.array([0.01, 0.0, 0.0]))
    ex = exposure_poses(T_mid, T_prev, 0.6, 1.0)  # 0.6 of the interval to the previous pose
    field = D.motion_blur_field(depth, K, ex.T_c_start_c_mid, ex.T_c_end_c_mid, None)
    blurry = linear_to_srgb8(D.blur_with_field(srgb8_to_linear(sharp), field).numpy())
    d = Router(FrontendConfig(threshold_policy="fixed"), detector=_s3()).route(blurry, depth_m=depth, K=K,
                                                                                exposure=ex)
    assert d.blurry and d.frame_class == "deblurred" and d.laplacian_ratio < 0.99
    err = lambda a: np.mean((a.astype(float) - sharp) ** 2)  # noqa: E731
    assert err(d.deblurred) < 0.7 * err(blurry)


# -- the failure rule and threshold policies ------------------------------------------------------------------------


def test_failure_rule_on_hand_made_values():
    t = 0.81 * 0.45 / 0.81  # ARNIQA: severe below 0.45
    assert deblur_failed(1.00, 0.30, t)  # did not sharpen and severely blurry
    assert not deblur_failed(0.98, 0.30, t)  # sharpened
    assert not deblur_failed(0.99, 0.30, t)  # exactly at the ratio limit: not failed (strictly above)
    assert not deblur_failed(1.20, 0.46, t)  # not severe
    assert not deblur_failed(1.20, 0.45, t)  # exactly at the severe level: not failed (strictly below)
    assert deblur_failed(1.20, 0.449, t)
    assert not deblur_failed(5.0, None, t)  # no score (blur_handling=all): cannot be severe
    assert deblur_failed(0.995, 0.1, t, max_ratio=0.999) is False
    assert FE.scaled_toward_zero(0.81, FE.DEFAULT_FAIL_FRACTION) == pytest.approx(0.45)
    assert FE.scaled_toward_zero(-2.0, 0.5) == pytest.approx(-3.0)  # stricter below a negative threshold


def test_laplacian_ratio_matches_opencv():
    a = _photo("astronaut")
    b, _ = _line_blur(a, 9, 45)
    g = lambda x: (x.astype(np.float64) / 255) @ np.array([0.2989, 0.5870, 0.1140])  # noqa: E731
    ref = cv2.Laplacian(g(b), cv2.CV_64F, ksize=1).var() / cv2.Laplacian(g(a), cv2.CV_64F, ksize=1).var()
    assert laplacian_ratio(b, a) == pytest.approx(ref, rel=1e-9)
    assert laplacian_ratio(b, a) < 1 < laplacian_ratio(a, b)
    flat = np.full((20, 20, 3), 128, np.uint8)
    assert laplacian_ratio(flat, flat) == 1.0 and laplacian_ratio(a[:20, :20], flat) == math.inf


class _Fixed:
    sharpness_threshold = 0.45


def test_relative_threshold_on_a_synthetic_score_stream():
    # sharpness drifting with content between 0.33 and 0.57 (a fixed 0.45 threshold calls the dull stretch blurry),
    # with blur dips to 0.6x the content's level at known frames, and a burst of 12 blurry frames. The drift over one
    # window (at most 0.12·2π·30/300 ≈ 0.075, 17 % of 0.45) stays inside the policy's 20 % margin.
    n = 300
    k = np.arange(n)
    content = 0.45 + 0.12 * np.sin(2 * np.pi * k / 300)
    blurry = np.zeros(n, bool)
    blurry[[20, 41, 77, 90, 133, 170, 201, 260]] = True
    blurry[100:112] = True
    blurry[220:232] = True
    s = np.where(blurry, 0.6 * content, content)
    pol = RelativeThreshold(ratio=0.8, window=30, percentile=90, warmup=5)
    calls = []
    for i in range(n):
        thr = pol.threshold(_Fixed())
        if i < 5:
            assert thr == 0.45  # warm-up: the fixed threshold
        calls.append(s[i] < thr)
        pol.update(s[i])
    calls = np.array(calls)
    assert np.array_equal(calls[5:], blurry[5:])  # every dip, the whole burst, nothing else
    fixed_calls = s < 0.45
    assert (fixed_calls & ~blurry).sum() > 40  # the fixed threshold misfires on the dull content
    pol.reset()
    assert pol.reference() is None
    with pytest.raises(ConfigError):
        RelativeThreshold(ratio=1.5)
    with pytest.raises(ConfigError, match="did you mean relative"):
        FE.create_threshold_policy("relativ")


def test_relative_policy_in_the_router_catches_blur_the_fixed_threshold_misses():
    # a blur the S3 detector calls sharp (above its fixed threshold) but that is far below the stream
    sharp = _photo("astronaut")
    mild, _ = _line_blur(sharp, 5, 0)
    fixed = Router(FrontendConfig(threshold_policy="fixed"), detector=_s3(), deblurrer=D.NoDeblurrer())
    assert fixed.route(mild).frame_class == "sharp"
    rel = Router(FrontendConfig(threshold_policy="relative", relative_ratio=0.8), detector=_s3(),
                 deblurrer=D.NoDeblurrer())
    for dx in range(6):  # recent sharp frames: the same scene, shifted
        assert rel.route(np.ascontiguousarray(np.roll(sharp, 3 * dx, axis=1))).frame_class == "sharp"
    d = rel.route(mild)
    assert d.blurry and d.frame_class == "deblurred"
    assert d.threshold == pytest.approx(0.8 * np.percentile(
        [fixed.detector.score(np.ascontiguousarray(np.roll(sharp, 3 * dx, axis=1))) for dx in range(6)], 90))


def test_the_default_policy_is_the_detector_files_and_options_override_it(tmp_path):
    """Unset options take the committed detector's threshold_policy (the policy its study chose); a file without
    one gives the documented defaults; an option set by the user wins over the file."""
    from blurbench.slam.config import DEFAULT_RELATIVE_PERCENTILE, DEFAULT_RELATIVE_RATIO, DEFAULT_THRESHOLD_POLICY

    committed = json.loads((ROOT / "reports" / "study" / "detector.json").read_text())
    rec = committed["threshold_policy"]
    r = Router()
    assert r.policy.name == rec["name"]
    if rec["name"] == "relative":
        assert (r.policy.ratio, r.policy.percentile) == (pytest.approx(rec["ratio"]), rec["percentile"])
        assert rec["ratio"] != DEFAULT_RELATIVE_RATIO  # the file's figure, not the fallback, is what runs
    assert Router(FrontendConfig(relative_ratio=0.7)).policy.ratio == 0.7
    assert isinstance(Router(FrontendConfig(threshold_policy="fixed")).policy, FE.FixedThreshold)
    bare = {k: committed[k] for k in ("schema", "metric", "lower_better", "threshold")}
    (tmp_path / "d.json").write_text(json.dumps(bare))
    r = Router(FrontendConfig(detector=str(tmp_path / "d.json")))
    assert (r.policy.name, r.policy.ratio, r.policy.percentile) == (DEFAULT_THRESHOLD_POLICY, DEFAULT_RELATIVE_RATIO,
                                                                    DEFAULT_RELATIVE_PERCENTILE)


def test_lazy_field_first_frame_and_checkpoint_state():
    sharp = _photo("astronaut")
    severe, field = _line_blur(_photo("chelsea"), 15, 30)
    calls = []

    def field_fn():
        calls.append(1)
        return field

    r = Router(deblurrer=D.NoDeblurrer())
    assert r.route(sharp, field_fn).frame_class == "sharp" and not calls  # sharp frames never build a field
    assert r.route(severe, field_fn).frame_class == "failed" and calls == [1]
    d = r.route(severe, field_fn, first=True)  # the first frame anchors the run: never failed, no field
    assert d.frame_class == "deblurred" and calls == [1]
    rel = Router(policy=FE.make_threshold_policy("relative", None, ratio=0.8, window=10), mode="detector")
    for _ in range(4):
        rel.route(sharp)
    state = rel.state_dict()
    assert state["policy"] == "relative" and len(state["history"]) == 4
    again = Router(policy=FE.make_threshold_policy("relative", ratio=0.8, window=10))
    again.load_state_dict(state)
    assert again.policy.reference() is None and list(again.policy._history) == state["history"]  # warm-up: 5
    assert isinstance(FE.make_threshold_policy("fixed", None, ratio=0.8, window=30), FE.FixedThreshold)
    assert Router(mode="off").route(severe).frame_class == "sharp"
    black = Router().route(np.zeros((240, 320, 3), np.uint8))  # nothing to deblur or track on
    assert black.frame_class == "failed" and black.laplacian_ratio == 1.0
    tiny = Router().route(np.full((8, 8, 3), 99, np.uint8))  # S3 is undefined below its block size
    assert tiny.frame_class == "failed" and tiny.score is None
