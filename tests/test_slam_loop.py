"""Tests of ``blurbench.slam.loop``: the binary vocabulary against a brute-force reference, the pose information
against finite differences, the candidate rules, and verification on real 7-Scenes revisits (ground-truth poses;
skipped without ``../shared/data``) and on the demo scene (exact poses)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.stats import spearmanr

from blurbench.datasets import open_sequence
from blurbench.errors import ConfigError
from blurbench.geometry import invert_T, make_T, rotation_angle_deg, se3_exp
from blurbench.slam.loop import (LoopConfig, LoopDetector, _pose_information, build_vocabulary, hamming_matrix,
                                 pycolmap_available, quantize)
from blurbench.slam.posegraph import PoseGraph

# Pose bounds of the verification tests. Every value below is bit-for-bit the same at 1 and 2 BLAS/OpenMP threads
# (pycolmap 4.2.1), so the margins are allowances for a regression, not for run-to-run spread.
# 7-Scenes kitchen 10 <-> 260 against ground truth: measured 26.95 mm / 3.368 deg (pycolmap; the OpenCV back-end:
# 26.56 mm / 3.412 deg). This is the data's floor (unregistered colour/depth, GT of the depth camera), so 3x would say
# nothing; bound = the larger measured value + ~2.5x the 1.88 mm / 0.084 deg that the two back-ends differ by on the
# same matches (the spread of two valid estimates), rounded up: 32 mm / 3.7 deg (old 5 cm / 5 deg).
KITCHEN_GT_DT_BOUND_M = 0.032
KITCHEN_GT_DR_BOUND_DEG = 3.7
# pycolmap vs OpenCV on the same kitchen matches: measured 1.88 mm / 0.084 deg; ~3x: 6 mm / 0.25 deg (old 2 cm / 1 deg).
KITCHEN_BACKENDS_DT_BOUND_M = 0.006
KITCHEN_BACKENDS_DR_BOUND_DEG = 0.25
# Demo revisits of frame 89 against exact poses: candidate 14 measured 1.72 mm / 0.139 deg -> ~3x, 5 mm / 0.45 deg;
# candidate 0 (the wider baseline, 20.7 cm / 29.8 deg) measured 6.36 mm / 0.532 deg -> 3x would exceed the old
# 1 cm / 1 deg, so measured + ~1/2: 10 mm / 0.8 deg.
DEMO_VERIFY_BOUNDS = {14: (0.005, 0.45), 0: (0.010, 0.8)}
# The loop edge 14 -> 89 in a two-node graph with node 14 fixed pulls the drifted query (122 mm / 2.9 deg off) back to
# 1.72 mm from the truth, exactly the edge's own error (the only edge is satisfied exactly); ~3x: 5 mm (old 1 cm).
DEMO_PULLED_BACK_BOUND_M = 0.005


def pose_error(T_est, T_ref):
    """(translation error m, rotation error deg) of ``T_est`` against ``T_ref``."""
    E = invert_T(T_ref) @ T_est
    return float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3])


# ---------------------------------------------------------------------------------------------------------------------
# vocabulary and information (no data needed)


def test_quantize_matches_brute_force_hamming():
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    voc = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    bits = lambda d: np.unpackbits(d, axis=1).astype(np.float32)  # noqa: E731
    ref = np.array([[int(np.unpackbits(a ^ b).sum()) for b in voc] for a in desc[:20]])
    np.testing.assert_array_equal(hamming_matrix(bits(desc[:20]), bits(voc)), ref)
    D = hamming_matrix(bits(desc), bits(voc))
    w = quantize(desc, voc)
    np.testing.assert_array_equal(D[np.arange(len(desc)), w], D.min(1))  # a nearest word (ties allowed)


def test_vocabulary_recovers_planted_words():
    """Noisy copies (10 % of the bits flipped) of 8 random words: k-majority finds the 8 words exactly."""
    rng = np.random.default_rng(1)
    words = rng.integers(0, 256, (8, 32), dtype=np.uint8)
    bits = np.unpackbits(words, axis=1)
    copies = np.repeat(bits, 60, axis=0)
    flip = rng.random(copies.shape) < 0.10
    noisy = np.packbits(copies ^ flip, axis=1)
    voc = build_vocabulary(noisy, 8, iterations=20, seed=3)
    found = {w.tobytes() for w in voc}
    assert found == {w.tobytes() for w in words}
    np.testing.assert_array_equal(build_vocabulary(noisy, 8, iterations=20, seed=3), voc)  # deterministic


def test_pose_information_is_gauss_newton_of_the_reprojection():
    """Without the model-error floor, the information equals Jᵀ J / σ² with J the finite-difference Jacobian of the
    query pixels with respect to a right perturbation of T_cand_query."""
    rng = np.random.default_rng(2)
    K = np.array([[300.0, 0, 160], [0, 310.0, 120], [0, 0, 1]])
    X_c = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.7, 0.7, 50), rng.uniform(1.5, 4, 50)])
    T_c_q = make_T(cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0], np.array([0.1, 0.05, -0.2]))
    cfg = LoopConfig(sigma_t_floor_m=0.0, sigma_r_floor_rad=0.0)
    sigma = 1.7
    info = _pose_information(invert_T(T_c_q), X_c, K, sigma, cfg)

    def pixels(T_cq):
        T_qc = invert_T(T_cq)
        p = X_c @ T_qc[:3, :3].T + T_qc[:3, 3]
        return np.column_stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]]).ravel()

    J = np.zeros((2 * len(X_c), 6))
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        J[:, k] = (pixels(T_c_q @ se3_exp(e)) - pixels(T_c_q @ se3_exp(-e))) / (2 * h)
    np.testing.assert_allclose(info, J.T @ J / sigma**2, rtol=1e-5, atol=1e-4 * np.abs(info).max())
    # the floor bounds the claimed precision: std >= floor
    floored = _pose_information(invert_T(T_c_q), X_c, K, sigma, LoopConfig(sigma_t_floor_m=0.02,
                                                                            sigma_r_floor_rad=0.01))
    std = np.sqrt(np.diag(np.linalg.inv(floored)))
    assert np.all(std[:3] >= 0.02) and np.all(std[3:] >= 0.01)


def _texture(seed, h=120, w=160):
    """A random blocky grey texture as an sRGB uint8 image (plenty of ORB corners)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8), dtype=np.uint8)
    g = cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)
    return np.repeat(g[:, :, None], 3, axis=2)


