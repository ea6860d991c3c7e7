"""core.kinematics: hand-worked chains, an independent DH reference, finite-difference
Jacobians, batch/single agreement and input validation."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.kinematics import DHChain, DHJoint, JointType

PROPERTY = settings(deadline=None, max_examples=50)
PI = math.pi


# ------------------------------------------------------- independent reference (test-only)
def Rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def Rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def Tz(d):
    T = np.eye(4)
    T[2, 3] = d
    return T


def Tx(a):
    T = np.eye(4)
    T[0, 3] = a
    return T


def reference_frames(joints, q, base=None):
    """Literal docs/methods.md §1 product of elementary matrices, one joint at a time."""
    T = np.eye(4) if base is None else np.asarray(base, dtype=float)
    out = [T]
    for j, qi in zip(joints, q):
        if j.type is JointType.REVOLUTE:
            theta, d = j.theta + j.offset + qi, j.d
        else:
            theta, d = j.theta, j.d + j.offset + qi
        T = T @ Rz(theta) @ Tz(d) @ Tx(j.a) @ Rx(j.alpha)
        out.append(T)
    return out


def reference_forward(joints, q, base=None, tcp=None):
    T = reference_frames(joints, q, base)[-1]
    return T if tcp is None else T @ tcp


def rigid(rotvec, p):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = p
    return T


def hiab_joints():
    """docs/methods.md §1 HIAB033 + 3-DOF wrist table with plausible lengths (reach ~5 m)."""
    return [
        DHJoint("rotation", alpha=PI / 2, a=0.2, d=1.0),
        DHJoint("lift", alpha=0.0, a=2.5),
        DHJoint("tilt", alpha=PI / 2, a=0.3, d=2.0, offset=PI / 2),
        DHJoint("wrist1", alpha=PI / 2, d=0.2),
        DHJoint("wrist2", alpha=-PI / 2),
        DHJoint("wrist3", alpha=0.0, d=0.15),
    ]


HIAB_BASE = rigid([0.0, 0.0, 0.3], [0.5, -0.2, 0.8])
HIAB_TCP = rigid([0.1, -0.2, 0.05], [0.0, 0.05, 0.25])


@pytest.fixture
def hiab():
    return DHChain(hiab_joints())


def fd_jacobian(chain, q, h=1e-6):
    """Central differences of forward(): position rows directly, angular rows from the
    base-frame rotation vector of R(q+h)·R(q−h)ᵀ / 2h (via scipy)."""
    n = len(q)
    J = np.zeros((6, n))
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = h
        Tp, Tm = chain.forward(q + dq), chain.forward(q - dq)
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        J[3:, i] = Rotation.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec() / (2 * h)
    return J


# ------------------------------------------------------------------ hand-worked chains
def test_single_revolute_joint_swings_link_of_length_a_about_z_at_height_d():
    chain = DHChain([DHJoint("j", a=1.5, d=0.4)])
    T = chain.forward([0.3])
    np.testing.assert_allclose(T[:3, 3], [1.5 * math.cos(0.3), 1.5 * math.sin(0.3), 0.4], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3], Rz(0.3)[:3, :3], atol=1e-15)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_single_joint_twist_alpha_tilts_the_next_z_axis():
    chain = DHChain([DHJoint("j", alpha=PI / 2)])
    q = 0.7
    z = chain.forward([q])[:3, 2]
    np.testing.assert_allclose(z, [math.sin(q), -math.cos(q), 0.0], atol=1e-15)


def test_planar_two_link_arm_matches_closed_form():
    a1, a2 = 2.0, 1.5
    chain = DHChain([DHJoint("shoulder", a=a1), DHJoint("elbow", a=a2)])
    for q1, q2 in [(0.0, 0.0), (0.4, -1.1), (2.5, 0.9), (-PI / 2, PI / 2)]:
        T = chain.forward([q1, q2])
        expected = [a1 * math.cos(q1) + a2 * math.cos(q1 + q2), a1 * math.sin(q1) + a2 * math.sin(q1 + q2), 0.0]
        np.testing.assert_allclose(T[:3, 3], expected, atol=1e-14)
        np.testing.assert_allclose(T[:3, :3], Rz(q1 + q2)[:3, :3], atol=1e-14)


def test_prismatic_joint_variable_extends_d_and_keeps_theta_constant():
    chain = DHChain([DHJoint("boom", type=JointType.PRISMATIC, theta=PI / 2, a=0.5, d=0.2, offset=0.1)])
    for q in (0.0, 0.75, 2.0):
        T = chain.forward([q])
        np.testing.assert_allclose(T[:3, 3], [0.0, 0.5, 0.3 + q], atol=1e-15)
        np.testing.assert_allclose(T[:3, :3], Rz(PI / 2)[:3, :3], atol=1e-15)


def test_revolute_then_prismatic_extension_boom_reaches_along_rotated_axis():
    # a slewing turret (alpha = pi/2 lays z1 horizontal), then a telescopic boom along z1
    chain = DHChain([DHJoint("slew", alpha=PI / 2, d=1.0), DHJoint("extension", type="prismatic", theta=0.0, d=0.5)])
    # z1 (boom axis) = Rz(q1)·Rx(pi/2)·ez = (sin q1, -cos q1, 0)
    q1, ext = 0.6, 1.25
    T = chain.forward([q1, ext])
    np.testing.assert_allclose(T[:3, 3], [(0.5 + ext) * math.sin(q1), -(0.5 + ext) * math.cos(q1), 1.0], atol=1e-15)


def test_offset_adds_to_revolute_joint_variable():
    with_offset = DHChain([DHJoint("tilt", a=1.0, offset=PI / 2)])
    without = DHChain([DHJoint("tilt", a=1.0)])
    np.testing.assert_allclose(with_offset.forward([0.2]), without.forward([0.2 + PI / 2]), atol=1e-15)


def test_base_and_tcp_transforms_wrap_the_dh_product():
    base, tcp = rigid([0.1, 0.2, 0.3], [1, 2, 3]), rigid([-0.3, 0.0, 0.5], [0, 0, 0.4])
    plain = DHChain([DHJoint("j", a=1.0, alpha=0.4)])
    wrapped = DHChain([DHJoint("j", a=1.0, alpha=0.4)], T_base_root=base, T_last_tcp=tcp)
    np.testing.assert_allclose(wrapped.forward([0.5]), base @ plain.forward([0.5]) @ tcp, atol=1e-14)


# ----------------------------------------------------------- HIAB-like 6-joint chain
def test_hiab_chain_matches_independent_dh_product(hiab):
    rng = np.random.default_rng(1)
    for q in rng.uniform(-PI, PI, size=(40, 6)):
        np.testing.assert_allclose(hiab.forward(q), reference_forward(hiab_joints(), q), atol=1e-13)


def test_hiab_chain_with_base_and_tcp_matches_independent_dh_product():
    chain = DHChain(hiab_joints(), T_base_root=HIAB_BASE, T_last_tcp=HIAB_TCP)
    rng = np.random.default_rng(2)
    for q in rng.uniform(-PI, PI, size=(40, 6)):
        np.testing.assert_allclose(
            chain.forward(q), reference_forward(hiab_joints(), q, HIAB_BASE, HIAB_TCP), atol=1e-13
        )


def test_hiab_chain_at_zero_has_hand_computed_tcp(hiab):
    # q = 0, by hand: frame 1 = Tz(1)·Tx(0.2)·Rx(pi/2): origin (0.2, 0, 1), z1 = -y0.
    # lift: a2 = 2.5 along x1 = x0 -> (2.7, 0, 1). tilt: d3 = 2 along z2 = -y0 ->
    # (2.7, -2, 1); Rz(pi/2) turns x onto z0, a3 = 0.3 -> (2.7, -2, 1.3); Rx(pi/2) makes
    # z3 = x0. wrist 1: d4 = 0.2 along z3 -> (2.9, -2, 1.3), z4 = +y0; wrist 2: z5 = x0;
    # wrist 3: d6 = 0.15 along z5 -> (3.05, -2.0, 1.3), tool z axis = x0.
    T = hiab.forward(np.zeros(6))
    np.testing.assert_allclose(T, reference_forward(hiab_joints(), np.zeros(6)), atol=1e-14)
    np.testing.assert_allclose(T[:3, 3], [3.05, -2.0, 1.3], atol=1e-14)
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-15)
    assert 3.0 < np.linalg.norm(T[:3, 3]) < 6.0


@PROPERTY
@given(st.lists(st.floats(-2 * PI, 2 * PI), min_size=6, max_size=6))
def test_hiab_tcp_never_leaves_the_sum_of_link_lengths(q):
    chain = DHChain(hiab_joints())
    reach = sum(abs(j.a) + abs(j.d) for j in hiab_joints())  # 6.35 m
    assert np.linalg.norm(chain.forward(q)[:3, 3]) <= reach + 1e-12


# ------------------------------------------------------------------ batches and frames
@pytest.mark.parametrize("shape", [(7,), (2, 3), (1,)])
def test_batched_forward_frames_jacobian_equal_loop_of_single_calls(shape):
    chain = DHChain(hiab_joints(), T_base_root=HIAB_BASE, T_last_tcp=HIAB_TCP)
    q = np.random.default_rng(3).uniform(-PI, PI, size=shape + (6,))
    T, F, J = chain.forward(q), chain.frames(q), chain.jacobian(q)
    assert T.shape == shape + (4, 4)
    assert F.shape == shape + (7, 4, 4)
    assert J.shape == shape + (6, 6)
    for idx in np.ndindex(*shape):
        np.testing.assert_allclose(T[idx], chain.forward(q[idx]), atol=1e-13)
        np.testing.assert_allclose(F[idx], chain.frames(q[idx]), atol=1e-13)
        np.testing.assert_allclose(J[idx], chain.jacobian(q[idx]), atol=1e-13)


def test_frames_start_at_base_then_follow_each_joint_without_tcp():
    chain = DHChain(hiab_joints(), T_base_root=HIAB_BASE, T_last_tcp=HIAB_TCP)
    q = np.array([0.3, -0.4, 0.5, 1.0, -0.7, 0.2])
    F = chain.frames(q)
    assert F.shape == (7, 4, 4)
    np.testing.assert_allclose(F[0], HIAB_BASE, atol=0)
    for i, R in enumerate(reference_frames(hiab_joints(), q, HIAB_BASE)):
        np.testing.assert_allclose(F[i], R, atol=1e-13)
    np.testing.assert_allclose(F[-1] @ HIAB_TCP, chain.forward(q), atol=1e-14)


def test_forward_returns_a_fresh_array_each_call(hiab):
    q = np.zeros(6)
    T1 = hiab.forward(q)
    T1[:] = 0.0
    assert hiab.forward(q)[3, 3] == 1.0


# ------------------------------------------------------------------------- Jacobian
@pytest.mark.parametrize("with_frames", [False, True])
def test_hiab_jacobian_equals_central_finite_differences(with_frames):
    kw = dict(T_base_root=HIAB_BASE, T_last_tcp=HIAB_TCP) if with_frames else {}
    chain = DHChain(hiab_joints(), **kw)
    for q in np.random.default_rng(4).uniform(-PI, PI, size=(10, 6)):
        np.testing.assert_allclose(chain.jacobian(q), fd_jacobian(chain, q), atol=1e-7)


def test_jacobian_of_prismatic_joint_is_its_axis_with_no_angular_part():
    chain = DHChain(
        [
            DHJoint("slew", alpha=PI / 2, d=1.0),
            DHJoint("extension", type="prismatic", a=0.3, d=0.5),
            DHJoint("tip", a=0.4),
        ],
        T_last_tcp=rigid([0, 0.2, 0], [0.1, 0, 0.2]),
    )
    q = np.array([0.6, 1.2, -0.4])
    J = chain.jacobian(q)
    np.testing.assert_allclose(J[3:, 1], 0.0, atol=0)
    np.testing.assert_allclose(J[:3, 1], chain.frames(q)[1, :3, 2], atol=1e-15)
    np.testing.assert_allclose(J, fd_jacobian(chain, q), atol=1e-7)


def test_jacobian_of_planar_arm_matches_closed_form():
    a1, a2 = 2.0, 1.5
    chain = DHChain([DHJoint("shoulder", a=a1), DHJoint("elbow", a=a2)])
    q1, q2 = 0.4, -1.1
    s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q1 + q2), math.cos(q1 + q2)
    expected = np.array(
        [[-a1 * s1 - a2 * s12, -a2 * s12], [a1 * c1 + a2 * c12, a2 * c12], [0, 0], [0, 0], [0, 0], [1, 1]]
    )
    np.testing.assert_allclose(chain.jacobian([q1, q2]), expected, atol=1e-14)


# ------------------------------------------------------------- random DH property tests
joint_strategy = st.builds(
    lambda k, typ, alpha, a, theta, d, offset: DHJoint(
        f"j{k}", type=typ, alpha=alpha, a=a, theta=theta, d=d, offset=offset
    ),
    st.integers(0, 10**6),
    st.sampled_from(list(JointType)),
    st.floats(-PI, PI),
    st.floats(-3, 3),
    st.floats(-PI, PI),
    st.floats(-3, 3),
    st.floats(-1, 1),
)


@st.composite
def chain_and_q(draw):
    n = draw(st.integers(1, 8))
    joints = [
        DHJoint(f"j{i}", **{f: getattr(j, f) for f in ("type", "alpha", "a", "theta", "d", "offset")})
        for i, j in enumerate(draw(st.lists(joint_strategy, min_size=n, max_size=n)))
    ]
    q = np.array(draw(st.lists(st.floats(-PI, PI), min_size=n, max_size=n)))
    return joints, q


@PROPERTY
@given(chain_and_q())
def test_forward_matches_reference_for_random_dh_chains(jq):
    joints, q = jq
    chain = DHChain(joints, T_base_root=HIAB_BASE, T_last_tcp=HIAB_TCP)
    expected = reference_forward(joints, q, HIAB_BASE, HIAB_TCP)
    np.testing.assert_allclose(chain.forward(q), expected, atol=1e-12)
    np.testing.assert_allclose(chain.forward(q[None, None, :])[0, 0], expected, atol=1e-12)
    T = chain.forward(q)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-13)


@PROPERTY
@given(chain_and_q())
def test_jacobian_matches_finite_differences_for_random_dh_chains(jq):
    joints, q = jq
    chain = DHChain(joints, T_last_tcp=HIAB_TCP)
    np.testing.assert_allclose(chain.jacobian(q), fd_jacobian(chain, q), atol=2e-7)
    np.testing.assert_allclose(chain.jacobian(q[None, :])[0], chain.jacobian(q), atol=1e-13)


# ---------------------------------------------------------------------- chain length
@pytest.mark.parametrize("n", [1, 8])
def test_chains_of_one_and_eight_joints_work(n):
    joints = [DHJoint(f"j{i}", alpha=0.3 * i, a=0.5, d=0.1 * i) for i in range(n)]
    chain = DHChain(joints)
    q = np.linspace(-1, 1, n)
    assert chain.n_joints == n
    assert chain.names == tuple(f"j{i}" for i in range(n))
    np.testing.assert_allclose(chain.forward(q), reference_forward(joints, q), atol=1e-13)
    assert chain.jacobian(q).shape == (6, n)
    assert chain.frames(q).shape == (n + 1, 4, 4)


@pytest.mark.parametrize("n", [0, 9])
def test_chains_of_zero_or_nine_joints_raise_naming_the_count(n):
    with pytest.raises(ValueError, match=f"1 to 8 joints, got {n}"):
        DHChain([DHJoint(f"j{i}") for i in range(n)])


# ------------------------------------------------------------------ input validation
@pytest.mark.parametrize("q", [np.zeros(5), np.zeros(7), np.zeros((3, 5)), 0.0, np.zeros((6, 1))])
def test_wrong_joint_vector_shape_raises_naming_expected_shape(hiab, q):
    for method in (hiab.forward, hiab.frames, hiab.jacobian, hiab.within_limits):
        with pytest.raises(ValueError, match=r"expected shape \(6,\) or \(\.\.\., 6\)"):
            method(q)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_joint_value_raises_naming_the_joint(hiab, bad):
    q = np.zeros(6)
    q[1] = bad
    for method in (hiab.forward, hiab.frames, hiab.jacobian, hiab.within_limits):
        with pytest.raises(ValueError, match="joint 1 \\('lift'\\)"):
            method(q)
    qb = np.zeros((4, 6))
    qb[2, 4] = bad
    with pytest.raises(ValueError, match="joint 4 \\('wrist2'\\).*batch index \\(2,\\)"):
        hiab.forward(qb)


def test_non_numeric_joint_vector_raises_value_error(hiab):
    with pytest.raises(ValueError, match="joint vector"):
        hiab.forward(["a"] * 6)


def test_dh_joint_accepts_type_as_string_and_rejects_unknown_type():
    assert DHJoint("e", type="prismatic").type is JointType.PRISMATIC
    with pytest.raises(ValueError, match="'telescopic'"):
        DHJoint("e", type="telescopic")


@pytest.mark.parametrize("field", ["alpha", "a", "theta", "d", "offset"])
def test_dh_joint_rejects_non_finite_parameters(field):
    with pytest.raises(ValueError, match=f"'boom': {field} must be finite"):
        DHJoint("boom", **{field: math.nan})


def test_dh_joint_rejects_inverted_limits():
    with pytest.raises(ValueError, match="lower limit"):
        DHJoint("lift", lower=1.0, upper=-1.0)


def test_duplicate_joint_names_raise():
    with pytest.raises(ValueError, match="repeated: \\['a'\\]"):
        DHChain([DHJoint("a"), DHJoint("b"), DHJoint("a")])


def test_non_rigid_base_transform_raises():
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="T_base_root must be a rigid transform .*det R = 2.000"):
        DHChain([DHJoint("a")], T_base_root=bad)
    with pytest.raises(ValueError, match="T_last_tcp must be a rigid transform .*expected a 4x4 matrix"):
        DHChain([DHJoint("a")], T_last_tcp=np.eye(3))


# ---------------------------------------------------------------- limits and copies
def test_within_limits_is_inclusive_and_vectorised():
    chain = DHChain([DHJoint("a", lower=-1.0, upper=1.0), DHJoint("b", type="prismatic", lower=0.0, upper=2.0)])
    assert chain.within_limits([1.0, 0.0]) is True
    assert chain.within_limits([1.0 + 1e-9, 0.0]) is False
    assert chain.within_limits([0.0, -1e-9]) is False
    got = chain.within_limits(np.array([[0.0, 1.0], [-1.5, 1.0], [0.5, 2.5]]))
    np.testing.assert_array_equal(got, [True, False, False])


def test_forward_does_not_enforce_limits():
    chain = DHChain([DHJoint("a", a=1.0, lower=-0.1, upper=0.1)])
    np.testing.assert_allclose(chain.forward([PI / 2])[:3, 3], [0, 1, 0], atol=1e-15)


def test_with_joints_keeps_base_and_tcp_and_leaves_original_unchanged():
    chain = DHChain(hiab_joints(), T_base_root=HIAB_BASE, T_last_tcp=HIAB_TCP)
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    before = chain.forward(q)
    true_joints = [DHJoint(j.name, j.type, j.alpha, j.a * 1.01, j.theta, j.d, j.offset) for j in hiab_joints()]
    sim = chain.with_joints(true_joints)
    np.testing.assert_allclose(sim.forward(q), reference_forward(true_joints, q, HIAB_BASE, HIAB_TCP), atol=1e-13)
    assert not np.allclose(sim.forward(q), before)
    np.testing.assert_array_equal(chain.forward(q), before)
    np.testing.assert_array_equal(sim.T_base_root, HIAB_BASE)
