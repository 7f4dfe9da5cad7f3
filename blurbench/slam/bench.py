"""``blurbench bench slam``: the SLAM benchmark suites, every configuration on the same frames, several seeds, mean ±
spread (a benchmark, not a test).

Suites (:data:`SUITES`)
    ``kitchen`` — *semi-synthetic*: the real 7-Scenes redkitchen frames 130–439 (real Kinect depth, real colour, the
    real hand-held trajectory; the window leaves out the ground truth's two jumps of 3–4 cm in one frame, at frames
    121–122 and 448) blurred by :func:`blurbench.synth.synthesize` as hand-held footage at 10 Hz: every third frame
    (``stride`` 3) is an output frame, exposed for 8 ms outside bursts and for the whole 100 ms output interval in
    bursts (10 of every 30 input frames, the burst phase drawn from the seed; blur paths up to ~40 px at 640×480),
    with Poisson–Gaussian noise and the depth integrated over the exposure. The sharp-input control is the same
    frames with no exposure (the same noise). Its ATE is reported after a Sim(3) alignment beside the SE(3) one: the
    7-Scenes depth and its ground truth differ in scale by a few per cent (every row, OpenCV's odometry included,
    measures a Sim(3) scale of 1.03–1.05: ``sim3_scale`` in the artefact), which would otherwise add an error
    proportional to the path length to every row alike.
    ``kitchen-fast`` — *semi-synthetic*: the same real frames at ``stride`` 9 (every ninth frame, 3.3 Hz; 35 output
    frames over 130–436): the inter-frame motion of a camera moving nine times faster than the recording, exposed
    for 8 ms outside bursts and for the whole 300 ms output interval in bursts (blur paths up to ~55 px at 320×240).
    It exists because the ``kitchen`` suite's blur does not limit tracking (its sharp-input control tracks no better
    than its blurred input, measured: ``reports/bench/slam-kitchen.json``), so no blur handling can show there; here
    the sharp-input control renders held-out views better on every seed of six and tracks better on five
    (``reports/bench/slam-kitchen-fast.json``); whether that exceeds the spread is the first of its :func:`targets`.
    ``kitchen-defocus`` — *semi-synthetic*: the ``kitchen`` frames at 10 Hz, every frame exposed for 8 ms, and the
    lens out of focus in bursts (10 of every 30 input frames, the phase drawn from the seed, as a lens hunting for
    focus: thin lens 16 mm f/2 focused at :data:`DEFOCUS_FOCUS_M`, per-pixel circles of confusion from the depth,
    10–15 px across at 640×480 over the scene's 0.8–3 m) and in focus between them; the sharp-input control is the
    same frames in focus. Defocus is blur that no camera motion explains, so it is the suite where the map's Blur
    Proposal Network (issue 15) has something to model that the deblurrer's motion kernels cannot.
    ``demo`` — *synthetic*: the embedded scene along the whole fr1_desk path at 10 Hz with mixed blur and the
    Kinect-like sensor model (:mod:`blurbench.synth.sensor`); loops close on it.

Rows (:attr:`Suite.rows`): the default configuration, the ablations (``--blur-handling off|all``, the fixed
threshold, photometric-dominant tracking with and without blur handling, the defaults under re-examination), the
sharp-input control and OpenCV's RGB-D odometry chained frame to frame. Every row runs on the same synthesized
frames of a seed; each seed synthesizes its own (noise, burst placement, exposures) and seeds the SLAM run.

Statistics: per row and figure the mean, the sample standard deviation over seeds (the *spread*), min and max. A
comparison counts only when the two rows' means differ by more than the sum of their spreads (the ±1 σ intervals do
not overlap); beside it the paired criterion (:func:`compare`): rows run on the same frames per seed, so the mean of
the per-seed differences is set against the spread of those differences (≥ :data:`PAIRED_MIN_SEEDS` seeds), which
the seed-to-seed variation of the input does not inflate. Targets report both (``ok``, ``ok_paired``).

Every run is a fresh child process (its peak memory and time are its own) and writes its result under
``work/runs/<suite>/<row>/s<seed>/result.json``; a rerun with the same ``work`` skips finished runs, so an
interrupted benchmark resumes. The artefact is ``reports/bench/slam-<suite>.json`` (with machine, threads, versions
and commit, :mod:`blurbench.artifacts`) and a plot beside it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing as mp
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import TrackingConfig

log = logging.getLogger(__name__)

FIGURES = ("ate_rmse_m", "ate_sim3_rmse_m", "sim3_scale", "ate_kf_rmse_m", "heldout_psnr_db", "heldout_psnr_raw_db",
           "heldout_ssim", "heldout_st_lpips", "kf_psnr_db", "fps", "fps_processing", "loops", "keyframes",
           "peak_rss_mb")


@dataclass(frozen=True)
class Row:
    """One configuration of a suite: ``kind`` ``ours`` (``blurbench slam`` with ``options``) or ``opencv``
    (``cv2.Odometry`` RGB-D, frame to frame), on the suite's ``blurred`` or ``sharp`` input."""

    name: str
    kind: str
    options: dict[str, Any] = field(default_factory=dict)
    input: str = "blurred"
    description: str = ""


