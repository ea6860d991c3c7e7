"""One entry to every calibration method (docs/methods.md §6), for the ``calibrate`` command
and the live ``cmd/calibration/*`` service alike.

The solvers are imported inside :func:`run_calibration`, lazily, so that a process that
never calibrates never loads them.  Option errors name the option by its parameter name
(``estimate_delay``) and carry it as data; each front end words it in its own terms (a
command-line flag, a Zenoh payload field).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from core.calibration.deflection import GravityDeflection
from core.calibration.trajectory import CalibrationResult, PoseTrajectory

METHODS = ("robust", "hmm", "cpd", "lsq", "icp")


class CalibrationOptionError(ValueError):
    """An option the chosen method cannot honour.  ``option`` is the parameter's name
    (``method``, ``estimate_delay``, ``deflection``, ``correspondence``), ``needs`` what it
    requires, ``method`` the method asked for."""

    def __init__(self, option: str, needs: str, method: str, why: str) -> None:
        self.option, self.needs, self.method, self.why = option, needs, method, why
        super().__init__(f"{option} {needs} ({why})")


def check_options(
    method: str, *, estimate_delay: bool = False, deflection: bool = False, correspondence: bool = False
) -> None:
    """Raise :class:`CalibrationOptionError` for the first option ``method`` cannot honour."""
    if method not in METHODS:
        raise CalibrationOptionError("method", f"must be one of {', '.join(METHODS)}", method, f"got {method!r}")
    if estimate_delay and method != "robust":
        raise CalibrationOptionError(
            "estimate_delay", "needs method robust", method, f"method {method!r} has no delay term"
        )
    if deflection and method != "robust":
        raise CalibrationOptionError(
            "deflection", "needs method robust", method, f"method {method!r} has no deflection model"
        )
    if correspondence and method not in ("hmm", "cpd"):
        raise CalibrationOptionError("correspondence", "applies to method hmm or cpd", method, f"not to {method!r}")


def run_calibration(
    method: str,
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    *,
    estimate_delay: bool = False,
    deflection: GravityDeflection | None = None,
    joints: tuple[np.ndarray, np.ndarray] | None = None,
    correspondence: bool = False,
    progress: Callable[..., None] | None = None,
    mount_guess: np.ndarray | None = None,
) -> CalibrationResult:
    """Solve ``T_base_tcp(t) · T_tcp_sensor = T_base_world · T_world_sensor(t + δ)`` with
    ``method`` (one of :data:`METHODS`).  ``mount_guess``: the nominal ``T_tcp_sensor`` the
    registration methods (hmm, cpd, icp) start their coarse alignment from."""
    check_options(
        method, estimate_delay=estimate_delay, deflection=deflection is not None, correspondence=correspondence
    )
    if method == "robust":
        from core.calibration.robust import calibrate_robust

        return calibrate_robust(
            robot, sensor, estimate_delay=estimate_delay, deflection=deflection, joints=joints, progress=progress
        )
    if method == "hmm":
        from core.calibration.hmm import calibrate_hmm

        return calibrate_hmm(
            robot, sensor, correspondence=correspondence, progress=progress, T_tcp_sensor_guess=mount_guess
        )
    if method == "cpd":
        from core.calibration.cpd import calibrate_cpd

        return calibrate_cpd(
            robot, sensor, correspondence=correspondence, progress=progress, T_tcp_sensor_guess=mount_guess
        )
    if method == "lsq":
        from core.calibration.lsq import calibrate_lsq

        robot, sensor = robot_at_sensor_stamps(robot, sensor)
        return calibrate_lsq(robot, sensor, progress=progress)
    from core.calibration.icp import calibrate_icp

    return calibrate_icp(robot, sensor, progress=progress, T_tcp_sensor_guess=mount_guess)


def robot_at_sensor_stamps(robot: PoseTrajectory, sensor: PoseTrajectory) -> tuple[PoseTrajectory, PoseTrajectory]:
    """One robot pose per sensor pose (the paired least squares needs them): the robot
    trajectory interpolated at the sensor stamps inside its span, and those sensor poses."""
    from core.calibration.interpolation import PoseInterpolant, overlap_mask

    if len(robot) == len(sensor) and np.array_equal(robot.t, sensor.t):
        return robot, sensor
    inside = overlap_mask(sensor.t, (float(robot.t[0]), float(robot.t[-1])))
    sensor = sensor.sliced(inside)
    T = PoseInterpolant(robot).poses(sensor.t) if len(sensor) else np.zeros((0, 4, 4))
    return PoseTrajectory(sensor.t.copy(), T, robot.name), sensor


def motion_warnings(robot: PoseTrajectory, sensor: PoseTrajectory) -> list[str]:
    """What the motion does not excite (docs/methods.md §6): each a sentence for the user."""
    from core.calibration.degeneracy import check_motion

    return list(check_motion(robot, sensor))
