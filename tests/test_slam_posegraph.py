"""Tests of ``blurbench.slam.posegraph``: Jacobians against central finite differences, a synthetic 40-node
loop with drifting odometry (ATE against the true poses), an exact graph, an outlier loop edge, the gauge and
the monotone cost."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from blurbench.errors import ConfigError
from blurbench.evaluation.trajectory_metrics import umeyama
from blurbench.geometry import invert_T, look_at, make_T, se3_exp, se3_log
from blurbench.slam.posegraph import (PoseGraph, _se3_exp_batch, edge_jacobians, edge_jacobians_batch,
                                      edge_residual, relative_corrections, se3_adjoint, se3_left_jacobian,
                                      se3_right_jacobian, se3_right_jacobian_inv)


def random_T(rng, t_scale=1.0):
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * t_scale)


def circle_poses(n=40, radius=2.0):
    """``[n, 4, 4]`` cameras on a wavy circle of ``radius`` m, all looking at the origin (world z up)."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), 0.3 * np.sin(2 * a)])
        out.append(look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0])))
    return np.stack(out)


def ate_se3(est, ref):
    """RMSE (m) of camera positions after the best rigid alignment (Umeyama without scale)."""
    R, t, _ = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=False)
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] @ R.T + t - ref[:, :3, 3]) ** 2, axis=1))))


SIG_ODO = (0.002, 0.02)  # odometry noise per step: 2 mm, 0.02 rad (1.15 deg): rotation drift dominates
SIG_LOOP = (0.003, 0.001)
LOOPS = [(0, 39), (0, 38), (1, 39)] + [(k, k + 20) for k in range(0, 20, 4)]  # closure + across the circle
# Bounds of test_drifting_loop_is_corrected (seed 0). Measured: ATE 81.6 mm dead-reckoned -> 9.443 mm optimised, last
# pose 333 mm -> 3.004 mm from the truth, bit-for-bit the same at 1 and 2 BLAS/OpenMP threads. The 9.4 mm is the noise
# floor of this graph's optimum (seeds 0-5: 8.9-12.1 mm; scaling the loop information by 0.1-10 or the rotation
# information by 0.3-3 moves it only to 8.7-10.6 mm), so a 3x-the-measured bound would be looser than the old 1.5 cm
# and pass almost anything. The check is instead that the optimiser reaches that optimum: measured + ~6% for the ATE
# (10 mm) and + ~1/3 for the last pose (4 mm); stopping after 2 LM iterations (11.4 mm, 4.3 mm) fails both, where the
# old 15 mm / 30 mm passed it.
DRIFT_LOOP_ATE_BOUND_M = 0.010
DRIFT_LOOP_LAST_POSE_BOUND_M = 0.004


def info(sig_t, sig_r):
    return np.diag([1 / sig_t**2] * 3 + [1 / sig_r**2] * 3)


def drifting_loop_graph(seed=0):
    """(graph, true poses, dead-reckoned initial poses): chained noisy odometry + a few correct loop edges."""
    rng = np.random.default_rng(seed)
    T_true = circle_poses()
    n = len(T_true)
    meas, est = [], [T_true[0]]
    for k in range(n - 1):
        noise = np.concatenate([rng.normal(0, SIG_ODO[0], 3), rng.normal(0, SIG_ODO[1], 3)])
        Z = invert_T(T_true[k]) @ T_true[k + 1] @ se3_exp(noise)
        meas.append(Z)
        est.append(est[-1] @ Z)
    est = np.stack(est)
    g = PoseGraph()
    for T in est:
        g.add_node(T)
    for k in range(n - 1):
        g.add_edge(k, k + 1, meas[k], info(*SIG_ODO), "odometry")
    for i, j in LOOPS:
        noise = np.concatenate([rng.normal(0, SIG_LOOP[0], 3), rng.normal(0, SIG_LOOP[1], 3)])
        g.add_edge(i, j, invert_T(T_true[i]) @ T_true[j] @ se3_exp(noise), info(*SIG_LOOP), "loop")
    return g, T_true, est


# ---------------------------------------------------------------------------------------------------------------------
# Jacobians


