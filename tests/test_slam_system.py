"""The SLAM loop end to end on short demo sequences: outputs, accuracy bound, ablations, resume, failed frames."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from blurbench.config import build_config
from blurbench.datasets import open_sequence
from blurbench.errors import ConfigError, DataMissingError
from blurbench.motion import predict_pose
from blurbench.slam import DemoInput, SlamConfig, SlamSystem, open_slam_input, run_slam
from blurbench.slam.gaussians import read_gaussian_ply

FAST = {"width": 160, "height": 120, "final_iterations": 30, "global_iterations": 10, "threads": 2,
        "mapping.iterations": 15}

# ATE bounds of the 14-frame mixed-blur demo run (demo_run). Measured: trajectory 0.781 mm, keyframes 0.409 mm RMSE,
# bit-for-bit the same for seeds 0-3 at 2 threads and seed 0 at 1 thread (tracking is deterministic; the seed moves only
# the map: PSNR 24.49-24.50 dB). With no spread to scale from, the bounds are ~3x the measured values, rounded up:
# 2.5 mm and 1.5 mm, a quarter and a sixth of one pixel's footprint (9.5 mm at the scene's median depth of 1.25 m,
# fx = 131 px at 160x120), so a tracking regression of a fraction of a pixel fails where the old 2 cm (two pixels)
# did not.
DEMO_ATE_BOUND_M = 2.5e-3
DEMO_KEYFRAME_ATE_BOUND_M = 1.5e-3
# A failed frame on 6 exact demo frames at 160x120 (test_failed_frames_extrapolated_or_tracked). Tracked: its
# position is 5.9 um from the truth (the same at 1 and 2 threads); bound ~3x that, 20 um (1/480 of the 9.5 mm pixel
# footprint), where the old 1 cm was a whole pixel. Predicted: it equals the constant-velocity extrapolation to
# 5e-16 (the same function on the same stored poses), so 1e-9 is float64 rounding with room; the tracked pose is
# 5.1 mm (max entry) away from it, so the check tells the two apart, which the old atol 2e-3 barely did.
FAILED_TRACKED_POS_BOUND_M = 2e-5
EXTRAPOLATION_ATOL = 1e-9
# PSNR bounds of the same demo_run. Keyframe renders: measured 24.49 dB (24.49-24.50 over seeds 0-3 at 2 threads and
# seed 0 at 1 thread, a 0.01 dB spread); bound = measured - 0.5 dB (the spread x50, i.e. a ~12% rise in MSE), 24.0 dB,
# where the old 18 dB let the map lose 6.5 dB (4.5x the MSE). Held-out frame 5 (never trained on): measured 23.30 dB
# with the per-image exposure fit (22.38 dB without), one run at 2 threads, not repeated (the run takes ~1 min); a
# single view may vary more than a keyframe mean, so a wider window of measured +/- 1 dB (100x the keyframe spread):
# 22.3-24.3 dB, where the old 15-50 dB spanned 35 dB. The upper side stays below the 24.49 dB of the trained keyframe
# views, so a held-out frame scored like a trained one (e.g. leaked into the map) is flagged too.
DEMO_PSNR_MIN_DB = 24.0
DEMO_HELDOUT_PSNR_RANGE_DB = (22.3, 24.3)


def _cfg(**kw) -> SlamConfig:
    return build_config(SlamConfig, FAST, kw)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One run on 14 blurred demo frames at 160x120 (blur synthesized into a private cache)."""
    import os

    root = tmp_path_factory.mktemp("slam")
    old = os.environ.get("BLURBENCH_CACHE")
    os.environ["BLURBENCH_CACHE"] = str(root / "cache")
    try:
        seq = open_slam_input("demo", root / "out", 160, 120, DemoInput(frames=14, blur="mixed"), progress=False)
        res = run_slam(seq, _cfg(), root / "out", progress=False)
    finally:
        if old is None:
            os.environ.pop("BLURBENCH_CACHE", None)
        else:
            os.environ["BLURBENCH_CACHE"] = old
    return seq, res


