"""Point-to-point ICP (Besl & McKay 1992) on the TCP position clouds, as P-I and P-II calibrated.

The coarse-aligned sensor positions (P-III §II-A, which P-I/P-II's initial guess amounts
to) are moved onto the robot's: each iteration pairs every sensor point with its nearest
robot point (``scipy.spatial.cKDTree``) and refits the rigid transform in closed form
(:func:`core.calibration.alignment.fit_rigid`).  ``T_base_world = T_icp · T_cfa``; the mount
rotation and residuals are those of every registration method (zero lever arm).

Stops when the mean squared pairing distance drops by less than ``tol`` relative to its
previous value (relative: unit independent), when it falls under 1e-24 of the squared
extent of the cloud (noise-free data matched exactly), or after ``max_iterations``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.calibration.alignment import (
    ProgressCallback,
    coarse_frame_alignment,
    finish_result,
    fit_rigid,
    make_transform,
    report,
    transform_positions,
)
from core.calibration.trajectory import CalibrationInputError, CalibrationResult, PoseTrajectory

MIN_POSES = 10
RESIDUAL_MAX_GAP_S = 0.05


def calibrate_icp(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    *,
    max_iterations: int = 50,
    tol: float = 1e-9,
    progress: ProgressCallback | None = None,
    T_tcp_sensor_guess: np.ndarray | None = None,
) -> CalibrationResult:
    """T_base_world by ICP of the sensor positions onto the robot's; T_tcp_sensor the mount rotation.

    ``T_tcp_sensor_guess``: the nominal mount for the coarse alignment (as for HMM)."""
    robot.require(MIN_POSES)
    sensor.require(MIN_POSES)
    if max_iterations < 1:
        raise CalibrationInputError(f"icp: max_iterations must be at least 1, got {max_iterations}")
    if not tol > 0:
        raise CalibrationInputError(f"icp: tol must be positive, got {tol}")
    report(progress, 0.0, "icp: coarse frame alignment")
    T_cfa = coarse_frame_alignment(robot, sensor, T_tcp_sensor_guess)
    X = transform_positions(T_cfa, sensor.positions)
    Y = robot.positions
    tree = cKDTree(Y)
    extent2 = float(np.sum((Y.max(axis=0) - Y.min(axis=0)) ** 2))
    T_icp = np.eye(4)
    previous = np.inf
    converged = False
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        moved = transform_positions(T_icp, X)
        distance, nearest = tree.query(moved)
        mse = float(np.mean(distance**2))
        R, t = fit_rigid(X, Y[nearest])
        T_icp = make_transform(R, t)
        report(progress, iteration / max_iterations, f"icp: iteration {iteration}, rms {np.sqrt(mse):.3g}")
        if mse <= 1e-24 * extent2 or (np.isfinite(previous) and previous - mse <= tol * previous):
            converged = True
            break
        previous = mse
    return_value = finish_result(
        "icp",
        robot,
        sensor,
        T_icp @ T_cfa,
        max_gap_s=RESIDUAL_MAX_GAP_S,
        iterations=iteration,
        converged=converged,
        extra={"T_cfa": T_cfa.tolist(), "rms_pairing_distance": float(np.sqrt(mse))},
    )
    report(progress, 1.0, f"icp: done after {iteration} iterations")
    return return_value