def test_candidate_rules_time_gap_keyframe_gap_and_links():
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    det = LoopDetector(LoopConfig(min_time_gap_s=10.0, max_candidates=100, orb_features=300))
    times = np.arange(0.0, 40.0, 2.0)  # 20 keyframes, one every 2 s; keyframes 0 and 15 show the same texture
    for k, t in enumerate(times):
        det.add_keyframe(100 + k, t, _texture(0 if k in (0, 15) else k), np.ones((120, 160), np.float32), K)
    for q in (100, 110, 115):
        tq = times[q - 100]
        got = det.candidates(q)
        assert got, "no candidates at all"
        assert all(abs(c.timestamp_s - tq) >= 10.0 for c in got)
        expected = {100 + k for k, t in enumerate(times) if abs(t - tq) >= 10.0}
        assert {c.kf_id for c in got} == expected
        assert [c.score for c in got] == sorted((c.score for c in got), reverse=True)
    assert det.candidates(115)[0].kf_id == 100  # the identical image ranks first (score 1)
    assert det.candidates(115)[0].score == pytest.approx(1.0)
    det.link(115, 100)
    assert 100 not in {c.kf_id for c in det.candidates(115)}
    det2 = LoopDetector(LoopConfig(min_time_gap_s=0.0, min_keyframe_gap=6, max_candidates=100, orb_features=300))
    for k, t in enumerate(times):
        det2.add_keyframe(k, t, _texture(k), None, K)
    assert {c.kf_id for c in det2.candidates(10)} == {k for k in range(20) if abs(k - 10) >= 6}
    assert len(det2.candidates(10, max_candidates=3)) == 3
    assert det2.verify(10, 4) is None and "depth" in det2.last_reason  # no depth: cannot be verified


def test_fallback_without_pycolmap(monkeypatch):
    import blurbench.slam.loop as loop_mod
    monkeypatch.setattr(loop_mod, "pycolmap", None)
    monkeypatch.setattr(loop_mod, "_PYCOLMAP_ERROR", "ModuleNotFoundError: No module named 'pycolmap'")
    assert not loop_mod.pycolmap_available()
    det = LoopDetector()
    assert det.method.startswith("opencv (pycolmap not importable: ModuleNotFoundError")
    with pytest.raises(ConfigError, match="pycolmap cannot be imported"):
        LoopConfig(backend="pycolmap")