@dataclass(frozen=True)
class Suite:
    name: str
    data_kind: str
    """``synthetic`` (a rendered scene), ``semi-synthetic`` (real frames, synthesized blur) or ``real``."""
    description: str
    rows: tuple[Row, ...]
    default_frames: int | None
    ate: str = "ate_rmse_m"
    """The ATE figure the targets use (``ate_sim3_rmse_m`` where the data's depth and ground truth disagree in
    scale)."""


KITCHEN_START = 130
"""First 7-Scenes redkitchen frame of the kitchen suite (the ground truth jumps 3.6 cm in one frame at 121–122)."""


KITCHEN_STRIDES = {"kitchen": (3, 11), "kitchen-fast": (9, 19), "kitchen-defocus": (3, 3)}
"""``(stride, subframes)`` of each 7-Scenes suite: input frames per output frame (``kitchen``, ``kitchen-fast``: a
burst frame is exposed for the whole output interval, ``stride`` input intervals, the others for 0.25 of an input
interval, 8 ms; ``kitchen-defocus``: every frame for 8 ms, burst frames out of focus) and the virtual sub-frames
averaged per exposure."""


DEFOCUS_FOCUS_M = 0.3
"""Focus distance of the ``kitchen-defocus`` suite's out-of-focus bursts (metres; the scene lies at ~1–3 m)."""


def kitchen_synth_config(seed: int, sharp: bool, frames: int | None, suite: str = "kitchen"):
    """The synthesis of a 7-Scenes suite (``kitchen``, ``kitchen-fast`` or ``kitchen-defocus``, module docstring);
    ``sharp``: the control, the same noise with no exposure (``kitchen-defocus``: the same exposure, in focus)."""
    from ..synth import SynthConfig

    stride, subframes = KITCHEN_STRIDES[suite]
    if suite == "kitchen-defocus":
        return SynthConfig(subframes=subframes, exposure=0.25, exposure_min=0.25, schedule="bursts", burst_every=30,
                           burst_length=10, burst_phase=None, defocus=not sharp, defocus_schedule="bursts",
                           focal_length_mm=16.0, f_number=2.0, focus_m=DEFOCUS_FOCUS_M, stride=stride, noise=True,
                           seed=seed, start=KITCHEN_START, max_frames=frames, preview=False, workers=2)
    return SynthConfig(subframes=subframes, exposure=0.0 if sharp else float(stride),
                       exposure_min=0.0 if sharp else 0.25, schedule="bursts", burst_every=30, burst_length=10, burst_phase=None, stride=stride, noise=True,
                       seed=seed, start=KITCHEN_START, max_frames=frames, preview=False, workers=2)


def _ours(name: str, description: str, input: str = "blurred", **options) -> Row:
    return Row(name, "ours", options, input, description)


TORCH_KERNELS_ROW = _ours("torch kernels", "the tracker's and the SSIM loss's torch reference instead of their "
                          "native kernels (the same run to rounding; the time the kernels save)",
                          **{"tracking.implementation": "torch", "mapping.ssim_implementation": "torch"})
"""The torch references of the native tracking and SSIM kernels: what the kernels save (kitchen suites)."""
RGB_WEIGHTED = {"tracking.depth_weight": 0.05}
"""Photometric-dominant tracking: the depth term at 1/20 of its weight, so the benchmark measures what blur does
to photometric tracking (exact or good depth hides it)."""

