"""core.calibration robust robot-world-hand-eye: closed form (against OpenCV), spline
interpolation, gravity deflection (against the plant), motion degeneracy, and the robust
solver's accuracy, unit invariance, outlier resistance, time offset and bending.

Synthetic data: the nominal HIAB033-like chain moves all six joints smoothly; the camera
sits 0.3 m off the TCP axis; the sensor sees ``T_world_sensor = Z⁻¹ · A(t − δ) · X``.
"""

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.calibration import CalibrationInputError, DegenerateMotionError, PoseTrajectory
from core.calibration.deflection import GravityDeflection
from core.calibration.degeneracy import check_motion
from core.calibration.handeye import solve_ax_zb
from core.calibration.interpolation import PoseInterpolant, SeriesInterpolant
from core.calibration.robust import calibrate_robust
from sim_drivers.plant import Plant, default_hiab033_params, hiab033_nominal_chain

CHAIN = hiab033_nominal_chain()
Q0 = np.array([0.0, 0.3, -0.8, 0.0, 0.5, 0.0])
AMPLITUDE = np.array([0.6, 0.25, 0.4, 0.5, 0.4, 0.6])
PERIOD_S = np.array([20.0, 12.5, 15.0, 10.0, 9.0, 7.5])
PHASE = np.array([0.0, 1.0, 2.0, 0.5, 1.5, 2.5])
DURATION_S = 30.0


def transform(rotvec, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = translation
    return T


X_TRUE = transform([0.1, -0.2, 0.3], [0.3, 0.05, 0.1])  # camera 0.3 m off the TCP axis
Z_TRUE = transform([0.2, -0.1, 1.2], [3.0, -1.0, 1.5])
BEND_TRUE = np.array([3.0e-3, 1.5e-3])  # c·W [rad/m]: ~3 cm droop at 3 m


def joint_positions(t, active=slice(None)) -> np.ndarray:
    amp = np.zeros(6)
    amp[active] = AMPLITUDE[active]
    return Q0 + amp * np.sin(2 * np.pi * np.asarray(t)[:, None] / PERIOD_S + PHASE)


def robot_stamps(n=300):
    return np.linspace(0.0, DURATION_S, n)


def sensor_stamps(n=200, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.6, DURATION_S - 0.6, n)
    return t + rng.uniform(-0.02, 0.02, n)


def make_data(*, delay=0.0, bend=None, active=slice(None), n_robot=300, n_sensor=200):
    """(robot, sensor, joints): rigid nominal kinematics at robot stamps, the sensor from the
    (bent, if ``bend``) true TCP at ``t_s − delay``."""
    t_r = robot_stamps(n_robot)
    q_r = joint_positions(t_r, active)
    robot = PoseTrajectory(t_r, CHAIN.forward(q_r), "robot")
    t_s = sensor_stamps(n_sensor)
    q_s = joint_positions(t_s - delay, active)
    A_true = CHAIN.forward(q_s) if bend is None else GravityDeflection(CHAIN).tcp_poses(q_s, bend)
    sensor = PoseTrajectory(t_s, np.linalg.inv(Z_TRUE) @ A_true @ X_TRUE, "camera")
    return robot, sensor, (t_r, q_r)


def add_noise(sensor: PoseTrajectory, pos_sigma, rot_sigma_deg, outlier_fraction=0.0, seed=1):
    rng = np.random.default_rng(seed)
    n = len(sensor)
    T = sensor.T.copy()
    noise = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, math.radians(rot_sigma_deg), (n, 3))).as_matrix()
    T = T @ noise
    T[:, :3, 3] += rng.normal(0, pos_sigma, (n, 3))
    bad = rng.choice(n, int(round(outlier_fraction * n)), replace=False)
    for i in bad:  # gross outliers: 0.3-0.6 m and 10-20° off (VO relocalisation jumps)
        direction = rng.normal(size=3)
        T[i, :3, 3] += rng.uniform(0.3, 0.6) * direction / np.linalg.norm(direction)
        axis = rng.normal(size=3)
        T[i, :3, :3] = (
            Rotation.from_rotvec(math.radians(rng.uniform(10, 20)) * axis / np.linalg.norm(axis)).as_matrix()
            @ T[i, :3, :3]
        )
    return PoseTrajectory(sensor.t, T, sensor.name)


