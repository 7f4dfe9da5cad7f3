"""The sensor model of ``blurbench synthesize`` (``blurbench.synth.sensor``): every effect against its definition, and
its wiring into the pipeline (exposure-integrated depth, manifest, independence of the colour noise)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from blurbench.config import build_config
from blurbench.datasets import open_sequence
from blurbench.datasets.tum import read_tum
from blurbench.errors import ConfigError
from blurbench.io import read_rgb
from blurbench.synth import SynthConfig, synthesize
from blurbench.synth import sensor as S


def K_of(w=160, h=120, f=150.0):
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


# ------------------------------------------------------------------------------------------------ configuration


def test_presets_resolve_and_explicit_values_win():
    ideal = S.SensorConfig().resolved()
    assert not ideal.has_depth_effects and ideal.response == "srgb" and not ideal.auto_exposure
    assert ideal.depth_integration == "exposure"
    k = S.SensorConfig(preset="kinect", depth_noise=2e-3).resolved()
    assert k.depth_noise == 2e-3 and k.depth_quantisation == S.PRESETS["kinect"]["depth_quantisation"]
    assert k.has_depth_effects and k.auto_exposure
    cfg = build_config(SynthConfig, {"sensor.preset": "kinect", "sensor.vignetting": "0.1"})
    assert cfg.sensor.resolved().vignetting == 0.1
    with pytest.raises(ConfigError, match="preset"):
        S.SensorConfig(preset="kinnect")
    with pytest.raises(ConfigError, match="vignetting"):
        S.SensorConfig(vignetting=1.5).resolved()
    with pytest.raises(ConfigError, match="three values"):
        S.SensorConfig(depth_registration_t_m=(0.1, 0.0)).resolved()
    assert json.dumps(ideal.as_dict())  # JSON-safe: the infinite range is written as null
    assert ideal.as_dict()["depth_max_m"] is None


# ------------------------------------------------------------------------------------------------ depth effects


def test_inverse_depth_noise_gives_sigma_z_proportional_to_z_squared():
    rng = np.random.default_rng(0)
    for z in (1.0, 2.5):
        d = np.full((400, 400), z, np.float32)
        out = S.inverse_depth_noise(d, 1.4e-3, 0.0, rng)
        assert np.std(out) == pytest.approx(1.4e-3 * z * z, rel=0.03)
        assert np.mean(out) == pytest.approx(z, abs=3e-4 * z * z)
    assert np.all(S.inverse_depth_noise(np.zeros((4, 4), np.float32), 1e-3, 0.0, rng) == 0)


def test_disparity_quantisation_lands_on_inverse_depth_steps():
    q = 2.85e-3
    d = np.linspace(0.5, 4.0, 5000, dtype=np.float32).reshape(50, 100)
    out = S.inverse_depth_noise(d, 0.0, q, np.random.default_rng(0))
    n = 1.0 / (out.astype(np.float64) * q)
    assert np.allclose(n, np.round(n), atol=1e-3)  # 1/z is a multiple of q
    # the depth step near z is q·z² (to first order) and the error at most half of it
    assert np.all(np.abs(out - d) <= 0.5 * q * d.astype(np.float64) ** 2 * 1.01 + 1e-6)
    levels = np.unique(out[np.abs(d - 3.0) < 0.2])
    assert np.median(np.diff(levels)) == pytest.approx(q * 9.0, rel=0.1)


def test_correlated_noise_keeps_unit_variance_and_correlates_neighbours():
    rng = np.random.default_rng(1)
    white = S.correlated_normal((300, 300), 0.0, rng)
    corr = S.correlated_normal((300, 300), 2.0, rng)
    assert np.std(white) == pytest.approx(1.0, rel=0.02) and np.std(corr) == pytest.approx(1.0, rel=0.05)

    def lag1(x):
        return np.corrcoef(x[:, :-1].ravel(), x[:, 1:].ravel())[0, 1]

    assert abs(lag1(white)) < 0.02
    assert lag1(corr) == pytest.approx(math.exp(-1.0 / (4 * 2.0 ** 2)), abs=0.03)  # Gaussian: exp(-d²/4σ²)


def step_scene(h=40, w=200, z_bg=3.0, z_fg=1.5, lo=100, hi=150):
    d = np.full((h, w), z_bg, np.float32)
    d[:, lo:hi] = z_fg
    return d


def test_projector_shadow_width_and_side():
    f, b = 300.0, 0.075
    d = step_scene()
    width = f * b * (1 / 1.5 - 1 / 3.0)  # 7.5 px
    m = S.projector_shadow_mask(d, f, b)
    cols = np.nonzero(m[0])[0]
    assert cols.max() == 99 and abs(len(cols) - width) <= 1  # left of the foreground, f·b·(1/z_fg − 1/z_bg) wide
    assert not m[:, 100:].any()
    mirrored = S.projector_shadow_mask(d, f, -b)  # projector on the other side: shadow on the right
    cols = np.nonzero(mirrored[0])[0]
    assert cols.min() == 150 and abs(len(cols) - width) <= 1
    assert not S.projector_shadow_mask(np.full((5, 50), 2.0, np.float32), f, b).any()  # a flat wall: no shadow


def test_edge_mask_and_dropout_probability():
    d = step_scene()
    e = S.depth_edge_mask(d)
    assert set(np.nonzero(e[0])[0]) == {99, 100, 149, 150}
    rng = np.random.default_rng(0)
    cfg = S.SensorConfig(depth_edge_dropout=0.5).resolved()
    big = np.tile(step_scene(h=400), (1, 1))
    out, lost = S.apply_depth_sensor(big, None, K_of(200, 400), cfg, rng)
    edge = S.depth_edge_mask(big)
    assert np.mean(out[edge] == 0) == pytest.approx(0.5, abs=0.05)
    assert np.all(out[~edge] > 0)
    assert lost["edge"] == pytest.approx(np.mean(out == 0))


def plane_depth(K, h, w, normal, dist):
    """Depth of the plane n·X = dist seen through K (rays (x, y, 1))."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return (dist / (rays @ np.asarray(normal))).astype(np.float32)


