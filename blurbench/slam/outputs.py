"""What a SLAM run writes into its output folder (every file atomically):

``trajectory.txt`` (every frame, TUM), ``keyframes.txt``, ``map.ply``, ``frames.csv`` (one
:class:`~blurbench.slam.records.FrameRecord` a row), ``renders/`` + ``renders_gt/`` (keyframes) and
``renders_heldout/`` + ``renders_heldout_gt/`` (held-out views at their estimated poses), ``posegraph.json`` +
``keyframe_images/`` (:func:`write_posegraph`: the camera, keyframes and pose-graph edges that
:mod:`blurbench.slam.export` turns into COLMAP and g2o files), ``metrics.json``
(:func:`blurbench.evaluation.run.evaluate`, when there is a ground truth) and ``runtime.json``.

:class:`RunOutputs` (``RunOutputs(out, cfg, seq, indices, loader, device)``) writes them from the run's
:class:`~blurbench.slam.backend.MapBackend` and records: :meth:`RunOutputs.write` (all of them; ``partial`` for an
interrupted run: no evaluation), :func:`trajectory` (timestamps and poses of every frame).
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
import platform
import resource
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..io import write_image, write_json_atomic, write_text_atomic
from ..native import kernel_status as native_kernel_status
from .config import SlamConfig
from .export import POSEGRAPH_SCHEMA
from .keyframes import is_heldout
from .records import FrameRecord

FRAMES_CSV_COLUMNS = ["index", "timestamp_s", "name", "detector_score", "sharpness", "threshold", "class",
                      "laplacian_ratio", "tracked", "track_ok", "track_residual", "inlier_ratio", "keyframe",
                      "ref_keyframe", "time_s", "route_s", "track_s", "keyframe_s", "exposure_fraction"]


def trajectory(backend, records: list[FrameRecord]) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps ``[N]`` and poses ``[N, 4, 4]`` of every processed frame (through their keyframes)."""
    ts = np.array([r.timestamp_s for r in records])
    return ts, np.stack([backend.pose_of(r) for r in records])