def pose_error(T_est, T_true) -> tuple[float, float]:
    E = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec()))


def paired(delay=0.0, n=60, active=slice(None)):
    """A, B paired at the same instants (for the closed form)."""
    t = np.linspace(0, DURATION_S, n)
    A = CHAIN.forward(joint_positions(t, active))
    return A, np.linalg.inv(Z_TRUE) @ A @ X_TRUE


# ------------------------------------------------------------------------- closed form
def test_closed_form_recovers_extrinsics_exactly():
    A, B = paired()
    X, Z = solve_ax_zb(A, B)
    assert np.abs(X - X_TRUE).max() < 1e-9
    assert np.abs(Z - Z_TRUE).max() < 1e-9


@pytest.mark.parametrize("method", [cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI])
def test_closed_form_agrees_with_opencv(method):
    # OpenCV solves  T_cam_world · T_world_base = T_cam_gripper · T_gripper_base  and takes
    # world→cam (T_cam_world = B⁻¹) and base→gripper (T_gripper_base = A⁻¹); it returns
    # base→world (T_world_base = Z⁻¹) and gripper→cam (T_cam_gripper = X⁻¹).
    A, B = paired()
    Bi, Ai = np.linalg.inv(B), np.linalg.inv(A)
    R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
        list(Bi[:, :3, :3]), list(Bi[:, :3, 3:4]), list(Ai[:, :3, :3]), list(Ai[:, :3, 3:4]), method=method
    )
    Z_cv = np.linalg.inv(transform(Rotation.from_matrix(R_bw).as_rotvec(), t_bw.ravel()))
    X_cv = np.linalg.inv(transform(Rotation.from_matrix(R_gc).as_rotvec(), t_gc.ravel()))
    X, Z = solve_ax_zb(A, B)
    assert np.abs(X - X_cv).max() < 1e-6
    assert np.abs(Z - Z_cv).max() < 1e-6
    assert np.abs(Z_cv - Z_TRUE).max() < 1e-6
    # and the naive, uninverted reading is far off: the inversions are needed
    assert np.abs(transform(Rotation.from_matrix(R_bw).as_rotvec(), t_bw.ravel()) - Z_TRUE).max() > 0.1


def test_closed_form_rejects_bad_input():
    A, B = paired()
    with pytest.raises(CalibrationInputError, match="at least 3"):
        solve_ax_zb(A[:2], B[:2])
    with pytest.raises(CalibrationInputError, match=r"shape \(N, 4, 4\)"):
        solve_ax_zb(A[:, :3], B)
    with pytest.raises(CalibrationInputError, match="paired"):
        solve_ax_zb(A, B[:-1])
    A_nan = A.copy()
    A_nan[5, 0, 3] = np.nan
    with pytest.raises(CalibrationInputError, match=r"A\[5\]"):
        solve_ax_zb(A_nan, B)
    A1, B1 = paired(active=[0])  # slew only: one rotation axis
    with pytest.raises(DegenerateMotionError, match="two non-parallel axes"):
        solve_ax_zb(A1, B1)


