"""``blurbench bench deblur``: how much each deblurrer restores held-out blurred frames, and whether tracking on its
output is more accurate — the paper's 3D-consistency experiment (a benchmark, not a test).

Methods (:func:`bench_methods`): ``none`` (the blurred input itself), ``wiener`` and ``richardson_lucy`` (non-blind,
given the **oracle** blur field of each frame: its ground-truth exposure start / end poses and depth through
:func:`blurbench.slam.deblur_apply.oracle_field` — information no real camera has, so their figures are an upper
bound), and every model given as ``NAME=FILE`` (run through the registered ``learned`` deblurrer when it exists,
else ``onnx``; default without models: the registered ``learned`` with its shipped model, when registered). Every
method sees the same frames at the evaluation size (default 320×240: colour area-resized in linear light, depth
without mixing invalid pixels, as the tracker does), and its output is quantised to 8-bit sRGB as a file would be.

(a) Quality against the mid-exposure ground truth (PSNR, SSIM, ST-LPIPS of :mod:`blurbench.evaluation.images`) on
    held-out blurred frames:

    - ``kitchen``: the SLAM kitchen suite's frames (7-Scenes redkitchen 130–439 at stride 3, bursts of long
      exposures, noise; :func:`blurbench.slam.bench.make_input`, the same synthesis and cache folder as
      ``bench slam``), one input per seed; only frames whose recorded mean blur path (``manifest.json``, scaled to
      the evaluation size) is at least ``min_blur_px`` — the bursts, not the 8 ms floor exposures;
    - ``gopro``: the real GoPro pair(s) (``blur/`` vs ``sharp/``; the sharp frame is the GoPro dataset's
      mid-exposure frame), resized to the evaluation width; no poses, so the non-blind methods are not applicable;
    - ``demo``: the demo scene on frames ``demo_frames`` (30 Hz indices along the whole path; default the last
      third, which the learned deblurrer's training leaves out), synthesized with the SLAM demo input's blur and
      sensor model at stride 3, the same blur-path rule.

    Per seed the mean over the frames; over seeds mean ± spread. Time per frame per method at the evaluation size
    (median; the oracle field's own time apart).

(b) 3D consistency: chained frame-to-frame RGB-D odometry (:func:`blurbench.slam.tracking.chain_odometry`) with the
    default tracker and an RGB-weighted one (depth weight 0.05: photometric-dominant, so blur matters), and
    OpenCV's RGB-D odometry (``trackers`` picks among the three), on every frame of the blurred kitchen input vs the same frames deblurred by each method;
    ATE RMSE after SE(3) alignment against the mid-exposure poses (and after Sim(3), beside it: the 7-Scenes depth
    and ground truth differ in scale by a few per cent, see ``bench slam``). Each method against ``none`` and each
    model against each other model: difference of the means, the paired per-seed differences and whether the
    difference is beyond the sum of the spreads (:func:`blurbench.slam.bench.compare`, the one rule).

Each (input, seed, method) result is kept in ``work/deblur-runs/<source>/s<seed>/<method>.json`` under a content
key (input manifest, method and options, the model's SHA-256, size, blurbench version), so an interrupted or
extended benchmark (one more ``--model``) computes only what is new. Artefacts: ``reports/bench/deblur.json`` (environment: machine, threads, versions, commit; :mod:`blurbench.artifacts`),
``deblur.md`` (the tables) and ``deblur.png`` beside it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError, DataMissingError

log = logging.getLogger(__name__)

BASE_METHODS = ("none", "wiener", "richardson_lucy")
ORACLE_SHARP = "sharp (oracle)"
"""A pseudo-method: the mid-exposure ground truth itself (``sharp/``, noise-free) in place of a deblurrer's output,
so the odometry rows show the headroom, what perfect deblurring (and denoising) could gain. Not scored for quality
(it is the reference)."""
TRACKERS = {"default": {}, "rgb-weighted": {"depth_weight": 0.05}}
"""The project's tracker with its defaults and photometric-dominant (``bench slam``'s ``rgb-weighted`` rows)."""
TRACKER_ROWS = (*TRACKERS, "opencv")
"""Every odometry row: the two trackers and OpenCV's RGB-D odometry."""
QUALITY_FIGURES = ("psnr_db", "ssim", "st_lpips")
ATE_FIGURES = ("ate_rmse_m", "ate_sim3_rmse_m")
DEMO_FPS = 30.0
DEMO_STRIDE = 3
INFERENCE_TARGET_MS = 150.0


@dataclass(frozen=True)
class BenchMethod:
    """One row: ``name`` (as reported), ``key`` (registry name), ``options`` (its keyword arguments), ``model``
    (file, for models), ``needs_field`` (non-blind: given the oracle field)."""

    name: str
    key: str
    options: dict[str, Any] = field(default_factory=dict)
    model: str | None = None
    needs_field: bool = False


