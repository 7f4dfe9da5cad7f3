"""What every network trained here shares (the learned detector, :mod:`.train`, and the learned deblurrer,
:mod:`.deblur_train`): the device, the learning-rate schedule, the training loop with its periodic validation,
best-weights keeping, checkpoints and exact ``resume``, the loss / validation curves and the ONNX export with
its onnxruntime timing.

The loop (:func:`run_training`) owns the order of the random draws: the caller seeds torch and builds the model,
the optimiser and the numpy generator; each step draws its batch from that generator (``step_fn``), so a run is
reproducible on one device and thread count, and a run resumed from ``checkpoint.pt`` (which holds the weights,
the optimiser, both generators' states, the history and the best weights) continues exactly as an uninterrupted
one.
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError
from ..io import atomic_path

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
"""File name of a training run's checkpoint inside its output folder."""


@dataclass
class LoopConfig:
    """The optimisation settings every network trained here has (each network's config adds its own and may set
    other defaults). ``steps``: optimiser steps in all (a resumed run continues to it); ``batch``: items per step;
    ``crop``: square crop side, pixels; ``lr``: peak AdamW learning rate (linear warm-up over ``warmup`` steps,
    cosine decay to 5 % of it at ``steps``: :func:`warmup_cosine`); ``weight_decay``: AdamW's; ``val_every`` /
    ``checkpoint_every`` / ``log_every``: steps; ``max_minutes``: stop the loop after this much wall time of this
    invocation (None: no limit); ``seed``: torch's (initial weights) and the batch generator's; ``device``: auto |
    cpu | cuda[:N]; ``threads``: torch CPU threads (None: torch's default)."""

    steps: int = 2000
    batch: int = 8
    crop: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 50
    val_every: int = 250
    checkpoint_every: int = 250
    max_minutes: float | None = None
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    log_every: int = 10

    command = "train"
    """The command named in error messages (``train detector``, ``train deblur``)."""
    positive = ()
    """The subclass's own integer settings that must be ≥ 1 too."""

    def __post_init__(self) -> None:
        for k in ("steps", "batch", "crop", "val_every", "checkpoint_every", "log_every", *self.positive):
            if int(getattr(self, k)) < 1:
                raise ConfigError(f"{self.command}: {k} must be >= 1, got {getattr(self, k)}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ConfigError(f"{self.command}: max_minutes must be > 0, got {self.max_minutes}")


def resolve_device(name: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; ``cpu`` / ``cuda[:N]`` checked."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name}: torch sees no CUDA device here (torch {torch.__version__})")
    if name != "cpu" and not name.startswith("cuda"):
        raise ConfigError(f"--device {name!r}: expected auto, cpu or cuda[:N]")
    return name


def prepare_training(cfg: LoopConfig, build: Callable[[], Any]):
    """The start every run shares: ``(device, model, optimiser, batch generator)`` — the device resolved, torch's
    CPU threads set (``cfg.threads``), torch seeded (``cfg.seed``) before ``build()`` makes the initial weights,
    AdamW (``cfg.lr``, ``cfg.weight_decay``) and the numpy generator the batches are drawn from (``cfg.seed``)."""
    import torch

    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(cfg.seed)
    model = build().to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    return device, model, opt, np.random.default_rng(cfg.seed)


def with_weights(net, state: dict[str, Any]):
    """``net`` with the weights ``state`` loaded, in evaluation mode (a run's best weights, for export)."""
    net.load_state_dict(state)
    return net.eval()


def draw_window(rng: np.random.Generator, h: int, w: int, win: int) -> tuple[int, int, bool, bool]:
    """A random square window of side ``win`` in an ``h × w`` image and two flips: ``(y, x, flip_h, flip_v)``,
    drawn from ``rng`` in that order (the order a run's reproducibility rests on)."""
    y, x = int(rng.integers(h - win + 1)), int(rng.integers(w - win + 1))
    return y, x, bool(rng.random() < 0.5), bool(rng.random() < 0.5)


def window_chw(img: np.ndarray, window: tuple[int, int, bool, bool], win: int, size: int | None = None) -> np.ndarray:
    """``[3, s, s]`` float32 in [0, 1] from an ``[H, W, 3] uint8`` image: the window of :func:`draw_window`, shrunk to
    ``size`` with area interpolation when given and different from ``win``, then flipped."""
    y, x, flip_h, flip_v = window
    a = img[y:y + win, x:x + win]
    if size is not None and size != win:
        import cv2

        a = cv2.resize(a, (size, size), interpolation=cv2.INTER_AREA)
    if flip_h:
        a = a[:, ::-1]
    if flip_v:
        a = a[::-1]
    return a.transpose(2, 0, 1) / np.float32(255.0)


def image_tensor(img: np.ndarray, device: str):
    """``[1, 3, H, W]`` float32 in [0, 1] on ``device`` from an ``[H, W, 3] uint8`` image (a whole-image input)."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0)[None].to(device)


@contextmanager
def evaluating(model):
    """``model`` in evaluation mode without gradients for the block, its training mode restored after."""
    import torch

    was = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield model
    finally:
        model.train(was)


def warmup_cosine(lr: float, warmup: int, steps: int, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): linear warm-up to ``lr`` over ``warmup`` steps, then
    cosine decay to 5 % of it at ``steps``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, steps - warmup))
    return lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * t)))


@dataclass
class TrainResult:
    """What a training run hands back: ``model`` (the best validation row's weights, on the CPU, eval mode),
    ``history`` (``{"step", loss terms...}`` every ``log_every`` steps), ``validation`` (``{"step", figures...}``),
    ``best`` (the best row), ``steps`` done, ``stopped`` (``steps`` | ``max_minutes`` | ``checkpoint``: re-exported
    from one), ``seconds`` of training in this invocation, ``device``, ``config`` (the settings)."""

    model: Any
    history: list[dict[str, float]]
    validation: list[dict[str, Any]]
    best: dict[str, Any]
    steps: int
    stopped: str
    seconds: float
    device: str
    config: dict[str, Any] = field(default_factory=dict)


def run_training(model, opt, rng: np.random.Generator, *, steps: int, lr_at: Callable[[int], float],
                 step_fn: Callable[[Any, np.random.Generator], dict[str, Any]],
                 validate_fn: Callable[[Any], dict[str, Any]], metric: str, describe: Callable[[dict], str],
                 key: dict[str, Any], data_key: str, out: str | Path | None, resume: bool, progress: bool, desc: str,
                 log_every: int, val_every: int, checkpoint_every: int, max_minutes: float | None,
                 finish: Callable[[dict[str, Any]], Any], device: str, config: dict[str, Any]) -> TrainResult:
    """Train ``model`` with ``opt`` to ``steps`` optimiser steps.

    step_fn(model, rng) -> ``{"loss": tensor, other terms...}`` (the batch drawn from ``rng``; ``loss`` is
    back-propagated, every term averaged into the history); validate_fn(model) -> figures (higher ``metric`` is
    better: those weights are kept); describe(row) -> the log line of a validation row. key: the settings a resumed
    run must share with the checkpoint; data_key: an identifier of the training data (the manifest digest) it must
    match. ``out``: where ``checkpoint.pt`` goes (None: none); ``resume``: continue from it. finish(best state
    dict) -> the returned model (a fresh network on the CPU with those weights); device, config: recorded."""
    import torch

    from ..progress import progress_counter

    step = 0
    history: list[dict[str, float]] = []
    vals: list[dict[str, Any]] = []
    best: dict[str, Any] = {}
    best_state = None
    acc: dict[str, float] = {}  # loss terms summed since the last history row (checkpointed: resume is exact)
    n_acc = 0
    ckpt = Path(out) / CHECKPOINT if out is not None else None
    if resume and ckpt is not None and ckpt.is_file():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        if state["key"] != key or state["data_key"] != data_key:
            raise ConfigError(f"{ckpt}: made with other settings or data ({state['key']}, data {state['data_key']}) "
                              f"than this run ({key}, data {data_key}); use another --out or drop --resume")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["np_rng"]
        torch.set_rng_state(state["torch_rng"])
        step, history, vals, best, best_state = (state["step"], state["history"], state["validation"], state["best"],
                                                 state["best_state"])
        acc, n_acc = dict(state.get("acc", {})), int(state.get("n_acc", 0))
        log.info("resuming from %s at step %d", ckpt, step)

    def save() -> None:
        if ckpt is None:
            return
        state = {"key": key, "data_key": data_key, "step": step, "model": model.state_dict(),
                 "optimizer": opt.state_dict(), "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                 "history": history, "validation": vals, "best": best, "best_state": best_state, "acc": acc,
                 "n_acc": n_acc}
        with atomic_path(ckpt) as tmp:
            torch.save(state, tmp)

    def run_validation() -> None:
        nonlocal best, best_state
        v = {"step": step, **validate_fn(model)}
        vals.append(v)
        log.info("step %d: %s", step, describe(v))
        if not best or v[metric] >= best[metric]:
            best = v
            best_state = {k: t.detach().to("cpu").clone() for k, t in model.state_dict().items()}

    t0 = time.monotonic()
    deadline = t0 + 60.0 * max_minutes if max_minutes else math.inf
    stopped = "steps"
    model.train()
    bar = progress_counter(steps, desc=desc, unit="step", enabled=progress)
    bar.update(step)
    try:
        while step < steps:
            if time.monotonic() > deadline:
                stopped = "max_minutes"
                break
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            terms = step_fn(model, rng)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            opt.step()
            step += 1
            for k, t in terms.items():
                acc[k] = acc.get(k, 0.0) + float(t.item())
            n_acc += 1
            if step % log_every == 0 or step == steps:
                history.append({"step": step, **{k: v / n_acc for k, v in acc.items()}})
                bar.set_postfix_str(f"loss {acc['loss'] / n_acc:.4f}")
                acc = {}
                n_acc = 0
            if step % val_every == 0:
                run_validation()
            if step % checkpoint_every == 0:
                save()
            bar.update(1)
    finally:
        bar.close()
    if not vals or vals[-1]["step"] != step:
        run_validation()
    save()
    return TrainResult(finish(best_state), history, vals, best, step, stopped, time.monotonic() - t0, device, config)


def plot_curves(history: list[dict[str, float]], validation: list[dict[str, Any]], path: str | Path,
                loss_terms: list[tuple[str, str]], val_series: list[tuple[str, str, float]],
                val_title: str, log_loss: bool = True) -> Path:
    """``path`` (PNG): the training loss terms (``(key, label)``) per step on the left, the validation series
    (``(key, label, scale)``: the figure times ``scale``) per step on the right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    if history:
        st = [h["step"] for h in history]
        for k, lab in loss_terms:
            ax[0].plot(st, [h[k] for h in history], label=lab, lw=1)
        if log_loss:
            ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].set_title("training loss")
    ax[0].legend()
    if validation:
        st = [v["step"] for v in validation]
        for (k, lab, scale), mark in zip(val_series, ("o-", "s-", "^-", "d-", "v-")):
            ax[1].plot(st, [v[k] * scale for v in validation], mark, label=lab)
    ax[1].set_xlabel("step")
    ax[1].set_title(val_title)
    ax[1].legend()
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return Path(path)


def export_onnx(model, path: str | Path, example, input_name: str, output_name: str, output_axes: dict[int, str],
                opset: int = 17) -> None:
    """Write ``model`` (put in eval mode on the CPU) as ONNX, atomically, with the TorchScript exporter (no
    onnxscript needed): input ``input_name`` with height and width (axes 2, 3) dynamic, output ``output_name``
    with ``output_axes`` dynamic; ``example``: an input tensor to trace with."""
    import warnings

    import torch

    model = model.eval().to("cpu")
    axes = {input_name: {2: "height", 3: "width"}}
    if output_axes:
        axes[output_name] = dict(output_axes)
    with atomic_path(path) as tmp, torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter is deprecated, still exact
        torch.onnx.export(model, example, str(tmp), input_names=[input_name], output_names=[output_name],
                          dynamic_axes=axes, opset_version=opset, dynamo=False)


def time_session(sess, input_name: str, size: tuple[int, int], calls: int) -> float:
    """Median milliseconds of ``calls`` runs of an onnxruntime session on one ``size`` (w, h) ``[1, 3, h, w]``
    float32 frame (after two untimed warm-up runs)."""
    x = np.random.default_rng(0).random((1, 3, size[1], size[0]), dtype=np.float32)
    for _ in range(2):
        sess.run(None, {input_name: x})
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        sess.run(None, {input_name: x})
        ts.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(ts))