# ------------------------------------------------------------------------- interpolation
def test_interpolant_is_smooth_accurate_and_refuses_extrapolation():
    robot, _, _ = make_data()
    interp = PoseInterpolant(robot)
    t = np.linspace(1.0, 29.0, 57)
    truth = CHAIN.forward(joint_positions(t))
    assert np.abs(interp.poses(t) - truth).max() < 1e-5
    v, w_body = interp.velocities(t)
    h = 1e-5
    dT = (interp.poses(t + h) - interp.poses(t - h)) / (2 * h)
    R = interp.poses(t)[:, :3, :3]
    W = np.einsum("nji,njk->nik", R, dT[:, :3, :3])  # Rᵀ Ṙ = [ω_body]×
    assert np.abs(np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], 1) - w_body).max() < 1e-6
    assert np.abs(dT[:, :3, 3] - v).max() < 1e-6
    with pytest.raises(CalibrationInputError, match="extrapolation is refused"):
        interp.poses([DURATION_S + 0.01])
    with pytest.raises(CalibrationInputError, match="at least 4"):
        PoseInterpolant(robot.sliced(slice(0, 3)))
    with pytest.raises(CalibrationInputError, match="NaN"):
        SeriesInterpolant([0, 1, 2, np.nan], np.zeros((4, 2)))


# ------------------------------------------------------------------------- deflection
def test_deflection_matches_the_simulated_plant():
    plant = Plant(default_hiab033_params())
    b = plant.params.bending
    model = GravityDeflection(plant.true_chain, b.lift_joint, b.tilt_joint)
    params = np.array([b.compliance_lift, b.compliance_tilt]) * 9.81 * (0.5 * b.boom_mass_kg + b.payload_kg)
    q = joint_positions(np.linspace(0, DURATION_S, 7))
    ours = model.tcp_poses(q, params)
    for i, qi in enumerate(q):
        plant.q_link = qi.copy()
        plant._T_tcp = None  # the plant caches its pose per step; q was set by hand
        assert np.abs(plant.T_base_tcp() - ours[i]).max() < 1e-12
    droop = np.linalg.norm(ours[:, :3, 3] - model.rigid_poses(q)[:, :3, 3], axis=1)
    assert droop.max() > 0.01  # centimetres at reach: the model does something
    assert model.n_params == 2
    with pytest.raises(ValueError, match="not revolute|not a joint index"):
        GravityDeflection(CHAIN, lift_joint=7)
    with pytest.raises(ValueError, match="params must be 2 finite"):
        model.tcp_poses(q, [np.nan, 0.0])


# ------------------------------------------------------------------------- degeneracy
def test_one_axis_rotation_is_degenerate():
    robot, sensor, _ = make_data(active=[0])  # slew only
    with pytest.raises(DegenerateMotionError, match="rotation about one axis only"):
        check_motion(robot, sensor)
    with pytest.raises(DegenerateMotionError, match="rotation about one axis only"):
        calibrate_robust(robot, sensor)


def test_pure_translation_is_degenerate():
    t = np.linspace(0, 10, 50)
    T = np.broadcast_to(np.eye(4), (50, 4, 4)).copy()
    T[:, :3, 3] = np.stack([np.sin(t), np.cos(t), 0.1 * t], 1)
    traj = PoseTrajectory(t, T, "robot")
    with pytest.raises(DegenerateMotionError, match="too little rotation"):
        check_motion(traj, PoseTrajectory(t, T, "camera"))


def test_rotation_without_translation_is_degenerate():
    t = np.linspace(0, 10, 50)
    T = np.broadcast_to(np.eye(4), (50, 4, 4)).copy()
    T[:, :3, :3] = Rotation.from_rotvec(np.stack([0.3 * np.sin(t), 0.3 * np.cos(t), 0 * t], 1)).as_matrix()
    T[:, :3, 3] = (2.0, 1.0, 0.5)
    with pytest.raises(DegenerateMotionError, match="no translation"):
        check_motion(PoseTrajectory(t, T, "robot"), PoseTrajectory(t, T, "camera"))