KITCHEN_ROWS = (
    _ours("default", "blurbench slam, default configuration"),
    _ours("off", "--blur-handling off: every frame sharp", blur_handling="off"),
    _ours("all", "--blur-handling all: every frame routed blurry, keyframes mapped as blurry", blur_handling="all"),
    _ours("fixed threshold", "the detector's calibrated threshold instead of the relative one", threshold="fixed"),
    _ours("sharp input", "control: the same frames unblurred (same noise)", input="sharp"),
    _ours("rgb-weighted", "photometric-dominant tracking (depth weight 0.05)", **RGB_WEIGHTED),
    _ours("rgb-weighted off", "photometric-dominant tracking, --blur-handling off", blur_handling="off",
          **RGB_WEIGHTED),
    _ours("rgb-weighted no blur-aware", "photometric-dominant tracking without blur-aware tracking",
          blur_aware_tracking=False, **RGB_WEIGHTED),
    _ours("no blur-aware tracking", "blurry frames aligned to the sharp keyframe only (exposure assumed 0.5)",
          blur_aware_tracking=False),
    _ours("growth stride 1", "a Gaussian seeded per pixel instead of per 2x2 block", **{"growth.stride": 1}),
    _ours("dense keyframes", "a keyframe every 6 cm or 6 degrees instead of 12 cm or 12 degrees",
          keyframe_translation_m=0.06, keyframe_rotation_deg=6.0),
    _ours("keyframes wait for sharp frames", "a due keyframe waits up to 6 frames for a sharp one",
          keyframe_patience=6),
    _ours("blur model for deblurred keyframes", "deblurred keyframes mapped through virtual sub-frames against the "
          "observation instead of the deblurred image", deblurred_target="blur_model"),
    _ours("paper success test", "the authors' Laplacian ratio on the raw images", success_test="paper"),
    _ours("poses through the map", "keyframe poses refined through the map", **{"mapping.optimize_poses": True}),
    _ours("tracked on deblurred", "deblurred frames tracked on the deblurrer's output", track_on="deblurred"),
    _ours("frame-to-model", "every pose refined against a render of the map", refine_with_map=True),
    _ours("parallel", "--mode parallel: the map back end in its own worker thread, the front end at frame rate",
          mode="parallel"),
    _ours("restore every blurry frame", "every blurry frame deblurred, not only keyframes (the same trajectory; "
          "the time it costs)", restore_frames="all"),
    TORCH_KERNELS_ROW,
    Row("opencv", "opencv", {}, "blurred", "cv2.Odometry RGB-D, chained frame to frame"),
)
DEMO_ROWS = (
    _ours("default", "blurbench slam, default configuration"),
    _ours("off", "--blur-handling off", blur_handling="off"),
    _ours("sharp input", "control: the same path without motion blur (same sensor)", input="sharp"),
    _ours("rgb-weighted", "photometric-dominant tracking (depth weight 0.05)", **RGB_WEIGHTED),
    _ours("blur model for deblurred keyframes", "deblurred keyframes mapped through virtual sub-frames against the "
          "observation instead of the deblurred image", deblurred_target="blur_model"),
    Row("opencv", "opencv", {}, "blurred", "cv2.Odometry RGB-D, chained frame to frame"),
)
LEARNED = {"frontend.deblurrer": "learned"}
"""The learned deblurrer (trained here, :mod:`blurbench.learn.deblur_train`) in place of RL-TV."""

KITCHEN_FAST_ROWS = (
    _ours("default", "blurbench slam, default configuration"),
    _ours("off", "--blur-handling off: every frame sharp", blur_handling="off"),
    _ours("sharp input", "control: the same frames unblurred (same noise)", input="sharp"),
    _ours("learned deblurrer", "the learned deblurrer instead of RL-TV", **LEARNED),
    _ours("learned tracked on deblurred", "the learned deblurrer, deblurred frames tracked on its output",
          track_on="deblurred", **LEARNED),
    _ours("all", "--blur-handling all: every frame routed blurry, keyframes mapped as blurry", blur_handling="all"),
    _ours("rgb-weighted", "photometric-dominant tracking (depth weight 0.05)", **RGB_WEIGHTED),
    _ours("rgb-weighted off", "photometric-dominant tracking, --blur-handling off", blur_handling="off",
          **RGB_WEIGHTED),
    _ours("tracked on deblurred", "deblurred frames tracked on RL-TV's output", track_on="deblurred"),
    _ours("sharp reference", "frames tracked against the most recent sharp keyframe (track_reference sharp)",
          track_reference="sharp"),
    _ours("strict failure test", "blurry frames' alignments judged with the sharp frames' photometric bound",
          **{"tracking.max_scale_photometric_blurry": TrackingConfig.max_scale_photometric}),
    _ours("rgb-weighted sharp reference", "photometric-dominant tracking against the most recent sharp keyframe",
          track_reference="sharp", **RGB_WEIGHTED),
    _ours("restore every blurry frame", "every blurry frame deblurred, not only keyframes (the same trajectory; "
          "the time it costs)", restore_frames="all"),
    TORCH_KERNELS_ROW,
    # the map's blur model (issue 15): the default is the paper's system without the BPN and without exposure
    # trajectory optimisation; these rows add them (the paper's ablation read from the other side)
    _ours("bpn", "the Blur Proposal Network for non-sharp keyframes", **{"mapping.bpn": True}),
    _ours("subframe poses", "exposure start / end poses refined through the map", **{"mapping.subframe_poses": True}),
    _ours("bpn + subframe poses", "both: the paper's full map side", **{"mapping.bpn": True,
                                                                         "mapping.subframe_poses": True}),
    Row("opencv", "opencv", {}, "blurred", "cv2.Odometry RGB-D, chained frame to frame"),
)
KITCHEN_DEFOCUS_ROWS = (
    _ours("default", "blurbench slam, default configuration"),
    _ours("off", "--blur-handling off: every frame sharp", blur_handling="off"),
    _ours("sharp input", "control: the same frames in focus (same noise)", input="sharp"),
    _ours("bpn", "the Blur Proposal Network for non-sharp keyframes", **{"mapping.bpn": True}),
    _ours("no fallback", "failed keyframes mapped through one render instead of their blur model",
          **{"mapping.fallback": False}),
    _ours("bpn on the observation", "the BPN for non-sharp keyframes, fitted to the observed (defocused) frame "
          "through its virtual sub-frames instead of to the deblurred image", deblurred_target="blur_model",
          **{"mapping.bpn": True}),
    _ours("blur model for deblurred keyframes", "deblurred keyframes mapped through virtual sub-frames against the "
          "observation instead of the deblurred image (the row above without the BPN)", deblurred_target="blur_model"),
    Row("opencv", "opencv", {}, "blurred", "cv2.Odometry RGB-D, chained frame to frame"),
)
SUITES: dict[str, Suite] = {
    "kitchen": Suite("kitchen", "semi-synthetic",
                     "7-Scenes redkitchen, real frames 130-439 at 10 Hz (stride 3), 8 ms exposures with bursts of "
                     "100 ms (10 of every 30 input frames), Poisson-Gaussian noise, depth integrated over the exposure;"
                     " ATE after Sim(3) alignment (the data's depth and ground truth differ in scale by a few per cent)",
                     KITCHEN_ROWS, 103, ate="ate_sim3_rmse_m"),
    "kitchen-fast": Suite("kitchen-fast", "semi-synthetic",
                          "7-Scenes redkitchen, real frames 130-436 at 3.3 Hz (stride 9: the inter-frame motion of a "
                          "camera 9x faster than the recording), 8 ms exposures with bursts of 300 ms (the whole "
                          "output interval; 10 of every 30 input frames), Poisson-Gaussian noise, depth integrated "
                          "over the exposure; ATE after Sim(3) alignment", KITCHEN_FAST_ROWS, 35,
                          ate="ate_sim3_rmse_m"),
    "kitchen-defocus": Suite("kitchen-defocus", "semi-synthetic",
                             "7-Scenes redkitchen, real frames 130-439 at 10 Hz (stride 3), 8 ms exposures, the lens "
                             f"out of focus (16 mm f/2 focused at {DEFOCUS_FOCUS_M} m) in bursts of 10 of every 30 "
                             "input frames, Poisson-Gaussian noise; ATE after Sim(3) alignment", KITCHEN_DEFOCUS_ROWS,
                             103, ate="ate_sim3_rmse_m"),
    "demo": Suite("demo", "synthetic",
                  "the embedded scene, whole fr1_desk path at 10 Hz, mixed blur (exposure uniform in [0, 33 ms]), "
                  "Kinect-like sensor model", DEMO_ROWS, None),
}


