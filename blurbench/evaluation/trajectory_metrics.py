"""Trajectory accuracy in evo's conventions (numpy): association, Umeyama alignment, ATE and RPE.

Association (evo ``associate_trajectories``): every pose of the *shorter* trajectory is matched with the
nearest timestamp of the longer one (after ``offset_s``) when the difference is ``<= max_diff_s``; the
nearer of the two neighbours wins, the earlier on an exact tie. This is not one-to-one: two poses of the
short trajectory may meet the same pose of the long one, as in evo.

Alignment (Umeyama 1991, "Least-squares estimation of transformation parameters between two point
patterns", Eqs. 38–42): the estimate's positions are mapped onto the reference's by ``p ↦ s R p + t``
minimising ``Σ ||q_i − (s R p_i + t)||²`` — ``se3`` fixes ``s = 1``, ``sim3`` estimates it, ``none`` skips;
``n_align`` uses only the first n associated poses to estimate it. Estimated poses become
``[R R_P | s R t_P + t]``.

ATE: ``e_i = ||t(Q_i⁻¹ P_i)|| = ||t_P,i − t_Q,i||`` over associated poses, with RMSE, mean, median, std,
min, max, SSE. RPE (Sturm et al. 2012): ``E_i = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)`` for consecutive pairs
``(i, j)`` separated by ``delta`` frames, or by ``delta`` metres of reference path; translation ``||t(E_i)||``
(m) and rotation ``angle(R(E_i))`` (degrees).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import BlurbenchError
from ..geometry import invert_T
from ..trajectory import Trajectory

ALIGNMENTS = ("se3", "sim3", "none")
MIN_ALIGNMENT_POSES = {"sim3": 3, "se3": 2, "none": 1}
"""The fewest associated poses each alignment accepts (a similarity needs three positions for its scale)."""
ASSOCIATION_MAX_DIFF_S = 0.01
"""Default largest timestamp difference of an associated pair, seconds: evo's ``t_max_diff`` default (10 ms, a
third of a 30 Hz frame interval)."""


class EvaluationError(BlurbenchError, ValueError):
    """The trajectories cannot be evaluated as asked (no overlap, too few poses, ...)."""


def associate(ref: Trajectory, est: Trajectory, max_diff_s: float = ASSOCIATION_MAX_DIFF_S, offset_s: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i_ref, i_est)`` of associated poses (evo's nearest-time rule, see the module docstring).
    ``offset_s`` is added to the estimate's timestamps."""
    t_ref = np.asarray(ref.timestamps_s, dtype=np.float64)
    t_est = np.asarray(est.timestamps_s, dtype=np.float64)
    est_longer = len(t_est) > len(t_ref)
    if est_longer:
        short, long_ = t_ref, t_est + offset_s
    else:
        short, long_ = t_est + offset_s, t_ref
    j = np.clip(np.searchsorted(long_, short, side="right"), 0, len(long_) - 1)
    ub = long_[j] - short
    lb = np.where(j > 0, short - long_[np.maximum(j - 1, 0)], np.inf)
    in_range = (short >= long_[0] - max_diff_s) & (short <= long_[-1] + max_diff_s)
    take_ub = (ub <= max_diff_s) & (ub < lb)
    take_lb = ~take_ub & (lb <= max_diff_s) & (lb <= ub)
    ok = in_range & (take_ub | take_lb)
    i_short = np.nonzero(ok)[0]
    i_long = np.where(take_ub, j, j - 1)[ok]
    return (i_short, i_long) if est_longer else (i_long, i_short)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R [3, 3], t [3], s)`` minimising ``Σ ||dst_i − (s R src_i + t)||²`` for ``src, dst [N, 3]``."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(src)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, yd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum() / n)
    cov = yd.T @ xs / n
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def _stats(e: np.ndarray) -> dict[str, float]:
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": float(np.sum(e ** 2))}


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles (degrees) of ``[N, 3, 3]`` rotations, robust near 0 and π."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    s = np.linalg.norm(np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1),
                       axis=1) / 2.0
    return np.degrees(np.arctan2(s, c))


def rpe_pairs(T_ref: np.ndarray, delta: float, unit: str) -> list[tuple[int, int]]:
    """Consecutive index pairs ``(i, j)``: every ``delta`` frames (``unit="f"``) or whenever ``delta`` metres
    of reference path have been travelled since ``i`` (``unit="m"``)."""
    n = len(T_ref)
    if unit == "f":
        d = int(delta)
        if d < 1 or d != delta:
            raise EvaluationError(f"RPE delta in frames must be a positive integer, got {delta}")
        ids = list(range(0, n, d))
    elif unit == "m":
        if delta <= 0:
            raise EvaluationError(f"RPE delta in metres must be positive, got {delta}")
        step = np.linalg.norm(np.diff(T_ref[:, :3, 3], axis=0), axis=1)
        ids, run = [0], 0.0
        for k, s in enumerate(step, start=1):
            run += float(s)
            if run >= delta:
                ids.append(k)
                run = 0.0
    else:
        raise EvaluationError(f"RPE unit must be 'f' (frames) or 'm' (metres), not {unit!r}")
    return list(zip(ids, ids[1:]))


