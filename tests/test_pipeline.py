"""One tick of the pipeline (core/pipeline.py) driven with simulated time.

The expected values are computed here independently of ``core``: the DH product with plain
numpy matrices, sensor samples by inverting the extrinsic mapping with ``np.linalg.inv``,
and quaternions with scipy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.fusion import FusionParams
from core.kinematics import JointType
from core.pipeline import (
    FUSED,
    HALT,
    HALT_ENCODERS,
    HALT_NO_VISUAL,
    HALT_OUTPUT_PATH,
    HALT_STALL,
    HALT_SUPERVISOR,
    HOLD,
    IDLE,
    JOINT_GOTO,
    MARKER_ONLY,
    SLAM_ONLY,
    ControllerParams,
    ControlRequestError,
    Pipeline,
    PipelineInputs,
    PipelineParams,
    SourceParams,
    SourceSample,
    pose_of,
)
from sim_drivers.plant import hiab033_nominal_chain

MS = 1_000_000
NOW = 5_000_000_000_000  # an arbitrary monotonic time [ns]
CHAIN = hiab033_nominal_chain()
N = CHAIN.n_joints
Q0 = np.array([0.0, 0.3, -0.8, 0.0, 0.5, 0.0])
LOWER = np.array([j.lower for j in CHAIN.joints])
UPPER = np.array([j.upper for j in CHAIN.joints])


# --------------------------------------------------------------------------- independent math
def rot(axis, angle) -> np.ndarray:
    """Rodrigues' formula."""
    k = np.asarray(axis, float)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def tf(R, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def dh(theta, d, a, alpha) -> np.ndarray:
    """Standard DH: Rz(θ)·Tz(d)·Tx(a)·Rx(α)."""
    Rz = tf(rot([0, 0, 1], theta), [0, 0, 0])
    Tz = tf(np.eye(3), [0, 0, d])
    Tx = tf(np.eye(3), [a, 0, 0])
    Rx = tf(rot([1, 0, 0], alpha), [0, 0, 0])
    return Rz @ Tz @ Tx @ Rx


def fk(q) -> np.ndarray:
    T = np.array(CHAIN.T_base_root, dtype=float)
    for j, qi in zip(CHAIN.joints, q):
        if j.type is JointType.PRISMATIC:
            T = T @ dh(j.theta, j.d + j.offset + qi, j.a, j.alpha)
        else:
            T = T @ dh(j.theta + j.offset + qi, j.d, j.a, j.alpha)
    return T @ np.array(CHAIN.T_last_tcp, dtype=float)


def quat_wxyz(R) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def rotation_error(Ra, Rb) -> float:
    """Angle of Raᵀ·Rb, accurate near zero (from the skew part, not the trace)."""
    E = Ra.T @ Rb
    v = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) / 2
    return math.asin(min(1.0, float(np.linalg.norm(v))))


# --------------------------------------------------------------------------- parameters
MARKER = SourceParams(
    name="marker",
    timeout_ns=20 * MS,
    max_deviation_m=0.15,
    max_quality=0.004,
    T_base_world=tf(rot([0.3, -0.5, 0.8], 2.1), [4.0, -1.5, 0.7]),  # mocap world in base
    T_tcp_sensor=tf(rot([1.0, 0.2, 0.0], 0.4), [0.05, 0.02, -0.12]),  # rigid body on the tip
)
SLAM = SourceParams(
    name="slam",
    timeout_ns=50 * MS,
    max_deviation_m=0.30,
    T_base_world=tf(rot([0.0, 0.6, -0.8], -1.2), [1.1, 2.2, 3.3]),  # vo frame in base
    T_tcp_sensor=tf(rot([0.2, 1.0, 0.3], 1.7), [0.10, -0.25, 0.30]),  # camera on the tip
)
SOURCES = {"marker": MARKER, "slam": SLAM}
ENC_TIMEOUT = 10 * MS
CTRL = ControllerParams(kp=2.0, max_command=0.6, deadband_compensation=0.05, goto_tolerance=0.002)


def make_params(**overrides) -> PipelineParams:
    kw = dict(
        chain=CHAIN,
        encoder_timeout_ns=ENC_TIMEOUT,
        sources=(MARKER, SLAM),
        preferred=("marker", "slam"),
        controller=CTRL,
    )
    kw.update(overrides)
    return PipelineParams(**kw)


def test_extrinsics_are_not_identity():
    for s in (MARKER, SLAM):
        for T in (s.T_base_world, s.T_tcp_sensor):
            assert rotation_error(T[:3, :3], np.eye(3)) > 0.3 and np.linalg.norm(T[:3, 3]) > 0.1


# --------------------------------------------------------------------------- samples and inputs
def sample_from_tcp(src: SourceParams, T_base_tcp, t_ns: int, quality: float = 0.001) -> SourceSample:
    """What the sensor would report when the TCP is at ``T_base_tcp``:
    T_world_sensor = inv(T_base_world) · T_base_tcp · T_tcp_sensor."""
    T_ws = np.linalg.inv(src.T_base_world) @ T_base_tcp @ src.T_tcp_sensor
    return SourceSample(
        t_ns=t_ns, position=T_ws[:3, 3].copy(), quaternion=quat_wxyz(T_ws[:3, :3]), valid=True, quality=quality
    )


def tcp_from_sample(src: SourceParams, sample: SourceSample) -> np.ndarray:
    x, y, z, w = np.roll(np.asarray(sample.quaternion, float), -1)
    T_ws = tf(Rotation.from_quat([x, y, z, w]).as_matrix(), sample.position)
    return src.T_base_world @ T_ws @ np.linalg.inv(src.T_tcp_sensor)


