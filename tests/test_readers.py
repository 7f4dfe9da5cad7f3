"""Tests of the dataset readers (one module per family under ``blurbench.datasets``, re-exported by ``.readers``).

The 7-Scenes flat reader runs on the real frames in /work/shared/data/7scenes_redkitchen (skipped when absent);
every other layout is written by the tests in ``tmp_path`` with known poses, intrinsics and pixel values.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from blurbench.datasets import Intrinsics, detect_format, open_sequence
from blurbench.datasets import readers as R
from blurbench.errors import ConfigError, DataFormatError, DataMissingError
from blurbench.geometry import interpolate_pose, make_T, rotation_exp
from blurbench.io import write_image

REDKITCHEN = Path("/work/shared/data/7scenes_redkitchen")
needs_redkitchen = pytest.mark.skipif(not (REDKITCHEN / "frame-000000.pose.txt").is_file(),
                                      reason="7-Scenes redkitchen sample not available")


# ---------------------------------------------------------------------------------------------------------------------
# helpers



def assert_pose_close(T: np.ndarray, expected: np.ndarray, atol: float) -> None:
    """Readers project stored rotations onto SO(3): the pose equals the file's to ``atol`` and is rigid."""
    np.testing.assert_allclose(T, expected, atol=atol, rtol=0)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])

def rand_pose(rng: np.random.Generator) -> np.ndarray:
    return make_T(rotation_exp(rng.normal(size=3)), rng.normal(size=3))


def write_matrix(path: Path, T: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in np.atleast_2d(T)) + "\n")


def pose_line(T: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in T.reshape(-1))


def solid(h: int, w: int, value) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = value
    return img


def truncate(path: Path, keep: int = 40) -> None:
    path.write_bytes(path.read_bytes()[:keep])


class DecodeCounter:
    """Counts cv2.imdecode calls (every pixel read in blurbench.io goes through it)."""

    def __init__(self, monkeypatch):
        self.calls = 0
        real = cv2.imdecode

        def counting(*a, **k):
            self.calls += 1
            return real(*a, **k)

        monkeypatch.setattr(cv2, "imdecode", counting)


# ---------------------------------------------------------------------------------------------------------------------
# 7-Scenes


@needs_redkitchen
def test_7scenes_flat_real_data(monkeypatch):
    counter = DecodeCounter(monkeypatch)
    assert detect_format(REDKITCHEN) == "7scenes"
    seq = open_sequence(REDKITCHEN)
    assert counter.calls == 0, "opening must not decode any image"
    assert seq.format == "7scenes" and len(seq) == 500 and seq.meta["layout"] == "flat"
    k = seq.intrinsics
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (640, 480, 585.0, 585.0, 320.0, 240.0)
    assert_pose_close(seq[0].T_wc, np.loadtxt(REDKITCHEN / "frame-000000.pose.txt"), atol=5e-4)
    assert_pose_close(seq[499].T_wc, np.loadtxt(REDKITCHEN / "frame-000499.pose.txt"), atol=5e-4)
    assert seq.has_poses and seq.has_depth
    assert seq[30].timestamp_s == pytest.approx(1.0) and "synthetic" in seq.meta["timestamps"]
    rgb = seq[0].rgb()
    assert counter.calls == 1
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    d = seq[0].depth_m()
    assert d.shape == (480, 640) and d.dtype == np.float32
    valid = d[d > 0]
    assert valid.size > 0.3 * d.size
    assert 0.3 < np.median(valid) < 5.0 and valid.min() > 0.2 and valid.max() < 8.0


def _build_7scenes_official(tmp_path: Path) -> Path:
    scene = tmp_path / "redkitchen"
    for seq, idx in (("seq-01", (0, 1, 2)), ("seq-02", (10, 11))):
        d = scene / seq
        d.mkdir(parents=True)
        for k, i in enumerate(idx):
            src = f"frame-{i:06d}"
            dst = f"frame-{k:06d}"
            img = cv2.imread(str(REDKITCHEN / f"{src}.color.jpg"))
            cv2.imwrite(str(d / f"{dst}.color.png"), img)  # official layout: PNG colour
            shutil.copy(REDKITCHEN / f"{src}.pose.txt", d / f"{dst}.pose.txt")
            dep = cv2.imread(str(REDKITCHEN / f"{src}.depth.png"), cv2.IMREAD_UNCHANGED)
            if seq == "seq-02":
                dep[:10, :10] = 65535  # the Kinect's "invalid" code
            cv2.imwrite(str(d / f"{dst}.depth.png"), dep)
    return scene


