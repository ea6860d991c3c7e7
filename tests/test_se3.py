"""core.se3 against scipy.spatial.transform / scipy.linalg (independent computations)."""

import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from core import se3

PROPERTY = settings(deadline=None, max_examples=60)

RNG_SEED = 20231


def scipy_wxyz(r: Rotation) -> np.ndarray:
    return np.roll(r.as_quat(canonical=True), 1, axis=-1)


def random_rotations(n: int, seed: int = RNG_SEED) -> Rotation:
    return Rotation.random(n, random_state=seed)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# hypothesis strategies ---------------------------------------------------------------
finite = st.floats(-1.0, 1.0, allow_nan=False)
quat_strategy = st.tuples(finite, finite, finite, finite).map(np.array).filter(lambda q: np.linalg.norm(q) > 1e-3)
vec3 = st.tuples(*[st.floats(-10.0, 10.0, allow_nan=False)] * 3).map(np.array)


@st.composite
def rotvec_strategy(draw, max_angle=math.pi - 1e-3):
    axis = draw(st.tuples(finite, finite, finite).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-3))
    angle = draw(st.floats(0.0, max_angle))
    return axis / np.linalg.norm(axis) * angle


# --------------------------------------------------------------------- matrix <-> quat
def test_quat_from_matrix_equals_scipy_canonical_quaternion_batch_and_single():
    r = random_rotations(500)
    expected = scipy_wxyz(r)
    np.testing.assert_allclose(se3.quat_from_matrix(r.as_matrix()), expected, atol=1e-14)
    for R, q in zip(r.as_matrix()[:50], expected[:50]):
        np.testing.assert_allclose(se3.quat_from_matrix(R), q, atol=1e-14)


def test_quat_from_matrix_has_non_negative_w_even_for_rotations_past_half_turn():
    r = Rotation.from_rotvec(np.array([[0, 0, 3.0], [2.9, 0, 0], [0, -3.1, 0]]))
    q = se3.quat_from_matrix(r.as_matrix())
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(q, scipy_wxyz(r), atol=1e-14)


def test_quat_from_matrix_of_half_turn_about_x_is_unit_x_with_positive_sign():
    R = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(se3.quat_from_matrix(R), [0, 1, 0, 0], atol=1e-15)


def test_quat_from_matrix_is_accurate_near_half_turn():
    axes = np.random.default_rng(1).normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    for angle in (math.pi, math.pi - 1e-9, math.pi - 1e-5):
        r = Rotation.from_rotvec(axes * angle)
        q = se3.quat_from_matrix(r.as_matrix())
        ref = scipy_wxyz(r)
        # at exactly pi both signs are the same rotation; compare up to sign
        err = np.minimum(np.abs(q - ref).max(axis=1), np.abs(q + ref).max(axis=1))
        assert err.max() < 1e-13


def test_matrix_from_quat_equals_scipy_and_normalises_its_input():
    r = random_rotations(200)
    q = scipy_wxyz(r) * 3.7
    np.testing.assert_allclose(se3.matrix_from_quat(q), r.as_matrix(), atol=1e-14)
    np.testing.assert_allclose(se3.matrix_from_quat(q[7]), r[7].as_matrix(), atol=1e-14)


@PROPERTY
@given(quat_strategy)
def test_quaternion_and_its_negation_give_the_same_matrix(q):
    np.testing.assert_allclose(se3.matrix_from_quat(q), se3.matrix_from_quat(-q), atol=1e-14)


