"""PNG plots of a trajectory evaluation (matplotlib, Agg backend; no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import atomic_path
from .trajectory_metrics import TrajectoryEvaluation


def _save(fig, path: Path) -> Path:
    """Lay out, write atomically, and close ``fig``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return path


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _top_axes(ref_xyz: np.ndarray) -> tuple[int, int]:
    """The two axes of largest extent (a 'top view' whatever the world's up axis)."""
    ext = ref_xyz.max(0) - ref_xyz.min(0)
    a, b = np.argsort(ext)[::-1][:2]
    return int(min(a, b)), int(max(a, b))


def plot_trajectory_top(res: TrajectoryEvaluation, path: Path, title: str = "") -> Path:
    return _save(_trajectory_top_figure(res, title, (6.4, 5.2), 110), path)


def _trajectory_top_figure(res: TrajectoryEvaluation, title: str, figsize: tuple[float, float], dpi: int,
                           error_unit: str = "m"):
    """The aligned estimate over the ground truth in the plane of the two largest extents, each associated pose
    coloured by its position error (colour bar in ``error_unit``: ``m`` or ``mm``), with error segments on up to 60
    poses."""
    plt = _plt()
    a, b = _top_axes(res.ref_xyz)
    names = "xyz"
    fig, ax = plt.subplots(figsize=figsize, dpi=dpi)
    line = res.ref_path_xyz if res.ref_path_xyz is not None else res.ref_xyz
    ax.plot(line[:, a], line[:, b], color="0.55", lw=1.0, ls="--", label="ground truth")
    scale = {"m": 1.0, "mm": 1000.0}[error_unit]
    sc = ax.scatter(res.est_xyz[:, a], res.est_xyz[:, b], c=scale * res.errors_m, s=6, cmap="viridis",
                    label="estimate")
    for k in range(0, len(res.errors_m), max(1, len(res.errors_m) // 60)):
        ax.plot([res.ref_xyz[k, a], res.est_xyz[k, a]], [res.ref_xyz[k, b], res.est_xyz[k, b]], color="tab:red",
                lw=0.4, alpha=0.6)
    fig.colorbar(sc, ax=ax, label=f"ATE ({error_unit})")
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"trajectory ({res.alignment} aligned), ATE RMSE {res.ate['rmse']:.4f} m", fontsize=10)
    return fig


def plot_error_over_time(res: TrajectoryEvaluation, path: Path) -> Path:
    plt = _plt()
    t = res.timestamps_s - res.timestamps_s[0]
    fig, ax = plt.subplots(figsize=(6.4, 3.0), dpi=110)
    ax.plot(t, res.errors_m, lw=1.0, color="tab:blue", label="ATE")
    ax.axhline(res.ate["rmse"], color="tab:red", lw=1.0, ls="--", label=f"RMSE {res.ate['rmse']:.4f} m")
    ax.axhline(res.ate["median"], color="tab:green", lw=1.0, ls=":", label=f"median {res.ate['median']:.4f} m")
    ax.set_xlabel("time since first associated pose (s)")
    ax.set_ylabel("translation error (m)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_error_histogram(res: TrajectoryEvaluation, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.0), dpi=110)
    ax.hist(res.errors_m, bins=min(50, max(5, len(res.errors_m) // 10)), color="tab:blue", alpha=0.8)
    ax.axvline(res.ate["rmse"], color="tab:red", lw=1.0, ls="--", label="RMSE")
    ax.set_xlabel("translation error (m)")
    ax.set_ylabel("poses")
    ax.legend(fontsize=8)
    return _save(fig, path)


def write_trajectory_plots(res: TrajectoryEvaluation, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    return [plot_trajectory_top(res, out_dir / "trajectory_top.png"),
            plot_error_over_time(res, out_dir / "ate_over_time.png"),
            plot_error_histogram(res, out_dir / "ate_histogram.png")]


# ----------------------------------------------------------------------------------------------------------
# figures of the leaderboard page (evaluation/page.py): PNG bytes, small, for embedding as data URIs

CLASS_COLOURS = {"sharp": "tab:green", "blurry": "tab:purple", "deblurred": "tab:orange", "failed": "tab:red"}
"""Colour of each frame class (``frames.csv`` ``class``) in the page's figures; any other class is grey."""


def _png_bytes(fig) -> bytes:
    """Lay out, encode as PNG and close ``fig``."""
    import io

    import matplotlib.pyplot as plt

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def trajectory_top_png(res: TrajectoryEvaluation, dpi: int = 72, title: str = "") -> bytes:
    """:func:`plot_trajectory_top` as PNG bytes (5.6 x 4.4 in at ``dpi``)."""
    return _png_bytes(_trajectory_top_figure(res, title or f"top view ({res.alignment} aligned), ATE RMSE "
                                                          f"{1000 * res.ate['rmse']:.3f} mm", (5.6, 4.4), dpi, "mm"))


def _class_handles(classes: list[str]) -> list:
    """Legend handles of the classes present (the known ones first, in routing order)."""
    from matplotlib.lines import Line2D

    seen = [c for c in CLASS_COLOURS if c in classes]
    seen += sorted({c for c in classes if c not in CLASS_COLOURS})
    handles = [Line2D([], [], ls="", marker="o", ms=5, color=CLASS_COLOURS.get(c, "0.5"), label=c) for c in seen]
    return handles


def detector_timeline_png(t_s: np.ndarray, score: np.ndarray, threshold: np.ndarray, classes: list[str],
                          keyframe: np.ndarray, dpi: int = 72) -> bytes:
    """The detector score of every frame over time (``t_s [N]`` seconds since the first frame), each point coloured
    by the frame's class, the threshold it was compared with as a step line, keyframes ringed."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 3.0), dpi=dpi)
    ok = np.isfinite(score)
    ax.plot(t_s[ok], score[ok], color="0.75", lw=0.8, zorder=1)
    cols = [CLASS_COLOURS.get(c, "0.5") for c in classes]
    ax.scatter(t_s[ok], score[ok], c=[c for c, k in zip(cols, ok) if k], s=14, zorder=2)
    kf = ok & keyframe.astype(bool)
    if kf.any():
        ax.scatter(t_s[kf], score[kf], s=60, facecolors="none", edgecolors="k", lw=0.8, zorder=3)
    th = np.isfinite(threshold)
    handles = _class_handles(classes)
    if th.any():
        ax.step(t_s[th], threshold[th], where="post", color="tab:purple", ls="--", lw=1.0, zorder=1)
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color="tab:purple", ls="--", lw=1.0, label="threshold"))
    if kf.any():
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], ls="", marker="o", ms=7, mfc="none", mec="k", label="keyframe"))
    ax.legend(handles=handles, fontsize=7, loc="best", ncol=2)
    ax.set_xlabel("time since the first frame (s)")
    ax.set_ylabel("detector score")
    ax.set_title("blur detector per frame", fontsize=10)
    return _png_bytes(fig)


def ate_timeline_png(res: TrajectoryEvaluation, classes: list[str] | None = None, dpi: int = 72) -> bytes:
    """The position error of every associated pose over time, points coloured by their frame's class (``classes``:
    one per associated pose, or None), with the RMSE as a dashed line."""
    plt = _plt()
    t = res.timestamps_s - res.timestamps_s[0]
    err_mm = 1000.0 * res.errors_m
    fig, ax = plt.subplots(figsize=(5.6, 3.0), dpi=dpi)
    ax.plot(t, err_mm, color="0.6", lw=0.8, zorder=1)
    handles = []
    if classes is not None:
        ax.scatter(t, err_mm, c=[CLASS_COLOURS.get(c, "0.5") for c in classes], s=10, zorder=2)
        handles = _class_handles(classes)
    rmse = ax.axhline(1000.0 * res.ate["rmse"], color="tab:blue", lw=1.0, ls="--",
                      label=f"RMSE {1000.0 * res.ate['rmse']:.3f} mm")
    ax.legend(handles=handles + [rmse], fontsize=7, loc="best", ncol=2)
    ax.set_xlabel("time since the first associated pose (s)")
    ax.set_ylabel("ATE per frame (mm)")
    ax.set_ylim(bottom=0)
    ax.set_title("position error per frame", fontsize=10)
    return _png_bytes(fig)