def good_inputs(q=Q0, now: int = NOW, age_ns: int = 1 * MS) -> PipelineInputs:
    q = np.array(q, dtype=float)
    T = fk(q)
    return PipelineInputs(
        joints_t_ns=now - age_ns,
        joint_positions=q,
        joint_valid=np.ones(N, bool),
        sources={name: sample_from_tcp(src, T, now - age_ns) for name, src in SOURCES.items()},
    )


def snapshot(out):
    """The outputs object is reused between ticks: copy what a test compares later."""
    return dict(
        mode=out.mode,
        mask=out.halt_mask,
        selected=out.selected,
        controller=out.controller,
        valves=out.valves.copy(),
        enabled=out.valves_enabled,
        dt=out.dt_ns,
        available={k: v.available for k, v in out.sources.items()},
        why={k: v.why for k, v in out.sources.items()},
    )


@pytest.fixture
def pipe() -> Pipeline:
    return Pipeline(make_params())


# --------------------------------------------------------------------------- kinematics and mapping
def test_kinematic_tcp_is_the_dh_product(pipe):
    for q in (Q0, np.zeros(N), np.array([1.0, -0.2, 0.4, 2.0, -1.5, 3.0])):
        out = pipe.step(good_inputs(q), NOW)
        assert out.kinematic.available and out.kinematic.why == ""
        assert out.kinematic.t_ns == NOW - MS
        np.testing.assert_allclose(out.kinematic.T_base_tcp, fk(q), atol=1e-12)


@pytest.mark.parametrize("q", [Q0, np.zeros(N), np.array([-2.0, 1.1, -2.0, -3.0, 1.9, 2.5])])
def test_sensor_sample_maps_back_onto_the_kinematic_tcp(pipe, q):
    out = pipe.step(good_inputs(q), NOW)
    T_true = fk(q)
    for name in ("marker", "slam"):
        est = out.sources[name]
        assert est.available, est.why
        assert est.t_ns == NOW - MS
        assert np.linalg.norm(est.T_base_tcp[:3, 3] - T_true[:3, 3]) < 1e-9
        assert rotation_error(est.T_base_tcp[:3, :3], T_true[:3, :3]) < 1e-9
        np.testing.assert_allclose(est.T_base_tcp[3], [0, 0, 0, 1], atol=0)


def test_mapping_of_an_offset_sample_matches_independent_inverse(pipe):
    """A sample that is not on the kinematic TCP maps where the independent inverse says."""
    inputs = good_inputs()
    T_off = fk(Q0) @ tf(rot([0.4, 0.1, -1.0], 0.05), [0.03, -0.02, 0.01])
    for name, src in SOURCES.items():
        inputs.sources[name] = sample_from_tcp(src, T_off, NOW - MS)
    out = pipe.step(inputs, NOW)
    for name, src in SOURCES.items():
        expected = tcp_from_sample(src, inputs.sources[name])
        np.testing.assert_allclose(expected, T_off, atol=1e-12)
        np.testing.assert_allclose(out.sources[name].T_base_tcp, expected, atol=1e-9)
        assert out.sources[name].available


def test_quaternion_sign_and_scale_do_not_matter(pipe):
    inputs = good_inputs()
    inputs.sources["marker"].quaternion = -inputs.sources["marker"].quaternion
    inputs.sources["slam"].quaternion = 3.0 * inputs.sources["slam"].quaternion
    out = pipe.step(inputs, NOW)
    for name in ("marker", "slam"):
        assert out.sources[name].available
        assert rotation_error(out.sources[name].T_base_tcp[:3, :3], fk(Q0)[:3, :3]) < 1e-9


def test_pose_of_returns_position_and_unit_quaternion():
    T = fk(Q0)
    p, qt = pose_of(T)
    np.testing.assert_allclose(p, T[:3, 3])
    assert abs(np.linalg.norm(qt) - 1) < 1e-12
    assert abs(abs(float(np.dot(qt, quat_wxyz(T[:3, :3])))) - 1) < 1e-12


# --------------------------------------------------------------------------- availability
def _break(inputs: PipelineInputs, name: str, how: str) -> None:
    s = inputs.sources[name]
    src = SOURCES[name]
    if how == "invalid":
        s.valid = False
    elif how == "stale":
        s.t_ns = NOW - src.timeout_ns - 1
    elif how == "future":
        s.t_ns = NOW + 1
    elif how == "nan_position":
        s.position = np.array([0.0, math.nan, 0.0])
    elif how == "inf_position":
        s.position = np.array([0.0, 0.0, -math.inf])
    elif how == "zero_quaternion":
        s.quaternion = np.zeros(4)
    elif how == "nan_quaternion":
        s.quaternion = np.array([math.nan, 0.0, 0.0, 0.0])
    elif how == "implausible":
        T = fk(Q0)
        T[:3, 3] += np.array([0.6, -0.8, 0.0]) * (src.max_deviation_m + 0.01)  # |offset| = max + 1 cm
        inputs.sources[name] = sample_from_tcp(src, T, s.t_ns)
    else:
        raise AssertionError(how)


WHY = {
    "invalid": "sensor reports invalid",
    "stale": "stale",
    "future": "stale",
    "nan_position": "non-finite position",
    "inf_position": "non-finite position",
    "zero_quaternion": "invalid quaternion",
    "nan_quaternion": "invalid quaternion",
    "implausible": "implausible",
}