def test_errors():
    with pytest.raises(ConfigError, match="backend"):
        LoopConfig(backend="magsac")
    with pytest.raises(ConfigError, match="min_inliers"):
        LoopConfig(min_inliers=2)
    det = LoopDetector()
    K = np.eye(3)
    det.add_keyframe(1, 0.0, _texture(1), None, K)
    with pytest.raises(ConfigError, match="already added"):
        det.add_keyframe(1, 1.0, _texture(1), None, K)
    with pytest.raises(ConfigError, match="never added"):
        det.candidates(7)


# ---------------------------------------------------------------------------------------------------------------------
# 7-Scenes redkitchen (real Kinect data, 30 Hz, 640x480; colour and depth cameras are not registered)


@pytest.fixture(scope="module")
def kitchen(shared_data):
    path = shared_data / "7scenes_redkitchen"
    if not path.is_dir():
        pytest.skip(f"not available: {path}")
    return open_sequence(path)


def _add(det, seq, i):
    f = seq[i]
    det.add_keyframe(i, f.timestamp_s, f.rgb(), f.depth_m(), f.intrinsics.K, f.T_wc)


def test_kitchen_revisit_verifies_close_to_ground_truth(kitchen):
    # frames 10 (t = 0.33 s) and 260 (t = 8.67 s) view the same counter: GT relative pose 0.373 m, 22.5 deg
    det = LoopDetector(LoopConfig(min_time_gap_s=5.0))
    _add(det, kitchen, 10)
    _add(det, kitchen, 260)
    T_gt = invert_T(kitchen[10].T_wc) @ kitchen[260].T_wc
    assert pose_error(np.eye(4), T_gt)[0] > 0.35
    res = det.verify(260, 10)
    assert res is not None, det.last_reason
    dt, dr = pose_error(res.T_cand_query, T_gt)
    # measured: 2.7 cm / 3.4 deg, 72 of 86 matches (the same verification on the exact demo scene: ~1 mm /
    # 0.1 deg, so this floor is the data's: unregistered colour/depth, ground truth of the depth camera)
    assert dt < KITCHEN_GT_DT_BOUND_M and dr < KITCHEN_GT_DR_BOUND_DEG, (dt, dr)
    assert res.num_inliers >= 40 and res.inlier_ratio > 0.6
    if pycolmap_available():
        assert res.method == "pycolmap"
    else:
        assert res.method.startswith("opencv (pycolmap not importable")
    std = np.sqrt(np.diag(np.linalg.inv(res.information)))
    assert np.all(std[:3] >= 0.02) and np.all(std[:3] < 0.05)
    i, j, T_ij, info, kind = res.edge()
    assert (i, j, kind) == (10, 260, "loop")
    # OpenCV back-end on the same matches: the same pose to a few mm / tenths of a degree
    det_cv = LoopDetector(LoopConfig(min_time_gap_s=5.0, backend="opencv"))
    _add(det_cv, kitchen, 10)
    _add(det_cv, kitchen, 260)
    res_cv = det_cv.verify(260, 10)
    assert res_cv is not None and res_cv.method.startswith("opencv")
    dt2, dr2 = pose_error(res_cv.T_cand_query, res.T_cand_query)
    assert dt2 < KITCHEN_BACKENDS_DT_BOUND_M and dr2 < KITCHEN_BACKENDS_DR_BOUND_DEG, (dt2, dr2)


def test_kitchen_different_places_are_rejected(kitchen):
    # (70, 420): 1.58 m and 30.6 deg apart, (100, 400): 1.6 m / 36 deg; no pixel of one lands in the other (GT)
    det = LoopDetector(LoopConfig(min_time_gap_s=5.0))
    for i in (70, 100, 400, 420):
        _add(det, kitchen, i)
    assert det.verify(420, 70) is None
    assert det.verify(400, 100) is None
    assert det.verify(70, 420) is None


