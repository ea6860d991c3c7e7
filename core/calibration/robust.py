"""Robust robot-world-hand-eye calibration with time offset and gravity bending.

Model (the full formulation that removes the camera-offset limitation of P-III, docs/methods.md
§6 end):

    T_base_tcp(t) · T_tcp_sensor = T_base_world · T_world_sensor(t + δ),   i.e.  A(t) X = Z B(t + δ)

The sensor is sampled at its own stamps ``t_s``; the kinematic trajectory is a C²
interpolant (:mod:`core.calibration.interpolation`) evaluated at ``t_s − δ``, optionally
bent by :class:`~core.calibration.deflection.GravityDeflection` from the joint positions at
the same instants (``A = D(q, p) · A_robot``).  Steps: motion check
(:mod:`core.calibration.degeneracy`) → time pairing (pairs clipped to the overlap, the
count dropped reported) → closed-form ``solve_ax_zb`` (over a coarse grid of δ when the
offset is estimated) → ``scipy.optimize.least_squares`` (trust region, robust loss per
pose on its 6 residuals together, twice: the scale f_scale re-estimated after the first) over
X (6), Z (6), δ (1, optional) and the bending parameters (optional) → 1-σ uncertainty.

Residuals per pose: the position difference of ``A X`` and ``Z B`` (3, length) and the
rotation vector ``log(R_ZBᵀ R_AX)`` (3, rad) times a characteristic length L, the RMS
distance of the paired TCP positions from their centroid: an orientation error θ moves the
far points of the workspace by about θ·L, so both kinds of residual are in the TCP-error
currency and weigh comparably.  Internally every length is divided by L, so the problem
is dimensionless and metres or millimetres give the same solution (after scaling back).

Parametrisation: ``R_X = R_X0 Exp(ω_X)`` (a rotation in the sensor frame), ``R_Z =
Exp(ω_Z) R_Z0`` (in the base frame), translations additive; the Jacobian is analytic
(right/left Jacobians of SO(3)); in the δ column only the rate of the bending correction
D(q(t)) is a forward difference.  Uncertainty: the M-estimator sandwich covariance (Huber,
Robust Statistics, 1981, ch. 7) ``(Σ_g a_g J_gᵀ J_g)⁻¹`` with, per residual kind g
(position, orientation), ``a_g = mean(ψ′)² / (mean(ψ²) · m / (m − n))``; for the linear
loss it is ``(JᵀJ)⁻¹ s²`` with each kind's own s².  Pure computation: numpy/scipy only.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from scipy.optimize import OptimizeResult, least_squares
from scipy.spatial.transform import Rotation

from core.calibration.deflection import GravityDeflection
from core.calibration.degeneracy import check_motion
from core.calibration.handeye import solve_ax_zb
from core.calibration.interpolation import PoseInterpolant, SeriesInterpolant, overlap_mask
from core.calibration.trajectory import CalibrationInputError, CalibrationResult, PoseTrajectory

__all__ = ["calibrate_robust", "MIN_PAIRS", "LOSSES"]

#: Fewest time pairs: 6 residuals each against up to 15 parameters, and enough for a MAD.
MIN_PAIRS = 10
LOSSES = ("cauchy", "huber", "linear")
#: MAD → σ for Gaussian residuals.
_MAD_TO_SIGMA = 1.4826
#: f_scale = tuning · σ̂: the classical 95 %-efficiency constants at Gaussian noise (Holland &
#: Welsch 1977): inliers keep nearly full weight, gross outliers (many σ) still lose theirs.
_TUNING = {"cauchy": 2.3849, "huber": 1.345, "linear": 1.0}
#: Floor of the robust scale (dimensionless, i.e. a fraction of L): noise-free data has
#: residuals of zero, and the loss needs a positive scale.
_MIN_F_SCALE = 1e-9
#: Coarse δ grid for the closed-form initialisation, and the poses it uses (a subsample:
#: the grid only has to land in the basin of the least-squares refinement).
_DELAY_GRID_POINTS = 41
_DELAY_GRID_POSES = 400
#: Time step of the forward difference of the bending correction D in the δ column [s].
_FD_DELAY_STEP_S = 1e-4

_FloatArray = npt.NDArray[np.float64]

#: The bending model at the robot instants: D (N, 4, 4) and its twists (ω, c/L, lever/L), see _Problem.robot_poses.
_Bending = tuple[_FloatArray, _FloatArray, _FloatArray, _FloatArray]
#: _Problem._parts: residuals (N, 6) and (R_X, t_X, R_Z, δ, u, R_A, R_P, t_P, Z t_B, e, bending).
_Parts = tuple[
    _FloatArray,
    tuple[
        _FloatArray,
        _FloatArray,
        _FloatArray,
        float,
        _FloatArray,
        _FloatArray,
        _FloatArray,
        _FloatArray,
        _FloatArray,
        _FloatArray,
        _Bending | None,
    ],
]


# ----------------------------------------------------------------------------- SO(3) helpers
def _skew(v: _FloatArray) -> _FloatArray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _exp(w: _FloatArray) -> _FloatArray:
    R: _FloatArray = Rotation.from_rotvec(w).as_matrix()
    return R


def _left_jacobian(w: _FloatArray) -> _FloatArray:
    """``Exp(w + dw) ≈ Exp(J_l(w) dw) Exp(w)``; ``J_r(w) = J_l(w)ᵀ``."""
    th = float(np.linalg.norm(w))
    K = _skew(w)
    if th < 1e-6:  # series: the closed form divides by θ²
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1 - math.cos(th)) / th**2 * K + (th - math.sin(th)) / th**3 * K @ K


def _right_jacobian_inverse(e: _FloatArray) -> _FloatArray:
    """(N, 3, 3): ``log(Exp(e) Exp(dx)) ≈ e + J_r⁻¹(e) dx``."""
    th = np.linalg.norm(e, axis=1)
    K = _skew(e)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    # (1 + cos θ) / (2 θ sin θ) written as cot(θ/2) / (2θ): finite up to θ = π (a 180° outlier)
    half = 0.5 * ths
    coef = np.where(small, 1.0 / 12.0, 1.0 / ths**2 - np.cos(half) / (2 * ths * np.sin(half)))
    return np.eye(3) + 0.5 * K + coef[:, None, None] * (K @ K)


# ----------------------------------------------------------------------------- robust loss
def _loss_derivatives(z: _FloatArray, loss: str) -> tuple[_FloatArray, _FloatArray]:
    """ρ′(z), ρ″(z) of scipy's loss ρ(z), z = (r / f_scale)²."""
    if loss == "linear":
        return np.ones_like(z), np.zeros_like(z)
    if loss == "huber":
        big = z > 1.0
        zs = np.where(big, z, 1.0)
        return np.where(big, zs**-0.5, 1.0), np.where(big, -0.5 * zs**-1.5, 0.0)
    return 1.0 / (1.0 + z), -1.0 / (1.0 + z) ** 2  # cauchy