# ----------------------------------------------------------------------------------------------------------------
# inputs


def make_input(suite: str, seed: int, sharp: bool, work: Path, frames: int | None, width: int, height: int,
               shared: Path | None) -> Path:
    """The synthesized input folder of ``suite`` for ``seed`` (made once, reused)."""
    if suite in KITCHEN_STRIDES:
        from ..datasets import open_sequence
        from ..synth import synthesize

        src = (shared / "7scenes_redkitchen") if shared else None
        if src is None or not src.is_dir():
            from ..errors import DataMissingError

            raise DataMissingError(f"the kitchen suite needs the 7-Scenes redkitchen frames at {src}",
                                   hint="pass --shared-data DIR with DIR/7scenes_redkitchen (500 frames from "
                                        "andyzeng/tsdf-fusion-python's data/ folder)")
        out = work / "inputs" / f"{suite}-{'sharp' if sharp else 'blurred'}-s{seed}-{frames or 'all'}"
        if not (out / "manifest.json").is_file():
            synthesize(open_sequence(str(src)), kitchen_synth_config(seed, sharp, frames, suite), out,
                       resume=out.exists(),
                       progress=False)
        return out
    if suite == "demo":
        from . import DemoInput, open_slam_input

        d = DemoInput(frames=frames, blur="none" if sharp else "mixed", seed=seed)
        return Path(open_slam_input("demo", work, width, height, d, progress=False).root)
    raise ValueError(f"unknown suite {suite!r} (known: {', '.join(SUITES)})")


# ----------------------------------------------------------------------------------------------------------------
# one run (in a child process)


def _ate_both(seq, ts: np.ndarray, T: np.ndarray) -> dict[str, float]:
    """ATE RMSE after SE(3) and Sim(3) alignment (and the Sim(3) scale) against the sequence's ground truth."""
    from ..evaluation.trajectory_metrics import evaluate_trajectory
    from ..trajectory import Trajectory

    out = {}
    for al in ("se3", "sim3"):
        m = evaluate_trajectory(seq.trajectory(), Trajectory(ts, T), al, 0.005, 0.0, None, 1.0, "f").metrics()
        out["ate_rmse_m" if al == "se3" else "ate_sim3_rmse_m"] = float(m["ate_rmse_m"])
        if al == "sim3":
            out["sim3_scale"] = float(m["scale"])
    return out


