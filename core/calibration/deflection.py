"""Quasi-static gravity bending of a long-reach boom, as a calibration model.

Long booms droop under their own weight and the payload; at full reach this is centimetres
and dominates the error budget of the kinematic TCP.  The thesis names structural
flexibility and bending among the non-kinematic errors of HDLR manipulators (Introduction)
and blames them for the centimetre residuals of its point-set calibration (P-III, results:
"the bending of the manipulator is witnessed especially in the X-axis orientations");
industry compensates it with "static compensation computations" (Discussion), which is
what this is.

The model is the one the simulated plant uses (``sim_drivers.plant.BendingParams`` and
``Plant._update_pose``), written here again because ``core`` must not import
``sim_drivers``; the plant could call :meth:`GravityDeflection.correction` instead of its
own loop (same equations, same joint order).

For each bending joint k (revolute; lift and tilt by default) with axis ``z_k`` through the
point ``o_k`` (DH frame k of the rigid chain at q), the gravity moment of the weight W
lumped at the TCP is ``M_k = z_k · (r_k × (0, 0, −W)) = W · lever_k`` with ``r_k = p_tcp −
o_k`` and ``lever_k = z_k,y r_k,x − z_k,x r_k,y`` (the horizontal lever, m).  The joint
yields by ``θ_k = c_k M_k = p_k · lever_k``: the parameters are the products
``p_k = c_k · W`` [rad per metre of lever], all that the data can tell apart (compliance
and weight only appear together).  The bent TCP is ``D · T_rigid`` with ``D = B_1 · B_2``
(chain order), each ``B_k`` the rotation by θ_k about its axis in the rigid pose; moments
are taken in the rigid pose (deflections are small).  The base z axis must point up.

Derivative (used for the Jacobian of the robust solver): ``∂(D·T)/∂p_k`` is the spatial
twist about the unit axis ``ω_k`` through ``c_k`` times ``lever_k``, where for the first
joint ``(ω, c) = (z_1, o_1)`` and for the second ``(B_1 z_2, B_1 o_2)`` (its axis as moved
by ``B_1``): a point moves by ``ω × (p − c)`` and a rotation by ``[ω]× R`` per radian.
Pure computation: numpy only.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from core.kinematics import DHChain, JointType

__all__ = ["GravityDeflection", "axis_rotations"]

#: What the bending depends on at q (see :meth:`GravityDeflection.geometry`): rigid TCP poses (N, 4, 4), bending
#: axes and points (N, k, 3), horizontal levers (N, k).
Geometry = tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]


def axis_rotations(
    axis: npt.NDArray[np.float64], point: npt.NDArray[np.float64], angle: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """(N, 4, 4) rotations by ``angle`` (N,) about unit axes (N, 3) through points (N, 3)."""
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    c, s = np.cos(angle), np.sin(angle)
    v = 1.0 - c
    T = np.zeros((len(angle), 4, 4))
    R = T[:, :3, :3]
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = c + v * x * x, v * x * y - s * z, v * x * z + s * y
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = v * x * y + s * z, c + v * y * y, v * y * z - s * x
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = v * x * z - s * y, v * y * z + s * x, c + v * z * z
    T[:, :3, 3] = point - np.einsum("nij,nj->ni", R, point)
    T[:, 3, 3] = 1.0
    return T


class GravityDeflection:
    """Gravity bending at the lift and tilt joints of a nominal DH chain.

    ``lift_joint`` / ``tilt_joint``: 0-based joint indices (revolute); ``tilt_joint`` may be
    None for a single bending joint.  ``params`` are ``(c_lift·W, c_tilt·W)`` [rad/m] in the
    length unit of the chain (the chain and the poses it is applied to must share it).
    """

    def __init__(self, chain: DHChain, lift_joint: int = 1, tilt_joint: int | None = 2) -> None:
        if not isinstance(chain, DHChain):
            raise ValueError(f"GravityDeflection: chain must be a core.kinematics.DHChain, got {type(chain).__name__}")
        named = [("lift_joint", lift_joint)] + ([("tilt_joint", tilt_joint)] if tilt_joint is not None else [])
        for label, idx in named:
            if not isinstance(idx, (int, np.integer)) or isinstance(idx, bool) or not 0 <= idx < chain.n_joints:
                raise ValueError(
                    f"GravityDeflection: {label} = {idx!r} is not a joint index of the "
                    f"{chain.n_joints}-joint chain {list(chain.names)}"
                )
            if chain.joints[idx].type is not JointType.REVOLUTE:
                raise ValueError(f"GravityDeflection: {label} {idx} ({chain.names[idx]!r}) is not revolute")
        if tilt_joint is not None and tilt_joint == lift_joint:
            raise ValueError(f"GravityDeflection: lift_joint and tilt_joint are the same joint ({lift_joint})")
        self.chain = chain
        self.lift_joint = int(lift_joint)
        self.tilt_joint = None if tilt_joint is None else int(tilt_joint)
        self.param_names: tuple[str, ...] = ("lift", "tilt") if tilt_joint is not None else ("lift",)
        self._joints = tuple(sorted(i for _, i in named))  # chain order, as the plant applies them
        # slot of each chain-ordered bending joint in the params vector
        slots = {self.lift_joint: 0}
        if self.tilt_joint is not None:
            slots[self.tilt_joint] = 1
        self._slots = tuple(slots[i] for i in self._joints)
        self._T_last_tcp = chain.T_last_tcp

    @property
    def n_params(self) -> int:
        return len(self.param_names)

    def _check_q(self, q: npt.ArrayLike | None) -> npt.NDArray[np.float64]:  # None: ValueError below
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != self.chain.n_joints:
            raise ValueError(f"GravityDeflection: q must have shape (N, {self.chain.n_joints}), got {q.shape}")
        return q

    def _check_params(self, params: npt.ArrayLike) -> npt.NDArray[np.float64]:
        params = np.asarray(params, dtype=float)
        if params.shape != (self.n_params,) or not np.isfinite(params).all():
            raise ValueError(
                f"GravityDeflection: params must be {self.n_params} finite numbers "
                f"{self.param_names} [rad/m], got {params!r}"
            )
        return params

    def rigid_poses(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Nominal rigid TCP poses ``T_base_tcp`` (N, 4, 4)."""
        return self.chain.forward(self._check_q(q))

    def levers(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Horizontal levers (N, n_params) [m] of the TCP about each bending axis, params order."""
        _, _, _, lev = self._geometry(self._check_q(q))
        out = np.empty_like(lev)
        out[:, list(self._slots)] = lev
        return out

    def geometry(self, q: npt.ArrayLike) -> Geometry:
        """What the bending depends on at q, independent of the parameters (cache it when q is
        fixed): rigid TCP poses (N, 4, 4), the bending axes and points (N, k, 3) and horizontal
        levers (N, k), chain order."""
        return self._geometry(self._check_q(q))

    def _geometry(self, q: npt.NDArray[np.float64]) -> Geometry:
        F = self.chain.frames(q)
        T = F[:, -1] @ self._T_last_tcp
        Fk = F[:, list(self._joints)]  # (N, k, 4, 4): the bending joints, chain order
        z = Fk[..., :3, 2]
        o = Fk[..., :3, 3]
        r = T[:, None, :3, 3] - o
        lever = z[..., 1] * r[..., 0] - z[..., 0] * r[..., 1]
        return T, z, o, lever

    def correction_and_twists(
        self, q: npt.ArrayLike | None, params: npt.ArrayLike, geometry: Geometry | None = None
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """``(D, ω, c, lever)``: the corrections D (N, 4, 4) with ``T_bent = D · T_rigid``, and
        for each parameter (params order) the unit twist axis ω (N, k, 3) through c (N, k, 3)
        and the lever (N, k) so that ``∂(D·T)/∂p_k = lever_k · twist(ω_k, c_k) · D·T``.
        ``geometry``: the output of :meth:`geometry` at the same q, to skip the chain (q is then not read)."""
        params = self._check_params(params)
        if geometry is None:
            geometry = self._geometry(self._check_q(q))
        _, z, o, lever = geometry
        N, k = lever.shape
        D = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
        axes = np.empty((N, k, 3))
        points = np.empty((N, k, 3))
        levers = np.empty((N, k))
        for j in range(k):  # chain order: D = B_1 · B_2; axis j as moved by the B's before it
            slot = self._slots[j]
            axes[:, slot] = np.einsum("nij,nj->ni", D[:, :3, :3], z[:, j])
            points[:, slot] = np.einsum("nij,nj->ni", D[:, :3, :3], o[:, j]) + D[:, :3, 3]
            levers[:, slot] = lever[:, j]
            D = D @ axis_rotations(z[:, j], o[:, j], params[slot] * lever[:, j])
        return D, axes, points, levers

    def correction(self, q: npt.ArrayLike, params: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """``D`` (N, 4, 4): the bent TCP is ``D · T_rigid``."""
        return self.correction_and_twists(q, params)[0]

    def tcp_poses(self, q: npt.ArrayLike, params: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Bent TCP poses ``T_base_tcp`` (N, 4, 4) at joint positions q (N, n)."""
        geometry = self._geometry(self._check_q(q))
        return self.correction_and_twists(q, params, geometry)[0] @ geometry[0]