@pytest.mark.parametrize("how", list(WHY))
@pytest.mark.parametrize("name,other", [("marker", "slam"), ("slam", "marker")])
def test_each_availability_reason_affects_only_its_source(pipe, name, other, how):
    inputs = good_inputs()
    _break(inputs, name, how)
    out = pipe.step(inputs, NOW)
    assert not out.sources[name].available
    assert out.sources[name].why.startswith(WHY[how]), out.sources[name].why
    assert out.sources[other].available and out.sources[other].why == ""
    assert out.selected == other
    assert out.mode == {"marker": MARKER_ONLY, "slam": SLAM_ONLY}[other]
    assert out.halt_mask == 0


def test_quality_limit(pipe):
    limit = MARKER.max_quality
    for quality, ok in [(limit, True), (0.0, True), (limit * 1.0001, False), (math.nan, False), (math.inf, False)]:
        inputs = good_inputs()
        inputs.sources["marker"].quality = quality
        out = pipe.step(inputs, NOW)
        assert out.sources["marker"].available is ok, quality
        if not ok:
            assert out.sources["marker"].why.startswith("quality")
    inputs = good_inputs()
    inputs.sources["slam"].quality = 1e9  # slam has no quality limit
    assert pipe.step(inputs, NOW).sources["slam"].available


@pytest.mark.parametrize("name", ["marker", "slam"])
def test_source_timeout_boundary(pipe, name):
    timeout = SOURCES[name].timeout_ns
    for t_sample, ok in [
        (NOW - timeout, True),
        (NOW - timeout - 1, False),
        (NOW, True),
        (NOW + 1, False),
        (NOW + 10 * MS, False),
    ]:
        inputs = good_inputs()
        inputs.sources[name].t_ns = t_sample
        out = pipe.step(inputs, NOW)
        assert out.sources[name].available is ok, t_sample - NOW
        assert out.sources[name].t_ns == t_sample
        if not ok:
            assert out.sources[name].why == "stale"


def test_plausibility_boundary(pipe):
    for name, src in SOURCES.items():
        for dist, ok in [(src.max_deviation_m - 1e-6, True), (src.max_deviation_m + 1e-6, False)]:
            inputs = good_inputs()
            T = fk(Q0)
            T[:3, 3] += np.array([0.0, 0.6, 0.8]) * dist
            inputs.sources[name] = sample_from_tcp(src, T, NOW - MS)
            out = pipe.step(inputs, NOW)
            assert out.sources[name].available is ok, (name, dist)


def test_plausibility_is_not_checked_without_kinematics(pipe):
    """With the encoders down there is no kinematic TCP to compare with: the mode is HALT
    for the encoders, not for the visual sources."""
    inputs = good_inputs()
    T = fk(Q0)
    T[:3, 3] += [5.0, 0.0, 0.0]
    inputs.sources["marker"] = sample_from_tcp(MARKER, T, NOW - MS)
    inputs.joint_valid[2] = False
    out = pipe.step(inputs, NOW)
    assert out.mode == HALT and out.halt_mask == HALT_ENCODERS
    assert out.sources["marker"].available and out.sources["slam"].available


# --------------------------------------------------------------------------- mode table
# One tick from a fresh pipeline is inside the fusion's initialisation phase (P-IV: the
# windows fill N_max samples first), so two available sources give the preferred source's
# single-source mode here; FUSED follows after N_max ticks (see the fusion tests below).
def _inputs_with(marker: bool, slam: bool) -> PipelineInputs:
    inputs = good_inputs()
    inputs.sources["marker"].valid = marker
    inputs.sources["slam"].valid = slam
    return inputs


@pytest.mark.parametrize(
    "preferred,marker,slam,mode,selected",
    [
        (("marker", "slam"), True, True, MARKER_ONLY, "marker"),
        (("slam", "marker"), True, True, SLAM_ONLY, "slam"),
        (("marker", "slam"), False, True, SLAM_ONLY, "slam"),
        (("slam", "marker"), False, True, SLAM_ONLY, "slam"),
        (("marker", "slam"), True, False, MARKER_ONLY, "marker"),
        (("slam", "marker"), True, False, MARKER_ONLY, "marker"),
        (("marker", "slam"), False, False, HALT, None),
        (("slam",), True, True, SLAM_ONLY, "slam"),
        (("slam",), True, False, HALT, None),  # a source not in ``preferred`` is never used
    ],
)
def test_mode_table(preferred, marker, slam, mode, selected):
    out = Pipeline(make_params(preferred=preferred)).step(_inputs_with(marker, slam), NOW)
    assert out.mode == mode
    assert out.selected == selected
    assert out.halt_mask == (HALT_NO_VISUAL if mode == HALT else 0)


def test_unknown_preferred_source_is_rejected():
    with pytest.raises(ValueError, match="bogus"):
        Pipeline(make_params(preferred=("marker", "bogus")))


@pytest.mark.parametrize("how", ["stale", "future", "one_invalid", "nan", "inf"])
def test_encoder_failures_halt(pipe, how):
    inputs = good_inputs()
    if how == "stale":
        inputs.joints_t_ns = NOW - ENC_TIMEOUT - 1
    elif how == "future":
        inputs.joints_t_ns = NOW + 1
    elif how == "one_invalid":
        inputs.joint_valid[4] = False
    elif how == "nan":
        inputs.joint_positions[1] = math.nan
    else:
        inputs.joint_positions[0] = math.inf
    out = pipe.step(inputs, NOW)
    assert out.mode == HALT
    assert out.halt_mask == HALT_ENCODERS
    assert not out.kinematic.available
    assert out.kinematic.why == ("stale" if how in ("stale", "future") else "joint invalid")
    assert not np.any(out.valves) and not out.valves_enabled


