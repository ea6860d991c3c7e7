"""Smooth interpolation of a pose (or joint) trajectory, for time pairing and time-offset
estimation in the robust robot-world-hand-eye solver (:mod:`core.calibration.robust`).

The sensor is sampled at its own stamps and the kinematic trajectory is evaluated at
``t_sensor − δ``; estimating δ needs a trajectory that is differentiable in time, which a
piecewise-linear (or slerp) interpolant is not at the samples.  Positions use a cubic
spline (``scipy.interpolate.CubicSpline``), rotations ``scipy.spatial.transform.
RotationSpline`` (C² cubic in the rotation vector, Crouch & Park style), both well-kept.

No extrapolation: a query outside ``[t_first, t_last]`` raises; callers clip their pairs to
the overlap first with :func:`overlap_mask` and report how many they dropped.
Pure computation: numpy/scipy only.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from core.calibration.trajectory import CalibrationInputError, PoseTrajectory

__all__ = ["PoseInterpolant", "SeriesInterpolant", "overlap_mask", "MIN_SPLINE_POSES"]

#: A cubic spline needs four samples to be a cubic and not a lower-degree fit.
MIN_SPLINE_POSES = 4


def _check_times(t: npt.ArrayLike, span: tuple[float, float], name: str) -> npt.NDArray[np.float64]:
    t = np.asarray(t, dtype=float)
    if not np.isfinite(t).all():
        raise CalibrationInputError(f"{name}: query times contain NaN or infinite values")
    if t.size and (t.min() < span[0] or t.max() > span[1]):
        raise CalibrationInputError(
            f"{name}: query times [{t.min():.6f}, {t.max():.6f}] s leave the trajectory span "
            f"[{span[0]:.6f}, {span[1]:.6f}] s; extrapolation is refused (clip the pairs to the overlap)"
        )
    return t


def overlap_mask(t_query: npt.ArrayLike, span: tuple[float, float], margin: float = 0.0) -> npt.NDArray[np.bool_]:
    """True where ``t_query`` lies in ``[span[0] + margin, span[1] − margin]``."""
    t = np.asarray(t_query, dtype=float)
    return (t >= span[0] + margin) & (t <= span[1] - margin)


class PoseInterpolant:
    """C² interpolant of a :class:`PoseTrajectory` ``T(t)`` (e.g. ``T_base_tcp``)."""

    def __init__(self, trajectory: PoseTrajectory) -> None:
        trajectory.require(MIN_SPLINE_POSES)
        self.name = trajectory.name
        self.span = (float(trajectory.t[0]), float(trajectory.t[-1]))
        self._position = CubicSpline(trajectory.t, trajectory.positions, axis=0)
        self._rotation = RotationSpline(trajectory.t, Rotation.from_matrix(trajectory.rotations))

    def poses(self, t: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """``T(t)``: (N, 4, 4) for N query times inside the span."""
        t = _check_times(t, self.span, self.name)
        T = np.zeros(t.shape + (4, 4))
        T[..., :3, :3] = self._rotation(t).as_matrix()
        T[..., :3, 3] = self._position(t)
        T[..., 3, 3] = 1.0
        return T

    def velocities(self, t: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """``(v, ω_body)`` at the query times: the linear velocity of the origin in the outer
        frame (N, 3) and the angular velocity in the moving frame (N, 3), so that
        ``dR/dt = R [ω_body]×`` (RotationSpline's convention, checked in the tests)."""
        t = _check_times(t, self.span, self.name)
        return self._position(t, 1), self._rotation(t, 1)


class SeriesInterpolant:
    """Cubic spline of a vector series (e.g. joint positions ``q(t)``, shape (N, n))."""

    def __init__(self, t: npt.ArrayLike, values: npt.ArrayLike, name: str = "series") -> None:
        t = np.asarray(t, dtype=float)
        values = np.asarray(values, dtype=float)
        self.name = name
        if t.ndim != 1:
            raise CalibrationInputError(f"{name}: time stamps must be a 1-D array, got shape {t.shape}")
        if values.ndim != 2 or len(values) != len(t):
            raise CalibrationInputError(
                f"{name}: values must be an (N, n) array with N = {len(t)} time stamps, got shape {values.shape}"
            )
        if len(t) < MIN_SPLINE_POSES:
            raise CalibrationInputError(f"{name}: {len(t)} samples, at least {MIN_SPLINE_POSES} are needed")
        if not (np.isfinite(t).all() and np.isfinite(values).all()):
            raise CalibrationInputError(f"{name}: time stamps or values contain NaN or infinite entries")
        if np.any(np.diff(t) <= 0):
            bad = int(np.flatnonzero(np.diff(t) <= 0)[0])
            raise CalibrationInputError(f"{name}: time stamps must increase strictly; stamp {bad + 1} does not")
        self.span = (float(t[0]), float(t[-1]))
        self._spline = CubicSpline(t, values, axis=0)

    def __call__(self, t: npt.ArrayLike) -> npt.NDArray[np.float64]:
        values: npt.NDArray[np.float64] = self._spline(_check_times(t, self.span, self.name))
        return values