def test_end_to_end_outputs_and_accuracy(demo_run):
    seq, res = demo_run
    out = res.out_dir
    for name in ("trajectory.txt", "keyframes.txt", "map.ply", "frames.csv", "runtime.json", "config.yaml",
                 "metrics.json", "trajectory_top.png"):
        assert (out / name).is_file(), name
    assert not (out / "checkpoint.pt").exists()  # removed after a finished run
    traj = np.loadtxt(out / "trajectory.txt")
    assert traj.shape == (len(seq), 8)
    assert np.allclose(traj[:, 0], seq.timestamps_s, atol=1e-6)
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == len(seq) and {r["class"] for r in rows} <= {"sharp", "blurry", "deblurred", "failed"}
    assert sum(int(r["keyframe"]) for r in rows) == res.keyframes == len(np.loadtxt(out / "keyframes.txt", ndmin=2))
    ply = read_gaussian_ply(out / "map.ply")
    assert len(ply["means"]) == res.gaussians > 1000 and np.isfinite(ply["means"]).all()
    m = json.loads((out / "metrics.json").read_text())
    # 14 frames of fast fr1_desk motion, partly blurred, at 160x120; measured 0.781 mm / 0.409 mm (see the bounds)
    assert m["ate_rmse_m"] < DEMO_ATE_BOUND_M, m["ate_rmse_m"]
    assert m["keyframes"]["ate_rmse_m"] < DEMO_KEYFRAME_ATE_BOUND_M, m["keyframes"]["ate_rmse_m"]
    assert m["psnr_db"] > DEMO_PSNR_MIN_DB, m["psnr_db"]
    assert m["renders"]["count"] == res.keyframes
    rt = json.loads((out / "runtime.json").read_text())
    assert rt["frames"] == len(seq) and rt["peak_rss_mb"] > 0 and {"mapping", "track", "route"} <= set(rt["stage_s"])
    assert len(list((out / "renders").glob("*.png"))) == res.keyframes
    # held-out views: frame 5 (k mod 10 = 5) never became a keyframe; it is rendered at its estimated pose and scored
    assert rows[5]["keyframe"] == "0"
    assert [p.name for p in (out / "renders_heldout").iterdir()] == ["000005.png"]
    h = m["heldout"]
    assert h["count"] == 1 and h["psnr_raw_db"] <= h["psnr_db"] + 1e-9
    from blurbench.evaluation.stlpips import stlpips_status

    if stlpips_status("alex")[0]:  # the perceptual column of the held-out views (the test extra has its weights)
        assert 0.0 < h["st_lpips"] < 1.0, h
    else:
        assert h["st_lpips"] is None and h["st_lpips_note"], h
    assert DEMO_HELDOUT_PSNR_RANGE_DB[0] < h["psnr_db"] < DEMO_HELDOUT_PSNR_RANGE_DB[1], h["psnr_db"]
    assert m["contract"]["data_kind"] == "synthetic" and "never a keyframe" in m["contract"]["heldout"]
    assert "exposure_fraction" in rows[0]


def test_ablation_modes_route_as_documented(tmp_path):
    seq = open_sequence("demo:160x120", num_frames=6)
    off = run_slam(seq, _cfg(blur_handling="off", final_iterations=0), tmp_path / "off", progress=False)
    classes = {r["class"] for r in csv.DictReader(open(off.out_dir / "frames.csv"))}
    assert classes == {"sharp"}
    allb = run_slam(seq, _cfg(blur_handling="all", final_iterations=0, deblur_iterations=3), tmp_path / "all",
                    progress=False)
    rows = list(csv.DictReader(open(allb.out_dir / "frames.csv")))
    assert "sharp" not in {r["class"] for r in rows[1:]}  # no detector: every frame after the first is deblurred
    assert all(r["detector_score"] == "" for r in rows)


def _route_blurry(sysm, monkeypatch, frame: int, restored_class: str) -> None:
    """Route processed frame ``frame`` of ``sysm``'s run blurry and class its restoration ``restored_class``; the
    other frames as the detector says."""
    import dataclasses

    from blurbench.slam.frontend import PENDING

    real_classify, real_restore = sysm.router.classify, sysm.router.restore

    def classify(rgb):
        d = real_classify(rgb)
        if len(sysm.records) == frame:
            d = dataclasses.replace(d, frame_class=PENDING, blurry=True)
        return d

    def restore(rgb, dec, *a, **k):
        out = real_restore(rgb, dec, *a, **k)
        return dataclasses.replace(out, frame_class=restored_class) if dec.frame_class == PENDING else out

    monkeypatch.setattr(sysm.router, "classify", classify)
    monkeypatch.setattr(sysm.router, "restore", restore)


