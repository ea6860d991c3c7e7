"""What every trajectory-registration method shares (docs/methods.md §6, P-III §II-A).

- :func:`coarse_frame_alignment`: P-III §II-A, the first sensor pose tied to the robot's
  pose at the same instant, so that fine matching starts near the right optimum.
- :func:`fit_rigid`: the closed-form weighted rigid fit of Arun et al. / Umeyama (no
  scale), the M-step of every method here and P-III's least-squares baseline.
- :func:`pair_by_time`: nearest-stamp pairing of the two trajectories.
- :func:`mount_rotation`, :func:`pose_residuals`, :func:`finish_result`: the sensor's
  mount rotation once ``T_base_world`` is known, the per-pose residuals of the model
  ``T_base_tcp(t) · T_tcp_sensor = T_base_world · T_world_sensor(t)``, and the
  :class:`CalibrationResult` every method returns.

The registration methods assume, as P-III does, that the sensor sits on the TCP (zero
lever arm); ``T_tcp_sensor`` is then the mount rotation alone, with zero translation: a
lever arm is not observable from registered position clouds (it is absorbed into
``T_base_world`` and the residuals), the robust AX = ZB solver estimates it.

Lengths are in whatever unit the trajectories use (metres, or millimetres after
``scaled(1000)``); every method here is invariant to that choice.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from core.calibration.trajectory import CalibrationInputError, CalibrationResult, DegenerateMotionError, PoseTrajectory

ProgressCallback = Callable[[float, str], None]

# Singular-value ratio under which the positions lie on a line: the rotation about that
# line is then not determined by positions (relative, so it holds in any length unit).
_COLLINEAR_RATIO = 1e-9


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    R = T[:3, :3]
    return make_transform(R.T, -R.T @ T[:3, 3])


def _points(name: str, P: npt.ArrayLike) -> npt.NDArray[np.float64]:
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise CalibrationInputError(f"{name}: expected an (N, 3) array of points, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(P), axis=1))[0])
        raise CalibrationInputError(f"{name}: point {bad} has NaN or infinite coordinates")
    return P


def fit_rigid(
    P: npt.ArrayLike, Q: npt.ArrayLike, weights: npt.ArrayLike | None = None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(R, t)`` minimising ``Σ w_i ‖Q_i − (R P_i + t)‖²`` (Arun et al. 1987, Umeyama 1991, no scale).

    P, Q: (N, 3) corresponding points, N ≥ 3; weights: (N,) non-negative, default all 1.
    Raises :class:`DegenerateMotionError` if the weighted points lie on a line.
    """
    P = _points("fit_rigid P", P)
    Q = _points("fit_rigid Q", Q)
    if len(P) != len(Q):
        raise CalibrationInputError(f"fit_rigid: {len(P)} points in P but {len(Q)} in Q; they must correspond")
    if len(P) < 3:
        raise CalibrationInputError(f"fit_rigid: {len(P)} point pairs, at least 3 are needed")
    if weights is None:
        w = np.ones(len(P))
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (len(P),):
            raise CalibrationInputError(f"fit_rigid: weights must have shape ({len(P)},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise CalibrationInputError("fit_rigid: weights must be finite and non-negative")
        if w.sum() <= 0:
            raise CalibrationInputError("fit_rigid: all weights are zero")
    w = w / w.sum()
    mu_p = w @ P
    mu_q = w @ Q
    H = (P - mu_p).T @ ((Q - mu_q) * w[:, None])
    R = rotation_from_cross_covariance(H)
    return R, mu_q - R @ mu_p


def rotation_from_cross_covariance(H: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The rotation R maximising tr(R H) (P-III eq. 9): ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ``, H = U S Vᵀ."""
    if not np.all(np.isfinite(H)):
        raise CalibrationInputError("cross-covariance has NaN or infinite entries")
    U, S, Vt = np.linalg.svd(H)
    if S[0] <= 0 or S[1] <= _COLLINEAR_RATIO * S[0]:
        raise DegenerateMotionError(
            "the positions lie on a line (or a point): the rotation about that line is undetermined; "
            "move the manipulator along a curve that spans at least a plane"
        )
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R: npt.NDArray[np.float64] = Vt.T @ D @ U.T  # svd's U, Vt are typed dtype[Any]
    return R


def pair_by_time(robot: PoseTrajectory, sensor: PoseTrajectory, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(robot_index, sensor_index)``: each sensor pose with the robot pose nearest in time, if
    within ``max_gap_s``.  Several sensor poses may share a robot pose when the sensor is faster."""
    if not np.isfinite(max_gap_s) or max_gap_s <= 0:
        raise CalibrationInputError(f"max_gap_s must be a positive number of seconds, got {max_gap_s}")
    robot.require(1)
    sensor.require(1)
    right = np.clip(np.searchsorted(robot.t, sensor.t), 1, max(len(robot) - 1, 1))
    left = right - 1
    if len(robot) == 1:
        nearest = np.zeros(len(sensor), dtype=int)
    else:
        nearest = np.where(np.abs(robot.t[left] - sensor.t) <= np.abs(robot.t[right] - sensor.t), left, right)
    keep = np.abs(robot.t[nearest] - sensor.t) <= max_gap_s
    if not np.any(keep):
        raise CalibrationInputError(
            f"no {sensor.name} pose lies within {max_gap_s} s of a {robot.name} pose "
            f"({sensor.name} spans {sensor.t[0]:.3f}–{sensor.t[-1]:.3f} s, "
            f"{robot.name} {robot.t[0]:.3f}–{robot.t[-1]:.3f} s): are both on the same clock?"
        )
    return nearest[keep], np.flatnonzero(keep)


def coarse_frame_alignment(
    robot: PoseTrajectory, sensor: PoseTrajectory, T_tcp_sensor_guess: np.ndarray | None = None
) -> np.ndarray:
    """``T_cfa`` (P-III §II-A, eq. 17): ties the first sensor pose to the robot pose nearest in time.

    ``T_cfa = T_base_tcp(t0) · T_tcp_sensor_guess · T_world_sensor(t0)⁻¹`` maps the sensor's
    world into (roughly) the base frame; it is exact when the guess of the mount is (the
    default is identity: sensor axes along the TCP axes, zero lever arm) and the first
    sensor pose is good: a tracking glitch there starts fine matching far off.
    """
    robot.require(1)
    sensor.require(1)
    guess = np.eye(4) if T_tcp_sensor_guess is None else np.asarray(T_tcp_sensor_guess, float)
    if guess.shape != (4, 4) or not np.all(np.isfinite(guess)):
        raise CalibrationInputError(f"T_tcp_sensor_guess must be a finite 4x4 transform, got shape {guess.shape}")
    i0 = int(np.argmin(np.abs(robot.t - sensor.t[0])))
    T_cfa: npt.NDArray[np.float64] = robot.T[i0] @ guess @ invert_transform(sensor.T[0])
    return T_cfa


def transform_positions(T: npt.NDArray[np.float64], P: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return P @ T[:3, :3].T + T[:3, 3]


def mount_rotation(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    T_base_world: np.ndarray,
    robot_index: np.ndarray,
    sensor_index: np.ndarray,
    weights: npt.ArrayLike | None = None,
) -> npt.NDArray[np.float64]:
    """R_tcp_sensor = mean_i R_base_tcp,iᵀ · R_base_world · R_world_sensor,i (the chordal L2 mean).

    This is P-III eq. 18 on SO(3): eq. 18 shifts every calibrated Euler angle by the
    difference of final values so the calibrated orientation ends where the encoder's
    does, which is a constant rotation right-multiplied onto the sensor's, i.e. the mount
    rotation.  We average it over all time-paired poses instead of taking the final pose
    alone, so that one noisy pose does not set it.
    """
    R = np.einsum("nji,jk,nkl->nil", robot.rotations[robot_index], T_base_world[:3, :3], sensor.rotations[sensor_index])
    R_mean: npt.NDArray[np.float64] = Rotation.from_matrix(R).mean(weights=weights).as_matrix()
    return R_mean


def pose_residuals(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    T_base_world: np.ndarray,
    T_tcp_sensor: np.ndarray,
    robot_index: np.ndarray,
    sensor_index: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per paired pose: ‖p_tcp − p̂_tcp‖ and the angle of R_tcpᵀ R̂_tcp, where
    ``T̂_base_tcp = T_base_world · T_world_sensor · T_tcp_sensor⁻¹``."""
    T_hat = T_base_world @ sensor.T[sensor_index] @ invert_transform(T_tcp_sensor)
    T_tcp = robot.T[robot_index]
    position = np.linalg.norm(T_hat[:, :3, 3] - T_tcp[:, :3, 3], axis=1)
    R_err = np.einsum("nji,njk->nik", T_tcp[:, :3, :3], T_hat[:, :3, :3])
    orientation = np.linalg.norm(Rotation.from_matrix(R_err).as_rotvec(), axis=1)
    return position, orientation


def finish_result(
    method: str,
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    T_base_world: np.ndarray,
    *,
    max_gap_s: float,
    iterations: int,
    converged: bool,
    sensor_weights: npt.ArrayLike | None = None,
    warnings: list[str] | None = None,
    extra: dict[str, object] | None = None,
) -> CalibrationResult:
    """The :class:`CalibrationResult` of a registration: mount rotation, residuals, eq. 18 value.

    ``sensor_weights`` (N,): how much each sensor pose is trusted (e.g. an inlier
    probability) when averaging the mount rotation.
    """
    robot_index, sensor_index = pair_by_time(robot, sensor, max_gap_s)
    w = None if sensor_weights is None else np.asarray(sensor_weights, float)[sensor_index]
    if w is not None and w.sum() <= 0:
        w = None
    R_tcp_sensor = mount_rotation(robot, sensor, T_base_world, robot_index, sensor_index, w)
    T_tcp_sensor = make_transform(R_tcp_sensor, np.zeros(3))
    position, orientation = pose_residuals(robot, sensor, T_base_world, T_tcp_sensor, robot_index, sensor_index)
    extra = dict(extra or {})
    # The literal eq. 18: the mount rotation that makes the final calibrated orientation
    # equal the final encoder orientation (kept for comparison with the paper).
    last = len(robot_index) - 1
    extra["R_tcp_sensor_eq18_final_pose"] = mount_rotation(
        robot, sensor, T_base_world, robot_index[last:], sensor_index[last:]
    ).tolist()
    extra["paired_poses"] = int(len(robot_index))
    if not converged:
        warnings = list(warnings or []) + [f"{method}: stopped after {iterations} iterations without converging"]
    return CalibrationResult(
        method=method,
        T_tcp_sensor=T_tcp_sensor,
        T_base_world=T_base_world,
        time_offset_s=0.0,
        residual_position_m=position,
        residual_orientation_rad=orientation,
        iterations=int(iterations),
        converged=bool(converged),
        warnings=list(warnings or []),
        extra=extra,
        inliers=None if w is None else w > 0.5,
    )


def report(progress: ProgressCallback | None, fraction: float, message: str) -> None:
    if progress is not None:
        progress(float(min(max(fraction, 0.0), 1.0)), message)
