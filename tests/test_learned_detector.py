"""The learned detector (blurbench.learn, metrics/learned.py): training is real and reproducible, the training data
never touches a held-out source, the ONNX export equals torch, the shipped model is registered, verified and ranks
real held-out pairs correctly."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from blurbench.cli import main  # noqa: E402
from blurbench.errors import ConfigError, DataFormatError, MissingDependencyError  # noqa: E402
from blurbench.learn.data import (HELD_OUT, HELDOUT_FRAMES, SEVENSCENES, TRAIN_FRAMES, PairSet, TrainData, build,  # noqa: E402
                                  check_manifest, check_plan, plan)
from blurbench.learn.model import SharpnessNet, export_onnx, parameter_count  # noqa: E402
from blurbench.learn.train import CHECKPOINT, PairArrays, TrainConfig, score_images, train_on_pairs  # noqa: E402
from blurbench.metrics import create_metric, deep, learned, resolve  # noqa: E402


def _texture_pairs(n: int, size: int = 96, seed: int = 0) -> list[PairArrays]:
    """Random multi-scale textures and their Gaussian-blurred copies (sigma 1.5 px): a stand-in training set."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        base = sum(cv2.resize(rng.random((size // s, size // s)).astype(np.float32), (size, size),
                              interpolation=cv2.INTER_CUBIC) / s for s in (1, 2, 4, 8))
        base = (base - base.min()) / (base.max() - base.min())
        rgb = np.repeat((base * 255).astype(np.uint8)[:, :, None], 3, axis=2)
        blur = cv2.GaussianBlur(rgb, (0, 0), 1.5)
        out.append(PairArrays(rgb, blur, source=f"tex{k % 2}", name=f"p{k}"))
    return out


TINY = dict(steps=30, batch=4, crop=64, lr=3e-3, warmup=3, val_every=1000, checkpoint_every=1000, threads=1,
            log_every=5, device="cpu")


def test_a_tiny_training_run_lowers_the_loss_and_is_reproducible(tmp_path):
    train, val = _texture_pairs(6), _texture_pairs(2, seed=1)
    a = train_on_pairs(train, val, TrainConfig(seed=3, **TINY), progress=False)
    b = train_on_pairs(train, val, TrainConfig(seed=3, **TINY), progress=False)
    losses = [h["loss"] for h in a.history]
    assert len(losses) == 6 and losses[-1] < 0.8 * losses[0], losses
    for (k, x), (_, y) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert torch.equal(x, y), k  # same seed, same device and threads: the same weights, bit for bit
    c = train_on_pairs(train, val, TrainConfig(seed=4, **TINY), progress=False)
    assert not torch.equal(a.model.head.weight, c.model.head.weight)
    assert a.validation[-1]["auc"] > 0.5 and a.stopped == "steps" and parameter_count(a.model) <= 200_000