def _run_ours(seq_path: str, out: str, options: dict[str, Any]) -> dict[str, Any]:
    from ..config import build_config
    from ..datasets import open_sequence
    from . import SlamConfig, run_slam

    cfg = build_config(SlamConfig, options)
    seq = open_sequence(seq_path)
    t0 = time.perf_counter()
    res = run_slam(seq, cfg, out, progress=False)
    wall = time.perf_counter() - t0
    m = res.metrics or {}
    rt = json.loads((Path(out) / "runtime.json").read_text())
    held = m.get("heldout") or {}
    from ..trajectory import read_tum_trajectory

    est = read_tum_trajectory(Path(out) / "trajectory.txt")
    both = _ate_both(seq, est.timestamps_s, est.T_wc)
    return {**both, "frames": res.frames, "keyframes": res.keyframes, "gaussians": res.gaussians, "loops": res.loops,
            "ate_kf_rmse_m": (m.get("keyframes") or {}).get("ate_rmse_m"),
            "kf_psnr_db": m.get("psnr_db"), "heldout_psnr_db": held.get("psnr_db"),
            "heldout_psnr_raw_db": held.get("psnr_raw_db"), "heldout_ssim": held.get("ssim"),
            "heldout_st_lpips": held.get("st_lpips"), "heldout_count": held.get("count"), "fps": round(res.frames / wall, 4), "fps_processing": rt.get("fps"),
            "classes": rt.get("classes"), "stage_s": rt.get("stage_s"), "threads": rt.get("threads")}


def _run_opencv(seq_path: str, out: str, options: dict[str, Any]) -> dict[str, Any]:
    from ..datasets import open_sequence
    from .baseline import opencv_rgbd_odometry

    seq = open_sequence(seq_path)
    w, h = options.get("width", 320), options.get("height", 240)
    t0 = time.perf_counter()
    ts, T = opencv_rgbd_odometry(seq, width=w, height=h)[:2]
    wall = time.perf_counter() - t0
    return {"frames": len(ts), **_ate_both(seq, ts, T), "fps": round(len(ts) / wall, 3)}


def _child(kind: str, args: tuple, q) -> None:
    try:
        import torch

        threads = args[2].get("threads")
        if threads:
            torch.set_num_threads(int(threads))
        row = {"ours": _run_ours, "opencv": _run_opencv}[kind](*args)
        row["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
        q.put(("ok", row))
    except BaseException as e:  # report, never hang the parent
        import traceback

        q.put(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))


def run_isolated(kind: str, seq_path: str, out: str, options: dict[str, Any]) -> dict[str, Any]:
    """One run in a fresh ``spawn`` process; ``{"error": traceback}`` when it failed."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(kind, (seq_path, out, options), q))
    p.start()
    status, res = q.get()
    p.join()
    return res if status == "ok" else {"error": res}


# ----------------------------------------------------------------------------------------------------------------
# statistics


PAIRED_MIN_SEEDS = 3
"""Seeds both rows need for the paired criterion (:func:`compare`: the mean per-seed difference exceeds the spread of
the per-seed differences; rows run on the same frames per seed, so the seed-to-seed variation of the input cancels)."""


def summarize(values: list[float | None]) -> dict[str, Any] | None:
    """``{"mean", "spread" (sample std; 0 for one value), "min", "max", "n", "values"}`` of the finite values."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return None
    a = np.asarray(v)
    return {"mean": float(a.mean()), "spread": float(a.std(ddof=1)) if a.size > 1 else 0.0, "min": float(a.min()),
            "max": float(a.max()), "n": int(a.size), "values": v}


def compare(a: dict[str, Any] | None, b: dict[str, Any] | None, paired: list[tuple[float, float]] | None = None
            ) -> dict[str, Any] | None:
    """Row ``a`` against row ``b`` on one figure: difference of the means, whether it exceeds the sum of the
    spreads (``beyond_spread``), the ratio of the means, and the per-seed paired differences."""
    if a is None or b is None:
        return None
    diff = a["mean"] - b["mean"]
    out = {"difference": diff, "spreads": a["spread"] + b["spread"],
           "beyond_spread": bool(abs(diff) > a["spread"] + b["spread"] and min(a["n"], b["n"]) >= 2),
           "ratio": a["mean"] / b["mean"] if b["mean"] else None}
    if paired:
        d = [x - y for x, y in paired]
        out["paired_differences"] = d
        out["paired_mean"] = float(np.mean(d))
        out["paired_spread"] = float(np.std(d, ddof=1)) if len(d) > 1 else 0.0
        out["paired_beyond_spread"] = bool(len(d) >= PAIRED_MIN_SEEDS and abs(out["paired_mean"]) > out["paired_spread"])
    return out


