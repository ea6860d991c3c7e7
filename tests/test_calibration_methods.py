"""Trajectory-registration calibration (P-III: HMM, CPD, least squares; P-I/P-II: ICP).

The synthetic data are a crane boom's smooth sweep: metres of travel, rotations about
three non-parallel axes; the sensor sits on the TCP with a small mount rotation (the
model of every registration method: zero lever arm).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.calibration.alignment import coarse_frame_alignment, fit_rigid, pair_by_time
from core.calibration.cpd import calibrate_cpd
from core.calibration.hmm import calibrate_hmm, calibrate_mixture, orientation_unit_vectors
from core.calibration.icp import calibrate_icp
from core.calibration.lsq import calibrate_lsq
from core.calibration.trajectory import CalibrationInputError, DegenerateMotionError, PoseTrajectory

T_BASE_WORLD = np.eye(4)
T_BASE_WORLD[:3, :3] = Rotation.from_euler("xyz", [10, -20, 35], degrees=True).as_matrix()
T_BASE_WORLD[:3, 3] = [1.5, -0.7, 0.4]
T_TCP_SENSOR = np.eye(4)
T_TCP_SENSOR[:3, :3] = Rotation.from_euler("xyz", [3, -2, 4], degrees=True).as_matrix()

METHODS = {
    "lsq": calibrate_lsq,
    "hmm": calibrate_hmm,
    "hmm-time": lambda r, s, **kw: calibrate_hmm(r, s, correspondence=True, **kw),
    "cpd": calibrate_cpd,
    "icp": calibrate_icp,
}


def boom_sweep(n: int = 300, seed: int = 0, duration_s: float = 30.0):
    """T_base_tcp of a smooth random sweep: positions over ~±2 m, rotations up to ~±40°."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, duration_s, n)
    s = t / duration_s
    position = np.zeros((n, 3))
    rotvec = np.zeros((n, 3))
    for axis in range(3):
        for harmonic in range(1, 4):
            phase = 2 * np.pi * harmonic * s * rng.uniform(0.5, 1.5) + rng.uniform(0, 2 * np.pi)
            position[:, axis] += rng.uniform(0.3, 1.2) / harmonic * np.sin(phase)
            phase = 2 * np.pi * harmonic * s * rng.uniform(0.5, 1.5) + rng.uniform(0, 2 * np.pi)
            rotvec[:, axis] += rng.uniform(0.15, 0.5) / harmonic * np.sin(phase)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:, :3, 3] = position + [4.0, 1.0, 2.0]
    return t, T


def trajectories(n: int = 300, seed: int = 0):
    t, T_base_tcp = boom_sweep(n, seed)
    T_world_sensor = np.linalg.inv(T_BASE_WORLD) @ T_base_tcp @ T_TCP_SENSOR
    return PoseTrajectory(t, T_base_tcp, "robot"), PoseTrajectory(t, T_world_sensor, "sensor")


