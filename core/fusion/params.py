"""Parameters of the fusion (defaults: P-IV Table 1) and of its sources."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = [
    "PAPER",
    "SO3",
    "ORIENTATION_MODES",
    "VARIABLES",
    "Prefilter",
    "FusionSource",
    "FusionParams",
    "chi2_3_quantile",
]

PAPER, SO3 = "paper", "so3"
#: so3: residuals a source needs before it can take part (its noise variance exists).
NOISE_READY_SAMPLES = 5
ORIENTATION_MODES = (SO3, PAPER)
#: The fused variables of each mode (a, b, c: intrinsic XYZ Euler angles, as the papers report).
VARIABLES = {PAPER: ("x", "y", "z", "a", "b", "c"), SO3: ("x", "y", "z", "orientation")}


@dataclass(frozen=True)
class Prefilter:
    """Geometric moving average on a source's samples (P-II eq. 5, P-IV eq. 12); P-II used
    α = 0.02 on the marker orientations."""

    alpha: float
    position: bool = False
    orientation: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"prefilter alpha must be in (0, 1], got {self.alpha}")


@dataclass(frozen=True)
class FusionSource:
    """One fused source: its name and ε_calib, the largest absolute residual of its extrinsic
    calibration [m] (P-IV §3.4)."""

    name: str
    epsilon_calib: float = 0.01
    prefilter: Prefilter | None = None


@dataclass(frozen=True)
class FusionParams:
    """Names follow P-IV (Table 1 defaults); see docs/methods.md §3–5."""

    orientation: str = SO3  # "so3" (our default) or "paper" (the thesis, per variable)
    N_min: int = 200  # eq. 7 clamp
    N_max: int = 4000  # eq. 7 clamp; also the start-up window
    k_N: float = 30e4  # eq. 7 gain
    k_epsilon: float = 1.0  # ε = k_ε · ε_calib
    t1: float = 0.0  # eq. 10 [s]
    t2: float = 0.5  # eq. 10 [s]
    Ts: float = 1e-3  # sampling period [s]: the loop period
    smoothing: bool = True  # transition smoothing (eq. 8–11)
    epsilon_calib_orientation: float = math.radians(2.0)  # [rad], the orientation ε_calib
    # so3 only: χ² gate on each source's innovation
    gate: bool = True
    gate_probability: float = 0.99999  # χ²(3) 25.9; the noise variance is itself estimated
    gate_max_consecutive: int = 5  # rejected samples in a row after which the source is re-seeded
    gate_floor_m: float = 1e-3  # noise floor added to a source's σ in the gate [m]
    gate_floor_rad: float = math.radians(0.1)
    noise_min_samples: int = 30  # so3: a noise window holds at least this many residuals,
    #                                  and the gate acts once a source has that many
    # variance floors (weights stay finite for a noise-free signal)
    variance_floor_position: float = 1e-12  # [m²]
    variance_floor_orientation: float = 1e-12  # [rad²]
    gate_threshold: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        problems = []
        if self.orientation not in ORIENTATION_MODES:
            problems.append(f"orientation must be one of {ORIENTATION_MODES}, got {self.orientation!r}")
        if not 2 <= self.N_min <= self.N_max:
            problems.append(f"need 2 <= N_min <= N_max, got N_min={self.N_min}, N_max={self.N_max}")
        if not (self.k_N >= 0 and self.k_epsilon >= 0 and math.isfinite(self.k_N)):
            problems.append("k_N and k_epsilon must be finite and non-negative")
        if not self.t2 > self.t1:
            problems.append(f"t2 must be after t1, got t1={self.t1}, t2={self.t2}")
        if not self.Ts > 0:
            problems.append(f"Ts must be positive, got {self.Ts}")
        if not 0.5 < self.gate_probability < 1.0:
            problems.append(f"gate_probability must be in (0.5, 1), got {self.gate_probability}")
        if self.gate_max_consecutive < 1 or self.noise_min_samples < NOISE_READY_SAMPLES:
            problems.append(f"gate_max_consecutive must be >= 1 and noise_min_samples >= {NOISE_READY_SAMPLES}")
        if (
            min(self.gate_floor_m, self.gate_floor_rad, self.epsilon_calib_orientation) < 0
            or min(self.variance_floor_position, self.variance_floor_orientation) <= 0
        ):
            problems.append("floors must be non-negative (variance floors positive)")
        if problems:
            raise ValueError("fusion parameters: " + "; ".join(problems))
        object.__setattr__(self, "gate_threshold", chi2_3_quantile(self.gate_probability))

    @property
    def variables(self) -> tuple[str, ...]:
        return VARIABLES[self.orientation]


def chi2_3_quantile(p: float) -> float:
    """Quantile of the χ² distribution with 3 degrees of freedom, by bisection on its CDF
    ``erf(√(x/2)) − √(2x/π)·e^(−x/2)`` (no scipy.stats import in the core process)."""

    def cdf(x: float) -> float:
        return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)

    lo, hi = 0.0, 200.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