def test_encoder_timeout_boundary(pipe):
    inputs = good_inputs()
    inputs.joints_t_ns = NOW - ENC_TIMEOUT
    assert pipe.step(inputs, NOW).halt_mask == 0
    inputs.joints_t_ns = NOW - ENC_TIMEOUT - 1
    assert pipe.step(inputs, NOW).halt_mask == HALT_ENCODERS
    inputs.joints_t_ns = NOW
    assert pipe.step(inputs, NOW).halt_mask == 0


def _apply_conditions(inputs: PipelineInputs, no_visual, encoders, output_path, supervisor) -> int:
    mask = 0
    if no_visual:
        for s in inputs.sources.values():
            s.valid = False
        mask |= HALT_NO_VISUAL
    if encoders:
        inputs.joints_t_ns = NOW - ENC_TIMEOUT - 1
        mask |= HALT_ENCODERS
    if output_path:
        inputs.output_path_ok = False
        mask |= HALT_OUTPUT_PATH
    if supervisor:
        inputs.external_halt = True
        mask |= HALT_SUPERVISOR
    return mask


@pytest.mark.parametrize("conditions", [tuple(bool(c >> b & 1) for b in range(4)) for c in range(16)])
def test_halt_mask_combines_every_reason(pipe, conditions):
    inputs = good_inputs()
    expected = _apply_conditions(inputs, *conditions)
    out = pipe.step(inputs, NOW)
    assert out.halt_mask == expected
    assert out.mode == (HALT if expected else MARKER_ONLY)
    assert out.selected == (None if conditions[0] else "marker")


def test_halt_bits_are_distinct_and_match_the_records_vocabulary():
    bits = [HALT_NO_VISUAL, HALT_ENCODERS, HALT_OUTPUT_PATH, HALT_SUPERVISOR]
    assert all(b and b & (b - 1) == 0 for b in bits) and len(set(bits)) == 4
    records = pytest.importorskip("gateway.ipc.records")
    assert [records.HALT_NO_VISUAL, records.HALT_ENCODERS, records.HALT_OUTPUT_PATH, records.HALT_SUPERVISOR] == bits


def test_empty_inputs_halt_safely():
    params = make_params()
    pipe = Pipeline(params)
    out = pipe.step(PipelineInputs.empty(params), NOW)
    assert out.mode == HALT
    assert out.halt_mask == HALT_ENCODERS | HALT_NO_VISUAL
    assert out.valves.shape == (N,) and not np.any(out.valves) and not out.valves_enabled
    assert out.controller == IDLE


# --------------------------------------------------------------------------- controller
GOTO_DELTA = np.array([0.5, -0.1, 0.001, 0.0, 0.26, 0.29])
#  kp·err:             1.0  -0.2  0.002  0     0.52  0.58
#  + deadband comp.:   1.05 -0.25 (in tol) 0   0.57  0.63
GOTO_VALVES = np.array([0.6, -0.25, 0.0, 0.0, 0.57, 0.6])


def test_idle_gives_zero_valves_disabled(pipe):
    out = pipe.step(good_inputs(), NOW)
    assert out.controller == IDLE and out.mode == MARKER_ONLY
    assert np.array_equal(out.valves, np.zeros(N)) and not out.valves_enabled


def test_joint_goto_valves(pipe):
    target = Q0 + GOTO_DELTA
    pipe.request_controller(JOINT_GOTO, target)
    np.testing.assert_array_equal(pipe.controller_target, target)
    out = pipe.step(good_inputs(), NOW)
    assert out.controller == JOINT_GOTO and out.valves_enabled
    np.testing.assert_allclose(out.valves, GOTO_VALVES, rtol=0, atol=1e-12)
    err = target - Q0
    outside = np.abs(err) > CTRL.goto_tolerance
    assert np.all(np.sign(out.valves[outside]) == np.sign(err[outside]))
    assert np.all(out.valves[~outside] == 0.0)
    assert np.all(np.abs(out.valves) <= CTRL.max_command)


def test_joint_goto_saturates_at_max_command_for_any_error(pipe):
    for err in (0.26, 0.2751, 0.29, 0.3, 1.0, -0.29, -1.0):
        target = Q0.copy()
        target[4] += err
        pipe.request_controller(JOINT_GOTO, target)
        u = pipe.step(good_inputs(), NOW).valves[4]
        assert abs(u) <= CTRL.max_command + 1e-15, err
        assert math.copysign(1, u) == math.copysign(1, err)
        expected = min(CTRL.kp * abs(err) + CTRL.deadband_compensation, CTRL.max_command)
        assert abs(abs(u) - expected) < 1e-12, err


def test_joint_goto_tolerance_boundary(pipe):
    # joint 3 is at exactly 0.0 in Q0, so these errors are exact
    for err, zero in [(CTRL.goto_tolerance, True), (-CTRL.goto_tolerance, True), (0.0021, False), (-0.0021, False)]:
        target = Q0.copy()
        target[3] = err
        pipe.request_controller(JOINT_GOTO, target)
        u = pipe.step(good_inputs(), NOW).valves[3]
        if zero:
            assert u == 0.0
        else:
            assert abs(u - (CTRL.kp * err + math.copysign(CTRL.deadband_compensation, err))) < 1e-12


