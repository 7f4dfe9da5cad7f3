"""Trajectory files beyond TUM: KITTI odometry poses and EuRoC / ASL CSV, plus format detection.

Every reader returns a :class:`~blurbench.trajectory.Trajectory` (``timestamps_s [N]`` float64 seconds,
``T_wc [N, 4, 4]`` camera-to-world) and validates the file line by line, as
:func:`~blurbench.trajectory.read_tum_trajectory` does: each :class:`~blurbench.errors.DataFormatError`
names the file and the line; NaN/Inf values are rejected; timestamps must increase strictly, except that a
repeated timestamp keeps the first pose of the run with a warning (``strict=True`` rejects it instead).

- **KITTI** (``poses/XX.txt``): 12 numbers per line, the row-major 3x4 ``[R|t]`` of the left camera in the
  frame of the first camera. No timestamps: they come from a ``times.txt`` (one number of seconds a line,
  KITTI's ``sequences/XX/times.txt``) passed as ``times_path``, else from ``frame index / fps`` (KITTI records
  at 10 Hz). The reader logs which, at INFO. Rotations whose ``RᵀR`` differs from the identity by more than
  1e-3 in any entry, or whose determinant is negative, are rejected; the others are projected onto SO(3)
  (:func:`~blurbench.geometry.nearest_rotation`), since the files store 6-9 significant digits.
  The writer does not re-express the poses relative to the first one: it writes ``T_wc`` as given.
- **EuRoC / ASL** CSV (``state_groundtruth_estimate0/data.csv``, or the 8-column form): a ``#`` header, then
  ``timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z[, further columns]``; columns after the 8th (velocity,
  gyro and accelerometer biases) are ignored. The quaternion is stored **w first**, unlike TUM. Timestamps
  are integers of nanoseconds, parsed as Python ints and divided by 10⁹ with one correct rounding; float64
  holds seconds since 1970 to ~240 ns, so a value ``s`` written back as ``round(s · 10⁹)`` (again one
  rounding) returns exactly every nanosecond count that float64 can represent — which includes all of
  EuRoC's, whose ns counts were themselves produced through float64 (multiples of 256 ns). Quaternions
  are treated like TUM's: zero rejected, a norm off 1 by more than 1e-3 normalised with a warning
  (``strict=True`` rejects it).

:func:`read_trajectory` dispatches on ``fmt`` or detects the format from the file; :func:`write_trajectory`
is its counterpart.
"""

from __future__ import annotations

import logging
import math
import re
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import ConfigError, DataFormatError, DataMissingError
from ..geometry import RIGID_TOLERANCE, make_T, nearest_rotation, quat_to_rotmat, rigid_problem, rotmat_to_quat
from ..io import write_text_atomic
from ..trajectory import (QUAT_NORM_TOLERANCE, Trajectory, check_increasing, parse_finite_floats,
                          read_tum_trajectory, repeated_timestamp_mask, write_tum_trajectory)

log = logging.getLogger(__name__)

FORMATS = ("tum", "kitti", "euroc")
KITTI_FPS = 10.0

KITTI_FORMAT = "'r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz' (12 numbers per line, row-major [R|t])"
KITTI_TIMES_FORMAT = "one timestamp in seconds per line, one line per pose"
EUROC_FORMAT = ("'timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z[, ...]' "
                "(comma-separated, integer nanoseconds, at least 8 columns)")
EUROC_HEADER = "#timestamp [ns], p_x [m], p_y [m], p_z [m], q_w [], q_x [], q_y [], q_z []"
FORMAT_DESCRIPTIONS = {
    "tum": "'timestamp tx ty tz qx qy qz qw' (8 numbers per line)",
    "kitti": "12 numbers per line (3x4 [R|t]), no timestamps",
    "euroc": "'.csv' with '#timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...' header",
}

# '#timestamp,' or '#timestamp [ns],' (EuRoC's header); TUM's '# timestamp tx ty ...' has no comma
_EUROC_HEADER_RE = re.compile(r"^#\s*timestamp\s*(\[ns\])?\s*,", re.IGNORECASE)
_READ_OPTIONS = {"tum": {"strict"}, "kitti": {"times_path", "fps", "strict"}, "euroc": {"strict"}}
_WRITE_OPTIONS = {"tum": {"header"}, "kitti": {"times_path"}, "euroc": set()}


# ---------------------------------------------------------------------------------------------------------------------
# shared line handling


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    """``(1-based line number, stripped text)`` of every non-empty line."""
    if not path.is_file():
        raise DataMissingError(f"file not found: {path}")
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if line:
                yield lineno, line


