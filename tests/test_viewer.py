"""The SLAM viewer (blurbench.slam.viewer): the observer hooks on a short demo run (what they are given, on which
thread, in both modes), outputs byte-identical with and without a viewer, and a rerun recording written by
``blurbench slam --rerun-save`` and read back. The rerun tests skip without rerun-sdk (the ``viewer`` extra)."""

from __future__ import annotations

import csv
import importlib.util
import os
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from blurbench.config import build_config
from blurbench.errors import ConfigError, MissingDependencyError
from blurbench.slam import DemoInput, SlamConfig, open_slam_input, run_slam
from blurbench.slam.viewer import (RERUN_ENTITIES, FinalState, RerunViewer, RunInfo, SlamViewer, create_viewer,
                                   grpc_url, map_preview, viewer_from_options)

HAVE_RERUN = importlib.util.find_spec("rerun") is not None
needs_rerun = pytest.mark.skipif(not HAVE_RERUN, reason="rerun-sdk not installed (pip install 'blurbench[viewer]')")

# 6 exact demo frames (no blur to synthesize: the cheapest input), a keyframe every 2 cm (two keyframes), few iterations
FRAMES, W, H = 6, 96, 72
OPTS = {"width": W, "height": H, "final_iterations": 5, "global_iterations": 5, "threads": 1, "mapping.iterations": 5,
        "keyframe_translation_m": 0.02}
CLI_OPTS = ["--demo-frames", str(FRAMES), "--demo-blur", "none", "--width", str(W), "--height", str(H),
            "--final-iterations", "5", "--global-iterations", "5", "--threads", "1", "--set", "mapping.iterations=5",
            "--keyframe-translation-m", "0.02"]
MAP_POINTS = 500
SAME_FILES = ("trajectory.txt", "keyframes.txt", "map.ply")


