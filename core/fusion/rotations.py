"""Orientation helpers of the fusion: the weighted quaternion average and scalar paths.

The weighted average of unit quaternions is Markley's (Markley, Cheng, Crassidis, Oshman,
"Averaging quaternions", J. Guidance 30(4), 2007): the eigenvector of the largest
eigenvalue of ``M = Σ w_i q_i q_iᵀ``.  ``M`` is unchanged when any ``q_i`` changes sign, so
the average does not depend on the sign convention of its inputs (q and −q are the same
rotation).  Two quaternions have a closed form (their eq. 18); more use a warm-started
power iteration with an eigen-decomposition as the fallback.

The per-tick paths work on Python floats (a numpy call costs more than the arithmetic of one
pose); conversions between matrices and quaternions are those of ``core.se3``; the Euler
conversions below are the scalar forms of ``se3.euler_xyz_from_matrix`` /
``se3.matrix_from_euler_xyz`` (same convention, checked against them in the tests).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from core.se3 import GIMBAL_LOCK_TOL

__all__ = [
    "quat_average",
    "quat_average2",
    "quat_average_iter",
    "euler_xyz_rows",
    "rows_from_euler_xyz",
    "rotvec_between",
    "nlerp",
]

TWO_PI = 2.0 * math.pi


def quat_average(q: npt.ArrayLike, w: npt.ArrayLike | None = None) -> npt.NDArray[np.float64]:
    """Weighted average (n, 4) → (4,) of unit quaternions ``[w, x, y, z]`` by Markley's
    eigenvector method; sign-invariant in each input.  The result has w ≥ 0."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4 or len(q) == 0:
        raise ValueError(f"quat_average: expected quaternions of shape (n, 4), got {q.shape}")
    w = np.ones(len(q)) if w is None else np.asarray(w, dtype=float)
    if w.shape != (len(q),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
        raise ValueError(f"quat_average: weights must be {len(q)} non-negative finite numbers, not all zero")
    norms: npt.NDArray[np.float64] = np.linalg.norm(q, axis=1, keepdims=True)
    q = q / norms
    M = np.einsum("i,ij,ik->jk", w, q, q)
    vals, vecs = np.linalg.eigh(M)
    out = vecs[:, -1]
    return -out if out[0] < 0 else out


def quat_average2(qa: Sequence[float], qb: Sequence[float], wa: float, wb: float) -> tuple[float, float, float, float]:
    """Closed form of Markley's average of two unit quaternions with weights wa, wb ≥ 0.

    ``q̄ ∝ sqrt(wa(wa − wb + z)) qa + sign(qa·qb) sqrt(wb(wb − wa + z)) qb`` with
    ``z = sqrt((wa − wb)² + 4 wa wb (qa·qb)²)`` (Markley et al. 2007, eq. 18), normalised.
    Returned in the hemisphere of ``qa``.
    """
    a0, a1, a2, a3 = qa
    b0, b1, b2, b3 = qb
    d = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
    z = math.sqrt((wa - wb) * (wa - wb) + 4.0 * wa * wb * d * d)
    ka2 = wa * (wa - wb + z)
    kb2 = wb * (wb - wa + z)
    ka = math.sqrt(ka2) if ka2 > 0.0 else 0.0
    kb = math.sqrt(kb2) if kb2 > 0.0 else 0.0
    if d < 0.0:
        kb = -kb
    x0, x1, x2, x3 = ka * a0 + kb * b0, ka * a1 + kb * b1, ka * a2 + kb * b2, ka * a3 + kb * b3
    n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3)
    if not n > 0.0:  # both weights zero, or equal weights on opposite rotations (no unique mean)
        return (a0, a1, a2, a3)
    n = 1.0 / n
    return (x0 * n, x1 * n, x2 * n, x3 * n)