@pytest.mark.parametrize("tilt_deg", [20.0, 50.0, 72.0])
def test_incidence_angle_of_a_tilted_plane(tilt_deg):
    K = K_of(161, 121, 400.0)  # every ray hits the plane in front of the camera
    t = math.radians(tilt_deg)
    n = np.array([math.sin(t), 0.0, math.cos(t)])
    d = plane_depth(K, 121, 161, n, 2.0 * math.cos(t))
    ang = S.incidence_angle_deg(d, K)
    assert ang[60, 80] == pytest.approx(tilt_deg, abs=0.2)  # centre ray is the optical axis
    # everywhere: the angle between the pixel's ray and the plane normal
    v, u = np.mgrid[0:121, 0:161].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    truth = np.degrees(np.arccos(np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)))
    ok = np.isfinite(ang)
    assert ok[2:-2, 2:-2].all()
    assert np.max(np.abs(ang[ok] - truth[ok])) < 0.3
    cfg = S.SensorConfig(depth_max_incidence_deg=tilt_deg).resolved()
    out, _ = S.apply_depth_sensor(d, None, K, cfg, np.random.default_rng(0))
    inner = (slice(2, -2), slice(2, -2))
    clear = np.abs(truth[inner] - tilt_deg) > 0.3  # pixels whose angle is not within the normal's error of the limit
    assert np.array_equal((out[inner] == 0)[clear], (truth[inner] > tilt_deg)[clear])
    assert (out[inner] == 0).any() and (out[inner] > 0).any()


def test_range_and_dark_surfaces():
    K = K_of(100, 50)
    d = np.tile(np.linspace(0.2, 6.0, 100, dtype=np.float32), (50, 1))
    lum = np.full((50, 100), 0.5, np.float32)
    lum[:25] = 0.005
    cfg = S.SensorConfig(depth_min_m=0.4, depth_max_m=4.5, depth_dark_threshold=0.01).resolved()
    out, lost = S.apply_depth_sensor(d, lum, K, cfg, np.random.default_rng(0))
    inside = (d >= 0.4) & (d <= 4.5)
    assert np.array_equal(out[25:] > 0, inside[25:]) and not out[:25].any()
    assert np.array_equal(out[out > 0], d[out > 0])  # nothing else changed
    assert lost["range"] == pytest.approx(np.mean(~inside))