def write_posegraph(out: Path, backend, K: np.ndarray, width: int, height: int) -> None:
    """``posegraph.json`` and ``keyframe_images/<kf>.png``: the pinhole camera at the processing size (``K``,
    ``width x height``, undistorted), one node per keyframe (id, frame index, timestamp, input name, its image, final
    ``T_wc``) and every pose-graph edge (``i``, ``j``, kind, ``T_i_j``, information over ``(ρ, ω)``, see
    :mod:`blurbench.slam.posegraph`); the images are the keyframes' input frames at the processing size."""
    nodes = []
    for kf in backend.keyframes:
        fr = backend.kf_frames.get(kf.kf_id)
        image = None
        if fr is not None:
            image = f"keyframe_images/{kf.kf_id:05d}.png"
            write_image(out / image, fr.rgb)
        nodes.append({"id": kf.kf_id, "frame_index": kf.frame_index, "timestamp_s": kf.timestamp_s,
                      "name": None if fr is None else fr.name, "image": image, "T_wc": np.asarray(kf.T_wc).tolist()})
    edges = [{"i": e.i, "j": e.j, "kind": e.kind, "T_i_j": np.asarray(e.T_i_j).tolist(),
              "information": np.asarray(e.information).tolist()} for e in backend.graph.edges]
    write_json_atomic(out / "posegraph.json", {
        "schema": POSEGRAPH_SCHEMA,  # the reader, blurbench.slam.export.load_run_graph, owns the format
        "camera": {"model": "PINHOLE", "width": int(width), "height": int(height), "fx": float(K[0, 0]),
                   "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])},
        "information_order": "rho_omega", "nodes": nodes, "edges": edges})


def frames_csv(records: list[FrameRecord]) -> str:
    """``frames.csv``'s text."""
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(FRAMES_CSV_COLUMNS)

    def f(v, nd=6):
        return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else round(float(v), nd)

    for r in records:
        w.writerow([r.index, f"{r.timestamp_s:.6f}", r.name, f(r.detector_score), f(r.sharpness),
                    f(r.threshold), r.frame_class, f(r.laplacian_ratio), int(r.tracked), int(r.track_ok),
                    f(r.track_residual), f(r.inlier_ratio), int(r.keyframe), r.ref_kf, f(r.time_s, 4),
                    f(r.stage_s.get("route"), 4), f(r.stage_s.get("track"), 4), f(r.stage_s.get("keyframe"), 4),
                    f(r.exposure_fraction, 4)])
    return buf.getvalue()


class RunOutputs:
    """The output folder ``out`` of a run of ``cfg`` on the processed frames ``indices`` of ``seq``."""

    def __init__(self, out: Path, cfg: SlamConfig, seq, indices: list[int], loader, device):
        self.out = Path(out)
        self.cfg = cfg
        self.seq = seq
        self.indices = indices
        self.loader = loader
        self.device = device

    def write(self, backend, records: list[FrameRecord], runtime: dict[str, Any], partial: bool
              ) -> dict[str, Any] | None:
        """Everything; returns ``metrics.json``'s content (None when partial or without a ground truth).
        runtime: what :meth:`write_runtime` takes besides ``partial``."""
        from ..trajectory import write_tum_trajectory

        out = self.out
        ts, T = trajectory(backend, records)
        write_tum_trajectory(out / "trajectory.txt", ts, T)
        kts = np.array([kf.timestamp_s for kf in backend.keyframes])
        write_tum_trajectory(out / "keyframes.txt", kts, np.stack([kf.T_wc for kf in backend.keyframes]))
        backend.gmap.write_ply(out / "map.ply")
        write_posegraph(out, backend, self.loader.K, self.cfg.width, self.cfg.height)
        write_text_atomic(out / "frames.csv", frames_csv(records))
        renders = None
        if self.cfg.write_renders:
            renders = self.write_renders(backend, records)
        metrics = None if partial else self.evaluate(renders, records, len(backend.keyframes))
        self.write_runtime(backend, records, partial, **runtime)
        return metrics

    def write_renders(self, backend, records: list[FrameRecord]) -> dict[str, Path] | None:
        """``renders/<kf>.png`` (the map at each keyframe's final pose, exposure applied) and, where the sequence
        has a sharp ground truth (synthesized blur) or the frame is sharp by construction, ``renders_gt/``."""
        rdir, gdir = self.out / "renders", self.out / "renders_gt"
        has_gt = False
        for kf in backend.keyframes:
            out = backend.render(kf.T_wc)
            a, b = kf.exposure[0].to(out.rgb), kf.exposure[1].to(out.rgb)
            img = (torch.exp(a) * out.rgb + b).clamp(0, 1)
            name = f"{kf.kf_id:05d}"
            write_image(rdir / f"{name}.png", (img * 255).round().byte().cpu().numpy())
            fr = backend.kf_frames.get(kf.kf_id)
            if fr is not None and fr.sharp is not None:
                write_image(gdir / f"{name}.png", fr.sharp)
                has_gt = True
        out = {"renders": rdir, "gt": gdir} if has_gt else {}
        held = self.write_heldout_renders(backend, records)
        if held:
            out.update(held)
        return out or None

    def write_heldout_renders(self, backend, records: list[FrameRecord]) -> dict[str, Path] | None:
        """``renders_heldout/<frame>.png``: the map (raw colours, no exposure) at the estimated pose of every held-out
        frame that has a sharp ground truth, and ``renders_heldout_gt/`` that ground truth."""
        if not self.cfg.heldout_every:
            return None
        rdir, gdir = self.out / "renders_heldout", self.out / "renders_heldout_gt"
        n = 0
        for rec in records:
            if not is_heldout(rec.index, self.cfg.heldout_every):
                continue
            frame = self.seq[self.indices[rec.index]]
            if not frame.has_sharp:
                continue
            fr = self.loader.load(frame, self.indices[rec.index])
            out = backend.render(backend.pose_of(rec))
            name = f"{rec.index:06d}"
            write_image(rdir / f"{name}.png", (out.rgb.clamp(0, 1) * 255).round().byte().cpu().numpy())
            write_image(gdir / f"{name}.png", fr.sharp)
            n += 1
        return {"heldout": rdir, "heldout_gt": gdir} if n else None

    def evaluate(self, renders, records: list[FrameRecord], n_keyframes: int) -> dict[str, Any] | None:
        """``metrics.json`` (and ``eval/groundtruth.txt``) against the sequence's poses and sharp images."""
        from ..datasets.base import data_kind
        from ..evaluation.run import EvalConfig, evaluate, write_results
        from ..trajectory import write_tum_trajectory

        gt_T = [self.seq[self.indices[r.index]].T_wc for r in records]
        have = [g is not None for g in gt_T]
        if sum(have) < 3 and renders is None:
            return None
        ev = self.out / "eval"
        ev.mkdir(exist_ok=True)
        gt_path = None
        if sum(have) >= 3:
            ts = np.array([r.timestamp_s for r, h in zip(records, have) if h])
            write_tum_trajectory(ev / "groundtruth.txt", ts, np.stack([g for g in gt_T if g is not None]))
            gt_path = ev / "groundtruth.txt"
        cfg = EvalConfig(alignment="se3", max_diff_s=0.005, exposure_compensation=True)
        kf_renders = renders is not None and "renders" in renders
        if gt_path is None and not kf_renders:
            return None
        res = evaluate(self.out / "trajectory.txt" if gt_path else None, gt_path, cfg,
                       renders=renders["renders"] if kf_renders else None,
                       gt_images=renders["gt"] if kf_renders else None,
                       keyframes=self.out / "keyframes.txt" if gt_path and n_keyframes >= 3 else None)
        if renders is not None and "heldout" in renders:
            res["heldout"] = score_heldout(renders["heldout"], renders["heldout_gt"])
        res["contract"]["frame_subset"] = ("all frames; keyframes block: keyframe poses only" if gt_path else
                                           "keyframe renders only")
        res["contract"]["resolution"] = f"{self.cfg.width}x{self.cfg.height}"
        res["contract"]["device"] = str(self.device)
        res["contract"]["ground_truth_pose"] = "mid-exposure pose of each frame (the sequence's T_wc)"
        res["contract"]["data_kind"] = data_kind(self.seq)
        res["contract"]["system"] = "blurbench slam"
        if "heldout" in res:
            every = self.cfg.heldout_every
            res["contract"]["heldout"] = (f"every {every}th frame (k mod {every} = {every // 2}) is never a keyframe; "
                                          "the map is rendered at its estimated pose and scored against the sharp "
                                          "ground truth, with a per-image affine exposure fit (psnr_db, ssim) and "
                                          "without (*_raw)")
        write_results(res, self.out)
        return json.loads((self.out / "metrics.json").read_text())

    def write_runtime(self, backend, records: list[FrameRecord], partial: bool, *, wall_s: float,
                      stage_s: dict[str, float], detector, exposure_fraction: float, frame_period_s: float) -> None:
        """``runtime.json``: counts, timings per stage, memory, device, versions."""
        counts: dict[str, int] = {}
        for r in records:
            counts[r.frame_class] = counts.get(r.frame_class, 0) + 1
        n = len(records)
        info = {
            "schema": "blurbench.slam.runtime.v1", "partial": partial, "frames": n,
            "keyframes": len(backend.keyframes), "gaussians": len(backend.gmap), "loops": backend.loops,
            "classes": counts, "wall_s": round(wall_s, 3), "fps": round(n / max(wall_s, 1e-9), 4),
            "stage_s": {k: round(v, 3) for k, v in stage_s.items()},
            "mapping_iterations": backend.mapper.iterations_done,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            "device": str(self.device), "threads": torch.get_num_threads(),
            "native_kernels": native_kernel_status(),
            "resolution": [self.cfg.width, self.cfg.height], "blur_handling": self.cfg.blur_handling,
            "detector": None if detector is None else {
                "metric": detector.metric, "calibrated_threshold": detector.threshold,
                "blurry_when": detector.blurry_when, "source": detector.source,
                "policy": self.cfg.frontend.policy_options(detector)},
            "exposure_fraction": exposure_fraction, "frame_period_s": frame_period_s,
            "versions": {"blurbench": __version__, "python": platform.python_version(), "torch": torch.__version__,
                         "numpy": np.__version__},
        }
        if self.device.type == "cuda":
            info["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(self.device) / 2 ** 20, 1)
        write_json_atomic(self.out / "runtime.json", info)


def score_heldout(renders: Path, gt: Path) -> dict[str, Any]:
    """Held-out views with and without a per-image exposure fit (``metrics.json`` ``heldout`` block)."""
    from ..evaluation.images import evaluate_folders

    fit = evaluate_folders(renders, gt, exposure_compensation=True)
    raw = evaluate_folders(renders, gt, exposure_compensation=False, perceptual=False)  # its PSNR / SSIM only
    return {"count": fit["count"], "psnr_db": fit["mean"].get("psnr_db"), "ssim": fit["mean"].get("ssim"),
            "lpips": fit["mean"].get("lpips"), "st_lpips": fit["mean"].get("st_lpips"),
            "st_lpips_note": fit.get("st_lpips_note"), "psnr_raw_db": raw["mean"].get("psnr_db"),
            "ssim_raw": raw["mean"].get("ssim"),
            "per_image": [{"name": r.get("name"), "psnr_db": r.get("psnr_db"), "psnr_raw_db": q.get("psnr_db"),
                           "st_lpips": r.get("st_lpips")}
                          for r, q in zip(fit["rows"], raw["rows"])]}
