"""Inverse kinematics of a DH chain: damped least squares with joint limits (docs/methods.md §7.1).

``solve_ik(chain, q_start, p_goal)`` finds joint values that put a point fixed on the TCP
(``point_tcp``, e.g. the tool tip) at ``p_goal`` in ``base``, optionally with a tool axis
(``axis_tcp``, a unit vector in the TCP frame) pointing along ``axis_goal``.  The answer is
an :class:`IKResult`: ``reachable`` False with the reason in words when no solution within
the tolerances exists inside the joint limits -- never a wrong answer passed off as one.

Method (Levenberg–Marquardt-damped least squares, Wampler / Buss):

    e  = [p_goal − p(q);  w_axis · (a(q) × a_goal)]          (position m; axis rad)
    J  = [J_point;  w_axis · P_a · J_ω]                      P_a = I − a aᵀ: spin is free
    Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e

Joint limits by projection with an active set: a step is clipped to the limits, and a
joint that sits on a limit and is pushed outwards is taken out of J for the next step, so
the other joints take the motion.  λ adapts (halved after a step that reduced the error,
quadrupled and the step refused otherwise), which makes the last iterations Gauss–Newton
and the result exact to ≪ 1e-6 m.  A local minimum against a limit is not a proof of
unreachability: the solver restarts from the limits' mid-range and from fixed blends of it
with the start before it says "unreachable", and keeps the solution nearest ``q_start``.
Pure computation, deterministic: no random numbers, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.kinematics import DHChain

__all__ = ["IKResult", "solve_ik", "point_jacobian"]

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class IKResult:
    """``q`` the best joint vector found (inside the limits); ``reachable`` whether it meets
    the tolerances; ``position_error_m`` / ``axis_error_rad`` its remaining errors;
    ``reason`` why not, in words (empty when reachable)."""

    q: Array
    reachable: bool
    position_error_m: float
    axis_error_rad: float
    iterations: int
    reason: str = ""


def _vec3(v: npt.ArrayLike, name: str) -> Array:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {np.asarray(v).tolist()!r}")
    return a


def _unit(v: npt.ArrayLike, name: str) -> Array:
    a = _vec3(v, name)
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise ValueError(f"{name} must be a non-zero direction, got {a.tolist()}")
    return a / n


def point_jacobian(chain: DHChain, q: Array, point_tcp: Array) -> tuple[Array, Array, Array, Array]:
    """(T_base_tcp, p_point in base, J_point (3, n), J_ω (3, n)) at ``q``: the linear
    velocity of a point fixed on the TCP is ``v_tcp + ω × r``, r = R_base_tcp · point_tcp."""
    T = chain.forward(q)
    J = chain.jacobian(q)
    r = T[:3, :3] @ point_tcp
    Jw = J[3:]
    Jv = J[:3] - np.cross(r, Jw, axisb=0, axisc=0)  # ω × r = −r × ω
    return T, T[:3, 3] + r, Jv, Jw


def solve_ik(
    chain: DHChain,
    q_start: npt.ArrayLike,
    p_goal: npt.ArrayLike,
    *,
    point_tcp: npt.ArrayLike = (0.0, 0.0, 0.0),
    axis_goal: npt.ArrayLike | None = None,
    axis_tcp: npt.ArrayLike = (0.0, 0.0, 1.0),
    axis_weight_m: float = 1.0,
    position_tolerance_m: float = 1e-7,
    axis_tolerance_rad: float = 1e-6,
    max_iterations: int = 200,
    restarts: int = 4,
) -> IKResult:
    """Joint values putting ``point_tcp`` at ``p_goal`` (and ``axis_tcp`` along ``axis_goal``).

    ``axis_weight_m`` turns the axis error (rad) into metres for the least-squares balance
    (about the distance over which an angle error matters, here 1 m).  ValueError on
    malformed input (naming it); an unreachable goal is an answer, not an exception.
    """
    n = chain.n_joints
    q0 = np.asarray(q_start, dtype=float)
    if q0.shape != (n,) or not np.all(np.isfinite(q0)):
        raise ValueError(f"q_start must be {n} finite joint values, got {np.asarray(q_start).tolist()!r}")
    goal = _vec3(p_goal, "p_goal")
    point = _vec3(point_tcp, "point_tcp")
    a_goal = None if axis_goal is None else _unit(axis_goal, "axis_goal")
    a_tcp = _unit(axis_tcp, "axis_tcp")
    for name, value in (
        ("axis_weight_m", axis_weight_m),
        ("position_tolerance_m", position_tolerance_m),
        ("axis_tolerance_rad", axis_tolerance_rad),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    if max_iterations < 1 or restarts < 0:
        raise ValueError(f"max_iterations must be >= 1 and restarts >= 0, got {max_iterations}, {restarts}")
    lower = np.array([j.lower for j in chain.joints])
    upper = np.array([j.upper for j in chain.joints])
    q0 = np.clip(q0, lower, upper)

    starts = [q0]
    mid = np.where(np.isfinite(lower) & np.isfinite(upper), 0.5 * (lower + upper), q0)
    for k in range(restarts):
        # fixed blends between the start and the mid-range, then the mid-range itself:
        # deterministic, and each one further from a limit the start may be stuck on
        w = (k + 1) / restarts
        starts.append((1.0 - w) * q0 + w * mid)

    best: IKResult | None = None
    total = 0
    for s in starts:
        res = _solve_from(chain, s, goal, point, a_goal, a_tcp, axis_weight_m, lower, upper, max_iterations)
        total += res.iterations
        ok = res.position_error_m <= position_tolerance_m and res.axis_error_rad <= axis_tolerance_rad
        res = IKResult(res.q, ok, res.position_error_m, res.axis_error_rad, total)
        if ok:
            if best is None or not best.reachable or _dist(res.q, q0) < _dist(best.q, q0):
                best = res
            if _dist(res.q, q0) < 1.0:  # near the start: the one a move wants; stop searching
                break
        elif best is None or (not best.reachable and _cost(res, axis_weight_m) < _cost(best, axis_weight_m)):
            best = res
    assert best is not None  # starts is never empty
    if best.reachable:
        return IKResult(best.q, True, best.position_error_m, best.axis_error_rad, total)
    reason = (
        f"unreachable: best solution within the joint limits is {best.position_error_m * 1000:.1f} mm"
        f" from the goal (tolerance {position_tolerance_m * 1000:.3g} mm)"
    )
    if a_goal is not None:
        reason += f" with the tool axis {math.degrees(best.axis_error_rad):.2f}° off"
    return IKResult(best.q, False, best.position_error_m, best.axis_error_rad, total, reason)


def _dist(a: Array, b: Array) -> float:
    return float(np.linalg.norm(a - b))


def _cost(r: IKResult, w: float) -> float:
    return r.position_error_m**2 + (w * r.axis_error_rad) ** 2


def _solve_from(
    chain: DHChain,
    q: Array,
    goal: Array,
    point: Array,
    a_goal: Array | None,
    a_tcp: Array,
    w: float,
    lower: Array,
    upper: Array,
    max_iterations: int,
) -> IKResult:
    def residual(qq: Array) -> tuple[Array, Array, float, float]:
        T, p, Jv, Jw = point_jacobian(chain, qq, point)
        e_p = goal - p
        if a_goal is None:
            return e_p, Jv, float(np.linalg.norm(e_p)), 0.0
        a = T[:3, :3] @ a_tcp
        cross = np.cross(a, a_goal)
        angle = math.atan2(float(np.linalg.norm(cross)), float(a @ a_goal))
        # rotate by the angle about the cross axis (the cross product alone shrinks near 180°)
        nc = float(np.linalg.norm(cross))
        e_a = cross / nc * angle if nc > 1e-12 else (np.zeros(3) if angle < 1.0 else _perp(a) * angle)
        P = np.eye(3) - np.outer(a, a)
        return np.concatenate([e_p, w * e_a]), np.vstack([Jv, w * (P @ Jw)]), float(np.linalg.norm(e_p)), angle

    lam = 1e-2
    e, J, pe, ae = residual(q)
    cost = float(e @ e)
    it = 0
    while it < max_iterations:
        it += 1
        # active set: a joint on its limit that the unconstrained step pushes outwards is frozen
        g = J.T @ e
        free = ~(((q <= lower) & (g < 0)) | ((q >= upper) & (g > 0)))
        Jf = J[:, free]
        dq = np.zeros_like(q)
        if Jf.shape[1]:
            A = Jf @ Jf.T + lam * lam * np.eye(J.shape[0])
            dq[free] = Jf.T @ np.linalg.solve(A, e)
        q_new = np.clip(q + dq, lower, upper)
        e_new, J_new, pe_new, ae_new = residual(q_new)
        cost_new = float(e_new @ e_new)
        if cost_new < cost:
            q, e, J, pe, ae, cost = q_new, e_new, J_new, pe_new, ae_new, cost_new
            lam = max(lam * 0.5, 1e-9)
            if pe < 1e-10 and ae < 1e-10:
                break
        else:
            lam *= 4.0
            if lam > 1e6:  # no step reduces the error any more: a (local) minimum
                break
    return IKResult(q, False, pe, ae, it)


def _perp(a: Array) -> Array:
    v = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(v) < 1e-6:
        v = np.cross(a, [0.0, 1.0, 0.0])
    out: Array = v / np.linalg.norm(v)
    return out
