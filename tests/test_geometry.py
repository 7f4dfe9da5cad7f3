"""Tests of ``blurbench.geometry`` against scipy.spatial.transform.Rotation (which, like TUM and blurbench,
stores quaternions as ``(x, y, z, w)``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from blurbench.geometry import (extrapolate_pose, interpolate_pose, interpolate_trajectory, invert_T, look_at,
                                make_T, pose_from_tum, pose_to_tum, quat_to_rotmat, rotation_angle_deg,
                                rotation_exp, rotation_log, rotmat_to_quat, slerp)


@pytest.fixture
def rng():
    return np.random.default_rng(20240611)


def random_rotations(rng, n):
    return Rotation.random(n, random_state=rng)


def random_T(rng, n=None):
    m = 1 if n is None else n
    R = random_rotations(rng, m).as_matrix()
    t = rng.normal(size=(m, 3))
    T = make_T(R, t)
    return T[0] if n is None else T


def angle_between(Ra, Rb):
    """Rotation angle (rad) of Ra^T Rb, by scipy."""
    return Rotation.from_matrix(Ra.T @ Rb).magnitude()


# ---------------------------------------------------------------------------------------------------------------------
# quaternions <-> rotation matrices


def test_quat_to_rotmat_matches_scipy(rng):
    rots = random_rotations(rng, 500)
    q = rots.as_quat()  # (x, y, z, w)
    np.testing.assert_allclose(quat_to_rotmat(q), rots.as_matrix(), rtol=0, atol=1e-12)


def test_quat_to_rotmat_normalises_and_handles_sign(rng):
    rots = random_rotations(rng, 50)
    q = rots.as_quat()
    scale = rng.uniform(0.1, 10, size=(50, 1))
    np.testing.assert_allclose(quat_to_rotmat(q * scale), rots.as_matrix(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(-q), rots.as_matrix(), rtol=0, atol=1e-12)


def test_quat_to_rotmat_known_value():
    # 90 degrees about z: x -> y
    q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    R = quat_to_rotmat(q)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_rotmat_to_quat_matches_scipy(rng):
    rots = random_rotations(rng, 500)
    q = rotmat_to_quat(rots.as_matrix())
    assert q.shape == (500, 4)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    ref = rots.as_quat(canonical=True)
    np.testing.assert_allclose(q, ref, rtol=0, atol=1e-12)


def test_quaternion_rotation_round_trips(rng):
    rots = random_rotations(rng, 1000)
    R = rots.as_matrix()
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, rtol=0, atol=1e-12)
    q = rots.as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    np.testing.assert_allclose(rotmat_to_quat(quat_to_rotmat(q)), q, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rotvec", [
    [0, 0, 0],
    [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi],  # trace = -1: each Shepperd branch
    list(np.pi * np.array([1, 1, 0]) / np.sqrt(2)),
    list(np.pi * np.array([1, -2, 3]) / np.sqrt(14)),
    [np.pi - 1e-9, 0, 0],
    [0, 2.5, 0], [0, 0, -2.9], [-3.0, 0, 0],
    [1e-10, -2e-10, 3e-10],
])
def test_quaternion_round_trip_special_rotations(rotvec):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    q = rotmat_to_quat(R)
    assert q[3] >= 0
    np.testing.assert_allclose(quat_to_rotmat(q), R, rtol=0, atol=1e-12)
    ref = Rotation.from_matrix(R).as_quat()
    # equal up to the sign of q (for qw == 0 both signs are valid)
    assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-12


def test_batched_shapes(rng):
    q = random_rotations(rng, 30).as_quat().reshape(5, 6, 4)
    R = quat_to_rotmat(q)
    assert R.shape == (5, 6, 3, 3)
    assert rotmat_to_quat(R).shape == (5, 6, 4)
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-12)


def test_pose_tum_round_trip(rng):
    rots = random_rotations(rng, 40)
    t = rng.normal(size=(40, 3))
    rows = np.concatenate([t, rots.as_quat()], axis=1)
    T = pose_from_tum(rows)
    np.testing.assert_allclose(T[:, :3, :3], rots.as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(T[:, :3, 3], t)
    np.testing.assert_array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (40, 1)))
    np.testing.assert_allclose(pose_from_tum(pose_to_tum(T)), T, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------------------------------
# transforms


def test_invert_T(rng):
    T = random_T(rng, 20)
    Ti = invert_T(T)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), rtol=0, atol=1e-12)
    np.testing.assert_allclose(T @ Ti, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(Ti @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(invert_T(Ti), T, atol=1e-12)
    # single transform: maps a world point back into the camera frame
    T1 = T[0]
    p_c = np.array([0.3, -0.2, 2.0, 1.0])
    np.testing.assert_allclose(invert_T(T1) @ (T1 @ p_c), p_c, atol=1e-12)
    assert invert_T(T1).shape == (4, 4)


# ---------------------------------------------------------------------------------------------------------------------
# SLERP


def test_slerp_end_points(rng):
    q0, q1 = random_rotations(rng, 2).as_quat()
    np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-15)
    r1 = slerp(q0, q1, 1.0)
    assert min(np.abs(r1 - q1).max(), np.abs(r1 + q1).max()) < 1e-12


def test_slerp_matches_scipy_and_has_constant_angular_speed(rng):
    rots = random_rotations(rng, 2)
    q0, q1 = rots.as_quat()
    total = (rots[0].inv() * rots[1]).magnitude()
    us = np.linspace(0, 1, 11)
    q = slerp(q0, q1, us)
    assert q.shape == (11, 4)
    ref = Slerp([0.0, 1.0], rots)(us)
    np.testing.assert_allclose(quat_to_rotmat(q), ref.as_matrix(), atol=1e-12)
    for u, qu in zip(us, q):
        R = quat_to_rotmat(qu)
        assert angle_between(quat_to_rotmat(q0), R) == pytest.approx(u * total, abs=1e-10)
        assert angle_between(R, quat_to_rotmat(q1)) == pytest.approx((1 - u) * total, abs=1e-10)


def test_slerp_midpoint_is_half_angle():
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    theta = 2.0
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = np.concatenate([axis * np.sin(theta / 2), [np.cos(theta / 2)]])
    mid = slerp(q0, q1, 0.5)
    expected = np.concatenate([axis * np.sin(theta / 4), [np.cos(theta / 4)]])
    np.testing.assert_allclose(mid, expected, atol=1e-15)


def test_slerp_takes_shortest_arc_for_q_and_minus_q(rng):
    rots = random_rotations(rng, 2)
    q0, q1 = rots.as_quat()
    total = (rots[0].inv() * rots[1]).magnitude()  # <= pi
    for u in (0.25, 0.5, 0.8):
        a = quat_to_rotmat(slerp(q0, q1, u))
        b = quat_to_rotmat(slerp(q0, -q1, u))
        np.testing.assert_allclose(a, b, atol=1e-12)
        assert angle_between(quat_to_rotmat(q0), b) == pytest.approx(u * total, abs=1e-10)
    # 300 degrees one way is 60 degrees the other way: the midpoint is at 30 degrees
    q300 = Rotation.from_rotvec([0, 0, np.radians(300)]).as_quat()
    q300_raw = np.array([0, 0, np.sin(np.radians(150)), np.cos(np.radians(150))])  # qw < 0: the long way
    for qq in (q300, q300_raw):
        mid = quat_to_rotmat(slerp([0, 0, 0, 1.0], qq, 0.5))
        np.testing.assert_allclose(mid, Rotation.from_rotvec([0, 0, -np.radians(30)]).as_matrix(), atol=1e-12)


def test_slerp_of_nearly_identical_quaternions(rng):
    q0 = random_rotations(rng, 1).as_quat()[0]
    q1 = (Rotation.from_quat(q0) * Rotation.from_rotvec([1e-12, 0, 0])).as_quat()
    q = slerp(q0, q1, 0.5)
    assert np.all(np.isfinite(q))
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(q, q0, atol=1e-11)


# ---------------------------------------------------------------------------------------------------------------------
# pose interpolation


def test_interpolate_pose_end_points_are_exact(rng):
    T0, T1 = random_T(rng, 2)
    np.testing.assert_array_equal(interpolate_pose(T0, T1, 0.0), T0)
    np.testing.assert_array_equal(interpolate_pose(T0, T1, 1.0), T1)
    out = interpolate_pose(T0, T1, np.array([0.0, 0.5, 1.0]))
    assert out.shape == (3, 4, 4)
    np.testing.assert_array_equal(out[0], T0)
    np.testing.assert_array_equal(out[2], T1)


def test_interpolate_pose_constant_angular_velocity_and_linear_translation():
    axis = np.array([0.0, 0.6, 0.8])
    omega = 1.7  # rad per unit u
    R0 = Rotation.from_rotvec([0.3, -0.2, 0.1])
    T0 = make_T(R0.as_matrix(), [1.0, 2.0, 3.0])
    T1 = make_T((R0 * Rotation.from_rotvec(axis * omega)).as_matrix(), [2.0, 0.0, 3.5])
    us = np.linspace(0, 1, 9)
    out = interpolate_pose(T0, T1, us)
    for u, T in zip(us, out):
        expected_R = (R0 * Rotation.from_rotvec(axis * omega * u)).as_matrix()  # body-frame rotation at rate omega
        np.testing.assert_allclose(T[:3, :3], expected_R, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], (1 - u) * T0[:3, 3] + u * T1[:3, 3], atol=1e-12)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        assert angle_between(T0[:3, :3], T[:3, :3]) == pytest.approx(omega * u, abs=1e-10)


def test_interpolate_trajectory_between_samples_and_clamping(rng):
    times = np.array([0.0, 1.0, 3.0, 3.5])
    T = random_T(rng, 4)
    q = np.array([-5.0, 0.0, 0.25, 1.0, 2.0, 3.0, 3.4, 3.5, 9.0])
    out = interpolate_trajectory(times, T, q)
    assert out.shape == (9, 4, 4)
    np.testing.assert_array_equal(out[0], T[0])  # before the start: clamped
    np.testing.assert_array_equal(out[1], T[0])  # at the knots: exact
    np.testing.assert_array_equal(out[3], T[1])
    np.testing.assert_array_equal(out[5], T[2])
    np.testing.assert_array_equal(out[7], T[3])
    np.testing.assert_array_equal(out[8], T[3])  # after the end: clamped
    # between samples: SLERP + linear, compared with scipy
    for k, (i, u) in {2: (0, 0.25), 4: (1, 0.5), 6: (2, 0.8)}.items():
        ref_R = Slerp([0.0, 1.0], Rotation.from_matrix(T[i:i + 2, :3, :3]))([u]).as_matrix()[0]
        np.testing.assert_allclose(out[k, :3, :3], ref_R, atol=1e-12)
        np.testing.assert_allclose(out[k, :3, 3], (1 - u) * T[i, :3, 3] + u * T[i + 1, :3, 3], atol=1e-12)


def test_interpolate_trajectory_scalar_query_and_single_sample(rng):
    T = random_T(rng, 2)
    out = interpolate_trajectory(np.array([0.0, 2.0]), T, 1.0)
    assert out.shape == (1, 4, 4)
    np.testing.assert_allclose(out[0], interpolate_pose(T[0], T[1], 0.5), atol=1e-15)
    one = interpolate_trajectory(np.array([5.0]), T[:1], np.array([0.0, 5.0, 10.0]))
    assert one.shape == (3, 4, 4)
    for o in one:
        np.testing.assert_array_equal(o, T[0])


# ---------------------------------------------------------------------------------------------------------------------
# extrapolation (constant velocity)


@pytest.fixture
def two_poses():
    T0 = make_T(Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix(), [1.0, 2.0, 3.0])
    T1 = make_T(Rotation.from_rotvec([0.3, -0.1, 0.2]).as_matrix(), [1.5, 1.8, 3.4])
    return T0, T1


def test_extrapolate_pose_one_step_is_body_frame_composition(two_poses):
    T0, T1 = two_poses
    np.testing.assert_allclose(extrapolate_pose(T0, T1, 1.0), T1, atol=1e-12)
    np.testing.assert_allclose(extrapolate_pose(T0, T1, 2.0), T1 @ np.linalg.inv(T0) @ T1, atol=1e-12)


def test_extrapolate_pose_is_a_constant_body_twist(two_poses):
    # docstring: T(u) = T0 · exp(u · log(T0⁻¹ T1)); integer u are matrix powers of the increment, and the
    # motion is a one-parameter group: T(u + 1) = T(u) · Δ
    T0, T1 = two_poses
    delta = np.linalg.inv(T0) @ T1
    for u in (2, 3, 4):
        np.testing.assert_allclose(extrapolate_pose(T0, T1, float(u)), T0 @ np.linalg.matrix_power(delta, u),
                                   atol=1e-12)
    for u in (-0.7, 0.25, 1.5, 3.3):
        np.testing.assert_allclose(extrapolate_pose(T0, T1, u + 1.0), extrapolate_pose(T0, T1, u) @ delta,
                                   atol=1e-12)


def test_extrapolate_pose_at_u0_returns_T0(two_poses):
    # the motion T0 -> T1 passes through T0 at u = 0
    T0, T1 = two_poses
    np.testing.assert_allclose(extrapolate_pose(T0, T1, 0.0), T0, atol=1e-9)


def test_interpolate_trajectory_forward_extrapolation(two_poses):
    T0, T1 = two_poses
    times = np.array([10.0, 11.0])
    T = np.stack([T0, T1])
    after = interpolate_trajectory(times, T, [11.0 + 1e-9], extrapolate=True)[0]
    np.testing.assert_allclose(after, T1, atol=1e-7)
    np.testing.assert_allclose(interpolate_trajectory(times, T, [12.0], extrapolate=True)[0],
                               T1 @ np.linalg.inv(T0) @ T1, atol=1e-12)
    # clamped without extrapolate
    np.testing.assert_array_equal(interpolate_trajectory(times, T, [12.0])[0], T1)


def test_interpolate_trajectory_backward_extrapolation_is_continuous(two_poses):
    T0, T1 = two_poses
    times = np.array([10.0, 11.0])
    T = np.stack([T0, T1])
    np.testing.assert_array_equal(interpolate_trajectory(times, T, [9.0])[0], T0)  # clamped without extrapolate
    # continuing backwards from the first sample must start at T0
    before = interpolate_trajectory(times, T, [10.0 - 1e-9], extrapolate=True)[0]
    np.testing.assert_allclose(before, T0, atol=1e-7)


# ---------------------------------------------------------------------------------------------------------------------
# exp / log


def test_rotation_exp_matches_scipy(rng):
    for w in rng.normal(size=(200, 3)) * 1.5:
        np.testing.assert_allclose(rotation_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-13)


def test_rotation_log_exp_round_trip_random(rng):
    rots = random_rotations(rng, 500)
    keep = rots.magnitude() < np.pi - 0.1  # away from pi: see the near-pi test
    for R, w_ref in zip(rots[keep].as_matrix(), rots[keep].as_rotvec()):
        w = rotation_log(R)
        np.testing.assert_allclose(w, w_ref, atol=1e-12)
        np.testing.assert_allclose(rotation_exp(w), R, atol=1e-12)


@pytest.mark.parametrize("theta", [0.0, 1e-14, 1e-11, 1e-9, 1e-8, 1e-7, 1e-5, 1e-3])
def test_rotation_log_near_zero(theta):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = Rotation.from_rotvec(axis * theta).as_matrix()
    w = rotation_log(R)
    np.testing.assert_allclose(w, axis * theta, rtol=1e-6, atol=1e-15)
    np.testing.assert_allclose(rotation_exp(w), R, atol=1e-15)
    np.testing.assert_allclose(rotation_exp(axis * theta), R, atol=1e-15)


@pytest.mark.parametrize("eps", [0.0, 1e-7, 1e-6, 1e-5, 1e-3])
def test_rotation_log_near_pi(eps):
    # rotation by pi - eps about random axes: exp(log(R)) == R and |log R| == pi - eps
    rng = np.random.default_rng(99)
    worst_R = worst_angle = 0.0
    for _ in range(50):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        R = Rotation.from_rotvec(n * (np.pi - eps)).as_matrix()
        w = rotation_log(R)
        worst_R = max(worst_R, np.abs(rotation_exp(w) - R).max())
        worst_angle = max(worst_angle, abs(np.linalg.norm(w) - (np.pi - eps)))
    # scipy reaches ~1e-15 here; allow 1e-9
    assert worst_R < 1e-9, f"exp(log(R)) differs from R by {worst_R:.2e} at pi - {eps:g}"
    assert worst_angle < 1e-9, f"|log R| off by {worst_angle:.2e} rad at pi - {eps:g}"


def test_rotation_angle_deg():
    assert rotation_angle_deg(Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()) == pytest.approx(90.0, abs=1e-12)
    assert rotation_angle_deg(np.eye(3)) == 0.0
    assert rotation_angle_deg(Rotation.from_rotvec([0.1, 0.2, 0.2]).as_matrix()) == pytest.approx(
        np.degrees(0.3), abs=1e-12)


# ---------------------------------------------------------------------------------------------------------------------
# look_at


@pytest.mark.parametrize("eye,target,up", [
    ([0, 0, 0], [0, 0, 5], [0, -1, 0]),
    ([1.0, 2.0, 3.0], [-0.5, 0.2, 0.0], [0, 0, 1]),
    ([4.0, -1.0, 0.5], [0.0, 0.0, 0.0], [0, 1, 0]),
])
def test_look_at_is_right_handed_and_points_z_at_target(eye, target, up):
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    T = look_at(eye, target, up)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)  # right-handed
    np.testing.assert_array_equal(T[:3, 3], eye)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    d = target - eye
    np.testing.assert_allclose(R[:, 2], d / np.linalg.norm(d), atol=1e-12)  # camera z toward the target
    # the target projects to the optical axis: camera coordinates (0, 0, distance)
    p_c = invert_T(T) @ np.append(target, 1.0)
    np.testing.assert_allclose(p_c[:3], [0, 0, np.linalg.norm(d)], atol=1e-12)
    # x is horizontal (perpendicular to world up)
    assert abs(R[:, 0] @ up) < 1e-12


def test_look_at_world_up_points_image_up():
    # docstring: "world up pointing image-up". OpenCV camera: y points down in the image, so world up must map
    # to negative camera y
    for eye, target, up in [([1.0, 2.0, 3.0], [-0.5, 0.2, 0.0], [0, 0, 1]), ([4.0, -1.0, 0.5], [0, 0, 0], [0, 1, 0])]:
        T = look_at(eye, target, up)
        up_c = T[:3, :3].T @ np.asarray(up, float)
        assert up_c[1] < 0, f"world up {up} is camera direction {up_c} (image-down)"


def test_look_at_along_z_with_up_minus_y_is_identity():
    # an OpenCV camera at the origin looking down +z with world up = -y is the identity pose
    np.testing.assert_allclose(look_at([0, 0, 0], [0, 0, 1], [0, -1, 0]), np.eye(4), atol=1e-15)


def test_one_rigid_validator_with_one_tolerance(rng):
    from blurbench.errors import ConfigError
    from blurbench.geometry import RIGID_TOLERANCE, check_rigid, rigid_problem

    T = make_T(random_rotations(rng, 1)[0].as_matrix(), np.array([1.0, -2.0, 0.5]))
    assert rigid_problem(T) is None and rigid_problem(T[:3]) is None and rigid_problem(T[:3, :3]) is None
    # a rotation off by rounding (files carry ~1e-6) passes, and projecting makes it exactly rigid
    noisy = T.copy()
    noisy[:3, :3] += 0.3 * RIGID_TOLERANCE * rng.standard_normal((3, 3)) / 3
    assert rigid_problem(noisy) is None
    P = check_rigid(noisy, "test", project=True)
    assert np.abs(P[:3, :3].T @ P[:3, :3] - np.eye(3)).max() < 1e-12 and np.array_equal(P[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(check_rigid(noisy, "test"), noisy)  # without project: unchanged
    bad = {"non-finite": T * np.where(np.arange(16).reshape(4, 4) == 5, np.nan, 1.0),
           "last row": T + np.diag([0, 0, 0, 0.5]),
           "not orthonormal": T @ np.diag([1.1, 1, 1, 1]),
           "reflection": T @ np.diag([-1.0, 1, 1, 1]),
           "shape": np.eye(3, 5)}
    for why, M in bad.items():
        assert why in rigid_problem(M), (why, rigid_problem(M))
        with pytest.raises(ConfigError, match=f"PoseGraph: node 7 is not a rigid transform: .*{why}"):
            check_rigid(M, "PoseGraph: node 7")
    # a stack names its first offending entry
    stack = np.repeat(T[None], 4, axis=0)
    stack[2, 0, 3] = np.inf
    assert rigid_problem(stack) == "non-finite value (NaN or Inf) at entry (2,)"
    assert rigid_problem(stack[:2]) is None
