"""Camera / tracker to kinematic calibration (docs/methods.md §6, P-I, P-III) and a robust
robot-world-hand-eye solver.  Pure computation: trajectories in, extrinsics out."""

from core.calibration.trajectory import (
    CalibrationInputError,
    CalibrationResult,
    DegenerateMotionError,
    PoseTrajectory,
    require_paired,
)

__all__ = ["CalibrationInputError", "CalibrationResult", "DegenerateMotionError", "PoseTrajectory", "require_paired"]