def _pose_mean_z(z: _FloatArray) -> _FloatArray:
    mean: _FloatArray = z.reshape(-1, 6).mean(axis=1)
    return mean


def _pose_loss(loss: str) -> Callable[[_FloatArray], _FloatArray]:
    """A scipy loss callable that applies ``loss`` per pose, to the mean of its 6 squared
    standardised residuals: a gross outlier (a VO jump corrupts position and orientation
    together) then loses all its components at once, where an element-wise loss would
    keep the pull of its components that happen to be small.  ρ″ is left out (0): scipy
    then takes plain IRLS steps, whose fixed point is the same since the gradient is exact."""

    def rho(z: _FloatArray) -> _FloatArray:
        s = _pose_mean_z(z)
        if loss == "huber":
            value = np.where(s <= 1.0, s, 2.0 * np.sqrt(np.maximum(s, 1.0)) - 1.0)
        else:
            value = np.log1p(s)
        d1, _ = _loss_derivatives(s, loss)
        out = np.zeros((3, z.size))
        out[0] = np.repeat(value / 6.0, 6)  # sums to ρ(s) per pose
        out[1] = np.repeat(d1 / 6.0, 6)  # ∂ρ(s)/∂z_k
        return out

    return rho


def _robust_scale(r: _FloatArray) -> float:
    return float(_MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


# ----------------------------------------------------------------------------- the problem
class _Problem:
    """Residuals and Jacobian of ``A(t_s − δ) X = Z B(t_s)`` on dimensionless lengths."""

    def __init__(
        self,
        t_s: _FloatArray,
        B: _FloatArray,
        interp: PoseInterpolant,
        L: float,
        estimate_delay: bool,
        deflection: GravityDeflection | None,
        q_interp: SeriesInterpolant | None,
    ) -> None:
        self.t_s, self.L = t_s, L
        self.RB, self.tB = B[:, :3, :3], B[:, :3, 3] / L
        self.interp, self.estimate_delay = interp, estimate_delay
        self.deflection, self.q_interp = deflection, q_interp
        self.n_def = deflection.n_params if deflection is not None else 0
        self.n = 12 + int(estimate_delay) + self.n_def
        self._fixed_A = None if estimate_delay else interp.poses(t_s)
        self._cache: tuple[bytes, _Parts] | None = None
        # with δ fixed, the robot instants are fixed: so is everything the bending depends on
        # (a deflection model comes with joints, so q_interp is set with it: calibrate_robust checks)
        self._fixed_geometry = (
            None if (estimate_delay or deflection is None or q_interp is None) else deflection.geometry(q_interp(t_s))
        )

    # parameter vector: ω_X, ρ_X, ω_Z, ρ_Z, [δ], [u = p·L]
    def unpack(
        self, x: _FloatArray, X0: _FloatArray, Z0: _FloatArray
    ) -> tuple[_FloatArray, _FloatArray, _FloatArray, _FloatArray, float, _FloatArray]:
        RX = X0[:3, :3] @ _exp(x[0:3])
        tX = X0[:3, 3] / self.L + x[3:6]
        RZ = _exp(x[6:9]) @ Z0[:3, :3]
        tZ = Z0[:3, 3] / self.L + x[9:12]
        delay = float(x[12]) if self.estimate_delay else 0.0
        u = x[12 + int(self.estimate_delay) :]
        return RX, tX, RZ, tZ, delay, u

    def robot_poses(self, delay: float, u: _FloatArray) -> tuple[_FloatArray, _Bending | None]:
        """A (dimensionless lengths) at t_s − δ, and with a bending model (D, twists (ω, c/L,
        lever/L))."""
        if self._fixed_A is not None:
            A = self._fixed_A.copy()
            geometry = self._fixed_geometry
        else:
            A = self.interp.poses(self.t_s - delay)
            geometry = (
                None
                if self.q_interp is None or self.deflection is None
                else self.deflection.geometry(self.q_interp(self.t_s - delay))
            )
        bending = None
        if self.deflection is not None:
            D, axes, points, levers = self.deflection.correction_and_twists(None, u / self.L, geometry)
            A = D @ A
            bending = (D, axes, points / self.L, levers / self.L)
        A[:, :3, 3] /= self.L
        return A, bending

    def _parts(self, x: _FloatArray, X0: _FloatArray, Z0: _FloatArray) -> _Parts:
        key = x.tobytes()
        if self._cache is not None and self._cache[0] == key:  # least_squares asks fun, then jac, at one x
            return self._cache[1]
        RX, tX, RZ, tZ, delay, u = self.unpack(x, X0, Z0)
        A, bending = self.robot_poses(delay, u)
        RA, tA = A[:, :3, :3], A[:, :3, 3]
        RP = RA @ RX
        tP = RA @ tX + tA
        RQ = RZ @ self.RB
        ZtB = self.tB @ RZ.T
        tQ = ZtB + tZ
        e = Rotation.from_matrix(np.einsum("nji,njk->nik", RQ, RP)).as_rotvec()
        r = np.concatenate([tP - tQ, e], axis=1)
        out = r, (RX, tX, RZ, delay, u, RA, RP, tP, ZtB, e, bending)
        self._cache = (key, out)
        return out

    def residuals(self, x: _FloatArray, X0: _FloatArray, Z0: _FloatArray) -> _FloatArray:
        return self._parts(x, X0, Z0)[0].ravel().copy()  # a copy: trf scales f in place

    def _bending_rate(self, delay: float, u: _FloatArray, D: _FloatArray) -> tuple[_FloatArray, _FloatArray]:
        """Spatial twist (ω_D, v_D) of ``Ḋ D⁻¹`` at t_s − δ (dimensionless v_D), by a forward
        difference of D alone: an analytic Ḋ would need the time derivative of every frame of
        the chain, and D changes slowly (its rate is a small part of the δ column)."""
        assert self.deflection is not None and self.q_interp is not None  # called only with a bending model
        h = _FD_DELAY_STEP_S
        q_next = self.q_interp(self.t_s - delay + h)
        D_next = self.deflection.correction_and_twists(None, u / self.L, self.deflection.geometry(q_next))[0]
        M = D_next @ np.linalg.inv(D)
        return Rotation.from_matrix(M[:, :3, :3]).as_rotvec() / h, M[:, :3, 3] / (h * self.L)

    def jacobian(self, x: _FloatArray, X0: _FloatArray, Z0: _FloatArray) -> _FloatArray:
        r, (RX, tX, RZ, delay, u, RA, RP, tP, ZtB, e, bending) = self._parts(x, X0, Z0)
        N = len(r)
        J = np.zeros((N, 6, self.n))
        Jri = _right_jacobian_inverse(e)
        J[:, 3:, 0:3] = Jri @ _left_jacobian(x[0:3]).T  # ω_X, through J_r(ω_X)
        J[:, :3, 3:6] = RA  # ρ_X
        Jl_Z = _left_jacobian(x[6:9])
        J[:, :3, 6:9] = _skew(ZtB) @ Jl_Z  # ω_Z
        J[:, 3:, 6:9] = -Jri @ np.swapaxes(RP, 1, 2) @ Jl_Z
        J[:, :3, 9:12] = -np.eye(3)  # ρ_Z
        col = 12
        if self.estimate_delay:
            # d/dt of P = D·A·X at t = t_s − δ (dt/dδ = −1): A's spline rates (ω_body, v), and
            # for a bent chain D's own rate;  ṫ_P = R_A (ω_body × t_X) + R_D v + ω_D × t_P + v_D,
            # body rate of R_P = R_Xᵀ ω_body + R_Pᵀ ω_D  (R_A here is the bent R_D R_A)
            v, w_body = self.interp.velocities(self.t_s - delay)
            v = v / self.L
            rot_rate = w_body @ RX
            if bending is not None:
                D = bending[0]
                v = np.einsum("nij,nj->ni", D[:, :3, :3], v)
                w_D, v_D = self._bending_rate(delay, u, D)
                v = v + np.cross(w_D, tP) + v_D
                rot_rate = rot_rate + np.einsum("nji,nj->ni", RP, w_D)
            J[:, :3, col] = -(np.einsum("nij,nj->ni", RA, np.cross(w_body, tX)) + v)
            J[:, 3:, col] = -np.einsum("nij,nj->ni", Jri, rot_rate)
            col += 1
        if self.deflection is not None:
            assert bending is not None  # robot_poses bends A whenever there is a deflection model
            _, axes, points, levers = bending
            for k in range(self.n_def):
                w = axes[:, k]
                J[:, :3, col + k] = np.cross(w, tP - points[:, k]) * levers[:, k, None]
                J[:, 3:, col + k] = np.einsum("nij,nj->ni", Jri, np.einsum("nji,nj->ni", RP, w)) * levers[:, k, None]
        return J.reshape(6 * N, self.n)


# ----------------------------------------------------------------------------- entry point
def _check_options(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    loss: str,
    f_scale: float | None,
    max_delay_s: float,
    deflection: GravityDeflection | None,
    joints: tuple[np.ndarray, np.ndarray] | None,
) -> None:
    for label, traj in (("robot", robot), ("sensor", sensor)):
        if not isinstance(traj, PoseTrajectory):
            raise CalibrationInputError(
                f"calibrate_robust: {label} must be a PoseTrajectory, got {type(traj).__name__}"
            )
    if loss not in LOSSES:
        raise CalibrationInputError(f"calibrate_robust: loss must be one of {LOSSES}, got {loss!r}")
    if f_scale is not None and not (isinstance(f_scale, (int, float)) and math.isfinite(f_scale) and f_scale > 0):
        raise CalibrationInputError(f"calibrate_robust: f_scale must be a positive number or None, got {f_scale!r}")
    if not (isinstance(max_delay_s, (int, float)) and math.isfinite(max_delay_s) and max_delay_s > 0):
        raise CalibrationInputError(
            f"calibrate_robust: max_delay_s must be a positive number of seconds, got {max_delay_s!r}"
        )
    if (deflection is None) != (joints is None):
        raise CalibrationInputError(
            "calibrate_robust: the deflection model needs joints=(t, q) and joints are only "
            "used by it; give both or neither"
        )
    if deflection is not None and not isinstance(deflection, GravityDeflection):
        raise CalibrationInputError(
            f"calibrate_robust: deflection must be a GravityDeflection, got {type(deflection).__name__}"
        )
    if joints is not None:
        if not (isinstance(joints, tuple) and len(joints) == 2):
            raise CalibrationInputError("calibrate_robust: joints must be a tuple (t (M,), q (M, n))")
        assert deflection is not None  # checked above: both or neither
        q = np.asarray(joints[1], dtype=float)
        if q.ndim != 2 or q.shape[1] != deflection.chain.n_joints:
            raise CalibrationInputError(
                f"calibrate_robust: joint positions must have shape (M, {deflection.chain.n_joints}) "
                f"for the chain {list(deflection.chain.names)}, got {q.shape}"
            )


def _pair(
    robot: PoseTrajectory, sensor: PoseTrajectory, spans: list[tuple[float, float]], margin: float
) -> npt.NDArray[np.bool_]:
    """Sensor stamps whose robot instant (any allowed δ) lies inside every interpolant span."""
    mask = np.ones(len(sensor), dtype=bool)
    for span in spans:
        mask &= overlap_mask(sensor.t, span, margin)
    n = int(mask.sum())
    if n == 0:
        raise CalibrationInputError(
            f"no time overlap: {robot.name} spans [{robot.t[0]:.3f}, {robot.t[-1]:.3f}] s and {sensor.name} "
            f"[{sensor.t[0]:.3f}, {sensor.t[-1]:.3f}] s"
            + (f" (with a ±{margin:.3f} s margin for the time offset)" if margin else "")
        )
    if n < MIN_PAIRS:
        raise CalibrationInputError(
            f"too few time pairs: {n} {sensor.name} poses fall inside the {robot.name} span"
            + (f" less the ±{margin:.3f} s delay margin" if margin else "")
            + f"; at least {MIN_PAIRS} are needed"
        )
    return mask


def _initial_guess(problem: _Problem, B: _FloatArray, max_delay_s: float) -> tuple[_FloatArray, _FloatArray, float]:
    """Closed form at δ = 0, or at the best δ of a coarse grid (median residual, so that
    outliers do not pick the grid point)."""
    if not problem.estimate_delay:
        A = problem.interp.poses(problem.t_s)
        X, Z = solve_ax_zb(A, B)
        return X, Z, 0.0
    idx = np.unique(np.linspace(0, len(B) - 1, min(len(B), _DELAY_GRID_POSES)).round().astype(int))
    grid = np.linspace(-max_delay_s, max_delay_s, _DELAY_GRID_POINTS)
    scores = np.full(len(grid), np.inf)
    L = problem.L
    for i, delay in enumerate(grid):
        A = problem.interp.poses(problem.t_s[idx] - delay)
        try:
            X, Z = solve_ax_zb(A, B[idx])
        except CalibrationInputError:
            continue
        E = np.linalg.inv(Z @ B[idx]) @ A @ X
        pos = np.linalg.norm(E[:, :3, 3], axis=1) / L
        rot = np.linalg.norm(Rotation.from_matrix(E[:, :3, :3]).as_rotvec(), axis=1)
        scores[i] = np.median(pos**2 + rot**2)
    best = int(np.argmin(scores))
    delay = float(grid[best])
    if 0 < best < len(grid) - 1 and np.isfinite(scores[best - 1 : best + 2]).all():
        s_m, s_0, s_p = scores[best - 1 : best + 2]  # parabola through the three around the minimum
        curvature = s_m - 2 * s_0 + s_p
        if curvature > 0:
            delay += 0.5 * (s_m - s_p) / curvature * (grid[1] - grid[0])
    X, Z = solve_ax_zb(problem.interp.poses(problem.t_s - delay), B)
    return X, Z, delay


def calibrate_robust(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    *,
    estimate_delay: bool = False,
    max_delay_s: float = 0.5,
    deflection: GravityDeflection | None = None,
    joints: tuple[np.ndarray, np.ndarray] | None = None,
    loss: str = "cauchy",
    f_scale: float | None = None,
    characteristic_length: float | None = None,
    max_iterations: int = 200,
    progress: Callable[[float, str], None] | None = None,
) -> CalibrationResult:
    """Robust ``T_tcp_sensor`` (X), ``T_base_world`` (Z), time offset δ and bending parameters.

    ``robot``: ``T_base_tcp`` at the robot stamps (kinematic TCP); ``sensor``:
    ``T_world_sensor`` at the sensor stamps, any rate; lengths in one unit (m or mm).
    ``estimate_delay``: also estimate δ (sensor stamp − robot stamp of one instant) within
    ±``max_delay_s``.  ``deflection`` + ``joints=(t, q)``: bend the robot trajectory by
    ``D(q(t), p)`` and estimate ``p = (c_lift·W, c_tilt·W)`` [rad per length unit]; the
    chain must use the trajectories' length unit.  ``loss``: "cauchy", "huber" or
    "linear"; ``f_scale``: the loss's inlier scale in the trajectories' length unit
    (default: the tuning constant of the loss, 2.385 Cauchy / 1.345 Huber, times σ̂ = 1.4826·MAD
    of the initial residuals, re-estimated once from the residuals of the first solve).
    ``characteristic_length``: L of the orientation weighting (default: RMS spread of the
    paired TCP positions).  ``max_iterations``: function evaluations per least-squares
    stage.  ``progress(fraction, message)`` is called once per stage.

    ``result.uncertainty`` (1 σ): ``X_position_m``, ``X_rotation_deg`` (about the sensor
    axes), ``Z_position_m``, ``Z_rotation_deg`` (about the base axes), ``time_offset_s``,
    ``deflection`` — positions in the trajectories' length unit.  ``result.deflection``:
    ``{"lift": p_lift, "tilt": p_tilt}`` when estimated.  ``result.extra``: ``n_pairs``,
    ``n_dropped`` (sensor poses outside the robot span), ``characteristic_length``,
    ``f_scale`` (final, length unit), ``outlier_poses`` (poses whose RMS residual component
    is beyond 3 σ̂, σ̂ = f_scale / tuning constant), ``initial_time_offset_s``, ``cost``, ``status``, ``message``.
    Raises :class:`CalibrationInputError` on bad input (too few poses or pairs, no time
    overlap, wrong shapes, unknown loss) and :class:`DegenerateMotionError` when the
    motion cannot determine the extrinsics.
    """
    report = progress if progress is not None else (lambda fraction, message: None)
    _check_options(robot, sensor, loss, f_scale, max_delay_s, deflection, joints)
    if characteristic_length is not None and not (math.isfinite(characteristic_length) and characteristic_length > 0):
        raise CalibrationInputError(
            f"calibrate_robust: characteristic_length must be positive, got {characteristic_length!r}"
        )
    if not (isinstance(max_iterations, (int, np.integer)) and max_iterations > 0):
        raise CalibrationInputError(
            f"calibrate_robust: max_iterations must be a positive integer, got {max_iterations!r}"
        )

    report(0.0, "checking the motion")
    warnings = check_motion(robot, sensor)

    report(0.1, "pairing by time")
    interp = PoseInterpolant(robot)
    q_interp = None
    spans = [interp.span]
    if joints is not None:
        q_interp = SeriesInterpolant(joints[0], joints[1], name="joints")
        spans.append(q_interp.span)
    margin = (max_delay_s + (_FD_DELAY_STEP_S if deflection is not None else 0.0)) if estimate_delay else 0.0
    mask = _pair(robot, sensor, spans, margin)
    n_dropped = int(len(sensor) - mask.sum())
    if n_dropped:
        warnings.append(
            f"{n_dropped} of {len(sensor)} {sensor.name} poses lie outside the {robot.name} time span"
            + (f" (less the ±{max_delay_s:.3f} s delay margin)" if estimate_delay else "")
            + " and were dropped"
        )
    t_s = sensor.t[mask]
    B = sensor.T[mask]
    p_robot = interp.poses(t_s)[:, :3, 3]
    L = characteristic_length or float(np.sqrt(np.mean(np.sum((p_robot - p_robot.mean(axis=0)) ** 2, axis=1))))
    problem = _Problem(t_s, B, interp, L, estimate_delay, deflection, q_interp)

    report(0.2, "closed-form initialisation (AX = ZB)")
    X0, Z0, delay0 = _initial_guess(problem, B, max_delay_s)
    x0 = np.zeros(problem.n)
    if estimate_delay:
        x0[12] = delay0
    lower = np.full(problem.n, -np.inf)
    upper = np.full(problem.n, np.inf)
    if estimate_delay:
        lower[12], upper[12] = -max_delay_s, max_delay_s
    args = (X0, Z0)
    r0 = problem.residuals(x0, *args)
    scale = f_scale / L if f_scale is not None else max(_TUNING[loss] * _robust_scale(r0), _MIN_F_SCALE)

    def solve(x_start: _FloatArray, f_scale_now: float) -> OptimizeResult:
        return least_squares(
            problem.residuals,
            x_start,
            jac=problem.jacobian,
            bounds=(lower, upper),
            args=args,
            method="trf",
            loss=loss if loss == "linear" else _pose_loss(loss),
            f_scale=f_scale_now,
            x_scale="jac",
            tr_solver="exact",
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
            max_nfev=max_iterations,
        )

    report(0.4, f"robust least squares ({loss} loss)")
    sol = solve(x0, scale)
    iterations = int(sol.njev)
    if f_scale is None and loss != "linear":
        scale = max(_TUNING[loss] * _robust_scale(sol.fun), _MIN_F_SCALE)
        report(0.7, "robust least squares, scale re-estimated")
        sol = solve(sol.x, scale)
        iterations += int(sol.njev)

    report(0.9, "uncertainty")
    x = sol.x
    RX, tX, RZ, tZ, delay, u = problem.unpack(x, X0, Z0)
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = RX, tX * L
    Z = np.eye(4)
    Z[:3, :3], Z[:3, 3] = RZ, tZ * L
    r = sol.fun.reshape(-1, 6)
    sigma = _uncertainty(problem.jacobian(x, *args), r, loss, scale)
    groups = {
        "X_rotation_deg": (slice(0, 3), math.degrees(1.0)),
        "X_position_m": (slice(3, 6), L),
        "Z_rotation_deg": (slice(6, 9), math.degrees(1.0)),
        "Z_position_m": (slice(9, 12), L),
    }
    if estimate_delay:
        groups["time_offset_s"] = (slice(12, 13), 1.0)
    if deflection is not None:
        groups["deflection"] = (slice(12 + int(estimate_delay), problem.n), 1.0 / L)
    uncertainty = {name: (sigma[s] * factor).tolist() for name, (s, factor) in groups.items()}
    sigma_hat = scale / _TUNING[loss]
    inliers = _pose_mean_z((r / sigma_hat) ** 2) <= 9.0
    n_outliers = int(np.sum(~inliers))
    if estimate_delay and abs(abs(delay) - max_delay_s) < 1e-9:
        warnings.append(f"the time offset ended on its bound ±{max_delay_s} s; widen max_delay_s")
    if not sol.success:
        warnings.append(f"least squares did not converge: {sol.message}")
    report(1.0, "done")
    return CalibrationResult(
        method=f"robust-{loss}",
        T_tcp_sensor=X,
        T_base_world=Z,
        time_offset_s=delay,
        residual_position_m=np.linalg.norm(r[:, :3], axis=1) * L,
        residual_orientation_rad=np.linalg.norm(r[:, 3:], axis=1),
        iterations=iterations,
        converged=bool(sol.success),
        deflection=(dict(zip(deflection.param_names, (u / L).tolist())) if deflection is not None else {}),
        uncertainty=uncertainty,
        warnings=warnings,
        inliers=inliers,
        extra={
            "n_pairs": len(t_s),
            "n_dropped": n_dropped,
            "characteristic_length": L,
            "f_scale": scale * L,
            "outlier_poses": n_outliers,
            "initial_time_offset_s": delay0,
            "cost": float(sol.cost),
            "status": int(sol.status),
            "message": str(sol.message),
        },
    )


def _uncertainty(J: _FloatArray, r: _FloatArray, loss: str, scale: float) -> _FloatArray:
    """1-σ of every parameter: the M-estimator sandwich, per residual kind (module doc), with
    the per-pose loss: ψ_k = ρ′(s) r_k and ∂ψ_k/∂r_k = ρ′(s) + ρ″(s) z_k / 3, s the pose's mean z."""
    N = len(r)
    m, n = r.size, J.shape[1]
    J = J.reshape(N, 6, n)
    z = (r / scale) ** 2
    d1, d2 = _loss_derivatives(_pose_mean_z(z), loss)
    info = np.zeros((n, n))
    for kind in (slice(0, 3), slice(3, 6)):
        rk, zk = r[:, kind], z[:, kind]
        psi = d1[:, None] * rk
        dpsi = d1[:, None] + d2[:, None] * zk / 3.0
        mean_psi2 = float(np.mean(psi**2)) * m / max(m - n, 1)
        if mean_psi2 <= 0:  # noise-free data: no scatter to scale by
            continue
        Jk = J[:, kind, :].reshape(-1, n)
        info += (float(np.mean(dpsi)) ** 2 / mean_psi2) * (Jk.T @ Jk)
    if not info.any():
        return np.zeros(n)
    cov = np.linalg.pinv(info)
    sigma: _FloatArray = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return sigma
