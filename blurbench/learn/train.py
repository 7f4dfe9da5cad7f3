"""Training of the learned detector (``blurbench train detector``): pairwise ranking plus classification on random
crops of graded pairs, periodic validation, checkpoints and ``resume``.

Loss of a batch of pairs with scores ``s`` (sharp crop) and ``b`` (its blurred crop, the same window):
``softplus(b − s)`` (the pair ranked: the paper's consistency is pairwise) ``+ cls_weight · ½ (softplus(−s) +
softplus(b))`` (binary cross-entropy with the score as the logit: sharp above 0, blurry below), averaged. Crops are
drawn with a seeded numpy generator (pair, window, flips); torch is seeded for the initial weights, so a run is
reproducible on one device and thread count. The validation figures (:func:`validate`) are computed on whole
images of the validation sets: unpaired AUC sharp vs blurry (:func:`blurbench.metrics.study.roc_auc`), pair
accuracy and the best balanced accuracy; the exported weights are those of the best validation AUC.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataMissingError
from .loop import (CHECKPOINT, LoopConfig, TrainResult, plot_curves as _plot_curves, prepare_training, resolve_device,
                   run_training, draw_window, evaluating, image_tensor, warmup_cosine, window_chw,
                   with_weights)

log = logging.getLogger(__name__)

__all__ = ["CHECKPOINT", "PairArrays", "TrainConfig", "TrainResult", "learning_rate", "load_pair_arrays", "pair_loss",
           "plot_curves", "resolve_device", "sample_batch", "score_images", "train_on_pairs", "validate"]


@dataclass
class TrainConfig(LoopConfig):
    """The learned detector's settings (all recorded in the sidecar): :class:`~.loop.LoopConfig`'s (``batch``:
    pairs per step) plus ``cls_weight``: weight of the classification term; ``min_scale``: half of the crops are
    taken from a window ``1/u`` times larger (``u`` uniform in [min_scale, 1]) shrunk to the crop (area
    interpolation: other image scales, other blur sizes; 1 = off)."""

    steps: int = 3000
    batch: int = 16
    crop: int = 128
    lr: float = 2e-3
    cls_weight: float = 0.5
    min_scale: float = 0.5

    command = "train detector"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.crop < 32:
            raise ConfigError(f"train detector: crop must be >= 32 px (the network downsamples four times), got "
                              f"{self.crop}")
        if not 0 < self.min_scale <= 1:
            raise ConfigError(f"train detector: min_scale must be in (0, 1], got {self.min_scale}")


@dataclass
class PairArrays:
    """One pair in memory: ``sharp``, ``blur`` ``[H, W, 3] uint8`` sRGB; ``source``, ``blur_type``, ``amount_px``
    (graded amount, None when not graded), ``condition``, ``name``."""

    sharp: np.ndarray
    blur: np.ndarray
    source: str = ""
    blur_type: str = ""
    amount_px: float | None = None
    condition: str = ""
    name: str = ""


def load_pair_arrays(folder: str | Path, source: str | None = None) -> list[PairArrays]:
    """Every pair of a pair dataset (:func:`blurbench.metrics.rank.load_pairs`) decoded into memory."""
    from ..io import read_rgb
    from ..metrics.rank import load_pairs

    return [PairArrays(read_rgb(p.sharp), read_rgb(p.blur), source or p.source, p.blur_type, p.grade_px, p.condition,
                       p.name) for p in load_pairs(folder)]


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): linear warm-up, then cosine to 5 %
    (:func:`blurbench.learn.loop.warmup_cosine`)."""
    return warmup_cosine(cfg.lr, cfg.warmup, cfg.steps, step)


