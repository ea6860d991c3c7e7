"""Does a calibration motion determine the robot-world-hand-eye extrinsics?

``A_i X = Z B_i`` fixes the rotations of X and Z only if the relative rotations of the
poses turn about at least two non-parallel axes (Shah 2013; with one axis, X and Z may
both turn about it freely), and the robust solver weighs orientation residuals by the
TCP's spread of positions, so the TCP must also translate.  The thesis's calibration
(docs/methods.md §6, P-III) matched point sets and needed neither; the full formulation that
removes its camera-offset limitation does.

Rotation spread: the rotation vectors ``φ_i = log(R̄ᵀ R_i)`` of each pose about the
chordal mean rotation R̄ (bi-invariant, so the robot and the sensor trajectory of one
motion give the same figures, ``R_B = R_Zᵀ R_A R_X``), stacked (N × 3), their singular
values divided by √N: the RMS rotation angle along each principal axis, largest first.
The second one is the rotation about a second, non-parallel axis.  Angles are unit-free
and translations are judged relative to the reach, so metres and millimetres give the
same verdict.  Pure computation: numpy/scipy only.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from core.calibration.trajectory import CalibrationInputError, DegenerateMotionError, PoseTrajectory

__all__ = ["check_motion", "rotation_spread_deg", "MIN_ROTATION_DEG", "MIN_SECOND_AXIS_DEG"]

#: Below this RMS rotation (about the main axis) the rotations of X and Z are noise.
MIN_ROTATION_DEG = 2.0
#: Below this RMS rotation about a second axis the problem has a one-parameter family of
#: solutions for practical purposes (0.2° is below the noise of a stereo VO orientation).
MIN_SECOND_AXIS_DEG = 0.2
#: Below this the second axis is present but weak: a warning, not an error.
WEAK_SECOND_AXIS_DEG = 2.0
WEAK_AXIS_RATIO = 0.1
#: The TCP's RMS distance from its centroid below this fraction of its mean distance from
#: the base origin is "no translation" (error) ...
MIN_TRANSLATION_RATIO = 1e-6
#: ... and below this, little translation (warning: the weighting length is short).
WEAK_TRANSLATION_RATIO = 0.01


def rotation_spread_deg(trajectory: PoseTrajectory) -> np.ndarray:
    """RMS rotation [deg] along the three principal axes of the rotation spread, largest first."""
    rot = Rotation.from_matrix(trajectory.rotations)
    phi = (rot.mean().inv() * rot).as_rotvec()
    s = np.linalg.svd(phi, compute_uv=False)
    return np.degrees(s / math.sqrt(len(phi)))


def _translation_ratio(trajectory: PoseTrajectory) -> tuple[float, float]:
    p = trajectory.positions
    centroid = p.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((p - centroid) ** 2, axis=1))))
    reach = float(np.mean(np.linalg.norm(p, axis=1)))
    return spread, reach


def check_motion(robot: PoseTrajectory, sensor: PoseTrajectory) -> list[str]:
    """Warnings about a weak calibration motion; :class:`DegenerateMotionError` when the
    motion cannot determine the extrinsics (too little rotation, rotation about one axis
    only, no translation of the TCP).  ``robot`` is ``T_base_tcp``, ``sensor``
    ``T_world_sensor``; they need not be paired."""
    for traj in (robot, sensor):
        if not isinstance(traj, PoseTrajectory):
            raise CalibrationInputError(f"check_motion: expected a PoseTrajectory, got {type(traj).__name__}")
        traj.require(3)
    warnings: list[str] = []
    main_axis_deg = []
    for traj in (robot, sensor):
        s = rotation_spread_deg(traj)
        main_axis_deg.append(s[0])
        if s[0] < MIN_ROTATION_DEG:
            raise DegenerateMotionError(
                f"too little rotation: {traj.name} turns {s[0]:.3f}° RMS about its mean orientation; at least "
                f"{MIN_ROTATION_DEG}° about two non-parallel axes are needed to determine the extrinsics"
            )
        if s[1] < MIN_SECOND_AXIS_DEG:
            raise DegenerateMotionError(
                f"rotation about one axis only: {traj.name} turns {s[0]:.2f}° RMS about its main axis but "
                f"{s[1]:.3f}° about any other (at least {MIN_SECOND_AXIS_DEG}° needed); the rotation of the "
                "extrinsics about that axis is undetermined. Move two non-parallel joints (e.g. slew and wrist)."
            )
        if s[1] < WEAK_SECOND_AXIS_DEG or s[1] < WEAK_AXIS_RATIO * s[0]:
            warnings.append(
                f"weak second rotation axis: {traj.name} turns {s[0]:.2f}° RMS about its main axis and only "
                f"{s[1]:.2f}° about a second one; the extrinsic rotation about the main axis is poorly determined"
            )
    rs, ss = main_axis_deg
    if not 0.8 <= ss / rs <= 1.25:
        warnings.append(
            f"the sensor turns {ss:.2f}° RMS and the robot {rs:.2f}°; one motion seen by both should give the "
            "same figure (different time spans, wrong files, or an orientation convention mixed up?)"
        )
    spread, reach = _translation_ratio(robot)
    if spread <= MIN_TRANSLATION_RATIO * max(reach, spread) or spread == 0.0:
        raise DegenerateMotionError(
            f"no translation: the {robot.name} TCP stays within {spread:.3g} (RMS, trajectory units) of one point; "
            "the calibration needs the TCP to move (the orientation residuals are weighted by its spread)"
        )
    if spread < WEAK_TRANSLATION_RATIO * reach:
        warnings.append(
            f"little translation: the {robot.name} TCP moves {spread:.3g} RMS at a reach of {reach:.3g} "
            f"(trajectory units, {100 * spread / reach:.2f} %); time offset and translations are weakly determined"
        )
    return warnings