def machine() -> str:
    """The processor and CPU count, as sidecars record it beside their timing."""
    import os
    import platform

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"


def jsonable(v: Any) -> Any:
    """``v`` with numpy / torch scalars turned into Python numbers (for a JSON sidecar)."""
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if hasattr(v, "item"):
        return v.item()
    return v


def torch_version() -> str:
    import torch

    return torch.__version__


def export_checked(model, path: str | Path, export: Callable[[Any, Path], None],
                   parity: Callable[[Any, Path], float], tolerance: float, what: str) -> float:
    """``export(model, path)``, then ``parity(model, path)`` (the largest |onnxruntime − torch| difference on check
    inputs); a :class:`DataFormatError` naming the file when it exceeds ``tolerance``. Returns the difference."""
    from ..errors import DataFormatError

    export(model, Path(path))
    diff = parity(model, Path(path))
    if not diff <= tolerance:
        raise DataFormatError(path, f"onnxruntime {what} differ from torch's by {diff:.3g}",
                              expected=f"at most {tolerance:g}")
    return diff


def onnx_timing(open_session: Callable[[int], Any], input_name: str, size: tuple[int, int], calls: int
                ) -> dict[str, Any]:
    """The sidecar's timing block: median milliseconds per ``size`` (w, h) frame through onnxruntime with 1 and 2
    intra-op threads (``open_session(threads)`` -> a session), the statistic and the machine."""
    return {"size": list(size), "calls": calls, "statistic": "median",
            "ms_1_thread": time_session(open_session(1), input_name, size, calls),
            "ms_2_threads": time_session(open_session(2), input_name, size, calls), "machine": machine()}


def training_record(manifest: dict[str, Any], res: TrainResult, pairs: dict[str, int], command: str,
                    **extra: Any) -> dict[str, Any]:
    """The sidecar's ``training`` and ``validation`` blocks of a run on the data of ``manifest`` (its ``digest``
    set): the sets (digests of inputs and outputs), the held-out rule, the settings and recipe, ``extra`` (e.g.
    the target), the configuration, steps, why it stopped, seconds, device, commit, versions, pair counts."""
    sets = [{k: s[k] for k in ("name", "split", "source", "frames", "stride", "seed", "pairs", "inputs_sha256",
                               "files_sha256")} for s in manifest["sets"]]
    return {"training": {"data": {"sets": sets, "digest": manifest["digest"], "held_out": manifest["held_out"],
                                  "settings": manifest["data"], "recipe": manifest["recipe"]},
                         **extra, "config": res.config, "steps": res.steps, "stopped": res.stopped,
                         "seconds": round(res.seconds, 1), "device": res.device, "commit": manifest["commit"],
                         "blurbench": manifest["blurbench"], "torch": torch_version(), "pairs": pairs,
                         "command": command},
            "validation": {"best": jsonable(res.best), "rows": [jsonable(v) for v in res.validation]}}
