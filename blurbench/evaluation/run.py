"""``blurbench eval``: score an estimated trajectory (and optionally renderings) and write the results.

Output folder: ``metrics.json`` (figures + the evaluation contract: alignment, frame subset, association
tolerance, exposure compensation, versions), ``trajectory_top.png``, ``ate_over_time.png``,
``ate_histogram.png``, ``per_image.csv`` when renderings are scored, and ``config.yaml``.
"""

from __future__ import annotations

import csv
import io as _io
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError, DataFormatError
from ..io import write_json_atomic, write_text_atomic
from ..trajectory import Trajectory
from .trajectory_metrics import ASSOCIATION_MAX_DIFF_S, MIN_ALIGNMENT_POSES, TrajectoryEvaluation, evaluate_trajectory

SCHEMA = "blurbench.metrics.v1"


@dataclass
class EvalConfig:
    """Options of ``blurbench eval`` (units and defaults in each help text)."""

    alignment: str = field(default="se3", metadata={"help": "se3 (RGB-D), sim3 (monocular: Umeyama with scale) or none"})
    max_diff_s: float = field(default=ASSOCIATION_MAX_DIFF_S,
                              metadata={"help": "association: maximum timestamp difference, seconds"})
    offset_s: float = field(default=0.0, metadata={"help": "time offset added to the estimate's timestamps, seconds"})
    n_align: int | None = field(default=None, metadata={"help": "align on the first N associated poses only "
                                                                "(unset: all)"})
    rpe_delta: float = field(default=1.0, metadata={"help": "RPE pair spacing (frames, or metres with "
                                                           "rpe_unit=m)"})
    rpe_unit: str = field(default="f", metadata={"help": "RPE spacing unit: f (frames) or m (metres of reference "
                                                        "path)"})
    est_format: str | None = field(default=None, metadata={"help": "estimate format: tum, kitti, euroc "
                                                                   "(unset: detected)"})
    gt_format: str | None = field(default=None, metadata={"help": "ground-truth format (unset: detected)"})
    strict: bool = field(default=False, metadata={"help": "reject non-unit quaternions and repeated timestamps "
                                                          "instead of fixing them with a warning"})
    exposure_compensation: bool = field(default=False, metadata={"help": "renders: fit gt ≈ a·render + b per image "
                                                                         "and channel before scoring"})
    plots: bool = field(default=True, metadata={"help": "write the PNG plots"})


def load_trajectory(path: str | Path, fmt: str | None = None, strict: bool = False) -> Trajectory:
    """Read a trajectory in TUM, KITTI or EuRoC format (detected unless ``fmt`` is given)."""
    from .formats import read_trajectory

    return read_trajectory(Path(path), fmt=fmt, strict=strict)


def _versions() -> dict[str, str]:
    import matplotlib

    return {"blurbench": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "matplotlib": matplotlib.__version__}


