"""Forward kinematics of serial manipulators in standard Denavit–Hartenberg form.

docs/methods.md §1 (P-I eq. 1–2, P-II eq. 1–2, P-III eq. 19–20):

    T_i = Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)
    T_base_tcp = T_base_root · T_1 · … · T_n · T_last_tcp

with, for a revolute joint, ``θ_i = theta + offset + q_i`` and ``d_i = d``; for a prismatic
joint (extension boom), ``d_i = d + offset + q_i`` and ``θ_i = theta``. Joint types,
offsets (e.g. the +π/2 of the HIAB tilt joint) and parameters are configuration; this
module only computes.

Single-pose calls (``q`` of shape (n,)) take a scalar path on Python floats (math.cos/sin,
no numpy temporaries but the result); batches ``q`` (..., n) take a vectorised numpy path.
Pure computation: numpy only, no I/O, no state beyond the immutable chain parameters.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, overload

import numpy as np
import numpy.typing as npt

from core.se3 import check_rigid_transform

__all__ = ["JointType", "DHJoint", "DHChain", "MAX_JOINTS"]

#: Longest chain accepted (mining booms have up to 8 joints, docs/methods.md §1).
MAX_JOINTS = 8

#: Scalar-path parameters of one joint: (prismatic, θ constant part, d constant part, a, cos α, sin α,
#: cos θ, sin θ); see DHChain.__init__.
_JointParams = tuple[bool, float, float, float, float, float, float, float]
#: A 3x4 block of a transform, row-major floats (12 values).
_Rows = tuple[float, ...]


class JointType(enum.StrEnum):
    """Joint kind: the joint variable is θ (revolute, rad) or d (prismatic, m)."""

    REVOLUTE = "revolute"
    PRISMATIC = "prismatic"


@dataclass(frozen=True)
class DHJoint:
    """One row of a standard DH table (docs/methods.md §1).

    ``theta`` and ``d`` are the constant parts; the joint variable plus ``offset`` is added
    to θ (revolute) or d (prismatic). ``lower``/``upper`` are joint limits in the joint
    variable's units (q, before the offset); :meth:`DHChain.forward` does not enforce
    them, :meth:`DHChain.within_limits` checks them. ``type`` also accepts the strings
    ``"revolute"`` / ``"prismatic"`` (from a config file).
    """

    name: str
    type: JointType = JointType.REVOLUTE
    alpha: float = 0.0  # rad
    a: float = 0.0  # m
    theta: float = 0.0  # rad, constant part (for a prismatic joint the whole theta)
    d: float = 0.0  # m, constant part (for a revolute joint the whole d)
    offset: float = 0.0  # added to the joint variable (rad or m)
    lower: float = -math.inf
    upper: float = math.inf

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"DH joint name must be a non-empty string, got {self.name!r}")
        try:
            jt = JointType(self.type)
        except ValueError:
            raise ValueError(
                f"DH joint {self.name!r}: type must be one of {[t.value for t in JointType]}, got {self.type!r}"
            ) from None
        object.__setattr__(self, "type", jt)
        for field in ("alpha", "a", "theta", "d", "offset", "lower", "upper"):
            raw = getattr(self, field)
            try:
                value = float(raw)
            except (TypeError, ValueError):
                raise ValueError(f"DH joint {self.name!r}: {field} must be a number, got {raw!r}") from None
            if math.isnan(value) or (field not in ("lower", "upper") and not math.isfinite(value)):
                raise ValueError(f"DH joint {self.name!r}: {field} must be finite, got {value}")
            object.__setattr__(self, field, value)
        if self.lower > self.upper:
            raise ValueError(f"DH joint {self.name!r}: lower limit {self.lower} is above upper limit {self.upper}")


def _check_rigid(T: npt.ArrayLike | None, name: str) -> npt.NDArray[np.float64]:
    return np.eye(4) if T is None else check_rigid_transform(T, name)


class DHChain:
    """A serial chain of 1 to 8 DH joints between a base frame and a TCP.

    ``T_base_root`` (default identity) places the DH frame 0 in the base frame;
    ``T_last_tcp`` (default identity) places the TCP in the last DH frame n. Both must be
    rigid 4x4 transforms. Instances are immutable; :meth:`with_joints` makes a copy with
    other DH parameters.
    """

    def __init__(
        self,
        joints: Sequence[DHJoint],
        T_base_root: npt.ArrayLike | None = None,
        T_last_tcp: npt.ArrayLike | None = None,
    ) -> None:
        joints = tuple(joints)
        n = len(joints)
        if not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"a DH chain needs 1 to {MAX_JOINTS} joints, got {n}")
        for k, j in enumerate(joints):
            if not isinstance(j, DHJoint):
                raise ValueError(f"joint #{k} is not a DHJoint: {j!r}")
        names = tuple(j.name for j in joints)
        dup = sorted({x for x in names if names.count(x) > 1})
        if dup:
            raise ValueError(f"DH joint names must be unique; repeated: {dup}")
        self._joints = joints
        self.n_joints: int = n
        self.names: tuple[str, ...] = names
        self._T_base_root = _check_rigid(T_base_root, "T_base_root")
        self._T_last_tcp = _check_rigid(T_last_tcp, "T_last_tcp")
        self._T_base_root.setflags(write=False)
        self._T_last_tcp.setflags(write=False)
        self._base_rows: _Rows = tuple(self._T_base_root[:3].ravel().tolist())
        self._base_identity = bool(np.array_equal(self._T_base_root, np.eye(4)))
        self._tcp_rows: _Rows | None = (
            None if np.array_equal(self._T_last_tcp, np.eye(4)) else tuple(self._T_last_tcp[:3].ravel().tolist())
        )

        # scalar-path parameters, one tuple per joint
        params: list[_JointParams] = []
        for j in joints:
            prism = j.type is JointType.PRISMATIC
            params.append(
                (
                    prism,
                    j.theta if prism else j.theta + j.offset,  # θ constant part
                    j.d + j.offset if prism else j.d,  # d constant part
                    j.a,
                    math.cos(j.alpha),
                    math.sin(j.alpha),
                    math.cos(j.theta),
                    math.sin(j.theta),  # used when prismatic
                )
            )
        self._params = tuple(params)
        # vectorised-path parameters
        self._prism = np.array([p[0] for p in params], dtype=bool)
        self._th0 = np.array([p[1] for p in params])
        self._d0 = np.array([p[2] for p in params])
        self._a = np.array([j.a for j in joints])
        self._ca = np.array([p[4] for p in params])
        self._sa = np.array([p[5] for p in params])
        self._lower = np.array([j.lower for j in joints])
        self._upper = np.array([j.upper for j in joints])

    # ------------------------------------------------------------------ accessors
    @property
    def joints(self) -> tuple[DHJoint, ...]:
        return self._joints

    @property
    def T_base_root(self) -> npt.NDArray[np.float64]:
        return self._T_base_root.copy()

    @property
    def T_last_tcp(self) -> npt.NDArray[np.float64]:
        return self._T_last_tcp.copy()

    def with_joints(self, joints: Sequence[DHJoint]) -> DHChain:
        """A new chain with other DH joints and the same T_base_root / T_last_tcp."""
        return DHChain(joints, self._T_base_root, self._T_last_tcp)

    def __repr__(self) -> str:
        return f"DHChain({self.n_joints} joints: {', '.join(self.names)})"

    # ------------------------------------------------------------------ validation
    def _check_q(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        n = self.n_joints
        if not (type(q) is np.ndarray and q.dtype == np.float64):
            try:
                q = np.asarray(q, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"joint vector q: expected numbers of shape ({n},) or (..., {n}), got {q!r}") from None
        if q.ndim == 0 or q.shape[-1] != n:
            raise ValueError(
                f"joint vector q: expected shape ({n},) or (..., {n}) for "
                f"joints {list(self.names)}, got shape {q.shape}"
            )
        return q

    def _bad_joint(self, q: npt.NDArray[np.float64]) -> ValueError:
        bad = np.argwhere(~np.isfinite(q))[0]
        i = int(bad[-1])
        where = f" at batch index {tuple(int(b) for b in bad[:-1])}" if q.ndim > 1 else ""
        return ValueError(
            f"joint vector q: joint {i} ({self.names[i]!r}) is {q[tuple(bad)]}{where}; joint values must be finite"
        )

    # ------------------------------------------------------------------ scalar path
    @overload
    def _chain_1d(self, ql: list[float], keep_frames: Literal[True]) -> tuple[_Rows, list[_Rows]]: ...
    @overload
    def _chain_1d(self, ql: list[float], keep_frames: Literal[False]) -> tuple[_Rows, None]: ...
    def _chain_1d(self, ql: list[float], keep_frames: bool) -> tuple[_Rows, list[_Rows] | None]:
        """Rows (3x4, row-major floats) of T_base_root·T_1…T_n, and optionally of every
        intermediate frame. ``ql`` is a list of n finite floats."""
        frames: list[_Rows] | None = [self._base_rows] if keep_frames else None
        cos, sin = math.cos, math.sin
        joints = zip(self._params, ql)
        if self._base_identity:  # rows of T_1 directly: saves one 3x4 product
            (prism, th0, d0, a, ca, sa, ctf, stf), qi = next(joints)
            if prism:
                ct, st, d = ctf, stf, d0 + qi
            else:
                th = th0 + qi
                ct, st, d = cos(th), sin(th), d0
            r00, r01, r02, r03 = ct, -st * ca, st * sa, a * ct
            r10, r11, r12, r13 = st, ct * ca, -ct * sa, a * st
            r20, r21, r22, r23 = 0.0, sa, ca, d
            if frames is not None:  # keep_frames
                frames.append((r00, r01, r02, r03, r10, r11, r12, r13, r20, r21, r22, r23))
        else:
            r00, r01, r02, r03, r10, r11, r12, r13, r20, r21, r22, r23 = self._base_rows
        for (prism, th0, d0, a, ca, sa, ctf, stf), qi in joints:
            if prism:
                ct, st, d = ctf, stf, d0 + qi
            else:
                th = th0 + qi
                ct, st, d = cos(th), sin(th), d0
            # row · [[ct, -st ca, st sa, a ct], [st, ct ca, -ct sa, a st], [0, sa, ca, d]]
            u, v = r00 * ct + r01 * st, r01 * ct - r00 * st
            r00, r01, r02, r03 = u, v * ca + r02 * sa, r02 * ca - v * sa, a * u + d * r02 + r03
            u, v = r10 * ct + r11 * st, r11 * ct - r10 * st
            r10, r11, r12, r13 = u, v * ca + r12 * sa, r12 * ca - v * sa, a * u + d * r12 + r13
            u, v = r20 * ct + r21 * st, r21 * ct - r20 * st
            r20, r21, r22, r23 = u, v * ca + r22 * sa, r22 * ca - v * sa, a * u + d * r22 + r23
            if frames is not None:  # keep_frames
                frames.append((r00, r01, r02, r03, r10, r11, r12, r13, r20, r21, r22, r23))
        return (r00, r01, r02, r03, r10, r11, r12, r13, r20, r21, r22, r23), frames

    def _tcp_1d(self, rows: Sequence[float]) -> Sequence[float]:
        t = self._tcp_rows
        if t is None:
            return rows
        t00, t01, t02, t03, t10, t11, t12, t13, t20, t21, t22, t23 = t
        out: list[float] = []
        for k in (0, 4, 8):
            x, y, z, w = rows[k], rows[k + 1], rows[k + 2], rows[k + 3]
            out += (
                x * t00 + y * t10 + z * t20,
                x * t01 + y * t11 + z * t21,
                x * t02 + y * t12 + z * t22,
                x * t03 + y * t13 + z * t23 + w,
            )
        return out

    def _list_1d(self, q: npt.NDArray[np.float64]) -> list[float]:
        ql: list[float] = q.tolist()
        if not math.isfinite(sum(ql)):
            if not np.isfinite(q).all():
                raise self._bad_joint(q)
        return ql

    # ------------------------------------------------------------------ batch path
    def _dh_batch(self, q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """DH link transforms (..., n, 4, 4) for q (..., n)."""
        theta = np.where(self._prism, self._th0, self._th0 + q)
        d = np.where(self._prism, self._d0 + q, self._d0)
        ct, st = np.cos(theta), np.sin(theta)
        ca, sa, a = self._ca, self._sa, self._a
        A = np.zeros(q.shape + (4, 4))
        A[..., 0, 0] = ct
        A[..., 0, 1] = -st * ca
        A[..., 0, 2] = st * sa
        A[..., 0, 3] = a * ct
        A[..., 1, 0] = st
        A[..., 1, 1] = ct * ca
        A[..., 1, 2] = -ct * sa
        A[..., 1, 3] = a * st
        A[..., 2, 1] = sa
        A[..., 2, 2] = ca
        A[..., 2, 3] = d
        A[..., 3, 3] = 1.0
        return A

    def _frames_batch(self, q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        A = self._dh_batch(q)
        F = np.empty(q.shape[:-1] + (self.n_joints + 1, 4, 4))
        F[..., 0, :, :] = self._T_base_root
        T = self._T_base_root
        for i in range(self.n_joints):
            T = T @ A[..., i, :, :]
            F[..., i + 1, :, :] = T
        return F

    # ------------------------------------------------------------------ public API
    def forward_rows(self, ql: list[float]) -> Sequence[float]:
        """The first three rows of ``T_base_tcp`` (12 floats, row-major) for ``ql``, a list of
        n finite floats: :meth:`forward` without the checks and without allocating an array,
        for the per-tick path that has checked its joints already."""
        rows, _ = self._chain_1d(ql, False)
        return self._tcp_1d(rows)

    def forward(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """TCP pose ``T_base_tcp``: (4, 4) for q of shape (n,), (..., 4, 4) for (..., n).

        Joint limits are not enforced. ValueError on a wrong q shape or a non-finite joint
        value (the message names the joint).
        """
        q = self._check_q(q)
        if q.ndim == 1:
            rows, _ = self._chain_1d(self._list_1d(q), False)
            tcp = self._tcp_1d(rows)
            return np.array((*tcp, 0.0, 0.0, 0.0, 1.0)).reshape(4, 4)
        if not np.isfinite(q).all():
            raise self._bad_joint(q)
        A = self._dh_batch(q)
        T = self._T_base_root
        for i in range(self.n_joints):
            T = T @ A[..., i, :, :]
        return T @ self._T_last_tcp

    def frames(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """All DH frames in the base frame: (..., n+1, 4, 4).

        Index 0 is ``T_base_root`` (DH frame 0); index i (1…n) is
        ``T_base_root · T_1 · … · T_i`` (DH frame i, after joint i). ``T_last_tcp`` is
        *not* applied: ``frames(q)[..., -1, :, :] @ T_last_tcp == forward(q)``.
        """
        q = self._check_q(q)
        if q.ndim == 1:
            _, fr = self._chain_1d(self._list_1d(q), True)
            F = np.empty((self.n_joints + 1, 4, 4))
            F[:, :3, :] = np.array(fr).reshape(-1, 3, 4)
            F[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
            return F
        if not np.isfinite(q).all():
            raise self._bad_joint(q)
        return self._frames_batch(q)

    def jacobian(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Geometric Jacobian at the TCP in the base frame: (6, n), or (..., 6, n).

        Rows are ``[v; ω]`` (linear velocity of the TCP origin, then angular velocity),
        so ``[v; ω] = J · q̇``. Column i uses the z axis ``z_{i-1}`` and origin
        ``p_{i-1}`` of DH frame i−1 (``frames(q)[..., i-1]``): revolute
        ``[z_{i-1} × (p_tcp − p_{i-1}); z_{i-1}]``, prismatic ``[z_{i-1}; 0]``.
        """
        q = self._check_q(q)
        if q.ndim == 1:
            rows, fr = self._chain_1d(self._list_1d(q), True)
            tcp = self._tcp_1d(rows)
            px, py, pz = tcp[3], tcp[7], tcp[11]
            cols = []
            for par, f in zip(self._params, fr):  # f: DH frame i-1 for joint i
                zx, zy, zz = f[2], f[6], f[10]
                if par[0]:
                    cols.append((zx, zy, zz, 0.0, 0.0, 0.0))
                else:
                    dx, dy, dz = px - f[3], py - f[7], pz - f[11]
                    cols.append((zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx, zx, zy, zz))
            return np.array(cols).T.copy()
        if not np.isfinite(q).all():
            raise self._bad_joint(q)
        F = self._frames_batch(q)
        n = self.n_joints
        T_tcp = F[..., n, :, :] @ self._T_last_tcp
        z = F[..., :n, :3, 2]  # (..., n, 3)
        p = F[..., :n, :3, 3]
        p_tcp = T_tcp[..., None, :3, 3]  # (..., 1, 3)
        rev = ~self._prism[:, None]  # (n, 1)
        Jv = np.where(rev, np.cross(z, p_tcp - p), z)
        Jw = np.where(rev, z, 0.0)
        return np.swapaxes(np.concatenate([Jv, Jw], axis=-1), -1, -2)

    def within_limits(self, q: npt.ArrayLike) -> bool | npt.NDArray[np.bool_]:
        """True where every joint satisfies ``lower <= q_i <= upper`` (inclusive): a bool
        for q (n,), a bool array (...) for q (..., n). ValueError on non-finite q."""
        q = self._check_q(q)
        if not np.isfinite(q).all():
            raise self._bad_joint(q)
        ok = np.all((q >= self._lower) & (q <= self._upper), axis=-1)
        return bool(ok) if q.ndim == 1 else ok
