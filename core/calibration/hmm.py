"""Hybrid-mixture-model registration of two pose trajectories, P-III §II-B (eq. 1–18).

The robot's TCP poses (Y, Ŷ; M poses, base frame) are the centroids of a Gaussian mixture
on positions and the mean directions of a von Mises–Fisher mixture on orientation unit
vectors; the coarse-aligned sensor poses (X, X̂; N poses) are drawn from it, or from a
uniform outlier term of weight w (eq. 4).  EM (eq. 5–8) finds the rigid (R, t) with
``x ≈ R y + t``; T_fm = [R t] (eq. 16) and ``T_base_world = T_fm⁻¹ · T_cfa`` (eq. 17).
:func:`register_mixture` is the EM itself, shared with rigid CPD (``cpd.py``: the same
model without the orientation part, Myronenko & Song 2010).

Our reading of the paper where it is ambiguous or inconsistent, and why:

- **Orientation unit vectors.**  P-III does not say how a pose becomes a unit vector;
  its eq. 18 ("the FMM employs orientation *unit* vectors, [so the transform] cannot
  produce orientations with true magnitudes") says a rotation was split into a unit
  direction and a magnitude.  We take the axis of the pose's rotation relative to the
  pose at the sensor's first stamp (the instant the coarse alignment ties), in the fixed
  frame: ``x̂_n = axis(R_x,n R_x,0ᵀ)``, likewise ŷ_m.  Unlike the axes of the pose itself,
  it obeys the model's ``x̂ = R ŷ`` whatever the sensor's mount rotation
  (``axis(R A Rᵀ) = R axis(A)``, and the mount cancels in ``R_n R_0ᵀ``).  A pose whose
  relative angle is under 5° or over 175° has no well-defined axis and contributes to
  positions only (its orientation factor is the uniform 1/4π in both the inlier and outlier terms, so it is neutral).
- **M-step.**  The printed ``H = Y′PX′ᵀ + ŶPX̂ᵀ`` (eq. 12; the transpose on X′ is lost in
  the text) adds a length² term to a unitless one, so its answer depends on the length
  unit.  Minimising eq. 7 over R gives ``H = Y′PX′ᵀ/σ² + κ ŶPX̂ᵀ``, which we use
  (``h_weighting="printed"`` keeps the printed one, for comparison only).
- **Outlier term.**  Eq. 3's ``1/N`` is not a density (it has no unit), so its weight
  against the Gaussian changes with the length unit.  We use the uniform density over
  the bounding box of X (and 1/4π on the sphere), computed in the log domain (log-sum-exp).
- **Stopping.**  ``σ² < 1e-6`` (m²) is never reached with centimetre noise and is unit
  dependent; we stop when the negative log-likelihood (eq. 5) changes by less than ``tol``
  nats per sensor point (differences of log-likelihood do not depend on the unit), when
  σ² falls under 1e-16·σ0² (noise-free data: the posterior is then a hard assignment), or
  after ``max_iterations``.
- **κ** from eq. 14–15 with v = 0.5, clamped to [1e-3, 100] (P-III: κ_max = 100).
- **Eq. 18** becomes the mount rotation ``T_tcp_sensor`` (see ``alignment.mount_rotation``);
  the lever arm is taken as zero, the paper's own limitation.

Cost: the full posterior is M×N.  Without correspondences both sets are subsampled to
``max_points`` (uniformly in time) and, if M·N still exceeds 4·10⁶, each sensor point keeps
only its 32 nearest robot points (re-found every iteration).  With correspondences each
sensor pose competes only among the 5 robot poses nearest in time: O(N) per iteration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from core.calibration.alignment import (
    ProgressCallback,
    coarse_frame_alignment,
    finish_result,
    invert_transform,
    make_transform,
    report,
    rotation_from_cross_covariance,
    transform_positions,
)
from core.calibration.trajectory import CalibrationInputError, CalibrationResult, PoseTrajectory

MIN_POSES = 10
KAPPA_MAX = 100.0  # P-III §II-B
KAPPA_MIN = 1e-3  # keeps log κ finite when r ≤ 0 early on
V_WEIGHT = 0.5  # v in r = v r1 + (1 − v) r2 (P-III)
# Under 5° of relative rotation a 0.5° orientation noise already turns the axis by ~6°;
# the pose then counts through its position only.
MIN_AXIS_ANGLE_RAD = np.radians(5.0)
# Robot poses on each side of the nearest stamp (correspondence mode): a few samples of
# slack for clock jitter without letting a pose match far along the path.
TIME_NEIGHBOURS = 2
# Above this many M·N pairs the dense posterior (8 bytes a pair, several arrays) costs
# more memory and time than the k-nearest one, whose neglected terms are exp(−d²/2σ²)-small.
DENSE_PAIR_LIMIT = 4_000_000
K_NEAREST = 32
RESIDUAL_MAX_GAP_S = 0.05  # pairing for residuals and the mount rotation (≥ one 20 Hz period)
_SIGMA2_FLOOR = 1e-16  # relative to σ0²
_LOG_4PI = np.log(4.0 * np.pi)


@dataclass
class MixtureRegistration:
    """EM result: ``x ≈ R y + t``."""

    R: np.ndarray
    t: np.ndarray
    sigma2: float
    kappa: float
    iterations: int
    converged: bool
    neg_log_likelihood: float
    position_outlier_log_density: float  # log of the uniform density over X's bounding box


def orientation_unit_vectors(
    rotations: np.ndarray, reference: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(axes (n, 3), valid (n,))``: the fixed-frame axis of each rotation relative to
    ``reference`` (default the first), i.e. of ``R_n · reference ᵀ``."""
    rotations = np.asarray(rotations, float)
    reference = rotations[0] if reference is None else np.asarray(reference, float)
    relative = Rotation.from_matrix(np.einsum("nij,kj->nik", rotations, reference))
    rotvec = relative.as_rotvec()
    angle = np.linalg.norm(rotvec, axis=1)
    valid = (angle >= MIN_AXIS_ANGLE_RAD) & (angle <= np.pi - MIN_AXIS_ANGLE_RAD)
    axes = np.zeros_like(rotvec)
    axes[valid] = rotvec[valid] / angle[valid, None]
    return axes, valid


