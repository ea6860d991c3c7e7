"""Pose trajectories as the calibration methods take them, and what they return.

A trajectory is a time stamp per pose (seconds, strictly increasing) and a 4x4 rigid
transform per pose.  Everything a method needs to reject bad input is checked here once,
so each method raises the same clear :class:`CalibrationInputError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from core.se3 import RIGID_TOL


class CalibrationInputError(ValueError):
    """The input trajectories cannot be calibrated; the message names what was wrong."""


class DegenerateMotionError(CalibrationInputError):
    """The motion does not determine the extrinsics (too little rotation or translation)."""


@dataclass(frozen=True)
class PoseTrajectory:
    """``T[i]`` is the pose at ``t[i]`` (``T_world_frame``: maps the moving frame into the world)."""

    t: np.ndarray  # (N,) seconds, strictly increasing
    T: np.ndarray  # (N, 4, 4) rigid transforms
    name: str = "trajectory"

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        T = np.asarray(self.T, dtype=float)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "T", T)
        if t.ndim != 1:
            raise CalibrationInputError(f"{self.name}: time stamps must be a 1-D array, got shape {t.shape}")
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise CalibrationInputError(f"{self.name}: poses must be an (N, 4, 4) array, got shape {T.shape}")
        if len(t) != len(T):
            raise CalibrationInputError(f"{self.name}: {len(t)} time stamps but {len(T)} poses")
        if not np.all(np.isfinite(t)):
            bad = int(np.flatnonzero(~np.isfinite(t))[0])
            raise CalibrationInputError(f"{self.name}: time stamp {bad} is {t[bad]} (NaN or infinite)")
        if not np.all(np.isfinite(T)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(T), axis=(1, 2)))[0])
            raise CalibrationInputError(f"{self.name}: pose {bad} (t = {t[bad]:.6f} s) has NaN or infinite entries")
        if len(t) > 1:
            dt = np.diff(t)
            if np.any(dt <= 0):
                bad = int(np.flatnonzero(dt <= 0)[0])
                raise CalibrationInputError(
                    f"{self.name}: time stamps must increase strictly; stamp {bad + 1} ({t[bad + 1]:.6f} s) "
                    f"follows {t[bad]:.6f} s"
                )
        if len(T):
            R = T[:, :3, :3]
            ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
            det = np.linalg.det(R)
            last = np.abs(T[:, 3] - (0.0, 0.0, 0.0, 1.0)).max(axis=1)
            bad_poses = np.flatnonzero((ortho > RIGID_TOL) | (det < 0) | (last > RIGID_TOL))
            if len(bad_poses):
                i = int(bad_poses[0])
                raise CalibrationInputError(
                    f"{self.name}: pose {i} is not a rigid transform (|RᵀR − I| = {ortho[i]:.2e}, "
                    f"det R = {det[i]:.3f}, last row {T[i, 3].tolist()})"
                )

    def __len__(self) -> int:
        return len(self.t)

    @property
    def positions(self) -> np.ndarray:
        return self.T[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        return self.T[:, :3, :3]

    def require(self, n_min: int) -> None:
        if len(self) < n_min:
            raise CalibrationInputError(f"{self.name}: {len(self)} poses, at least {n_min} are needed")

    def scaled(self, factor: float) -> PoseTrajectory:
        """The same trajectory with positions in other units (factor 1000: metres -> millimetres)."""
        T = self.T.copy()
        T[:, :3, 3] *= factor
        return PoseTrajectory(self.t.copy(), T, self.name)

    def sliced(self, index: slice | npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> PoseTrajectory:
        return PoseTrajectory(self.t[index], self.T[index], self.name)


def require_paired(a: PoseTrajectory, b: PoseTrajectory, n_min: int) -> None:
    """Paired methods (least squares, AX = ZB) need one pose of each per instant."""
    if len(a) != len(b):
        raise CalibrationInputError(
            f"paired method: {a.name} has {len(a)} poses and {b.name} has {len(b)}; they must be equal "
            "(pair them by time first)"
        )
    a.require(n_min)
    b.require(n_min)


@dataclass
class CalibrationResult:
    """The model ``T_base_tcp(t) · T_tcp_sensor = T_base_world · T_world_sensor(t + δ)``."""

    method: str
    T_tcp_sensor: np.ndarray  # 4x4
    T_base_world: np.ndarray  # 4x4
    time_offset_s: float = 0.0  # δ: sensor stamp minus robot stamp of the same instant
    residual_position_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per pose
    residual_orientation_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    iterations: int = 0
    converged: bool = True
    deflection: dict[str, float] = field(default_factory=dict)  # deflection parameters, if estimated
    uncertainty: dict[str, list[float]] = field(default_factory=dict)  # 1-σ per parameter group
    warnings: list[str] = field(default_factory=list)
    extra: dict[str, object] = field(default_factory=dict)
    # per pose: True where the method counted the pose as an inlier (robust loss, mixture
    # posterior); None when it has no such notion (every pose counts)
    inliers: np.ndarray | None = None

    def residual_stats(self) -> dict[str, float]:
        p = np.asarray(self.residual_position_m, float)
        o = np.degrees(np.asarray(self.residual_orientation_rad, float))
        if p.size == 0:
            return {
                "position_rmse_m": float("nan"),
                "position_max_m": float("nan"),
                "orientation_rmse_deg": float("nan"),
                "orientation_max_deg": float("nan"),
            }
        return {
            "position_rmse_m": float(np.sqrt(np.mean(p**2))),
            "position_max_m": float(np.max(np.abs(p))),
            "orientation_rmse_deg": float(np.sqrt(np.mean(o**2))) if o.size else float("nan"),
            "orientation_max_deg": float(np.max(np.abs(o))) if o.size else float("nan"),
        }

    @property
    def epsilon_calib(self) -> float:
        """The largest absolute position residual of the inlier poses (P-IV §3.4 uses it for
        transition smoothing: a gross outlier the method rejected would make it meaningless)."""
        p = np.abs(np.asarray(self.residual_position_m, float))
        if self.inliers is not None and len(self.inliers) == len(p) and np.any(self.inliers):
            p = p[np.asarray(self.inliers, bool)]
        return float(np.max(p)) if p.size else float("nan")

    @property
    def n_outliers(self) -> int:
        return 0 if self.inliers is None else int(np.sum(~np.asarray(self.inliers, bool)))
