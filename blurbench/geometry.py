"""Rigid-body geometry in float64 numpy.

Conventions (used everywhere in blurbench):

- ``T_wc``: ``[4, 4]`` camera-to-world (maps camera coordinates to world coordinates);
  ``T_cw = inv(T_wc)``. Camera frame is OpenCV's: x right, y down, z forward, metres.
- Quaternions are stored in TUM order ``(qx, qy, qz, qw)`` (Hamilton, unit norm).
- ``K``: ``[3, 3]`` pinhole intrinsics in pixels; pixel centres at integer coordinates.
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError

RIGID_TOLERANCE = 1e-3
"""The one tolerance of :func:`rigid_problem` / :func:`check_rigid`: the largest entry of ``|RᵀR − I|`` (and of the
bottom row's difference from ``0 0 0 1``) with which a matrix still counts as a rigid transform. Pose files written
with 6–9 significant digits carry ~1e-6 (7-Scenes, ScanNet and Replica 4×4 matrices ~1e-5), a chain of float32
products far less than 1e-3; a matrix further off is not a rotation that rounding explains but a wrong one (a
scale, a shear, a transposed block). What passes is projected onto SO(3) where it is stored
(:func:`check_rigid` with ``project=True``)."""


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` quaternions ``(qx, qy, qz, qw)`` -> ``[..., 3, 3]`` rotation matrices (normalises ``q``)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotation matrices -> ``[..., 4]`` unit quaternions ``(qx, qy, qz, qw)`` with ``qw >= 0``.

    Shepperd's method (branch on the largest of trace and diagonal) for numerical stability, vectorised.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    cases = np.stack([tr, m00, m11, m22], 1).argmax(1)
    q = np.empty((m.shape[0], 4))
    with np.errstate(invalid="ignore", divide="ignore"):
        # case 0: trace largest
        s0 = 2.0 * np.sqrt(np.maximum(tr + 1.0, 0.0))
        c0 = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s0, (m[:, 0, 2] - m[:, 2, 0]) / s0,
                       (m[:, 1, 0] - m[:, 0, 1]) / s0, 0.25 * s0], 1)
        s1 = 2.0 * np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0))
        c1 = np.stack([0.25 * s1, (m[:, 0, 1] + m[:, 1, 0]) / s1, (m[:, 0, 2] + m[:, 2, 0]) / s1,
                       (m[:, 2, 1] - m[:, 1, 2]) / s1], 1)
        s2 = 2.0 * np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 0.0))
        c2 = np.stack([(m[:, 0, 1] + m[:, 1, 0]) / s2, 0.25 * s2, (m[:, 1, 2] + m[:, 2, 1]) / s2,
                       (m[:, 0, 2] - m[:, 2, 0]) / s2], 1)
        s3 = 2.0 * np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 0.0))
        c3 = np.stack([(m[:, 0, 2] + m[:, 2, 0]) / s3, (m[:, 1, 2] + m[:, 2, 1]) / s3, 0.25 * s3,
                       (m[:, 1, 0] - m[:, 0, 1]) / s3], 1)
    for k, c in enumerate((c0, c1, c2, c3)):
        sel = cases == k
        q[sel] = c[sel]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(R.shape[:-2] + (4,))


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotation and ``[..., 3]`` translation -> ``[..., 4, 4]`` homogeneous transform."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_tum(txyz_qxyzw: np.ndarray) -> np.ndarray:
    """``[..., 7]`` rows ``tx ty tz qx qy qz qw`` -> ``[..., 4, 4]`` transforms."""
    v = np.asarray(txyz_qxyzw, dtype=np.float64)
    return make_T(quat_to_rotmat(v[..., 3:7]), v[..., 0:3])


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` transforms -> ``[..., 7]`` rows ``tx ty tz qx qy qz qw``."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], rotmat_to_quat(T[..., :3, :3])], axis=-1)


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of ``[..., 4, 4]`` rigid transforms (uses ``Rᵀ``, exact for rotations)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def slerp(q0: np.ndarray, q1: np.ndarray, u: float | np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions ``(qx, qy, qz, qw)``; shortest arc; ``u`` in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / np.where(small, 1.0, s))
    w1 = np.where(small, u, np.sin(u * theta) / np.where(small, 1.0, s))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, u: float | np.ndarray) -> np.ndarray:
    """Pose between ``T0`` (u=0) and ``T1`` (u=1): SLERP on rotation, linear on translation.

    ``u`` may be an array ``[M]``; then the result is ``[M, 4, 4]``. u=0 and u=1 return ``T0`` and ``T1``
    to rounding.
    """
    u_arr = np.asarray(u, dtype=np.float64)
    q = slerp(rotmat_to_quat(T0[:3, :3]), rotmat_to_quat(T1[:3, :3]), u_arr)
    t = (1.0 - u_arr)[..., None] * T0[:3, 3] + u_arr[..., None] * T1[:3, 3]
    out = make_T(quat_to_rotmat(q), t)
    # exact end points (avoid quaternion round trips at the knots)
    if out.ndim == 2:
        return T0.copy() if u_arr == 0 else (T1.copy() if u_arr == 1 else out)
    out[u_arr == 0] = T0
    out[u_arr == 1] = T1
    return out


def interpolate_trajectory(times_s: np.ndarray, T_wc: np.ndarray, query_s: np.ndarray,
                           extrapolate: bool = False) -> np.ndarray:
    """Poses ``[M, 4, 4]`` at ``query_s [M]`` from a trajectory ``times_s [N]`` (strictly increasing), ``T_wc [N, 4, 4]``.

    Between samples: SLERP + linear (vectorised); exactly at a sample, that sample's pose. Outside
    ``[times_s[0], times_s[-1]]``: clamp to the end pose, or with ``extrapolate=True`` continue the end
    segment's constant velocity (:func:`extrapolate_pose`).
    """
    times_s = np.asarray(times_s, dtype=np.float64)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    query_s = np.atleast_1d(np.asarray(query_s, dtype=np.float64))
    if len(times_s) == 1:
        return np.repeat(T_wc[:1], len(query_s), axis=0)
    idx = np.clip(np.searchsorted(times_s, query_s, side="right") - 1, 0, len(times_s) - 2)
    u = (query_s - times_s[idx]) / (times_s[idx + 1] - times_s[idx])
    outside = (u < 0) | (u > 1)
    uc = np.clip(u, 0.0, 1.0)
    q = slerp(rotmat_to_quat(T_wc[idx, :3, :3]), rotmat_to_quat(T_wc[idx + 1, :3, :3]), uc)
    t = (1.0 - uc)[:, None] * T_wc[idx, :3, 3] + uc[:, None] * T_wc[idx + 1, :3, 3]
    out = make_T(quat_to_rotmat(q), t)
    at0, at1 = uc == 0.0, uc == 1.0  # exact knots (no quaternion round trip)
    out[at0] = T_wc[idx[at0]]
    out[at1] = T_wc[idx[at1] + 1]
    if extrapolate:
        for k in np.nonzero(outside)[0]:
            out[k] = extrapolate_pose(T_wc[idx[k]], T_wc[idx[k] + 1], float(u[k]))
    return out


def extrapolate_pose(T0: np.ndarray, T1: np.ndarray, u: float) -> np.ndarray:
    """Constant-velocity continuation of the motion ``T0 -> T1`` to parameter ``u``:
    ``T(u) = T0 · exp(u · log(T0⁻¹ T1))`` — a constant body-frame twist (the SE(3) geodesic).

    u=0 gives T0, u=1 gives T1, u=2 gives ``T1 · (T0⁻¹ T1)`` (BRIEF §3's constant-velocity model), and u<0
    continues backwards smoothly.
    """
    return T0 @ se3_exp(u * se3_log(invert_T(T0) @ T1))


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """``V`` of SE(3)'s exponential: ``t = V ρ`` for the twist ``(ρ, ω)``."""
    theta = np.linalg.norm(w)
    W = _hat(w)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return (np.eye(3) + (1 - np.cos(theta)) / theta**2 * W + (theta - np.sin(theta)) / theta**3 * (W @ W))


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twist ``[6] = (ρ, ω)`` (translation part first, radians) -> ``[4, 4]`` rigid transform."""
    xi = np.asarray(xi, dtype=np.float64)
    return make_T(rotation_exp(xi[3:]), _left_jacobian(xi[3:]) @ xi[:3])


def se3_log(T: np.ndarray) -> np.ndarray:
    """``[4, 4]`` rigid transform -> twist ``[6] = (ρ, ω)``; inverse of :func:`se3_exp`."""
    w = rotation_log(T[:3, :3])
    return np.concatenate([np.linalg.solve(_left_jacobian(w), T[:3, 3]), w])


def rotation_log(R: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation -> axis-angle vector ``[3]`` (radians, angle in [0, π]).

    Through the unit quaternion (Shepperd's method), ``θ = 2·atan2(|v|, w)``: accurate everywhere,
    including near 0 and near π where the trace formula loses digits.
    """
    q = rotmat_to_quat(R)
    v, w = q[:3], q[3]
    n = np.linalg.norm(v)
    if n < 1e-12:
        return 2.0 * v / max(w, 1e-300)
    return v / n * (2.0 * np.arctan2(n, w))


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """Axis-angle ``[3]`` (radians) -> ``[3, 3]`` rotation (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w)
    Wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if theta < 1e-12:
        return np.eye(3) + Wx
    return np.eye(3) + np.sin(theta) / theta * Wx + (1 - np.cos(theta)) / theta**2 * (Wx @ Wx)


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(rotation_log(R))))


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``T_wc`` of an OpenCV camera at ``eye`` looking at ``target`` with world ``up`` pointing image-up."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to ``[3, 3]`` ``M`` in Frobenius norm (SVD projection onto SO(3)).

    Pose files stored as 4×4 matrices (7-Scenes, ScanNet, Replica) carry rotations that are orthonormal
    only to ~1e-5; readers project them so that every pose is a true rigid transform.
    """
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rigid_problem(T: np.ndarray) -> str | None:
    """Why ``T`` is not a rigid transform within :data:`RIGID_TOLERANCE`, or None when it is.

    ``T``: ``[4, 4]`` (bottom row ``0 0 0 1``), ``[3, 4]`` (``[R | t]``) or ``[3, 3]`` (a rotation), or a stack of
    them ``[..., 4, 4]`` (the message then names the first offending entry). Checked in this order: finite values
    (NaN / Inf), the bottom row, ``max |RᵀR − I|``, ``det R > 0`` (not a reflection)."""
    try:
        A = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return f"not a numeric array ({type(T).__name__})"
    if A.ndim < 2 or A.shape[-2:] not in ((4, 4), (3, 4), (3, 3)):
        return f"shape {A.shape} is not [4, 4], [3, 4] or [3, 3]"
    flat = A.reshape((-1,) + A.shape[-2:])

    def at(i: int) -> str:
        return "" if A.ndim == 2 else f" at entry {tuple(int(v) for v in np.unravel_index(i, A.shape[:-2]))}"

    bad = np.nonzero(~np.isfinite(flat).all(axis=(1, 2)))[0]
    if bad.size:
        return f"non-finite value (NaN or Inf){at(int(bad[0]))}"
    if A.shape[-2:] == (4, 4):
        row_dev = np.abs(flat[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
        bad = np.nonzero(row_dev > RIGID_TOLERANCE)[0]
        if bad.size:
            i = int(bad[0])
            return f"last row is {' '.join(f'{v:g}' for v in flat[i, 3])}, not 0 0 0 1{at(i)}"
    R = flat[:, :3, :3]
    err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = np.nonzero(err > RIGID_TOLERANCE)[0]
    if bad.size:
        i = int(bad[0])
        return f"rotation is not orthonormal (max |RᵀR − I| = {err[i]:.2e} > {RIGID_TOLERANCE:g}){at(i)}"
    det = np.linalg.det(R)
    bad = np.nonzero(det < 0)[0]
    if bad.size:
        i = int(bad[0])
        return f"rotation part is a reflection (determinant {det[i]:.6f}){at(i)}"
    return None


def check_rigid(T: np.ndarray, what: str, project: bool = False) -> np.ndarray:
    """``T`` as a float64 copy after :func:`rigid_problem`; :class:`~blurbench.errors.ConfigError` ``"<what> is not
    a rigid transform: <why>"`` otherwise (``what`` names the value and where it was given, e.g.
    ``"PoseGraph: node 3 pose"``).

    project: replace the rotation by its projection onto SO(3) (:func:`nearest_rotation`) and a ``[4, 4]``'s bottom
    row by exactly ``0 0 0 1``, so that what is stored is exactly rigid (for values that are kept, chained or read
    from files); off, the values are returned unchanged."""
    problem = rigid_problem(T)
    if problem is not None:
        raise ConfigError(f"{what} is not a rigid transform: {problem}")
    A = np.array(T, dtype=np.float64)
    if project:
        flat = A.reshape((-1,) + A.shape[-2:])
        for k in range(flat.shape[0]):
            flat[k, :3, :3] = nearest_rotation(flat[k, :3, :3])
            if flat.shape[-2:] == (4, 4):
                flat[k, 3] = (0.0, 0.0, 0.0, 1.0)
    return A
