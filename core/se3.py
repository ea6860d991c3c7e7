"""Rotations and rigid transforms: unit quaternions, rotation matrices, XYZ Euler angles,
SO(3)/SE(3) exponential and logarithm maps, 4x4 homogeneous transforms.

Conventions (docs/methods.md §1: orientation is handled internally as rotation matrices / unit
quaternions; Euler angles only at the edges):

- Quaternions are ``[w, x, y, z]`` (scalar first), unit norm, Hamilton product. Functions
  that *return* a quaternion from a rotation matrix use the canonical sign ``w >= 0``
  (and, when ``w == 0``, the first non-zero of x, y, z positive), as scipy's
  ``Rotation.as_quat(canonical=True)`` does.
- Transforms are 4x4 homogeneous matrices; ``T_a_b`` maps coordinates in frame b into
  frame a: ``p_a = T_a_b · p_b``.
- Every function vectorises over leading axes ``...`` and returns float64 arrays.
  Single-pose calls of the hot-path functions (``transform_inverse``,
  ``transform_compose``, ``transform_from_pose``, ``pose_from_transform``,
  ``quat_from_matrix``, ``matrix_from_quat``, ``quat_multiply``) take a scalar fast path
  that costs a few microseconds.

Pure computation: numpy only, no I/O, no state.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

__all__ = [
    "quat_from_matrix",
    "matrix_from_quat",
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_angle",
    "quat_slerp",
    "euler_xyz_from_matrix",
    "matrix_from_euler_xyz",
    "quat_from_euler_xyz",
    "euler_xyz_from_quat",
    "so3_exp",
    "so3_log",
    "se3_exp",
    "se3_log",
    "make_transform",
    "transform_from_pose",
    "pose_from_transform",
    "transform_inverse",
    "transform_compose",
    "transform_point",
    "rotation_angle",
    "RIGID_TOL",
    "rotation_problem",
    "rigid_transform_problem",
    "check_rigid_transform",
]

#: A quaternion whose norm is below this is treated as zero (cannot be normalised).
QUAT_MIN_NORM = 1e-12
#: |cos(b)| below this counts as gimbal lock in :func:`euler_xyz_from_matrix`.
GIMBAL_LOCK_TOL = 1e-10
#: Tolerance of :func:`rigid_transform_problem` on |RᵀR − I| and on the last row: a rotation
#: typed from a drawing or written with five or six significant digits passes (and is then
#: made exact by :func:`check_rigid_transform`); a scaled, sheared or mirrored one does not.
RIGID_TOL = 1e-4
#: Below this rotation angle (rad) the SE(3) coefficients use their Taylor series.
_SERIES_ANGLE = 1e-2

_f64 = np.float64


# --------------------------------------------------------------------------- helpers
def _as_array(x: npt.ArrayLike, name: str, tail: tuple[int, ...], *, finite: bool = True) -> npt.NDArray[np.float64]:
    """``x`` as a float64 array whose trailing shape is ``tail``; ValueError otherwise."""
    try:
        a = np.asarray(x, dtype=_f64)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{name}: expected a numeric array of shape (..., {', '.join(map(str, tail))}), got {type(x).__name__}"
        ) from exc
    k = len(tail)
    if a.ndim < k or a.shape[a.ndim - k :] != tail:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got shape {a.shape}")
    if finite and not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def _bad_quat(norm: float, name: str = "quaternion") -> ValueError:
    if not math.isfinite(norm):
        return ValueError(f"{name} contains NaN or infinite values")
    return ValueError(f"{name} has norm {norm:.3g} (below {QUAT_MIN_NORM:g}); a zero quaternion is not a rotation")


def _canonical_sign(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Flip each quaternion in ``q`` (..., 4) so that w > 0, or if w == 0 the first
    non-zero of x, y, z is positive."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    flip = (w < 0) | ((w == 0) & ((x < 0) | ((x == 0) & ((y < 0) | ((y == 0) & (z < 0))))))
    return np.where(flip[..., None], -q, q)


def _canon_scalar(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    if w < 0 or (w == 0 and (x < 0 or (x == 0 and (y < 0 or (y == 0 and z < 0))))):
        return -w, -x, -y, -z
    return w, x, y, z


def _quat_from_rows(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> tuple[float, float, float, float]:
    """Shepperd's method on Python floats; returns the canonical unit quaternion."""
    tr = r00 + r11 + r22
    if tr >= r00 and tr >= r11 and tr >= r22:
        w, x, y, z = 1.0 + tr, r21 - r12, r02 - r20, r10 - r01
    elif r00 >= r11 and r00 >= r22:
        w, x, y, z = r21 - r12, 1.0 + r00 - r11 - r22, r01 + r10, r02 + r20
    elif r11 >= r22:
        w, x, y, z = r02 - r20, r01 + r10, 1.0 - r00 + r11 - r22, r12 + r21
    else:
        w, x, y, z = r10 - r01, r02 + r20, r12 + r21, 1.0 - r00 - r11 + r22
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 0.0 and n < math.inf):  # NaN fails both comparisons
        raise ValueError("rotation matrix contains NaN or infinite values")
    n = 1.0 / n
    return _canon_scalar(w * n, x * n, y * n, z * n)