def _data_fields(path: Path) -> Iterator[tuple[int, list[str]]]:
    """Fields of every line that is neither empty nor a ``#`` comment (commas count as separators)."""
    for lineno, line in _lines(path):
        if not line.startswith("#"):
            yield lineno, line.replace(",", " ").split()


def _check_rotation(path: Path, lineno: int, R: np.ndarray) -> np.ndarray:
    """Reject ``R`` unless a rotation within :data:`blurbench.geometry.RIGID_TOLERANCE` (orthonormal, det > 0;
    :func:`~blurbench.geometry.rigid_problem`); return its projection onto SO(3)."""
    problem = rigid_problem(R)
    if problem is not None:
        raise DataFormatError(path, problem, line=lineno,
                              expected=f"a rotation matrix (orthonormal within {RIGID_TOLERANCE:g}, determinant +1)")
    return nearest_rotation(R)


def _check_writable(traj: Trajectory, path: Path) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(traj.timestamps_s, dtype=np.float64)
    T = np.asarray(traj.T_wc, dtype=np.float64)
    if t.ndim != 1 or T.shape != (len(t), 4, 4):
        raise ValueError(f"trajectory must have timestamps_s [N] and T_wc [N, 4, 4], got {t.shape} and {T.shape}")
    if len(t) == 0:
        raise ValueError(f"refusing to write an empty trajectory to {path}")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(t))):
        raise ValueError(f"refusing to write a trajectory with NaN/Inf values to {path}")
    return t, T


def _num(v: float) -> str:
    """17 significant digits: parses back to the same float64."""
    return f"{v:.16e}"


# ---------------------------------------------------------------------------------------------------------------------
# KITTI


def read_kitti_times(path: str | Path) -> tuple[np.ndarray, list[int]]:
    """Read a KITTI ``times.txt`` -> (``timestamps_s [N]``, 1-based line numbers). Not checked for order here."""
    path = Path(path)
    ts: list[float] = []
    lines: list[int] = []
    for lineno, tok in _data_fields(path):
        if len(tok) != 1:
            raise DataFormatError(path, f"{len(tok)} fields", line=lineno, expected=KITTI_TIMES_FORMAT)
        ts.append(parse_finite_floats(path, lineno, tok, KITTI_TIMES_FORMAT)[0])
        lines.append(lineno)
    return np.asarray(ts, dtype=np.float64), lines


def read_kitti(path: str | Path, times_path: str | Path | None = None, fps: float = KITTI_FPS,
               strict: bool = False) -> Trajectory:
    """Read KITTI odometry poses (see the module docstring); timestamps from ``times_path`` or ``index / fps``."""
    path = Path(path)
    rots: list[np.ndarray] = []
    trans: list[np.ndarray] = []
    lines: list[int] = []
    for lineno, tok in _data_fields(path):
        if len(tok) != 12:
            raise DataFormatError(path, f"{len(tok)} fields", line=lineno, expected=KITTI_FORMAT)
        M = np.asarray(parse_finite_floats(path, lineno, tok, KITTI_FORMAT), dtype=np.float64).reshape(3, 4)
        rots.append(_check_rotation(path, lineno, M[:, :3]))
        trans.append(M[:, 3])
        lines.append(lineno)
    if not rots:
        raise DataFormatError(path, "no poses in file", expected=KITTI_FORMAT)
    T = make_T(np.stack(rots), np.stack(trans))

    if times_path is None:
        try:
            rate = float(fps)
        except (TypeError, ValueError):
            rate = math.nan
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"fps must be a positive number of frames per second, got {fps!r}")
        log.info("%s: KITTI poses carry no timestamps; using frame index / %g Hz (pass times_path for times.txt)",
                 path, rate)
        return Trajectory(np.arange(len(T), dtype=np.float64) / rate, T)

    times_path = Path(times_path)
    t, tlines = read_kitti_times(times_path)
    if len(t) > len(T):
        raise DataFormatError(times_path, f"{len(t)} timestamps for {len(T)} poses in {path}; "
                              "this line has no pose", line=tlines[len(T)], expected=KITTI_TIMES_FORMAT)
    if len(t) < len(T):
        raise DataFormatError(path, f"{len(T)} poses but only {len(t)} timestamps in {times_path}; "
                              "this pose has no timestamp", line=lines[len(t)],
                              expected="one line of times.txt per pose")
    log.info("%s: KITTI timestamps taken from %s", path, times_path)
    keep = repeated_timestamp_mask(times_path, t, tlines, strict)
    t, T = t[keep], T[keep]
    tlines = [ln for ln, k in zip(tlines, keep) if k]
    check_increasing(times_path, t, tlines, lambda i: f"{t[i]:.9g}")
    return Trajectory(t, T)


