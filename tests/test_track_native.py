"""The native tracking kernel (``blurbench/native/track.cpp``) against the torch reference of
:mod:`blurbench.slam.tracking` (``_TorchOps``): the same residuals, masks, medians, robust cost and normal
equations of one pyramid level, and the same alignment, on a real 7-Scenes pair and an exact demo pair."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from blurbench import native
from blurbench.datasets import open_sequence
from blurbench.errors import ConfigError
from blurbench.geometry import invert_T, make_T, rotation_exp
from blurbench.slam import tracking as tr
from blurbench.slam.tracking import TrackingConfig, frame_arrays, prepare_frame, track

W, H = 320, 240
OFF = make_T(rotation_exp(np.deg2rad(1.5) * np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])),
             np.array([0.01, -0.008, 0.012]))  # a pose off the solution: residuals of every size, pixels leaving


@pytest.fixture(scope="module")
def kernel():
    mod = native.load_track()
    if mod is None:
        pytest.skip(f"native tracking kernel unavailable: {native.kernel_status().get('track')}")
    return mod


@pytest.fixture(scope="module")
def pairs(shared_data):
    out = {}
    p = shared_data / "7scenes_redkitchen"
    if p.is_dir():
        seq = open_sequence(str(p))
        a, b = frame_arrays(seq[100], W, H), frame_arrays(seq[105], W, H)
        out["kitchen"] = (prepare_frame(*a, 3), prepare_frame(*b, 3))
    demo = open_sequence("demo", num_frames=2)
    f = demo[0]
    rgb0, d0 = (x.copy() for x in demo.render_at(f.T_wc))
    rgb1, d1 = (x.copy() for x in demo.render_at(f.T_wc @ OFF))
    K = f.intrinsics.K
    out["demo"] = (prepare_frame(rgb0, d0, K, 3), prepare_frame(rgb1, d1, K, 3))
    return out


CONFIGS = {
    "default": TrackingConfig(),
    "student_t, depth noise p=2": TrackingConfig(kernel="student_t", depth_noise_power=2.0),
    "photometric only": TrackingConfig(depth_weight=0.0),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("scene", ["kitchen", "demo"])
def test_one_level_matches_the_torch_reference(kernel, pairs, scene, name):
    if scene not in pairs:
        pytest.skip("7-Scenes redkitchen not available")
    ref, cur = pairs[scene]
    cfg = CONFIGS[name]
    fast, slow = tr._NativeOps(kernel), tr._TorchOps()
    use_depth = cfg.depth_weight > 0
    M = invert_T(OFF) if scene == "kitchen" else np.eye(4)  # the demo pair is already OFF apart
    ab = np.array([1.05, -0.02])
    for level in range(3):
        sel = tr._select_pixels(ref, level, cfg)
        e_s = slow.evaluate(sel, cur, level, M, ab, cfg, use_depth)
        e_n = fast.fields(fast.evaluate(sel, cur, level, M, ab, cfg, use_depth))
        # the masks may differ only where a coordinate lies within rounding of the image border
        assert (e_s.m_I != e_n.m_I).sum() <= 2 and (e_s.m_D != e_n.m_D).sum() <= 2
        m = e_s.m_I & e_n.m_I
        assert 0.3 * len(m) < int(m.sum())
        torch.testing.assert_close(e_n.r_I[m], e_s.r_I[m], atol=2e-5, rtol=0)
        torch.testing.assert_close(e_n.P, e_s.P, atol=1e-6, rtol=1e-6)
        if use_depth:
            md = e_s.m_D & e_n.m_D
            assert int(md.sum()) > 0.2 * len(md)
            torch.testing.assert_close(e_n.r_D[md], e_s.r_D[md], atol=2e-5, rtol=1e-5)
            torch.testing.assert_close(e_n.dscale, e_s.dscale, atol=0, rtol=1e-6)
        mI_s, mD_s = slow.medians(e_s, use_depth)
        mI_n, mD_n = fast.medians(fast.evaluate(sel, cur, level, M, ab, cfg, use_depth), use_depth)
        assert mI_n == pytest.approx(mI_s, rel=1e-3)
        assert (mD_n is None) == (mD_s is None) and (mD_s is None or mD_n == pytest.approx(mD_s, rel=1e-3))
        sc = tr._Scales(tr._scale(mI_s, cfg.sigma_floor_photometric),
                        tr._scale(mD_s, cfg.sigma_floor_depth_m) if use_depth else 1.0)
        en = fast.evaluate(sel, cur, level, M, ab, cfg, use_depth)
        assert fast.cost(en, sc, cfg) == pytest.approx(slow.cost(e_s, sc, cfg), rel=1e-4)
        Hn, gn = fast.normal_equations(en, sel, cur, level, sc, cfg)
        Hs, gs = slow.normal_equations(e_s, sel, cur, level, sc, cfg)
        np.testing.assert_allclose(Hn, Hs, rtol=1e-4, atol=1e-6 * np.abs(Hs).max())
        np.testing.assert_allclose(gn, gs, rtol=1e-3, atol=1e-4 * np.abs(gs).max())
        assert np.array_equal(Hn, Hn.T)


@pytest.mark.parametrize("scene", ["kitchen", "demo"])
def test_alignment_matches_the_torch_reference(kernel, pairs, scene):
    if scene not in pairs:
        pytest.skip("7-Scenes redkitchen not available")
    ref, cur = pairs[scene]
    assert tr.tracking_ops(cur).name == "native"
    r_n = track(dataclasses.replace(ref, _selection={}), cur, np.eye(4))
    r_s = track(dataclasses.replace(ref, _selection={}), cur, np.eye(4), TrackingConfig(implementation="torch"))
    assert r_n.ok and r_s.ok
    E = invert_T(r_s.T_ref_cur) @ r_n.T_ref_cur
    assert np.linalg.norm(E[:3, 3]) < 1e-6  # metres
    assert np.linalg.norm(E[:3, :3] - np.eye(3)) < 1e-6
    assert r_n.inlier_ratio == pytest.approx(r_s.inlier_ratio, abs=1e-3)
    assert r_n.residual_scale["photometric"] == pytest.approx(r_s.residual_scale["photometric"], rel=1e-3)
    np.testing.assert_allclose(r_n.information, r_s.information, rtol=1e-3, atol=1e-6 * np.abs(r_s.information).max())


def test_dispatch_cpu_float32_only(kernel, pairs):
    ref, cur = pairs["demo"]
    assert tr.tracking_ops(cur).name == "native"
    f64 = dataclasses.replace(cur, dtype=torch.float64)
    assert tr.tracking_ops(f64).name == "torch"
    assert tr.tracking_ops(cur, "torch").name == "torch"
    assert "track" in native.kernel_status()
    with pytest.raises(ConfigError, match="tracking.implementation"):
        TrackingConfig(implementation="cuda")


def test_kernel_refuses_wrong_inputs(kernel, pairs):
    ref, cur = pairs["demo"]
    sel = tr._select_pixels(ref, 0, TrackingConfig())
    with pytest.raises(RuntimeError, match="X must be"):
        kernel.evaluate(sel.X.double(), sel.I, cur.stack[0], 1.0, 1.0, 0.0, 0.0, [0.0] * 12, 1.0, 0.0, 0.1, 8.0,
                        True, 0.0)
    with pytest.raises(RuntimeError, match="M must"):
        kernel.evaluate(sel.X, sel.I, cur.stack[0], 1.0, 1.0, 0.0, 0.0, [0.0] * 9, 1.0, 0.0, 0.1, 8.0, True, 0.0)
    with pytest.raises(RuntimeError, match="E must"):
        kernel.cost(torch.zeros(4, 5), 1.0, 1.0, 1.0, 1.0, 0, 1.345, 1.345, 5.0)