def _sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def bench_methods(models: dict[str, str] | None = None, base: tuple[str, ...] = BASE_METHODS,
                  device: str = "cpu") -> list[BenchMethod]:
    """The rows: ``base`` methods, then one per model ``{name: file}`` (through ``learned`` when registered, else
    ``onnx``; ``multiple_of=16`` unless a ``learned`` sidecar beside the model states its own); ``models`` None: the
    registered ``learned`` (its default model) if any."""
    from .deblur import DEBLURRERS
    from .deblur_apply import deblurrer_kwargs, needs_field

    out = []
    for name in base:
        key, opts = deblurrer_kwargs(name, device=device)
        out.append(BenchMethod(name, key, opts, None, needs_field(key)))
    out.append(BenchMethod(ORACLE_SHARP, "ground_truth"))
    if models is None:
        if "learned" in DEBLURRERS:
            from . import deblur

            key, opts = deblurrer_kwargs("learned", device=device)
            shipped = getattr(deblur, "LEARNED_MODEL_FILE", None)  # recorded (SHA-256) when the file is there
            out.append(BenchMethod("learned", key, opts, str(shipped) if shipped and Path(shipped).is_file() else None,
                                   needs_field(key)))
        return out
    runner = "learned" if "learned" in DEBLURRERS else "onnx"
    for name, path in models.items():
        if name in {m.name for m in out}:
            raise ConfigError(f"--model {name}=...: the name {name!r} is taken (methods: {', '.join(m.name for m in out)})")
        if not Path(path).is_file():
            raise DataMissingError(f"--model {name}={path}: no such file")
        # reflect-padding to a multiple of 16 (cropped back) lets any U-Net take any frame size; a sidecar beside a
        # model for `learned` states its own
        pad = None if runner == "learned" and Path(path).with_suffix(".json").is_file() else {"multiple_of": 16}
        key, opts = deblurrer_kwargs(runner, path, pad, device)
        out.append(BenchMethod(name, key, opts, str(path), needs_field(key)))
    return out


def parse_models(items: list[str] | None) -> dict[str, str] | None:
    """``["mid=a.onnx", "random=b.onnx"]`` -> ``{"mid": "a.onnx", ...}`` (None when no item)."""
    if not items:
        return None
    out: dict[str, str] = {}
    for it in items:
        name, sep, path = it.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise ConfigError(f"--model expects NAME=FILE, got {it!r}")
        if name.strip() in out:
            raise ConfigError(f"--model {name.strip()} given twice")
        out[name.strip()] = path.strip()
    return out


def parse_range(text: str | None) -> tuple[int, int] | None:
    """``"A:B"`` -> ``(A, B)`` (frame indices, B exclusive)."""
    if text is None:
        return None
    a, sep, b = str(text).partition(":")
    try:
        r = (int(a), int(b))
    except ValueError:
        raise ConfigError(f"--demo-frames expects A:B (frame indices, B exclusive), got {text!r}") from None
    if not sep or r[0] < 0 or r[1] <= r[0]:
        raise ConfigError(f"--demo-frames expects A:B with 0 <= A < B, got {text!r}")
    return r


# ----------------------------------------------------------------------------------------------------------------
# frames at the evaluation size