@pytest.mark.parametrize("failed_pose", ["predicted", "tracked"])
def test_failed_frames_extrapolated_or_tracked(tmp_path, monkeypatch, failed_pose):
    seq = open_sequence("demo:160x120", num_frames=6)
    # restore_frames=all: the fifth frame is no keyframe, so with failed_pose=tracked it would not be deblurred
    sysm = SlamSystem(seq, _cfg(final_iterations=0, failed_pose=failed_pose, restore_frames="all"), tmp_path / "o",
                      progress=False)
    _route_blurry(sysm, monkeypatch, 4, "failed")  # the fifth frame is blurry and its deblurring fails
    sysm.run()
    ts, T = sysm.trajectory()
    rec = sysm.records[4]
    assert rec.frame_class == "failed"
    # paper: its pose is the constant-velocity extrapolation of the two before it (estimated poses, as they were
    # then; no loop or global correction changed keyframe poses between: final_iterations=0, no loop in 6 frames)
    extrapolated = np.allclose(T[4], predict_pose(T[2], T[3], ts[2], ts[3], ts[4]), rtol=0, atol=EXTRAPOLATION_ATOL)
    if failed_pose == "predicted":
        assert not rec.tracked and extrapolated
    else:  # tracked on the observation: the tracker's pose, close to the ground truth (and not the extrapolation)
        assert rec.tracked and rec.track_ok and not extrapolated
        gt = seq[4].T_wc
        err = float(np.linalg.norm(T[4][:3, 3] - gt[:3, 3]))
        assert err < FAILED_TRACKED_POS_BOUND_M, err  # measured 5.9 um


@pytest.mark.parametrize("reference,mode", [("last", "sequential"), ("sharp", "sequential"), ("sharp", "parallel")])
def test_track_reference_skips_a_blurry_keyframe(tmp_path, monkeypatch, reference, mode):
    """track_reference=sharp: the frame after a deblurred keyframe is tracked against the sharp keyframe before it
    (and recorded relative to it); last: against the deblurred one. Both track it close to the truth, in either
    mode (parallel: through the front end's snapshots of the back end)."""
    seq = open_sequence("demo:160x120", num_frames=5)
    cfg = _cfg(final_iterations=0, keyframe_max_gap=2, heldout_every=0, track_reference=reference,
               failed_pose="tracked", deblur_iterations=3, mode=mode)
    sysm = SlamSystem(seq, cfg, tmp_path / "o", progress=False)
    _route_blurry(sysm, monkeypatch, 2, "deblurred")  # the third frame (a keyframe: max gap 2)
    sysm.run()
    recs = sysm.records
    assert [r.keyframe for r in recs] == [True, False, True, False, True]
    assert recs[2].frame_class == "deblurred" and recs[3].frame_class == "sharp"
    assert recs[3].ref_kf == (0 if reference == "sharp" else 1)
    _, T = sysm.trajectory()
    err = float(np.linalg.norm(T[3][:3, 3] - seq[3].T_wc[:3, 3]))
    assert err < DEMO_ATE_BOUND_M, err
    if mode == "parallel":
        return
    # with the last keyframe deblurred too: the sharp one two back is the reference while the view overlaps it;
    # a view that no longer does (20 m behind) falls back to the last keyframe
    sysm.backend.keyframes[-1].frame_class = "deblurred"
    near, far = seq[4].T_wc, seq[4].T_wc.copy()
    far[:3, 3] -= 20.0 * far[:3, 2]
    assert sysm._tracking_keyframe(sysm.last_frame, near)[0].kf_id == (0 if reference == "sharp" else 2)
    assert sysm._tracking_keyframe(sysm.last_frame, far)[0].kf_id == 2