def _rows_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, ...]:
    """Rotation-matrix entries (row-major) from a quaternion of Python floats."""
    n2 = w * w + x * x + y * y + z * z
    if not (n2 > QUAT_MIN_NORM * QUAT_MIN_NORM and n2 < math.inf):
        raise _bad_quat(math.sqrt(n2) if n2 == n2 else math.nan)
    s = 2.0 / n2  # normalises on the fly
    xx, yy, zz = x * x * s, y * y * s, z * z * s
    xy, xz, yz = x * y * s, x * z * s, y * z * s
    wx, wy, wz = w * x * s, w * y * s, w * z * s
    return (1.0 - yy - zz, xy - wz, xz + wy, xy + wz, 1.0 - xx - zz, yz - wx, xz - wy, yz + wx, 1.0 - xx - yy)


# ----------------------------------------------------------------------- quaternions
def quat_from_matrix(R: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Unit quaternion ``[w, x, y, z]`` (..., 4) of rotation matrices ``R`` (..., 3, 3).

    Shepperd's method (the branch on the largest of trace and diagonal, as scipy does), so
    it is accurate for every rotation, including angles near π. The result is normalised
    and has the canonical sign ``w >= 0``. ``R`` is assumed orthonormal; a slightly
    non-orthonormal matrix gives the quaternion of a nearby rotation.
    Raises ValueError on a wrong shape or NaN/inf entries.
    """
    if type(R) is np.ndarray and R.shape == (3, 3):
        (a, b, c), (d, e, f), (g, h, i) = R.tolist()
        return np.array(_quat_from_rows(a, b, c, d, e, f, g, h, i))
    R = _as_array(R, "rotation matrix", (3, 3))
    if R.shape == (3, 3):
        return np.array(_quat_from_rows(*R.ravel().tolist()))
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    cand = np.stack(
        [
            np.stack([1.0 + tr, r21 - r12, r02 - r20, r10 - r01], axis=-1),
            np.stack([r21 - r12, 1.0 + r00 - r11 - r22, r01 + r10, r02 + r20], axis=-1),
            np.stack([r02 - r20, r01 + r10, 1.0 - r00 + r11 - r22, r12 + r21], axis=-1),
            np.stack([r10 - r01, r02 + r20, r12 + r21, 1.0 - r00 - r11 + r22], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    choice = np.argmax(np.stack([tr, r00, r11, r22], axis=-1), axis=-1)
    q = np.take_along_axis(cand, choice[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return _canonical_sign(q)


def matrix_from_quat(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) of quaternions ``q = [w, x, y, z]`` (..., 4).

    The input is normalised first. Raises ValueError if a quaternion has NaN/inf
    components or a norm below ``QUAT_MIN_NORM`` (it is then not a rotation).
    """
    if type(q) is np.ndarray and q.shape == (4,):
        return np.array(_rows_from_quat(*q.tolist())).reshape(3, 3)
    q = _as_array(q, "quaternion", (4,))
    if q.shape == (4,):
        return np.array(_rows_from_quat(*q.tolist())).reshape(3, 3)
    q = quat_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - w * z)
    R[..., 0, 2] = 2.0 * (x * z + w * y)
    R[..., 1, 0] = 2.0 * (x * y + w * z)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - w * x)
    R[..., 2, 0] = 2.0 * (x * z - w * y)
    R[..., 2, 1] = 2.0 * (y * z + w * x)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def quat_normalize(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """``q / |q|`` over the last axis (sign kept). ValueError on NaN/inf or zero norm."""
    q = _as_array(q, "quaternion", (4,))
    n: npt.NDArray[np.float64] = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < QUAT_MIN_NORM):
        raise _bad_quat(float(np.min(n)))
    return q / n