def test_joint_goto_closed_loop_reaches_the_target():
    """An integrating plant (speed ∝ valve) driven by the pipeline in simulated time."""
    pipe = Pipeline(make_params())
    target = Q0 + np.array([0.3, 0.2, -0.25, 0.4, -0.3, 0.5])
    pipe.request_controller(JOINT_GOTO, target)
    q, t, dt = Q0.copy(), NOW, 10 * MS
    err0 = np.abs(target - q)
    for _ in range(600):  # 6 s of simulated time
        out = pipe.step(good_inputs(q, now=t, age_ns=0), t)
        assert out.mode == MARKER_ONLY, out.sources["marker"].why
        q = q + 0.5 * out.valves * dt / 1e9
        t += dt
    out = pipe.step(good_inputs(q, now=t, age_ns=0), t)
    assert np.all(np.abs(target - q) <= CTRL.goto_tolerance)
    assert np.all(np.abs(target - q) < err0)
    assert np.array_equal(out.valves, np.zeros(N)) and out.valves_enabled
    assert out.controller == JOINT_GOTO


def _drive(pipe, q, t, ticks, frozen=None, dt=10 * MS):
    """Step an integrating plant (speed ∝ valve); joint ``frozen`` reads the same value
    whatever its valve does (an encoder frozen while its PDOs go on)."""
    outs = []
    for _ in range(ticks):
        out = pipe.step(good_inputs(q, now=t, age_ns=0), t)
        outs.append((t, out.mode, out.halt_mask, out.stall, out.valves.copy()))
        moved = q + 0.5 * out.valves * dt / 1e9
        if frozen is not None:
            moved[frozen] = q[frozen]
        q, t = moved, t + dt
    return q, t, outs


def test_a_joint_commanded_but_not_moving_halts_until_the_next_request():
    pipe = Pipeline(make_params())
    target = Q0 + np.array([0.0, 0.4, 0.0, 0.0, 0.0, 0.0])  # lift: kp·0.4 + 0.05 → 0.6 (max_command)
    pipe.request_controller(JOINT_GOTO, target)
    q, t, outs = _drive(pipe, Q0.copy(), NOW, 100, frozen=1)  # 1 s
    halted = [k for k, o in enumerate(outs) if o[2] & HALT_STALL]
    assert halted, "no stall HALT"
    # driven at 0.6 from the first tick, the lift never moves: HALT once 0.5 s have passed
    assert halted[0] == 50 and outs[halted[0]][1] == HALT, [o[1:4] for o in outs[48:53]]
    assert all(o[1] != HALT for o in outs[: halted[0]])
    assert outs[halted[0]][3] == f"{CHAIN.names[1]} moved 0.0000 in 0.50 s at a valve command of +0.60"
    assert not np.any(outs[-1][4]) and halted == list(range(halted[0], 100))  # latched, valves zero
    assert pipe.outputs.controller == IDLE and pipe.outputs.stalled_joint == 1
    # a new request clears it; the lift still stuck trips it again 0.5 s later
    pipe.request_controller(JOINT_GOTO, target)
    assert pipe.outputs.stalled_joint == -1 and pipe.outputs.stall == ""
    q, t, outs = _drive(pipe, q, t, 60, frozen=1)
    assert outs[0][1] == MARKER_ONLY and not outs[0][2] & HALT_STALL
    assert outs[-1][2] & HALT_STALL


def test_moving_joints_small_commands_and_no_check_never_stall():
    # every joint driven, and moving: 3 s without a stall HALT
    pipe = Pipeline(make_params())
    pipe.request_controller(JOINT_GOTO, Q0 + np.array([0.3, 0.3, -0.3, 0.4, -0.3, 0.5]))
    _, _, outs = _drive(pipe, Q0.copy(), NOW, 300)
    assert not any(o[2] & HALT_STALL for o in outs)
    # a frozen joint under a command below stall_min_command (kp·0.05 + 0.05 = 0.15): no HALT
    pipe = Pipeline(make_params())
    pipe.request_controller(JOINT_GOTO, Q0 + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0]))
    _, _, outs = _drive(pipe, Q0.copy(), NOW, 200, frozen=1)
    assert not any(o[2] & HALT_STALL for o in outs) and abs(outs[-1][4][1] - 0.15) < 1e-9
    # stall_timeout_s None: the check is off
    ctrl = ControllerParams(kp=2.0, max_command=0.6, deadband_compensation=0.05, stall_timeout_s=None)
    pipe = Pipeline(make_params(controller=ctrl))
    pipe.request_controller(JOINT_GOTO, Q0 + np.array([0.0, 0.4, 0.0, 0.0, 0.0, 0.0]))
    _, _, outs = _drive(pipe, Q0.copy(), NOW, 100, frozen=1)
    assert not any(o[2] & HALT_STALL for o in outs)
    with pytest.raises(ValueError, match="stall_timeout_s, stall_min_command and stall_min_motion must be positive"):
        Pipeline(make_params(controller=ControllerParams(stall_min_motion=0.0)))


def test_hold_latches_the_joints_on_the_first_tick_after_the_request(pipe):
    q1 = Q0 + np.array([0.1, 0.05, -0.02, 0.3, 0.0, -0.2])
    pipe.step(good_inputs(Q0), NOW)
    pipe.request_controller(HOLD)
    out = pipe.step(good_inputs(q1, now=NOW + MS), NOW + MS)
    assert out.controller == HOLD and out.valves_enabled
    np.testing.assert_array_equal(pipe.controller_target, q1)
    assert np.array_equal(out.valves, np.zeros(N))
    # the joints sag: hold pushes back towards q1, and keeps q1 as its target
    sag = np.array([0.1, -0.1, 0.0, 0.0, 0.001, -0.01])
    out = pipe.step(good_inputs(q1 + sag, now=NOW + 2 * MS), NOW + 2 * MS)
    np.testing.assert_array_equal(pipe.controller_target, q1)
    expected = np.where(
        np.abs(sag) > CTRL.goto_tolerance, -(CTRL.kp * sag + np.sign(sag) * CTRL.deadband_compensation), 0.0
    )
    np.testing.assert_allclose(out.valves, expected, rtol=0, atol=1e-12)
    # a new hold request re-latches at the new position
    pipe.request_controller(HOLD)
    pipe.step(good_inputs(q1 + sag, now=NOW + 3 * MS), NOW + 3 * MS)
    np.testing.assert_allclose(pipe.controller_target, q1 + sag, rtol=0, atol=0)


