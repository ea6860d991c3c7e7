"""Joint trajectories and the P-III eq. 21 joint controller (docs/methods.md §7.2).

:class:`JointTrajectory` — a straight line in joint space from ``q_start`` to ``q_goal``
with a trapezoidal (or, for short moves, triangular) speed profile on the path parameter
s ∈ [0, 1].  Every joint starts and stops together; the duration is the smallest that
keeps each joint within its own speed and acceleration limits (the slowest joint decides).
A straight line in joint space keeps the tool's orientation change monotone, and the
synchronised stop means no joint is still creeping when the others are settled.

:class:`Pt1JointController` — P-III eq. 21, ``G(s) = K_P / (τ·s + 1)``, per joint:

    e      = q_ref(t) − q
    u_p    = K_P·e + k_ff·q̇_ref(t)                 (k_ff: valve fraction per unit/s)
    u_f   ← u_f + dt/(τ + dt) · (u_p − u_f)         (the first-order lag, backward Euler)
    u      = u_f + sign(u_f)·u_db  where |e| > tol or the reference moves, else 0
    u      ← rate-limited to |Δu| ≤ r·dt, then clamped to ±u_max

The lag smooths the encoder quantisation out of the valve signal; the deadband
compensation opens the valve past its dead zone so that small errors still move the joint;
the rate limit spares the hydraulics pressure shocks.  Pure computation: time is given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["JointTrajectory", "Pt1Params", "Pt1JointController"]

Array = npt.NDArray[np.float64]


def _per_joint(v: float | Sequence[float] | Array, n: int, name: str, *, positive: bool = True) -> Array:
    try:
        a = np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()
    except ValueError:
        raise ValueError(f"{name} must be one number or one per joint ({n}), got {v!r}") from None
    if not np.all(np.isfinite(a)) or (positive and not np.all(a > 0)) or (not positive and not np.all(a >= 0)):
        raise ValueError(
            f"{name} must be {'positive' if positive else 'non-negative'} finite numbers, got {a.tolist()}"
        )
    return a


class JointTrajectory:
    """Synchronised trapezoidal profile from ``q_start`` to ``q_goal`` starting at ``t0_s``."""

    def __init__(
        self,
        q_start: npt.ArrayLike,
        q_goal: npt.ArrayLike,
        max_speed: float | Sequence[float],
        max_accel: float | Sequence[float],
        t0_s: float = 0.0,
    ) -> None:
        self.q_start = np.asarray(q_start, dtype=float).copy()
        self.q_goal = np.asarray(q_goal, dtype=float).copy()
        n = self.q_start.size
        if self.q_start.shape != (n,) or self.q_goal.shape != (n,):
            raise ValueError(
                f"q_start and q_goal must be joint vectors of one length, got {self.q_start.shape}, {self.q_goal.shape}"
            )
        if not (np.all(np.isfinite(self.q_start)) and np.all(np.isfinite(self.q_goal))):
            raise ValueError("q_start and q_goal must be finite")
        vmax = _per_joint(max_speed, n, "max_speed")
        amax = _per_joint(max_accel, n, "max_accel")
        self.t0_s = float(t0_s)
        delta = self.q_goal - self.q_start
        self.delta = delta
        mag = np.abs(delta)
        moving = mag > 0
        if not moving.any():
            self.v_s = self.a_s = 1.0
            self.t_acc = self.t_flat = 0.0
            self.duration_s = 0.0
            return
        # limits on the path parameter s: the joint with the least headroom decides
        v_s = float(np.min(vmax[moving] / mag[moving]))
        a_s = float(np.min(amax[moving] / mag[moving]))
        t_acc = v_s / a_s
        if a_s * t_acc * t_acc >= 1.0:  # never reaches v_s: triangular profile
            t_acc = math.sqrt(1.0 / a_s)
            v_s = a_s * t_acc
            t_flat = 0.0
        else:
            t_flat = (1.0 - a_s * t_acc * t_acc) / v_s
        self.v_s, self.a_s, self.t_acc, self.t_flat = v_s, a_s, t_acc, t_flat
        self.duration_s = 2.0 * t_acc + t_flat

    def _s(self, t: float) -> tuple[float, float]:
        if self.duration_s == 0.0 or t >= self.duration_s:
            return 1.0, 0.0
        if t <= 0.0:
            return 0.0, 0.0
        a, ta, tf = self.a_s, self.t_acc, self.t_flat
        if t < ta:
            return 0.5 * a * t * t, a * t
        if t < ta + tf:
            return 0.5 * a * ta * ta + self.v_s * (t - ta), self.v_s
        r = self.duration_s - t
        return 1.0 - 0.5 * a * r * r, a * r

    def sample(self, t_s: float) -> tuple[Array, Array]:
        """(q_ref, q̇_ref) at time ``t_s`` (held at the ends)."""
        s, sd = self._s(float(t_s) - self.t0_s)
        return self.q_start + s * self.delta, sd * self.delta

    def done(self, t_s: float) -> bool:
        return float(t_s) - self.t0_s >= self.duration_s


@dataclass(frozen=True)
class Pt1Params:
    """Per-joint parameters of eq. 21 (scalars broadcast to every joint)."""

    kp: float | tuple[float, ...] = 2.0  # valve fraction per rad (or m) of error
    time_constant_s: float | tuple[float, ...] = 0.05  # τ of the lag
    feedforward: float | tuple[float, ...] = 0.0  # valve fraction per rad/s (m/s) of reference speed
    deadband_compensation: float | tuple[float, ...] = 0.05
    tolerance: float | tuple[float, ...] = 0.002  # |e| at or below which the valve closes
    max_command: float = 0.6
    rate_limit_per_s: float = 10.0  # largest change of a valve command per second


class Pt1JointController:
    """The eq. 21 controller with its state (the lag and the last command)."""

    def __init__(self, params: Pt1Params, n_joints: int) -> None:
        self.n = n_joints
        self.kp = _per_joint(params.kp, n_joints, "kp")
        self.tau = _per_joint(params.time_constant_s, n_joints, "time_constant_s", positive=False)
        self.ff = _per_joint(params.feedforward, n_joints, "feedforward", positive=False)
        self.udb = _per_joint(params.deadband_compensation, n_joints, "deadband_compensation", positive=False)
        self.tol = _per_joint(params.tolerance, n_joints, "tolerance", positive=False)
        if not (0 < params.max_command <= 1.0):
            raise ValueError(f"max_command must be in (0, 1], got {params.max_command}")
        if not (math.isfinite(params.rate_limit_per_s) and params.rate_limit_per_s > 0):
            raise ValueError(f"rate_limit_per_s must be positive, got {params.rate_limit_per_s}")
        self.umax = float(params.max_command)
        self.rate = float(params.rate_limit_per_s)
        self.u_f = np.zeros(n_joints)
        self.u = np.zeros(n_joints)

    def reset(self) -> None:
        self.u_f[:] = 0.0
        self.u[:] = 0.0

    def step(self, q: Array, q_ref: Array, qd_ref: Array, dt_s: float) -> Array:
        """Valve commands for one tick of ``dt_s`` (0 on the first tick: no lag update)."""
        e = q_ref - q
        u_p = self.kp * e + self.ff * qd_ref
        if dt_s > 0:
            self.u_f += dt_s / (self.tau + dt_s) * (u_p - self.u_f)
        active = (np.abs(e) > self.tol) | (qd_ref != 0.0)
        u = np.where(active, self.u_f + np.sign(self.u_f) * self.udb, 0.0)
        if dt_s > 0:
            step = self.rate * dt_s
            u = np.clip(u, self.u - step, self.u + step)
        np.clip(u, -self.umax, self.umax, out=u)
        self.u[:] = u
        return u.copy()