def _bound_run(tmp_path, monkeypatch, blurry_bound: float, keyframe_max_gap: int):
    """4 demo frames, the third routed blurry (deblurred if made a keyframe), the sharp frames' photometric bound so
    small that every sharp-to-sharp alignment fails, the blurry frames' one ``blurry_bound``: ``(system, seq)``."""
    seq = open_sequence("demo:160x120", num_frames=4)
    cfg = _cfg(final_iterations=0, keyframe_max_gap=keyframe_max_gap, heldout_every=0, failed_pose="tracked",
               deblur_iterations=3,
               **{"tracking.max_scale_photometric": 1e-9, "tracking.max_scale_photometric_blurry": blurry_bound})
    sysm = SlamSystem(seq, cfg, tmp_path / "o", progress=False)
    _route_blurry(sysm, monkeypatch, 2, "deblurred")
    sysm.run()
    return sysm, seq


@pytest.mark.parametrize("blurry_bound", [1.0, 1e-9])
def test_blurry_frames_have_their_own_photometric_bound(tmp_path, monkeypatch, blurry_bound):
    """A frame routed blurry, and the frame tracked against it as a keyframe, are judged with
    tracking.max_scale_photometric_blurry; sharp frames against sharp keyframes with max_scale_photometric (here
    so small that every such alignment fails). Equal bounds (the strict ablation) fail the blurry ones too."""
    sysm, seq = _bound_run(tmp_path, monkeypatch, blurry_bound, keyframe_max_gap=2)  # the third frame a keyframe
    recs = sysm.records
    assert [r.frame_class for r in recs] == ["sharp", "sharp", "deblurred", "sharp"]
    assert [r.keyframe for r in recs] == [True, False, True, False]
    loose = blurry_bound == 1.0
    assert [r.track_ok for r in recs[1:]] == [False, loose, loose]
    if loose:  # the accepted alignments' poses are kept: close to the truth
        _, T = sysm.trajectory()
        for k in (2, 3):
            assert np.linalg.norm(T[k][:3, 3] - seq[k].T_wc[:3, 3]) < DEMO_ATE_BOUND_M


@pytest.mark.parametrize("blurry_bound", [1.0, 1e-9])
def test_a_blurry_previous_frame_loosens_the_frame_to_frame_bound(tmp_path, monkeypatch, blurry_bound):
    """The frame-to-frame alignment of a sharp frame to a previous frame routed blurry (not a keyframe) is judged
    with the blurry bound, its alignment to the sharp keyframe with the sharp one (here failing every time): the
    frame is tracked through the frame-to-frame stage exactly when the blurry bound passes."""
    sysm, _ = _bound_run(tmp_path, monkeypatch, blurry_bound, keyframe_max_gap=10)  # no keyframe after the first
    recs = sysm.records
    assert [r.frame_class for r in recs] == ["sharp", "sharp", "blurry", "sharp"]  # no keyframe: not deblurred
    assert [r.keyframe for r in recs] == [True, False, False, False]
    loose = blurry_bound == 1.0
    assert [r.track_ok for r in recs[1:]] == [False, loose, loose]


def _restored_run(tmp_path, monkeypatch, name, **kw):
    """A 6-frame demo run with processed frames 2 (no keyframe) and 3 (a keyframe: max gap 3) routed blurry and
    deblurred: ``(records, trajectory, frames Router.restore was called on)``."""
    seq = open_sequence("demo:160x120", num_frames=6)
    cfg = _cfg(final_iterations=0, keyframe_max_gap=3, heldout_every=0, deblur_iterations=3, **kw)
    sysm = SlamSystem(seq, cfg, tmp_path / name, progress=False)
    for k in (2, 3):
        _route_blurry(sysm, monkeypatch, k, "deblurred")
    restored = []
    real = sysm.router.restore

    def restore(rgb, dec, *a, **k):
        restored.append(len(sysm.records))
        return real(rgb, dec, *a, **k)

    monkeypatch.setattr(sysm.router, "restore", restore)
    sysm.run()
    return sysm.records, sysm.trajectory()[1], restored