def corrupted(sensor: PoseTrajectory, seed: int, sigma_m=0.01, sigma_deg=0.5, outlier_fraction=0.03):
    """Gaussian noise on every pose, and VO-like jumps of 0.3–1 m on a few."""
    rng = np.random.default_rng(seed)
    T = sensor.T.copy()
    n = len(T)
    T[:, :3, 3] += rng.normal(0.0, sigma_m, (n, 3))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, np.radians(sigma_deg), (n, 3))).as_matrix() @ T[:, :3, :3]
    jumped = rng.choice(np.arange(1, n), int(round(outlier_fraction * n)), replace=False)
    direction = rng.normal(size=(len(jumped), 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    T[jumped, :3, 3] += direction * rng.uniform(0.3, 1.0, (len(jumped), 1))
    return PoseTrajectory(sensor.t, T, sensor.name)


def errors(result, scale: float = 1.0):
    position = np.linalg.norm(result.T_base_world[:3, 3] / scale - T_BASE_WORLD[:3, 3])
    rotation = Rotation.from_matrix(result.T_base_world[:3, :3].T @ T_BASE_WORLD[:3, :3]).magnitude()
    mount = Rotation.from_matrix(result.T_tcp_sensor[:3, :3].T @ T_TCP_SENSOR[:3, :3]).magnitude()
    return position, rotation, mount


@pytest.mark.parametrize("name", METHODS)
def test_noise_free_extrinsics_are_recovered(name):
    robot, sensor = trajectories()
    result = METHODS[name](robot, sensor)
    position, rotation, mount = errors(result)
    assert position < 1e-6 and rotation < 1e-6 and mount < 1e-6, (position, rotation, mount)
    assert np.allclose(result.T_tcp_sensor[:3, 3], 0.0)
    assert result.converged
    assert len(result.residual_position_m) == len(sensor)
    assert result.epsilon_calib < 1e-6
    assert np.max(result.residual_orientation_rad) < 1e-6


@pytest.mark.parametrize("name", ["hmm", "cpd"])
def test_correspondence_free_methods_take_trajectories_of_different_lengths(name):
    robot, sensor = trajectories()
    slower_sensor = sensor.sliced(slice(0, None, 3))  # a 3x slower camera, same clock
    result = METHODS[name](robot, slower_sensor)
    position, rotation, mount = errors(result)
    assert position < 1e-6 and rotation < 1e-6 and mount < 1e-6
    assert len(result.residual_position_m) == len(slower_sensor)


@pytest.mark.parametrize("name", ["hmm", "cpd", "icp"])
def test_registration_with_a_robot_log_that_starts_earlier_than_the_sensor(name):
    robot, sensor = trajectories()
    result = METHODS[name](robot, sensor.sliced(slice(40, None)))
    position, rotation, mount = errors(result)
    assert position < 1e-6 and rotation < 1e-6 and mount < 1e-6


def test_hmm_with_the_posterior_truncated_to_the_nearest_points(monkeypatch):
    correspondence = False  # the time-correspondence posterior is truncated by design
    import core.calibration.hmm as hmm

    robot, sensor = trajectories(seed=3)
    dense = calibrate_hmm(robot, corrupted(sensor, seed=3), correspondence=correspondence)
    monkeypatch.setattr(hmm, "DENSE_PAIR_LIMIT", 0)  # forces the k-nearest path from here on
    result = calibrate_hmm(robot, sensor, correspondence=correspondence)
    position, rotation, mount = errors(result)
    assert position < 1e-6 and rotation < 1e-6 and mount < 1e-6
    truncated = calibrate_hmm(robot, corrupted(sensor, seed=3), correspondence=correspondence)
    assert mapped_rmse(truncated, sensor) < 3e-3
    np.testing.assert_allclose(truncated.T_base_world, dense.T_base_world, atol=1e-3)


@pytest.mark.parametrize("name", METHODS)
def test_result_does_not_depend_on_the_length_unit(name):
    robot, sensor = trajectories(seed=1)
    sensor = corrupted(sensor, seed=1)
    in_metres = METHODS[name](robot, sensor)
    in_millimetres = METHODS[name](robot.scaled(1000.0), sensor.scaled(1000.0))
    np.testing.assert_allclose(in_millimetres.T_base_world[:3, 3] / 1000.0, in_metres.T_base_world[:3, 3], atol=1e-9)
    np.testing.assert_allclose(in_millimetres.T_base_world[:3, :3], in_metres.T_base_world[:3, :3], atol=1e-9)
    np.testing.assert_allclose(in_millimetres.T_tcp_sensor, in_metres.T_tcp_sensor, atol=1e-9)
    np.testing.assert_allclose(in_millimetres.residual_position_m / 1000.0, in_metres.residual_position_m, atol=1e-9)
    assert in_millimetres.iterations == in_metres.iterations


def _hmm_with(robot, sensor, h_weighting):
    return calibrate_mixture(
        robot,
        sensor,
        oriented=True,
        correspondence=False,
        outlier_weight=0.1,
        max_iterations=100,
        tol=1e-6,
        max_points=1000,
        progress=None,
        method="hmm",
        h_weighting=h_weighting,
    )


def test_printed_h_of_eq_12_depends_on_the_length_unit_and_the_likelihood_one_does_not():
    robot, sensor = trajectories(seed=2)
    sensor = corrupted(sensor, seed=2)
    printed_m = _hmm_with(robot, sensor, "printed")
    printed_mm = _hmm_with(robot.scaled(1000.0), sensor.scaled(1000.0), "printed")
    # H = Y'PX'ᵀ + ŶPX̂ᵀ weighs the orientation term a million times less in millimetres.
    shift = np.linalg.norm(printed_mm.T_base_world[:3, 3] / 1000.0 - printed_m.T_base_world[:3, 3])
    turn = Rotation.from_matrix(printed_m.T_base_world[:3, :3].T @ printed_mm.T_base_world[:3, :3]).magnitude()
    assert shift > 5e-3 and np.degrees(turn) > 0.3, (shift, np.degrees(turn))
    consistent_m = _hmm_with(robot, sensor, "likelihood")
    consistent_mm = _hmm_with(robot.scaled(1000.0), sensor.scaled(1000.0), "likelihood")
    np.testing.assert_allclose(consistent_mm.T_base_world[:3, 3] / 1000.0, consistent_m.T_base_world[:3, 3], atol=1e-9)


def mapped_rmse(result, clean: PoseTrajectory) -> float:
    """RMS distance, over the clean sensor trajectory, between its points mapped into base by
    the estimated and the true T_base_world: the calibration error where the data are."""
    T = result.T_base_world
    d = (clean.positions @ T[:3, :3].T + T[:3, 3]) - (clean.positions @ T_BASE_WORLD[:3, :3].T + T_BASE_WORLD[:3, 3])
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def test_hmm_resists_noise_and_outliers_that_hurt_least_squares():
    robot, clean = trajectories(seed=0)
    sensor = corrupted(clean, seed=0, sigma_m=0.01, sigma_deg=0.5, outlier_fraction=0.03)
    lsq = calibrate_lsq(robot, sensor)
    lsq_rmse, (_, lsq_rotation, _) = mapped_rmse(lsq, clean), errors(lsq)
    assert lsq_rmse > 5e-3 and np.degrees(lsq_rotation) > 0.3  # the jumps pull least squares off
    for correspondence in (False, True):
        result = calibrate_hmm(robot, sensor, correspondence=correspondence)
        rmse, (_, rotation, mount) = mapped_rmse(result, clean), errors(result)
        assert rmse < 0.3 * lsq_rmse and rotation < 0.3 * lsq_rotation, (
            correspondence,
            rmse,
            lsq_rmse,
            np.degrees(rotation),
            np.degrees(lsq_rotation),
        )
        assert rmse < 3e-3 and np.degrees(rotation) < 0.2 and np.degrees(mount) < 0.2
        # the jumped poses (3 %) are the ones the posterior gives to the outlier term
        assert result.extra["inlier_fraction"] == pytest.approx(0.97, abs=0.01)


def test_orientation_unit_vectors_follow_the_registration_rotation_whatever_the_mount():
    t, T_base_tcp = boom_sweep(100)
    R = Rotation.from_euler("zyx", [50, -10, 20], degrees=True).as_matrix()
    mount = Rotation.from_euler("xyz", [30, 40, -60], degrees=True).as_matrix()
    y_hat, y_valid = orientation_unit_vectors(T_base_tcp[:, :3, :3])
    x_hat, x_valid = orientation_unit_vectors(R @ T_base_tcp[:, :3, :3] @ mount)
    assert np.array_equal(x_valid, y_valid) and y_valid.sum() > 50 and not y_valid[0]
    np.testing.assert_allclose(x_hat[x_valid], y_hat[y_valid] @ R.T, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(x_hat[x_valid], axis=1), 1.0)
    # a sensor log that starts later: the robot's reference is its pose at that instant
    late_hat, late_valid = orientation_unit_vectors(R @ T_base_tcp[30:, :3, :3] @ mount)
    y_hat, y_valid = orientation_unit_vectors(T_base_tcp[:, :3, :3], reference=T_base_tcp[30, :3, :3])
    assert np.array_equal(late_valid, y_valid[30:])
    np.testing.assert_allclose(late_hat[late_valid], y_hat[30:][late_valid] @ R.T, atol=1e-9)


def test_coarse_frame_alignment_ties_the_first_sensor_pose_to_the_robot_pose():
    robot, sensor = trajectories(n=50)
    T_cfa = coarse_frame_alignment(robot, sensor, T_tcp_sensor_guess=T_TCP_SENSOR)
    np.testing.assert_allclose(T_cfa, T_BASE_WORLD, atol=1e-12)
    T_cfa_identity = coarse_frame_alignment(robot, sensor)
    np.testing.assert_allclose(T_cfa_identity @ sensor.T[0], robot.T[0], atol=1e-12)


def test_fit_rigid_recovers_a_transform_and_ignores_zero_weight_points():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(20, 3))
    R_true = Rotation.from_euler("xyz", [20, -50, 110], degrees=True).as_matrix()
    Q = P @ R_true.T + [1.0, 2.0, -3.0]
    Q[:4] += 5.0  # gross outliers, weighted out
    weights = np.ones(20)
    weights[:4] = 0.0
    R, t = fit_rigid(P, Q, weights)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, 2.0, -3.0], atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_fit_rigid_rejects_collinear_points():
    P = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    with pytest.raises(DegenerateMotionError, match="lie on a line"):
        fit_rigid(P, P + 1.0)


