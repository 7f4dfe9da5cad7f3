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
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataMissingError
from ..io import atomic_path

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"


@dataclass
class TrainConfig:
    """Optimisation settings (all recorded in the sidecar). ``steps``: optimiser steps in all (a resumed run
    continues to it); ``batch``: pairs per step; ``crop``: square crop side, pixels; ``lr``: peak AdamW learning
    rate (linear warm-up over ``warmup`` steps, cosine decay to 5 % of it at ``steps``); ``cls_weight``: weight of
    the classification term; ``min_scale``: half of the crops are taken from a window ``1/u`` times larger
    (``u`` uniform in [min_scale, 1]) shrunk to the crop (area interpolation: other image scales, other blur sizes;
    1 = off); ``val_every`` / ``checkpoint_every``: steps; ``max_minutes``: stop the loop after this
    much wall time of this invocation (None: no limit); ``device``: auto | cpu | cuda[:N]; ``threads``: torch CPU
    threads (None: torch's default)."""

    steps: int = 3000
    batch: int = 16
    crop: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 50
    cls_weight: float = 0.5
    min_scale: float = 0.5
    val_every: int = 250
    checkpoint_every: int = 250
    max_minutes: float | None = None
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    log_every: int = 10

    def __post_init__(self) -> None:
        for k in ("steps", "batch", "crop", "val_every", "checkpoint_every", "log_every"):
            if int(getattr(self, k)) < 1:
                raise ConfigError(f"train detector: {k} must be >= 1, got {getattr(self, k)}")
        if self.crop < 32:
            raise ConfigError(f"train detector: crop must be >= 32 px (the network downsamples four times), got "
                              f"{self.crop}")
        if not 0 < self.min_scale <= 1:
            raise ConfigError(f"train detector: min_scale must be in (0, 1], got {self.min_scale}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ConfigError(f"train detector: max_minutes must be > 0, got {self.max_minutes}")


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


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name}: torch sees no CUDA device here (torch {torch.__version__})")
    if name != "cpu" and not name.startswith("cuda"):
        raise ConfigError(f"--device {name!r}: expected auto, cpu or cuda[:N]")
    return name


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): linear warm-up, then cosine to 5 %."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * t)))


