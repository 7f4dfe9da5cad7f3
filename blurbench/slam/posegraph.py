"""SE(3) pose-graph optimisation (Levenberg–Marquardt, sparse normal equations, robust re-weighting).

Nodes are keyframe poses ``T_wc`` (``[4, 4]`` float64, camera-to-world, OpenCV camera axes, metres). An edge
``(i, j, T_i_j, Ω, kind)`` measures the pose of keyframe ``j`` in the camera frame of keyframe ``i``,
``T_i_j ≈ T_wc_i⁻¹ T_wc_j`` (it maps points from camera ``j`` to camera ``i``), with information matrix ``Ω``
(``[6, 6]``, the inverse covariance of the error twist, ordered like every twist in blurbench: ``(ρ, ω)``,
translation in metres first, rotation in radians second) and ``kind`` ``"odometry"`` or ``"loop"``.

Error of an edge (a twist ``[6]``)::

    r_ij = log( T_i_j⁻¹ · T_wc_i⁻¹ · T_wc_j )                  (blurbench.geometry.se3_log)

Cost: ``F = ½ Σ ρ(r_ijᵀ Ω_ij r_ij)`` with ``ρ(s²) = s²`` (least squares), Huber
``ρ(s²) = s² (s ≤ δ), 2δs − δ² (s > δ)`` or Cauchy ``ρ(s²) = δ² log(1 + s²/δ²)`` on the Mahalanobis
length ``s`` of the edge, minimised by iteratively re-weighted Levenberg–Marquardt.

Updates are right perturbations, ``T_wc_k ← T_wc_k · exp(δ_k)`` (``δ_k`` a body-frame twist). The analytic
Jacobians of the error are (exact, not the small-error approximation ``J_r⁻¹ ≈ I``)::

    ∂r/∂δ_j =  J_r⁻¹(r)
    ∂r/∂δ_i = −J_r⁻¹(r) · Ad(T_wc_j⁻¹ T_wc_i)

where ``J_r`` is SE(3)'s right Jacobian (``J_r(ξ) = J_l(−ξ)``; Barfoot, *State Estimation for Robotics*,
2017, eqs. 7.83–7.86 for ``J_l`` and its ``Q`` block) and ``Ad(T) = [[R, t^ R], [0, R]]`` is the adjoint for
``(ρ, ω)`` twists. ``tests/test_slam_posegraph.py`` checks both against central finite differences.

The normal equations ``(H + λ D) δ = −g`` are assembled in ``scipy.sparse`` (6×6 blocks per edge) over the free
nodes only (the fixed nodes remove the 6-DoF gauge freedom) and solved by a sparse LU; ``D`` is
``diag(H)`` (Marquardt's scaling) with a floor. A step is accepted only if it lowers the robust cost, so the
cost sequence is monotone non-increasing.

Outliers: Huber bounds a wrong loop edge's pull but does not cancel it, so after a robust run the loop edges whose
``rᵀ Ω r`` still exceeds χ²₆(0.999) are left out and the graph is re-optimised from its initial poses (odometry
edges are never left out); :attr:`OptimizeResult.rejected` lists them. On the synthetic 40-node loop of the tests a
1 m / 30° wrong loop edge leaves ATE 4.7 cm with Huber alone, 0.94 cm with the rejection (0.94 cm without the
wrong edge; plain least squares: 17.9 cm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import ConfigError
from ..geometry import check_rigid, invert_T, make_T, rotmat_to_quat, se3_log

EDGE_KINDS = ("odometry", "loop")
ROBUST_KERNELS = (None, "huber", "cauchy")
# sqrt of the 95 % quantile of χ²(6): a residual with the stated information exceeds it 5 % of the time
DEFAULT_HUBER_DELTA = math.sqrt(12.591587243743977)
# 99.9 % quantile of χ²(6): a loop edge above it after a robust optimisation is treated as an outlier
OUTLIER_CHI2 = 22.457744484825323


# ---------------------------------------------------------------------------------------------------------------------
# SE(3) Jacobians for twists (ρ, ω)


def _hat(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian ``J_l(φ)`` ``[3, 3]`` of the axis-angle vector ``φ`` ``[3]`` (radians)."""
    phi = np.asarray(phi, dtype=np.float64)
    th = float(np.linalg.norm(phi))
    P = _hat(phi)
    if th < 1e-5:
        return np.eye(3) + 0.5 * P + (P @ P) / 6.0
    return (np.eye(3) + 2.0 * math.sin(0.5 * th) ** 2 / th**2 * P + (th - math.sin(th)) / th**3 * (P @ P))