def test_pair_by_time_keeps_nearest_stamps_within_the_gap():
    robot = PoseTrajectory(np.arange(10) * 0.1, np.tile(np.eye(4), (10, 1, 1)), "robot")
    sensor = PoseTrajectory(np.array([0.02, 0.26, 0.5, 3.0]), np.tile(np.eye(4), (4, 1, 1)), "sensor")
    robot_index, sensor_index = pair_by_time(robot, sensor, max_gap_s=0.05)
    assert robot_index.tolist() == [0, 3, 5] and sensor_index.tolist() == [0, 1, 2]
    late = PoseTrajectory(np.array([5.0, 6.0]), np.tile(np.eye(4), (2, 1, 1)), "sensor")
    with pytest.raises(CalibrationInputError, match="same clock"):
        pair_by_time(robot, late, max_gap_s=0.05)


@pytest.mark.parametrize("name", METHODS)
def test_too_few_poses_are_refused_with_the_count(name):
    robot, sensor = trajectories(n=300)
    if name == "lsq":  # paired: equal lengths first, then the count
        robot = robot.sliced(slice(0, 2))
    short = "robot" if name == "lsq" else "sensor"
    with pytest.raises(CalibrationInputError, match=rf"{short}: 2 poses, at least \d+ are needed"):
        METHODS[name](robot, sensor.sliced(slice(0, 2)))