@needs_redkitchen
def test_7scenes_official_layout(tmp_path):
    scene = _build_7scenes_official(tmp_path)
    assert detect_format(scene) == "7scenes"
    seq = open_sequence(scene)
    assert seq.format == "7scenes" and len(seq) == 3
    assert seq.meta["seq"] == "seq-01" and "default" in seq.meta["seq_choice"]
    assert seq.meta["seqs_available"] == ["seq-01", "seq-02"]
    assert seq.intrinsics == R.SEVEN_SCENES_CAMERA and "official" in seq.meta["camera"]
    assert_pose_close(seq[1].T_wc, np.loadtxt(REDKITCHEN / "frame-000001.pose.txt"), atol=5e-4)

    # `seq` is open_sequence's own first argument, so the option travels as `sequence=` (or seq= to the reader)
    s2 = open_sequence(scene, sequence=2)
    assert len(s2) == 2 and s2.meta["seq"] == "seq-02"
    assert_pose_close(s2[0].T_wc, np.loadtxt(REDKITCHEN / "frame-000010.pose.txt"), atol=5e-4)
    d = s2[0].depth_m()
    assert np.all(d[:10, :10] == 0), "raw 65535 must be invalid (0)"
    raw = cv2.imread(str(scene / "seq-02" / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    ok = (raw > 0) & (raw < 65535)
    np.testing.assert_allclose(d[ok], raw[ok] / 1000.0, rtol=1e-6)
    assert R.read_7scenes(scene, seq="seq-02").meta["seq"] == "seq-02"

    direct = open_sequence(scene / "seq-02")
    assert direct.format == "7scenes" and len(direct) == 2 and direct.meta["seq"] == "seq-02"
    assert direct.name == "redkitchen_seq-02"

    with pytest.raises(DataMissingError, match="seq-07"):
        open_sequence(scene, sequence=7)
    with pytest.raises(ConfigError):
        open_sequence(scene / "seq-02", sequence=1)


def _build_7scenes_small(root: Path, n: int = 3) -> tuple[Path, list[np.ndarray]]:
    rng = np.random.default_rng(7)
    root.mkdir(parents=True)
    poses = []
    for i in range(n):
        write_image(root / f"frame-{i:06d}.color.png", solid(6, 8, (i * 20, 50, 100)))
        dep = np.full((6, 8), 1000 + 100 * i, np.uint16)
        dep[0, 0] = 65535
        write_image(root / f"frame-{i:06d}.depth.png", dep)
        T = rand_pose(rng)
        write_matrix(root / f"frame-{i:06d}.pose.txt", T)
        poses.append(T)
    return root, poses


SMALL_K = Intrinsics(8, 6, 10.0, 10.0, 3.5, 2.5)


def test_7scenes_flat_small_and_bad_inputs(tmp_path):
    root, poses = _build_7scenes_small(tmp_path / "flat")
    seq = open_sequence(root, intrinsics=SMALL_K)
    assert seq.format == "7scenes" and len(seq) == 3 and seq.intrinsics == SMALL_K
    for f, T in zip(seq, poses):
        assert_pose_close(f.T_wc, T, atol=1e-12)
    d = seq[2].depth_m()
    assert d[0, 0] == 0 and d[1, 1] == pytest.approx(1.2)

    # corrupt (truncated) colour file: open works, rgb() names the file
    truncate(root / "frame-000001.color.png")
    seq = open_sequence(root, intrinsics=SMALL_K)
    with pytest.raises(DataFormatError, match="frame-000001.color.png"):
        seq[1].rgb()
    # missing depth file: DataMissingError naming it when loaded
    (root / "frame-000002.depth.png").unlink()
    seq = open_sequence(root, intrinsics=SMALL_K)
    with pytest.raises(DataMissingError, match="frame-000002.depth.png"):
        seq[2].depth_m()
    # depth of the wrong size
    write_image(root / "frame-000000.depth.png", np.ones((3, 4), np.uint16))
    with pytest.raises(DataFormatError, match="frame-000000.depth.png"):
        open_sequence(root, intrinsics=SMALL_K)[0].depth_m()
    # colour of the wrong size for the camera
    with pytest.raises(DataFormatError, match="frame-000002.color.png"):
        open_sequence(root)[2].rgb()  # default camera is 640x480


@pytest.mark.parametrize("text, why", [
    ("1 2 3\n", "numbers"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 x\n", "non-numeric"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n", "non-finite"),
    ("1 0.01 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "orthonormal"),
    ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "reflection"),
])
def test_7scenes_malformed_pose(tmp_path, text, why):
    root, _ = _build_7scenes_small(tmp_path / "flat")
    (root / "frame-000001.pose.txt").write_text(text)
    with pytest.raises(DataFormatError, match=why) as e:
        open_sequence(root, intrinsics=SMALL_K)
    assert "frame-000001.pose.txt" in str(e.value)


def test_pose_files_use_the_geometry_rigid_validator(tmp_path):
    """Pose files are judged by geometry.rigid_problem at geometry.RIGID_TOLERANCE (the package's one validator):
    a rotation off by half the tolerance is read and projected onto SO(3); twice the tolerance is a DataFormatError
    naming file and line, with geometry's reason."""
    from blurbench.geometry import RIGID_TOLERANCE, rigid_problem

    T = make_T(rotation_exp(np.array([0.2, -0.1, 0.3])), np.array([0.5, 0.1, -0.2]))
    near, far = T.copy(), T.copy()
    near[0, 0] += 0.5 * RIGID_TOLERANCE / 2  # |RᵀR − I| ≈ 2 R00 ε on the diagonal entry: half the tolerance
    far[0, 0] += 2.0 * RIGID_TOLERANCE / 2
    assert rigid_problem(near) is None and rigid_problem(far) is not None
    write_matrix(tmp_path / "near.txt", near)
    assert_pose_close(R.read_pose_file(tmp_path / "near.txt"), T, atol=RIGID_TOLERANCE)
    (tmp_path / "traj.txt").write_text(pose_line(T) + "\n" + pose_line(far) + "\n")
    with pytest.raises(DataFormatError, match="line 2") as e:
        R.read_pose_lines(tmp_path / "traj.txt")
    assert "traj.txt" in str(e.value) and rigid_problem(far) in str(e.value)


# ---------------------------------------------------------------------------------------------------------------------
# Replica (NICE-SLAM)


def _build_replica(scene: Path, n: int = 3, cam: dict | None = None) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    res = scene / "results"
    res.mkdir(parents=True)
    w, h = (cam["w"], cam["h"]) if cam else (1200, 680)
    poses = [rand_pose(rng) for _ in range(n)]
    for i in range(n):
        write_image(res / f"frame{i:06d}.jpg", solid(h, w, (100, 100, 100)))
        write_image(res / f"depth{i:06d}.png", np.full((h, w), 6553 * (i + 1), np.uint16))
    (scene / "traj.txt").write_text("".join(pose_line(T) + "\n" for T in poses))
    return poses


def test_replica(tmp_path):
    cam = {"camera": {"w": 16, "h": 12, "fx": 9.0, "fy": 9.5, "cx": 7.5, "cy": 5.5, "scale": 6553.5}}
    (tmp_path / "Replica").mkdir()
    (tmp_path / "Replica" / "cam_params.json").write_text(json.dumps(cam))  # NICE-SLAM keeps it beside the scenes
    scene = tmp_path / "Replica" / "room0"
    poses = _build_replica(scene, cam=cam["camera"])
    assert detect_format(scene) == "replica"
    seq = open_sequence(scene)
    assert seq.format == "replica" and len(seq) == 3
    assert seq.intrinsics == Intrinsics(16, 12, 9.0, 9.5, 7.5, 5.5)
    for f, T in zip(seq, poses):
        assert_pose_close(f.T_wc, T, atol=1e-12)
    assert seq[2].timestamp_s == pytest.approx(2 / 30, abs=1e-6)
    np.testing.assert_allclose(seq[1].depth_m(), 2 * 6553 / 6553.5, rtol=1e-6)
    assert seq[0].rgb().shape == (12, 16, 3)

    # mismatched counts
    with open(scene / "traj.txt", "a") as f:
        f.write(pose_line(np.eye(4)) + "\n")
    with pytest.raises(DataFormatError, match="4 poses for 3 images") as e:
        open_sequence(scene)
    assert "traj.txt" in str(e.value)
    # malformed line
    (scene / "traj.txt").write_text(pose_line(poses[0]) + "\n1 2 3\n" + pose_line(poses[2]) + "\n")
    with pytest.raises(DataFormatError, match="line 2"):
        open_sequence(scene)


def test_replica_default_camera(tmp_path):
    scene = tmp_path / "office0"
    _build_replica(scene, n=2)
    seq = open_sequence(scene)
    assert seq.intrinsics == Intrinsics(1200, 680, 600.0, 600.0, 599.5, 339.5)
    assert seq.meta["depth_scale"] == 6553.5
    assert seq[0].depth_m().shape == (680, 1200)


# ---------------------------------------------------------------------------------------------------------------------
# ReplicaBlurry


def _build_replica_blurry(scene: Path, N: int = 4, n_blurry: int = 11, extra_blur: int | None = 2):
    rng = np.random.default_rng(3)
    h, w = 6, 8
    scene.mkdir(parents=True)
    (scene / "cam_params.json").write_text(json.dumps({"camera": {"w": w, "h": h, "fx": 5.0, "fy": 5.0,
                                                                  "cx": 3.5, "cy": 2.5, "scale": 6553.5}}))
    (scene / "results" / "rgb").mkdir(parents=True)
    (scene / "results" / "depth").mkdir(parents=True)
    for j in range(N * n_blurry):
        write_image(scene / "results" / "rgb" / f"rgb_{j}.png", solid(h, w, (j, 0, 0)))
        write_image(scene / "results" / "depth" / f"depth_{j}.png", np.full((h, w), 100 * j, np.uint16))
    exposures = {}
    for n_avg, count in ((N, n_blurry),) + (((extra_blur, 3),) if extra_blur else ()):
        bd = scene / f"blur_{n_avg}"
        bd.mkdir()
        ex = [(rand_pose(rng), rand_pose(rng)) for _ in range(count)]
        for k in range(count):
            write_image(bd / f"rgb_{k}.png", solid(h, w, (0, k, n_avg)))
        (bd / "traj.txt").write_text("".join(pose_line(a) + "\n" + pose_line(b) + "\n" for a, b in ex))
        exposures[n_avg] = ex
    return exposures


def test_replica_blurry(tmp_path):
    scene = tmp_path / "room0"
    ex = _build_replica_blurry(scene)
    assert detect_format(scene) == "replica_blurry"
    seq = open_sequence(scene, averaged_frames=4)
    assert seq.format == "replica_blurry" and len(seq) == 11 and seq.meta["averaged_frames"] == 4
    assert seq.intrinsics == Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    # integer order of rgb_<k> (rgb_10 last, not after rgb_1)
    assert [f.rgb_path.name for f in seq] == [f"rgb_{k}.png" for k in range(11)]
    for i, f in enumerate(seq):
        T0, T1 = ex[4][i]
        assert_pose_close(f.T_wc_exposure_start, T0, atol=1e-12)
        assert_pose_close(f.T_wc_exposure_end, T1, atol=1e-12)
        np.testing.assert_allclose(f.T_wc, interpolate_pose(T0, T1, 0.5), atol=1e-12)
        np.testing.assert_allclose(f.T_wc[:3, 3], (T0[:3, 3] + T1[:3, 3]) / 2, atol=1e-12)
        assert f.blur_label == "blurry" and f.extra["averaged_frames"] == 4
        assert f.extra["sharp_index"] == i * 4 + 2 and f.sharp_path.name == f"rgb_{i * 4 + 2}.png"
    assert seq[10].rgb()[0, 0, 1] == 10
    assert seq[10].sharp()[0, 0, 0] == 42  # the middle of sharp renders 40..43
    np.testing.assert_allclose(seq[3].depth_m(), 100 * 14 / 6553.5, rtol=1e-6)
    assert seq.info()["exposure_poses"] and seq.info()["sharp_ground_truth"]

    # several blur_<N>: default the smallest, stated in meta; a missing N is a clear error
    d = open_sequence(scene)
    assert d.meta["averaged_frames"] == 2 and "default" in d.meta["averaged_frames_choice"] and len(d) == 3
    assert d[1].extra["sharp_index"] == 3
    with pytest.raises(DataMissingError, match="blur_36"):
        open_sequence(scene, averaged_frames=36)
    # a blur_<N> folder directly
    assert detect_format(scene / "blur_4") == "replica_blurry"
    assert len(open_sequence(scene / "blur_4")) == 11
    # traj.txt must hold two lines per blurry frame
    lines = (scene / "blur_4" / "traj.txt").read_text().splitlines()
    (scene / "blur_4" / "traj.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataFormatError, match="21 poses for 11 blurry frames"):
        open_sequence(scene, averaged_frames=4)


# ---------------------------------------------------------------------------------------------------------------------
# ScanNet


def _build_scannet(root: Path, n: int = 11, invalid=(3,)):
    rng = np.random.default_rng(5)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    poses = {}
    for i in range(n):
        write_image(root / "color" / f"{i}.jpg", solid(24, 32, (i * 10, 80, 160)))
        write_image(root / "depth" / f"{i}.png", np.full((12, 16), 500 + i, np.uint16))
        if i in invalid:
            (root / "pose" / f"{i}.txt").write_text("-inf -inf -inf -inf\n" * 4)
        else:
            poses[i] = rand_pose(rng)
            write_matrix(root / "pose" / f"{i}.txt", poses[i])
    Kc = np.array([[30.0, 0, 15.5, 0], [0, 31.0, 11.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    Kd = np.array([[14.0, 0, 7.5, 0], [0, 14.5, 5.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    write_matrix(root / "intrinsic" / "intrinsic_color.txt", Kc)
    write_matrix(root / "intrinsic" / "intrinsic_depth.txt", Kd)
    return poses


def test_scannet(tmp_path, caplog):
    root = tmp_path / "scene0000_00"
    poses = _build_scannet(root)
    assert detect_format(root) == "scannet"
    with caplog.at_level(logging.WARNING):
        seq = open_sequence(root)
    assert "invalid" in caplog.text
    assert seq.format == "scannet" and len(seq) == 11
    assert [f.extra["frame_number"] for f in seq] == list(range(11))  # integer order: 10 after 9
    assert seq.meta["invalid_poses"] == 1 and seq.meta["invalid_pose_frames"] == [3]
    assert seq[3].T_wc is None and not seq.has_poses and len(seq.trajectory()) == 10
    for i, T in poses.items():
        assert_pose_close(seq[i].T_wc, T, atol=1e-12)
    assert seq.intrinsics == Intrinsics(16, 12, 14.0, 14.5, 7.5, 5.5)
    rgb = seq[10].rgb()
    assert rgb.shape == (12, 16, 3) and abs(int(rgb[5, 5, 0]) - 100) <= 3
    np.testing.assert_allclose(seq[7].depth_m(), 0.507, rtol=1e-6)

    native = open_sequence(root, resize_color_to_depth=False)
    assert native.intrinsics == Intrinsics(32, 24, 30.0, 31.0, 15.5, 11.5)
    assert native[0].rgb().shape == (24, 32, 3) and native[0].depth_m().shape == (12, 16)

    (root / "pose" / "5.txt").write_text("1 0 0\n")
    with pytest.raises(DataFormatError, match="5.txt"):
        open_sequence(root)


# ---------------------------------------------------------------------------------------------------------------------
# LLFF / Deblur-NeRF


def encode_llff(T_wc_cv: np.ndarray, hwf) -> np.ndarray:
    """OpenCV camera-to-world -> one LLFF 3x5 [R|t|hwf] with rotation columns (down, right, backwards)."""
    Rcv = T_wc_cv[:3, :3]
    R_llff = np.stack([Rcv[:, 1], Rcv[:, 0], -Rcv[:, 2]], axis=1)
    return np.concatenate([R_llff, T_wc_cv[:3, 3:4], np.asarray(hwf, float).reshape(3, 1)], axis=1)


def _build_llff(root: Path, n: int = 10):
    rng = np.random.default_rng(11)
    poses = [rand_pose(rng) for _ in range(n)]
    hwf = (60.0, 80.0, 70.0)
    rows = [np.concatenate([encode_llff(T, hwf).reshape(-1), [0.5 + i, 10.0 + i]]) for i, T in enumerate(poses)]
    root.mkdir(parents=True)
    np.save(root / "poses_bounds.npy", np.stack(rows))
    for folder, (h, w) in (("images", (30, 40)), ("images_4", (15, 20))):
        (root / folder).mkdir()
        for i in range(n):
            write_image(root / folder / f"IMG_{i:04d}.png", solid(h, w, (i, i, i)))
    return poses


def test_llff(tmp_path):
    root = tmp_path / "blurball"
    poses = _build_llff(root)
    assert detect_format(root) == "llff"
    seq = open_sequence(root)
    assert seq.format == "llff" and len(seq) == 10 and seq.meta["image_dir"] == "images"
    for f, T in zip(seq, poses):
        np.testing.assert_allclose(f.T_wc, T, atol=1e-12, rtol=0)
    k = seq.intrinsics
    assert (k.width, k.height) == (40, 30)
    assert k.fx == pytest.approx(35.0) and k.fy == pytest.approx(35.0) and (k.cx, k.cy) == (20.0, 15.0)
    assert [f.index for f in seq if f.blur_label == "sharp"] == [0, 8]
    assert all(f.extra["role"] == ("test" if f.index % 8 == 0 else "train") for f in seq)
    assert all(f.blur_label == "blurry" for f in seq if f.index % 8)
    assert seq[3].extra["bounds"] == (3.5, 13.0)
    assert seq[4].rgb()[0, 0, 0] == 4

    s4 = open_sequence(root, factor=4, hold=3)
    assert s4.meta["image_dir"] == "images_4" and s4.intrinsics.fx == pytest.approx(17.5)
    assert [f.index for f in s4 if f.extra["role"] == "test"] == [0, 3, 6, 9]
    s0 = open_sequence(root, hold=0)
    assert all(f.extra["role"] == "train" and f.blur_label is None for f in s0)
    with pytest.raises(DataMissingError, match="images_2"):
        open_sequence(root, factor=2)

    (root / "images" / "IMG_0009.png").unlink()
    with pytest.raises(DataFormatError, match="10 poses but 9 images") as e:
        open_sequence(root)
    assert "poses_bounds.npy" in str(e.value)


def test_llff_axis_conversion_known_pose():
    # OpenCV camera at (1, 2, 3) looking along world +x (forward), image-right = world +y, image-down = world -z
    Rcv = np.stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], axis=1)  # columns x, y, z
    T = make_T(Rcv, [1.0, 2.0, 3.0])
    m = encode_llff(T, (10, 20, 30))
    np.testing.assert_array_equal(m[:, 0], [0, 0, -1])  # LLFF column 0: down
    np.testing.assert_array_equal(m[:, 1], [0, 1, 0])   # LLFF column 1: right
    np.testing.assert_array_equal(m[:, 2], [-1, 0, 0])  # LLFF column 2: backwards
    np.testing.assert_allclose(R.llff_to_opencv_c2w(m), T, atol=1e-12, rtol=0)


# ---------------------------------------------------------------------------------------------------------------------
# plain image folder, video


def test_image_folder(tmp_path, caplog):
    root = tmp_path / "shots"
    root.mkdir()
    for i in (1, 2, 10):
        write_image(root / f"img{i}.png", solid(20, 30, (i, 0, 0)))
    assert detect_format(root) == "images"
    with caplog.at_level(logging.WARNING):
        seq = open_sequence(root, fps=10)
    assert "guess" in caplog.text
    assert seq.format == "images" and [f.name for f in seq] == ["img1", "img2", "img10"]
    assert seq[2].timestamp_s == pytest.approx(0.2)
    k = seq.intrinsics
    assert (k.width, k.height, k.fx, k.fy) == (30, 20, 36.0, 36.0) and "guess" in seq.meta["camera"]
    assert not seq.has_depth and not seq.has_poses
    assert seq[2].rgb()[0, 0, 0] == 10
    given = open_sequence(root, intrinsics={"width": 30, "height": 20, "fx": 25, "fy": 25, "cx": 15, "cy": 10})
    assert given.intrinsics.fx == 25 and given.meta["camera"] == "given"
    truncate(root / "img2.png")
    with pytest.raises(DataFormatError, match="img2.png"):
        open_sequence(root)[1].rgb()


def test_video(tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    assert vw.isOpened()
    colours = [(i * 40, 255 - i * 40, 128) for i in range(6)]
    for c in colours:
        vw.write(cv2.cvtColor(solid(24, 32, c), cv2.COLOR_RGB2BGR))
    vw.release()
    assert detect_format(path) == "video"
    seq = open_sequence(path)
    assert seq.format == "video" and len(seq) == 6 and seq.meta["fps"] == pytest.approx(10.0)
    assert seq[3].timestamp_s == pytest.approx(0.3) and (seq.intrinsics.width, seq.intrinsics.height) == (32, 24)
    for i in (4, 1, 2, 3, 5, 0):  # random access and sequential reads
        img = seq[i].rgb()
        assert img.shape == (24, 32, 3) and img.dtype == np.uint8
        assert np.abs(img.reshape(-1, 3).mean(0) - colours[i]).max() < 8, i
    assert open_sequence(path, fps=25)[1].timestamp_s == pytest.approx(0.04)


# ---------------------------------------------------------------------------------------------------------------------
# camera RAW


def write_test_dng(path: Path, cfa_values=(4000, 8000, 8000, 12000), h: int = 32, w: int = 48) -> None:
    """A minimal uncompressed Bayer (RGGB) DNG written with tifffile; LibRaw reads it (LibRaw rejects images
    narrower or lower than 22 pixels, hence 48x32)."""
    tifffile = pytest.importorskip("tifffile")
    cfa = np.zeros((h, w), np.uint16)
    for (y, x), v in zip(((0, 0), (0, 1), (1, 0), (1, 1)), cfa_values):
        cfa[y::2, x::2] = v
    # XYZ(D65) -> linear sRGB: the "camera" is a linear sRGB sensor
    xyz2rgb = np.array([[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560],
                        [0.0556434, -0.2040259, 1.0572252]])
    cm = []
    for v in xyz2rgb.reshape(-1):
        cm += [int(round(v * 10000)), 10000]
    tags = [
        (33421, "H", 2, (2, 2), True),          # CFARepeatPatternDim
        (33422, "B", 4, (0, 1, 1, 2), True),    # CFAPattern RGGB
        (50706, "B", 4, (1, 4, 0, 0), True),    # DNGVersion
        (50707, "B", 4, (1, 1, 0, 0), True),    # DNGBackwardVersion
        (50708, "s", 0, "blurbench test", True),  # UniqueCameraModel
        (50714, "H", 1, (0,), True),            # BlackLevel
        (50717, "H", 1, (16383,), True),        # WhiteLevel
        (50721, "2i", 9, tuple(cm), True),      # ColorMatrix1 (XYZ -> camera)
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True),  # AsShotNeutral
        (50778, "H", 1, (21,), True),           # CalibrationIlluminant1 = D65
    ]
    tifffile.imwrite(path, cfa, photometric=32803, subfiletype=0, extratags=tags, metadata=None)


def test_raw_folder(tmp_path):
    pytest.importorskip("rawpy")
    root = tmp_path / "raws"
    root.mkdir()
    write_test_dng(root / "IMG_2.dng")
    write_test_dng(root / "IMG_10.dng", cfa_values=(8000,) * 4)
    assert detect_format(root) == "raw"
    seq = open_sequence(root)
    assert seq.format == "raw" and [f.name for f in seq] == ["IMG_2", "IMG_10"]
    assert (seq.intrinsics.width, seq.intrinsics.height) == (48, 32) and seq[0].is_linear
    lin = open_sequence(root, color_space="raw")[0].rgb_linear()
    assert lin.shape == (32, 48, 3) and lin.dtype == np.float32
    # raw primaries: demosaiced flat patches, black 0, white 16383, unit white balance
    np.testing.assert_allclose(lin.reshape(-1, 3).mean(0), [4000 / 16383, 8000 / 16383, 12000 / 16383], atol=2e-4)
    grey = seq[1].rgb_linear()  # sRGB primaries: a neutral patch stays neutral, no tone curve
    assert 0.0 <= grey.min() and grey.max() <= 1.0
    np.testing.assert_allclose(grey.reshape(-1, 3).mean(0), 8000 / 16383, atol=0.01)
    assert seq[1].rgb().dtype == np.uint8

    (root / "IMG_11.dng").write_bytes(b"II*\x00" + b"\x00" * 60)
    with pytest.raises(DataFormatError, match="IMG_11.dng"):
        open_sequence(root)[2].rgb_linear()


def test_raw_without_rawpy(tmp_path, monkeypatch):
    root = tmp_path / "raws"
    root.mkdir()
    (root / "a.nef").write_bytes(b"not really")
    monkeypatch.setitem(sys.modules, "rawpy", None)  # makes `import rawpy` raise ImportError
    assert detect_format(root) == "raw"  # detection only looks at names
    with pytest.raises(R.MissingDependencyError, match="pip install rawpy"):
        open_sequence(root)


# ---------------------------------------------------------------------------------------------------------------------
# detection, laziness of the other readers


def test_detection_priorities(tmp_path):
    # a 7-Scenes frame folder also holds images: the specific reader wins over the plain folder one
    root, _ = _build_7scenes_small(tmp_path / "flat")
    assert detect_format(root) == "7scenes"
    (root / "rgb.txt").write_text("")  # the TUM layout is more specific still
    assert detect_format(root) == "tum"
    raws = tmp_path / "mixed"
    raws.mkdir()
    (raws / "a.jpg").write_bytes(b"")
    (raws / "a.dng").write_bytes(b"")
    assert detect_format(raws) == "raw"
    (tmp_path / "nothing").mkdir()
    assert detect_format(tmp_path / "nothing") is None


def test_readers_open_lazily(tmp_path, monkeypatch):
    _build_replica(tmp_path / "rep", n=2, cam={"w": 8, "h": 6})
    (tmp_path / "rep" / "cam_params.json").write_text(json.dumps({"w": 8, "h": 6, "fx": 5, "fy": 5, "cx": 3.5,
                                                                  "cy": 2.5}))
    _build_replica_blurry(tmp_path / "rb", n_blurry=2, extra_blur=None)
    _build_scannet(tmp_path / "sn", n=3)
    _build_llff(tmp_path / "ll", n=3)
    counter = DecodeCounter(monkeypatch)
    for name, fmt in (("rep", "replica"), ("rb", "replica_blurry"), ("sn", "scannet"), ("ll", "llff")):
        seq = open_sequence(tmp_path / name)
        assert seq.format == fmt
    assert counter.calls == 0


# ---------------------------------------------------------------------------------------------------------------------
# layout checks: each family's verify accepts exactly what its reader reads


def _verify(fmt: str, path: Path, rgb_frames: int | None = None):
    from blurbench.datasets import READERS

    checks = READERS[fmt].verify(path, rgb_frames=rgb_frames)
    return all(c[1] for c in checks), checks


def _write_7scenes_frames(folder: Path, n: int, ext: str) -> None:
    folder.mkdir(parents=True)
    for i in range(n):
        write_image(folder / f"frame-{i:06d}.color.png", solid(6, 8, (i, 0, 0)))
        if ext != "png":
            (folder / f"frame-{i:06d}.color.png").rename(folder / f"frame-{i:06d}.color.{ext}")
        write_image(folder / f"frame-{i:06d}.depth.png", np.full((6, 8), 1000, np.uint16))
        write_matrix(folder / f"frame-{i:06d}.pose.txt", np.eye(4))


@needs_redkitchen
def test_7scenes_verify_accepts_the_real_jpeg_frames(tmp_path):
    # the redkitchen copy holds frame-XXXXXX.color.jpg (the official archives: .color.png); both are read
    ok, checks = _verify("7scenes", REDKITCHEN, rgb_frames=500)
    assert ok, checks
    assert len(open_sequence(REDKITCHEN)) == 500
    assert any("500 colour frames (frame-*.color.jpg)" in c[2] for c in checks)
    # through the catalog entry, as `datasets verify 7scenes_redkitchen` runs it
    from blurbench.datasets import find_named
    from blurbench.datasets.download import verify_sequence

    (tmp_path / "7scenes").mkdir()
    (tmp_path / "7scenes" / "redkitchen").symlink_to(REDKITCHEN)
    rep = verify_sequence(find_named("7scenes_redkitchen"), tmp_path)
    assert rep.ok, rep.summary()


@pytest.mark.parametrize("ext", ["png", "jpg", "jpeg", "JPG"])
@pytest.mark.parametrize("layout", ["flat", "scene"])
def test_7scenes_verify_matches_the_reader(tmp_path, ext, layout):
    if layout == "flat":
        root = tmp_path / "flat"
        _write_7scenes_frames(root, 3, ext)
        expected = {"flat": 3}
    else:
        root = tmp_path / "chess"
        _write_7scenes_frames(root / "seq-01", 3, ext)
        _write_7scenes_frames(root / "seq-02", 2, ext)
        expected = {"seq-01": 3, "seq-02": 2}
    read = {}
    for sub, n in expected.items():
        seq = open_sequence(root, intrinsics=SMALL_K, **({} if layout == "flat" else {"sequence": sub}))
        read[sub] = len(seq)
        assert seq.has_depth and seq.has_poses
    assert read == expected
    ok, checks = _verify("7scenes", root, rgb_frames=sum(expected.values()))
    assert ok, checks
    counted = {name: int(detail.split()[0]) for name, _, detail in checks if name in expected}
    assert counted == read

    # what the reader does not read as a frame is not counted either; a frame without depth or pose fails
    first = root if layout == "flat" else root / "seq-01"
    (first / "frame-000099.color.bmp").write_bytes(b"BM")
    assert _verify("7scenes", root, rgb_frames=sum(expected.values()))[0]
    (first / "frame-000001.depth.png").unlink()
    ok, checks = _verify("7scenes", root)
    assert not ok and any("frame-000001.depth.png" in c[2] for c in checks if not c[1])


def test_7scenes_verify_failures(tmp_path):
    scene = tmp_path / "fire"
    _write_7scenes_frames(scene / "seq-01", 2, "png")
    (scene / "seq-02").mkdir()  # the reader skips it; a verification reports it
    ok, checks = _verify("7scenes", scene)
    assert not ok and ("seq-02", False, "no frame-XXXXXX.color.{png,jpg} files") in checks
    (scene / "seq-02").rmdir()
    (scene / "seq-03.zip").write_bytes(b"PK")  # an inner archive left unextracted
    ok, checks = _verify("7scenes", scene)
    assert not ok and "seq-03.zip" in dict((c[0], c[2]) for c in checks)["seq-XX folders"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert not _verify("7scenes", empty)[0]
    assert not _verify("7scenes", scene, rgb_frames=3)[0]  # 2 frames, the catalog expects 3


def test_other_families_verify_what_their_readers_read(tmp_path):
    _build_replica(tmp_path / "rep", n=3, cam={"w": 8, "h": 6})
    _build_replica_blurry(tmp_path / "rb", N=4, n_blurry=5, extra_blur=None)
    _build_scannet(tmp_path / "sn", n=4)
    _build_llff(tmp_path / "ll", n=5)
    cases = (("rep", "replica", {"intrinsics": Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)}), ("rb", "replica_blurry", {}),
             ("sn", "scannet", {}), ("ll", "llff", {}))
    for name, fmt, opts in cases:
        n = len(open_sequence(tmp_path / name, **opts))
        ok, checks = _verify(fmt, tmp_path / name, rgb_frames=n)
        assert ok, (fmt, checks)
        assert not _verify(fmt, tmp_path / name, rgb_frames=n + 1)[0], fmt
    # one file the reader would need, removed: the check fails and names it
    (tmp_path / "rep" / "results" / "depth000001.png").unlink()
    (tmp_path / "sn" / "pose" / "2.txt").unlink()
    (tmp_path / "ll" / "images" / "IMG_0004.png").unlink()
    (tmp_path / "rb" / "results" / "rgb" / "rgb_6.png").unlink()  # the middle render of blurry frame 1
    for name, fmt, needle in (("rep", "replica", "depth000001.png"), ("sn", "scannet", "2.txt"),
                              ("ll", "llff", "4 images for 5 poses"), ("rb", "replica_blurry", "rgb_6")):
        ok, checks = _verify(fmt, tmp_path / name)
        assert not ok and any(needle in c[2] for c in checks if not c[1]), (fmt, checks)