def test_resume_continues_to_the_same_weights(tmp_path, monkeypatch):
    """A run interrupted after its step-6 checkpoint and resumed ends with the uninterrupted run's weights."""
    import blurbench.learn.train as tr

    train, val = _texture_pairs(4), _texture_pairs(2, seed=1)
    cfg = dict(TINY, steps=12, checkpoint_every=6, val_every=6)
    train_on_pairs(train, val, TrainConfig(**cfg), out=tmp_path / "full", progress=False)
    real, calls = tr.sample_batch, []

    def interrupted(*a, **k):  # Ctrl-C while drawing the 8th batch
        calls.append(1)
        if len(calls) == 8:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(tr, "sample_batch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_on_pairs(train, val, TrainConfig(**cfg), out=tmp_path / "part", progress=False)
    assert torch.load(tmp_path / "part" / CHECKPOINT, weights_only=False)["step"] == 6
    monkeypatch.setattr(tr, "sample_batch", real)
    train_on_pairs(train, val, TrainConfig(**cfg), out=tmp_path / "part", resume=True, progress=False)
    full = torch.load(tmp_path / "full" / CHECKPOINT, weights_only=False)
    part = torch.load(tmp_path / "part" / CHECKPOINT, weights_only=False)
    assert part["step"] == full["step"] == 12
    for k in full["model"]:
        assert torch.equal(full["model"][k], part["model"][k]), k
    with pytest.raises(ConfigError, match="other settings"):
        train_on_pairs(train, val, TrainConfig(**{**cfg, "lr": 1e-3}), out=tmp_path / "part", resume=True,
                       progress=False)


def test_the_training_plan_never_reads_a_held_out_source(tmp_path):
    for s in plan(TrainData(shared=tmp_path)):
        assert s.source in (SEVENSCENES, "demo")
        if s.source == SEVENSCENES:
            assert TRAIN_FRAMES[0] <= s.frames[0] < s.frames[1] <= TRAIN_FRAMES[1] <= HELDOUT_FRAMES[0]
    with pytest.raises(ConfigError, match="held out"):
        plan(TrainData(shared=tmp_path, frames=(0, 350)))
    with pytest.raises(ConfigError, match="held-out source"):
        check_plan([PairSet("x", "train", "gopro_pairs", (0, 1), 1, 0, 1.0)])


def test_the_manifest_lists_training_frames_only(shared_data, tmp_path):
    m = build(TrainData(shared=shared_data, demo=False, max_pairs=1), tmp_path / "data", progress=False)
    assert [s["name"] for s in m["sets"]] == ["7scenes-train", "7scenes-val"]
    for s in m["sets"]:
        assert all(TRAIN_FRAMES[0] <= i < TRAIN_FRAMES[1] for i in s["pair_frames"])
        assert TRAIN_FRAMES[0] <= s["inputs_read"][0] < s["inputs_read"][1] <= TRAIN_FRAMES[1]
        assert s["pairs"] == 1 and len(s["inputs_sha256"]) == 64 and s["files"] == 3
        assert not any(h in json.dumps(s) for h in HELD_OUT)
    assert m["commit"] and m["data"]["amounts"] == [0.5, 1.0, 2.0, 4.0, 8.0, 16.0]
    bad = json.loads(json.dumps(m))
    bad["sets"][1]["pair_frames"] = [310]
    with pytest.raises(ConfigError, match="held-out 7-Scenes frames"):
        check_manifest(bad)


def test_onnx_export_equals_torch(tmp_path):
    torch.manual_seed(0)
    net = SharpnessNet().eval()
    path = tmp_path / "m.onnx"
    export_onnx(net, path)
    sess = learned.open_session(path, verify=False)
    rng = np.random.default_rng(0)
    for h, w in ((240, 320), (97, 131)):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        t = score_images(net, [img], "cpu")[0]
        o = sess.run(None, {"image": img.transpose(2, 0, 1)[None].astype(np.float32) / np.float32(255)})[0]
        assert abs(float(o.reshape(-1)[0]) - t) <= 1e-4


def _shipped():
    if not learned.MODEL_FILE.is_file():
        pytest.fail(f"the package ships no learned detector at {learned.MODEL_FILE} (blurbench train detector --ship)")
    return learned.read_sidecar(learned.MODEL_FILE)


def test_the_shipped_model_is_registered_and_recorded():
    meta = _shipped()
    spec = resolve("learned_cnn")
    assert spec.backend == "onnx" and spec.lower_better is False and spec.available() == (True, "")
    assert meta["architecture"]["parameters"] <= 1_000_000 and meta["onnx_vs_torch_max_abs"] <= 1e-4
    assert meta["sha256"] == deep.file_sha256(learned.MODEL_FILE)
    tr = meta["training"]
    assert tr["steps"] >= 1000 and tr["data"]["held_out"]["sources"] == list(HELD_OUT)  # the real model, not a trial
    for s in tr["data"]["sets"]:
        assert s["source"] in (SEVENSCENES, "demo") and not any(h in json.dumps(s) for h in HELD_OUT)
        if s["source"] == SEVENSCENES:
            assert TRAIN_FRAMES[0] <= s["frames"][0] < s["frames"][1] <= TRAIN_FRAMES[1]


def test_the_shipped_model_ranks_real_held_out_pairs(shared_data):
    """GoPro's real pair and Levin's 32 real camera-shake pairs: never trained on. The sharp image must score above
    its blurred version on the GoPro pair and on at least 28 of Levin's 32 (the classical panel's best reach 32)."""
    from blurbench.io import read_rgb
    from blurbench.metrics.rank import load_pairs

    _shipped()
    m = create_metric("learned_cnn")
    gopro = load_pairs(shared_data / "gopro_pairs")
    assert all(m(read_rgb(p.sharp)) > m(read_rgb(p.blur)) for p in gopro)
    levin = load_pairs(shared_data / "levin09_camera_shake")
    sharp = {str(p.sharp): m(read_rgb(p.sharp)) for p in levin}
    wins = sum(sharp[str(p.sharp)] > m(read_rgb(p.blur)) for p in levin)
    assert len(levin) == 32 and wins >= 28, wins


def test_weights_verify_passes_on_the_shipped_file_and_fails_on_a_corrupted_copy(tmp_path, capsys):
    _shipped()
    assert main(["weights", "verify", "learned_cnn"]) == 0
    assert "learned_cnn: ok" in capsys.readouterr().out
    folder = tmp_path / "onnx"
    folder.mkdir()
    bad = folder / "corrupt_cnn.onnx"
    data = bytearray(learned.MODEL_FILE.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    shutil.copyfile(learned.sidecar_path(learned.MODEL_FILE), bad.with_suffix(".json"))
    assert deep.register_onnx_models(folder) == ["onnx:corrupt_cnn"]
    assert main(["weights", "verify", "onnx:corrupt_cnn"]) == 2
    err = capsys.readouterr().err
    assert "corrupt_cnn.onnx: SHA-256" in err and "does not match" in err
    with pytest.raises(DataFormatError, match="does not match"):
        learned.verify_model(bad)


def test_missing_onnxruntime_names_the_extra(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    with pytest.raises(MissingDependencyError, match=r"blurbench\[onnx\]"):
        learned.open_session(learned.MODEL_FILE)
    ok, why = resolve("learned_cnn").available()
    assert not ok and "blurbench[onnx]" in why


def test_held_out_evaluation_writes_tables(shared_data, tmp_path):
    from blurbench.learn.evaluate import evaluate_detector

    _shipped()
    res = evaluate_detector(shared_data, tmp_path / "ev", tmp_path / "work", classical=("lapv",), progress=False,
                            sevenscenes=False, cache=None)
    got = {(r["metric"], r["source"]) for r in res["rows"]}
    for src in ("gopro_pairs", "levin09_camera_shake", "tum_fr3_office", "all held-out"):
        assert ("learned_cnn", src) in got and ("lapv", src) in got
    text = (tmp_path / "ev" / "heldout.md").read_text()
    assert "Unpaired AUC" in text and "learned_cnn" in text
    assert (tmp_path / "ev" / "heldout.csv").read_text().startswith("metric,source,sharp,blurry,pairs,auc")


def test_train_detector_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "detector", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--max-minutes", "--steps", "--resume", "--ship", "--evaluate", "--device", "--shared-data"):
        assert opt in out