def test_nan_pose_is_refused_naming_the_pose():
    t, T = boom_sweep(20)
    T[7, 1, 3] = np.nan
    with pytest.raises(CalibrationInputError, match="pose 7 .* NaN"):
        PoseTrajectory(t, T, "sensor")


def test_non_monotonic_stamps_are_refused_naming_the_stamp():
    t, T = boom_sweep(20)
    t[5] = t[4]
    with pytest.raises(CalibrationInputError, match="increase strictly; stamp 5"):
        PoseTrajectory(t, T, "robot")


def test_least_squares_refuses_unequal_lengths():
    robot, sensor = trajectories(n=50)
    with pytest.raises(CalibrationInputError, match="robot has 50 poses and sensor has 49; they must be equal"):
        calibrate_lsq(robot, sensor.sliced(slice(0, 49)))


def test_collinear_motion_is_refused_as_degenerate():
    t = np.linspace(0, 10, 50)
    T = np.tile(np.eye(4), (50, 1, 1))
    T[:, :3, 3] = np.outer(t, [0.3, 0.1, 0.0])
    robot = PoseTrajectory(t, T, "robot")
    for method in (calibrate_lsq, calibrate_icp, calibrate_cpd):
        with pytest.raises(DegenerateMotionError):
            method(robot, PoseTrajectory(t, T.copy(), "sensor"))


