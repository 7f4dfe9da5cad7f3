"""Trajectories and timestamped file lists in the TUM RGB-D text formats, validated line by line.

- Trajectory: ``timestamp tx ty tz qx qy qz qw`` per line (seconds, metres, unit quaternion), ``#`` comments.
  The pose is ``T_wc`` (camera-to-world), as in TUM's ``groundtruth.txt``.
- File list: ``timestamp filename`` per line (``rgb.txt``, ``depth.txt``).
- Association list: ``ts_rgb rgb_file ts_depth depth_file`` per line.

Readers raise :class:`~blurbench.errors.DataFormatError` naming file and line for malformed lines,
NaN/Inf values, zero quaternions, and non-increasing or duplicate timestamps. Non-unit quaternions
are normalised with a warning (``strict=True`` rejects them instead).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataFormatError, DataMissingError
from .geometry import pose_from_tum, pose_to_tum, rigid_problem
from .io import write_text_atomic

log = logging.getLogger(__name__)

TUM_TRAJECTORY_FORMAT = "'timestamp tx ty tz qx qy qz qw' (8 numbers per line, '#' comments)"
QUAT_NORM_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Trajectory:
    """``timestamps_s [N]`` strictly increasing seconds and ``T_wc [N, 4, 4]`` camera-to-world poses."""

    timestamps_s: np.ndarray
    T_wc: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamps_s)


def _data_lines(path: Path):
    if not path.is_file():
        raise DataMissingError(f"file not found: {path}")
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            yield lineno, line.replace(",", " ").split()


def parse_finite_floats(path: Path, lineno: int, tok: list[str], expected: str) -> list[float]:
    """The fields of one line as floats; :class:`DataFormatError` (file, line) for non-numeric or NaN/Inf values."""
    try:
        vals = [float(t) for t in tok]
    except ValueError:
        raise DataFormatError(path, f"non-numeric field in {' '.join(tok)!r}", line=lineno,
                              expected=expected) from None
    if not all(math.isfinite(v) for v in vals):
        raise DataFormatError(path, "NaN or infinite value", line=lineno, expected="finite numbers")
    return vals


def check_increasing(path: Path, ts: np.ndarray, lines: list[int], show=None) -> None:
    """Raise :class:`DataFormatError` at the first non-increasing timestamp (``show(i)`` formats entry i;
    default: seconds with 6 decimals)."""
    if len(ts) < 2:
        return
    show = show or (lambda i: f"{ts[i]:.6f}")
    d = np.diff(ts)
    bad = np.nonzero(d <= 0)[0]
    if len(bad):
        i = int(bad[0])
        kind = "duplicate" if d[i] == 0 else "decreasing"
        raise DataFormatError(path, f"{kind} timestamp {show(i + 1)} after {show(i)} (line {lines[i]})",
                              line=lines[i + 1], expected="strictly increasing timestamps")


def repeated_timestamp_mask(path: Path, ts: np.ndarray, lines: list[int], strict: bool) -> np.ndarray:
    """Boolean mask keeping the first entry of each run of equal timestamps, with a warning (all kept when
    ``strict``: :func:`check_increasing` then rejects the repeat)."""
    keep = np.ones(len(ts), dtype=bool)
    if strict or len(ts) < 2:
        return keep
    dup = np.nonzero(np.diff(ts) == 0)[0] + 1
    if len(dup):
        log.warning("%s: %d repeated timestamp(s) (first at line %d); kept the first pose of each",
                    path, len(dup), lines[dup[0]])
        keep[dup] = False
    return keep


def read_tum_trajectory(path: str | Path, strict: bool = False) -> Trajectory:
    """Read a TUM trajectory file. See the module docstring for the checks."""
    path = Path(path)
    ts: list[float] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    for lineno, tok in _data_lines(path):
        if len(tok) != 8:
            raise DataFormatError(path, f"{len(tok)} fields", line=lineno, expected=TUM_TRAJECTORY_FORMAT)
        vals = parse_finite_floats(path, lineno, tok, TUM_TRAJECTORY_FORMAT)
        qn = math.sqrt(sum(v * v for v in vals[4:8]))
        if qn < 1e-12:
            raise DataFormatError(path, "zero quaternion", line=lineno, expected="a unit quaternion qx qy qz qw")
        if abs(qn - 1.0) > QUAT_NORM_TOLERANCE:
            if strict:
                raise DataFormatError(path, f"quaternion norm {qn:.6f}", line=lineno, expected="unit quaternions")
            log.warning("%s, line %d: quaternion norm %.6f, normalised", path, lineno, qn)
        ts.append(vals[0])
        rows.append(vals[1:])
        lines.append(lineno)
    if not rows:
        raise DataFormatError(path, "no poses in file", expected=TUM_TRAJECTORY_FORMAT)
    t = np.asarray(ts, dtype=np.float64)
    # official TUM ground truth (freiburg2) repeats a few timestamps: it stores 4 decimals at ~100 Hz
    keep = repeated_timestamp_mask(path, t, lines, strict)
    if not keep.all():
        t = t[keep]
        rows = [r for r, k in zip(rows, keep) if k]
        lines = [ln for ln, k in zip(lines, keep) if k]
    check_increasing(path, t, lines)
    return Trajectory(t, pose_from_tum(np.asarray(rows)))


def format_tum_rows(timestamps_s: np.ndarray, T_wc: np.ndarray) -> list[str]:
    vals = pose_to_tum(np.asarray(T_wc))
    return [f"{t:.6f} " + " ".join(f"{v:.12f}" for v in row) for t, row in zip(timestamps_s, vals)]


def write_tum_trajectory(path: str | Path, timestamps_s: np.ndarray, T_wc: np.ndarray,
                         header: str = "timestamp tx ty tz qx qy qz qw") -> None:
    """Write ``T_wc [N, 4, 4]`` at ``timestamps_s [N]`` as a TUM trajectory (atomically). Every pose must be rigid
    (:func:`blurbench.geometry.rigid_problem`: finite, orthonormal rotation): a ``ValueError`` names the first one
    that is not, by index and timestamp."""
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.ndim != 3 or T_wc.shape[1:] != (4, 4) or len(T_wc) != len(np.atleast_1d(timestamps_s)):
        raise ValueError(f"T_wc must be [N, 4, 4] with N = len(timestamps_s), got {T_wc.shape} for "
                         f"{len(np.atleast_1d(timestamps_s))} timestamps ({path})")
    if len(T_wc) and rigid_problem(T_wc) is not None:
        i = next(k for k, T in enumerate(T_wc) if rigid_problem(T) is not None)
        raise ValueError(f"refusing to write {path}: pose {i} (t = {float(np.atleast_1d(timestamps_s)[i]):.6f} s) is "
                         f"not a rigid transform: {rigid_problem(T_wc[i])}")
    written = np.round(np.asarray(timestamps_s, dtype=np.float64), 6)
    if len(written) > 1 and np.any(np.diff(written) <= 0):
        raise ValueError(f"timestamps must increase by at least 1 µs (the TUM files' resolution) to write {path}")
    lines = [f"# {h}" for h in header.splitlines()] + format_tum_rows(timestamps_s, T_wc)
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_file_list(path: str | Path) -> tuple[np.ndarray, list[str], list[int]]:
    """Read ``timestamp filename`` lines -> (``timestamps_s [N]``, file names, 1-based line numbers)."""
    path = Path(path)
    ts: list[float] = []
    names: list[str] = []
    lines: list[int] = []
    for lineno, tok in _data_lines(path):
        if len(tok) < 2:
            raise DataFormatError(path, f"{len(tok)} fields", line=lineno, expected="'timestamp filename'")
        try:
            t = float(tok[0])
        except ValueError:
            raise DataFormatError(path, f"bad timestamp {tok[0]!r}", line=lineno, expected="'timestamp filename'") from None
        if not math.isfinite(t):
            raise DataFormatError(path, "NaN or infinite timestamp", line=lineno)
        ts.append(t)
        names.append(tok[1])
        lines.append(lineno)
    t = np.asarray(ts, dtype=np.float64)
    check_increasing(path, t, lines)
    return t, names, lines


def read_association_list(path: str | Path) -> list[tuple[float, str, float, str]]:
    """Read ``ts_rgb rgb_file ts_depth depth_file`` lines (TUM's associate.py output)."""
    path = Path(path)
    out = []
    prev = -math.inf
    for lineno, tok in _data_lines(path):
        if len(tok) < 4:
            raise DataFormatError(path, f"{len(tok)} fields", line=lineno, expected="'ts_rgb rgb_file ts_depth depth_file'")
        try:
            a, b = float(tok[0]), float(tok[2])
        except ValueError:
            raise DataFormatError(path, "bad timestamp", line=lineno, expected="'ts_rgb rgb_file ts_depth depth_file'") from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise DataFormatError(path, "NaN or infinite timestamp", line=lineno, expected="finite timestamps")
        if a <= prev:
            raise DataFormatError(path, f"rgb timestamp {a:.6f} not after {prev:.6f}", line=lineno,
                                  expected="strictly increasing rgb timestamps")
        prev = a
        out.append((a, tok[1], b, tok[3]))
    return out


def associate_nearest(ts_a: np.ndarray, ts_b: np.ndarray, max_diff_s: float, offset_b_s: float = 0.0
                      ) -> list[tuple[int, int]]:
    """One-to-one association of two sorted timestamp lists by nearest time (TUM ``associate.py`` semantics).

    Candidate pairs with ``|a − (b + offset)| < max_diff_s`` are taken greedily in order of increasing
    difference; each index is used at most once. Returns index pairs sorted by ``a``.
    """
    ts_a = np.asarray(ts_a, dtype=np.float64)
    ts_b = np.asarray(ts_b, dtype=np.float64) + offset_b_s
    cands: list[tuple[float, int, int]] = []
    for i, t in enumerate(ts_a):
        lo = np.searchsorted(ts_b, t - max_diff_s, side="left")
        hi = np.searchsorted(ts_b, t + max_diff_s, side="right")
        for j in range(lo, hi):
            d = abs(t - ts_b[j])
            if d < max_diff_s:
                cands.append((d, i, j))
    cands.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for d, i, j in cands:
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pairs.append((i, j))
    pairs.sort()
    return pairs
