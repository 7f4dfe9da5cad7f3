"""``blurbench deblur`` (image / folder / sequence, oracle and uniform fields, bad input) and ``bench deblur`` on a
tiny synthesized sequence with an identity ONNX network (a 3×3 convolution whose kernel is a centred 1)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from blurbench.cli import main
from blurbench.datasets import open_sequence
from blurbench.datasets.base import Frame, Intrinsics, Sequence
from blurbench.errors import ConfigError
from blurbench.geometry import invert_T, make_T, pose_from_tum
from blurbench.io import read_rgb, write_image

W, H, FX = 64, 48, 60.0
DEPTH_M = 1.5
SHIFT_PX = 2  # image motion per frame interval of the camera translating along x (a whole pixel: exact crops)


def _texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(height // 4 + 1, width // 4 + 1, 3), dtype=np.uint8)
    img = cv2.resize(base, (width, height), interpolation=cv2.INTER_NEAREST)
    return cv2.GaussianBlur(img, (3, 3), 0.8)


def _plane_sequence(n: int = 10, fps: float = 30.0) -> Sequence:
    """A textured fronto-parallel plane at DEPTH_M; the camera translates along x so that the image moves
    SHIFT_PX per frame (every frame an exact crop of one texture: a consistent scene)."""
    K = Intrinsics(W, H, FX, FX, (W - 1) / 2, (H - 1) / 2)
    tex = _texture(W + SHIFT_PX * n + 2, H, 3)
    frames = []
    for i in range(n):
        im = np.ascontiguousarray(tex[:, SHIFT_PX * i:SHIFT_PX * i + W])
        d = np.full((H, W), DEPTH_M, dtype=np.float32)
        T = make_T(np.eye(3), np.array([SHIFT_PX * DEPTH_M / FX * i, 0.0, 0.0]))
        frames.append(Frame(i, round(i / fps, 6), K, f"{i:06d}", rgb_loader=(lambda im=im: im.copy()),
                            depth_loader=(lambda d=d: d.copy()), T_wc=T))
    return Sequence("plane", "memory", frames)


@pytest.fixture(scope="module")
def synth_runs(tmp_path_factory):
    """Two synthesize outputs (seeds 0, 1) of the plane: whole-interval exposures (~2 px blur), noise on."""
    from blurbench.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("synth")
    outs = []
    for seed in (0, 1):
        cfg = SynthConfig(subframes=5, exposure=1.0, source="reprojection", start=1, max_frames=5, noise=True,
                          seed=seed, preview=False)
        synthesize(_plane_sequence(), cfg, root / f"s{seed}", progress=False)
        outs.append(root / f"s{seed}")
    return outs


@pytest.fixture(scope="module")
def identity_onnx(tmp_path_factory) -> Path:
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper

    w = np.zeros((3, 1, 3, 3), np.float32)
    w[:, 0, 1, 1] = 1.0
    node = helper.make_node("Conv", ["image", "w"], ["sharp"], group=3, pads=[1, 1, 1, 1], kernel_shape=[3, 3])
    graph = helper.make_graph(
        [node], "identity", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("sharp", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor("w", TensorProto.FLOAT, w.shape, w.flatten())])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    path = tmp_path_factory.mktemp("onnx") / "identity.onnx"
    onnx.save(model, str(path))
    return path


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------------------------------------------
# blurbench deblur


def test_deblur_image_and_folder_with_a_corrupt_image(tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    for k in range(2):
        write_image(src / f"img{k}.png", _texture(W, H, k))
    (src / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    before = _digest(src)
    # one image, the identity method: the same codes come back
    assert main(["deblur", str(src / "img0.png"), str(tmp_path / "one.png"), "--method", "none", "-q"]) == 0
    assert np.array_equal(read_rgb(tmp_path / "one.png"), read_rgb(src / "img0.png"))
    # a folder with a uniform kernel: the corrupt image is reported with its path, the others are written
    out = tmp_path / "out"
    code = main(["deblur", str(src), str(out), "--method", "wiener", "--motion-px", "4", "--angle-deg", "0", "-q"])
    assert code == 1
    err = capsys.readouterr().err
    assert "broken.png" in err and "cannot decode" in err
    assert sorted(p.name for p in out.glob("*.png")) == ["img0.png", "img1.png"]
    assert not np.array_equal(read_rgb(out / "img0.png"), read_rgb(src / "img0.png"))
    report = json.loads((out / "deblur.json").read_text())
    assert report["written"] == 2 and report["failed"][0]["input"].endswith("broken.png")
    assert "uniform linear motion of 4 px" in report["field"]
    assert _digest(src) == before  # inputs untouched
    # an existing OUT is refused; --resume keeps what is there; --overwrite replaces it
    assert main(["deblur", str(src), str(out), "--method", "wiener", "--motion-px", "4", "-q"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["deblur", str(src), str(out), "--method", "wiener", "--motion-px", "4", "--angle-deg", "0",
                 "--resume", "-q"]) == 1
    assert "2 done before" in capsys.readouterr().out
    (src / "broken.png").unlink()
    assert main(["deblur", str(src), str(out), "--method", "none", "--overwrite", "-q"]) == 0
    assert np.array_equal(read_rgb(out / "img0.png"), read_rgb(src / "img0.png"))
    # OUT inside IN, and a non-blind method without any field, are refused before any work
    assert main(["deblur", str(src), str(src / "sub"), "--method", "none", "-q"]) == 2
    assert not (src / "sub").exists()
    assert main(["deblur", str(src), str(tmp_path / "o2"), "--method", "rl-tv", "-q"]) == 2
    assert "--motion-px" in capsys.readouterr().err and not (tmp_path / "o2").exists()


def test_deblur_sequence_keeps_its_layout_and_slam_reads_it(synth_runs, tmp_path, capsys):
    from blurbench.slam.inputs import open_slam_input

    src = synth_runs[0]
    before = _digest(src)
    out = tmp_path / "deblurred"
    assert main(["deblur", str(src), str(out), "--method", "wiener", "-q"]) == 0
    assert "oracle field" in capsys.readouterr().out
    after_in, got = _digest(src), _digest(out)
    assert after_in == before
    seq_in = open_sequence(str(src))
    rgb = {str(Path(f.rgb_path).relative_to(src)) for f in seq_in}
    # every file but the colour images is a byte copy; the colour images are replaced, same names
    for rel, h in before.items():
        if rel.startswith("."):
            continue
        assert rel in got, rel
        assert (got[rel] != h) if rel in rgb else (got[rel] == h), rel
    seq = open_slam_input(str(out), tmp_path / "cache", W, H)
    assert len(seq) == len(seq_in) and seq[0].has_depth and seq[0].has_sharp
    assert seq[0].T_wc_exposure_start is not None
    np.testing.assert_allclose(seq.trajectory().T_wc, seq_in.trajectory().T_wc)
    report = json.loads((out / "deblur.json").read_text())
    assert report["layout"] == "copy" and report["method"] == "wiener" and "oracle" in report["field"]


def test_oracle_field_equals_motion_blur_field_of_the_recorded_poses(synth_runs):
    import torch

    from blurbench.color import srgb8_to_linear
    from blurbench.slam.deblur import blur_with_field, motion_blur_field
    from blurbench.slam.deblur_apply import manifest_subframes, oracle_field

    src = synth_runs[0]
    seq = open_sequence(str(src))
    rows = {}
    for line in (src / "exposure.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        v = [float(x) for x in line.split()]
        rows[round(v[0], 6)] = (pose_from_tum(v[1:8]), pose_from_tum(v[8:15]))
    man = json.loads((src / "manifest.json").read_text())
    mids = {round(f["timestamp_s"], 6): pose_from_tum(f["T_wc"]) for f in man["frames"]}
    sub = manifest_subframes(src)
    f = seq[3]
    t = round(f.timestamp_s, 6)
    T_start, T_end = rows[t]
    want = motion_blur_field(f.depth_m(), f.intrinsics.K, invert_T(T_start) @ mids[t], invert_T(T_end) @ mids[t],
                             n_samples=sub[t])
    got = oracle_field(f, sub[t])
    assert got.shape == want.shape and got.shape[0] == 5
    torch.testing.assert_close(got, want)
    # the field is the synthesis' blur: re-blurring the sharp latent lands closer to the blurry frame than the latent
    sharp, blurry = srgb8_to_linear(f.sharp()), f.rgb_linear()
    reblur = blur_with_field(sharp, got).numpy()
    inner = np.s_[4:-4, 4:-4]
    assert np.abs(reblur - blurry)[inner].mean() < 0.6 * np.abs(sharp - blurry)[inner].mean()


def test_frame_quality_drops_with_real_blur():
    from blurbench.color import linear_to_srgb8, srgb8_to_linear
    from blurbench.slam.deblur import blur_with_field
    from blurbench.slam.deblur_apply import uniform_motion_field
    from blurbench.slam.deblur_bench import frame_quality

    gt = _texture(W, H, 5)
    lin = srgb8_to_linear(gt)
    psnrs = [frame_quality(linear_to_srgb8(blur_with_field(lin, uniform_motion_field(H, W, L, 30.0)).numpy()), gt,
                           False)["psnr_db"] for L in (0.0, 2.0, 6.0)]
    assert psnrs[0] > 45 and psnrs[0] > psnrs[1] > psnrs[2]


def test_bench_deblur_identity_model_equals_none(synth_runs, identity_onnx, tmp_path):
    from blurbench.slam.deblur_bench import bench_deblur

    out = tmp_path / "reports"
    kw = dict(models={"identity": str(identity_onnx)}, kitchen_inputs=synth_runs, demo=False, gopro=False,
              trackers=("default", "rgb-weighted"), st_lpips=False, width=W, height=H, min_blur_px=0.5, threads=1,
              work=tmp_path / "work", out_dir=out)
    p = bench_deblur(**kw, progress=None)
    for ext in (".json", ".md", ".png"):
        assert (out / f"deblur{ext}").is_file()
    data = json.loads((out / "deblur.json").read_text())
    assert data["environment"]["versions"]["onnxruntime"] and data["seeds"] == 2
    rows = p["quality"]["kitchen"]["rows"]
    assert set(rows) == {"none", "wiener", "richardson_lucy", "identity"}
    none, ident = rows["none"], rows["identity"]
    assert none["psnr_db"]["n"] == 2
    assert abs(none["psnr_db"]["mean"] - ident["psnr_db"]["mean"]) < 0.02
    assert abs(none["ssim"]["mean"] - ident["ssim"]["mean"]) < 1e-3
    assert none["psnr_db"]["mean"] < 40  # the blur is real: the input is far from its ground truth
    assert rows["wiener"]["psnr_db"]["mean"] != pytest.approx(none["psnr_db"]["mean"], abs=0.05)
    for tracker in ("default", "rgb-weighted"):
        ate = p["consistency"]["rows"][tracker]
        assert abs(ate["none"]["ate_rmse_m"]["mean"] - ate["identity"]["ate_rmse_m"]["mean"]) < 1e-3
        c = p["consistency"]["comparisons"][tracker]["identity vs none"]
        assert len(c["paired_differences"]) == 2 and not c["beyond_spread"]
        # the oracle row tracks on the noise-free mid-exposure latent: the headroom of any deblurrer
        assert ate["sharp (oracle)"]["ate_rmse_m"]["n"] == 2
        assert ate["sharp (oracle)"]["ate_rmse_m"]["mean"] != pytest.approx(ate["none"]["ate_rmse_m"]["mean"], abs=1e-7)
    assert "sharp (oracle)" not in p["timing"]["rows"]  # the reference itself: no time, no quality row
    assert p["timing"]["rows"]["identity"]["ms_per_frame"] > 0
    assert p["methods"][-1]["model_sha256"] == hashlib.sha256(identity_onnx.read_bytes()).hexdigest()
    md = (out / "deblur.md").read_text()
    assert "oracle" in md and "| identity |" in md
    # a rerun reuses every (input, method) result from the work folder and gives the same figures
    said: list[str] = []
    again = bench_deblur(**kw, write=False, progress=said.append)
    assert sum("done before" in m for m in said) == 2 * 5 and not any("odometry on" in m for m in said)
    assert again["quality"] == p["quality"] and again["consistency"]["rows"] == p["consistency"]["rows"]


def test_bench_deblur_bad_options_are_clear():
    from blurbench.slam.deblur_bench import parse_models, parse_range

    assert parse_models(["mid=a.onnx", "random=b.onnx"]) == {"mid": "a.onnx", "random": "b.onnx"}
    with pytest.raises(ConfigError, match="NAME=FILE"):
        parse_models(["a.onnx"])
    assert parse_range("460:690") == (460, 690)
    with pytest.raises(ConfigError, match="A:B"):
        parse_range("5:2")


@pytest.mark.parametrize("cmd", [["deblur"], ["bench", "deblur"]])
def test_new_commands_print_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([*cmd, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "--model" in text and ("--motion-px" in text if cmd == ["deblur"] else "--demo-frames" in text)


def test_bench_deblur_targets_use_the_spread_rule():
    from blurbench.slam.bench import summarize
    from blurbench.slam.deblur_bench import targets

    def q(v):
        return {"psnr_db": summarize(v), "ssim": None, "st_lpips": None}

    quality = {"kitchen": {"rows": {"none": q([25.0, 25.2, 24.8]), "richardson_lucy": q([26.0, 26.1, 25.9]),
                                    "mid": q([28.5, 28.6, 28.4])}}}
    seeds = {s: {"none": {"ate_rmse_m": 0.020 + d}, "mid": {"ate_rmse_m": 0.015 + d},
                 "random": {"ate_rmse_m": 0.0152 + d}} for s, d in enumerate((0.0, 0.001, -0.001))}
    odo = {"default": {k: {"ate_rmse_m": summarize([seeds[s][k]["ate_rmse_m"] for s in seeds])}
                       for k in ("none", "mid", "random")}}
    t = targets(quality, odo, {"default": seeds}, {"mid": {"ms_per_frame": 80.0}})
    assert t["kitchen PSNR mid >= richardson_lucy + 2 dB"]["ok"] is True
    assert t["kitchen PSNR mid >= blurry input + 3 dB"]["ok"] is True
    assert t["default: ATE mid <= 0.9 x blurred"]["ok"] is True
    c = t["default: ATE mid < random beyond the spread"]
    assert c["ok"] is False and c["paired_differences"] == pytest.approx([-0.0002] * 3)  # within the spread
    assert t["mid inference <= 150 ms per frame"]["ok"] is True