def write_kitti(path: str | Path, traj: Trajectory, times_path: str | Path | None = None) -> None:
    """Write ``traj`` as KITTI poses (17 significant digits, atomically); with ``times_path`` also its times.txt.

    The poses are written as they are (not re-expressed relative to the first pose).
    """
    path = Path(path)
    t, T = _check_writable(traj, path)
    rows = [" ".join(_num(v) for v in M[:3, :4].reshape(-1)) for M in T]
    if times_path is not None:
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            raise ValueError(f"timestamps must increase strictly to write {times_path}")
        write_text_atomic(times_path, "".join(_num(v) + "\n" for v in t))
    write_text_atomic(path, "\n".join(rows) + "\n")


# ---------------------------------------------------------------------------------------------------------------------
# EuRoC / ASL


def _parse_ns(path: Path, lineno: int, tok: str) -> int:
    try:
        return int(tok)
    except ValueError:
        pass
    try:
        d = Decimal(tok)
    except InvalidOperation:
        raise DataFormatError(path, f"non-numeric timestamp {tok!r}", line=lineno, expected=EUROC_FORMAT) from None
    if not d.is_finite():
        raise DataFormatError(path, "NaN or infinite timestamp", line=lineno, expected="finite numbers")
    if d != d.to_integral_value():
        raise DataFormatError(path, f"timestamp {tok!r} is not a whole number of nanoseconds", line=lineno,
                              expected=EUROC_FORMAT)
    return int(d)