def test_weak_second_axis_warns_and_scale_does_not_change_the_verdict():
    # slew plus a little last-wrist motion (0.57° amplitude): solvable, but warned about
    t = robot_stamps()
    q = np.tile(Q0, (len(t), 1))
    q[:, 0] += 0.6 * np.sin(2 * np.pi * t / 20.0)
    q[:, 5] += 0.01 * np.sin(2 * np.pi * t / 7.0)
    robot = PoseTrajectory(t, CHAIN.forward(q), "robot")
    sensor = PoseTrajectory(t, np.linalg.inv(Z_TRUE) @ robot.T @ X_TRUE, "camera")
    warnings = check_motion(robot, sensor)
    assert any("weak second rotation axis" in w for w in warnings)
    in_mm = check_motion(robot.scaled(1000.0), sensor.scaled(1000.0))
    assert [w.split(":")[0] for w in in_mm] == [w.split(":")[0] for w in warnings]


# ------------------------------------------------------------------------- robust solver
def test_noise_free_extrinsics_recovered():
    robot, sensor, _ = make_data()
    stages = []
    result = calibrate_robust(robot, sensor, progress=lambda f, m: stages.append((f, m)))
    dp, dr = pose_error(result.T_tcp_sensor, X_TRUE)
    assert dp < 1e-6 and dr < 1e-6
    dp, dr = pose_error(result.T_base_world, Z_TRUE)
    assert dp < 1e-6 and dr < 1e-6
    assert result.residual_stats()["position_max_m"] < 1e-6
    assert len(result.residual_position_m) == len(sensor)
    assert [f for f, _ in stages] == sorted(f for f, _ in stages) and stages[-1][0] == 1.0


def test_noise_free_time_offset_recovered():
    robot, sensor, _ = make_data(delay=0.040)
    result = calibrate_robust(robot, sensor, estimate_delay=True, max_delay_s=0.5)
    assert abs(result.time_offset_s - 0.040) < 1e-6
    dp, dr = pose_error(result.T_tcp_sensor, X_TRUE)
    assert dp < 1e-6 and dr < 1e-6
    dp, dr = pose_error(result.T_base_world, Z_TRUE)
    assert dp < 1e-6 and dr < 1e-6
    # without estimating it, a 40 ms offset biases the extrinsics
    biased = calibrate_robust(robot, sensor)
    assert pose_error(biased.T_tcp_sensor, X_TRUE)[0] > 1e-3


def test_metres_and_millimetres_give_the_same_result():
    robot, sensor, _ = make_data(delay=0.02)
    sensor = add_noise(sensor, 0.01, 0.5, outlier_fraction=0.03)
    m = calibrate_robust(robot, sensor, estimate_delay=True)
    mm = calibrate_robust(robot.scaled(1000.0), sensor.scaled(1000.0), estimate_delay=True)
    for T_m, T_mm in ((m.T_tcp_sensor, mm.T_tcp_sensor), (m.T_base_world, mm.T_base_world)):
        assert np.abs(T_mm[:3, :3] - T_m[:3, :3]).max() < 1e-8
        assert np.abs(T_mm[:3, 3] / 1000.0 - T_m[:3, 3]).max() < 1e-8
    assert abs(m.time_offset_s - mm.time_offset_s) < 1e-8
    assert np.allclose(mm.residual_position_m / 1000.0, m.residual_position_m, atol=1e-9)
    assert np.allclose(np.array(mm.uncertainty["X_position_m"]) / 1000.0, m.uncertainty["X_position_m"], rtol=1e-5)
    assert np.allclose(mm.uncertainty["X_rotation_deg"], m.uncertainty["X_rotation_deg"], rtol=1e-5)


