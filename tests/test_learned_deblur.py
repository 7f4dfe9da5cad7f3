"""The learned deblurrer (blurbench.learn.deblur_*, slam/deblur.py ``learned``): the training data keeps the held-out
frames out, the three targets are what they say, training is real and resumes exactly, the ONNX export equals
torch, the shipped model is registered, verified and returns the right shape and colour space."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from blurbench.errors import ConfigError, DataFormatError, DataMissingError  # noqa: E402
from blurbench.learn import deblur_train as dt  # noqa: E402
from blurbench.learn.data import SEVENSCENES  # noqa: E402
from blurbench.learn.deblur_data import (DEMO_RANGE, SEVENSCENES_HELDOUT, SEVENSCENES_RANGES, DeblurData,  # noqa: E402
                                         PairSet, check_manifest, check_plan, plan)
from blurbench.learn.deblur_model import MULTIPLE_OF, DeblurNet, export_onnx, parameter_count  # noqa: E402
from blurbench.learn.loop import CHECKPOINT  # noqa: E402
from blurbench.slam import deblur as D  # noqa: E402


# -- the held-out rule ----------------------------------------------------------------------------------------------


def test_the_plan_keeps_the_held_out_frames_out(tmp_path):
    sets = plan(DeblurData(shared=tmp_path))
    assert {s.split for s in sets} == {"train", "val"}
    for s in sets:
        a, b = s.frames
        if s.source == SEVENSCENES:
            assert any(lo <= a < b <= hi for lo, hi in SEVENSCENES_RANGES)
            assert b <= SEVENSCENES_HELDOUT[0] or a >= SEVENSCENES_HELDOUT[1]
        else:
            assert s.source == "demo" and DEMO_RANGE[0] <= a < b <= DEMO_RANGE[1]
    with pytest.raises(ConfigError, match="frames 120-439 are held out"):
        check_plan([PairSet("x", "train", SEVENSCENES, (100, 130), 1, 0, 1.0, 2.0)])
    with pytest.raises(ConfigError, match="held out"):
        plan(DeblurData(shared=tmp_path, sevenscenes_ranges=((0, 120), (400, 500))))
    with pytest.raises(ConfigError, match="demo frames 400-641 are held out"):
        plan(DeblurData(shared=tmp_path, demo_range=(0, 500)))
    with pytest.raises(ConfigError, match="either trains or validates"):
        check_plan([PairSet("a", "train", "demo", (0, 50), 1, 0, 1.0, 1.0),
                    PairSet("b", "val", "demo", (40, 60), 1, 0, 1.0, 1.0)])
    with pytest.raises(ConfigError, match="unknown source"):
        check_plan([PairSet("g", "train", "gopro_pairs", (0, 1), 1, 0, 1.0, 1.0)])
    good = {"sets": [{"name": "s", "split": "train", "source": SEVENSCENES, "frames": [0, 100], "stride": 2, "seed": 0,
                      "focus_m": 1.0, "scale": 2.0, "pair_frames": [0, 2], "nearest_frames": [0, 2],
                      "inputs_read": [0, 100]}]}
    check_manifest(good)
    bad = json.loads(json.dumps(good))
    bad["sets"][0]["nearest_frames"] = [130]  # a target from a held-out frame
    with pytest.raises(ConfigError, match=r"frames \[130\] outside"):
        check_manifest(bad)


# -- the three targets ----------------------------------------------------------------------------------------------


def _synth(seq, out, **kw):
    from blurbench.synth import SynthConfig, synthesize

    cfg = SynthConfig(pairs=True, pair_types=("motion",), subframes=5, noise=True, seed=3, preview=False,
                      pair_targets=("random", "nearest"), mid_offset=0.5, **kw)
    return synthesize(seq, cfg, out, progress=False), cfg


def _check_targets(seq, res, cfg, folder):
    from blurbench.io import read_rgb
    from blurbench.synth.pipeline import subframe_times
    from blurbench.synth.sensor import encode_response
    from blurbench.synth.sources import make_source

    src = make_source(seq, "auto")
    ts = seq.timestamps_s
    for r in res.manifest["frames"]:
        name = r["name"]
        t_mid, E = r["timestamp_s"], r["exposure_s"]
        assert t_mid != r["capture_timestamp_s"]  # the exposure is off the capture instant
        sharp = read_rgb(folder / "sharp" / f"{name}.png")
        # mid: the latent at mid-exposure
        assert np.array_equal(sharp, encode_response(src.latent(r["index"], t_mid).rgb, cfg.sensor.resolved()))
        # random: one of the exposure's sub-frames (the instants synthesize averaged)
        times = subframe_times(t_mid, E, cfg.subframes)
        assert r["random_of"] == cfg.subframes and r["random_t_s"] == times[r["random_subframe"]]
        rand = read_rgb(folder / "random" / f"{name}.png")
        assert np.array_equal(rand, encode_response(src.latent(r["index"], float(times[r["random_subframe"]])).rgb,
                                                    cfg.sensor.resolved()))
        # nearest: the captured frame nearest to mid-exposure
        j = int(np.argmin(np.abs(ts - t_mid)))
        assert r["nearest_index"] == j and r["nearest_t_s"] == ts[j]
        yield r, sharp, rand, read_rgb(folder / "nearest" / f"{name}.png"), j


def test_targets_on_7scenes_mid_random_nearest(shared_data, tmp_path):
    from blurbench.datasets import open_sequence

    seq = open_sequence(shared_data / SEVENSCENES).subset(0, 8)
    res, cfg = _synth(seq, tmp_path / "s", pair_amounts=(6.0,), stride=4, start=2, max_frames=1)
    for r, sharp, rand, near, j in _check_targets(seq, res, cfg, tmp_path / "s"):
        real = seq[j].rgb()  # the real 7-Scenes frame itself (through the sRGB response: the same codes)
        assert np.abs(near.astype(int) - real.astype(int)).max() <= 1
        assert not np.array_equal(sharp, near)  # the mid-exposure latent is not the captured frame
    pairs = dt.load_deblur_pairs(tmp_path / "s", "nearest", scale=2.0)
    assert pairs[0].target.shape == (240, 320, 3) and not np.array_equal(pairs[0].target, pairs[0].mid)


def test_targets_on_the_demo_are_exact_renders(tmp_path):
    from blurbench.datasets import open_sequence

    seq = open_sequence("demo", width=64, height=48, num_frames=6)
    res, cfg = _synth(seq, tmp_path / "d", exposure=0.5, start=2, max_frames=1)
    for r, sharp, rand, near, j in _check_targets(seq, res, cfg, tmp_path / "d"):
        rgb, _ = seq.render_at(seq.pose_at(float(seq.timestamps_s[j])))  # the exact render at the 30 Hz instant
        from blurbench.synth.sensor import encode_response

        assert np.array_equal(near, encode_response(rgb, cfg.sensor.resolved()))


# -- training ---------------------------------------------------------------------------------------------------------


def _tiny_pairs(n: int, size: int = 48, seed: int = 0) -> list[dt.DeblurPair]:
    """Smooth random textures (bicubic blobs of 4-16 px) and their box-blurred copies (5 px horizontal): a stand-in
    training set."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        base = sum(cv2.resize(rng.random((size // s, size // s, 3)).astype(np.float32), (size, size),
                              interpolation=cv2.INTER_CUBIC) / s for s in (4, 8, 16))
        sharp = (np.clip((base - base.min()) / (base.max() - base.min()), 0, 1) * 255).astype(np.uint8)
        blur = cv2.blur(sharp, (5, 1))
        out.append(dt.DeblurPair(blur, sharp, sharp, source=f"tex{k % 2}", name=f"p{k}"))
    return out