class CallLog(SlamViewer):
    """Records every hook call with its thread and (copies of) its arguments."""

    name = "calllog"
    map_every = 1
    map_points = MAP_POINTS

    def __init__(self):
        self.calls: list[tuple[str, int, tuple]] = []

    def _log(self, name, *args):
        self.calls.append((name, threading.get_ident(), args))

    def on_start(self, info):
        self._log("start", info)

    def on_frame(self, rec, image_rgb, T_wc_est, T_wc_gt):
        self._log("frame", rec, image_rgb.copy(), np.array(T_wc_est), None if T_wc_gt is None else np.array(T_wc_gt))

    def on_keyframe(self, kf_id, rec, T_wc):
        self._log("keyframe", kf_id, rec, np.array(T_wc))

    def on_loop(self, i, j):
        self._log("loop", i, j)

    def on_poses(self, keyframe_T_wc, trajectory_T_wc):
        self._log("poses", np.array(keyframe_T_wc), np.array(trajectory_T_wc))

    def on_map(self, means, colours, total):
        self._log("map", means, colours, total)

    def on_end(self, final):
        self._log("end", final)

    def close(self):
        self._log("close")

    def of(self, name):
        return [c[2] for c in self.calls if c[0] == name]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The short demo input (blur synthesized once into a private cache) and a run without a viewer."""
    root = tmp_path_factory.mktemp("viewer")
    old = os.environ.get("BLURBENCH_CACHE")
    os.environ["BLURBENCH_CACHE"] = str(root / "cache")
    try:
        seq = open_slam_input("demo", root / "base", W, H, DemoInput(frames=FRAMES, blur="none"), progress=False)
        cfg = build_config(SlamConfig, OPTS)
        base = run_slam(seq, cfg, root / "base", progress=False)
        yield seq, root, base
    finally:
        if old is None:
            os.environ.pop("BLURBENCH_CACHE", None)
        else:
            os.environ["BLURBENCH_CACHE"] = old


def _tum(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#").reshape(-1, 8)


def _frames_csv(out: Path) -> list[dict]:
    with open(out / "frames.csv") as f:
        return list(csv.DictReader(f))


def _assert_same_results(out: Path, base: Path) -> None:
    for name in SAME_FILES:
        assert (out / name).read_bytes() == (base / name).read_bytes(), f"{name} differs with a viewer"
    untimed = [{k: v for k, v in r.items() if not k.endswith("_s") or k == "timestamp_s"} for r in _frames_csv(out)]
    assert untimed == [{k: v for k, v in r.items() if not k.endswith("_s") or k == "timestamp_s"}
                       for r in _frames_csv(base)]


def _calllog_run(demo, mode: str) -> tuple[CallLog, Path]:
    seq, root, _ = demo
    viewer = CallLog()
    out = root / f"calllog-{mode}"
    run_slam(seq, build_config(SlamConfig, {**OPTS, "mode": mode}), out, progress=False, viewer=viewer)
    return viewer, out


@pytest.mark.parametrize("mode", ["sequential", "parallel"])
def test_hooks_see_the_run_on_the_main_thread_and_change_nothing(demo, mode):
    seq, root, base = demo
    v, out = _calllog_run(demo, mode)
    names = [c[0] for c in v.calls]
    assert names[0] == "start" and names[-2:] == ["end", "close"]
    assert {c[1] for c in v.calls} == {threading.main_thread().ident}, "a hook ran off the main thread"
    info = v.of("start")[0][0]
    assert isinstance(info, RunInfo) and (info.width, info.height, info.num_frames, info.mode) == (W, H, FRAMES, mode)

    frames = v.of("frame")
    traj = _tum(out / "trajectory.txt")
    assert [f[0].index for f in frames] == list(range(FRAMES))
    for rec, img, T_est, T_gt in frames:
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        np.testing.assert_array_equal(T_gt, seq[rec.index].T_wc)
        assert np.all(np.isfinite(T_est))
    np.testing.assert_allclose(frames[0][2], seq[0].T_wc, atol=1e-12)  # the first frame anchors at the truth
    rows = _frames_csv(out)
    np.testing.assert_allclose([f[0].detector_score for f in frames], [float(r["detector_score"]) for r in rows],
                               atol=1e-6)

    kf_rows = _tum(out / "keyframes.txt")
    kfs = v.of("keyframe")
    assert [k[0] for k in kfs] == list(range(len(kf_rows))) and len(kf_rows) >= 2
    assert [k[1].index for k in kfs] == [int(r["index"]) for r in rows if r["keyframe"] == "1"]
    poses = v.of("poses")
    assert len(poses) >= len(kfs) and len(poses[-1][0]) == len(kf_rows)

    maps = v.of("map")  # map_every = 1: once per keyframe (parallel: once it is in a snapshot, if before the end)
    assert len(maps) == len(kfs) if mode == "sequential" else 1 <= len(maps) <= len(kfs)
    for means, colours, total in maps:
        assert means.shape == colours.shape == (min(total, MAP_POINTS), 3) and total > 0
        assert colours.min() >= 0 and colours.max() <= 1
    final = v.of("end")[0][0]
    assert isinstance(final, FinalState) and not final.interrupted and final.loops == []
    np.testing.assert_allclose(final.T_wc[:, :3, 3], traj[:, 1:4], atol=1e-9)
    np.testing.assert_allclose(final.keyframe_T_wc[:, :3, 3], kf_rows[:, 1:4], atol=1e-9)
    assert final.keyframe_frames == [k[1].index for k in kfs]
    assert final.metrics is not None and final.metrics["ate_rmse_m"] == base.metrics["ate_rmse_m"]
    if mode == "sequential":
        _assert_same_results(out, base.out_dir)


def _read_rrd(path: Path) -> dict[str, list[dict]]:
    """Entity path -> its rows (column name -> value), static rows included."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict]] = defaultdict(list)
    for ch in RrdReader(str(path)).stream():
        rb = ch.to_record_batch()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names if n != "rerun.controls.RowId"}
        for i in range(rb.num_rows):
            rows[ch.entity_path].append({n: c[i] for n, c in cols.items()})
    return rows


