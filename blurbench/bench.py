"""Benchmarks (not tests): they print figures; targets are stated beside them.

``bench_synth``: blurred frames per second at 640×480 with 16 sub-frames through the re-projection path
(target on the 2-core reference machine: ≥ 3 frames/s), and peak resident memory.
"""

from __future__ import annotations

import os
import platform
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

DEFAULT_BENCH_SEQ = ("../shared/data/7scenes_redkitchen", "../../shared/data/7scenes_redkitchen")


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


def bench_synth(seq: str | None = None, frames: int = 24, subframes: int = 16, device: str = "cpu",
                repeats: int = 3, workers: tuple[int, ...] | None = None) -> dict[str, Any]:
    """Time ``repeats`` runs of ``frames`` blurred frames (after a warm-up) for each worker count and report the
    best and the median rate side by side: these machines are noisy, and the best run is the closest to the
    code's own cost. ``workers`` defaults to 1 and the number of CPUs."""
    from .datasets import open_sequence
    from .datasets.tum import export_tum
    from .synth import SynthConfig, synthesize

    tmp = tempfile.TemporaryDirectory(prefix="blurbench-bench-")
    if seq is None:
        seq = next((p for p in DEFAULT_BENCH_SEQ if Path(p).is_dir()), None)
    label = seq
    if seq is None:  # no real data: export the demo scene at 640x480 (rendering is not timed)
        demo = open_sequence("demo", width=640, height=480, num_frames=frames + 2)
        seq = str(export_tum(demo, Path(tmp.name) / "demo640"))
        label = "demo scene exported at 640x480 (TUM layout)"
    s = open_sequence(seq)
    if (s.intrinsics.width, s.intrinsics.height) != (640, 480):
        raise ValueError(f"bench synth wants 640x480 input; {seq} is {s.intrinsics.width}x{s.intrinsics.height}")
    if workers is None:
        workers = tuple(sorted({1, max(os.cpu_count() or 1, 1)}))
    # warm-up on one frame (imports, allocator), then the timed runs
    synthesize(s, SynthConfig(subframes=2, max_frames=1, start=1, source="reprojection", device=device,
                              preview=False), Path(tmp.name) / "warm", progress=False)
    rows = []
    for w in workers:
        cfg = SynthConfig(subframes=subframes, exposure=1.0, max_frames=frames, start=1, source="reprojection",
                          device=device, workers=w, preview=False)
        runs = []
        for r in range(max(repeats, 1)):
            t0 = time.perf_counter()
            synthesize(s, cfg, Path(tmp.name) / f"run{w}-{r}", progress=False)
            runs.append(time.perf_counter() - t0)
        rates = sorted(frames / dt for dt in runs)
        rows.append({"workers": w, "seconds": [round(v, 3) for v in runs],
                     "frames_per_s_best": round(rates[-1], 3), "frames_per_s_median": round(rates[len(rates) // 2], 3)})
    tmp.cleanup()
    return {"bench": "synth", "input": label, "resolution": [640, 480], "subframes": subframes, "frames": frames,
            "path": "reprojection", "device": device, "repeats": repeats, "runs": rows,
            "target_frames_per_s": 3.0, "peak_rss_mb": round(_peak_rss_mb(), 1),
            "peak_rss_worker_mb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0, 1),
            "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "machine": platform.machine()}


FR2_XYZ_GT = ("../shared/data/tum_groundtruth/slucam/fr2_xyz/groundtruth.txt",
              "../../shared/data/tum_groundtruth/slucam/fr2_xyz/groundtruth.txt")


def bench_eval(gt: str | None = None, repeats: int = 3, seed: int = 0) -> dict[str, Any]:
    """ATE with association and Sim(3) alignment of a ground truth against a perturbed copy of itself (noise
    on positions and rotations, timestamps shifted by 1 ms, a similarity applied), ours and evo's side by side
    in one run; both include reading the two files. Target: ours at least as fast as evo."""
    import numpy as np

    from .evaluation.trajectory_metrics import evaluate_trajectory
    from .geometry import make_T, rotation_exp
    from .trajectory import read_tum_trajectory, write_tum_trajectory

    gt = gt or next((p for p in FR2_XYZ_GT if Path(p).is_file()), None)
    if gt is None:
        raise ValueError("bench eval needs the fr2_xyz ground truth (../shared/data/tum_groundtruth/slucam/fr2_xyz/"
                         "groundtruth.txt) or --gt FILE")
    tmp = tempfile.TemporaryDirectory(prefix="blurbench-bench-eval-")
    ref = read_tum_trajectory(gt)
    rng = np.random.default_rng(seed)
    S = make_T(rotation_exp(np.array([0.05, -0.1, 0.2])), np.array([0.3, -0.2, 0.1]))
    T = ref.T_wc.copy()
    T[:, :3, 3] = 0.8 * T[:, :3, 3] + rng.normal(0, 0.01, (len(T), 3))
    T = S @ T @ np.stack([make_T(rotation_exp(w), np.zeros(3)) for w in rng.normal(0, 0.002, (len(T), 3))])
    est_path = Path(tmp.name) / "est.txt"
    write_tum_trajectory(est_path, ref.timestamps_s + 0.001, T)

    def ours():
        r = evaluate_trajectory(read_tum_trajectory(gt), read_tum_trajectory(est_path), alignment="sim3")
        return r.ate["rmse"], r.num_associated

    rows = {"ours": ours}
    try:
        from evo.core import metrics, sync
        from evo.tools import file_interface

        def evo():
            a = file_interface.read_tum_trajectory_file(gt)
            b = file_interface.read_tum_trajectory_file(str(est_path))
            a, b = sync.associate_trajectories(a, b, max_diff=0.01)
            b.align(a, correct_scale=True)
            ape = metrics.APE(metrics.PoseRelation.translation_part)
            ape.process_data((a, b))
            return ape.get_statistic(metrics.StatisticsType.rmse), a.num_poses

        rows["evo"] = evo
    except ImportError:
        pass
    out: dict[str, Any] = {"bench": "eval", "ground_truth": gt, "poses": len(ref), "alignment": "sim3",
                           "repeats": repeats}
    for name, fn in rows.items():
        times, val = [], None
        for _ in range(max(repeats, 1)):
            t0 = time.perf_counter()
            val = fn()
            times.append(time.perf_counter() - t0)
        out[name] = {"seconds_best": round(min(times), 4), "seconds_median": round(sorted(times)[len(times) // 2], 4),
                     "ate_rmse_m": val[0], "num_associated": val[1]}
    if "evo" in out:
        out["speedup_vs_evo"] = round(out["evo"]["seconds_best"] / out["ours"]["seconds_best"], 2)
        out["ate_difference_m"] = abs(out["evo"]["ate_rmse_m"] - out["ours"]["ate_rmse_m"])
        out["note"] = ("the fr2 ground truth repeats a few timestamps; we keep the first pose of each (with a "
                       "warning), evo keeps both, hence differences of ~1e-9 m on poses matched to them")
    else:
        out["evo"] = "not installed (pip install evo to compare)"
    out["target"] = "ours at least as fast as evo"
    tmp.cleanup()
    return out


def bench_metrics(repeats: int = 3) -> dict[str, Any]:
    """Time per classical metric and for the whole offline panel on a 640x480 photograph, and the ratio to the
    reference implementation where one is installed, measured side by side. Target: the panel ≤ 1.5 s per image;
    every metric at least as fast as its reference."""
    import cv2
    import numpy as np
    import skimage.data

    from .metrics import create_metric, list_metrics
    from .metrics.registry import prepare

    img = cv2.resize(skimage.data.astronaut(), (640, 480), interpolation=cv2.INTER_AREA)
    grey = prepare(img, "grey", "srgb")
    refs: dict[str, Any] = {}
    try:
        from skimage.measure import blur_effect

        refs["blur_effect"] = lambda: blur_effect(grey)
    except ImportError:
        pass
    try:
        import cpbd

        grey255 = np.round(grey * 255).astype(np.uint8)
        refs["cpbd"] = lambda: cpbd.compute(grey255)
    except ImportError:
        pass

    def best(fn) -> float:
        fn()
        ts = []
        for _ in range(max(repeats, 1)):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts)

    rows = []
    total = 0.0
    for spec in list_metrics():
        if spec.family == "deep" or not spec.available()[0]:
            continue
        m = create_metric(spec.name)
        try:
            t = best(lambda: m(img))
        except Exception as e:  # recorded, never stops the benchmark
            rows.append({"metric": spec.name, "error": f"{type(e).__name__}: {e}"})
            continue
        total += t
        row: dict[str, Any] = {"metric": spec.name, "ms": round(1000 * t, 2)}
        if spec.name in refs:
            tr = best(refs[spec.name])
            row.update(reference_ms=round(1000 * tr, 2), speedup_vs_reference=round(tr / t, 2))
        rows.append(row)
    return {"bench": "metrics", "image": "scikit-image astronaut, 640x480", "metrics": len(rows),
            "panel_seconds": round(total, 3), "target_panel_seconds": 1.5, "rows": rows,
            "cpu_count": os.cpu_count(), "machine": platform.machine()}


STUDY_CONFIG = Path(__file__).resolve().parents[1] / "reports" / "study" / "config.yaml"
"""The detector study's recorded inputs (``pairs:`` relative to the checkout): ``bench score``'s default images."""


def study_images(config: str | Path = STUDY_CONFIG) -> tuple[list[Path], list[str]]:
    """The images of the pairs ``reports/study`` was made from (``config.yaml``'s ``pairs``, relative to the
    checkout): ``(files, pair sources)``."""
    import yaml

    from .errors import DataMissingError
    from .metrics.rank import load_pairs

    config = Path(config)
    srcs = [str(s) for s in (yaml.safe_load(config.read_text()) or {}).get("pairs") or []]
    root = config.resolve().parents[2]
    paths = [Path(s) if Path(s).is_absolute() else root / s for s in srcs]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise DataMissingError(f"the study's pair datasets are not on disk: {', '.join(missing)}",
                               hint="make them with `bash reports/study.sh` (about 10 minutes), or give --pairs DIR")
    return sorted({f for p in paths for pr in load_pairs(p) for f in (pr.sharp, pr.blur)}), srcs


def _same_scores(a: list[list[Any]], b: list[list[Any]]) -> bool:
    """Bit-equal score tables (None where undefined; NaN equals NaN)."""
    def same(x, y):
        return x == y or (isinstance(x, float) and isinstance(y, float) and x != x and y != y)

    return len(a) == len(b) and all(len(r) == len(q) and all(map(same, r, q)) for r, q in zip(a, b))


def bench_score(pairs: list[str] | None = None, images: list[str] | None = None, workers: tuple[int, ...] = (1, 2),
                executor: str = "processes", scheduler: str | None = None, metrics: list[str] | None = None,
                limit: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Score the same images (default: the study's pairs, :func:`study_images`; or ``pairs`` datasets, or
    ``images`` files / folders) with the offline panel (or ``metrics``), cache off, once per worker count of
    ``workers`` on ``executor``, side by side in one run. Per row: images/s over the whole call (executor start-up
    and worker imports included), the start-up alone, and the speed-up over the first row; the scores of every
    row must equal the first's (``identical_scores``). Target: ≥ 1.7× with 2 workers on 2 cores."""
    from .executor import open_executor
    from .metrics.rank import load_pairs
    from .metrics.scoring import collect_images, offline_panel, score_files

    if images:
        files, label = collect_images(images), {"images": list(images)}
    elif pairs:
        files = sorted({f for src in pairs for pr in load_pairs(src) for f in (pr.sharp, pr.blur)})
        label = {"pairs": list(pairs)}
    else:
        files, srcs = study_images()
        label = {"pairs": srcs, "from": "reports/study/config.yaml"}
    if limit:
        files = files[:limit]
    names = list(metrics) if metrics else offline_panel()
    rows: list[dict[str, Any]] = []
    first = None
    for w in workers:
        t0 = time.perf_counter()
        with open_executor(executor, w, scheduler) as ex:
            started = time.perf_counter() - t0
            scored = score_files(files, names, workers=w, cache=None, progress=progress, executor=ex)
        wall = time.perf_counter() - t0
        values = [[r[m] for m in names] for r in scored]
        first = values if first is None else first
        row = {"executor": executor, "workers": w, "threads_per_worker": 1, "images": len(files),
               "seconds": round(wall, 3), "startup_s": round(started, 3), "images_per_s": round(len(files) / wall, 4),
               "identical_scores": _same_scores(values, first)}
        row["speedup_vs_first"] = round(row["images_per_s"] / rows[0]["images_per_s"], 3) if rows else 1.0
        rows.append(row)
    return {"bench": "score", "input": label, "images": len(files), "metrics": names, "executor": executor,
            "scheduler": scheduler, "cache": False, "rows": rows,
            "ratio": rows[-1]["speedup_vs_first"] if len(rows) > 1 else None,
            "identical_scores": all(r["identical_scores"] for r in rows),
            "target": "images/s with 2 workers >= 1.7x the single worker's on 2 cores (dask LocalCluster)",
            "cpu_count": os.cpu_count(), "machine": platform.machine()}