def test_cauchy_beats_linear_with_outliers_and_uncertainty_covers_the_error():
    robot, sensor, _ = make_data()
    sensor = add_noise(sensor, 0.01, 0.5, outlier_fraction=0.03)
    cauchy = calibrate_robust(robot, sensor, loss="cauchy")
    linear = calibrate_robust(robot, sensor, loss="linear")
    err_c = pose_error(cauchy.T_tcp_sensor, X_TRUE)
    err_l = pose_error(linear.T_tcp_sensor, X_TRUE)
    assert err_c[0] < 0.5 * err_l[0]
    huber = calibrate_robust(robot, sensor, loss="huber")
    assert pose_error(huber.T_tcp_sensor, X_TRUE)[0] < 0.5 * err_l[0]
    assert err_c[0] < 0.01 and math.degrees(err_c[1]) < 0.5
    assert abs(cauchy.extra["outlier_poses"] - round(0.03 * len(sensor))) <= 2  # the 6 gross outliers found
    # per axis, |error| < 4σ (X: position in the TCP frame, rotation about the sensor axes)
    X = cauchy.T_tcp_sensor
    rot_err_deg = np.degrees(Rotation.from_matrix(X_TRUE[:3, :3].T @ X[:3, :3]).as_rotvec())
    assert np.all(np.abs(X[:3, 3] - X_TRUE[:3, 3]) < 4 * np.array(cauchy.uncertainty["X_position_m"]))
    assert np.all(np.abs(rot_err_deg) < 4 * np.array(cauchy.uncertainty["X_rotation_deg"]))
    Z = cauchy.T_base_world
    rot_err_deg = np.degrees(Rotation.from_matrix(Z[:3, :3] @ Z_TRUE[:3, :3].T).as_rotvec())
    assert np.all(np.abs(Z[:3, 3] - Z_TRUE[:3, 3]) < 4 * np.array(cauchy.uncertainty["Z_position_m"]))
    assert np.all(np.abs(rot_err_deg) < 4 * np.array(cauchy.uncertainty["Z_rotation_deg"]))
    # and the σ are not vacuous: below the noise of one pose
    assert max(cauchy.uncertainty["X_position_m"]) < 0.01
    # epsilon_calib (the transition smoothing's bound) is the largest residual of the inliers,
    # not of the rejected outliers
    assert cauchy.n_outliers == cauchy.extra["outlier_poses"]
    assert cauchy.epsilon_calib < 0.1 < float(np.max(cauchy.residual_position_m))


def test_deflection_is_recovered_and_ignoring_it_biases_the_extrinsics():
    robot, sensor, joints = make_data(bend=BEND_TRUE, delay=0.03)
    model = GravityDeflection(CHAIN)
    bent = calibrate_robust(robot, sensor, estimate_delay=True, deflection=model, joints=joints)
    assert np.allclose([bent.deflection["lift"], bent.deflection["tilt"]], BEND_TRUE, rtol=1e-4, atol=1e-8)
    assert pose_error(bent.T_tcp_sensor, X_TRUE)[0] < 1e-5
    assert pose_error(bent.T_base_world, Z_TRUE)[0] < 1e-5
    assert abs(bent.time_offset_s - 0.03) < 1e-5
    assert len(bent.uncertainty["deflection"]) == 2
    rigid = calibrate_robust(robot, sensor, estimate_delay=True)
    assert pose_error(rigid.T_tcp_sensor, X_TRUE)[0] > 100 * pose_error(bent.T_tcp_sensor, X_TRUE)[0]
    assert rigid.residual_stats()["position_rmse_m"] > 1e-3


def test_noisy_delay_and_bending_lie_within_their_uncertainty():
    robot, sensor, joints = make_data(delay=0.02, bend=BEND_TRUE)
    sensor = add_noise(sensor, 0.01, 0.5, outlier_fraction=0.03)
    result = calibrate_robust(robot, sensor, estimate_delay=True, deflection=GravityDeflection(CHAIN), joints=joints)
    sigma_delay = result.uncertainty["time_offset_s"][0]
    assert 0 < sigma_delay < 0.01
    assert abs(result.time_offset_s - 0.02) < 4 * sigma_delay
    bend = np.array([result.deflection["lift"], result.deflection["tilt"]])
    assert np.all(np.abs(bend - BEND_TRUE) < 4 * np.array(result.uncertainty["deflection"]))
    assert result.uncertainty["deflection"][0] < 0.5 * BEND_TRUE[0]  # the lift bending is resolved