def sample_batch(pairs: list[PairArrays], rng: np.random.Generator, batch: int, crop: int, min_scale: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(sharp [B, 3, c, c], blur [B, 3, c, c])`` float32 in [0, 1]: ``batch`` pairs drawn with replacement, the
    same random window (side ``c = min(crop, smallest image side)``; with ``min_scale`` < 1, half of the windows
    ``c/u`` wide, ``u ~ U[min_scale, 1]``, shrunk to ``c`` with area interpolation) and flips in both images."""
    import cv2

    c = min(crop, min(min(p.sharp.shape[:2]) for p in pairs))
    s_out = np.empty((batch, 3, c, c), np.float32)
    b_out = np.empty((batch, 3, c, c), np.float32)
    for k in range(batch):
        p = pairs[int(rng.integers(len(pairs)))]
        h, w = p.sharp.shape[:2]
        u = float(rng.uniform(min_scale, 1.0)) if min_scale < 1.0 and rng.random() < 0.5 else 1.0
        win = min(h, w, int(round(c / u)))
        y, x = int(rng.integers(h - win + 1)), int(rng.integers(w - win + 1))
        flip_h, flip_v = bool(rng.random() < 0.5), bool(rng.random() < 0.5)
        for src, dst in ((p.sharp, s_out), (p.blur, b_out)):
            a = src[y:y + win, x:x + win]
            if win != c:
                a = cv2.resize(a, (c, c), interpolation=cv2.INTER_AREA)
            if flip_h:
                a = a[:, ::-1]
            if flip_v:
                a = a[::-1]
            dst[k] = a.transpose(2, 0, 1) / np.float32(255.0)
    return s_out, b_out


def pair_loss(s, b, cls_weight: float):
    """``(loss, ranking term, classification term)`` of sharp scores ``s [B]`` and blurred scores ``b [B]``."""
    import torch.nn.functional as F

    rank = F.softplus(b - s).mean()
    cls = 0.5 * (F.softplus(-s) + F.softplus(b)).mean()
    return rank + cls_weight * cls, rank, cls


def score_images(model, images: list[np.ndarray], device: str) -> np.ndarray:
    """Scores of whole ``[H, W, 3] uint8`` images, one at a time (eval mode, no gradients)."""
    import torch

    was = model.training
    model.eval()
    out = []
    with torch.no_grad():
        for img in images:
            t = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0)[None]
            out.append(float(model(t.to(device)).reshape(-1)[0]))
    model.train(was)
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


@dataclass
class TrainResult:
    """``model`` (best validation AUC weights, on the CPU), ``history`` (``{"step", "loss", "rank", "cls"}`` every
    ``log_every`` steps), ``validation`` (``{"step", ...figures}``), ``best`` (the best row), ``steps`` done,
    ``stopped`` (``steps`` | ``max_minutes``), ``seconds`` of training in this invocation, ``device``."""

    model: Any
    history: list[dict[str, float]]
    validation: list[dict[str, Any]]
    best: dict[str, Any]
    steps: int
    stopped: str
    seconds: float
    device: str
    config: dict[str, Any] = field(default_factory=dict)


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

    from ..progress import progress_counter
    from .model import SharpnessNet

    if not train:
        raise DataMissingError("train detector: no training pairs")
    if not val:
        raise DataMissingError("train detector: no validation pairs (give a val_fraction > 0)")
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(cfg.seed)
    model = SharpnessNet().to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    step = 0
    history: list[dict[str, float]] = []
    vals: list[dict[str, Any]] = []
    best: dict[str, Any] = {}
    best_state = None
    ckpt = Path(out) / CHECKPOINT if out is not None else None
    if resume and ckpt is not None and ckpt.is_file():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        if state["key"] != _checkpoint_key(cfg) or state["data_key"] != data_key:
            raise ConfigError(f"{ckpt}: made with other settings or data ({state['key']}, data {state['data_key']}) "
                              f"than this run ({_checkpoint_key(cfg)}, data {data_key}); use another --out or drop "
                              "--resume")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["np_rng"]
        torch.set_rng_state(state["torch_rng"])
        step, history, vals, best, best_state = (state["step"], state["history"], state["validation"], state["best"],
                                                 state["best_state"])
        log.info("resuming from %s at step %d", ckpt, step)

    def save() -> None:
        if ckpt is None:
            return
        state = {"key": _checkpoint_key(cfg), "data_key": data_key, "step": step, "model": model.state_dict(),
                 "optimizer": opt.state_dict(), "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                 "history": history, "validation": vals, "best": best, "best_state": best_state}
        with atomic_path(ckpt) as tmp:
            torch.save(state, tmp)

    def run_validation() -> None:
        nonlocal best, best_state
        v = {"step": step, **validate(model, val, device)}
        vals.append(v)
        log.info("step %d: validation AUC %.4f, pair accuracy %.1f %%", step, v["auc"], v["pair_accuracy"])
        if not best or v["auc"] >= best["auc"]:
            best = v
            best_state = {k: t.detach().to("cpu").clone() for k, t in model.state_dict().items()}

    t0 = time.monotonic()
    deadline = t0 + 60.0 * cfg.max_minutes if cfg.max_minutes else math.inf
    stopped = "steps"
    model.train()
    acc = np.zeros(3)
    n_acc = 0
    bar = progress_counter(cfg.steps, desc="train detector", unit="step", enabled=progress)
    bar.update(step)
    try:
        while step < cfg.steps:
            if time.monotonic() > deadline:
                stopped = "max_minutes"
                break
            for g in opt.param_groups:
                g["lr"] = learning_rate(cfg, step)
            s_np, b_np = sample_batch(train, rng, cfg.batch, cfg.crop, cfg.min_scale)
            x = torch.from_numpy(np.concatenate([s_np, b_np])).to(device)
            scores = model(x)
            loss, rank, cls = pair_loss(scores[:cfg.batch], scores[cfg.batch:], cfg.cls_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            acc += (loss.item(), rank.item(), cls.item())
            n_acc += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                m = acc / n_acc
                history.append({"step": step, "loss": m[0], "rank": m[1], "cls": m[2]})
                bar.set_postfix_str(f"loss {m[0]:.4f}")
                acc[:] = 0
                n_acc = 0
            if step % cfg.val_every == 0:
                run_validation()
            if step % cfg.checkpoint_every == 0:
                save()
            bar.update(1)
    finally:
        bar.close()
    if not vals or vals[-1]["step"] != step:
        run_validation()
    save()
    final = SharpnessNet()
    final.load_state_dict(best_state)
    return TrainResult(final.eval(), history, vals, best, step, stopped, time.monotonic() - t0, device,
                       asdict(cfg))


def plot_curves(result: TrainResult, path: str | Path) -> Path:
    """``path`` (PNG): the training loss (and its two terms) and the validation AUC / pair accuracy per step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    if result.history:
        st = [h["step"] for h in result.history]
        for k, lab in (("loss", "loss"), ("rank", "ranking term"), ("cls", "classification term")):
            ax[0].plot(st, [h[k] for h in result.history], label=lab, lw=1)
        ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].set_title("training loss")
    ax[0].legend()
    if result.validation:
        st = [v["step"] for v in result.validation]
        ax[1].plot(st, [v["auc"] for v in result.validation], "o-", label="AUC (unpaired)")
        ax[1].plot(st, [v["pair_accuracy"] / 100 for v in result.validation], "s-", label="pair accuracy")
        ax[1].plot(st, [v["balanced_accuracy"] for v in result.validation], "^-", label="best balanced accuracy")
    ax[1].set_xlabel("step")
    ax[1].set_title("validation (training sources' held-back frames)")
    ax[1].legend()
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return Path(path)