def quat_average_iter(
    qs: Sequence[Sequence[float]], ws: Sequence[float], start: Sequence[float]
) -> tuple[float, float, float, float]:
    """Markley's average of n quaternions by power iteration on ``M = Σ w q qᵀ`` started at
    ``start`` (the previous output, so one or two iterations suffice); falls back to
    :func:`quat_average` when it does not converge.  Returned in the hemisphere of ``start``."""
    m00 = m01 = m02 = m03 = m11 = m12 = m13 = m22 = m23 = m33 = 0.0
    for (a, b, c, d), w in zip(qs, ws):
        m00 += w * a * a
        m01 += w * a * b
        m02 += w * a * c
        m03 += w * a * d
        m11 += w * b * b
        m12 += w * b * c
        m13 += w * b * d
        m22 += w * c * c
        m23 += w * c * d
        m33 += w * d * d
    x0, x1, x2, x3 = start
    for _ in range(30):
        y0 = m00 * x0 + m01 * x1 + m02 * x2 + m03 * x3
        y1 = m01 * x0 + m11 * x1 + m12 * x2 + m13 * x3
        y2 = m02 * x0 + m12 * x1 + m22 * x2 + m23 * x3
        y3 = m03 * x0 + m13 * x1 + m23 * x2 + m33 * x3
        n = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3)
        if not n > 0.0:
            break
        n = 1.0 / n
        y0, y1, y2, y3 = y0 * n, y1 * n, y2 * n, y3 * n
        delta = abs(y0 - x0) + abs(y1 - x1) + abs(y2 - x2) + abs(y3 - x3)
        x0, x1, x2, x3 = y0, y1, y2, y3
        if delta < 1e-14:
            return (x0, x1, x2, x3)
    out = quat_average(np.array(qs, dtype=float), np.array(ws, dtype=float))
    if float(np.dot(out, start)) < 0.0:
        out = -out
    return tuple(out.tolist())


def nlerp(q0: Sequence[float], q1: Sequence[float], s: float) -> tuple[float, float, float, float]:
    """Normalised linear interpolation from q0 (s = 0) towards q1 (s = 1), on the short path
    (q1's sign is aligned to q0); close to slerp for the small fractions the fusion uses."""
    a0, a1, a2, a3 = q0
    b0, b1, b2, b3 = q1
    if a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 < 0.0:
        b0, b1, b2, b3 = -b0, -b1, -b2, -b3
    x0, x1, x2, x3 = a0 + s * (b0 - a0), a1 + s * (b1 - a1), a2 + s * (b2 - a2), a3 + s * (b3 - a3)
    n = 1.0 / math.sqrt(x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3)
    return (x0 * n, x1 * n, x2 * n, x3 * n)


def rotvec_between(qa: Sequence[float], qb: Sequence[float]) -> tuple[float, float, float]:
    """Rotation vector (rad) of ``qa⁻¹ ⊗ qb`` — qb seen from qa, in qa's frame; sign-invariant
    in both inputs.  Exact angle (``2·atan2(|v|, |w|)``), for any size of rotation."""
    a0, a1, a2, a3 = qa
    b0, b1, b2, b3 = qb
    # conj(qa) ⊗ qb
    w = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
    x = a0 * b1 - a1 * b0 - a2 * b3 + a3 * b2
    y = a0 * b2 + a1 * b3 - a2 * b0 - a3 * b1
    z = a0 * b3 - a1 * b2 + a2 * b1 - a3 * b0
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-300:
        return (0.0, 0.0, 0.0)
    k = 2.0 * math.atan2(n, w) / n
    return (x * k, y * k, z * k)


def euler_xyz_rows(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> tuple[float, float, float]:
    """Intrinsic XYZ Euler angles ``(a, b, c)`` of a rotation matrix given row-major as
    floats; the scalar form of ``se3.euler_xyz_from_matrix`` (same ranges, same gimbal-lock
    convention)."""
    cb = math.hypot(r12, r22)
    b = math.atan2(r02, cb)
    up = r02 >= 0.0
    comb = math.atan2(r10 + r21, r11 - r20) if up else math.atan2(r10 - r21, r11 + r20)
    if cb < GIMBAL_LOCK_TOL:
        a = comb if up else -comb
        c = 0.0
    else:
        a = math.atan2(-r12, r22)
        c = comb - a if up else comb + a
    if c > math.pi:
        c -= TWO_PI
    elif c <= -math.pi:
        c += TWO_PI
    if a <= -math.pi:
        a += TWO_PI
    return a, b, c


def rows_from_euler_xyz(a: float, b: float, c: float) -> tuple[float, ...]:
    """Row-major rotation matrix ``Rx(a)·Ry(b)·Rz(c)``; the scalar form of
    ``se3.matrix_from_euler_xyz``."""
    ca, cb, cc = math.cos(a), math.cos(b), math.cos(c)
    sa, sb, sc = math.sin(a), math.sin(b), math.sin(c)
    return (
        cb * cc,
        -cb * sc,
        sb,
        ca * sc + sa * sb * cc,
        ca * cc - sa * sb * sc,
        -sa * cb,
        sa * sc - ca * sb * cc,
        sa * cc + ca * sb * sc,
        ca * cb,
    )


def unwrap_to(angle: float, reference: float) -> float:
    """``angle`` shifted by a multiple of 2π to within π of ``reference``."""
    return angle + TWO_PI * round((reference - angle) / TWO_PI)