class Candidates:
    """Which robot points m each sensor point n may be assigned to in the posterior (eq. 8).

    ``dense``: all M (matrix products); ``knn``: the k nearest after transforming Y, found
    again every iteration; ``fixed``: a given padded (N, K) index array with a mask.
    """

    def __init__(
        self,
        kind: Literal["dense", "knn", "fixed"],
        M: int,
        index: npt.NDArray[np.intp] | None = None,
        mask: npt.NDArray[np.bool_] | None = None,
        k: int = K_NEAREST,
    ) -> None:
        self.kind = kind
        self.M = M
        self.index = index
        self.mask = mask
        self.k = min(k, M)

    def update(self, X: np.ndarray, Z: np.ndarray) -> None:
        if self.kind == "knn":
            _, self.index = cKDTree(Z).query(X, k=self.k)
            self.index = self.index.reshape(len(X), self.k)

    def log_prior(self) -> npt.NDArray[np.float64] | float:
        if self.kind == "fixed":
            assert self.mask is not None  # "fixed" candidates come with their mask
            prior: npt.NDArray[np.float64] = -np.log(self.mask.sum(axis=1, keepdims=True))
            return prior
        return float(-np.log(self.M))

    def gather(self, A: np.ndarray) -> np.ndarray:
        return A[self.index]

    def weighted_sum(self, P: npt.NDArray[np.float64], A: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Σ_m P_nm A_m for each n."""
        if self.kind == "dense":
            return P @ A
        sums: npt.NDArray[np.float64] = np.einsum("nk,nk...->n...", P, A[self.index])
        return sums

    def column_sums(self, P: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        if self.kind == "dense":
            sums: npt.NDArray[np.float64] = P.sum(axis=0)
            return sums
        assert self.index is not None  # set by the constructor ("fixed") or by update ("knn")
        # numpy's stubs type bincount as intp even with float weights (it returns float64 then)
        return np.bincount(self.index.ravel(), weights=P.ravel(), minlength=self.M)  # type: ignore[return-value]


def _log_vmf_normaliser(kappa: float) -> float:
    """log(κ / (2π (e^κ − e^−κ))) (eq. 2), without overflow for large κ or loss for small."""
    return float(np.log(kappa) - np.log(2.0 * np.pi) - kappa - np.log(-np.expm1(-2.0 * kappa)))


def _uniform_log_density(X: np.ndarray) -> float:
    """−log of the bounding-box volume of X; each side floored at 1e-3 of the longest so a
    planar motion keeps a finite density (the floor is relative: unit independent)."""
    extent = X.max(axis=0) - X.min(axis=0)
    extent = np.maximum(extent, 1e-3 * extent.max())
    return -float(np.sum(np.log(extent)))


def register_mixture(
    X: np.ndarray,
    Y: np.ndarray,
    X_hat: np.ndarray | None = None,
    Y_hat: np.ndarray | None = None,
    x_valid: np.ndarray | None = None,
    y_valid: np.ndarray | None = None,
    *,
    candidates: Candidates | None = None,
    outlier_weight: float = 0.1,
    max_iterations: int = 100,
    tol: float = 1e-6,
    h_weighting: Literal["likelihood", "printed"] = "likelihood",
    progress: ProgressCallback | None = None,
    label: str = "hmm",
) -> MixtureRegistration:
    """EM registration of X (N, 3) onto Y (M, 3), P-III eq. 5–16; with ``X_hat``/``Y_hat``
    (unit vectors, with validity masks) the HMM, without them rigid CPD."""
    if not 0.0 <= outlier_weight < 1.0:
        raise CalibrationInputError(f"{label}: outlier_weight must be in [0, 1), got {outlier_weight}")
    if max_iterations < 1:
        raise CalibrationInputError(f"{label}: max_iterations must be at least 1, got {max_iterations}")
    if not tol > 0:
        raise CalibrationInputError(f"{label}: tol must be positive, got {tol}")
    if h_weighting not in ("likelihood", "printed"):
        raise CalibrationInputError(f"{label}: h_weighting must be 'likelihood' or 'printed', got {h_weighting!r}")
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    for name, A in (("X", X), ("Y", Y)):
        if A.ndim != 2 or A.shape[1] != 3 or len(A) < 3 or not np.all(np.isfinite(A)):
            raise CalibrationInputError(f"{label}: {name} must be a finite (n ≥ 3, 3) array, got shape {A.shape}")
    N, M = len(X), len(Y)
    oriented = X_hat is not None
    if X_hat is not None and (
        Y_hat is None
        or x_valid is None
        or y_valid is None
        or np.shape(X_hat) != X.shape
        or np.shape(Y_hat) != Y.shape
        or np.shape(x_valid) != (N,)
        or np.shape(y_valid) != (M,)
    ):
        raise CalibrationInputError(
            f"{label}: orientation vectors need X_hat (N, 3), Y_hat (M, 3) and their validity masks (N,), (M,)"
        )
    candidates = candidates or Candidates("dense" if M * N <= DENSE_PAIR_LIMIT else "knn", M)
    log_w_out = np.log(outlier_weight) if outlier_weight > 0 else -np.inf
    log_w_in = np.log1p(-outlier_weight)
    position_outlier_log_density = _uniform_log_density(X)
    outlier_log_density = position_outlier_log_density - (_LOG_4PI if oriented else 0.0)
    if oriented:
        assert X_hat is not None and Y_hat is not None and x_valid is not None and y_valid is not None  # see above
        Xh = np.where(x_valid[:, None], X_hat, 0.0)
        Yh = np.where(y_valid[:, None], Y_hat, 0.0)

    R = np.eye(3)
    t = np.zeros(3)
    kappa = 1.0
    sx2, sy2 = np.sum(X**2), np.sum(Y**2)
    sigma2 = (M * sx2 + N * sy2 - 2.0 * X.sum(0) @ Y.sum(0)) / (3.0 * M * N)
    if not sigma2 > 0:
        raise CalibrationInputError(f"{label}: all positions coincide; nothing to register")
    sigma2_floor = _SIGMA2_FLOOR * sigma2
    previous = None
    converged = False
    E = np.inf
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        # E-step (eq. 8) in the log domain, built in place on one (N, K) array: at 10⁶ pairs
        # every temporary costs as much as the arithmetic.
        Z = Y @ R.T + t
        candidates.update(X, Z)
        if candidates.kind == "dense":
            L = cdist(X, Z, "sqeuclidean")
        else:
            L = np.sum((X[:, None, :] - candidates.gather(Z)) ** 2, axis=2)
        L *= -0.5 / sigma2
        L += log_w_in - 1.5 * np.log(2.0 * np.pi * sigma2)
        L += candidates.log_prior()
        if oriented:
            # Pairs where either axis is undefined get the uniform 1/4π; Xh, Yh are zero
            # there, so κ·dot vanishes and only the normaliser needs the mask.
            assert x_valid is not None and y_valid is not None  # oriented
            Yr = Yh @ R.T
            if candidates.kind == "dense":
                L += kappa * (Xh @ Yr.T)
                both = x_valid[:, None] & y_valid[None, :]
            else:
                L += kappa * np.einsum("nd,nkd->nk", Xh, candidates.gather(Yr))
                both = x_valid[:, None] & candidates.gather(y_valid)
            L += np.where(both, _log_vmf_normaliser(kappa) + _LOG_4PI, 0.0) - _LOG_4PI
        if candidates.mask is not None:
            L[~candidates.mask] = -np.inf
        # log-sum-exp by hand: the posterior needs the same exponentials, so one pass of
        # exp serves both (scipy.special.logsumexp would compute and discard them).
        log_out = log_w_out + outlier_log_density
        shift = np.maximum(L.max(axis=1), log_out)
        L -= shift[:, None]
        P = np.exp(L, out=L)
        total = P.sum(axis=1) + np.exp(log_out - shift)
        P /= total[:, None]
        E = -float(np.sum(shift + np.log(total)))

        # M-step (eq. 9–15).
        p_n = P.sum(axis=1)
        p_m = candidates.column_sums(P)
        N_P = float(p_n.sum())
        if N_P <= 1e-12 * N:
            raise CalibrationInputError(
                f"{label}: every sensor point is explained as an outlier; "
                "is the coarse frame alignment right, or outlier_weight too high?"
            )
        S_x = p_n @ X
        S_y = p_m @ Y
        mu_x, mu_y = S_x / N_P, S_y / N_P
        S_yx = candidates.weighted_sum(P, Y).T @ X
        H1 = S_yx - N_P * np.outer(mu_y, mu_x)
        if oriented:
            H2 = candidates.weighted_sum(P, Yh).T @ Xh
            H = H1 / sigma2 + kappa * H2 if h_weighting == "likelihood" else H1 + H2
        else:
            H = H1
        R = rotation_from_cross_covariance(H)
        t = mu_x - R @ mu_y
        residual = (
            p_n @ np.sum(X**2, axis=1)
            + p_m @ np.sum(Y**2, axis=1)
            + N_P * t @ t
            - 2.0 * np.trace(R @ S_yx)
            - 2.0 * t @ S_x
            + 2.0 * t @ R @ S_y
        )
        sigma2 = max(residual / (3.0 * N_P), sigma2_floor)
        if oriented:
            assert x_valid is not None and y_valid is not None  # oriented
            W_valid = float(np.sum(candidates.weighted_sum(P, y_valid.astype(float)) * x_valid))
            r1 = np.trace(R @ H2) / W_valid if W_valid > 0 else 0.0
            norm_x = np.linalg.norm(X - mu_x, axis=1)
            norm_y = np.linalg.norm(Y - mu_y, axis=1)
            denominator = norm_x @ candidates.weighted_sum(P, norm_y)
            r2 = np.trace(R @ H1) / denominator if denominator > 0 else 0.0
            r = V_WEIGHT * r1 + (1.0 - V_WEIGHT) * r2 if W_valid > 0 else r2
            kappa = KAPPA_MAX if r >= 1.0 else float(np.clip(r * (3.0 - r * r) / (1.0 - r * r), KAPPA_MIN, KAPPA_MAX))
        report(progress, iteration / max_iterations, f"{label}: iteration {iteration}, σ = {np.sqrt(sigma2):.3g}")
        if sigma2 <= sigma2_floor:
            converged = True
            break
        if previous is not None and abs(previous - E) <= tol * N:
            converged = True
            break
        previous = E
    return MixtureRegistration(
        R=R,
        t=t,
        sigma2=float(sigma2),
        kappa=float(kappa),
        iterations=iteration,
        converged=converged,
        neg_log_likelihood=E,
        position_outlier_log_density=position_outlier_log_density,
    )


def _subsample(n: int, max_points: int) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_points)).astype(int))


def time_candidates(robot_t: np.ndarray, sensor_t: np.ndarray) -> tuple[Candidates, np.ndarray]:
    """Each sensor pose's ``2·TIME_NEIGHBOURS + 1`` robot poses nearest in time, and which sensor
    poses have any (those more than 3 median robot periods from every robot stamp have none)."""
    M = len(robot_t)
    right = np.clip(np.searchsorted(robot_t, sensor_t), 1, M - 1)
    left = right - 1
    nearest = np.where(np.abs(robot_t[left] - sensor_t) <= np.abs(robot_t[right] - sensor_t), left, right)
    period = float(np.median(np.diff(robot_t)))
    keep = np.abs(robot_t[nearest] - sensor_t) <= 3.0 * period
    offsets = np.arange(-TIME_NEIGHBOURS, TIME_NEIGHBOURS + 1)
    index = nearest[keep, None] + offsets[None, :]
    mask = (index >= 0) & (index < M)
    return Candidates("fixed", M, index=np.clip(index, 0, M - 1), mask=mask), np.flatnonzero(keep)


def inlier_probability(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    T_base_world: np.ndarray,
    registration: MixtureRegistration,
    outlier_weight: float,
) -> np.ndarray:
    """Per sensor pose, the posterior of the Gaussian against the outlier term given its
    time-paired robot pose (position only), used to weight the mount rotation's mean."""
    right = np.clip(np.searchsorted(robot.t, sensor.t), 1, len(robot) - 1)
    left = right - 1
    nearest = np.where(np.abs(robot.t[left] - sensor.t) <= np.abs(robot.t[right] - sensor.t), left, right)
    d2 = np.sum((transform_positions(T_base_world, sensor.positions) - robot.positions[nearest]) ** 2, axis=1)
    log_in = np.log1p(-outlier_weight) - 1.5 * np.log(2 * np.pi * registration.sigma2) - d2 / (2 * registration.sigma2)
    log_out = (np.log(outlier_weight) if outlier_weight > 0 else -np.inf) + registration.position_outlier_log_density
    posterior: npt.NDArray[np.float64] = np.exp(log_in - np.logaddexp(log_in, log_out))
    return posterior


def calibrate_mixture(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    *,
    oriented: bool,
    correspondence: bool,
    outlier_weight: float,
    max_iterations: int,
    tol: float,
    max_points: int,
    progress: ProgressCallback | None,
    method: str,
    h_weighting: Literal["likelihood", "printed"] = "likelihood",
    T_tcp_sensor_guess: np.ndarray | None = None,
) -> CalibrationResult:
    """Coarse alignment → EM registration → eq. 17 → mount rotation and residuals (HMM and CPD)."""
    robot.require(MIN_POSES)
    sensor.require(MIN_POSES)
    if max_points < MIN_POSES:
        raise CalibrationInputError(f"{method}: max_points must be at least {MIN_POSES}, got {max_points}")
    report(progress, 0.0, f"{method}: coarse frame alignment")
    T_cfa = coarse_frame_alignment(robot, sensor, T_tcp_sensor_guess)
    X = transform_positions(T_cfa, sensor.positions)
    Y = robot.positions
    if oriented:
        X_hat, x_valid = orientation_unit_vectors(np.einsum("ij,njk->nik", T_cfa[:3, :3], sensor.rotations))
        # The robot's reference is its pose at the sensor's first stamp, the instant the
        # coarse alignment ties (the robot log may start earlier).
        reference = robot.rotations[int(np.argmin(np.abs(robot.t - sensor.t[0])))]
        Y_hat, y_valid = orientation_unit_vectors(robot.rotations, reference)
    if correspondence:
        candidates, sensor_index = time_candidates(robot.t, sensor.t)
        if len(sensor_index) < MIN_POSES:
            raise CalibrationInputError(
                f"{method}: only {len(sensor_index)} {sensor.name} poses lie near a {robot.name} stamp in time, "
                f"at least {MIN_POSES} are needed for the time-correspondence mode"
            )
        robot_index = np.arange(len(robot))
    else:
        sensor_index = _subsample(len(sensor), max_points)
        robot_index = _subsample(len(robot), max_points)
        candidates = None
    # Centre both clouds so the M-step's sums do not lose digits to a far-off origin.
    cx = X[sensor_index].mean(axis=0)
    cy = Y[robot_index].mean(axis=0)
    args: tuple[np.ndarray, ...] = (X[sensor_index] - cx, Y[robot_index] - cy)
    if oriented:
        args += (X_hat[sensor_index], Y_hat[robot_index], x_valid[sensor_index], y_valid[robot_index])
    registration = register_mixture(
        *args,
        candidates=candidates,
        outlier_weight=outlier_weight,
        max_iterations=max_iterations,
        tol=tol,
        h_weighting=h_weighting,
        progress=progress,
        label=method,
    )
    T_fm = make_transform(registration.R, registration.t + cx - registration.R @ cy)  # eq. 16
    T_base_world = invert_transform(T_fm) @ T_cfa  # eq. 17
    weights = inlier_probability(robot, sensor, T_base_world, registration, outlier_weight)
    extra = {
        "sigma": float(np.sqrt(registration.sigma2)),
        "kappa": registration.kappa,
        "neg_log_likelihood": registration.neg_log_likelihood,
        "T_cfa": T_cfa.tolist(),
        "correspondence": correspondence,
        "points_registered": [int(len(sensor_index)), int(len(robot_index))],
        "inlier_fraction": float(np.mean(weights > 0.5)),
    }
    result = finish_result(
        method,
        robot,
        sensor,
        T_base_world,
        max_gap_s=RESIDUAL_MAX_GAP_S,
        iterations=registration.iterations,
        converged=registration.converged,
        sensor_weights=weights,
        extra=extra,
    )
    report(progress, 1.0, f"{method}: done after {registration.iterations} iterations")
    return result


def calibrate_hmm(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    *,
    correspondence: bool = False,
    outlier_weight: float = 0.1,
    max_iterations: int = 100,
    tol: float = 1e-6,
    max_points: int = 1000,
    progress: ProgressCallback | None = None,
    T_tcp_sensor_guess: np.ndarray | None = None,
) -> CalibrationResult:
    """P-III's camera-to-kinematic calibration: T_base_world by HMM registration, T_tcp_sensor
    the mount rotation (zero lever arm).

    ``robot``: T_base_tcp, ``sensor``: T_world_sensor, at least 10 poses each, lengths may
    differ.  ``correspondence``: restrict the posterior to the 5 robot poses nearest in time
    to each sensor pose (O(N)); otherwise correspondence-free on at most ``max_points`` poses
    of each trajectory, subsampled uniformly.  ``outlier_weight`` is w of eq. 4; ``tol`` the
    change of eq. 5 in nats per sensor point that ends EM.  Both modes need the stamps on
    one clock for the mount rotation and the residuals (pairs within 0.05 s).  ``progress``
    gets (fraction done, message) once per iteration.  ``T_tcp_sensor_guess``: the nominal
    mount for the coarse alignment (default identity: sensor axes along the TCP axes); EM
    only refines it locally, so a mount turned by tens of degrees (a camera rolled 90° on
    the wrist) needs it, or the registration ends in a wrong local optimum.
    """
    return calibrate_mixture(
        robot,
        sensor,
        oriented=True,
        correspondence=correspondence,
        outlier_weight=outlier_weight,
        max_iterations=max_iterations,
        tol=tol,
        max_points=max_points,
        progress=progress,
        method="hmm",
        T_tcp_sensor_guess=T_tcp_sensor_guess,
    )
