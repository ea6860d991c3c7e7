"""Motion-based local calibration of P-V (docs/methods.md §7.3): the rotation that turns a
camera-frame vector into the kinematic TCP displacement that produces it.

Both methods take the same data, recorded at the waypoints of a calibration motion:

* ``d_kin`` (N, 3): where the kinematic model puts the tool point at each waypoint, in
  ``base`` (``T_base_tcp(q_i)`` applied to the tool point);
* ``d_cam`` (N, 3): the camera's own displacement seen in the camera frame at the same
  waypoints -- from the OOI seen from the moving camera, ``−p_cam_ooi,i`` (the OOI is fixed,
  so its apparent motion is the camera's motion reversed), or from VO.

The tool's kinematic orientation is held fixed along the motion, so the camera's true
displacement is the tool point's true displacement, and ``d_kin,i − d̄_kin ≈ R·(d_cam,i −
d̄_cam)`` with ``R = R_base_cam`` *as the kinematic model sees it locally* -- the camera's
true orientation and the model's local distortion (DH errors, bending) in one rotation.
A look's camera-frame error ``e_cam`` is then executed as the kinematic displacement ``R·e_cam``.
Centring both sets removes the unknown constant (where the OOI is) and keeps one
waypoint's noise from entering every pair.

(a) :func:`line_equation_calibration` -- on a circular path: the plane of each circle
    (principal axes) aligns the normals, and chords between opposite waypoints are lines
    whose directions, compared in the plane, give the in-plane angle (circular mean).
(b) :func:`trajectory_matching_calibration` -- on an asymmetric path: a robust fit of all
    displacements (Kabsch start, then ``scipy.optimize.least_squares`` over the rotation
    vector with a soft-L1 loss scaled by the residuals' MAD), inliers at 3 σ.  A path that
    spans three dimensions fixes the whole rotation ("3d"); a planar one the rotation of
    the working plane ("plane").

Each returns a :class:`LocalCalibration` with the RMS residual and a 3σ bound of the
rotation error from the fit's covariance, or raises :class:`DegenerateCalibration` when the
path cannot determine the rotation (too short, a line, not a circle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

__all__ = [
    "LocalCalibration",
    "DegenerateCalibration",
    "trajectory_matching_calibration",
    "line_equation_calibration",
    "kinematic_calibration",
    "path_spread",
]

Array = npt.NDArray[np.float64]


_CHI3_997 = math.sqrt(float(chi2.ppf(0.997, 3)))


class DegenerateCalibration(ValueError):
    """The calibration motion cannot determine the rotation; the message says why."""


@dataclass(frozen=True)
class LocalCalibration:
    """``R_base_cam``: camera-frame vectors → kinematic base-frame displacements.

    ``residual_m`` RMS of ``d_kin − R·d_cam`` over the inliers (centred); ``bound_deg`` a
    99.7 % (3σ) bound of the rotation's error angle from the fit's covariance; ``dimension``
    "3d", "plane" or "none" (kinematic: no fit); ``inliers`` of ``samples``.
    """

    R_base_cam: Array
    method: str
    residual_m: float
    bound_deg: float
    dimension: str
    samples: int
    inliers: int
    # the kinematic model's camera rotation where the calibration was made: the local
    # correction is R_base_cam · R_base_cam_model⁻¹ (None for a bare fit)
    R_base_cam_model: Array | None = None

    def correction(self) -> Array:
        """The rotation that turns the model's camera rotation into the calibrated one."""
        if self.R_base_cam_model is None:
            return np.eye(3)
        out: Array = self.R_base_cam @ self.R_base_cam_model.T
        return out

    def to_message(self) -> dict[str, object]:
        w, x, y, z = _quat_wxyz(self.R_base_cam)
        return {
            "method": self.method,
            "quaternion": [w, x, y, z],
            "rotation_vector": [float(v) for v in Rotation.from_matrix(self.R_base_cam).as_rotvec()],
            "correction_deg": math.degrees(float(Rotation.from_matrix(self.correction()).magnitude())),
            "residual_m": self.residual_m,
            "bound_deg": self.bound_deg,
            "dimension": self.dimension,
            "samples": self.samples,
            "inliers": self.inliers,
        }