def test_restore_frames_keyframes_deblurs_only_what_is_used(tmp_path, monkeypatch):
    """restore_frames=keyframes deblurs the blurry keyframe only (the other blurry frame stays ``blurry``) and gives
    exactly the trajectory of restore_frames=all; where the pose depends on the restoration (failed_pose=predicted)
    every blurry frame is deblurred."""
    recs_all, T_all, restored_all = _restored_run(tmp_path, monkeypatch, "all", restore_frames="all")
    recs_kf, T_kf, restored_kf = _restored_run(tmp_path, monkeypatch, "kf", restore_frames="keyframes")
    assert [r.keyframe for r in recs_all] == [True, False, False, True, False, False]
    assert [r.frame_class for r in recs_all][1:5] == ["sharp", "deblurred", "deblurred", "sharp"]
    assert [r.frame_class for r in recs_kf][1:5] == ["sharp", "blurry", "deblurred", "sharp"]
    assert restored_all == [2, 3] and restored_kf == [3]
    assert recs_kf[2].laplacian_ratio is None and recs_kf[3].laplacian_ratio == recs_all[3].laplacian_ratio
    np.testing.assert_array_equal(T_kf, T_all)
    _, _, restored_pred = _restored_run(tmp_path, monkeypatch, "pred", restore_frames="keyframes",
                                        failed_pose="predicted")
    assert restored_pred == [2, 3]
    with pytest.raises(ConfigError, match="restore_frames"):
        _cfg(restore_frames="some")


def test_interrupt_writes_checkpoint_and_resume_finishes(tmp_path, monkeypatch):
    seq = open_sequence("demo:160x120", num_frames=8)
    cfg = _cfg(final_iterations=0, checkpoint_every=1)
    sysm = SlamSystem(seq, cfg, tmp_path / "o", progress=False)
    real_step = sysm.step

    def step(k):
        if k == 5:
            raise KeyboardInterrupt
        return real_step(k)

    monkeypatch.setattr(sysm, "step", step)
    res = sysm.run()
    assert res.interrupted and res.frames == 5
    assert (tmp_path / "o" / "checkpoint.pt").is_file()
    assert len(np.loadtxt(tmp_path / "o" / "trajectory.txt")) == 5  # what was estimated so far
    with pytest.raises(ConfigError, match="--resume"):
        SlamSystem(seq, cfg, tmp_path / "o", progress=False).run()
    with pytest.raises(ConfigError, match="another sequence or configuration"):
        SlamSystem(seq, _cfg(final_iterations=0, checkpoint_every=1, seed=3), tmp_path / "o",
                   progress=False).run(resume=True)
    done = SlamSystem(seq, cfg, tmp_path / "o", progress=False).run(resume=True)
    assert not done.interrupted and done.frames == 8
    traj = np.loadtxt(tmp_path / "o" / "trajectory.txt")
    assert len(traj) == 8 and not (tmp_path / "o" / "checkpoint.pt").exists()
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.02


def test_sequence_without_depth_is_a_clear_error(tmp_path):
    from blurbench.io import write_image

    folder = tmp_path / "imgs"
    seq = open_sequence("demo:64x48", num_frames=3)
    for i in range(3):
        write_image(folder / f"{i:04d}.png", seq[i].rgb())
    with pytest.raises(DataMissingError, match="no depth") as e:
        SlamSystem(open_sequence(str(folder)), _cfg(), tmp_path / "o", progress=False)
    assert "--depth-prior" in str(e.value)


def test_config_validation_and_nested_sections():
    cfg = build_config(SlamConfig, {"tracking.levels": 2, "mapping": {"window": 4}, "loop.min_inliers": 30})
    assert cfg.tracking.levels == 2 and cfg.mapping.window == 4 and cfg.loop.min_inliers == 30
    with pytest.raises(ConfigError, match="blur_handling"):
        build_config(SlamConfig, {"blur_handling": "sometimes"})
    with pytest.raises(ConfigError, match="mapping"):
        build_config(SlamConfig, {"mapping.windoww": 3})
    with pytest.raises(ConfigError, match="max_scale_photometric_blurry"):
        build_config(SlamConfig, {"tracking.max_scale_photometric_blurry": 0.0})