def _resize_linear(img: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    return img if img.shape[:2] == (height, width) else cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def _gt_u8(frame: Any, width: int, height: int) -> np.ndarray | None:
    from ..color import linear_to_srgb8, srgb8_to_linear

    s = frame.sharp()
    return None if s is None else linear_to_srgb8(_resize_linear(srgb8_to_linear(s), width, height))


def _manifest_frames(root: Path | None) -> dict[float, dict[str, Any]]:
    if root is None or not (Path(root) / "manifest.json").is_file():
        return {}
    m = json.loads((Path(root) / "manifest.json").read_text())
    return {round(float(f["timestamp_s"]), 6): f for f in m.get("frames", [])}


def run_methods(frames: list[dict[str, Any]], methods: list[BenchMethod], fields: bool,
                progress: Callable[[str], None] | None = None, what: str = "") -> dict[str, Any]:
    """Every method on every frame. ``frames``: ``{"rgb" [h, w, 3] linear, "frame", "depth", "n_samples"}``;
    ``fields``: give the non-blind methods the oracle field (else they are skipped). Returns ``{"outputs": {method:
    [u8 frames]}, "ms": {method: [ms per frame]}, "field_ms": [...], "skipped": {method: reason}}``."""
    from ..color import linear_to_srgb8
    from ..progress import progress_counter
    from .deblur_apply import cached_deblurrer, oracle_field

    outputs: dict[str, list[np.ndarray]] = {m.name: [] for m in methods}
    ms: dict[str, list[float]] = {m.name: [] for m in methods}
    field_ms: list[float] = []
    skipped = {m.name: "non-blind: no exposure poses for a blur field" for m in methods
               if m.needs_field and not fields}
    run = [m for m in methods if m.name not in skipped]
    bar = progress_counter(len(frames), desc=f"deblur {what}".strip(), unit="frame", enabled=progress is not None)
    for fr in frames:
        h, w = fr["rgb"].shape[:2]
        fld = None
        if fields and any(m.needs_field for m in run):
            t0 = time.perf_counter()
            fld = oracle_field(fr["frame"], fr.get("n_samples"), w, h, depth_m=fr["depth"])
            field_ms.append(1000 * (time.perf_counter() - t0))
        for m in run:
            if m.key == "ground_truth":  # ORACLE_SHARP: the reference itself
                outputs[m.name].append(fr["gt"])
                ms[m.name].append(0.0)
                continue
            d = cached_deblurrer(m.key, m.options)
            t0 = time.perf_counter()
            y = d.deblur(fr["rgb"], fld if m.needs_field else None, None)
            ms[m.name].append(1000 * (time.perf_counter() - t0))
            outputs[m.name].append(linear_to_srgb8(np.clip(y, 0.0, 1.0)))
        bar.update(1)
    bar.close()
    for name in skipped:
        outputs.pop(name)
        ms.pop(name)
    return {"outputs": outputs, "ms": ms, "field_ms": field_ms, "skipped": skipped}


def frame_quality(pred_u8: np.ndarray, gt_u8: np.ndarray, st_lpips: bool) -> dict[str, float | None]:
    """PSNR (dB), SSIM and (optionally) ST-LPIPS of one output against its ground truth (8-bit sRGB)."""
    from ..evaluation.images import evaluate_pair

    r = evaluate_pair(pred_u8, gt_u8, compute_lpips=False, compute_st_lpips=st_lpips)
    return {"psnr_db": r["psnr_db"], "ssim": r["ssim"], "st_lpips": r.get("st_lpips")}


def _mean_quality(outputs: dict[str, list[np.ndarray]], gts: list[np.ndarray], idx: list[int], st: bool
                  ) -> dict[str, dict[str, float | None]]:
    out = {}
    for name, imgs in outputs.items():
        per = [frame_quality(imgs[i], gts[i], st) for i in idx]
        out[name] = {f: (float(np.mean([p[f] for p in per])) if per and all(p[f] is not None and
                                                                            math.isfinite(p[f]) for p in per)
                         else None) for f in QUALITY_FIGURES}
    return out


def load_sequence_frames(seq: Any, width: int, height: int, with_gt: bool = True) -> list[dict[str, Any]]:
    """The frames of ``seq`` at ``width × height``: linear colour, depth, intrinsics, ground truth (8-bit sRGB), the
    synthesis' sub-frame count and mean blur path (pixels at this size) from ``manifest.json``."""
    from .tracking import frame_arrays

    man = _manifest_frames(Path(seq.root) if seq.root else None)
    scale = width / seq.intrinsics.width
    frames = []
    for f in seq:
        rgb, d, K = frame_arrays(f, width, height)
        rec = man.get(round(f.timestamp_s, 6), {})
        frames.append({"frame": f, "rgb": rgb, "depth": d, "K": K, "gt": _gt_u8(f, width, height) if with_gt else None,
                       "n_samples": rec.get("subframes"),
                       "blur_px": None if rec.get("blur_path_mean_px") is None else rec["blur_path_mean_px"] * scale})
    return frames


def _view(seq: Any, frames: list[dict[str, Any]], images: list[np.ndarray]):
    """``seq`` with every frame's colour replaced by ``images`` (8-bit sRGB at the evaluation size)."""
    from ..color import srgb8_to_linear

    view = seq.subset(0, None)
    view.frames = [dataclasses.replace(fr["frame"], rgb_loader=(lambda u=u: u), linear_loader=(
        lambda u=u: srgb8_to_linear(u))) for fr, u in zip(frames, images)]
    return view


def odometry(seq: Any, view: Any, width: int, height: int, trackers: tuple[str, ...] = TRACKER_ROWS,
             device: str = "cpu") -> dict[str, dict[str, float]]:
    """ATE figures (:func:`blurbench.slam.bench._ate_both`: SE(3) and Sim(3), against ``seq``'s mid-exposure ground
    truth) of each of ``trackers`` (names of :data:`TRACKERS` on torch ``device``, and ``opencv``) chained over
    ``view``."""
    from .bench import _ate_both
    from .config import TrackingConfig
    from .tracking import chain_odometry

    out = {}
    for name in trackers:
        stats: dict[str, Any] = {}
        if name == "opencv":
            from .baseline import opencv_rgbd_odometry

            ts, T = opencv_rgbd_odometry(view, width=width, height=height, stats=stats)
        else:
            ts, T = chain_odometry(view, TrackingConfig(**TRACKERS[name]), width=width, height=height, device=device,
                                   stats=stats)
        out[name] = {**_ate_both(seq, ts, T), "failures": stats.get("failures"),
                     "ms_per_frame": 1000 * stats.get("seconds_per_frame", math.nan)}
    return out


def check_trackers(trackers: tuple[str, ...]) -> tuple[str, ...]:
    bad = [t for t in trackers if t not in TRACKER_ROWS]
    if bad or not trackers:
        raise ConfigError(f"unknown tracker(s) {', '.join(bad) or '(none given)'}; choose from {', '.join(TRACKER_ROWS)}")
    return tuple(trackers)


# ----------------------------------------------------------------------------------------------------------------
# inputs


def demo_default_range() -> tuple[int, int]:
    """The last third of the demo path at 30 Hz (frame indices, end exclusive)."""
    from ..datasets import open_sequence

    n = len(open_sequence("demo", num_frames=None, fps=DEMO_FPS))
    return (2 * n) // 3, n


def make_demo_input(seed: int, frames: tuple[int, int], work: Path, width: int, height: int,
                    max_frames: int | None = None) -> Path:
    """The demo frames ``frames`` (30 Hz indices) blurred as the SLAM demo input is
    (:func:`blurbench.slam.inputs.demo_synth_config`), every third one an output frame; made once under ``work``."""
    from ..datasets import open_sequence
    from ..synth import synthesize
    from .inputs import DemoInput, demo_synth_config

    a, b = frames
    n_out = len(range(a, b, DEMO_STRIDE)) if max_frames is None else min(len(range(a, b, DEMO_STRIDE)), max_frames)
    out = work / "inputs" / f"deblur-demo-{width}x{height}-s{seed}-{a}-{b}-{n_out}"
    if not (out / "manifest.json").is_file():
        seq = open_sequence("demo", width=width, height=height, num_frames=b, fps=DEMO_FPS)
        cfg = dataclasses.replace(demo_synth_config(DemoInput(frames=n_out, seed=seed)), start=a, max_frames=n_out,
                                  stride=DEMO_STRIDE, workers=1)
        synthesize(seq, cfg, out, resume=out.exists(), progress=False)
    return out


def gopro_frames(folder: Path, width: int) -> list[dict[str, Any]]:
    """The GoPro pairs (``blur/NAME`` with ``sharp/NAME``) at ``width`` (height in proportion, even)."""
    from ..color import linear_to_srgb8, srgb8_to_linear
    from ..io import list_images, read_rgb

    blur_dir, sharp_dir = folder / "blur", folder / "sharp"
    if not blur_dir.is_dir() or not sharp_dir.is_dir():
        raise DataMissingError(f"{folder}: expected blur/ and sharp/ folders of GoPro pairs")
    out = []
    for p in list_images(blur_dir):
        q = sharp_dir / p.name
        if not q.is_file():
            log.warning("gopro: %s has no sharp partner %s; skipped", p, q)
            continue
        b, s = srgb8_to_linear(read_rgb(p)), srgb8_to_linear(read_rgb(q))
        h = int(round(b.shape[0] * width / b.shape[1] / 2)) * 2
        out.append({"frame": None, "name": p.name, "rgb": _resize_linear(b, width, h), "depth": None,
                    "gt": linear_to_srgb8(_resize_linear(s, width, h)), "blur_px": None})
    if not out:
        raise DataMissingError(f"{folder}: no blur/sharp pairs with the same file name")
    return out


# ----------------------------------------------------------------------------------------------------------------
# the benchmark


def _summaries(per_seed: dict[int, dict[str, dict[str, Any]]], figures: tuple[str, ...]) -> dict[str, Any]:
    """``{row: {figure: summarize over seeds}}`` from ``{seed: {row: {figure: value}}}``."""
    from .bench import summarize

    rows = list(dict.fromkeys(r for _, by in sorted(per_seed.items()) for r in by))
    return {r: {f: summarize([per_seed[s].get(r, {}).get(f) for s in sorted(per_seed)]) for f in figures}
            for r in rows}


def _paired(per_seed, a: str, b: str, fig: str) -> list[tuple[float, float]]:
    return [(by[a][fig], by[b][fig]) for _, by in sorted(per_seed.items())
            if a in by and b in by and by[a].get(fig) is not None and by[b].get(fig) is not None]


def _file_sha(path: Path) -> str | None:
    return _sha256(path) if path.is_file() else None


def _run_key(seq_path: Path, m: BenchMethod, width: int, height: int, extra: dict[str, Any]) -> str:
    """Content key of one (input, method) result: the input's manifest, the method (its model's SHA-256), the size
    and what else changes the figures (``extra``), and blurbench's version."""
    from .. import __version__

    payload = {"input": str(Path(seq_path).resolve()), "manifest": _file_sha(Path(seq_path) / "manifest.json"),
               "method": dataclasses.asdict(m), "model": _sha256(m.model) if m.model else None,
               "size": [width, height], "version": __version__, **extra}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _source_results(source: str, seed: int, seq_path: Path, methods: list[BenchMethod], work: Path, width: int,
                    height: int, min_blur_px: float, st_ok: bool, trackers: tuple[str, ...], device: str,
                    say: Callable[[str], None], progress: Callable[[str], None] | None) -> dict[str, dict[str, Any]]:
    """Every method's result on one input: ``{method: {"quality": {figure: mean} | None, "frames", "ms",
    "field_ms", "odometry": {tracker: figures}}}`` (``{"skipped": reason}`` for a non-blind method without poses).
    Each result is kept in ``work/deblur-runs/<source>/s<seed>/<method>.json`` under its content key, so a rerun
    computes only what changed or is missing."""
    from ..datasets import open_sequence
    from ..io import write_json_atomic

    extra = {"min_blur_px": min_blur_px, "st_lpips": st_ok, "trackers": list(trackers) if trackers else []}
    run_dir = work / "deblur-runs" / source / f"s{seed}"
    results: dict[str, dict[str, Any]] = {}
    pending = []
    for m in methods:
        key = _run_key(seq_path, m, width, height, extra)
        f = run_dir / f"{m.name.replace('/', '_').replace(' ', '_')}.json"
        if f.is_file() and json.loads(f.read_text()).get("key") == key:
            results[m.name] = json.loads(f.read_text())["result"]
            say(f"[{source}] seed {seed}: {m.name}: done before (reused)")
        else:
            pending.append((m, f, key))
    if pending:
        seq = open_sequence(str(seq_path))
        frames = load_sequence_frames(seq, width, height)
        if any(fr["gt"] is None for fr in frames):
            raise DataMissingError(f"{seq_path}: frames without sharp/ ground truth (a blurbench synthesize output "
                                   "has it)")
        fields = all(fr["frame"].T_wc_exposure_start is not None and fr["depth"] is not None for fr in frames)
        say(f"[{source}] seed {seed}: {len(frames)} frames x {len(pending)} methods")
        r = run_methods(frames, [m for m, _, _ in pending], fields=fields, progress=progress, what=f"{source} s{seed}")
        idx = [i for i, fr in enumerate(frames) if fr["blur_px"] is not None and fr["blur_px"] >= min_blur_px]
        gts = [fr["gt"] for fr in frames]
        for m, f, key in pending:
            if m.name in r["skipped"]:
                res: dict[str, Any] = {"skipped": r["skipped"][m.name]}
            else:
                res = {"quality": _mean_quality({m.name: r["outputs"][m.name]}, gts, idx, st_ok)[m.name]
                       if idx and m.name != ORACLE_SHARP else None, "frames": len(idx), "ms": r["ms"][m.name],
                       "field_ms": r["field_ms"] if m.needs_field else [], "odometry": {}}
                if trackers:
                    say(f"[{source}] seed {seed}: odometry on {m.name}")
                    res["odometry"] = odometry(seq, _view(seq, frames, r["outputs"][m.name]), width, height, trackers,
                                               device)
            write_json_atomic(f, {"key": key, "result": res})
            results[m.name] = res
    return {m.name: results[m.name] for m in methods}


def bench_deblur(models: dict[str, str] | None = None, seeds: int = 3, shared_data: str | Path | None = None,
                 work: str | Path | None = None, kitchen_frames: int | None = None,
                 kitchen_inputs: list[str | Path] | None = None, demo_frames: tuple[int, int] | None = None,
                 demo: bool = True, demo_max_frames: int | None = None, gopro: bool = True,
                 trackers: tuple[str, ...] = TRACKER_ROWS, min_blur_px: float = 1.0, width: int = 320,
                 height: int = 240, st_lpips: bool = True, threads: int | None = 2, device: str = "cpu",
                 out_dir: str | Path | None = None, write: bool = True,
                 progress: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Run the benchmark (module docstring); returns the payload and, with ``write``, writes ``deblur.json`` (with
    the environment), ``deblur.md`` and ``deblur.png`` into ``out_dir`` (default ``reports/bench``).

    ``kitchen_inputs``: synthesized sequences to use instead of the kitchen suite's (one per seed; a test's tiny
    inputs); ``kitchen_frames``: the suite's output frames (default 103); ``demo_frames``: ``(A, B)`` 30 Hz demo
    indices (default: the last third), ``demo_max_frames`` at most that many demo output frames; ``trackers``: the
    odometry rows (:data:`TRACKER_ROWS`). Inputs and per-method results are kept under ``work`` and reused."""
    from ..evaluation.stlpips import stlpips_status
    from .bench import KITCHEN_START, SUITES, compare, make_input

    if threads:
        import torch

        torch.set_num_threads(int(threads))
    trackers = check_trackers(tuple(trackers))
    say = progress or (lambda s: None)
    t_all = time.perf_counter()
    work = Path(work) if work else Path("out") / "bench-slam"
    shared = Path(shared_data) if shared_data else None
    methods = bench_methods(models, device=device)
    st_ok, st_reason = stlpips_status() if st_lpips else (False, "not requested")
    nframes = kitchen_frames if kitchen_frames is not None else SUITES["kitchen"].default_frames
    seeds = len(kitchen_inputs) if kitchen_inputs else int(seeds)
    if seeds < 1:
        raise ConfigError(f"seeds must be >= 1, got {seeds}")
    timing: dict[str, list[float]] = {m.name: [] for m in methods}
    field_ms: list[float] = []
    quality: dict[str, Any] = {}
    q_seed: dict[str, dict[int, dict[str, dict[str, Any]]]] = {"kitchen": {}, "demo": {}}
    q_count: dict[str, int] = {"kitchen": 0, "demo": 0}
    skipped: dict[str, dict[str, str]] = {"kitchen": {}, "demo": {}}
    odo_seed: dict[str, dict[int, dict[str, dict[str, Any]]]] = {}
    kitchen_desc = None
    skipped_sources: dict[str, str] = {}
    rng = (demo_frames or demo_default_range()) if demo else None
    for seed in range(seeds):
        if kitchen_inputs:
            path = Path(kitchen_inputs[seed])
            kitchen_desc = "given inputs: " + ", ".join(str(p) for p in kitchen_inputs)
        else:
            say(f"[kitchen] seed {seed}: input")
            path = make_input("kitchen", seed, False, work, nframes, width, height, shared)
            kitchen_desc = (f"7-Scenes redkitchen frames {KITCHEN_START}-439 at stride 3 ({nframes} output frames), "
                            "the bench slam kitchen synthesis (bursts of 100 ms exposures, 8 ms otherwise, noise)")
        sources = [("kitchen", path, trackers)]
        if rng is not None:
            say(f"[demo] seed {seed}: input (frames {rng[0]}-{rng[1]})")
            sources.append(("demo", make_demo_input(seed, rng, work, width, height, demo_max_frames), ()))
        for source, spath, trk in sources:
            res = _source_results(source, seed, spath, methods, work, width, height, min_blur_px, st_ok, trk,
                                  device, say, progress)
            counted = False
            for name, r in res.items():
                if "skipped" in r:
                    skipped[source][name] = r["skipped"]
                    continue
                if not counted:
                    q_count[source] += r["frames"]
                    counted = True
                if r["quality"] is not None:
                    q_seed[source].setdefault(seed, {})[name] = r["quality"]
                if source == "kitchen":
                    if name != ORACLE_SHARP:
                        timing[name] += r["ms"]
                    for tracker, figs in r["odometry"].items():
                        odo_seed.setdefault(tracker, {}).setdefault(seed, {})[name] = figs
            if source == "kitchen":
                field_ms += next((r["field_ms"] for r in res.values() if r.get("field_ms")), [])
    rule = (f"frames whose recorded mean blur path (manifest.json, at {width}x{height}) is >= {min_blur_px:g} px; "
            "per seed the mean over those frames, then mean +- spread over seeds")
    quality["kitchen"] = {"description": kitchen_desc, "frames_total": q_count["kitchen"], "rule": rule,
                          "ground_truth": "sharp/: the mid-exposure latent frame", "field": "oracle",
                          "rows": _summaries(q_seed["kitchen"], QUALITY_FIGURES) if q_seed["kitchen"] else {},
                          "not_applicable": skipped.get("kitchen", {})}
    if rng is not None:
        quality["demo"] = {"description": f"demo scene frames {rng[0]}-{rng[1]} (30 Hz indices, end exclusive) at "
                                          f"stride {DEMO_STRIDE}, the SLAM demo input's mixed blur and Kinect-like "
                                          "sensor", "frames_total": q_count["demo"], "rule": rule,
                           "ground_truth": "sharp/: the mid-exposure latent frame", "field": "oracle",
                           "rows": _summaries(q_seed["demo"], QUALITY_FIGURES) if q_seed["demo"] else {},
                           "not_applicable": skipped.get("demo", {})}
    if gopro and shared is not None and (shared / "gopro_pairs").is_dir():
        say("[gopro] pairs")
        gframes = gopro_frames(shared / "gopro_pairs", width)
        gr = run_methods(gframes, [m for m in methods if m.name != ORACLE_SHARP], fields=False, progress=progress,
                         what="gopro")
        g = _mean_quality(gr["outputs"], [fr["gt"] for fr in gframes], list(range(len(gframes))), st_ok)
        quality["gopro"] = {"description": f"real GoPro pairs in {shared / 'gopro_pairs'} ({len(gframes)}), resized to "
                                           f"{width} px wide", "frames_total": len(gframes),
                            "rule": "every pair (deterministic: one value, spread 0)",
                            "ground_truth": "the GoPro dataset's sharp frame (the middle of the averaged burst)",
                            "field": "none (no poses)", "rows": _summaries({0: g}, QUALITY_FIGURES),
                            "not_applicable": gr["skipped"]}
    elif gopro:
        skipped_sources["gopro"] = f"no gopro_pairs/ folder in {shared}"
        log.warning("bench deblur: %s; the GoPro source is left out", skipped_sources["gopro"])
    odo = {t: _summaries(by, ATE_FIGURES) for t, by in odo_seed.items()}
    comparisons: dict[str, Any] = {}
    names = [m.name for m in methods]
    model_names = [m.name for m in methods if m.name not in BASE_METHODS and m.name != ORACLE_SHARP]
    for t, rows in odo.items():
        c: dict[str, Any] = {}
        for n in names:
            if n != "none" and n in rows and "none" in rows:
                c[f"{n} vs none"] = compare(rows[n]["ate_rmse_m"], rows["none"]["ate_rmse_m"],
                                            _paired(odo_seed[t], n, "none", "ate_rmse_m"))
        for i, a in enumerate(model_names):
            for b in model_names[i + 1:]:
                if a in rows and b in rows:
                    c[f"{a} vs {b}"] = compare(rows[a]["ate_rmse_m"], rows[b]["ate_rmse_m"],
                                               _paired(odo_seed[t], a, b, "ate_rmse_m"))
        comparisons[t] = c
    tm = {n: {"ms_per_frame": float(np.median(v)) if v else None, "frames": len(v)} for n, v in timing.items()
          if n != ORACLE_SHARP}
    payload = {"bench": "deblur", "resolution": [width, height], "seeds": seeds,
               "methods": [{"name": m.name, "method": m.key, "options": {k: v for k, v in m.options.items()},
                            "model": m.model, "model_sha256": _sha256(m.model) if m.model else None,
                            "blur_field": "oracle (ground-truth exposure poses + depth)" if m.needs_field else "none"}
                           for m in methods],
               "quality": quality, "skipped_sources": skipped_sources, "st_lpips": st_reason,
               "timing": {"rows": tm, "oracle_field_ms_per_frame": float(np.median(field_ms)) if field_ms else None,
                          "note": f"median time of one deblur call per {width}x{height} frame on the kitchen frames "
                                  "(the oracle field's own time apart), threads as in the environment"},
               "consistency": {"description": "chained frame-to-frame RGB-D odometry over every frame of each "
                                              "kitchen seed's input, blurred (none) vs deblurred by each method; ATE "
                                              "RMSE after SE(3) alignment (ate_rmse_m; Sim(3) beside it) against the "
                                              "mid-exposure poses",
                               "trackers": {**{k: {"tracking": v} for k, v in TRACKERS.items() if k in trackers},
                                            **({"opencv": "cv2.Odometry RGB_DEPTH"} if "opencv" in trackers
                                               else {})},
                               "rows": odo, "comparisons": comparisons},
               "targets": targets(quality, odo, odo_seed, tm),
               "statistics": "mean ± spread over seeds (spread = sample standard deviation); a difference counts "
                             "when it exceeds the sum of the two spreads (bench slam's rule), paired per-seed "
                             "differences beside it",
               "runs": {"quality": {k: {str(s): v for s, v in by.items()} for k, by in q_seed.items()},
                        "odometry": {t: {str(s): v for s, v in by.items()} for t, by in odo_seed.items()}},
               "wall_s": round(time.perf_counter() - t_all, 1)}
    if write:
        from ..artifacts import write_artifact
        from ..io import write_text_atomic

        path = write_artifact("deblur", payload, out_dir, threads)
        write_text_atomic(path.with_suffix(".md"), format_markdown(payload))
        plot_deblur(payload, path.with_suffix(".png"))
        payload["written"] = str(path)
        say(f"wrote {path} (+ .md, .png)")
    return payload


def _learned_name(names: list[str]) -> str | None:
    return "mid" if "mid" in names else ("learned" if "learned" in names else None)


def targets(quality: dict[str, Any], odo: dict[str, Any], odo_seed: dict[str, Any], timing: dict[str, Any]
            ) -> dict[str, Any]:
    """The issue's targets where the rows exist (the learned row: ``mid``, else ``learned``); ``odo``: the ATE
    summaries per tracker and method, ``odo_seed`` the per-seed figures (for the paired differences)."""
    from .bench import compare

    out: dict[str, Any] = {}
    rows = (quality.get("kitchen") or {}).get("rows") or {}
    ln = _learned_name(list(rows) or list(timing))
    if ln is None:
        return {"note": "no learned model among the methods (pass --model mid=FILE)"}

    def mean(row, f="psnr_db"):
        s = (rows.get(row) or {}).get(f)
        return None if not s else s["mean"]

    a, rl, b = mean(ln), mean("richardson_lucy"), mean("none")
    out[f"kitchen PSNR {ln} >= richardson_lucy + 2 dB"] = None if a is None or rl is None else {
        "difference_db": a - rl, "ok": a - rl >= 2.0}
    out[f"kitchen PSNR {ln} >= blurry input + 3 dB"] = None if a is None or b is None else {
        "difference_db": a - b, "ok": a - b >= 3.0}
    for t, rws in odo.items():
        x, y = (rws.get(ln) or {}).get("ate_rmse_m"), (rws.get("none") or {}).get("ate_rmse_m")
        out[f"{t}: ATE {ln} <= 0.9 x blurred"] = None if not x or not y else {
            "ratio": x["mean"] / y["mean"] if y["mean"] else None,
            "ok": bool(y["mean"] and x["mean"] / y["mean"] <= 0.9)}
        c = None
        if "mid" in rws and "random" in rws:
            c = compare(rws["mid"]["ate_rmse_m"], rws["random"]["ate_rmse_m"],
                        _paired(odo_seed[t], "mid", "random", "ate_rmse_m"))
        if c is not None:
            out[f"{t}: ATE mid < random beyond the spread"] = {**c, "ok": bool(c["difference"] < 0 and
                                                                                 c["beyond_spread"])}
    ms = (timing.get(ln) or {}).get("ms_per_frame")
    out[f"{ln} inference <= {INFERENCE_TARGET_MS:g} ms per frame"] = None if ms is None else {
        "ms": ms, "ok": ms <= INFERENCE_TARGET_MS}
    return out


def _ms(s: dict[str, Any] | None, scale: float = 1.0, d: int = 2) -> str:
    return "—" if not s else f"{s['mean'] * scale:.{d}f} ± {s['spread'] * scale:.{d}f}"


def format_markdown(payload: dict[str, Any]) -> str:
    """The tables of a payload: quality per source, timing, ATE per tracker, comparisons, targets."""
    w, h = payload["resolution"]
    lines = [f"# bench deblur ({w}x{h}, {payload['seeds']} seeds)", "",
             "Non-blind methods (wiener, richardson_lucy) are given the **oracle** blur field (ground-truth exposure "
             "poses + depth): an upper bound no real camera reaches.", ""]
    for src, q in payload["quality"].items():
        lines += [f"## quality: {src}", "", q["description"] or "", "", f"Frames: {q['rule']} "
                  f"({q['frames_total']} in all). Ground truth: {q['ground_truth']}.", "",
                  "| method | PSNR (dB) | SSIM | ST-LPIPS |", "|---|---|---|---|"]
        for name, r in q["rows"].items():
            lines.append(f"| {name} | {_ms(r['psnr_db'])} | {_ms(r['ssim'], d=4)} | {_ms(r['st_lpips'], d=4)} |")
        for name, why in q["not_applicable"].items():
            lines.append(f"| {name} | n/a ({why}) | | |")
        lines.append("")
    lines += ["## time per frame", "", "| method | ms per frame |", "|---|---|"]
    for name, t in payload["timing"]["rows"].items():
        ms = t["ms_per_frame"]
        lines.append(f"| {name} | {'—' if ms is None else f'{ms:.1f}'} |")
    f = payload["timing"]["oracle_field_ms_per_frame"]
    lines += ["", f"Oracle field: {'—' if f is None else f'{f:.1f}'} ms per frame. {payload['timing']['note']}.", ""]
    c = payload["consistency"]
    lines += ["## 3D consistency: chained odometry on the kitchen input", "", c["description"] + ".", ""]
    for t, rows in c["rows"].items():
        lines += [f"### tracker: {t}", "", "| method | ATE SE(3) (cm) | ATE Sim(3) (cm) | vs none: difference (cm), "
                  "beyond the spread |", "|---|---|---|---|"]
        for name, r in rows.items():
            cmp = c["comparisons"].get(t, {}).get(f"{name} vs none")
            cs = "" if not cmp else (f"{100 * cmp['difference']:+.2f}, "
                                     f"{'yes' if cmp['beyond_spread'] else 'no'}")
            lines.append(f"| {name} | {_ms(r['ate_rmse_m'], 100)} | {_ms(r['ate_sim3_rmse_m'], 100)} | {cs} |")
        others = {k: v for k, v in c["comparisons"].get(t, {}).items() if not k.endswith(" vs none") and v}
        for k, v in others.items():
            lines.append(f"| {k} | {100 * v['difference']:+.2f} cm | paired {100 * v.get('paired_mean', math.nan):+.2f} "
                         f"cm | beyond the spread: {'yes' if v['beyond_spread'] else 'no'} |")
        lines.append("")
    lines += ["## targets", ""]
    for name, v in payload["targets"].items():
        lines.append(f"- {name}: " + (v if isinstance(v, str) else "n/a" if v is None else
                                      ("ok" if v.get("ok") else "MISSED")))
    lines += ["", payload["statistics"] + "."]
    return "\n".join(lines) + "\n"


def plot_deblur(payload: dict[str, Any], path: Path) -> Path:
    """PSNR per method and source, and ATE per method and tracker, mean ± spread with the seeds as dots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(f"PSNR {src} (dB)", q["rows"], "psnr_db", 1.0) for src, q in payload["quality"].items()]
    panels += [(f"ATE {t} (cm)", rows, "ate_rmse_m", 100.0) for t, rows in payload["consistency"]["rows"].items()]
    names = [m["name"] for m in payload["methods"]]
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(3.6 * max(len(panels), 1), 0.45 * len(names) + 1.8),
                             squeeze=False)
    for ax, (title, rows, fig_name, scale) in zip(axes[0], panels):
        vals = []
        for k, n in enumerate(names):
            s = (rows.get(n) or {}).get(fig_name)
            if not s:
                continue
            ax.barh(k, s["mean"] * scale, xerr=s["spread"] * scale, color="#999999" if n == "none" else "#4c72b0",
                    alpha=0.8, capsize=3)
            ax.plot(np.asarray(s["values"]) * scale, [k] * len(s["values"]), "k.", ms=4)
            vals += [v * scale for v in s["values"]]
        if fig_name == "psnr_db" and vals:
            ax.set_xlim(min(vals) - 1.0, max(vals) + 0.5)
        ax.set_yticks(range(len(names)), names if ax is axes[0][0] else [""] * len(names))
        ax.invert_yaxis()
        ax.set_title(title, fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"bench deblur — {payload['resolution'][0]}x{payload['resolution'][1]}, {payload['seeds']} seeds, "
                 "mean ± spread (non-blind methods: oracle field)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    from ..io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return path
