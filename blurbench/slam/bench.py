"""``blurbench bench slam``: the SLAM targets of the issue, measured side by side in one run (a benchmark, not a
test). Every configuration runs in a fresh child process so that its peak memory is its own.

Rows (JSON): ``{"sequence", "system", "frames", "ate_rmse_m", "ate_kf_rmse_m", "psnr_db", "ssim", "fps",
"peak_rss_mb", "classes", ...}`` for

- the demo scene with synthesized mixed blur: ours (detector routing with the default relative threshold and with
  the detector's fixed calibrated one; tracking deblurred frames on the deblurrer's output instead of the
  observation; keyframe poses refined through the map), ``--blur-handling off``, ``--blur-handling all``, and
  OpenCV's RGB-D odometry chained frame to frame;
- ``7scenes_redkitchen`` (500 real frames, when ``shared_data`` has it): ours and OpenCV's odometry;

followed by a ``"targets"`` row that checks the issue's targets on those figures.
"""

from __future__ import annotations

import multiprocessing as mp
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _ate(ts: np.ndarray, T: np.ndarray, seq) -> float:
    from ..evaluation.trajectory_metrics import evaluate_trajectory
    from ..trajectory import Trajectory

    gt = seq.trajectory()
    res = evaluate_trajectory(gt, Trajectory(ts, T), "se3", 0.005, 0.0, None, 1.0, "f")
    return float(res.metrics()["ate_rmse_m"])


def _run_ours(spec: str, out: str, options: dict[str, Any], demo: dict[str, Any] | None) -> dict[str, Any]:
    from ..config import build_config
    from . import DemoInput, SlamConfig, open_slam_input, run_slam

    cfg = build_config(SlamConfig, options)
    seq = open_slam_input(spec, out, cfg.width, cfg.height, DemoInput(**(demo or {})), progress=False)
    t0 = time.perf_counter()
    res = run_slam(seq, cfg, out, progress=False)
    wall = time.perf_counter() - t0
    m = res.metrics or {}
    import json

    rt = json.loads((Path(out) / "runtime.json").read_text())
    return {"frames": res.frames, "keyframes": res.keyframes, "gaussians": res.gaussians, "loops": res.loops,
            "ate_rmse_m": m.get("ate_rmse_m"), "ate_kf_rmse_m": (m.get("keyframes") or {}).get("ate_rmse_m"),
            "psnr_db": m.get("psnr_db"), "ssim": m.get("ssim"), "fps": round(res.frames / wall, 3),
            "classes": rt.get("classes"), "stage_s": rt.get("stage_s")}


def _run_opencv(spec: str, out: str, options: dict[str, Any], demo: dict[str, Any] | None) -> dict[str, Any]:
    from . import DemoInput, open_slam_input
    from .baseline import opencv_rgbd_odometry

    w, h = options.get("width", 320), options.get("height", 240)
    seq = open_slam_input(spec, out, w, h, DemoInput(**(demo or {})), progress=False)
    t0 = time.perf_counter()
    ts, T = opencv_rgbd_odometry(seq, width=w, height=h, max_frames=options.get("max_frames"))[:2]
    wall = time.perf_counter() - t0
    return {"frames": len(ts), "ate_rmse_m": _ate(ts, T, seq), "fps": round(len(ts) / wall, 3)}


def _child(fn_name, args, q):
    try:
        fn = {"ours": _run_ours, "opencv": _run_opencv}[fn_name]
        row = fn(*args)
        row["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
        q.put(("ok", row))
    except BaseException as e:  # report, never hang the parent
        import traceback

        q.put(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))


def _isolated(fn_name: str, *args) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(fn_name, args, q))
    p.start()
    status, res = q.get()
    p.join()
    if status != "ok":
        return {"error": res}
    return res