def test_sensor_poses_outside_the_robot_span_are_dropped_and_counted():
    robot, sensor, _ = make_data()
    short = robot.sliced(slice(0, 200))  # robot stops at 20 s, the sensor goes on to 29.4 s
    result = calibrate_robust(short, sensor)
    n_inside = int(np.sum(sensor.t <= short.t[-1]))
    assert result.extra["n_dropped"] == len(sensor) - n_inside > 0
    assert len(result.residual_position_m) == n_inside
    assert any("were dropped" in w for w in result.warnings)
    assert pose_error(result.T_tcp_sensor, X_TRUE)[0] < 1e-6


@pytest.mark.parametrize("estimate_delay", [False, True])
@pytest.mark.parametrize("bending", [False, True])
def test_analytic_jacobian_matches_finite_differences(estimate_delay, bending):
    from core.calibration.robust import _Problem  # the solver's inner problem: its Jacobian is hand-derived

    robot, sensor, joints = make_data(bend=BEND_TRUE, delay=0.03, n_sensor=40)
    inside = (sensor.t > 1.0) & (sensor.t < DURATION_S - 1.0)
    problem = _Problem(
        sensor.t[inside],
        sensor.T[inside],
        PoseInterpolant(robot),
        1.3,
        estimate_delay,
        GravityDeflection(CHAIN) if bending else None,
        SeriesInterpolant(*joints) if bending else None,
    )
    X0 = X_TRUE @ transform([0.02, 0.01, -0.03], [0.01, 0.02, 0.0])
    x = np.random.default_rng(3).normal(0, 0.05, problem.n)  # away from zero: J_r, J_l ≠ I
    if estimate_delay:
        x[12] = 0.02
    J = problem.jacobian(x, X0, Z_TRUE)
    h = 1e-6
    J_fd = np.stack(
        [
            (problem.residuals(x + h * e, X0, Z_TRUE) - problem.residuals(x - h * e, X0, Z_TRUE)) / (2 * h)
            for e in np.eye(problem.n)
        ],
        axis=1,
    )
    # the δ column with bending takes D's rate from a forward difference: looser there
    tol = np.full(problem.n, 1e-7)
    if estimate_delay and bending:
        tol[12] = 1e-5
    assert np.all(np.abs(J - J_fd).max(axis=0) < tol)
    assert np.abs(J).max() > 0.1


def test_bad_inputs_give_clear_errors():
    robot, sensor, joints = make_data()
    with pytest.raises(CalibrationInputError, match="no time overlap"):
        late = PoseTrajectory(sensor.t + 100.0, sensor.T, "camera")
        calibrate_robust(robot, late)
    with pytest.raises(CalibrationInputError, match="too few time pairs"):
        calibrate_robust(robot, PoseTrajectory(sensor.t + DURATION_S - 1.5, sensor.T, "camera"))
    with pytest.raises(CalibrationInputError, match="at least"):
        calibrate_robust(robot.sliced(slice(0, 2)), sensor)
    with pytest.raises(CalibrationInputError, match="NaN"):
        T = sensor.T.copy()
        T[3, 1, 1] = np.nan
        calibrate_robust(robot, PoseTrajectory(sensor.t, T, "camera"))
    with pytest.raises(CalibrationInputError, match="loss must be one of"):
        calibrate_robust(robot, sensor, loss="l2")
    with pytest.raises(CalibrationInputError, match="needs joints"):
        calibrate_robust(robot, sensor, deflection=GravityDeflection(CHAIN))
    with pytest.raises(CalibrationInputError, match=r"shape \(M, 6\)"):
        calibrate_robust(robot, sensor, deflection=GravityDeflection(CHAIN), joints=(joints[0], joints[1][:, :5]))