def test_bad_parameters_are_refused():
    robot, sensor = trajectories(n=50)
    with pytest.raises(CalibrationInputError, match="outlier_weight must be in"):
        calibrate_hmm(robot, sensor, outlier_weight=1.5)
    with pytest.raises(CalibrationInputError, match="max_iterations must be at least 1"):
        calibrate_icp(robot, sensor, max_iterations=0)
    with pytest.raises(CalibrationInputError, match="max_gap_s must be a positive"):
        calibrate_lsq(robot, sensor, max_gap_s=-1.0)


@pytest.mark.parametrize("name", METHODS)
def test_progress_is_reported_from_zero_to_one(name):
    robot, sensor = trajectories(n=100)
    seen: list[tuple[float, str]] = []
    METHODS[name](robot, sensor, progress=lambda fraction, message: seen.append((fraction, message)))
    fractions = [f for f, _ in seen]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0 and fractions == sorted(fractions)
    assert all(isinstance(message, str) and message for _, message in seen)


def test_hmm_orientation_term_calibrates_a_telescoping_motion_that_position_methods_refuse():
    # The boom telescopes along a line while the wrist turns: positions leave the rotation
    # about that line undetermined, the orientation unit vectors (the FMM) fix it.
    t, T = boom_sweep(300, seed=0)
    T[:, :3, 3] = np.outer(2.5 * np.sin(np.pi * np.linspace(0, 1, 300)), [0.8, 0.6, 0.0]) + [4.0, 1.0, 2.0]
    robot = PoseTrajectory(t, T, "robot")
    clean = PoseTrajectory(t, np.linalg.inv(T_BASE_WORLD) @ T @ T_TCP_SENSOR, "sensor")
    sensor = corrupted(clean, seed=0, sigma_m=0.001, sigma_deg=0.1, outlier_fraction=0.0)
    for correspondence in (False, True):
        position, rotation, mount = errors(calibrate_hmm(robot, sensor, correspondence=correspondence))
        assert position < 0.01 and np.degrees(rotation) < 0.5 and np.degrees(mount) < 0.5
    for name in ("cpd", "lsq", "icp"):
        with pytest.raises(DegenerateMotionError, match="lie on a line"):
            METHODS[name](robot, sensor)


@pytest.mark.parametrize("name", ["hmm", "cpd", "icp"])
def test_a_camera_rolled_on_the_wrist_is_found_from_its_nominal_mount(name):
    # The default sim camera is rolled 90° about the TCP's z axis: the registrations refine
    # only locally, so the coarse alignment starts from the nominal mount (to within 3°).
    roll = np.eye(4)
    roll[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix() @ T_TCP_SENSOR[:3, :3]
    t, T_base_tcp = boom_sweep(300, seed=4)
    robot = PoseTrajectory(t, T_base_tcp, "robot")
    sensor = PoseTrajectory(t, np.linalg.inv(T_BASE_WORLD) @ T_base_tcp @ roll, "sensor")
    nominal = np.eye(4)
    nominal[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    method = {"hmm": calibrate_hmm, "cpd": calibrate_cpd, "icp": calibrate_icp}[name]
    result = method(robot, sensor, T_tcp_sensor_guess=nominal)
    assert np.linalg.norm(result.T_base_world[:3, 3] - T_BASE_WORLD[:3, 3]) < 1e-6
    mount_error = Rotation.from_matrix(result.T_tcp_sensor[:3, :3].T @ roll[:3, :3]).magnitude()
    assert mount_error < 1e-6