def bench_slam(shared_data: str | Path | None = None, demo_frames: int = 90, kitchen_frames: int = 500,
               work: str | Path | None = None, quick: bool = False, threads: int | None = None) -> list[dict]:
    """Run every configuration (module docstring); ``quick`` shortens everything for a smoke run."""
    if quick:
        demo_frames, kitchen_frames = min(demo_frames, 30), min(kitchen_frames, 30)
    work = Path(work) if work else Path(tempfile.mkdtemp(prefix="blurbench-bench-slam-"))
    base: dict[str, Any] = {"width": 320, "height": 240}
    if threads:
        base["threads"] = threads
    demo = {"frames": demo_frames, "blur": "mixed"}
    rows = []
    demo_runs = [("ours", "detector/relative", {"threshold": "relative"}),
                 ("ours", "detector/fixed", {"threshold": "fixed"}),
                 ("ours", "tracked on deblurred", {"track_on": "deblurred"}),
                 ("ours", "keyframe poses refined through the map", {"mapping.optimize_poses": True}),
                 ("ours", "blur-handling off", {"blur_handling": "off"}),
                 ("ours", "blur-handling all", {"blur_handling": "all"}),
                 ("opencv", "cv2.Odometry RGB-D (frame to frame)", {})]
    shared = Path(shared_data) if shared_data else None
    from . import DemoInput, open_slam_input

    # every demo run reads the same synthesized input, made once here
    demo_seq = open_slam_input("demo", work / "demo", base["width"], base["height"], DemoInput(**demo),
                               progress=False)
    demo_path = str(demo_seq.root)
    for kind, label, opts in demo_runs:
        out = work / ("demo-" + label.split(" (")[0].replace("/", "-").replace(" ", "_"))
        row = _isolated(kind, demo_path, str(out), {**base, **opts}, None)
        rows.append({"sequence": f"demo (mixed blur, {demo_frames} frames)", "system": label, **row})
    kitchen = shared / "7scenes_redkitchen" if shared else None
    if kitchen is not None and kitchen.is_dir():
        opts = {**base, "max_frames": kitchen_frames}
        for kind, label in (("ours", "detector/relative"), ("opencv", "cv2.Odometry RGB-D (frame to frame)")):
            row = _isolated(kind, str(kitchen), str(work / f"kitchen-{kind}"), opts, None)
            rows.append({"sequence": f"7scenes_redkitchen ({kitchen_frames} frames)", "system": label, **row})
    rows.append(_targets(rows))
    return rows


def _targets(rows: list[dict]) -> dict[str, Any]:
    def get(seq_prefix, system, key):
        for r in rows:
            if r["sequence"].startswith(seq_prefix) and r["system"] == system:
                return r.get(key)
        return None

    cv = "cv2.Odometry RGB-D (frame to frame)"
    ours = "detector/relative"  # the default configuration
    d_ate, d_psnr = get("demo", ours, "ate_rmse_m"), get("demo", ours, "psnr_db")
    checks: dict[str, Any] = {}

    def check(name, ok_value):
        checks[name] = None if ok_value is None else bool(ok_value)

    check("demo ATE <= 1.5 cm", None if d_ate is None else d_ate <= 0.015)
    check("demo keyframe PSNR >= 28 dB", None if d_psnr is None else d_psnr >= 28.0)
    k_ate = get("7scenes", ours, "ate_rmse_m")
    check("redkitchen ATE <= 5 cm", None if k_ate is None else k_ate <= 0.05)
    for seq in ("demo", "7scenes"):
        a, b = get(seq, ours, "ate_rmse_m"), get(seq, cv, "ate_rmse_m")
        check(f"{seq}: ATE below cv2.Odometry", None if a is None or b is None else a < b)
    off_ate, off_psnr = get("demo", "blur-handling off", "ate_rmse_m"), get("demo", "blur-handling off", "psnr_db")
    check("blur handling vs off: lower ATE", None if d_ate is None or off_ate is None else d_ate < off_ate)
    check("blur handling vs off: higher PSNR", None if d_psnr is None or off_psnr is None else d_psnr > off_psnr)
    f_det, f_all = get("demo", ours, "fps"), get("demo", "blur-handling all", "fps")
    all_psnr = get("demo", "blur-handling all", "psnr_db")
    check("routing vs all: >= 1.5x faster", None if f_det is None or f_all is None else f_det >= 1.5 * f_all)
    check("routing vs all: PSNR not lower", None if d_psnr is None or all_psnr is None else d_psnr >= all_psnr - 0.05)
    check("throughput >= 0.5 frames/s", None if f_det is None else f_det >= 0.5)
    return {"sequence": "targets", "system": "checks", **checks}
