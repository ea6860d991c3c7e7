"""Closed-form robot-world-hand-eye calibration ``A_i X = Z B_i`` on time-paired poses.

``A_i = T_base_tcp`` (kinematic TCP), ``X = T_tcp_sensor`` (camera or rigid-body mount),
``Z = T_base_world`` (VO start frame or mocap frame in the base), ``B_i = T_world_sensor``.
This is the full formulation that docs/methods.md §6 (end) names as the fix for the limitation
of P-III: a camera off the TCP axis is modelled, not absorbed into the residual.

Rotation: Shah (2013), "Solving the robot-world/hand-eye calibration problem using the
Kronecker product", J. Mechanisms Robotics 5(3).  ``R_A R_X = R_Z R_B`` is linear in
``vec(R_X), vec(R_Z)`` (column-major vec):

    (I ⊗ R_A) vec(R_X) − (R_Bᵀ ⊗ I) vec(R_Z) = 0

so the stacked 9N × 18 matrix K has the pair as its null vector (the eigenvector of KᵀK
with the smallest eigenvalue), up to one common scale fixed by det R_X = 1; each half is then projected onto
SO(3).  Translation: ``R_A t_X − t_Z = R_Z t_B − t_A``, linear least squares in 6 unknowns.

OpenCV's ``cv2.calibrateRobotWorldHandEye`` solves the same problem (SHAH, LI); it is a
test cross-check only, because its conventions differ (see the tests) and because the
robust solver needs the closed form on its own poses as an initial guess without a round
trip through OpenCV's argument lists.  Pure computation: numpy only.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from core.calibration.trajectory import CalibrationInputError, DegenerateMotionError

__all__ = ["solve_ax_zb", "project_to_so3", "MIN_POSES"]

#: Fewest pose pairs for a unique solution (two relative rotations about non-parallel axes).
MIN_POSES = 3

#: The second-smallest singular value of the rotation system below this fraction of the
#: largest means a second null vector, i.e. the rotations do not fix X and Z (the values are
#: square roots of eigenvalues of KᵀK, accurate to about √eps relative, hence not 1e-12).
_NULL_SPACE_TOL = 1e-6


def _check_poses(M: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    try:
        M = np.asarray(M, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationInputError(f"solve_ax_zb: {name} must be a numeric (N, 4, 4) array") from None
    if M.ndim != 3 or M.shape[1:] != (4, 4):
        raise CalibrationInputError(f"solve_ax_zb: {name} must have shape (N, 4, 4), got {M.shape}")
    if not np.isfinite(M).all():
        bad = int(np.flatnonzero(~np.isfinite(M).all(axis=(1, 2)))[0])
        raise CalibrationInputError(f"solve_ax_zb: {name}[{bad}] has NaN or infinite entries")
    return M


def project_to_so3(M: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The rotation nearest to the 3x3 matrix ``M`` in the Frobenius norm (SVD, det +1)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R: npt.NDArray[np.float64] = U @ D @ Vt  # svd's U, Vt are typed dtype[Any]
    return R


def solve_ax_zb(A: npt.ArrayLike, B: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Closed-form ``X, Z`` (4x4 each) with ``A[i] @ X ≈ Z @ B[i]`` in the least-squares sense.

    ``A``, ``B``: (N, 4, 4), paired by index, N ≥ 3.  Units of length are whatever the
    inputs use (the translation step is linear in them).  Raises
    :class:`CalibrationInputError` on wrong shapes, NaN or too few poses, and
    :class:`DegenerateMotionError` when the rotations leave a family of solutions (e.g. all
    rotations about one axis).
    """
    A = _check_poses(A, "A")
    B = _check_poses(B, "B")
    if len(A) != len(B):
        raise CalibrationInputError(f"solve_ax_zb: A has {len(A)} poses and B has {len(B)}; they must be paired")
    n = len(A)
    if n < MIN_POSES:
        raise CalibrationInputError(f"solve_ax_zb: {n} pose pairs, at least {MIN_POSES} are needed")
    RA, tA = A[:, :3, :3], A[:, :3, 3]
    RB, tB = B[:, :3, :3], B[:, :3, 3]

    eye = np.eye(3)
    # K_i = [I ⊗ R_A_i, −(R_B_iᵀ ⊗ I)] built with einsum (np.kron does not batch)
    K_X = np.einsum("ij,nkl->nikjl", eye, RA).reshape(n, 9, 9)
    K_Z = -np.einsum("nji,kl->nikjl", RB, eye).reshape(n, 9, 9)
    K = np.concatenate([K_X, K_Z], axis=2).reshape(9 * n, 18)
    # eigen-decomposition of the 18x18 KᵀK instead of the SVD of the 9N x 18 K: the same
    # null vector, far cheaper for thousands of poses (the squared conditioning is harmless
    # here: the gap to the null space is wide whenever the motion is not degenerate)
    eigval, eigvec = np.linalg.eigh(K.T @ K)
    s = np.sqrt(np.clip(eigval[::-1], 0.0, None))  # singular values of K, largest first
    if s[-2] < _NULL_SPACE_TOL * s[0]:
        raise DegenerateMotionError(
            "solve_ax_zb: the rotations do not determine X and Z (a second null vector of the rotation "
            f"system, singular values {s[-2]:.2e} and {s[-1]:.2e} against {s[0]:.2e}); the motion must "
            "rotate about at least two non-parallel axes"
        )
    v = eigvec[:, 0]
    RX_raw = v[:9].reshape(3, 3, order="F")
    RZ_raw = v[9:].reshape(3, 3, order="F")
    det = np.linalg.det(RX_raw)
    if abs(det) < 1e-12:
        raise DegenerateMotionError(
            "solve_ax_zb: the rotation null vector is singular; the motion does not determine the rotation of X"
        )
    scale = np.sign(det) * abs(det) ** (-1.0 / 3.0)
    RX = project_to_so3(scale * RX_raw)
    RZ = project_to_so3(scale * RZ_raw)

    # R_A t_X − t_Z = R_Z t_B − t_A, stacked over the poses
    M = np.concatenate([RA, np.broadcast_to(-eye, (n, 3, 3))], axis=2).reshape(3 * n, 6)
    rhs = (np.einsum("ij,nj->ni", RZ, tB) - tA).reshape(3 * n)
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)

    X = np.eye(4)
    X[:3, :3], X[:3, 3] = RX, sol[:3]
    Z = np.eye(4)
    Z[:3, :3], Z[:3, 3] = RZ, sol[3:]
    return X, Z