def test_idle_request_stops_motion(pipe):
    pipe.request_controller(JOINT_GOTO, Q0 + GOTO_DELTA)
    assert np.any(pipe.step(good_inputs(), NOW).valves)
    pipe.request_controller(IDLE)
    out = pipe.step(good_inputs(), NOW + MS)
    assert out.controller == IDLE and not out.valves_enabled and not np.any(out.valves)


HALT_CONDITIONS = {
    "no_visual": (True, False, False, False),
    "encoders": (False, True, False, False),
    "output_path": (False, False, True, False),
    "supervisor": (False, False, False, True),
}


@pytest.mark.parametrize("reason", list(HALT_CONDITIONS))
@pytest.mark.parametrize("controller", [JOINT_GOTO, HOLD])
def test_halt_zeroes_valves_and_drops_the_motion_request(pipe, reason, controller):
    target = Q0 + GOTO_DELTA
    if controller == JOINT_GOTO:
        pipe.request_controller(JOINT_GOTO, target)
    else:
        pipe.request_controller(HOLD)
        pipe.step(good_inputs(target), NOW - MS)  # latch the hold at ``target``
    moving = snapshot(pipe.step(good_inputs(Q0), NOW))
    assert moving["enabled"] and np.any(moving["valves"] != 0) and moving["controller"] == controller

    inputs = good_inputs(Q0, now=NOW + MS)
    mask = _apply_conditions_at(inputs, NOW + MS, *HALT_CONDITIONS[reason])
    out = pipe.step(inputs, NOW + MS)
    assert out.mode == HALT and out.halt_mask == mask
    assert np.array_equal(out.valves, np.zeros(N)) and not np.signbit(out.valves).any()
    assert not out.valves_enabled and out.controller == IDLE

    # recovery does not resume motion by itself
    for k in range(2, 5):
        out = pipe.step(good_inputs(Q0, now=NOW + k * MS), NOW + k * MS)
        assert out.mode == MARKER_ONLY
        assert out.controller == IDLE and not out.valves_enabled
        assert np.array_equal(out.valves, np.zeros(N))
    # the operator commands again
    pipe.request_controller(JOINT_GOTO, target)
    out = pipe.step(good_inputs(Q0, now=NOW + 5 * MS), NOW + 5 * MS)
    assert out.controller == JOINT_GOTO and np.any(out.valves)


def _apply_conditions_at(inputs, now, no_visual, encoders, output_path, supervisor) -> int:
    mask = _apply_conditions(inputs, no_visual, False, output_path, supervisor)
    if encoders:
        inputs.joints_t_ns = now - ENC_TIMEOUT - 1
        mask |= HALT_ENCODERS
    return mask


def test_halt_on_the_first_tick_after_a_request(pipe):
    pipe.request_controller(JOINT_GOTO, Q0 + GOTO_DELTA)
    inputs = good_inputs()
    inputs.external_halt = True
    out = pipe.step(inputs, NOW)
    assert out.controller == IDLE and not np.any(out.valves) and not out.valves_enabled
    out = pipe.step(good_inputs(now=NOW + MS), NOW + MS)
    assert out.controller == IDLE and not np.any(out.valves)


@pytest.mark.parametrize(
    "controller,target",
    [
        ("fly", None),
        ("JOINT_GOTO", Q0),
        (JOINT_GOTO, None),
        (JOINT_GOTO, Q0[:5]),
        (JOINT_GOTO, np.append(Q0, 0.0)),
        (JOINT_GOTO, Q0.reshape(2, 3)),
        (JOINT_GOTO, np.where(np.arange(N) == 2, math.nan, Q0)),
        (JOINT_GOTO, np.where(np.arange(N) == 0, math.inf, Q0)),
        (JOINT_GOTO, np.where(np.arange(N) == 1, UPPER[1] + 1e-9, Q0)),
        (JOINT_GOTO, np.where(np.arange(N) == 4, LOWER[4] - 0.01, Q0)),
    ],
)
def test_request_controller_rejects_bad_requests_and_keeps_the_active_one(pipe, controller, target):
    good = Q0 + GOTO_DELTA
    pipe.request_controller(JOINT_GOTO, good)
    before = snapshot(pipe.step(good_inputs(), NOW))
    with pytest.raises(ControlRequestError):
        pipe.request_controller(controller, target)
    np.testing.assert_array_equal(pipe.controller_target, good)
    after = snapshot(pipe.step(good_inputs(now=NOW + MS), NOW + MS))
    assert after["controller"] == JOINT_GOTO
    np.testing.assert_array_equal(after["valves"], before["valves"])


def test_request_controller_accepts_targets_on_the_limits(pipe):
    pipe.request_controller(JOINT_GOTO, LOWER.copy())
    pipe.request_controller(JOINT_GOTO, UPPER.copy())
    pipe.request_controller(JOINT_GOTO, list(Q0))  # any sequence of numbers
    np.testing.assert_array_equal(pipe.controller_target, Q0)
    assert issubclass(ControlRequestError, ValueError)