TINY = dict(steps=20, batch=4, crop=32, lr=3e-3, warmup=2, width=8, val_every=1000, checkpoint_every=1000,
            threads=1, log_every=5, device="cpu")


def test_a_20_step_training_lowers_the_loss_and_resume_continues_identically(tmp_path, monkeypatch):
    train, val = _tiny_pairs(4), _tiny_pairs(2, seed=1)
    a = dt.train_deblur_on_pairs(train, val, dt.DeblurTrainConfig(**TINY), progress=False)
    losses = [h["loss"] for h in a.history]
    assert len(losses) == 4 and losses[-1] < 0.9 * losses[0], losses
    assert a.validation[-1]["psnr"] > a.validation[-1]["psnr_input"]  # it deblurs the held-back textures
    cfg = dict(TINY, steps=12, checkpoint_every=6, val_every=6)
    dt.train_deblur_on_pairs(train, val, dt.DeblurTrainConfig(**cfg), out=tmp_path / "full", progress=False)
    real, calls = dt.sample_crops, []

    def interrupted(*args, **kw):  # Ctrl-C while drawing the 8th batch
        calls.append(1)
        if len(calls) == 8:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(dt, "sample_crops", interrupted)
    with pytest.raises(KeyboardInterrupt):
        dt.train_deblur_on_pairs(train, val, dt.DeblurTrainConfig(**cfg), out=tmp_path / "part", progress=False)
    assert torch.load(tmp_path / "part" / CHECKPOINT, weights_only=False)["step"] == 6
    monkeypatch.setattr(dt, "sample_crops", real)
    dt.train_deblur_on_pairs(train, val, dt.DeblurTrainConfig(**cfg), out=tmp_path / "part", resume=True,
                             progress=False)
    full = torch.load(tmp_path / "full" / CHECKPOINT, weights_only=False)
    part = torch.load(tmp_path / "part" / CHECKPOINT, weights_only=False)
    assert part["step"] == full["step"] == 12 and part["history"] == full["history"]
    for k in full["model"]:
        assert torch.equal(full["model"][k], part["model"][k]), k
    with pytest.raises(ConfigError, match="other settings"):
        dt.train_deblur_on_pairs(train, val, dt.DeblurTrainConfig(**{**cfg, "target": "random"}),
                                 out=tmp_path / "part", resume=True, progress=False)
    with pytest.raises(ConfigError, match="multiple of 16"):
        dt.DeblurTrainConfig(crop=40)


