"""Paired least-squares calibration, P-III's baseline [10] (Arun et al. / Umeyama).

Each sensor pose is paired with the robot pose nearest in time; the rigid transform
``T_base_world`` minimising ``Σ ‖p_tcp,i − T_base_world · p_sensor,i‖²`` is the closed-form
fit of :func:`core.calibration.alignment.fit_rigid` (no iterations, no initial guess, so
the coarse frame alignment of P-III §II-A is not needed here).  The mount rotation is the
chordal mean of ``R_tcpᵀ R_base_world R_sensor`` (P-III eq. 18 on SO(3)); zero lever arm,
as in P-III.  Every pair counts alike, which is why outliers hurt it (P-III Tables III–V).
"""

from __future__ import annotations

from core.calibration.alignment import ProgressCallback, finish_result, fit_rigid, make_transform, pair_by_time, report
from core.calibration.trajectory import CalibrationInputError, CalibrationResult, PoseTrajectory, require_paired

MIN_POSES = 3


def calibrate_lsq(
    robot: PoseTrajectory, sensor: PoseTrajectory, *, max_gap_s: float = 0.05, progress: ProgressCallback | None = None
) -> CalibrationResult:
    """``robot``: T_base_tcp; ``sensor``: T_world_sensor, one pose per robot pose (equal lengths).

    Poses are paired by nearest stamp within ``max_gap_s``; at least 3 pairs are needed.
    """
    require_paired(robot, sensor, MIN_POSES)
    report(progress, 0.0, "least squares: pairing poses by time")
    robot_index, sensor_index = pair_by_time(robot, sensor, max_gap_s)
    if len(robot_index) < MIN_POSES:
        raise CalibrationInputError(
            f"least squares: only {len(robot_index)} poses pair within {max_gap_s} s, at least {MIN_POSES} are needed"
        )
    R, t = fit_rigid(sensor.positions[sensor_index], robot.positions[robot_index])
    result = finish_result(
        "lsq", robot, sensor, make_transform(R, t), max_gap_s=max_gap_s, iterations=1, converged=True
    )
    report(progress, 1.0, "least squares: done")
    return result
