"""``blurbench train deblur``: the learned deblurrer trained here (paper Sec. 3.2: a single-image network trained on
physically synthesized blur, the mid-exposure latent as the target), exported to ONNX and shipped as the ``learned``
deblurrer (:class:`blurbench.slam.deblur.LearnedDeblurrer`).

Training: random ``crop`` × ``crop`` windows of the blurred images (sRGB, 320×240) and the same windows of the
target (``mid`` | ``random`` | ``nearest``: :mod:`.deblur_data`), flipped at random; the loss is the mean absolute
sRGB difference between the network's output (:class:`~blurbench.learn.deblur_model.DeblurNet`, a residual on its
input) and the target; AdamW with linear warm-up and cosine decay (:func:`blurbench.learn.loop.warmup_cosine`).
Crops come from a seeded numpy generator, the initial weights from the seeded torch generator, so a run is
reproducible on one device and thread count; ``resume`` continues exactly (:func:`blurbench.learn.loop.run_training`).
Validation (every ``val_every`` steps) on the whole validation images: PSNR of the output and of the blurred input
against the run's target and against the mid-exposure latent; the exported weights are those of the best
validation PSNR against the run's target.

Outputs (``out/``): ``data_manifest.json`` (unless the data folder is shared: then beside it too),
``checkpoint.pt``, ``curves.png``, ``training.json`` (history, validation rows), ``deblur_<target>.onnx`` +
``deblur_<target>.json`` (the sidecar: input contract, architecture, data digest, target, seed, steps, commit,
validation PSNR of input and output, onnxruntime timing per 320×240 frame, SHA-256).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataFormatError, DataMissingError
from ..io import write_json_atomic
from .deblur_data import TARGET_FOLDER, TARGETS, WORK_SIZE, DeblurData, build, plan
from .loop import (CHECKPOINT, LoopConfig, TrainResult, export_checked, jsonable, onnx_timing, plot_curves,
                   prepare_training, run_training, training_record, draw_window, evaluating, image_tensor,
                   warmup_cosine, window_chw, with_weights)

log = logging.getLogger(__name__)

ONNX_TOLERANCE = 1e-4
"""Largest |onnxruntime − torch| pixel difference (sRGB in [0, 1]) an export may show on its check images."""
TIMING_SIZE = (320, 240)
TIMING_CALLS = 10


@dataclass
class DeblurTrainConfig(LoopConfig):
    """The deblurrer's settings (all recorded in the sidecar): :class:`~.loop.LoopConfig`'s (``batch``: crops per
    step; ``crop``: a multiple of the network's 16) plus ``target``: mid | random | nearest; ``width``: the
    network's channels at its first level."""

    target: str = "mid"
    width: int = 24

    command = "train deblur"
    positive = ("width",)

    def __post_init__(self) -> None:
        from .deblur_model import MULTIPLE_OF

        if self.target not in TARGETS:
            raise ConfigError(f"train deblur: --target must be one of {', '.join(TARGETS)}, not {self.target!r}")
        super().__post_init__()
        if self.crop % MULTIPLE_OF:
            raise ConfigError(f"train deblur: crop must be a multiple of {MULTIPLE_OF} px (the network halves the "
                              f"size four times), got {self.crop}")


@dataclass
class DeblurPair:
    """One pair in memory, at 320×240: ``blur``, ``target`` (the run's), ``mid`` (the mid-exposure latent)
    ``[H, W, 3] uint8`` sRGB; ``source``, ``name``, ``amount_px`` (graded, at 320×240)."""

    blur: np.ndarray
    target: np.ndarray
    mid: np.ndarray
    source: str = ""
    name: str = ""
    amount_px: float | None = None


def load_deblur_pairs(folder: str | Path, target: str, source: str = "", scale: float = 1.0) -> list[DeblurPair]:
    """Every pair of one synthesized set (``pairs.csv``: ``blur``, ``sharp`` and the target's folder), shrunk to
    :data:`~blurbench.learn.deblur_data.WORK_SIZE` with area interpolation when larger."""
    import csv

    import cv2

    from ..io import read_rgb

    folder = Path(folder)
    rows_path = folder / "pairs.csv"
    if not rows_path.is_file():
        raise DataMissingError(f"{rows_path} not found", hint="the set is synthesized by `blurbench train deblur`")
    sub = TARGET_FOLDER[target]

    def load(p: Path) -> np.ndarray:
        img = read_rgb(p)
        if img.shape[1] != WORK_SIZE[0] or img.shape[0] != WORK_SIZE[1]:
            img = cv2.resize(img, WORK_SIZE, interpolation=cv2.INTER_AREA)
        return img

    out = []
    with open(rows_path, newline="") as f:
        for r in csv.DictReader(f):
            sharp = folder / r["sharp"]
            tgt = folder / sub / sharp.name
            if not tgt.is_file():
                raise DataMissingError(f"target {tgt} not found", hint=f"the set was synthesized without the "
                                       f"{target!r} target; delete {folder} and rerun")
            mid = load(sharp)
            amount = float(r["amount_px"]) / scale if r.get("amount_px") else None
            out.append(DeblurPair(load(folder / r["blur"]), mid if target == "mid" else load(tgt), mid, source,
                                  sharp.stem, amount))
    return out


def sample_crops(pairs: list[DeblurPair], rng: np.random.Generator, batch: int, crop: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(blur [B, 3, c, c], target [B, 3, c, c])`` float32 in [0, 1]: ``batch`` pairs drawn with replacement, the
    same random window and flips in both images."""
    x = np.empty((batch, 3, crop, crop), np.float32)
    y = np.empty((batch, 3, crop, crop), np.float32)
    for k in range(batch):
        p = pairs[int(rng.integers(len(pairs)))]
        h, w = p.blur.shape[:2]
        if h < crop or w < crop:
            raise ConfigError(f"train deblur: crop {crop} px is larger than the {w}x{h} pair {p.name}")
        window = draw_window(rng, h, w, crop)
        x[k] = window_chw(p.blur, window, crop)
        y[k] = window_chw(p.target, window, crop)
    return x, y


def restore(model, images: list[np.ndarray], device: str) -> list[np.ndarray]:
    """The network's output on whole ``[H, W, 3] uint8`` images (H, W multiples of 16), one at a time, as float32
    ``[H, W, 3]`` sRGB clipped to [0, 1] (eval mode, no gradients)."""
    with evaluating(model):
        return [model(image_tensor(img, device))[0].clamp_(0.0, 1.0).cpu().numpy().transpose(1, 2, 0)
                for img in images]


def validate(model, pairs: list[DeblurPair], device: str) -> dict[str, Any]:
    """Mean PSNR (dB, sRGB) over whole validation images: ``psnr`` (output vs the run's target), ``psnr_input``
    (blurred input vs the target), ``psnr_mid`` / ``psnr_input_mid`` (the same against the mid-exposure latent),
    ``gain`` (psnr − psnr_input), ``psnr_by_source``."""
    from ..evaluation.images import psnr

    outs = restore(model, [p.blur for p in pairs], device)
    f = np.float32(255.0)
    rows = [(p.source, psnr(o, p.target / f), psnr(p.blur / f, p.target / f), psnr(o, p.mid / f),
             psnr(p.blur / f, p.mid / f)) for o, p in zip(outs, pairs)]
    a = np.array([r[1:] for r in rows], np.float64)
    m = a.mean(axis=0)
    by = {s: float(np.mean([r[1] for r in rows if r[0] == s])) for s in sorted({r[0] for r in rows})}
    return {"psnr": float(m[0]), "psnr_input": float(m[1]), "psnr_mid": float(m[2]), "psnr_input_mid": float(m[3]),
            "gain": float(m[0] - m[1]), "psnr_by_source": by, "images": len(rows)}


def _checkpoint_key(cfg: DeblurTrainConfig) -> dict[str, Any]:
    """Settings a resumed run must share with the checkpoint (steps, max_minutes, cadences, device, threads may
    change)."""
    return {k: getattr(cfg, k) for k in ("target", "batch", "crop", "lr", "weight_decay", "warmup", "width", "seed")}


def train_deblur_on_pairs(train: list[DeblurPair], val: list[DeblurPair], cfg: DeblurTrainConfig,
                          out: str | Path | None = None, resume: bool = False, progress: bool = True,
                          data_key: str = "") -> TrainResult:
    """Train a :class:`~blurbench.learn.deblur_model.DeblurNet` on in-memory pairs (module docstring). ``out``:
    where ``checkpoint.pt`` goes (None: none); ``resume``: continue from it; ``data_key``: the training data's
    identifier (manifest digest) a checkpoint must match."""
    import torch

    from .deblur_model import DeblurNet

    if not train:
        raise DataMissingError("train deblur: no training pairs")
    if not val:
        raise DataMissingError("train deblur: no validation pairs")
    device, model, opt, rng = prepare_training(cfg, lambda: DeblurNet(width=cfg.width))

    def step_fn(net, gen: np.random.Generator) -> dict[str, Any]:
        x_np, y_np = sample_crops(train, gen, cfg.batch, cfg.crop)
        x = torch.from_numpy(x_np).to(device)
        y = torch.from_numpy(y_np).to(device)
        return {"loss": (net(x) - y).abs().mean()}

    res = run_training(model, opt, rng, steps=cfg.steps,
                       lr_at=lambda k: warmup_cosine(cfg.lr, cfg.warmup, cfg.steps, k), step_fn=step_fn,
                       validate_fn=lambda net: validate(net, val, device), metric="psnr",
                       describe=lambda v: (f"validation PSNR {v['psnr']:.2f} dB (input {v['psnr_input']:.2f} dB; vs "
                                           f"mid-exposure {v['psnr_mid']:.2f} / {v['psnr_input_mid']:.2f})"),
                       key=_checkpoint_key(cfg), data_key=data_key, out=out, resume=resume, progress=progress,
                       desc=f"train deblur ({cfg.target})", log_every=cfg.log_every, val_every=cfg.val_every,
                       checkpoint_every=cfg.checkpoint_every, max_minutes=cfg.max_minutes,
                       finish=lambda state: with_weights(DeblurNet(width=cfg.width), state), device=device,
                       config=asdict(cfg))
    return res


def plot_deblur_curves(result: TrainResult, path: str | Path) -> Path:
    """``path`` (PNG): the training L1 loss and the validation PSNR (output and input, against the run's target
    and the mid-exposure latent) per step."""
    return plot_curves(result.history, result.validation, path, [("loss", "L1 (sRGB)")],
                       [("psnr", "output vs target", 1.0), ("psnr_input", "input vs target", 1.0),
                        ("psnr_mid", "output vs mid-exposure", 1.0), ("psnr_input_mid", "input vs mid-exposure", 1.0)],
                       "validation PSNR, dB (training ranges' held-back frames)")


# ----------------------------------------------------------------------------------------------------------------
# export


def onnx_vs_torch(model, onnx_path: str | Path, images: list[np.ndarray]) -> float:
    """Largest absolute difference (sRGB in [0, 1]) between torch's and onnxruntime's outputs over ``[H, W, 3]
    uint8`` images (sides multiples of 16), before clipping."""
    import torch

    sess = _session(onnx_path, threads=None)
    worst = 0.0
    model = model.eval().to("cpu")
    with torch.no_grad():
        for im in images:
            x = np.ascontiguousarray(im.transpose(2, 0, 1))[None].astype(np.float32) / np.float32(255.0)
            t = model(torch.from_numpy(x)).numpy()
            o = sess.run(None, {"image": x})[0]
            if o.shape != t.shape:
                raise DataFormatError(onnx_path, f"output shape {o.shape} for input {x.shape}",
                                      expected=f"{t.shape} (the torch model's)")
            worst = max(worst, float(np.max(np.abs(o - t))))
    return worst


def _session(path: str | Path, threads: int | None):
    import importlib.util

    from ..errors import MissingDependencyError

    if importlib.util.find_spec("onnxruntime") is None:
        raise MissingDependencyError("exporting the deblurrer checks it with onnxruntime, which is not installed: "
                                     "pip install 'blurbench[onnx]'")
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def export_deblur_model(model, out_dir: str | Path, check_images: list[np.ndarray], info: dict[str, Any],
                        name: str) -> tuple[Path, dict[str, Any]]:
    """Write ``out_dir/<name>.onnx`` and its sidecar ``<name>.json``; onnxruntime's output must equal torch's on
    ``check_images`` within :data:`ONNX_TOLERANCE` (else :class:`DataFormatError`). ``info``: what the sidecar
    records besides the fixed keys (training, validation)."""
    from ..metrics.deep import file_sha256
    from ..slam.deblur import LEARNED_INPUT
    from .deblur_model import MULTIPLE_OF, export_onnx, parameter_count

    out = Path(out_dir)
    path = out / f"{name}.onnx"
    diff = export_checked(model, path, export_onnx, lambda m, p: onnx_vs_torch(m, p, check_images), ONNX_TOLERANCE,
                          "outputs")
    timing = onnx_timing(lambda n: _session(path, n), "image", TIMING_SIZE, TIMING_CALLS)
    meta = {"name": name, "kind": "deblurrer", "deblurrer": "learned", "colour": "srgb", "multiple_of": MULTIPLE_OF,
            "input": LEARNED_INPUT,
            "architecture": {"class": "blurbench.learn.deblur_model.DeblurNet", **model.config,
                             "parameters": parameter_count(model)},
            "citation": "blurbench learned deblurrer (trained here: blurbench train deblur; NAFNet-style blocks, "
                        "Chen et al. ECCV 2022)",
            "onnx_vs_torch_max_abs": diff, "timing_onnxruntime": timing, **info, "sha256": file_sha256(path)}
    write_json_atomic(out / f"{name}.json", meta)
    return path, meta


# ----------------------------------------------------------------------------------------------------------------
# end to end


def load_sets(data: DeblurData, data_dir: Path, manifest: dict[str, Any], target: str
              ) -> tuple[list[DeblurPair], list[DeblurPair]]:
    """The training and validation pairs of a built data folder, with ``target``."""
    splits = {s.name: s for s in plan(data)}
    train, val = [], []
    for s in manifest["sets"]:
        arrays = load_deblur_pairs(data_dir / s["folder"], target, source=f"{s['source']}:{s['split']}",
                                   scale=s["scale"])
        (train if splits[s["name"]].split == "train" else val).extend(arrays)
    return train, val


def train_deblur(data: DeblurData, cfg: DeblurTrainConfig, out: str | Path, data_dir: str | Path | None = None,
                 resume: bool = False, progress: bool = True, ship: bool = False,
                 export_only: bool = False) -> dict[str, Any]:
    """Build (or reuse) the training data in ``data_dir`` (default ``out/data``), train with ``cfg``, export
    ``out/deblur_<target>.onnx`` + sidecar and optionally ``ship`` it (the ``mid`` model only: it becomes the
    ``learned`` deblurrer's default). ``export_only``: no training, export the best weights of
    ``out/checkpoint.pt``. Returns a summary dict (paths, figures)."""
    from .data import manifest_digest

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = Path(data_dir) if data_dir is not None else out / "data"
    if ship and cfg.target != "mid":
        raise ConfigError(f"train deblur --ship: only the mid-exposure model ships (the learned deblurrer's default); "
                          f"this run's target is {cfg.target!r}")
    manifest = build(data, data_dir, progress=progress)
    digest = manifest_digest(manifest)
    manifest["digest"] = digest
    write_json_atomic(out / "data_manifest.json", manifest)
    if data_dir != out / "data":
        write_json_atomic(data_dir / "data_manifest.json", manifest)
    train, val = load_sets(data, data_dir, manifest, cfg.target)
    log.info("training on %d pairs, validating on %d (target %s)", len(train), len(val), cfg.target)
    if export_only:
        res = _from_checkpoint(out, cfg, digest)
    else:
        res = train_deblur_on_pairs(train, val, cfg, out, resume=resume, progress=progress, data_key=digest)
    plot_deblur_curves(res, out / "curves.png")
    info = training_record(manifest, res, {"train": len(train), "val": len(val)}, "blurbench train deblur",
                           target=cfg.target, seed=cfg.seed)
    name = f"deblur_{cfg.target}"
    check = [val[0].blur, val[-1].blur, np.ascontiguousarray(val[0].blur[:192, :256])]
    onnx_path, meta = export_deblur_model(res.model, out, check, info, name)
    write_json_atomic(out / "training.json", {"history": res.history, "validation": [jsonable(v)
                                                                                      for v in res.validation]})
    summary: dict[str, Any] = {"out": str(out), "onnx": str(onnx_path), "sha256": meta["sha256"],
                               "parameters": meta["architecture"]["parameters"], "steps": res.steps,
                               "stopped": res.stopped, "seconds": res.seconds, "validation": jsonable(res.best),
                               "timing": meta["timing_onnxruntime"], "onnx_vs_torch": meta["onnx_vs_torch_max_abs"],
                               "pairs": {"train": len(train), "val": len(val)}, "target": cfg.target}
    if ship:
        from ..slam.deblur import LEARNED_MODEL_FILE, verify_learned_model
        from .export import ship_model

        summary["shipped"] = str(ship_model(onnx_path, target=LEARNED_MODEL_FILE, verify=verify_learned_model))
    return summary


def _from_checkpoint(out: Path, cfg: DeblurTrainConfig, digest: str) -> TrainResult:
    """The best weights and records of ``out/checkpoint.pt`` (``--export-only``)."""
    import torch

    from .deblur_model import DeblurNet

    ckpt = out / CHECKPOINT
    if not ckpt.is_file():
        raise DataMissingError(f"{ckpt} not found", hint="--export-only exports a trained run: train into this --out "
                                                         "first")
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    if state["key"] != _checkpoint_key(cfg) or state["data_key"] != digest:
        raise ConfigError(f"{ckpt}: made with other settings or data ({state['key']}) than these "
                          f"({_checkpoint_key(cfg)}); give the run's own options")
    return TrainResult(with_weights(DeblurNet(width=cfg.width), state["best_state"]), state["history"],
                       state["validation"], state["best"], state["step"], "checkpoint", 0.0, "cpu", asdict(cfg))


__all__ = ["DeblurTrainConfig", "DeblurPair", "DeblurData", "train_deblur", "train_deblur_on_pairs",
           "export_deblur_model", "load_deblur_pairs", "sample_crops", "validate", "restore", "onnx_vs_torch"]