def test_the_network_is_small_and_starts_as_the_identity():
    net = DeblurNet()
    assert parameter_count(net) <= 2_000_000 and MULTIPLE_OF == net.multiple_of == 16
    x = torch.rand(1, 3, 32, 48)
    assert torch.equal(net(x), x)


# -- ONNX and the registered deblurrer --------------------------------------------------------------------------------


def _random_net(seed: int = 0) -> DeblurNet:
    torch.manual_seed(seed)
    net = DeblurNet(width=8)
    with torch.no_grad():
        for p in net.parameters():  # not the identity: every block and the output layer active
            p.add_(0.05 * torch.randn_like(p))
    return net.eval()


def test_onnx_export_equals_torch_within_1e4(tmp_path):
    net = _random_net()
    path = tmp_path / "m.onnx"
    export_onnx(net, path)
    rng = np.random.default_rng(0)
    imgs = [(rng.random((h, w, 3)) * 255).astype(np.uint8) for h, w in ((48, 64), (240, 320), (32, 160))]
    assert dt.onnx_vs_torch(net, path, imgs) <= dt.ONNX_TOLERANCE
    # through the deblurrer (linear light in and out, reflect-padded to 16): torch on the padded sRGB image
    d = D.create_deblurrer("learned", model=str(path), multiple_of=16)
    lin = rng.random((50, 70, 3)).astype(np.float32)
    out = d.deblur(lin)
    from blurbench.color import linear_to_srgb, srgb_to_linear

    x = np.pad(linear_to_srgb(lin).astype(np.float32), ((0, 14), (0, 10), (0, 0)), mode="reflect")
    with torch.no_grad():
        ref = net(torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None])[0].numpy().transpose(1, 2, 0)
    ref = srgb_to_linear(np.clip(ref[:50, :70], 0, 1))
    assert out.shape == lin.shape and out.dtype == np.float32 and np.abs(out - ref).max() < 1e-4