def _col(rows: list[dict], name: str) -> list[dict]:
    return sorted((r for r in rows if r.get(name) is not None), key=lambda r: r.get("frame", -1))


@needs_rerun
def test_cli_writes_a_rerun_recording_that_reads_back(demo, capsys):
    import json

    from blurbench.cli import main

    seq, root, base = demo
    out, rrd = root / "rerun", root / "rec" / "run.rrd"
    rc = main(["-q", "slam", "--seq", "demo", *CLI_OPTS, "--out", str(out),
               "--rerun-save", str(rrd), "--viewer-map-every", "1", "--viewer-map-points", str(MAP_POINTS)])
    assert rc == 0, capsys.readouterr()
    _assert_same_results(out, base.out_dir)
    assert rrd.is_file() and not [p for p in rrd.parent.iterdir() if p != rrd], "temporary files left behind"
    rows = _read_rrd(rrd)
    E = {k: "/" + v for k, v in RERUN_ENTITIES.items()}

    images = _col(rows[E["image"]], "EncodedImage:blob")
    assert [r["frame"] for r in images] == list(range(FRAMES))  # one image per processed frame
    pinhole = _col(rows[E["image"]], "Pinhole:resolution")
    assert len(pinhole) == 1 and np.allclose(pinhole[0]["Pinhole:resolution"], [W, H])
    assert len(_col(rows[E["camera"]], "Transform3D:translation")) == FRAMES
    assert all(r["time"] is not None for r in images)  # the sequence-time timeline too

    csv_rows = _frames_csv(out)
    scores = _col(rows[E["score"]], "Scalars:scalars")
    assert [r["frame"] for r in scores] == list(range(FRAMES))
    np.testing.assert_allclose([r["Scalars:scalars"][0] for r in scores],
                               [float(r["detector_score"]) for r in csv_rows], atol=1e-6)
    np.testing.assert_allclose([r["Scalars:scalars"][0] for r in _col(rows[E["threshold"]], "Scalars:scalars")],
                               [float(r["threshold"]) for r in csv_rows], atol=1e-6)
    texts = [r["TextLog:text"][0] for r in _col(rows[E["class"]], "TextLog:text")]
    assert [t.split(": ")[1].split(" ")[0] for t in texts] == [r["class"] for r in csv_rows]

    kf_rows = _tum(out / "keyframes.txt")
    cams = sorted(e for e in rows if e.startswith(E["keyframe_cameras"] + "/"))
    assert len(cams) == len(kf_rows) >= 2
    last_kf = _col(rows[E["keyframes"]], "Points3D:positions")[-1]["Points3D:positions"]
    np.testing.assert_allclose(last_kf, kf_rows[:, 1:4], atol=1e-6)

    traj = _tum(out / "trajectory.txt")
    final = _col(rows[E["final_estimate"]], "LineStrips3D:strips")
    assert len(final) == 1
    np.testing.assert_allclose(final[0]["LineStrips3D:strips"][0], traj[:, 1:4], atol=1e-6)
    metrics = json.loads((out / "metrics.json").read_text())
    R, t = np.array(metrics["contract"]["R_align"]), np.array(metrics["contract"]["t_align"])
    aligned = np.array(_col(rows[E["final_aligned"]], "LineStrips3D:strips")[0]["LineStrips3D:strips"][0])
    gt = np.stack([seq[k].T_wc[:3, 3] for k in range(FRAMES)])
    err = np.sqrt(np.mean(np.sum((aligned - gt) ** 2, axis=1)))
    np.testing.assert_allclose(aligned, (R @ traj[:, 1:4].T).T + t, atol=1e-5)
    assert abs(err - metrics["ate_rmse_m"]) < 1e-5  # aligned as the evaluation aligned it: the same ATE
    gt_strip = _col(rows[E["groundtruth"]], "LineStrips3D:strips")[-1]["LineStrips3D:strips"][0]
    np.testing.assert_allclose(gt_strip, gt, atol=1e-6)

    runtime = json.loads((out / "runtime.json").read_text())
    maps = _col(rows[E["map"]], "Points3D:positions")
    assert len(maps) == len(kf_rows) + 1  # every keyframe (map_every 1) and the end
    last = maps[-1]
    assert len(last["Points3D:positions"]) == len(last["Points3D:colors"]) == min(MAP_POINTS, runtime["gaussians"])
    renders = _col(rows[E["render"]], "Image:buffer")
    assert len(renders) == len(list((out / "renders").glob("*.png"))) == len(kf_rows)
    assert len(_col(rows[E["render_gt"]], "Image:buffer")) == len(kf_rows)
    assert [r["frame"] for r in renders] == [int(r["index"]) for r in csv_rows if r["keyframe"] == "1"]