def evaluate(est_path: str | Path | None, gt_path: str | Path | None, cfg: EvalConfig | None = None,
             renders: str | Path | None = None, gt_images: str | Path | None = None,
             keyframes: str | Path | None = None) -> dict[str, Any]:
    """Evaluate ``est_path`` against ``gt_path`` and/or ``renders`` against ``gt_images``; returns the
    ``metrics.json`` content (nothing is written).

    ``keyframes``: a file whose first column lists keyframe timestamps (seconds); the ATE of those poses alone
    is reported beside the full-trajectory figures (``keyframes`` block). ``renders`` / ``gt_images``: folders
    of rendered and ground-truth images matched by file name, scored with PSNR, SSIM, LPIPS and ST-LPIPS.
    """
    cfg = cfg or EvalConfig()
    if (est_path is None) != (gt_path is None):
        raise ConfigError("give both --est and --gt (or neither, to score renderings only)")
    if est_path is None and renders is None:
        raise ConfigError("nothing to evaluate: give --est and --gt, and/or --renders and --gt-images")
    out: dict[str, Any] = {"schema": SCHEMA, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                           "estimate": str(est_path) if est_path else None,
                           "ground_truth": str(gt_path) if gt_path else None}
    contract: dict[str, Any] = {}
    keys = ("ate_rmse_m", "ate_mean_m", "ate_median_m", "ate_std_m", "ate_min_m", "ate_max_m", "rpe_trans_rmse_m",
            "rpe_trans_mean_m", "rpe_rot_rmse_deg", "rpe_rot_mean_deg", "num_associated", "alignment", "scale")
    out.update({k: None for k in keys})
    out["_evaluation"] = None
    if est_path is not None:
        gt = load_trajectory(gt_path, cfg.gt_format, cfg.strict)
        est = load_trajectory(est_path, cfg.est_format, cfg.strict)
        res = evaluate_trajectory(gt, est, cfg.alignment, cfg.max_diff_s, cfg.offset_s, cfg.n_align, cfg.rpe_delta,
                                  cfg.rpe_unit)
        out.update(res.metrics())
        out["_evaluation"] = res
        contract.update(res.contract())
        contract["frame_subset"] = "all associated poses"
        if keyframes is not None:
            kf_t = _read_keyframe_times(Path(keyframes))
            keep = np.array([np.min(np.abs(kf_t - t)) <= cfg.max_diff_s for t in est.timestamps_s])
            if keep.sum() < MIN_ALIGNMENT_POSES["sim3"]:  # enough keyframe poses for any alignment
                raise DataFormatError(keyframes, f"only {int(keep.sum())} estimated poses lie within {cfg.max_diff_s} s "
                                      "of a keyframe timestamp",
                                      expected="keyframe timestamps (seconds) in the first column")
            kf = evaluate_trajectory(gt, Trajectory(est.timestamps_s[keep], est.T_wc[keep]), cfg.alignment,
                                     cfg.max_diff_s, cfg.offset_s, None, cfg.rpe_delta, cfg.rpe_unit)
            out["keyframes"] = kf.metrics()
            contract["keyframes"] = {"file": str(keyframes), "poses": kf.num_associated}
    out["renders"] = None
    for k in ("psnr_db", "ssim", "lpips", "st_lpips"):
        out[k] = None
    if renders is not None:
        from .images import evaluate_folders

        if gt_images is None:
            raise ConfigError("--renders needs --gt-images (the ground-truth images to compare with)")
        img = evaluate_folders(renders, gt_images, exposure_compensation=cfg.exposure_compensation)
        out["renders"] = img
        out["psnr_db"], out["ssim"], out["lpips"] = (img["mean"].get("psnr_db"), img["mean"].get("ssim"),
                                                     img["mean"].get("lpips"))
        out["st_lpips"] = img["mean"].get("st_lpips")
        contract["images"] = {"count": img["count"], "psnr": "masked to valid ground truth (all pixels here), "
                                                             "sRGB values in [0, 1]",
                              "ssim": "scikit-image structural_similarity: Gaussian window sigma 1.5, population "
                                      "moments, border of 5 px cropped",
                              "lpips": "AlexNet, inputs in [0, 1] mapped to [-1, 1]" if img["mean"].get("lpips")
                              is not None else f"unavailable: {img.get('lpips_note')}",
                              "st_lpips": ("shift-tolerant LPIPS (Ghildyal & Liu 2022), AlexNet, weights of "
                                           "stlpips-pytorch, inputs in [0, 1] mapped to [-1, 1]"
                                           if img["mean"].get("st_lpips") is not None
                                           else f"unavailable: {img.get('st_lpips_note')}"),
                              "exposure_compensation": ("per-image affine gt = a*render + b per channel"
                                                        if cfg.exposure_compensation else "none")}
    out["kind"] = "+".join(k for k, v in (("trajectory", est_path), ("renders", renders)) if v is not None)
    contract["versions"] = _versions()
    out["contract"] = contract
    return out


def _read_keyframe_times(path: Path) -> np.ndarray:
    vals = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            vals.append(float(s.split()[0].rstrip(",")))
        except ValueError:
            raise DataFormatError(path, f"not a timestamp: {s.split()[0]!r}", line=lineno,
                                  expected="keyframe timestamps (seconds) in the first column") from None
    if not vals:
        raise DataFormatError(path, "no keyframe timestamps", expected="keyframe timestamps in the first column")
    return np.asarray(vals)