def so3_left_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_left_jacobian`, ``[3, 3]`` (closed form)."""
    phi = np.asarray(phi, dtype=np.float64)
    th = float(np.linalg.norm(phi))
    P = _hat(phi)
    if th < 1e-2:
        t2 = th * th
        coef = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    else:  # (1 - (θ/2) cot(θ/2)) / θ²
        h = 0.5 * th
        coef = (1.0 - h * math.cos(h) / math.sin(h)) / th**2
    return np.eye(3) - 0.5 * P + coef * (P @ P)


def _se3_Q(rho: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The ``Q(ρ, φ)`` block of SE(3)'s left Jacobian (Barfoot 2017, eq. 7.86), ``[3, 3]``."""
    th = float(np.linalg.norm(phi))
    R_ = _hat(rho)
    P = _hat(phi)
    PR = P @ R_
    RP = R_ @ P
    PRP = PR @ P
    if th < 1e-2:  # Taylor series (the closed forms cancel catastrophically near 0)
        t2 = th * th
        c1 = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
        c2 = 1.0 / 24.0 - t2 / 720.0 + t2 * t2 / 40320.0
        c3 = 1.0 / 120.0 - t2 / 2520.0 + t2 * t2 / 120960.0
    else:
        s, c = math.sin(th), math.cos(th)
        c1 = (th - s) / th**3
        c2 = (th**2 + 2.0 * c - 2.0) / (2.0 * th**4)
        c3 = (2.0 * th - 3.0 * s + th * c) / (2.0 * th**5)
    return (0.5 * R_ + c1 * (PR + RP + PRP) + c2 * (P @ PR + RP @ P - 3.0 * PRP)
            + c3 * (PRP @ P + P @ PRP))


def se3_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """SE(3) left Jacobian ``[6, 6]`` of the twist ``ξ = (ρ, ω)``: ``exp(ξ + ε) ≈ exp(J_l ε) exp(ξ)``."""
    xi = np.asarray(xi, dtype=np.float64)
    J = so3_left_jacobian(xi[3:])
    out = np.zeros((6, 6))
    out[:3, :3] = J
    out[3:, 3:] = J
    out[:3, 3:] = _se3_Q(xi[:3], xi[3:])
    return out


def se3_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """SE(3) right Jacobian ``[6, 6]``: ``exp(ξ + ε) ≈ exp(ξ) exp(J_r ε)``; ``J_r(ξ) = J_l(−ξ)``."""
    return se3_left_jacobian(-np.asarray(xi, dtype=np.float64))


def se3_right_jacobian_inv(xi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`se3_right_jacobian`, ``[6, 6]``, in closed form:
    ``[[J⁻¹, −J⁻¹ Q J⁻¹], [0, J⁻¹]]`` with ``J = J_l^{SO(3)}(−ω)``, ``Q = Q(−ρ, −ω)``."""
    xi = -np.asarray(xi, dtype=np.float64)
    Ji = so3_left_jacobian_inv(xi[3:])
    out = np.zeros((6, 6))
    out[:3, :3] = Ji
    out[3:, 3:] = Ji
    out[:3, 3:] = -Ji @ _se3_Q(xi[:3], xi[3:]) @ Ji
    return out


def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint ``[6, 6]`` of ``T [4, 4]`` for ``(ρ, ω)`` twists: ``T exp(ξ) T⁻¹ = exp(Ad(T) ξ)``."""
    R = T[:3, :3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[:3, 3:] = _hat(T[:3, 3]) @ R
    return out


def edge_residual(T_wc_i: np.ndarray, T_wc_j: np.ndarray, T_i_j: np.ndarray) -> np.ndarray:
    """Error twist ``[6]`` ``log(T_i_j⁻¹ T_wc_i⁻¹ T_wc_j)`` (``(ρ, ω)``; zero when the measurement fits)."""
    return se3_log(invert_T(T_i_j) @ invert_T(T_wc_i) @ T_wc_j)


def edge_jacobians(T_wc_i: np.ndarray, T_wc_j: np.ndarray, T_i_j: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r [6], ∂r/∂δ_i [6, 6], ∂r/∂δ_j [6, 6])`` for right perturbations ``T_wc_k · exp(δ_k)``."""
    r = edge_residual(T_wc_i, T_wc_j, T_i_j)
    Jinv = se3_right_jacobian_inv(r)
    Jj = Jinv
    Ji = -Jinv @ se3_adjoint(invert_T(T_wc_j) @ T_wc_i)
    return r, Ji, Jj


# batched versions (the optimiser's fast path; the scalar functions above are their reference in the tests)


def _hat_batch(v: np.ndarray) -> np.ndarray:
    """``[E, 3]`` -> ``[E, 3, 3]`` skew-symmetric matrices."""
    O = np.zeros(v.shape[:-1] + (3, 3))
    O[..., 0, 1], O[..., 0, 2] = -v[..., 2], v[..., 1]
    O[..., 1, 0], O[..., 1, 2] = v[..., 2], -v[..., 0]
    O[..., 2, 0], O[..., 2, 1] = -v[..., 1], v[..., 0]
    return O


def _rotation_log_batch(R: np.ndarray) -> np.ndarray:
    """``[E, 3, 3]`` rotations -> ``[E, 3]`` axis-angle (angle in [0, π]), as :func:`geometry.rotation_log`."""
    q = rotmat_to_quat(R)
    v, w = q[:, :3], q[:, 3]
    n = np.linalg.norm(v, axis=1)
    small = n < 1e-12
    scale = np.where(small, 2.0 / np.maximum(w, 1e-300), 2.0 * np.arctan2(n, w) / np.where(small, 1.0, n))
    return v * scale[:, None]


def _so3_jl_inv_batch(phi: np.ndarray) -> np.ndarray:
    """Batched :func:`so3_left_jacobian_inv`: ``[E, 3]`` -> ``[E, 3, 3]``."""
    th = np.linalg.norm(phi, axis=1)
    P = _hat_batch(phi)
    small = th < 1e-2
    t2 = th * th
    h = np.where(small, 1.0, 0.5 * th)
    exact = (1.0 - h * np.cos(h) / np.sin(h)) / np.where(small, 1.0, t2)
    coef = np.where(small, 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0, exact)
    return np.eye(3) - 0.5 * P + coef[:, None, None] * (P @ P)


def _se3_Q_batch(rho: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Batched :func:`_se3_Q`: ``[E, 3], [E, 3]`` -> ``[E, 3, 3]``."""
    th = np.linalg.norm(phi, axis=1)
    small = th < 1e-2
    ts = np.where(small, 1.0, th)
    t2 = th * th
    s, c = np.sin(ts), np.cos(ts)
    c1 = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - s) / ts**3)
    c2 = np.where(small, 1.0 / 24.0 - t2 / 720.0 + t2 * t2 / 40320.0, (ts**2 + 2.0 * c - 2.0) / (2.0 * ts**4))
    c3 = np.where(small, 1.0 / 120.0 - t2 / 2520.0 + t2 * t2 / 120960.0,
                  (2.0 * ts - 3.0 * s + ts * c) / (2.0 * ts**5))
    R_ = _hat_batch(rho)
    P = _hat_batch(phi)
    PR, RP = P @ R_, R_ @ P
    PRP = PR @ P
    c1, c2, c3 = c1[:, None, None], c2[:, None, None], c3[:, None, None]
    return 0.5 * R_ + c1 * (PR + RP + PRP) + c2 * (P @ PR + RP @ P - 3.0 * PRP) + c3 * (PRP @ P + P @ PRP)


def _se3_exp_batch(xi: np.ndarray) -> np.ndarray:
    """``[E, 6]`` twists ``(ρ, ω)`` -> ``[E, 4, 4]``, as :func:`geometry.se3_exp` (Rodrigues, ``t = J_l(ω) ρ``)."""
    w = xi[:, 3:]
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-2
    ts = np.where(small, 1.0, th)
    t2 = th * th
    A = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)          # sin θ / θ
    B = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * np.sin(0.5 * ts) ** 2 / ts**2)  # (1-cos θ)/θ²
    C = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - np.sin(ts)) / ts**3)
    W = _hat_batch(w)
    WW = W @ W
    R = np.eye(3) + A[:, None, None] * W + B[:, None, None] * WW
    V = np.eye(3) + B[:, None, None] * W + C[:, None, None] * WW
    return make_T(R, np.einsum("eij,ej->ei", V, xi[:, :3]))


def _se3_log_batch(T: np.ndarray) -> np.ndarray:
    """``[E, 4, 4]`` -> ``[E, 6]`` twists ``(ρ, ω)``, as :func:`geometry.se3_log`."""
    phi = _rotation_log_batch(T[:, :3, :3])
    rho = np.einsum("eij,ej->ei", _so3_jl_inv_batch(phi), T[:, :3, 3])
    return np.concatenate([rho, phi], axis=1)


def _se3_right_jacobian_inv_batch(xi: np.ndarray) -> np.ndarray:
    """Batched :func:`se3_right_jacobian_inv`: ``[E, 6]`` -> ``[E, 6, 6]``."""
    m = -xi
    Ji = _so3_jl_inv_batch(m[:, 3:])
    out = np.zeros((len(xi), 6, 6))
    out[:, :3, :3] = Ji
    out[:, 3:, 3:] = Ji
    out[:, :3, 3:] = -Ji @ _se3_Q_batch(m[:, :3], m[:, 3:]) @ Ji
    return out


def _se3_adjoint_batch(T: np.ndarray) -> np.ndarray:
    """Batched :func:`se3_adjoint`: ``[E, 4, 4]`` -> ``[E, 6, 6]``."""
    R = T[:, :3, :3]
    out = np.zeros((len(T), 6, 6))
    out[:, :3, :3] = R
    out[:, 3:, 3:] = R
    out[:, :3, 3:] = _hat_batch(T[:, :3, 3]) @ R
    return out


def edge_residuals_batch(T_wc_i: np.ndarray, T_wc_j: np.ndarray, T_i_j: np.ndarray) -> np.ndarray:
    """Batched :func:`edge_residual`: ``[E, 4, 4]`` ×3 -> ``[E, 6]``."""
    return _se3_log_batch(invert_T(T_i_j) @ invert_T(T_wc_i) @ T_wc_j)


def edge_jacobians_batch(T_wc_i: np.ndarray, T_wc_j: np.ndarray, T_i_j: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched :func:`edge_jacobians`: ``(r [E, 6], ∂r/∂δ_i [E, 6, 6], ∂r/∂δ_j [E, 6, 6])``."""
    r = edge_residuals_batch(T_wc_i, T_wc_j, T_i_j)
    Jinv = _se3_right_jacobian_inv_batch(r)
    return r, -Jinv @ _se3_adjoint_batch(invert_T(T_wc_j) @ T_wc_i), Jinv


# ---------------------------------------------------------------------------------------------------------------------
# robust kernels on the squared Mahalanobis length s² = rᵀ Ω r


def _robust_rho_and_weight(s2: np.ndarray, robust: str | None, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """``(ρ(s²) [E], w = ρ'(s²) [E])``: the robust cost and the IRLS weight of each edge."""
    s2 = np.asarray(s2, dtype=np.float64)
    if robust is None:
        return s2.copy(), np.ones_like(s2)
    if robust == "huber":
        s = np.sqrt(s2)
        inl = s <= delta
        rho = np.where(inl, s2, 2.0 * delta * s - delta * delta)
        w = np.where(inl, 1.0, delta / np.maximum(s, 1e-300))
        return rho, w
    if robust == "cauchy":
        d2 = delta * delta
        return d2 * np.log1p(s2 / d2), 1.0 / (1.0 + s2 / d2)
    raise ConfigError(f"PoseGraph.optimize: unknown robust kernel {robust!r}; expected one of {ROBUST_KERNELS}")


# ---------------------------------------------------------------------------------------------------------------------
# the graph


@dataclass
class Edge:
    """A relative-pose measurement: ``T_i_j [4, 4]`` ≈ ``T_wc_i⁻¹ T_wc_j`` with ``information [6, 6]`` over
    ``(ρ [m], ω [rad])``; ``kind`` ``"odometry"`` or ``"loop"``."""

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    kind: str = "odometry"


@dataclass
class OptimizeResult:
    """Outcome of :meth:`PoseGraph.optimize`.

    T_wc: ``[N, 4, 4]`` optimised camera-to-world poses (float64, metres); initial_cost / final_cost: the
    robust cost ``½ Σ ρ(rᵀ Ω r)`` before and after; iterations: LM iterations run; converged: a convergence
    test was met (else the iteration limit stopped it); cost_history: the cost after every iteration (its
    first entry is ``initial_cost``; monotone non-increasing); edge_chi2: ``[E]`` final ``rᵀ Ω r`` per edge
    (a loop edge far above χ²₆ quantiles is an outlier); edge_weights: ``[E]`` final IRLS weights (1 = inlier,
    0 = rejected); rejected: indices of the loop edges left out as outliers; message: why it stopped.
    """

    T_wc: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int
    converged: bool
    cost_history: list[float] = field(default_factory=list)
    edge_chi2: np.ndarray = field(default_factory=lambda: np.zeros(0))
    edge_weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rejected: list[int] = field(default_factory=list)
    message: str = ""


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    """A copy of ``T`` checked as a ``[4, 4]`` rigid transform (:func:`blurbench.geometry.check_rigid`, its one
    tolerance). Kept as given, not projected: a fixed node stays bit-exact (the gauge), and the residuals' logarithm
    (through the quaternion) reads a rotation within the tolerance as its nearest rotation."""
    if np.shape(T) != (4, 4):
        raise ConfigError(f"PoseGraph: {what} must be a [4, 4] transform, got shape {np.shape(T)}")
    return check_rigid(T, f"PoseGraph: {what}")


class PoseGraph:
    """A graph of keyframe poses ``T_wc`` and relative-pose edges (see the module docstring for the model).

    >>> g = PoseGraph(); a = g.add_node(np.eye(4)); b = g.add_node(T1)
    >>> g.add_edge(a, b, T_a_b, information=np.eye(6), kind="odometry")
    >>> res = g.optimize(fixed=(a,))
    """

    def __init__(self) -> None:
        self._poses: list[np.ndarray] = []
        self.edges: list[Edge] = []

    # -- construction --------------------------------------------------------------------------------------------------

    def add_node(self, T_wc: np.ndarray) -> int:
        """Append a node with initial pose ``T_wc [4, 4]``; returns its index (0, 1, 2, ...)."""
        self._poses.append(_check_pose(T_wc, f"node {len(self._poses)} pose"))
        return len(self._poses) - 1

    def add_edge(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray | None = None,
                 kind: str = "odometry") -> int:
        """Add a measurement ``T_i_j [4, 4]`` (pose of node ``j`` in the frame of node ``i``) with
        ``information [6, 6]`` over ``(ρ, ω)`` (``None``: identity); returns the edge index."""
        n = len(self._poses)
        for name, k in (("i", i), ("j", j)):
            if not (0 <= int(k) < n):
                raise ConfigError(f"PoseGraph.add_edge: node {name}={k} does not exist (graph has {n} nodes)")
        if int(i) == int(j):
            raise ConfigError(f"PoseGraph.add_edge: self edge on node {i}")
        if kind not in EDGE_KINDS:
            raise ConfigError(f"PoseGraph.add_edge: kind {kind!r} is not one of {EDGE_KINDS}")
        Om = np.eye(6) if information is None else np.asarray(information, dtype=np.float64)
        if Om.shape != (6, 6) or not np.all(np.isfinite(Om)):
            raise ConfigError(f"PoseGraph.add_edge({i}, {j}): information must be a finite [6, 6] matrix, "
                              f"got shape {Om.shape}")
        Om = 0.5 * (Om + Om.T)
        if np.linalg.eigvalsh(Om).min() < -1e-9 * max(1.0, float(np.abs(Om).max())):
            raise ConfigError(f"PoseGraph.add_edge({i}, {j}): information matrix is not positive semi-definite")
        self.edges.append(Edge(int(i), int(j), _check_pose(T_i_j, f"edge ({i}, {j}) measurement"), Om, kind))
        return len(self.edges) - 1

    def set_pose(self, k: int, T_wc: np.ndarray) -> None:
        """Replace the current estimate of node ``k``."""
        self._poses[k] = _check_pose(T_wc, f"node {k} pose")

    @property
    def num_nodes(self) -> int:
        return len(self._poses)

    @property
    def T_wc(self) -> np.ndarray:
        """``[N, 4, 4]`` current node poses (a copy)."""
        return np.stack(self._poses) if self._poses else np.zeros((0, 4, 4))

    # -- evaluation ----------------------------------------------------------------------------------------------------

    def _edge_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(i [E], j [E], T_i_j [E, 4, 4], Ω [E, 6, 6])`` of all edges, stacked."""
        if not self.edges:
            return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)))
        return (np.array([e.i for e in self.edges]), np.array([e.j for e in self.edges]),
                np.stack([e.T_i_j for e in self.edges]), np.stack([e.information for e in self.edges]))

    def edge_chi2(self, T_wc: np.ndarray | None = None) -> np.ndarray:
        """``[E]`` squared Mahalanobis errors ``rᵀ Ω r`` of every edge at ``T_wc [N, 4, 4]`` (default: current)."""
        P = self.T_wc if T_wc is None else np.asarray(T_wc, dtype=np.float64)
        ii, jj, Z, Om = self._edge_arrays()
        if len(ii) == 0:
            return np.zeros(0)
        r = edge_residuals_batch(P[ii], P[jj], Z)
        return np.einsum("ea,eab,eb->e", r, Om, r)

    def cost(self, T_wc: np.ndarray | None = None, robust: str | None = "huber",
             huber_delta: float = DEFAULT_HUBER_DELTA, active: np.ndarray | None = None) -> float:
        """Robust cost ``½ Σ ρ(rᵀ Ω r)`` at ``T_wc`` (default: the current poses) over the edges where the boolean
        mask ``active [E]`` is true (default: all)."""
        rho, _ = _robust_rho_and_weight(self.edge_chi2(T_wc), robust, huber_delta)
        if active is not None:
            rho = rho[np.asarray(active, dtype=bool)]
        return 0.5 * float(rho.sum())

    # -- optimisation --------------------------------------------------------------------------------------------------

    def _linearise(self, P: np.ndarray, free_index: np.ndarray, active: np.ndarray, robust: str | None,
                   delta: float) -> tuple[sp.csc_matrix, np.ndarray]:
        """Sparse ``H`` ``[6F, 6F]`` and gradient ``g`` ``[6F]`` over the free nodes (IRLS-weighted, active edges)."""
        nf = int((free_index >= 0).sum())
        ii, jj, Z, Om = self._edge_arrays()
        sel = np.nonzero(active)[0]
        ii, jj, Z, Om = ii[sel], jj[sel], Z[sel], Om[sel]
        r, Ji, Jj = edge_jacobians_batch(P[ii], P[jj], Z)
        _, w = _robust_rho_and_weight(np.einsum("ea,eab,eb->e", r, Om, r), robust, delta)
        Omw = w[:, None, None] * Om
        Omr = np.einsum("eab,eb->ea", Omw, r)
        g = np.zeros((nf, 6))
        blocks, brow, bcol = [], [], []
        fi, fj = free_index[ii], free_index[jj]
        J = {0: Ji, 1: Jj}
        F = {0: fi, 1: fj}
        for a in (0, 1):
            ok_a = F[a] >= 0
            np.add.at(g, F[a][ok_a], np.einsum("eba,eb->ea", J[a][ok_a], Omr[ok_a]))
            JaT_Om = np.einsum("eba,ebc->eac", J[a], Omw)
            for b in (0, 1):
                ok = ok_a & (F[b] >= 0)
                blocks.append(JaT_Om[ok] @ J[b][ok])
                brow.append(F[a][ok])
                bcol.append(F[b][ok])
        blk = np.concatenate(blocks) if blocks else np.zeros((0, 6, 6))
        br = np.concatenate(brow)
        bc = np.concatenate(bcol)
        k6 = np.arange(6)
        rows = np.broadcast_to(6 * br[:, None, None] + k6[None, :, None], blk.shape)
        cols = np.broadcast_to(6 * bc[:, None, None] + k6[None, None, :], blk.shape)
        H = sp.coo_matrix((blk.ravel(), (rows.ravel(), cols.ravel())), shape=(6 * nf, 6 * nf)).tocsc()
        return H, g.ravel()

    def _levenberg_marquardt(self, P: np.ndarray, free_nodes: list[int], free_index: np.ndarray,
                             active: np.ndarray, max_iterations: int, robust: str | None, delta: float,
                             lambda_init: float, tolerance: float):
        """One LM run from poses ``P [N, 4, 4]``; returns ``(P, cost_history, iterations, converged, message)``."""
        cost = self.cost(P, robust, delta, active)
        history = [cost]
        lam = lambda_init
        if not free_nodes or not active.any():
            return P, history, 0, True, "nothing to optimise"
        it = 0
        while it < max_iterations:
            it += 1
            H, g = self._linearise(P, free_index, active, robust, delta)
            if np.abs(g).max() <= tolerance * max(1.0, cost):
                history.append(cost)
                return P, history, it, True, "gradient below tolerance"
            diag = H.diagonal()
            floor = 1e-9 * max(1.0, float(diag.max()))
            D = np.maximum(diag, floor)
            while True:  # raise the damping until a step lowers the cost
                try:
                    delta_x = spla.spsolve((H + sp.diags(lam * D)).tocsc(), -g)
                except RuntimeError:  # singular factorisation
                    delta_x = np.full_like(g, np.nan)
                new_cost = np.inf
                if np.all(np.isfinite(delta_x)):
                    Pn = P.copy()
                    Pn[free_nodes] = P[free_nodes] @ _se3_exp_batch(delta_x.reshape(-1, 6))
                    new_cost = self.cost(Pn, robust, delta, active)
                if new_cost <= cost:
                    break
                lam *= 4.0
                if lam > 1e12:
                    history.append(cost)
                    return P, history, it, True, "no step lowers the cost (local minimum)"
            rel = (cost - new_cost) / max(cost, 1e-300)
            P, cost = Pn, new_cost
            history.append(cost)
            lam = max(lam / 3.0, 1e-12)
            if rel < tolerance or np.abs(delta_x).max() < tolerance:
                return P, history, it, True, "cost decrease or step below tolerance"
        return P, history, it, False, f"iteration limit ({max_iterations}) reached"

    def optimize(self, fixed: Iterable[int] = (0,), max_iterations: int = 50, robust: str | None = "huber",
                 huber_delta: float = DEFAULT_HUBER_DELTA, reject_outliers: bool = True,
                 outlier_chi2: float = OUTLIER_CHI2, max_rejection_rounds: int = 3, lambda_init: float = 1e-4,
                 tolerance: float = 1e-10, update: bool = True) -> OptimizeResult:
        """Levenberg–Marquardt on the node poses, with robust re-weighting and loop-outlier rejection.

        fixed: node indices held constant (at least one: they fix the gauge); max_iterations: LM iterations per
        round; robust: ``"huber"`` (default), ``"cauchy"`` or ``None`` (plain least squares); huber_delta: the
        kernel's scale ``δ`` on the Mahalanobis length (default ``√χ²₆(0.95)`` ≈ 3.55).

        Huber bounds a wrong loop edge's pull but does not remove it (its force stays ``δ·√Ω``, large for a
        confident loop), so with a robust kernel and ``reject_outliers`` the graph is re-optimised from the
        initial poses without the *loop* edges whose final ``rᵀ Ω r`` exceeds ``outlier_chi2`` (default
        χ²₆(0.999) ≈ 22.46), up to ``max_rejection_rounds`` times (the g2o / ORB-SLAM practice). Odometry edges
        are never rejected. lambda_init: initial damping relative to ``diag(H)``; tolerance: stop when the
        relative cost decrease, the step's largest component or the gradient falls below it; update: write the
        result back into the graph.

        Returns an :class:`OptimizeResult` whose ``initial_cost`` / ``cost_history`` refer to the edges of the
        last round (so ``final_cost ≤ initial_cost``) and ``rejected`` lists the edges left out.
        """
        if robust not in ROBUST_KERNELS:
            raise ConfigError(f"PoseGraph.optimize: unknown robust kernel {robust!r}; expected one of "
                              f"{ROBUST_KERNELS}")
        if not (huber_delta > 0):
            raise ConfigError(f"PoseGraph.optimize: huber_delta must be > 0, got {huber_delta}")
        if max_iterations < 0:
            raise ConfigError(f"PoseGraph.optimize: max_iterations must be >= 0, got {max_iterations}")
        if not (outlier_chi2 > 0):
            raise ConfigError(f"PoseGraph.optimize: outlier_chi2 must be > 0, got {outlier_chi2}")
        n = self.num_nodes
        fixed_set = {int(k) for k in fixed}
        if not fixed_set:
            raise ConfigError("PoseGraph.optimize: fix at least one node (fixed=(0,)): a pose graph is only "
                              "defined up to a global rigid motion")
        bad = sorted(k for k in fixed_set if not (0 <= k < n))
        if bad:
            raise ConfigError(f"PoseGraph.optimize: fixed nodes {bad} do not exist (graph has {n} nodes)")
        P0 = self.T_wc
        free_nodes = [k for k in range(n) if k not in fixed_set]
        free_index = -np.ones(n, dtype=np.int64)
        free_index[free_nodes] = np.arange(len(free_nodes))
        is_loop = np.array([e.kind == "loop" for e in self.edges], dtype=bool)
        active = np.ones(len(self.edges), dtype=bool)
        total_it = 0
        rounds = max(0, int(max_rejection_rounds)) if (reject_outliers and robust is not None) else 0
        for rnd in range(rounds + 1):
            P, history, its, converged, message = self._levenberg_marquardt(
                P0, free_nodes, free_index, active, max_iterations, robust, huber_delta, lambda_init, tolerance)
            total_it += its
            if rnd == rounds:
                break
            chi2 = self.edge_chi2(P) if self.edges else np.zeros(0)
            new_out = active & is_loop & (chi2 > outlier_chi2)
            if not new_out.any():
                break
            active &= ~new_out
        chi2 = self.edge_chi2(P) if self.edges else np.zeros(0)
        _, w = _robust_rho_and_weight(chi2, robust, huber_delta)
        w = np.where(active, w, 0.0)
        if update:
            self._poses = [T.copy() for T in P]
        return OptimizeResult(T_wc=P, initial_cost=history[0], final_cost=history[-1], iterations=total_it,
                              converged=converged, cost_history=history, edge_chi2=chi2, edge_weights=w,
                              rejected=[int(k) for k in np.nonzero(~active)[0]], message=message)


def relative_corrections(T_before: np.ndarray, T_after: np.ndarray) -> np.ndarray:
    """Per-node rigid corrections ``C_k = T_wc_after_k · T_wc_before_k⁻¹`` ``[N, 4, 4]`` (world → world).

    ``T_before``, ``T_after``: ``[N, 4, 4]`` (or ``[4, 4]``) camera-to-world poses of the same nodes before and
    after optimisation. A world point anchored to keyframe ``k`` (fixed in its camera frame) moves to
    ``C_k · X_w``; the map applies it to the Gaussians anchored to each keyframe (means by ``C_k``, rotations by
    ``C_k``'s rotation). ``C_k · T_before_k == T_after_k``.
    """
    Tb = np.asarray(T_before, dtype=np.float64)
    Ta = np.asarray(T_after, dtype=np.float64)
    if Tb.shape != Ta.shape or Tb.shape[-2:] != (4, 4):
        raise ConfigError(f"relative_corrections: T_before {Tb.shape} and T_after {Ta.shape} must both be "
                          "[N, 4, 4] (or [4, 4])")
    return Ta @ invert_T(Tb)