def test_misregistration_shifts_foreground_by_f_t_over_z():
    K = K_of(200, 40, 300.0)
    d = step_scene(z_bg=3.0, z_fg=1.0)
    tx = 0.02
    out = S.misregister_depth(d, K, S.registration_transform((tx, 0.0, 0.0), (0.0, 0.0, 0.0)))
    # a point at column u (depth z) is seen by a camera 2 cm to the right at u − f·tx/z
    fg = np.nonzero(np.abs(out[20] - 1.0) < 1e-3)[0]
    assert fg.min() == 100 - round(300 * tx / 1.0) and fg.max() == 149 - round(300 * tx / 1.0)
    assert np.allclose(out[20, 170:195], 3.0, atol=1e-4)  # background stays at its depth
    same = S.misregister_depth(d, K, np.eye(4))
    assert np.allclose(same, d, atol=1e-4)


def test_integrate_depth_is_the_mean_of_valid_subframes():
    a = np.array([[1.0, 2.0, 0.0, 0.0]], np.float32)
    b = np.array([[3.0, 0.0, 0.0, 4.0]], np.float32)
    c = np.array([[2.0, 2.0, 0.0, 0.0]], np.float32)
    out = S.integrate_depth([a, b, c])
    assert np.allclose(out, [[2.0, 2.0, 0.0, 0.0]])  # the last pixel: 1 valid of 3 < half: invalid


# ------------------------------------------------------------------------------------------------ colour


def test_vignetting_map_and_response():
    V = S.vignetting_map(41, 61, 0.25)
    assert V[20, 30] == pytest.approx(1.0) and V[0, 0] == pytest.approx(0.75) and V[40, 60] == pytest.approx(0.75)
    r2 = ((np.arange(61) - 30) ** 2) / (30 ** 2 + 20 ** 2)
    assert np.allclose(V[20], 1 - 0.25 * r2, atol=1e-6)
    y = np.linspace(0, 1, 101, dtype=np.float32)
    g = S.encode_response(y, S.SensorConfig(response="gamma", response_gamma=2.2).resolved())
    assert np.array_equal(g, np.clip(np.round(255 * y ** (1 / 2.2)), 0, 255).astype(np.uint8))
    from blurbench.color import linear_to_srgb8

    assert np.array_equal(S.encode_response(y, S.SensorConfig().resolved()), linear_to_srgb8(y))


def test_auto_exposure_converges_geometrically():
    cfg = S.SensorConfig(auto_exposure=True, ae_target=0.2, ae_speed=0.3, ae_max_gain=100.0).resolved()
    g = S.auto_exposure_gains(np.full(5, 0.1), cfg)
    assert np.allclose(g, 2.0)  # starts converged: t / m
    m = np.r_[np.full(3, 0.1), np.full(20, 0.4)]  # the scene gets 4x brighter at frame 3
    g = S.auto_exposure_gains(m, cfg)
    err = np.log(g[3:] * 0.4 / 0.2)  # log brightness error, frames 3, 4, ...
    assert np.allclose(err, np.log(4.0) * (1 - 0.3) ** np.arange(20), atol=1e-9)
    clamped = S.auto_exposure_gains(np.full(3, 1e-4), S.SensorConfig(auto_exposure=True).resolved())
    assert np.allclose(clamped, 4.0)
    assert np.all(S.auto_exposure_gains(m, S.SensorConfig().resolved()) == 1.0)


# ------------------------------------------------------------------------------------------------ the pipeline


def small_demo(n=3):
    return open_sequence("demo", width=96, height=72, num_frames=n)