@PROPERTY
@given(quat_strategy)
def test_matrix_to_quat_round_trip_returns_canonical_normalised_quaternion(q):
    qn = q / np.linalg.norm(q)
    qc = qn if qn[0] >= 0 else -qn
    back = se3.quat_from_matrix(se3.matrix_from_quat(q))
    assert back[0] >= 0
    np.testing.assert_allclose(abs(np.linalg.norm(back)), 1.0, atol=1e-14)
    if abs(qc[0]) > 1e-6:  # away from w == 0 the sign is unique
        np.testing.assert_allclose(back, qc, atol=1e-12)


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [1e-14, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 0]])
def test_matrix_from_quat_rejects_zero_or_non_finite_quaternion(bad):
    with pytest.raises(ValueError, match="quaternion"):
        se3.matrix_from_quat(np.array(bad, dtype=float))
    with pytest.raises(ValueError, match="quaternion"):
        se3.matrix_from_quat(np.array([[1.0, 0, 0, 0], bad], dtype=float))


def test_quat_normalize_rejects_zero_quaternion():
    with pytest.raises(ValueError, match="zero quaternion"):
        se3.quat_normalize([0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("R", [np.full((3, 3), np.nan), np.diag([1.0, np.inf, 1.0])])
def test_quat_from_matrix_rejects_non_finite_matrix(R):
    with pytest.raises(ValueError, match="NaN or infinite"):
        se3.quat_from_matrix(R)
    with pytest.raises(ValueError, match="NaN or infinite"):
        se3.quat_from_matrix(np.stack([np.eye(3), R]))


def test_wrong_shapes_raise_value_error_naming_the_expected_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        se3.quat_from_matrix(np.eye(4))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        se3.matrix_from_quat([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        se3.transform_inverse(np.eye(3))


# ------------------------------------------------------------------ quaternion algebra
def test_quat_multiply_composes_rotations_like_scipy():
    r1, r2 = random_rotations(100, 1), random_rotations(100, 2)
    q = se3.quat_multiply(scipy_wxyz(r1), scipy_wxyz(r2))
    np.testing.assert_allclose(se3.matrix_from_quat(q), (r1 * r2).as_matrix(), atol=1e-14)
    q0 = se3.quat_multiply(scipy_wxyz(r1)[0], scipy_wxyz(r2)[0])
    np.testing.assert_allclose(se3.matrix_from_quat(q0), (r1[0] * r2[0]).as_matrix(), atol=1e-14)


def test_quat_multiply_by_conjugate_gives_identity():
    q = scipy_wxyz(random_rotations(50))
    np.testing.assert_allclose(
        se3.quat_multiply(q, se3.quat_conjugate(q)), np.tile([1.0, 0, 0, 0], (50, 1)), atol=1e-15
    )


def test_quat_angle_equals_scipy_relative_magnitude_and_ignores_sign():
    r1, r2 = random_rotations(100, 3), random_rotations(100, 4)
    expected = (r1.inv() * r2).magnitude()
    q1, q2 = scipy_wxyz(r1), scipy_wxyz(r2)
    np.testing.assert_allclose(se3.quat_angle(q1, q2), expected, atol=1e-13)
    np.testing.assert_allclose(se3.quat_angle(q1, -q2), expected, atol=1e-13)
    assert isinstance(se3.quat_angle(q1[0], q2[0]), float)


def test_quat_angle_is_accurate_for_tiny_angles():
    q1 = np.array([1.0, 0, 0, 0])
    q2 = se3.quat_from_matrix(Rotation.from_rotvec([0, 0, 1e-9]).as_matrix())
    assert se3.quat_angle(q1, q2) == pytest.approx(1e-9, rel=1e-9)


# ----------------------------------------------------------------------------- slerp
def test_slerp_equals_scipy_slerp():
    r = random_rotations(2, 5)
    s = np.linspace(0, 1, 11)
    expected = Slerp([0, 1], r)(s).as_matrix()
    q = se3.quat_slerp(scipy_wxyz(r[0]), scipy_wxyz(r[1]), s)
    assert q.shape == (11, 4)
    np.testing.assert_allclose(se3.matrix_from_quat(q), expected, atol=1e-13)


def test_slerp_takes_the_short_path_whatever_the_sign_of_q1():
    q0 = scipy_wxyz(Rotation.from_rotvec([0, 0, 0.1]))
    q1 = scipy_wxyz(Rotation.from_rotvec([0, 0, 0.5]))
    mid = se3.quat_slerp(q0, -q1, 0.5)
    np.testing.assert_allclose(se3.matrix_from_quat(mid), Rotation.from_rotvec([0, 0, 0.3]).as_matrix(), atol=1e-14)


def test_slerp_broadcasts_batches_of_quaternions_against_s():
    r0, r1 = random_rotations(6, 6), random_rotations(6, 7)
    s = np.array([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    q = se3.quat_slerp(scipy_wxyz(r0), scipy_wxyz(r1), s)
    for k in range(6):
        expected = Slerp([0, 1], Rotation.concatenate([r0[k], r1[k]]))(s[k]).as_matrix()
        np.testing.assert_allclose(se3.matrix_from_quat(q[k]), expected, atol=1e-13)


@PROPERTY
@given(quat_strategy, quat_strategy)
def test_slerp_hits_endpoints_and_turns_at_constant_angular_rate(q0, q1):
    total = se3.quat_angle(q0, q1)
    np.testing.assert_allclose(se3.quat_angle(se3.quat_slerp(q0, q1, 0.0), q0), 0, atol=1e-7)
    np.testing.assert_allclose(se3.quat_angle(se3.quat_slerp(q0, q1, 1.0), q1), 0, atol=1e-7)
    qs = se3.quat_slerp(q0, q1, np.array([0.0, 0.25, 0.5, 0.75, 1.0]))
    steps = se3.quat_angle(qs[:-1], qs[1:])
    np.testing.assert_allclose(steps, total / 4, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(qs, axis=-1), 1.0, atol=1e-14)


def test_slerp_between_identical_quaternions_returns_that_quaternion():
    q = scipy_wxyz(random_rotations(1, 8))[0]
    np.testing.assert_allclose(se3.quat_slerp(q, q, 0.3), q, atol=1e-15)


def test_slerp_rejects_nan_parameter():
    with pytest.raises(ValueError, match="NaN"):
        se3.quat_slerp([1.0, 0, 0, 0], [0.0, 1, 0, 0], np.nan)


# ------------------------------------------------------------------------- Euler XYZ
def test_matrix_from_euler_xyz_equals_scipy_intrinsic_XYZ():
    ang = np.random.default_rng(2).uniform(-np.pi, np.pi, size=(300, 3))
    np.testing.assert_allclose(se3.matrix_from_euler_xyz(ang), Rotation.from_euler("XYZ", ang).as_matrix(), atol=1e-14)


def test_matrix_from_euler_xyz_is_rx_times_ry_times_rz():
    a, b, c = 0.3, -0.7, 1.9
    Rx = Rotation.from_rotvec([a, 0, 0]).as_matrix()
    Ry = Rotation.from_rotvec([0, b, 0]).as_matrix()
    Rz = Rotation.from_rotvec([0, 0, c]).as_matrix()
    np.testing.assert_allclose(se3.matrix_from_euler_xyz([a, b, c]), Rx @ Ry @ Rz, atol=1e-15)


def test_euler_xyz_from_matrix_equals_scipy_away_from_gimbal_lock():
    r = random_rotations(500, 9)
    e = se3.euler_xyz_from_matrix(r.as_matrix())
    np.testing.assert_allclose(wrap(e - r.as_euler("XYZ")), 0, atol=1e-12)
    assert np.all(np.abs(e[:, 1]) <= np.pi / 2)


@pytest.mark.parametrize("b", [math.pi / 2, -math.pi / 2])
def test_euler_xyz_at_gimbal_lock_sets_third_angle_to_zero_and_reproduces_matrix(b):
    R = Rotation.from_euler("XYZ", [0.4, b, 0.9]).as_matrix()
    a_, b_, c_ = se3.euler_xyz_from_matrix(R)
    assert c_ == 0.0
    assert b_ == pytest.approx(b, abs=1e-12)
    # only a+c (b=+pi/2) or c-a (b=-pi/2) is determined: 1.3 or 0.5
    assert a_ == pytest.approx(1.3 if b > 0 else -0.5, abs=1e-12)
    np.testing.assert_allclose(se3.matrix_from_euler_xyz([a_, b_, c_]), R, atol=1e-14)


@pytest.mark.parametrize("eps", [1e-5, 1e-8, 3e-10])
def test_euler_xyz_close_to_gimbal_lock_still_reproduces_the_matrix(eps):
    for b in (math.pi / 2 - eps, -math.pi / 2 + eps):
        R = Rotation.from_euler("XYZ", [2.0, b, -1.1]).as_matrix()
        back = se3.matrix_from_euler_xyz(se3.euler_xyz_from_matrix(R))
        np.testing.assert_allclose(back, R, atol=1e-14)


def test_euler_xyz_inside_gimbal_lock_tolerance_errs_by_at_most_cos_b():
    eps = se3.GIMBAL_LOCK_TOL / 10  # treated as locked: c forced to 0
    for b in (math.pi / 2 - eps, -math.pi / 2 + eps):
        R = Rotation.from_euler("XYZ", [2.0, b, -1.1]).as_matrix()
        e = se3.euler_xyz_from_matrix(R)
        assert e[2] == 0.0
        np.testing.assert_allclose(se3.matrix_from_euler_xyz(e), R, atol=2 * eps)


def test_quat_euler_wrappers_equal_scipy():
    ang = np.random.default_rng(3).uniform(-1.5, 1.5, size=(100, 3))
    r = Rotation.from_euler("XYZ", ang)
    np.testing.assert_allclose(se3.quat_from_euler_xyz(ang), scipy_wxyz(r), atol=1e-14)
    np.testing.assert_allclose(se3.euler_xyz_from_quat(scipy_wxyz(r)), ang, atol=1e-12)


# ------------------------------------------------------------------------ SO(3) maps
def test_so3_exp_equals_scipy_from_rotvec():
    rv = np.random.default_rng(4).normal(size=(300, 3)) * 2
    np.testing.assert_allclose(se3.so3_exp(rv), Rotation.from_rotvec(rv).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(se3.so3_exp(np.zeros(3)), np.eye(3), atol=0)


def test_so3_log_equals_scipy_as_rotvec():
    r = random_rotations(300, 10)
    np.testing.assert_allclose(se3.so3_log(r.as_matrix()), r.as_rotvec(), atol=1e-13)


@pytest.mark.parametrize("angle", [1e-12, 1e-9, 1e-6, 1e-3])
def test_so3_log_is_relatively_accurate_near_zero(angle):
    axis = np.array([0.48, -0.6, 0.64])
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    np.testing.assert_allclose(se3.so3_log(R), axis * angle, rtol=1e-9, atol=0)
    assert se3.rotation_angle(R) == pytest.approx(angle, rel=1e-9)


@pytest.mark.parametrize("delta", [1e-10, 1e-7, 1e-4])
def test_so3_log_is_accurate_near_half_turn(delta):
    axis = np.array([0.48, -0.6, 0.64])
    angle = math.pi - delta
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    np.testing.assert_allclose(se3.so3_log(R), axis * angle, atol=1e-12)
    assert se3.rotation_angle(R) == pytest.approx(angle, abs=1e-12)


def test_so3_log_of_exact_half_turn_has_angle_pi_and_reproduces_matrix():
    R = np.diag([-1.0, 1.0, -1.0])  # pi about y
    w = se3.so3_log(R)
    assert np.linalg.norm(w) == pytest.approx(math.pi, abs=1e-15)
    np.testing.assert_allclose(np.abs(w), [0, math.pi, 0], atol=1e-15)
    np.testing.assert_allclose(se3.so3_exp(w), R, atol=1e-15)


@PROPERTY
@given(quat_strategy)
def test_so3_exp_of_log_reproduces_any_rotation(q):
    R = se3.matrix_from_quat(q)
    w = se3.so3_log(R)
    assert np.linalg.norm(w) <= math.pi + 1e-12
    np.testing.assert_allclose(se3.so3_exp(w), R, atol=1e-13)


def test_so3_exp_rejects_nan():
    with pytest.raises(ValueError, match="NaN"):
        se3.so3_exp([0.0, np.nan, 0.0])


def test_rotation_angle_equals_scipy_magnitude():
    r = random_rotations(100, 11)
    np.testing.assert_allclose(se3.rotation_angle(r.as_matrix()), r.magnitude(), atol=1e-13)
    assert isinstance(se3.rotation_angle(np.eye(3)), float)


# ------------------------------------------------------------------------ SE(3) maps
def twist_matrix(xi):
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


@pytest.mark.parametrize("w_scale", [0.0, 1e-7, 5e-3, 1.5e-2, 1.0, 3.0])
def test_se3_exp_equals_matrix_exponential_of_twist_translation_first(w_scale):
    rng = np.random.default_rng(5)
    for _ in range(10):
        w = rng.normal(size=3)
        w = w / np.linalg.norm(w) * w_scale
        xi = np.concatenate([rng.normal(size=3) * 3, w])
        np.testing.assert_allclose(se3.se3_exp(xi), scipy.linalg.expm(twist_matrix(xi)), atol=1e-12)


@pytest.mark.parametrize("angle", [2e-3, 9.9e-3, 1.01e-2])
def test_se3_exp_and_log_are_accurate_where_the_taylor_series_switches_over(angle):
    # a 1 km translation magnifies any error in the series coefficients
    axis = np.array([0.48, -0.6, 0.64])
    xi = np.concatenate([[600.0, 800.0, -300.0], axis * angle])
    T = se3.se3_exp(xi)
    np.testing.assert_allclose(T, scipy.linalg.expm(twist_matrix(xi)), rtol=0, atol=1e-11)
    np.testing.assert_allclose(se3.se3_log(T), xi, rtol=0, atol=1e-11)


def test_se3_log_equals_matrix_logarithm():
    rng = np.random.default_rng(6)
    xi = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(20, 3)) * 0.8], axis=1)
    T = se3.se3_exp(xi)
    for k in range(20):
        L = scipy.linalg.logm(T[k]).real
        expected = np.array([L[0, 3], L[1, 3], L[2, 3], L[2, 1], L[0, 2], L[1, 0]])
        np.testing.assert_allclose(se3.se3_log(T[k]), expected, atol=1e-10)


@PROPERTY
@given(vec3, rotvec_strategy())
def test_se3_log_of_exp_returns_the_twist(v, w):
    xi = np.concatenate([v, w])
    np.testing.assert_allclose(se3.se3_log(se3.se3_exp(xi)), xi, atol=1e-9)


@PROPERTY
@given(vec3, rotvec_strategy(max_angle=1e-3))
def test_se3_log_of_exp_is_accurate_for_small_rotations(v, w):
    xi = np.concatenate([v, w])
    np.testing.assert_allclose(se3.se3_log(se3.se3_exp(xi)), xi, atol=1e-13)


# ------------------------------------------------------------------------ transforms
def test_transform_from_pose_equals_scipy_rotation_and_translation():
    r = random_rotations(30, 12)
    p = np.random.default_rng(7).normal(size=(30, 3))
    T = se3.transform_from_pose(p, scipy_wxyz(r))
    pts = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(se3.transform_point(T, pts), r.apply(pts) + p, atol=1e-14)
    T0 = se3.transform_from_pose(p[0], scipy_wxyz(r)[0])
    np.testing.assert_allclose(T0, T[0], atol=1e-15)
    np.testing.assert_array_equal(T0[3], [0, 0, 0, 1])


def test_pose_from_transform_inverts_transform_from_pose():
    r = random_rotations(30, 13)
    p = np.random.default_rng(8).normal(size=(30, 3))
    q = scipy_wxyz(r)
    p2, q2 = se3.pose_from_transform(se3.transform_from_pose(p, q))
    np.testing.assert_allclose(p2, p, atol=1e-15)
    np.testing.assert_allclose(q2, q, atol=1e-14)
    p1, q1 = se3.pose_from_transform(se3.transform_from_pose(p[3], q[3]))
    np.testing.assert_allclose(p1, p[3], atol=1e-15)
    np.testing.assert_allclose(q1, q[3], atol=1e-14)


def test_transform_from_pose_rejects_nan_position_and_zero_quaternion():
    with pytest.raises(ValueError, match="position"):
        se3.transform_from_pose(np.array([0.0, np.nan, 0.0]), np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="position"):
        se3.transform_from_pose(np.array([[0.0, np.nan, 0.0]]), np.array([[1.0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="zero quaternion"):
        se3.transform_from_pose(np.zeros(3), np.zeros(4))


def test_make_transform_broadcasts_one_rotation_over_many_translations():
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    p = np.arange(12.0).reshape(4, 3)
    T = se3.make_transform(R, p)
    assert T.shape == (4, 4, 4)
    np.testing.assert_array_equal(T[2, :3, :3], R)
    np.testing.assert_array_equal(T[2, :3, 3], p[2])
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (4, 1)))


def test_transform_inverse_equals_general_matrix_inverse():
    T = se3.transform_from_pose(np.random.default_rng(9).normal(size=(20, 3)), scipy_wxyz(random_rotations(20, 14)))
    np.testing.assert_allclose(se3.transform_inverse(T), np.linalg.inv(T), atol=1e-13)
    np.testing.assert_allclose(se3.transform_inverse(T[4]), np.linalg.inv(T[4]), atol=1e-13)


def test_transform_compose_multiplies_left_to_right():
    A = se3.se3_exp([1.0, 0, 0, 0, 0, 0.5])
    B = se3.se3_exp([0, 2.0, 0, 0.3, 0, 0])
    C = se3.se3_exp([0, 0, -1.0, 0, 0.2, 0])
    np.testing.assert_allclose(se3.transform_compose(A, B), A @ B, atol=1e-15)
    assert not np.allclose(se3.transform_compose(A, B), B @ A)
    np.testing.assert_allclose(se3.transform_compose(A, B, C), A @ B @ C, atol=1e-14)
    single = se3.transform_compose(A)
    np.testing.assert_array_equal(single, A)
    assert single is not A
    batch = np.stack([A, B])
    np.testing.assert_allclose(se3.transform_compose(batch, C), batch @ C, atol=1e-15)


def test_transform_compose_of_nothing_raises():
    with pytest.raises(ValueError, match="at least one"):
        se3.transform_compose()


@PROPERTY
@given(vec3, quat_strategy)
def test_composing_a_transform_with_its_inverse_gives_identity(p, q):
    T = se3.transform_from_pose(p, q)
    np.testing.assert_allclose(se3.transform_compose(T, se3.transform_inverse(T)), np.eye(4), atol=1e-13)
    np.testing.assert_allclose(se3.transform_compose(se3.transform_inverse(T), T), np.eye(4), atol=1e-13)


def test_transform_point_equals_homogeneous_product_for_many_points():
    T = se3.se3_exp([0.5, -1.0, 2.0, 0.3, -0.2, 1.1])
    pts = np.random.default_rng(10).normal(size=(50, 3))
    homog = np.concatenate([pts, np.ones((50, 1))], axis=1)
    np.testing.assert_allclose(se3.transform_point(T, pts), (homog @ T.T)[:, :3], atol=1e-14)