def _quat_wxyz(R: Array) -> tuple[float, float, float, float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    return float(w), float(x), float(y), float(z)


def _points(a: npt.ArrayLike, name: str) -> Array:
    p = np.asarray(a, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of displacements, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite")
    return p


def _pair(d_kin: npt.ArrayLike, d_cam: npt.ArrayLike, minimum: int) -> tuple[Array, Array]:
    k, c = _points(d_kin, "d_kin"), _points(d_cam, "d_cam")
    if len(k) != len(c):
        raise ValueError(f"d_kin and d_cam must pair up: {len(k)} and {len(c)} samples")
    if len(k) < minimum:
        raise DegenerateCalibration(f"{len(k)} waypoints; the method needs at least {minimum}")
    return k - k.mean(axis=0), c - c.mean(axis=0)


def path_spread(d: npt.ArrayLike) -> Array:
    """RMS extent of a path along its principal axes (3 values, largest first) [m]."""
    p = _points(d, "path")
    p = p - p.mean(axis=0)
    s: Array = np.linalg.svd(p, compute_uv=False) / math.sqrt(max(1, len(p)))
    return np.pad(s, (0, 3 - len(s)))


def _kabsch(k: Array, c: Array, w: Array | None = None) -> Array:
    """The rotation R minimising Σ w·|k − R c|² (SVD, det fixed to +1)."""
    W = np.ones(len(k)) if w is None else w
    H = (c * W[:, None]).T @ k
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T))) or 1.0])
    R: Array = Vt.T @ D @ U.T
    return R


def _bound_deg(k: Array, c: Array, R: Array, sigma: float) -> float:
    """3σ of the rotation error: the covariance of the rotation vector δ in R = Exp(δ)·R from
    the linearised residuals r = k − Exp(δ)Rc ≈ k − Rc + [Rc]× δ."""
    Rc = c @ R.T
    J = np.zeros((3 * len(c), 3))
    for i, v in enumerate(Rc):
        J[3 * i : 3 * i + 3] = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    JtJ = J.T @ J
    cond = np.linalg.eigvalsh(JtJ)
    if cond[0] <= 1e-18:
        return math.inf
    cov = sigma * sigma * np.linalg.inv(JtJ)
    # the angle of a 3-D Gaussian rotation error: its 99.7 % (3σ) quantile is √χ²₃(0.997) ≈ 3.76
    # standard deviations along the covariance's largest axis (an upper bound for the others)
    return math.degrees(_CHI3_997 * math.sqrt(float(np.max(np.linalg.eigvalsh(cov)))))


def _check_spread(k: Array, min_spread_m: float) -> str:
    s = path_spread(k)
    if s[0] < min_spread_m:
        raise DegenerateCalibration(
            f"the calibration motion is too short: {s[0] * 1000:.1f} mm RMS (at least {min_spread_m * 1000:.1f} mm)"
        )
    if s[1] < max(min_spread_m, 0.1 * s[0]):
        raise DegenerateCalibration(
            f"the calibration motion is a line ({s[1] * 1000:.1f} mm RMS across {s[0] * 1000:.1f} mm): "
            "a rotation about its direction is not observable"
        )
    return "3d" if s[2] >= max(0.5 * min_spread_m, 0.2 * s[1]) else "plane"


def trajectory_matching_calibration(
    d_kin: npt.ArrayLike, d_cam: npt.ArrayLike, *, min_spread_m: float = 0.01, noise_floor_m: float = 1e-4
) -> LocalCalibration:
    """(b): the robust fit of all displacements.  ``noise_floor_m`` keeps the loss scale (and
    the bound) from collapsing on noise-free data."""
    k, c = _pair(d_kin, d_cam, 4)
    dimension = _check_spread(k, min_spread_m)
    R0 = _kabsch(k, c)
    r0 = np.linalg.norm(k - c @ R0.T, axis=1)
    scale = max(noise_floor_m, 1.4826 * float(np.median(r0)))

    # rotation and offset together: an outlier shifts the plain centroid, and with it every residual
    def fun(x: Array) -> Array:
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        out: Array = (k - c @ R.T - x[3:]).ravel()
        return out

    sol = least_squares(fun, np.zeros(6), loss="soft_l1", f_scale=scale)
    R = Rotation.from_rotvec(sol.x[:3]).as_matrix() @ R0
    r = np.linalg.norm(k - c @ R.T - sol.x[3:], axis=1)
    sigma_robust = max(noise_floor_m, 1.4826 * float(np.median(r)))
    inl = r <= 3.0 * sigma_robust * math.sqrt(3.0)  # |r| of a 3-D Gaussian: 3σ per axis
    if int(inl.sum()) < 4:
        inl = np.ones(len(k), bool)
    # the final estimate: Kabsch on the inliers, each set centred on its inliers' mean
    k = k[inl] - k[inl].mean(0)
    c = c[inl] - c[inl].mean(0)
    R = _kabsch(k, c)
    r = np.linalg.norm(k - c @ R.T, axis=1)
    n_total = len(inl)
    rms = float(np.sqrt(np.mean(r**2)))
    dof = max(1, 3 * len(k) - 3)
    sigma = max(noise_floor_m / 10.0, math.sqrt(float(np.sum(r**2)) / dof))
    bound = _bound_deg(k, c, R, sigma)
    return LocalCalibration(R, "trajectory", rms, bound, dimension, n_total, len(k))