def test_controller_target_is_a_copy(pipe):
    pipe.request_controller(JOINT_GOTO, Q0)
    t = pipe.controller_target
    t[:] = 99.0
    np.testing.assert_array_equal(pipe.controller_target, Q0)


# --------------------------------------------------------------------------- time
def test_dt_is_the_difference_of_successive_tick_times(pipe):
    times = [NOW, NOW + MS, NOW + 2 * MS, NOW + 5 * MS, NOW + 5 * MS + 500_000, NOW + 6 * MS + 1]
    dts = []
    for t in times:
        out = pipe.step(good_inputs(now=t), t)
        assert out.t_ns == t
        dts.append(out.dt_ns)
    assert dts == [0] + [b - a for a, b in zip(times, times[1:])]


def test_outputs_depend_only_on_inputs_and_time():
    """Two pipelines fed the same sequence give identical outputs (deterministic replay)."""
    a, b = Pipeline(make_params()), Pipeline(make_params())
    for p in (a, b):
        p.request_controller(JOINT_GOTO, Q0 + GOTO_DELTA)
    for k in range(5):
        inputs = good_inputs(Q0 + 0.01 * k, now=NOW + k * MS)
        if k == 3:
            inputs.sources["marker"].valid = False
        sa, sb = snapshot(a.step(inputs, NOW + k * MS)), snapshot(b.step(inputs, NOW + k * MS))
        assert sa.keys() == sb.keys()
        for key in sa:
            if isinstance(sa[key], np.ndarray):
                assert np.array_equal(sa[key], sb[key])
            else:
                assert sa[key] == sb[key]


# --------------------------------------------------------------------------- property
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    q=st.tuples(*[st.floats(float(lo), float(hi), allow_nan=False) for lo, hi in zip(LOWER, UPPER)]),
    name=st.sampled_from(["marker", "slam"]),
    direction=st.tuples(*[st.floats(-1.0, 1.0) for _ in range(3)]),
    scale=st.floats(0.0, 0.5),
    rot_axis=st.tuples(*[st.floats(-1.0, 1.0) for _ in range(3)]),
    rot_angle=st.floats(0.0, 0.05),
)
def test_availability_iff_deviation_within_limit(q, name, direction, scale, rot_axis, rot_angle):
    src = SOURCES[name]
    q = np.array(q)
    d = np.array(direction)
    assume(np.linalg.norm(d) > 1e-3)
    T_true = fk(q)
    sample = sample_from_tcp(src, T_true, NOW - MS)
    # sensor noise in its own world frame: a translation and a small rotation of the sensor
    T_ws = tf(Rotation.from_quat(np.roll(sample.quaternion, -1)).as_matrix(), sample.position)
    R_noise = rot(rot_axis, rot_angle) if np.linalg.norm(rot_axis) > 1e-3 else np.eye(3)
    T_ws_noisy = T_ws @ tf(R_noise, [0, 0, 0])
    T_ws_noisy[:3, 3] += d / np.linalg.norm(d) * scale
    noisy = SourceSample(
        t_ns=NOW - MS,
        position=T_ws_noisy[:3, 3].copy(),
        quaternion=quat_wxyz(T_ws_noisy[:3, :3]),
        valid=True,
        quality=0.001,
    )
    deviation = float(np.linalg.norm(tcp_from_sample(src, noisy)[:3, 3] - T_true[:3, 3]))
    assume(abs(deviation - src.max_deviation_m) > 1e-9)  # rounding decides the knife edge

    inputs = good_inputs(q)
    inputs.sources[name] = noisy
    out = Pipeline(make_params()).step(inputs, NOW)
    est = out.sources[name]
    assert est.available is (deviation <= src.max_deviation_m), (deviation, est.why)
    if not est.available:
        assert est.why.startswith("implausible")
    other = "slam" if name == "marker" else "marker"
    assert out.sources[other].available
    assert out.halt_mask == 0


# --------------------------------------------------------------------------- fusion (P-IV)
FAST_FUSION = FusionParams(N_min=20, N_max=50)  # short windows: the phases in a few ticks
MARKER_OFFSET = np.array([0.002, 0.0, 0.0])  # where each source sees the TCP, in base
SLAM_OFFSET = np.array([-0.004, 0.002, 0.0])


_SAMPLES: dict = {}


def offset_inputs(now: int, marker: bool = True, slam: bool = True) -> PipelineInputs:
    """Fresh samples (1 ms old) of sources that see the TCP at their offsets."""
    key = (tuple(MARKER_OFFSET), tuple(SLAM_OFFSET))
    if key not in _SAMPLES:
        T = fk(Q0)
        samples = {}
        for name, src, off in (("marker", MARKER, MARKER_OFFSET), ("slam", SLAM, SLAM_OFFSET)):
            Ts = T.copy()
            Ts[:3, 3] += off
            samples[name] = sample_from_tcp(src, Ts, 0)
        _SAMPLES[key] = samples
    inputs = PipelineInputs(joints_t_ns=now - MS, joint_positions=Q0.copy(), joint_valid=np.ones(N, bool), sources={})
    for name, ok in (("marker", marker), ("slam", slam)):
        s = _SAMPLES[key][name]
        inputs.sources[name] = SourceSample(
            t_ns=now - MS, position=s.position, quaternion=s.quaternion, valid=ok, quality=s.quality
        )
    return inputs


def run_ticks(pipe: Pipeline, k0: int, k1: int, **kw):
    out = None
    for k in range(k0, k1):
        out = pipe.step(offset_inputs(NOW + k * MS, **kw), NOW + k * MS)
    return out