def test_cli_slam_runs_and_prints_its_evaluation(tmp_path, monkeypatch, capsys):
    from blurbench.cli import main

    monkeypatch.setenv("BLURBENCH_CACHE", str(tmp_path / "cache"))
    rc = main(["-q", "slam", "--seq", "demo", "--demo-frames", "6", "--width", "96", "--height", "72",
               "--final-iterations", "5", "--set", "mapping.iterations=5", "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert rc == 0 and "ATE RMSE" in out and "keyframe PSNR" in out
    assert (tmp_path / "o" / "metrics.json").is_file()
    assert main(["-q", "slam", "--seq", "demo", "--blur-handling", "maybe", "--out", str(tmp_path / "x")]) == 2


def _out_and_back_sequence(n: int = 28, fps: float = 10.0):
    """The demo room seen along an out-and-back path: from a desk view 0.3 m sideways with a 12° turn and back to
    the start (frame n/2 .. n: the same views again), rendered exactly."""
    from blurbench.color import linear_to_srgb8
    from blurbench.datasets.base import Frame, Sequence
    from blurbench.datasets.demo import DemoRenderer, demo_intrinsics, demo_trajectory
    from blurbench.geometry import make_T, rotation_exp

    K = demo_intrinsics(160, 120)
    renderer = DemoRenderer(K, supersample=1)
    traj = demo_trajectory()
    T0 = traj.T_wc[int(np.searchsorted(traj.timestamps_s, traj.timestamps_s[0] + 2.0))]
    frames = []
    for i in range(n):
        u = min(i, n // 2) / (n // 2) if i <= n // 2 else (n - 1 - i) / (n - 1 - n // 2)  # 0 -> 1 -> 0
        u = float(np.clip(u, 0.0, 1.0))
        T = T0 @ make_T(rotation_exp(np.array([0.0, np.radians(-12.0) * u, 0.0])), np.array([0.3 * u, 0.0, 0.0]))
        frames.append(Frame(i, 1000.0 + i / fps, K, f"{i:04d}",
                            rgb_loader=(lambda T=T: linear_to_srgb8(renderer.render(T)[0])),
                            depth_loader=(lambda T=T: renderer.render(T)[1]), T_wc=T))
    return Sequence("out-and-back", "memory", frames)


def test_loop_closure_inside_the_system_lowers_the_error_after_it(tmp_path, monkeypatch):
    """Odometry is given a drift (every alignment's result is off by 3 mm and 0.3°); the camera returns to its start,
    the loop detector recognises the first keyframe, and the pose graph pulls the trajectory back: the frames after
    the loop are closer to the ground truth than without loop closure."""
    from blurbench.geometry import make_T, rotation_exp
    from blurbench.slam import tracking

    real_track = tracking.track
    bias = make_T(rotation_exp(np.array([0.0, 0.0, np.radians(0.3)])), np.array([0.003, 0.0, 0.0]))

    def drifting(ref, cur, T_init, cfg):
        r = real_track(ref, cur, T_init, cfg)
        r.T_ref_cur = r.T_ref_cur @ bias
        return r

    monkeypatch.setattr(tracking, "track", drifting)
    seq = _out_and_back_sequence()
    common = dict(blur_handling="off", final_iterations=0, global_every=0, heldout_every=0, write_renders=False,
                  keyframe_translation_m=0.04, keyframe_rotation_deg=3.0, **{"loop.min_time_gap_s": 1.0})
    runs = {}
    for loops in (True, False):
        res = run_slam(seq, _cfg(loop_closure=loops, **common), tmp_path / f"loops-{loops}", progress=False)
        runs[loops] = res
    assert runs[True].loops >= 1 and runs[False].loops == 0
    rt = json.loads((runs[True].out_dir / "runtime.json").read_text())
    first = min(lp["query_kf"] for lp in rt["loops"])
    kf_frames = [int(r["index"]) for r in csv.DictReader(open(runs[True].out_dir / "frames.csv"))
                 if r["keyframe"] == "1"]
    after = kf_frames[first]  # the frame whose keyframe closed the first loop
    gt = np.stack([f.T_wc for f in seq])

    def err_after(res):  # no alignment: the first frame anchors both at the ground truth
        T = np.loadtxt(res.out_dir / "trajectory.txt")[:, 1:4]
        return float(np.sqrt(np.mean(np.sum((T[after:] - gt[after:, :3, 3]) ** 2, axis=1))))

    with_loops, without = err_after(runs[True]), err_after(runs[False])
    assert with_loops < 0.5 * without, (with_loops, without)