def numeric_jacobian(f, T, h=1e-6):
    """Central differences of ``f(T exp(ε))`` in ``ε`` ``[6]`` -> ``[6, 6]``."""
    J = np.zeros((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        J[:, k] = (f(T @ se3_exp(e)) - f(T @ se3_exp(-e))) / (2 * h)
    return J


@pytest.mark.parametrize("err_scale", [0.0, 1e-3, 0.3, 1.5])
def test_edge_jacobians_match_finite_differences(err_scale):
    rng = np.random.default_rng(7)
    for _ in range(5):
        Ti, Tj = random_T(rng), random_T(rng)
        xi = rng.normal(size=6) * err_scale
        Z = invert_T(Ti) @ Tj @ se3_exp(xi)  # the measurement is off by a twist of size err_scale
        r, Ji, Jj = edge_jacobians(Ti, Tj, Z)
        np.testing.assert_allclose(r, edge_residual(Ti, Tj, Z))
        Ni = numeric_jacobian(lambda T: edge_residual(T, Tj, Z), Ti)
        Nj = numeric_jacobian(lambda T: edge_residual(Ti, T, Z), Tj)
        np.testing.assert_allclose(Ji, Ni, atol=2e-7)
        np.testing.assert_allclose(Jj, Nj, atol=2e-7)


def test_batched_jacobians_equal_scalar_ones():
    """The optimiser's vectorised path against the scalar reference, across angle regimes (series/closed form)."""
    rng = np.random.default_rng(11)
    E = 120
    scales = np.repeat([0.0, 1e-9, 1e-5, 5e-3, 0.02, 0.3, 1.0, 2.0, 2.9, 3.1], E // 10)[:, None]
    Ti = np.stack([random_T(rng) for _ in range(E)])
    Tj = np.stack([random_T(rng) for _ in range(E)])
    xis = rng.normal(size=(E, 6)) * scales
    Z = invert_T(Ti) @ Tj @ np.stack([se3_exp(x) for x in xis])
    r, Ji, Jj = edge_jacobians_batch(Ti, Tj, Z)
    for k in range(E):
        rk, Jik, Jjk = edge_jacobians(Ti[k], Tj[k], Z[k])
        np.testing.assert_allclose(r[k], rk, atol=1e-13)
        np.testing.assert_allclose(Ji[k], Jik, atol=1e-12)
        np.testing.assert_allclose(Jj[k], Jjk, atol=1e-12)
    np.testing.assert_allclose(_se3_exp_batch(xis), np.stack([se3_exp(x) for x in xis]), atol=1e-14)


@pytest.mark.parametrize("scale", [1e-3, 0.02, 0.5, 2.5])
def test_se3_jacobians_definitions(scale):
    """exp(ξ + ε) ≈ exp(ξ) exp(J_r ε) ≈ exp(J_l ε) exp(ξ), J_r⁻¹ is the inverse, Ad conjugates."""
    rng = np.random.default_rng(3)
    xi = np.concatenate([rng.normal(size=3), rng.normal(size=3) * scale])
    E = se3_exp(xi)
    h = 1e-6
    Nr, Nl = np.zeros((6, 6)), np.zeros((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        Nr[:, k] = (se3_log(invert_T(E) @ se3_exp(xi + e)) - se3_log(invert_T(E) @ se3_exp(xi - e))) / (2 * h)
        Nl[:, k] = (se3_log(se3_exp(xi + e) @ invert_T(E)) - se3_log(se3_exp(xi - e) @ invert_T(E))) / (2 * h)
    np.testing.assert_allclose(se3_right_jacobian(xi), Nr, atol=1e-7)
    np.testing.assert_allclose(se3_left_jacobian(xi), Nl, atol=1e-7)
    np.testing.assert_allclose(se3_right_jacobian_inv(xi) @ se3_right_jacobian(xi), np.eye(6), atol=1e-12)
    T = random_T(rng)
    np.testing.assert_allclose(T @ se3_exp(xi) @ invert_T(T), se3_exp(se3_adjoint(T) @ xi), atol=1e-12)


# ---------------------------------------------------------------------------------------------------------------------
# optimisation


def test_drifting_loop_is_corrected():
    g, T_true, est = drifting_loop_graph(seed=0)
    ate0 = ate_se3(est, T_true)
    res = g.optimize(fixed=(0,))
    ate1 = ate_se3(res.T_wc, T_true)
    # measured (seed 0): 8.2 cm -> 0.94 cm (factor 8.6); the floor is set by the 2 mm / 3 mm edge noise (see the bounds)
    assert ate0 > 0.05
    assert ate1 < DRIFT_LOOP_ATE_BOUND_M, ate1
    assert ate0 / ate1 > 5.0
    assert res.converged and res.final_cost < 0.05 * res.initial_cost
    assert res.rejected == []
    np.testing.assert_allclose(g.T_wc, res.T_wc)  # written back
    # the raw (unaligned) drift of the last pose is removed too: node 0 is the true pose
    assert np.linalg.norm(res.T_wc[-1, :3, 3] - T_true[-1, :3, 3]) < DRIFT_LOOP_LAST_POSE_BOUND_M
    assert np.linalg.norm(est[-1, :3, 3] - T_true[-1, :3, 3]) > 0.03


def test_cost_is_monotone_and_gauge_is_held():
    g, T_true, est = drifting_loop_graph(seed=1)
    res = g.optimize(fixed=(0, 7), robust=None)
    h = np.array(res.cost_history)
    assert len(h) >= 3
    assert np.all(np.diff(h) <= 1e-12 * h[0])
    assert h[-1] < 0.05 * h[0]
    for k in (0, 7):  # fixed nodes are bit-exact
        np.testing.assert_array_equal(res.T_wc[k], est[k])
    assert not np.allclose(res.T_wc[8], est[8])


def test_exact_graph_stays_put():
    T_true = circle_poses(12)
    g = PoseGraph()
    for T in T_true:
        g.add_node(T)
    for k in range(11):
        g.add_edge(k, k + 1, invert_T(T_true[k]) @ T_true[k + 1], info(0.01, 0.01))
    g.add_edge(0, 11, invert_T(T_true[0]) @ T_true[11], info(0.01, 0.01), "loop")
    res = g.optimize()
    assert res.initial_cost < 1e-18
    np.testing.assert_allclose(res.T_wc, T_true, atol=1e-12)
    assert res.converged and res.iterations <= 1


def test_outlier_loop_edge_is_survived_with_huber():
    g, T_true, est = drifting_loop_graph(seed=0)
    clean = ate_se3(g.optimize(update=False).T_wc, T_true)
    # a confident but wrong loop: 1 m and 30 degrees away from the truth
    bad = invert_T(T_true[5]) @ T_true[30] @ se3_exp(np.array([0.8, -0.5, 0.3, 0.2, -0.4, 0.3]))
    k_bad = g.add_edge(5, 30, bad, info(*SIG_LOOP), "loop")
    plain = g.optimize(robust=None, update=False)
    huber = g.optimize(robust="huber", max_iterations=150, update=False)
    huber_only = g.optimize(robust="huber", reject_outliers=False, max_iterations=150, update=False)
    cauchy = g.optimize(robust="cauchy", reject_outliers=False, max_iterations=150, update=False)
    # measured: clean 0.94 cm, least squares 17.9 cm, Huber alone 4.7 cm, Huber + rejection 0.94 cm,
    # Cauchy 0.9 cm
    assert ate_se3(plain.T_wc, T_true) > 0.1
    assert huber.rejected == [k_bad]
    assert huber.edge_weights[k_bad] == 0.0 and np.all(huber.edge_weights[:k_bad] > 0.5)
    assert ate_se3(huber.T_wc, T_true) < 1.1 * clean
    assert ate_se3(huber_only.T_wc, T_true) < 0.5 * ate_se3(plain.T_wc, T_true)
    assert ate_se3(cauchy.T_wc, T_true) < 1.5 * clean


def test_relative_corrections_move_anchored_points():
    rng = np.random.default_rng(5)
    Tb = np.stack([random_T(rng) for _ in range(4)])
    Ta = np.stack([random_T(rng) for _ in range(4)])
    C = relative_corrections(Tb, Ta)
    np.testing.assert_allclose(C @ Tb, Ta, atol=1e-12)
    X_c = np.array([0.3, -0.2, 1.5, 1.0])  # a point fixed in keyframe 2's camera frame
    np.testing.assert_allclose(C[2] @ (Tb[2] @ X_c), Ta[2] @ X_c, atol=1e-12)
    np.testing.assert_allclose(relative_corrections(Tb, Tb), np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-12)


def test_errors():
    g = PoseGraph()
    g.add_node(np.eye(4))
    g.add_node(np.eye(4))
    with pytest.raises(ConfigError, match="does not exist"):
        g.add_edge(0, 2, np.eye(4))
    with pytest.raises(ConfigError, match="kind"):
        g.add_edge(0, 1, np.eye(4), kind="imu")
    with pytest.raises(ConfigError, match="rigid"):
        g.add_edge(0, 1, np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ConfigError, match="semi-definite"):
        g.add_edge(0, 1, np.eye(4), information=-np.eye(6))
    g.add_edge(0, 1, np.eye(4))
    with pytest.raises(ConfigError, match="fix at least one"):
        g.optimize(fixed=())
    with pytest.raises(ConfigError, match="robust"):
        g.optimize(robust="tukey")