def aggregate(results: dict[str, dict[int, dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per row: ``summarize`` of every figure over the seeds, plus the class counts summed."""
    out = {}
    for row, by_seed in results.items():
        ok = {s: r for s, r in by_seed.items() if "error" not in r}
        agg: dict[str, Any] = {"seeds": sorted(ok), "failed_seeds": sorted(set(by_seed) - set(ok))}
        for f in FIGURES:
            agg[f] = summarize([r.get(f) for r in ok.values()])
        classes: dict[str, int] = {}
        for r in ok.values():
            for k, v in (r.get("classes") or {}).items():
                classes[k] = classes.get(k, 0) + int(v)
        agg["classes"] = classes or None
        out[row] = agg
    return out


def _paired(results, a: str, b: str, fig: str) -> list[tuple[float, float]]:
    ra, rb = results.get(a, {}), results.get(b, {})
    return [(ra[s][fig], rb[s][fig]) for s in sorted(set(ra) & set(rb))
            if ra[s].get(fig) is not None and rb[s].get(fig) is not None]


def targets(suite: str, agg: dict[str, dict[str, Any]], results) -> dict[str, Any]:
    """The issue's targets on the aggregated figures (None where a row is missing); the ATE figure is the suite's
    (:attr:`Suite.ate`)."""
    ate = SUITES[suite].ate if suite in SUITES else "ate_rmse_m"
    def fig(row, f):
        return (agg.get(row) or {}).get(f)

    def cmp(a, b, f):
        return compare(fig(a, f), fig(b, f), _paired(results, a, b, f))

    checks: dict[str, Any] = {}

    def check(name: str, a: str, b: str, f: str, better: str, max_ratio: float | None = None,
              min_gain: float = 0.0) -> None:
        """A beyond-the-spread target: ``a`` better than ``b`` on ``f`` (``better`` = the sign of a − b that is
        better: ``lower`` / ``higher``), optionally with a ratio of the means and by at least ``min_gain`` (the
        mean difference, or for ``ok_paired`` the mean per-seed difference, in the better direction); ``ok`` on the
        unpaired criterion (the means differ by more than the sum of the spreads), ``ok_paired`` on the paired one."""
        c = cmp(a, b, f)
        if c is None:
            checks[name] = None
            return
        sign = -1.0 if better == "lower" else 1.0

        def gains(d: float) -> bool:
            return sign * d > 0 and sign * d >= min_gain

        ratio_ok = max_ratio is None or (c["ratio"] is not None and c["ratio"] <= max_ratio)
        out = {**c, "ok": bool(gains(c["difference"]) and ratio_ok and c["beyond_spread"])}
        if "paired_beyond_spread" in c:
            out["ok_paired"] = bool(gains(c["paired_mean"]) and ratio_ok and c["paired_beyond_spread"])
        checks[name] = out

    if suite == "kitchen-fast":
        check("the suite's blur limits tracking: sharp-input control's ATE below off's, beyond the spread",
              "sharp input", "off", ate, "lower")
        check("ATE learned deblurrer vs RL-TV (default), beyond the spread", "learned deblurrer", "default", ate,
              "lower")
        check("held-out PSNR learned deblurrer vs RL-TV (default), beyond the spread", "learned deblurrer",
              "default", "heldout_psnr_db", "higher")
    if suite in ("kitchen", "kitchen-fast"):
        check("ATE default <= 0.9 x off, beyond the spread", "default", "off", ate, "lower", max_ratio=0.9)
        check("ATE default <= 0.8 x OpenCV odometry, beyond the spread", "default", "opencv", ate, "lower",
              max_ratio=0.8)
        check("RGB-weighted tracking: blur effect (off vs default) beyond the spread", "rgb-weighted",
              "rgb-weighted off", ate, "lower")
        c = cmp("default", "off", "heldout_psnr_db")
        checks["held-out PSNR default >= off + 1 dB"] = None if c is None else {
            **c, "ok": bool(c["difference"] >= 1.0)}
        f = fig("default", "fps")
        checks["throughput >= 0.5 frames/s (whole run)"] = None if f is None else {"mean": f["mean"],
                                                                                   "ok": f["mean"] >= 0.5}
        checks["throughput >= 2 frames/s (whole run; issue 16)"] = None if f is None else {
            "mean": f["mean"], "ok": f["mean"] >= 2.0}
        check("throughput: deblurring keyframes only vs every blurry frame, beyond the spread", "default",
              "restore every blurry frame", "fps", "higher")
        f = fig("default", "fps_processing")
        checks["processing throughput >= 2 frames/s (SLAM only, its scoring excluded; issue 16)"] = (
            None if f is None else {"mean": f["mean"], "ok": f["mean"] >= 2.0})
        check("throughput: native tracking and SSIM kernels vs their torch reference, beyond the spread",
              "default", "torch kernels", "fps", "higher")
    if suite == "kitchen-defocus":
        check("the suite's blur limits mapping: sharp-input control's held-out PSNR above off's, beyond the spread",
              "sharp input", "off", "heldout_psnr_db", "higher")
        # issue 15: the full map side vs without the BPN, with either target of the non-sharp keyframes
        check("held-out PSNR bpn >= default (without BPN) + 0.5 dB, beyond the spread", "bpn", "default",
              "heldout_psnr_db", "higher", min_gain=0.5)
        check("held-out PSNR bpn on the observation >= the same without BPN + 0.5 dB, beyond the spread",
              "bpn on the observation", "blur model for deblurred keyframes", "heldout_psnr_db", "higher",
              min_gain=0.5)
        f = fig("bpn", "fps")
        checks["throughput with BPN >= 0.5 frames/s (whole run)"] = None if f is None else {
            "mean": f["mean"], "ok": f["mean"] >= 0.5}
    if suite == "demo":
        check("ATE gap default vs off beyond the spread", "default", "off", ate, "lower")
        lp = fig("default", "loops")
        checks[">= 1 loop closed (every seed)"] = None if lp is None else {"min": lp["min"], "ok": lp["min"] >= 1}
    return checks


# ----------------------------------------------------------------------------------------------------------------
# the benchmark


def _run_key(row: Row, seq_path: Path, base: dict[str, Any], seed: int) -> str:
    """What a finished run must match to be reused: the row (its description aside), input, options, seed and, for
    a row that routes by the committed detector (our system, blur_handling detector, no detector file of its own),
    that file's SHA-256 (:func:`_default_detector_sha256`) — so a new default detector reruns those rows and only
    those."""
    # the description is prose: rewording it reruns nothing
    d: dict[str, Any] = {"row": {k: v for k, v in asdict(row).items() if k != "description"},
                         "input": str(seq_path), "base": base, "seed": seed}
    opts = {**base, **row.options}
    uses_default = (row.kind == "ours" and str(opts.get("frontend.blur_handling", opts.get("blur_handling", "detector")))
                    == "detector" and not (opts.get("frontend.detector") or opts.get("detector")))
    if uses_default:
        d["default_detector_sha256"] = _default_detector_sha256()
    payload = json.dumps(d, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _default_detector_sha256() -> str:
    """SHA-256 of the detector file ``blurbench slam`` loads by default (:meth:`Detector.default`'s file): any
    change of the file (a new study, even one that only rewrote its ``created`` time) reruns the rows it routes."""
    from importlib import resources

    from .frontend import _PACKAGE_DETECTOR, _REPO_DETECTOR

    if _REPO_DETECTOR.is_file():
        return hashlib.sha256(_REPO_DETECTOR.read_bytes()).hexdigest()
    res = resources.files("blurbench").joinpath("data", _PACKAGE_DETECTOR)
    return hashlib.sha256(res.read_bytes()).hexdigest() if res.is_file() else "none"


def bench_slam(suites: tuple[str, ...] = ("kitchen", "demo"), seeds: int = 3, rows: tuple[str, ...] | None = None,
               frames: dict[str, int | None] | None = None, shared_data: str | Path | None = None,
               work: str | Path | None = None, threads: int | None = 2, width: int = 320, height: int = 240,
               out_dir: str | Path | None = None, write: bool = True,
               progress: Callable[[str], None] | None = print, extra_rows: tuple[Row, ...] = ()) -> dict[str, Any]:
    """Run ``suites`` (module docstring) for ``seeds`` seeds; returns ``{suite: payload}`` and, with ``write``,
    writes each payload as ``slam-<suite>.json`` (+ ``.png``) into ``out_dir`` (default ``reports/bench``).
    ``extra_rows``: rows appended to every suite's (e.g. ``bench detectors``' one row per detector file)."""
    from ..artifacts import write_artifact

    work = Path(work) if work else Path("out") / "bench-slam"
    shared = Path(shared_data) if shared_data else None
    say = progress or (lambda s: None)
    report: dict[str, Any] = {}
    unknown = [s for s in suites if s not in SUITES]
    if unknown:
        raise ValueError(f"unknown suite {unknown[0]!r} (known: {', '.join(SUITES)})")
    extra_rows = tuple(extra_rows)
    clash = sorted({r.name for r in extra_rows} & {r.name for s in suites for r in SUITES[s].rows})
    if clash or len({r.name for r in extra_rows}) != len(extra_rows):
        from ..errors import ConfigError

        raise ConfigError(f"extra rows must have names of their own: {', '.join(map(repr, clash)) or 'duplicates'}")
    if rows is not None:
        known = {r.name for s in suites for r in SUITES[s].rows + extra_rows}
        missing = [r for r in rows if r not in known]
        if missing:
            from ..errors import ConfigError

            raise ConfigError(f"unknown row(s) {', '.join(map(repr, missing))} for suite(s) {', '.join(suites)}; "
                              f"rows: {', '.join(sorted(known))}")
    for sname in suites:
        suite = SUITES[sname]
        nframes = (frames or {}).get(sname, suite.default_frames)
        chosen = [r for r in suite.rows + extra_rows if rows is None or r.name in rows]
        base: dict[str, Any] = {"width": width, "height": height}
        if threads:
            base["threads"] = threads
        results: dict[str, dict[int, dict[str, Any]]] = {r.name: {} for r in chosen}
        t_suite = time.perf_counter()
        for seed in range(seeds):
            inputs: dict[str, Path] = {}
            for r in chosen:
                if r.input not in inputs:
                    say(f"[{sname}] seed {seed}: input ({r.input})")
                    inputs[r.input] = make_input(sname, seed, r.input == "sharp", work, nframes, width, height,
                                                 shared)
                seq_path = inputs[r.input]
                opts = {**base, **r.options, "seed": seed}
                key = _run_key(r, seq_path, opts, seed)
                run_dir = work / "runs" / sname / r.name.replace(" ", "_") / f"s{seed}"
                res_file = run_dir / "result.json"
                if res_file.is_file() and json.loads(res_file.read_text()).get("key") == key:
                    results[r.name][seed] = json.loads(res_file.read_text())["result"]
                    say(f"[{sname}] seed {seed}: {r.name}: done before (skipped)")
                    continue
                say(f"[{sname}] seed {seed}: {r.name} ...")
                t0 = time.perf_counter()
                out = run_dir / "slam"
                if out.exists():
                    import shutil

                    shutil.rmtree(out)
                res = run_isolated(r.kind, str(seq_path), str(out), opts)
                res["wall_s"] = round(time.perf_counter() - t0, 1)
                results[r.name][seed] = res
                if "error" in res:
                    log.warning("%s / %s / seed %d failed:\n%s", sname, r.name, seed, res["error"])
                from ..io import write_json_atomic

                write_json_atomic(res_file, {"key": key, "result": res})
                say(f"[{sname}] seed {seed}: {r.name}: " + (
                    "FAILED" if "error" in res else f"ATE {100 * (res.get(suite.ate) or math.nan):.3g} cm, "
                    f"held-out PSNR {res.get('heldout_psnr_db') or math.nan:.2f} dB, {res.get('fps')} frames/s"))
        agg = aggregate(results)
        payload = {"suite": sname, "data_kind": suite.data_kind, "description": suite.description, "ate": suite.ate,
                   "frames": nframes, "seeds": seeds, "resolution": [width, height],
                   "rows": [{"name": r.name, "kind": r.kind, "input": r.input, "options": r.options,
                             "description": r.description, **agg[r.name]} for r in chosen],
                   "runs": {name: {str(s): v for s, v in by.items()} for name, by in results.items()},
                   "targets": targets(sname, agg, results),
                   "statistics": "mean ± spread over seeds (spread = sample standard deviation); a difference "
                                 "counts when it exceeds the sum of the two spreads",
                   "wall_s": round(time.perf_counter() - t_suite, 1)}
        report[sname] = payload
        if write:
            path = write_artifact(f"slam-{sname}", payload, out_dir, threads)
            plot_suite(payload, path.with_suffix(".png"))
            say(f"[{sname}] wrote {path}")
    return report


def plot_suite(payload: dict[str, Any], path: Path) -> Path:
    """Bar charts of ATE and held-out PSNR per row with ±spread error bars and the single seeds as dots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = payload["rows"]
    names = [r["name"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(15, 0.45 * len(rows) + 1.8))
    ate = payload.get("ate", "ate_rmse_m")
    for ax, (f, label, scale) in zip(axes, ((ate, "ATE RMSE (cm)" + (", Sim(3)" if ate != "ate_rmse_m" else ""),
                                             100.0),
                                            ("heldout_psnr_db", "held-out PSNR (dB)", 1.0),
                                            ("fps", "frames/s (whole run)", 1.0))):
        y = np.arange(len(rows))
        for k, r in enumerate(rows):
            s = r.get(f)
            if not s:
                continue
            ax.barh(k, s["mean"] * scale, xerr=s["spread"] * scale, color="#4c72b0" if r["kind"] == "ours"
                    else "#999999", alpha=0.8, capsize=3)
            ax.plot(np.asarray(s["values"]) * scale, [k] * len(s["values"]), "k.", ms=4)
        vals = [v * scale for r in rows if r.get(f) for v in r[f]["values"]]
        if f == "heldout_psnr_db" and vals:  # dB from zero would hide every difference worth seeing
            ax.set_xlim(min(vals) - 1.0, max(vals) + 0.5)
        ax.set_yticks(y, names if ax is axes[0] else [""] * len(rows))
        ax.invert_yaxis()
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"bench slam — {payload['suite']} ({payload['data_kind']}): {payload['seeds']} seeds, "
                 f"mean ± spread", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def format_table(payload: dict[str, Any]) -> str:
    """A terminal table of a suite: mean ± spread per row."""
    def ms(s, scale=1.0, d=2):
        return "—" if not s else f"{s['mean'] * scale:.{d}f} ± {s['spread'] * scale:.{d}f}"

    ate = payload.get("ate", "ate_rmse_m")
    head = "ATE Sim3 (cm)" if ate == "ate_sim3_rmse_m" else "ATE (cm)"
    w = max([24] + [len(r["name"]) + 2 for r in payload["rows"]])  # the name column fits the longest row name
    lines = [f"{payload['suite']} ({payload['data_kind']}, {payload['seeds']} seeds): {payload['description']}",
             f"{'row':<{w}}{head:>18}{'held-out PSNR':>18}{'raw PSNR':>16}{'ST-LPIPS':>16}{'frames/s':>14}  classes"]
    for r in payload["rows"]:
        cl = ", ".join(f"{k} {v}" for k, v in sorted((r.get("classes") or {}).items()))
        lines.append(f"{r['name']:<{w}}{ms(r.get(ate), 100, 3):>18}{ms(r.get('heldout_psnr_db')):>18}"
                     f"{ms(r.get('heldout_psnr_raw_db')):>16}{ms(r.get('heldout_st_lpips'), 1.0, 4):>16}"
                     f"{ms(r.get('fps')):>14}  {cl}")
    for name, c in payload["targets"].items():
        paired = "" if c is None or "ok_paired" not in c else f" (paired: {'ok' if c['ok_paired'] else 'missed'})"
        lines.append(f"target: {name}: " + ("n/a" if c is None else ("ok" if c["ok"] else "MISSED")) + paired)
    return "\n".join(lines)