def _overlap(seq, q, c, w=80, h=60, tol=0.1):
    """Fraction of the query's valid depth pixels seen by the candidate (GT poses): projected inside its image and
    agreeing with its depth there to ``tol`` (relative), so occluded points do not count."""
    K = seq[q].intrinsics.scaled(w, h).K
    d = cv2.resize(seq[q].depth_m(), (w, h), interpolation=cv2.INTER_NEAREST)
    dc = cv2.resize(seq[c].depth_m(), (w, h), interpolation=cv2.INTER_NEAREST)
    v, u = np.nonzero(d > 0)
    P = np.linalg.inv(K) @ np.vstack([u, v, np.ones(len(u))]) * d[v, u]
    T = invert_T(seq[c].T_wc) @ seq[q].T_wc
    Q = T[:3, :3] @ P + T[:3, 3:]
    z = Q[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uu = np.round(K[0, 0] * Q[0] / z + K[0, 2])
        vv = np.round(K[1, 1] * Q[1] / z + K[1, 2])
    inside = (z > 0.1) & (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    zc = np.zeros_like(z)
    zc[inside] = dc[vv[inside].astype(int), uu[inside].astype(int)]
    return float(np.mean(inside & (np.abs(zc - z) < tol * z)))


@pytest.mark.slow
def test_kitchen_descriptor_ranks_revisits_first(kitchen):
    det = LoopDetector(LoopConfig(min_time_gap_s=5.0, max_candidates=100))
    for i in range(0, 500, 10):
        _add(det, kitchen, i)
    cands = det.candidates(260)
    assert cands and all(abs(c.timestamp_s - kitchen[260].timestamp_s) >= 5.0 for c in cands)
    ov = {c.kf_id: _overlap(kitchen, 260, c.kf_id) for c in cands}
    # measured: top 5 = 490, 20, 10, 30, 0 (GT co-visibility 0.81, 0.47, 0.48, 0.43, 0.48)
    assert all(ov[c.kf_id] >= 0.4 for c in cands[:5])
    worst = [c.score for c in cands if ov[c.kf_id] < 0.2]  # frames 70-110 and 410-430
    assert worst and max(worst) < cands[4].score
    rho = spearmanr([c.score for c in cands], [ov[c.kf_id] for c in cands]).statistic
    assert rho > 0.5
    assert det.verify(260, cands[1]) is not None  # a LoopCandidate stands for its id
    found = det.detect(260)
    assert found and ov[found[0].candidate_id] >= 0.4


# ---------------------------------------------------------------------------------------------------------------------
# the demo scene (exact depth and poses; its path is TUM fr1_desk, which returns to the desk)


def test_demo_revisit_verifies():
    seq = open_sequence("demo", num_frames=None, fps=5.0, supersample=1)
    # frames 14 (t0 + 4.8 s) and 89 (t0 + 19.8 s): GT relative pose 9.3 cm, 15.8 deg
    det = LoopDetector(LoopConfig(min_time_gap_s=8.0))
    for i in (0, 14, 30, 45, 60, 89):
        f = seq[i]
        det.add_keyframe(i, f.timestamp_s, f.rgb(), f.depth_m(), f.intrinsics.K, f.T_wc)
    cands = det.candidates(89)
    assert {c.kf_id for c in cands} == {0, 14, 30, 45}  # 60 is only 6 s away
    # the two revisits of the desk (GT: 14 at 9.3 cm / 15.8 deg, 0 at 20.7 cm / 29.8 deg) outrank the views of
    # the desk from 62 and 128 degrees around it (30, 45); measured scores 0.47, 0.46 vs 0.26, 0.27
    assert {c.kf_id for c in cands[:2]} == {0, 14}
    for c in (14, 0):
        res = det.verify(89, c)
        assert res is not None, det.last_reason
        dt, dr = pose_error(res.T_cand_query, invert_T(seq[c].T_wc) @ seq[89].T_wc)
        # measured: 14: 1.7 mm / 0.14 deg, 0: 6.4 mm / 0.53 deg (see DEMO_VERIFY_BOUNDS)
        assert dt < DEMO_VERIFY_BOUNDS[c][0] and dr < DEMO_VERIFY_BOUNDS[c][1], (c, dt, dr)
    assert det.verify(89, 30) is None and det.verify(89, 45) is None
    res = det.verify(89, 14)
    assert det.verify(60, 0) is None  # GT: 1.9 m and ~100 deg apart, looking at different walls
    # the verified loop is a valid pose-graph edge: it pulls a drifted query back
    g = PoseGraph()
    a = g.add_node(seq[14].T_wc)
    b = g.add_node(seq[89].T_wc @ se3_exp(np.array([0.1, -0.05, 0.05, 0.0, 0.05, 0.0])))
    i, j, T_ij, info, kind = res.edge()
    g.add_edge({14: a, 89: b}[i], {14: a, 89: b}[j], T_ij, info, kind)
    out = g.optimize(fixed=(a,))
    assert pose_error(out.T_wc[b], seq[89].T_wc)[0] < DEMO_PULLED_BACK_BOUND_M