def test_blurred_depth_comes_from_the_exposure(tmp_path):
    seq = small_demo(3)
    cfg = SynthConfig(subframes=5, exposure=1.0, preview=False)
    synthesize(seq, cfg, tmp_path / "exp", progress=False)
    synthesize(seq, build_config(SynthConfig, {"subframes": 5, "exposure": 1.0, "preview": False,
                                               "sensor.depth_integration": "mid"}), tmp_path / "mid", progress=False)
    a, b = read_tum(tmp_path / "exp"), read_tum(tmp_path / "mid")
    src_times = np.asarray(seq.timestamps_s)
    for k in range(3):
        dm, de = b[k].depth_m(), a[k].depth_m()
        _, truth = seq.render_at(seq.pose_at(src_times[k]))
        assert np.allclose(dm, truth, atol=1.5e-4)  # mid: the sharp render (PNG quantum 0.2 mm)
        # exposure: the mean of the sub-frame renders
        E = 1.0 / 30.0
        times = src_times[k] + ((np.arange(5) + 0.5) / 5 - 0.5) * E
        subs = [seq.render_at(seq.pose_at(t))[1] for t in times]
        assert np.allclose(de, S.integrate_depth(subs), atol=1.5e-4)
        assert np.abs(de - dm).max() > 0.05  # moving edges: mixed depths
    # the colour frames do not depend on how depth is made
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.rgb(), fb.rgb())


def test_depth_time_offset_samples_the_shifted_instant(tmp_path):
    seq = small_demo(2)
    cfg = build_config(SynthConfig, {"subframes": 1, "exposure": 0.0, "preview": False,
                                     "sensor.depth_time_offset_s": 0.02})
    synthesize(seq, cfg, tmp_path / "o", progress=False)
    out = read_tum(tmp_path / "o")
    for k in range(2):
        _, truth = seq.render_at(seq.pose_at(seq.timestamps_s[k] + 0.02))
        assert np.allclose(out[k].depth_m(), truth, atol=1.5e-4)


def test_kinect_preset_in_the_pipeline(tmp_path):
    seq = small_demo(4)
    cfg = build_config(SynthConfig, {"subframes": 3, "exposure": 0.5, "noise": True, "preview": False,
                                     "sensor.preset": "kinect"})
    res = synthesize(seq, cfg, tmp_path / "k", progress=False)
    m = json.loads((tmp_path / "k" / "manifest.json").read_text())
    assert m["sensor"]["preset"] == "kinect" and m["sensor"]["depth_noise"] == S.PRESETS["kinect"]["depth_noise"]
    recs = res.manifest["frames"]
    gains = [r["gain"] for r in recs]
    meter = [seq.metering_luminance(i) for i in range(4)]
    assert np.allclose(gains, S.auto_exposure_gains(np.asarray(meter), cfg.sensor.resolved()))
    for r in recs:
        assert 0.3 < r["depth_valid_fraction"] < 1.0 and set(r["depth_invalidated"]) >= {"range", "shadow", "edge"}
    # the sharp ground truth goes through the same vignetting, gain and gamma response, without noise
    lin, _ = seq.render_at(seq[1].T_wc)
    V = S.vignetting_map(72, 96, 0.25)
    expect = np.clip(np.round(255 * np.clip(lin * V[..., None] * gains[1], 0, 1) ** (1 / 2.2)), 0, 255)
    got = read_rgb(tmp_path / "k" / recs[1]["files"][1]).astype(np.float64)
    assert np.abs(got - expect).max() <= 1.0
    # same seed, same files; depth options leave the colour frames unchanged
    cfg2 = build_config(SynthConfig, {"subframes": 3, "exposure": 0.5, "noise": True, "preview": False,
                                      "sensor.preset": "kinect", "sensor.depth_noise": 0.0})
    res2 = synthesize(seq, cfg2, tmp_path / "k2", progress=False)
    for r1, r2 in zip(recs, res2.manifest["frames"]):
        assert np.array_equal(read_rgb(tmp_path / "k" / r1["files"][0]), read_rgb(tmp_path / "k2" / r2["files"][0]))
        d1 = cv2.imread(str(tmp_path / "k" / r1["files"][2]), cv2.IMREAD_UNCHANGED)
        d2 = cv2.imread(str(tmp_path / "k2" / r2["files"][2]), cv2.IMREAD_UNCHANGED)
        assert not np.array_equal(d1, d2)