def test_two_sources_fuse_after_the_initialisation_phase():
    pipe = Pipeline(make_params(fusion=FAST_FUSION))
    out = run_ticks(pipe, 0, FAST_FUSION.N_max - 1)
    # initialisation: the preferred source, passed through; weights zero
    assert out.mode == MARKER_ONLY and out.selected == "marker" and out.fusion.state == "warmup"
    assert out.fused.available and out.fused.why == "warmup"
    np.testing.assert_allclose(out.fused.T_base_tcp[:3, 3], fk(Q0)[:3, 3] + MARKER_OFFSET, atol=1e-9)
    assert all(w == 0.0 for ws in out.fusion.weights for w in ws)
    out = run_ticks(pipe, FAST_FUSION.N_max - 1, FAST_FUSION.N_max)
    assert out.mode == FUSED and out.selected == "fused" and out.halt_mask == 0
    assert out.fusion.state == "fused" and sorted(out.fusion.contributing_names) == ["marker", "slam"]
    # noise-free sources have equal (floor) variances: the fused TCP is their midpoint
    mid = fk(Q0)[:3, 3] + (MARKER_OFFSET + SLAM_OFFSET) / 2
    np.testing.assert_allclose(out.fused.T_base_tcp[:3, 3], mid, atol=1e-9)
    assert rotation_error(out.fused.T_base_tcp[:3, :3], fk(Q0)[:3, :3]) < 1e-9
    for v in range(4):
        assert out.fusion.weights[0][v] + out.fusion.weights[1][v] == pytest.approx(1.0)


def test_a_lost_source_leaves_its_single_source_mode_then_halt_then_fused_again():
    pipe = Pipeline(make_params(fusion=FAST_FUSION))
    assert run_ticks(pipe, 0, 60).mode == FUSED
    out = run_ticks(pipe, 60, 61, marker=False)
    assert out.mode == SLAM_ONLY and out.selected == "slam" and out.fusion.state == "single"
    out = run_ticks(pipe, 61, 62, marker=False, slam=False)
    assert out.mode == HALT and out.halt_mask == HALT_NO_VISUAL and not out.fused.available
    assert out.selected is None and not np.any(out.valves)
    # back: both rejoin after N_min ticks; meanwhile the preferred one passes through
    out = run_ticks(pipe, 62, 62 + FAST_FUSION.N_min - 1)
    assert out.mode == MARKER_ONLY and out.fusion.state == "warmup"
    out = run_ticks(pipe, 62 + FAST_FUSION.N_min - 1, 62 + FAST_FUSION.N_min)
    assert out.mode == FUSED


def test_the_fused_pose_moves_to_the_remaining_source_within_epsilon_steps():
    """P-IV eq. 8–11: sources 6 cm apart, ε = k_ε · ε_calib = 1 cm: on the loss of one the
    fused TCP glides to the other instead of jumping."""
    marker = SourceParams(**{**MARKER.__dict__, "epsilon_calib": 0.01})
    pipe = Pipeline(make_params(sources=(marker, SLAM), fusion=FAST_FUSION))
    global SLAM_OFFSET
    saved = SLAM_OFFSET
    SLAM_OFFSET = np.array([0.06, 0.0, 0.0])
    try:
        run_ticks(pipe, 0, 60)
        before = pipe.outputs.fused.T_base_tcp[:3, 3].copy()
        steps = []
        for k in range(60, 1000):
            out = run_ticks(pipe, k, k + 1, marker=False)
            steps.append(np.linalg.norm(out.fused.T_base_tcp[:3, 3] - before))
            before = out.fused.T_base_tcp[:3, 3].copy()
        assert max(steps) <= 0.01
        np.testing.assert_allclose(before, fk(Q0)[:3, 3] + SLAM_OFFSET, atol=1e-9)
    finally:
        SLAM_OFFSET = saved


def test_only_preferred_sources_are_fused():
    pipe = Pipeline(make_params(preferred=("slam",), fusion=FAST_FUSION))
    out = run_ticks(pipe, 0, 80)
    assert out.mode == SLAM_ONLY and pipe.fused_names == ("slam",)
    np.testing.assert_allclose(out.fused.T_base_tcp[:3, 3], fk(Q0)[:3, 3] + SLAM_OFFSET, atol=1e-9)


def test_joint_goto_pt1_follows_a_limited_trajectory_and_reaches_the_target():
    """law pt1: the joints follow a trajectory within max_speed (eq. 21 controller) to the target."""
    ctrl = ControllerParams(
        kp=4.0,
        max_command=0.9,
        deadband_compensation=0.0,
        goto_tolerance=0.001,
        law="pt1",
        time_constant_s=0.02,
        feedforward=2.0,
        rate_limit_per_s=20.0,
        max_speed=0.2,
        max_accel=0.4,
    )
    pipe = Pipeline(make_params(controller=ctrl))
    target = Q0 + np.array([0.3, 0.2, -0.25, 0.4, -0.3, 0.5])
    pipe.request_controller(JOINT_GOTO, target)
    q, t, dt = Q0.copy(), NOW, 2 * MS
    fastest = 0.0
    for _ in range(3000):  # 6 s
        out = pipe.step(good_inputs(q, now=t, age_ns=0), t)
        qd = 0.5 * out.valves  # an integrating plant: speed ∝ valve
        fastest = max(fastest, float(np.max(np.abs(qd))))
        q = q + qd * dt / 1e9
        t += dt
    assert np.all(np.abs(target - q) <= 0.001)
    assert fastest <= 0.2 * 1.15  # the trajectory's speed limit, plus the P correction's share
    assert out.controller == JOINT_GOTO and out.valves_enabled