# ---------------------------------------------------------------------------------------------- no SLAM run
def _info(tmp_path) -> RunInfo:
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    return RunInfo(sequence="synthetic", out_dir=tmp_path, K=K, width=32, height=24, num_frames=3, mode="sequential")


def _record(k: int, keyframe: bool):
    from blurbench.slam.records import FrameRecord

    return FrameRecord(index=k, timestamp_s=100.0 + k, name=str(k), detector_score=0.5 + k, sharpness=0.5 + k,
                       threshold=0.3, frame_class=("sharp", "deblurred", "failed")[k % 3], laplacian_ratio=None,
                       tracked=True, track_ok=True, track_residual=None, inlier_ratio=None, keyframe=keyframe,
                       ref_kf=k, T_kf_frame=np.eye(4), time_s=0.0)


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


@needs_rerun
def test_rerun_viewer_logs_loop_edges_between_the_keyframes(tmp_path):
    v = RerunViewer(save=tmp_path / "loop.rrd", map_every=1, map_points=10)
    v.on_start(_info(tmp_path))
    img = np.zeros((24, 32, 3), np.uint8)
    poses = [_pose(0.0), _pose(1.0), _pose(0.1)]
    for k in range(3):
        rec = _record(k, True)
        v.on_frame(rec, img, poses[k], poses[k])
        v.on_keyframe(k, rec, poses[k])
    v.on_loop(2, 0)
    v.on_poses(np.stack(poses), np.stack(poses))
    v.on_end(FinalState(timestamps_s=np.array([100.0, 101.0, 102.0]), T_wc=np.stack(poses), gt_T_wc=poses,
                        keyframe_T_wc=np.stack(poses), keyframe_frames=[0, 1, 2], map_means=None, map_colours=None,
                        map_size=0, loops=[(2, 0)], metrics=None, out_dir=tmp_path, summary="3 frames",
                        interrupted=False))
    v.close()
    rows = _read_rrd(tmp_path / "loop.rrd")
    seg = _col(rows["/" + RERUN_ENTITIES["loops"]], "LineStrips3D:strips")[-1]["LineStrips3D:strips"]
    np.testing.assert_allclose(seg, [[[0.1, 0, 0], [0.0, 0, 0]]])  # keyframe 2 -> keyframe 0
    codes = [r["Scalars:scalars"][0] for r in _col(rows["/" + RERUN_ENTITIES["class_code"]], "Scalars:scalars")]
    assert codes == [0.0, 2.0, 3.0]  # sharp, deblurred, failed (FRAME_CLASS_CODES)
    events = [r["TextLog:text"][0] for r in _col(rows["/" + RERUN_ENTITIES["events"]], "TextLog:text")]
    assert any("loop closed: keyframe 2 -> 0" in e for e in events)


@needs_rerun
def test_a_run_that_fails_leaves_no_recording(tmp_path):
    v = RerunViewer(save=tmp_path / "fail.rrd")
    v.on_start(_info(tmp_path))
    v.on_frame(_record(0, True), np.zeros((24, 32, 3), np.uint8), np.eye(4), None)
    v.close()  # no on_end: the run stopped
    assert list(tmp_path.iterdir()) == []