def test_the_learned_deblurrer_loads_the_shipped_model():
    assert D.LEARNED_MODEL_FILE.is_file(), "ship a model: blurbench train deblur --target mid --ship"
    meta = D.verify_learned_model()
    assert meta["multiple_of"] == 16 and meta["colour"] == "srgb" and meta["training"]["target"] == "mid"
    assert meta["onnx_vs_torch_max_abs"] <= dt.ONNX_TOLERANCE
    d = D.create_deblurrer("learned")
    assert isinstance(d, D.Deblurrer) and d.path == D.LEARNED_MODEL_FILE and d.multiple_of == 16
    rng = np.random.default_rng(1)
    for h, w in ((240, 320), (37, 53)):
        lin = rng.random((h, w, 3)).astype(np.float32) ** 2.2
        out = d.deblur(lin)
        assert out.shape == (h, w, 3) and out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1
    # colour space: linear light in and out, the network on sRGB codes in between
    from blurbench.color import linear_to_srgb, srgb_to_linear

    lin = rng.random((48, 64, 3)).astype(np.float32)
    y = d.session.run(None, {"image": np.ascontiguousarray(linear_to_srgb(lin).astype(np.float32)
                                                           .transpose(2, 0, 1))[None]})[0][0].transpose(1, 2, 0)
    assert np.abs(d.deblur(lin) - srgb_to_linear(np.clip(y, 0, 1))).max() < 1e-6


def test_a_missing_or_corrupted_model_gives_a_clear_error(tmp_path, monkeypatch):
    with pytest.raises(DataMissingError, match="learned deblurrer: model file .*nowhere.onnx not found"):
        D.create_deblurrer("learned", model=str(tmp_path / "nowhere.onnx"))
    monkeypatch.setattr(D, "LEARNED_MODEL_FILE", tmp_path / "models" / "deblur_mid.onnx")
    with pytest.raises(DataMissingError, match=r"(?s)deblur_mid.onnx not found.*train deblur --target mid --ship"):
        D.create_deblurrer("learned")
    net = _random_net(1)
    path = tmp_path / "mine.onnx"
    export_onnx(net, path)
    from blurbench.io import write_json_atomic
    from blurbench.metrics.deep import file_sha256

    write_json_atomic(path.with_suffix(".json"), {"sha256": file_sha256(path), "multiple_of": 16, "colour": "srgb"})
    assert D.create_deblurrer("learned", model=str(path)).multiple_of == 16  # the sidecar's
    bad = tmp_path / "bad.onnx"
    shutil.copyfile(path, bad)
    shutil.copyfile(path.with_suffix(".json"), bad.with_suffix(".json"))
    with open(bad, "r+b") as f:
        f.seek(-8, 2)
        f.write(b"\0" * 8)
    with pytest.raises(DataFormatError, match="does not match"):
        D.create_deblurrer("learned", model=str(bad))


def test_weights_verify_learned(capsys):
    from blurbench.cli import main

    assert main(["weights", "verify", "learned"]) == 0
    assert "learned: ok" in capsys.readouterr().out


def test_shipping_copies_and_verifies(tmp_path):
    net = _random_net(2)
    rng = np.random.default_rng(0)
    imgs = [(rng.random((48, 64, 3)) * 255).astype(np.uint8)]
    path, meta = dt.export_deblur_model(net, tmp_path, imgs, {"training": {"target": "mid"}}, "deblur_mid")
    assert meta["sha256"] and meta["multiple_of"] == 16 and meta["timing_onnxruntime"]["ms_1_thread"] > 0
    from blurbench.learn.export import ship_model

    shipped = ship_model(path, dest_dir=tmp_path / "pkg", target=D.LEARNED_MODEL_FILE,
                         verify=D.verify_learned_model)
    assert shipped.name == "deblur_mid.onnx" and D.verify_learned_model(shipped)["sha256"] == meta["sha256"]