def quat_conjugate(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Conjugate ``[w, -x, -y, -z]``; for a unit quaternion this is the inverse rotation."""
    q = _as_array(q, "quaternion", (4,), finite=False)
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=_f64)


def quat_multiply(q1: npt.ArrayLike, q2: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Hamilton product ``q1 ⊗ q2`` (broadcasting); the rotation ``R(q1) · R(q2)``.

    Inputs are not normalised (the product of unit quaternions is unit).
    """
    if type(q1) is np.ndarray and type(q2) is np.ndarray and q1.shape == (4,) and q2.shape == (4,):
        w1, x1, y1, z1 = q1.tolist()
        w2, x2, y2, z2 = q2.tolist()
        return np.array(
            [
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            ]
        )
    q1 = _as_array(q1, "q1", (4,), finite=False)
    q2 = _as_array(q2, "q2", (4,), finite=False)
    w1, x1, y1, z1 = q1[..., 0], q1[..., 1], q1[..., 2], q1[..., 3]
    w2, x2, y2, z2 = q2[..., 0], q2[..., 1], q2[..., 2], q2[..., 3]
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_angle(q1: npt.ArrayLike, q2: npt.ArrayLike) -> float | npt.NDArray[np.float64]:
    """Angle (rad, in [0, π]) of the relative rotation between ``q1`` and ``q2``.

    Sign-invariant (q and −q give the same angle); computed as ``2·atan2(|v|, |w|)`` of
    ``q1* ⊗ q2``, accurate for small and large angles. Returns a float for single inputs.
    """
    r = quat_multiply(quat_conjugate(quat_normalize(q1)), quat_normalize(q2))
    ang = 2.0 * np.arctan2(np.linalg.norm(r[..., 1:], axis=-1), np.abs(r[..., 0]))
    return ang if ang.ndim else float(ang)


def quat_slerp(q0: npt.ArrayLike, q1: npt.ArrayLike, s: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Spherical linear interpolation from ``q0`` (s = 0) to ``q1`` (s = 1).

    Takes the shortest path: ``q1`` is sign-flipped when needed, so ``slerp(q0, -q1, s)``
    is the same rotation as ``slerp(q0, q1, s)``. ``s`` is a scalar or an array that
    broadcasts with the leading axes of ``q0`` and ``q1``; s outside [0, 1] extrapolates
    at the same constant angular rate. The result is a unit quaternion in the hemisphere
    of ``q0`` (at s = 0 it is ``q0`` normalised; at s = 1 it may be ``-q1``).
    """
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    s = np.asarray(s, dtype=_f64)
    if not np.isfinite(s).all():
        raise ValueError("slerp parameter s contains NaN or infinite values")
    r = quat_multiply(quat_conjugate(q0), q1)
    r = np.where(r[..., :1] < 0, -r, r)
    rv = r[..., 1:]
    n = np.linalg.norm(rv, axis=-1)
    half = np.arctan2(n, r[..., 0])  # half the relative angle, in [0, π/2]
    sh = s * half
    safe_n = np.where(n > 0, n, 1.0)
    k = np.where(n > 0, np.sin(sh) / safe_n, s)
    rs = np.concatenate([np.cos(sh)[..., None], rv * k[..., None]], axis=-1)
    return quat_multiply(q0, rs)


# ------------------------------------------------------------------------ Euler XYZ
def matrix_from_euler_xyz(angles: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) from intrinsic X-Y-Z Euler angles ``[a, b, c]`` (rad).

    ``R = Rx(a) · Ry(b) · Rz(c)`` — identical to scipy
    ``Rotation.from_euler("XYZ", [a, b, c]).as_matrix()``.
    """
    ang = _as_array(angles, "Euler angles", (3,))
    ca, cb, cc = np.cos(ang[..., 0]), np.cos(ang[..., 1]), np.cos(ang[..., 2])
    sa, sb, sc = np.sin(ang[..., 0]), np.sin(ang[..., 1]), np.sin(ang[..., 2])
    R = np.empty(ang.shape[:-1] + (3, 3))
    R[..., 0, 0] = cb * cc
    R[..., 0, 1] = -cb * sc
    R[..., 0, 2] = sb
    R[..., 1, 0] = ca * sc + sa * sb * cc
    R[..., 1, 1] = ca * cc - sa * sb * sc
    R[..., 1, 2] = -sa * cb
    R[..., 2, 0] = sa * sc - ca * sb * cc
    R[..., 2, 1] = sa * cc + ca * sb * sc
    R[..., 2, 2] = ca * cb
    return R


def euler_xyz_from_matrix(R: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Intrinsic X-Y-Z Euler angles ``[a, b, c]`` (..., 3) with ``R = Rx(a)·Ry(b)·Rz(c)``.

    Ranges: a, c in (−π, π], b in [−π/2, π/2]; away from gimbal lock the result equals
    scipy ``Rotation.from_matrix(R).as_euler("XYZ")`` (up to the ±π wrap).

    Method: ``b = atan2(R02, hypot(R12, R22))``, ``a = atan2(−R12, R22)``, and c from the
    well-conditioned sum (``a + c = atan2(R10 + R21, R11 − R20)`` when sin b ≥ 0) or
    difference (``c − a = atan2(R10 − R21, R11 + R20)`` when sin b < 0), so that
    ``matrix_from_euler_xyz`` of the result reproduces ``R`` to rounding error even close
    to gimbal lock.

    Gimbal lock (``|cos b| < GIMBAL_LOCK_TOL``, i.e. b = ±π/2): only a + c (b = +π/2) or
    c − a (b = −π/2) is determined. As scipy does, the third angle is then set to
    ``c = 0`` and the whole rotation about the locked axis is put in ``a``; no warning is
    issued. Angles are discontinuous there: do not difference or filter Euler angles
    across b = ±π/2 — use quaternions or matrices.
    """
    R = _as_array(R, "rotation matrix", (3, 3))
    r02 = R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    cb = np.hypot(r12, r22)
    b = np.arctan2(r02, cb)
    up = r02 >= 0
    # a + c (for sin b >= 0) or c - a (for sin b < 0), both well-conditioned there
    comb = np.where(up, np.arctan2(r10 + r21, r11 - r20), np.arctan2(r10 - r21, r11 + r20))
    lock = cb < GIMBAL_LOCK_TOL
    a = np.where(lock, np.where(up, comb, -comb), np.arctan2(-r12, r22))
    c = np.where(lock, 0.0, np.where(up, comb - a, comb + a))
    c = np.where(c > np.pi, c - 2 * np.pi, np.where(c <= -np.pi, c + 2 * np.pi, c))
    a = np.where(a <= -np.pi, a + 2 * np.pi, a)
    return np.stack([a, b, c], axis=-1)


def quat_from_euler_xyz(angles: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Canonical unit quaternion (..., 4) of intrinsic X-Y-Z Euler angles (rad)."""
    ang = _as_array(angles, "Euler angles", (3,))
    h = 0.5 * ang
    c, s = np.cos(h), np.sin(h)
    ca, cb, cc = c[..., 0], c[..., 1], c[..., 2]
    sa, sb, sc = s[..., 0], s[..., 1], s[..., 2]
    # q = qx(a) ⊗ qy(b) ⊗ qz(c)
    q = np.stack(
        [
            ca * cb * cc - sa * sb * sc,
            sa * cb * cc + ca * sb * sc,
            ca * sb * cc - sa * cb * sc,
            ca * cb * sc + sa * sb * cc,
        ],
        axis=-1,
    )
    return _canonical_sign(q)


def euler_xyz_from_quat(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Intrinsic X-Y-Z Euler angles (..., 3) of quaternions; see :func:`euler_xyz_from_matrix`
    for ranges and the gimbal-lock convention."""
    return euler_xyz_from_matrix(matrix_from_quat(q))


# ----------------------------------------------------------------- exp / log maps
def so3_exp(rotvec: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (axis · angle, rad).

    Rodrigues' formula ``R = cos θ I + (sin θ/θ) [w]× + ((1 − cos θ)/θ²) w wᵀ`` with the
    coefficients written as sinc functions, which stay accurate as θ → 0.
    """
    w = _as_array(rotvec, "rotation vector", (3,))
    th = np.linalg.norm(w, axis=-1)
    A = np.sinc(th / np.pi)  # sin θ / θ
    B = 0.5 * np.sinc(th / (2 * np.pi)) ** 2  # (1 - cos θ) / θ²
    C = np.cos(th)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    R = np.empty(w.shape[:-1] + (3, 3))
    R[..., 0, 0] = C + B * x * x
    R[..., 0, 1] = B * x * y - A * z
    R[..., 0, 2] = B * x * z + A * y
    R[..., 1, 0] = B * x * y + A * z
    R[..., 1, 1] = C + B * y * y
    R[..., 1, 2] = B * y * z - A * x
    R[..., 2, 0] = B * x * z - A * y
    R[..., 2, 1] = B * y * z + A * x
    R[..., 2, 2] = C + B * z * z
    return R


def _rotvec_from_quat(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotation vectors of canonical (w >= 0) unit quaternions; angle in [0, π]."""
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(n, q[..., 0])
    k = np.where(n > 0, ang / np.where(n > 0, n, 1.0), 2.0 / np.maximum(q[..., 0], 0.5))
    return v * k[..., None]


def so3_log(R: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3); angle in [0, π].

    Computed through the Shepperd quaternion and ``θ = 2·atan2(|v|, w)``, so it is
    accurate both near θ = 0 (no arccos of a trace) and near θ = π. At exactly θ = π
    the axis sign is arbitrary (both are correct).
    """
    return _rotvec_from_quat(quat_from_matrix(R))


def rotation_angle(R: npt.ArrayLike) -> float | npt.NDArray[np.float64]:
    """Rotation angle (rad, in [0, π]) of rotation matrices (..., 3, 3); float for one."""
    q = quat_from_matrix(R)
    ang = 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), q[..., 0])
    return ang if ang.ndim else float(ang)


def _series_or(
    th: npt.NDArray[np.float64],
    exact: Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]],
    c0: float,
    c2: float,
    c4: float,
) -> npt.NDArray[np.float64]:
    """``exact(th)`` for th >= _SERIES_ANGLE, else c0 + c2 θ² + c4 θ⁴."""
    t2 = th * th
    small = th < _SERIES_ANGLE
    safe = np.where(small, 1.0, th)
    return np.where(small, c0 + t2 * (c2 + t2 * c4), exact(safe))


def se3_exp(xi: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Transforms (..., 4, 4) of twists ``xi = [v, w]`` (..., 6): **translation part first**
    (v, m), then the rotation vector w (rad).

    ``R = so3_exp(w)``, ``p = V v`` with ``V = I + B [w]× + C [w]×²``,
    ``B = (1 − cos θ)/θ²``, ``C = (θ − sin θ)/θ³`` (Taylor series below θ = 1e-2).
    """
    xi = _as_array(xi, "twist", (6,))
    v, w = xi[..., :3], xi[..., 3:]
    th = np.linalg.norm(w, axis=-1)
    B = 0.5 * np.sinc(th / (2 * np.pi)) ** 2
    C = _series_or(th, lambda t: (t - np.sin(t)) / t**3, 1 / 6, -1 / 120, 1 / 5040)
    wxv = np.cross(w, v)
    p = v + B[..., None] * wxv + C[..., None] * np.cross(w, wxv)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = so3_exp(w)
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Twists ``[v, w]`` (..., 6) of transforms (..., 4, 4), inverse of :func:`se3_exp`
    (translation part first); rotation angle in [0, π].

    ``w = so3_log(R)``, ``v = V⁻¹ p`` with ``V⁻¹ = I − ½ [w]× + D [w]×²``,
    ``D = (1 − (θ/2)·cot(θ/2))/θ²`` (Taylor series below θ = 1e-2).
    """
    T = _as_array(T, "transform", (4, 4))
    w = so3_log(T[..., :3, :3])
    p = T[..., :3, 3]
    th = np.linalg.norm(w, axis=-1)
    D = _series_or(
        th, lambda t: (1.0 - 0.5 * t * np.cos(0.5 * t) / np.sin(0.5 * t)) / (t * t), 1 / 12, 1 / 720, 1 / 30240
    )
    wxp = np.cross(w, p)
    v = p - 0.5 * wxp + D[..., None] * np.cross(w, wxp)
    return np.concatenate([v, w], axis=-1)


# ----------------------------------------------------------------------- transforms
def make_transform(R: npt.ArrayLike, p: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Homogeneous transforms (..., 4, 4) from rotations (..., 3, 3) and translations
    (..., 3); leading axes broadcast. R is not checked for orthonormality."""
    R = _as_array(R, "rotation matrix", (3, 3))
    p = _as_array(p, "translation", (3,))
    batch = np.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def transform_from_pose(p: npt.ArrayLike, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Transform (..., 4, 4) from position ``p`` (..., 3) and quaternion ``q`` (..., 4).

    ``q`` is normalised; ValueError on NaN/inf in p or q, or a zero quaternion.
    """
    if type(p) is np.ndarray and type(q) is np.ndarray and p.shape == (3,) and q.shape == (4,):
        x, y, z = p.tolist()
        if not math.isfinite(x + y + z):
            raise ValueError("position contains NaN or infinite values")
        r = _rows_from_quat(*q.tolist())
        return np.array((r[0], r[1], r[2], x, r[3], r[4], r[5], y, r[6], r[7], r[8], z, 0.0, 0.0, 0.0, 1.0)).reshape(
            4, 4
        )
    p = _as_array(p, "position", (3,))
    return make_transform(matrix_from_quat(q), p)


def pose_from_transform(T: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(p, q)``: positions (..., 3) and canonical unit quaternions (..., 4) of transforms
    (..., 4, 4). ValueError on NaN/inf in the rotation part."""
    if type(T) is np.ndarray and T.shape == (4, 4):
        (a, b, c, x), (d, e, f, y), (g, h, i, z), _ = T.tolist()
        return np.array((x, y, z)), np.array(_quat_from_rows(a, b, c, d, e, f, g, h, i))
    T = _as_array(T, "transform", (4, 4), finite=False)
    return T[..., :3, 3].copy(), quat_from_matrix(T[..., :3, :3])


def transform_inverse(T: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Inverse of rigid transforms (..., 4, 4): ``[Rᵀ, −Rᵀ p; 0, 1]`` (no general matrix
    inverse; assumes an orthonormal R). Not checked for NaN (hot path)."""
    if type(T) is np.ndarray and T.shape == (4, 4):
        (a, b, c, x), (d, e, f, y), (g, h, i, z), _ = T.tolist()
        return np.array(
            (
                a,
                d,
                g,
                -(a * x + d * y + g * z),
                b,
                e,
                h,
                -(b * x + e * y + h * z),
                c,
                f,
                i,
                -(c * x + f * y + i * z),
                0.0,
                0.0,
                0.0,
                1.0,
            )
        ).reshape(4, 4)
    T = _as_array(T, "transform", (4, 4), finite=False)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_compose(*Ts: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Product ``Ts[0] · Ts[1] · …`` taken left to right (leading axes broadcast), e.g.
    ``transform_compose(T_a_b, T_b_c) == T_a_c``. Needs at least one transform."""
    if not Ts:
        raise ValueError("transform_compose needs at least one transform")
    out: npt.NDArray[np.float64] | None = None
    for k, T in enumerate(Ts):
        if not (type(T) is np.ndarray and T.dtype == _f64 and T.shape[-2:] == (4, 4)):
            T = _as_array(T, f"transform #{k}", (4, 4), finite=False)
        out = T if out is None else out @ T
    assert out is not None  # Ts is not empty
    return out.copy() if len(Ts) == 1 else out


def transform_point(T: npt.ArrayLike, p: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Points (..., 3) mapped by transforms (..., 4, 4): ``R p + t`` (leading axes
    broadcast, so one T can map an (N, 3) array of points)."""
    T = _as_array(T, "transform", (4, 4), finite=False)
    p = _as_array(p, "point", (3,), finite=False)
    return (T[..., :3, :3] @ p[..., None])[..., 0] + T[..., :3, 3]


def rotation_problem(R: npt.ArrayLike) -> str | None:
    """Why ``R`` is not a proper 3x3 rotation, in words (``None``: it is one, within
    :data:`RIGID_TOL`)."""
    a = np.asarray(R)
    if a.shape != (3, 3):
        return f"expected a 3x3 matrix, got shape {a.shape}"
    try:
        a = a.astype(np.float64)
    except (TypeError, ValueError):
        return "expected a matrix of numbers"
    if not np.all(np.isfinite(a)):
        return "NaN or infinite entries"
    ortho = float(np.abs(a.T @ a - np.eye(3)).max())
    det = float(np.linalg.det(a))
    if ortho > RIGID_TOL or det < 0:
        return f"|RᵀR − I| = {ortho:.2e}, det R = {det:.3f}"
    return None


def rigid_transform_problem(T: npt.ArrayLike) -> str | None:
    """Why ``T`` is not a rigid transform ``[R p; 0 0 0 1]`` with R a proper rotation, in
    words (``None``: it is one, within :data:`RIGID_TOL`)."""
    a = np.asarray(T)
    if a.shape != (4, 4):
        return f"expected a 4x4 matrix, got shape {a.shape}"
    problem = rotation_problem(a[:3, :3])
    if problem is not None:
        return problem
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        return "NaN or infinite entries"
    if np.abs(a[3] - (0.0, 0.0, 0.0, 1.0)).max() > RIGID_TOL:
        return f"last row {a[3].tolist()}"
    return None


def check_rigid_transform(T: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    """``T`` as a float64 copy made exactly rigid (R the nearest rotation, last row exact);
    ``ValueError`` naming ``name`` and the problem when it is not rigid within
    :data:`RIGID_TOL`."""
    problem = rigid_transform_problem(T)
    if problem is not None:
        raise ValueError(f"{name} must be a rigid transform [R p; 0 0 0 1] with R a rotation ({problem})")
    a = np.array(T, dtype=np.float64)
    R = a[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-12:  # exact input stays bit for bit as given
        U, _, Vt = np.linalg.svd(R)
        a[:3, :3] = U @ Vt  # det > 0 here: the check refused reflections
    a[3] = (0.0, 0.0, 0.0, 1.0)
    return a