@needs_rerun
def test_rerun_viewer_downscales_images_and_their_camera(tmp_path):
    v = RerunViewer(save=tmp_path / "s.rrd", image_scale=0.5, jpeg_quality=None)
    v.on_start(_info(tmp_path))
    v.on_frame(_record(0, False), np.full((24, 32, 3), 7, np.uint8), np.eye(4), None)
    v._ended = True  # as after on_end
    v.close()
    rows = _read_rrd(tmp_path / "s.rrd")["/" + RERUN_ENTITIES["image"]]
    pin = _col(rows, "Pinhole:resolution")[0]
    assert np.allclose(pin["Pinhole:resolution"], [16, 12])
    K = np.array(pin["Pinhole:image_from_camera"]).reshape(3, 3).T  # stored column-major
    np.testing.assert_allclose([K[0, 0], K[0, 2], K[1, 2]], [25.0, 7.5, 5.5])
    pixels = _col(rows, "Image:buffer")[0]["Image:buffer"][0]
    assert len(pixels) == 16 * 12 * 3 and set(pixels) == {7}


def test_viewer_registry_and_options(monkeypatch):
    assert viewer_from_options() is None and viewer_from_options("none") is None
    with pytest.raises(ConfigError, match="need --viewer rerun"):
        viewer_from_options("none", rerun_save="x.rrd")
    with pytest.raises(ConfigError, match="did you mean 'rerun'"):
        create_viewer("rerum")
    assert type(create_viewer("none")) is SlamViewer
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ConfigError, match="--rerun-save"):
        viewer_from_options("rerun")  # headless, nowhere to send the run
    assert grpc_url("10.0.0.2:9877") == "rerun+http://10.0.0.2:9877/relay"
    assert grpc_url("9876") == "rerun+http://127.0.0.1:9876/relay"
    assert grpc_url("rerun+http://h:1/relay") == "rerun+http://h:1/relay"
    with pytest.raises(ConfigError, match="HOST:PORT"):
        grpc_url("somewhere")
    with pytest.raises(ConfigError, match="image_scale"):
        RerunViewer(save="x.rrd", image_scale=0)


def test_missing_rerun_names_the_extra(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'blurbench\[viewer\]'"):
        viewer_from_options(rerun_save=str(tmp_path / "r.rrd"))


def test_map_preview_is_an_even_deterministic_subsample():
    import torch

    means = torch.arange(30, dtype=torch.float32).reshape(10, 3)
    colours = torch.linspace(-0.5, 1.5, 30).reshape(10, 3)
    m, c, n = map_preview(means, colours, 4)
    assert n == 10 and m.shape == c.shape == (4, 3) and m.dtype == np.float32
    np.testing.assert_array_equal(m[:, 0], [0, 9, 18, 27])  # rows 0, 3, 6, 9
    assert c.min() == 0.0 and c.max() == 1.0
    state = torch.get_rng_state()
    m2, _, _ = map_preview(means, colours, 4)
    assert torch.equal(state, torch.get_rng_state()) and np.array_equal(m, m2)
    assert map_preview(means, colours, 0) is None and map_preview(means[:0], colours[:0], 5) is None
    full, _, _ = map_preview(means.numpy(), colours.numpy(), 100)
    np.testing.assert_array_equal(full, means.numpy())


def test_class_codes_follow_the_front_ends_classes():
    """frame/class_code numbers the classes in the front end's order (viewer.py spells them out to stay torch-free)."""
    from blurbench.evaluation.plots import CLASS_COLOURS
    from blurbench.slam.frontend import FRAME_CLASSES
    from blurbench.slam.viewer import FRAME_CLASS_CODES

    assert list(FRAME_CLASS_CODES) == list(FRAME_CLASSES) == list(CLASS_COLOURS)
    assert list(FRAME_CLASS_CODES.values()) == list(range(len(FRAME_CLASSES)))