@dataclass
class TrajectoryEvaluation:
    """Everything one evaluation produced: the contract (how it was measured), the figures, and the
    associated, aligned arrays behind the plots."""

    alignment: str
    scale: float
    R_align: np.ndarray
    t_align: np.ndarray
    num_ref: int
    num_est: int
    num_associated: int
    max_diff_s: float
    offset_s: float
    n_align: int | None
    ate: dict[str, float]
    rpe_trans: dict[str, float] | None
    rpe_rot_deg: dict[str, float] | None
    rpe_delta: float
    rpe_unit: str
    num_rpe_pairs: int
    timestamps_s: np.ndarray = field(repr=False)
    ref_xyz: np.ndarray = field(repr=False)
    est_xyz: np.ndarray = field(repr=False)
    errors_m: np.ndarray = field(repr=False)
    ref_path_xyz: np.ndarray | None = field(default=None, repr=False)  # the whole reference over the span

    def metrics(self) -> dict[str, Any]:
        """The flat figures of ``metrics.json``."""
        out: dict[str, Any] = {
            "ate_rmse_m": self.ate["rmse"], "ate_mean_m": self.ate["mean"], "ate_median_m": self.ate["median"],
            "ate_std_m": self.ate["std"], "ate_min_m": self.ate["min"], "ate_max_m": self.ate["max"],
            "rpe_trans_rmse_m": self.rpe_trans["rmse"] if self.rpe_trans else None,
            "rpe_trans_mean_m": self.rpe_trans["mean"] if self.rpe_trans else None,
            "rpe_rot_rmse_deg": self.rpe_rot_deg["rmse"] if self.rpe_rot_deg else None,
            "rpe_rot_mean_deg": self.rpe_rot_deg["mean"] if self.rpe_rot_deg else None,
            "num_associated": self.num_associated, "alignment": self.alignment, "scale": self.scale,
        }
        return out

    def contract(self) -> dict[str, Any]:
        return {"alignment": self.alignment, "alignment_poses": self.n_align or self.num_associated,
                "association": {"rule": "evo nearest time (shorter trajectory matched into the longer)",
                                "max_diff_s": self.max_diff_s, "offset_s": self.offset_s},
                "num_ref": self.num_ref, "num_est": self.num_est,
                "rpe": {"delta": self.rpe_delta, "unit": "frames" if self.rpe_unit == "f" else "metres",
                        "pairs": self.num_rpe_pairs, "pairs_from": "consecutive"},
                "R_align": self.R_align.tolist(), "t_align": self.t_align.tolist()}


def evaluate_trajectory(ref: Trajectory, est: Trajectory, alignment: str = "se3",
                        max_diff_s: float = ASSOCIATION_MAX_DIFF_S,
                        offset_s: float = 0.0, n_align: int | None = None, rpe_delta: float = 1,
                        rpe_unit: str = "f") -> TrajectoryEvaluation:
    """Associate, align and score ``est`` against ``ref`` (see the module docstring)."""
    if alignment not in ALIGNMENTS:
        raise EvaluationError(f"alignment must be one of {', '.join(ALIGNMENTS)}, not {alignment!r}")
    i_ref, i_est = associate(ref, est, max_diff_s, offset_s)
    n = len(i_ref)
    if n == 0:
        raise EvaluationError(
            f"no associated poses: reference spans {ref.timestamps_s[0]:.3f}–{ref.timestamps_s[-1]:.3f} s, "
            f"estimate {est.timestamps_s[0] + offset_s:.3f}–{est.timestamps_s[-1] + offset_s:.3f} s (with offset "
            f"{offset_s} s), max difference {max_diff_s} s; check the time base or pass --offset / --max-diff")
    need = MIN_ALIGNMENT_POSES[alignment]
    if n < need:
        raise EvaluationError(f"{alignment} alignment needs at least {need} associated poses, got {n}")
    Q = ref.T_wc[i_ref]
    P = est.T_wc[i_est]
    R, t, s = np.eye(3), np.zeros(3), 1.0
    if alignment != "none":
        m = n if n_align is None else int(n_align)
        if m < need or m > n:
            raise EvaluationError(f"n_align={n_align}: must lie in [{need}, {n}] (associated poses)")
        R, t, s = umeyama(P[:m, :3, 3], Q[:m, :3, 3], with_scale=alignment == "sim3")
    Pa = P.copy()
    Pa[:, :3, :3] = R @ P[:, :3, :3]
    Pa[:, :3, 3] = (s * (R @ P[:, :3, 3].T)).T + t
    err = np.linalg.norm(Pa[:, :3, 3] - Q[:, :3, 3], axis=1)

    pairs = rpe_pairs(Q, rpe_delta, rpe_unit)
    rpe_t = rpe_r = None
    if pairs:
        a = np.array([p[0] for p in pairs])
        b = np.array([p[1] for p in pairs])
        Q_rel = invert_T(Q[a]) @ Q[b]
        P_rel = invert_T(Pa[a]) @ Pa[b]
        E = invert_T(Q_rel) @ P_rel
        rpe_t = _stats(np.linalg.norm(E[:, :3, 3], axis=1))
        rpe_r = _stats(_rotation_angle_deg(E[:, :3, :3]))
    return TrajectoryEvaluation(
        alignment=alignment, scale=float(s), R_align=R, t_align=t, num_ref=len(ref), num_est=len(est),
        num_associated=n, max_diff_s=max_diff_s, offset_s=offset_s, n_align=n_align, ate=_stats(err),
        rpe_trans=rpe_t, rpe_rot_deg=rpe_r, rpe_delta=rpe_delta, rpe_unit=rpe_unit, num_rpe_pairs=len(pairs),
        timestamps_s=ref.timestamps_s[i_ref], ref_xyz=Q[:, :3, 3], est_xyz=Pa[:, :3, 3], errors_m=err,
        ref_path_xyz=ref.T_wc[int(i_ref.min()):int(i_ref.max()) + 1, :3, 3])