def _circulation_normal(p: Array) -> Array:
    """The unit normal of a closed planar path, signed by its sense of travel."""
    n = np.zeros(3)
    for a, b in zip(p, np.roll(p, -1, axis=0)):
        n += np.cross(a, b)
    norm = float(np.linalg.norm(n))
    if norm < 1e-12:
        raise DegenerateCalibration("the calibration path encloses no area: it is not a circle")
    out: Array = n / norm
    return out


def _rotation_between(a: Array, b: Array) -> Array:
    """The smallest rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    s, c = float(np.linalg.norm(v)), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        out: Array = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.pi).as_matrix()
        return out
    out = Rotation.from_rotvec(v / s * math.atan2(s, c)).as_matrix()
    return out


def line_equation_calibration(
    d_kin: npt.ArrayLike, d_cam: npt.ArrayLike, *, min_spread_m: float = 0.01, roundness: float = 0.5
) -> LocalCalibration:
    """(a): on waypoints evenly spaced round a circle (an even number, at least 6), in order."""
    k, c = _pair(d_kin, d_cam, 6)
    if len(k) % 2:
        raise DegenerateCalibration(f"the circular path needs an even number of waypoints, got {len(k)}")
    s = path_spread(k)
    if s[0] < min_spread_m:
        raise DegenerateCalibration(f"the circle is too small: {s[0] * 1000:.1f} mm RMS radius")
    if s[1] < roundness * s[0]:
        raise DegenerateCalibration(
            f"the calibration path is not a circle: principal extents {s[0] * 1000:.1f} and {s[1] * 1000:.1f} mm"
        )
    n_kin, n_cam = _circulation_normal(k), _circulation_normal(c)
    R1 = _rotation_between(n_cam, n_kin)
    half = len(k) // 2
    angles = []
    for i in range(half):
        chord_k = k[i + half] - k[i]  # the line through two opposite waypoints
        chord_c = R1 @ (c[i + half] - c[i])
        angles.append(math.atan2(float(n_kin @ np.cross(chord_c, chord_k)), float(chord_c @ chord_k)))
    a = np.asarray(angles)
    theta = math.atan2(float(np.mean(np.sin(a))), float(np.mean(np.cos(a))))
    R = Rotation.from_rotvec(n_kin * theta).as_matrix() @ R1
    r = np.linalg.norm(k - c @ R.T, axis=1)
    rms = float(np.sqrt(np.mean(r**2)))
    # bound: the chords' angular scatter (in-plane) and the fit's covariance (normal), 3σ
    spread = float(np.std(a - theta)) / math.sqrt(len(a)) if len(a) > 1 else 0.0
    sigma = max(1e-5, math.sqrt(float(np.sum(r**2)) / max(1, 3 * len(k) - 3)))
    bound = math.hypot(math.degrees(3.0 * spread), _bound_deg(k, c, R, sigma))
    return LocalCalibration(R, "line", rms, bound, "plane", len(k), len(k))


def kinematic_calibration(R_base_tcp: npt.ArrayLike, R_tcp_cam: npt.ArrayLike) -> LocalCalibration:
    """No local calibration: the rotation the kinematic model and the extrinsics give."""
    R = np.asarray(R_base_tcp, dtype=float) @ np.asarray(R_tcp_cam, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError("R_base_tcp and R_tcp_cam must be finite 3x3 rotations")
    return LocalCalibration(R, "kinematic", math.nan, math.nan, "none", 0, 0, R)