def read_euroc(path: str | Path, strict: bool = False) -> Trajectory:
    """Read an EuRoC / ASL CSV trajectory (see the module docstring); columns after the 8th are ignored."""
    path = Path(path)
    ns: list[int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    ncols: int | None = None  # columns every data line must have: the header's, else the first data line's
    where = ""
    for lineno, line in _lines(path):
        if line.startswith("#"):
            if not rows and ncols is None and _EUROC_HEADER_RE.match(line):
                n = len(line.split(","))
                if n >= 8:
                    ncols, where = n, f"the header (line {lineno}) has {n}"
            continue
        tok = line.replace(",", " ").split()
        if len(tok) < 8:
            raise DataFormatError(path, f"{len(tok)} fields", line=lineno, expected=EUROC_FORMAT)
        if ncols is None:
            ncols, where = len(tok), f"line {lineno} has {len(tok)}"
        elif len(tok) != ncols:
            raise DataFormatError(path, f"{len(tok)} fields but {where}", line=lineno,
                                  expected=f"{ncols} comma-separated columns on every line")
        stamp = _parse_ns(path, lineno, tok[0])
        vals = parse_finite_floats(path, lineno, tok[1:8], EUROC_FORMAT)
        qn = math.sqrt(sum(v * v for v in vals[3:7]))
        if qn < 1e-12:
            raise DataFormatError(path, "zero quaternion", line=lineno, expected="a unit quaternion qw qx qy qz")
        if abs(qn - 1.0) > QUAT_NORM_TOLERANCE:
            if strict:
                raise DataFormatError(path, f"quaternion norm {qn:.6f}", line=lineno, expected="unit quaternions")
            log.warning("%s, line %d: quaternion norm %.6f, normalised", path, lineno, qn)
        ns.append(stamp)
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise DataFormatError(path, "no poses in file", expected=EUROC_FORMAT)
    # int / int: one correctly rounded division (no detour through a float of nanoseconds)
    t = np.array([n / 1_000_000_000 for n in ns], dtype=np.float64)
    keep = repeated_timestamp_mask(path, t, lines, strict)
    if not keep.all():
        t = t[keep]
        ns = [n for n, k in zip(ns, keep) if k]
        rows = [r for r, k in zip(rows, keep) if k]
        lines = [ln for ln, k in zip(lines, keep) if k]
    check_increasing(path, t, lines, lambda i: f"{ns[i]} ns")
    v = np.asarray(rows, dtype=np.float64)
    q_xyzw = v[:, [4, 5, 6, 3]]  # file: w x y z -> geometry's x y z w
    return Trajectory(t, make_T(quat_to_rotmat(q_xyzw), v[:, 0:3]))


def seconds_to_ns(timestamps_s: np.ndarray) -> list[int]:
    """Seconds -> integer nanoseconds, ``round(s · 10⁹)`` with one float64 rounding (inverse of the reader's)."""
    return [int(round(float(s) * 1e9)) for s in np.asarray(timestamps_s, dtype=np.float64)]


def write_euroc(path: str | Path, traj: Trajectory) -> None:
    """Write ``traj`` as an 8-column EuRoC CSV (ns timestamps, ``q_w`` first, 17 significant digits; atomically)."""
    path = Path(path)
    t, T = _check_writable(traj, path)
    ns = seconds_to_ns(t)
    if any(b <= a for a, b in zip(ns, ns[1:])):
        raise ValueError(f"timestamps must increase by at least 1 ns to write {path}")
    q = rotmat_to_quat(T[:, :3, :3])[:, [3, 0, 1, 2]]
    p = T[:, :3, 3]
    out = [EUROC_HEADER]
    for n, pi, qi in zip(ns, p, q):
        out.append(",".join([str(n)] + [_num(v) for v in pi] + [_num(v) for v in qi]))
    write_text_atomic(path, "\n".join(out) + "\n")


# ---------------------------------------------------------------------------------------------------------------------
# dispatch


def _formats_list() -> str:
    return "; ".join(f"{k}: {v}" for k, v in FORMAT_DESCRIPTIONS.items())


def _check_fmt(fmt: str) -> str:
    f = str(fmt).lower()
    if f not in FORMATS:
        raise ConfigError(f"unknown trajectory format {fmt!r}; known formats: {_formats_list()}")
    return f


def detect_format(path: str | Path) -> str:
    """``"tum"``, ``"kitti"`` or ``"euroc"`` from the file: a ``.csv`` suffix or EuRoC's ``#timestamp,`` header
    -> euroc; else the first data line: comma-separated with an integer first field -> euroc, 12 numbers ->
    kitti, 8 -> tum. Raises :class:`DataFormatError` listing the formats when it cannot tell."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        if not path.is_file():
            raise DataMissingError(f"file not found: {path}")
        return "euroc"
    for lineno, line in _lines(path):
        if line.startswith("#"):
            if _EUROC_HEADER_RE.match(line):
                return "euroc"
            continue
        tok = line.replace(",", " ").split()
        if "," in line and len(tok) >= 8 and re.fullmatch(r"[+-]?\d+", tok[0]):
            return "euroc"
        if len(tok) == 12:
            return "kitti"
        if len(tok) == 8:
            return "tum"
        raise DataFormatError(path, f"cannot tell the trajectory format: the first data line has {len(tok)} fields",
                              line=lineno, expected=f"one of {_formats_list()}; or pass fmt=")
    raise DataFormatError(path, "cannot tell the trajectory format: no data lines",
                          expected=f"one of {_formats_list()}")


def _check_options(fmt: str, kw: dict, allowed: dict[str, set[str]], what: str) -> None:
    extra = sorted(set(kw) - allowed[fmt])
    if extra:
        raise ConfigError(f"{what} option(s) {', '.join(extra)} do not apply to the {fmt} format "
                          f"(it takes: {', '.join(sorted(allowed[fmt])) or 'none'})")


def read_trajectory(path: str | Path, fmt: str | None = None, **kw) -> Trajectory:
    """Read a trajectory in ``fmt`` (``"tum"``, ``"kitti"``, ``"euroc"``), or the detected format when None.

    ``kw`` go to the format's reader (``strict``; KITTI also ``times_path`` and ``fps``).
    """
    path = Path(path)
    fmt = detect_format(path) if fmt is None else _check_fmt(fmt)
    _check_options(fmt, kw, _READ_OPTIONS, "read")
    if fmt == "tum":
        return read_tum_trajectory(path, **kw)
    if fmt == "kitti":
        return read_kitti(path, **kw)
    return read_euroc(path, **kw)


def write_trajectory(path: str | Path, traj: Trajectory, fmt: str, **kw) -> None:
    """Write ``traj`` in ``fmt``. ``kw``: TUM ``header``; KITTI ``times_path`` (also write its times.txt)."""
    fmt = _check_fmt(fmt)
    _check_options(fmt, kw, _WRITE_OPTIONS, "write")
    if fmt == "tum":
        write_tum_trajectory(path, traj.timestamps_s, traj.T_wc, **kw)
    elif fmt == "kitti":
        write_kitti(path, traj, **kw)
    else:
        write_euroc(path, traj)