def write_results(result: dict[str, Any], out_dir: str | Path, plots: bool = True) -> list[Path]:
    """Write ``metrics.json`` (atomically), the plots and ``per_image.csv`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res: TrajectoryEvaluation | None = result["_evaluation"]
    serial = {k: v for k, v in result.items() if not k.startswith("_")}
    written = [out / "metrics.json"]
    if plots and res is not None:
        from .plots import write_trajectory_plots

        written += write_trajectory_plots(res, out)
        serial["plots"] = [p.name for p in written[1:]]
    rows = (result.get("renders") or {}).get("rows")
    if rows:
        buf = _io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        write_text_atomic(out / "per_image.csv", buf.getvalue())
        written.append(out / "per_image.csv")
    write_json_atomic(out / "metrics.json", serial)
    return written


def run_eval(est_path: str | Path | None, gt_path: str | Path | None, out_dir: str | Path,
             cfg: EvalConfig | None = None, renders: str | Path | None = None, gt_images: str | Path | None = None,
             keyframes: str | Path | None = None) -> tuple[dict[str, Any], list[Path]]:
    """``blurbench eval --out DIR``: :func:`evaluate`, :func:`write_results` (plots when ``cfg.plots``) and the
    effective configuration with its inputs as ``config.yaml``; returns the result and the files written."""
    from ..config import write_config

    cfg = cfg or EvalConfig()
    result = evaluate(est_path, gt_path, cfg, renders=renders, gt_images=gt_images, keyframes=keyframes)
    written = write_results(result, out_dir, plots=cfg.plots)
    inputs = {"est": est_path, "gt": gt_path, "renders": renders, "gt_images": gt_images, "keyframes": keyframes}
    write_config(Path(out_dir) / "config.yaml", cfg,
                 extra={k: None if v is None else str(v) for k, v in inputs.items()})
    return result, written + [Path(out_dir) / "config.yaml"]


def format_table(result: dict[str, Any]) -> str:
    """A human-readable summary for the terminal."""
    def f(v, unit="", digits=4):
        return "n/a" if v is None else (f"{v:.{digits}f}{unit}" if isinstance(v, float) else f"{v}{unit}")

    lines = []
    if result.get("estimate"):
        c = result["contract"]
        lines += [f"estimate      {result['estimate']}", f"ground truth  {result['ground_truth']}",
                  f"associated    {result['num_associated']} poses (max diff {c['association']['max_diff_s']} s)",
                  f"alignment     {result['alignment']}" + (f", scale {result['scale']:.6f}"
                                                            if result["alignment"] == "sim3" else ""), ""]
    lines.append(f"{'metric':<22}{'value':>14}")
    if result.get("estimate"):
        lines += [f"{'ATE RMSE':<22}{f(result['ate_rmse_m'], ' m'):>14}",
                  f"{'ATE mean':<22}{f(result['ate_mean_m'], ' m'):>14}",
                  f"{'ATE median':<22}{f(result['ate_median_m'], ' m'):>14}",
                  f"{'ATE max':<22}{f(result['ate_max_m'], ' m'):>14}",
                  f"{'RPE trans RMSE':<22}{f(result['rpe_trans_rmse_m'], ' m'):>14}",
                  f"{'RPE rot RMSE':<22}{f(result['rpe_rot_rmse_deg'], ' deg', 3):>14}"]
        if result.get("keyframes"):
            lines.append(f"{'ATE RMSE (keyframes)':<22}{f(result['keyframes']['ate_rmse_m'], ' m'):>14}")
    if result.get("renders") is not None:
        lines += [f"{'images':<22}{result['renders']['count']:>14}",
                  f"{'PSNR':<22}{f(result['psnr_db'], ' dB', 2):>14}", f"{'SSIM':<22}{f(result['ssim']):>14}",
                  f"{'LPIPS':<22}{f(result['lpips']):>14}"]
        note = result["renders"].get("lpips_note")
        if result["lpips"] is None and note:
            lines.append(f"  {note}" if note.startswith("LPIPS") else f"  LPIPS unavailable: {note}")
        lines.append(f"{'ST-LPIPS':<22}{f(result.get('st_lpips')):>14}")
        note = result["renders"].get("st_lpips_note")
        if result.get("st_lpips") is None and note:
            lines.append(f"  {note}" if note.startswith("ST-LPIPS") else f"  ST-LPIPS unavailable: {note}")
    return "\n".join(lines)