def sample_batch(pairs: list[PairArrays], rng: np.random.Generator, batch: int, crop: int, min_scale: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(sharp [B, 3, c, c], blur [B, 3, c, c])`` float32 in [0, 1]: ``batch`` pairs drawn with replacement, the
    same random window (side ``c = min(crop, smallest image side)``; with ``min_scale`` < 1, half of the windows
    ``c/u`` wide, ``u ~ U[min_scale, 1]``, shrunk to ``c`` with area interpolation) and flips in both images."""
    c = min(crop, min(min(p.sharp.shape[:2]) for p in pairs))
    s_out = np.empty((batch, 3, c, c), np.float32)
    b_out = np.empty((batch, 3, c, c), np.float32)
    for k in range(batch):
        p = pairs[int(rng.integers(len(pairs)))]
        h, w = p.sharp.shape[:2]
        u = float(rng.uniform(min_scale, 1.0)) if min_scale < 1.0 and rng.random() < 0.5 else 1.0
        win = min(h, w, int(round(c / u)))
        window = draw_window(rng, h, w, win)
        s_out[k] = window_chw(p.sharp, window, win, c)
        b_out[k] = window_chw(p.blur, window, win, c)
    return s_out, b_out


def pair_loss(s, b, cls_weight: float):
    """``(loss, ranking term, classification term)`` of sharp scores ``s [B]`` and blurred scores ``b [B]``."""
    import torch.nn.functional as F

    rank = F.softplus(b - s).mean()
    cls = 0.5 * (F.softplus(-s) + F.softplus(b)).mean()
    return rank + cls_weight * cls, rank, cls


def score_images(model, images: list[np.ndarray], device: str) -> np.ndarray:
    """Scores of whole ``[H, W, 3] uint8`` images, one at a time (eval mode, no gradients)."""
    with evaluating(model):
        out = [float(model(image_tensor(img, device)).reshape(-1)[0]) for img in images]
    return np.asarray(out, np.float64)


def validate(model, pairs: list[PairArrays], device: str) -> dict[str, Any]:
    """Validation figures on whole images: ``auc`` (sharp vs blurry, unpaired), ``pair_accuracy`` (%, sharp scored
    above its blurred partner), ``balanced_accuracy`` (the best threshold's) and ``threshold`` (that cut, a
    logit), plus ``auc_by_source``."""
    from ..metrics.study import max_balanced_accuracy, pair_statistics, roc_auc

    s = score_images(model, [p.sharp for p in pairs], device)
    b = score_images(model, [p.blur for p in pairs], device)
    best = max_balanced_accuracy(s, b)
    srcs = sorted({p.source for p in pairs})
    by = {src: roc_auc(s[[p.source == src for p in pairs]], b[[p.source == src for p in pairs]]) for src in srcs}
    return {"auc": roc_auc(s, b), "pair_accuracy": pair_statistics(s, b)["accuracy"],
            "balanced_accuracy": best["balanced_accuracy"], "threshold": best["threshold"], "auc_by_source": by,
            "sharp": len(s), "blurry": len(b)}


def _checkpoint_key(cfg: TrainConfig) -> dict[str, Any]:
    """The settings a resumed run must share with the checkpoint (the others may change: steps, max_minutes,
    val/checkpoint cadence, device, threads)."""
    return {k: getattr(cfg, k) for k in ("batch", "crop", "lr", "weight_decay", "warmup", "cls_weight", "min_scale",
                                         "seed")}


def train_on_pairs(train: list[PairArrays], val: list[PairArrays], cfg: TrainConfig, out: str | Path | None = None,
                   resume: bool = False, progress: bool = True, data_key: str = "") -> TrainResult:
    """Train a :class:`~blurbench.learn.model.SharpnessNet` on in-memory pairs (module docstring). ``out``: where
    ``checkpoint.pt`` goes (None: no checkpoints); ``resume``: continue from it; ``data_key``: an identifier of
    the training data (the manifest digest) a checkpoint must match."""
    import torch

    from .model import SharpnessNet

    if not train:
        raise DataMissingError("train detector: no training pairs")
    if not val:
        raise DataMissingError("train detector: no validation pairs (give a val_fraction > 0)")
    device, model, opt, rng = prepare_training(cfg, lambda: SharpnessNet())

    def step_fn(net, gen: np.random.Generator) -> dict[str, Any]:
        s_np, b_np = sample_batch(train, gen, cfg.batch, cfg.crop, cfg.min_scale)
        scores = net(torch.from_numpy(np.concatenate([s_np, b_np])).to(device))
        loss, rank, cls = pair_loss(scores[:cfg.batch], scores[cfg.batch:], cfg.cls_weight)
        return {"loss": loss, "rank": rank, "cls": cls}

    res = run_training(model, opt, rng, steps=cfg.steps, lr_at=lambda k: learning_rate(cfg, k), step_fn=step_fn,
                       validate_fn=lambda net: validate(net, val, device), metric="auc",
                       describe=lambda v: f"validation AUC {v['auc']:.4f}, pair accuracy {v['pair_accuracy']:.1f} %",
                       key=_checkpoint_key(cfg), data_key=data_key, out=out, resume=resume, progress=progress,
                       desc="train detector", log_every=cfg.log_every, val_every=cfg.val_every,
                       checkpoint_every=cfg.checkpoint_every, max_minutes=cfg.max_minutes,
                       finish=lambda state: with_weights(SharpnessNet(), state), device=device, config=asdict(cfg))
    return res


def plot_curves(result: TrainResult, path: str | Path) -> Path:
    """``path`` (PNG): the training loss (and its two terms) and the validation AUC / pair accuracy per step."""
    return _plot_curves(result.history, result.validation, path,
                        [("loss", "loss"), ("rank", "ranking term"), ("cls", "classification term")],
                        [("auc", "AUC (unpaired)", 1.0), ("pair_accuracy", "pair accuracy", 0.01),
                         ("balanced_accuracy", "best balanced accuracy", 1.0)],
                        "validation (training sources' held-back frames)")
