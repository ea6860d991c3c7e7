"""The equations of confidence-weighted fusion, one function each (docs/methods.md §3–5).

Array functions for analysis and tests; the per-tick filter (:mod:`core.fusion.fusion`)
uses the same formulas on Python floats.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["inverse_variance_weights", "fused_variance", "window_length", "gma_filter", "smoothing_step"]


def inverse_variance_weights(variances: npt.ArrayLike, axis: int = 0) -> npt.NDArray[np.float64]:
    """Weights ``w_i = (1/σ_i²) / Σ_j (1/σ_j²)`` along ``axis`` (P-IV eq. 4, as corrected in
    docs/methods.md §3: the printed eq. 4 lacks the division, which the minimiser of eq. 3 under
    ``Σ w_i = 1`` has).  Non-negative and summing to 1.  A zero variance takes all the
    weight (shared equally among the zero-variance inputs)."""
    var = np.asarray(variances, dtype=float)
    if np.any(var < 0) or not np.all(np.isfinite(var)):
        raise ValueError("variances must be finite and non-negative")
    zero = var == 0
    any_zero = np.any(zero, axis=axis, keepdims=True)
    inv: npt.NDArray[np.float64] = np.where(any_zero, zero.astype(float), 1.0 / np.where(zero, 1.0, var))
    total: npt.NDArray[np.float64] = inv.sum(axis=axis, keepdims=True)
    return inv / total


def fused_variance(weights: npt.ArrayLike, variances: npt.ArrayLike, axis: int = 0) -> npt.NDArray[np.float64] | float:
    """``σ_F² = Σ w_i² σ_i²`` (P-IV eq. 3, the variance of the weighted sum of independent
    inputs; docs/methods.md §3).  With the weights of eq. 4 this is ``1 / Σ 1/σ_i²`` ≤ min σ_i²."""
    w = np.asarray(weights, dtype=float)
    fused: npt.NDArray[np.float64] | float = np.sum(w * w * np.asarray(variances, dtype=float), axis=axis)
    return fused  # a float (numpy.float64) for 1-d inputs


def window_length(means: npt.ArrayLike, k_N: float, N_min: int, N_max: int) -> npt.NDArray[np.int_] | int:
    """Next sliding-window length ``N = round(k_N · max_j |μ_1 − μ_j|)`` clamped to
    ``[N_min, N_max]`` (P-IV eq. 7).  ``means`` (n, ...): the window means of the n ≥ 2
    sources, the first being the reference μ_1; one N per trailing element."""
    mu = np.asarray(means, dtype=float)
    if mu.shape[0] < 2:
        raise ValueError("eq. 7 needs the window means of at least two sources")
    d = np.max(np.abs(mu[0] - mu[1:]), axis=0)
    N = np.clip(np.rint(k_N * d), N_min, N_max).astype(int)
    return int(N) if N.ndim == 0 else N


def gma_filter(x: npt.ArrayLike, alpha: float, axis: int = 0) -> npt.NDArray[np.float64]:
    """Geometric moving average ``X_i = (1 − α) X_{i−1} + α x_i`` with ``X_0 = x_0``
    (P-II eq. 5, P-IV eq. 12), along ``axis``."""
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"GMA filter gain alpha must be in (0, 1], got {alpha}")
    from scipy.signal import lfilter  # offline analysis only: kept out of the core process's imports

    x = np.asarray(x, dtype=float)
    x = np.moveaxis(x, axis, 0)
    zi = ((1.0 - alpha) * x[0])[None]
    y, _ = lfilter([alpha], [1.0, -(1.0 - alpha)], x, axis=0, zi=zi)
    out: npt.NDArray[np.float64] = np.moveaxis(y, 0, axis)
    return out


def smoothing_step(
    x_hat: float, x_F0: float, x_F: float, elapsed: float, epsilon: float, t1: float, t2: float
) -> float:
    """Transition smoothing (P-IV eq. 8–11, reading of docs/methods.md §5), ``elapsed`` seconds
    after a transition at which the last output was ``x_hat`` and the new fused value ``x_F0``;
    ``x_F`` is the fused value now.  If the jump was below ε (eq. 8), or the approach is over,
    the output is ``x_F``; otherwise the offset ``x_hat − x_F0`` decays along the line of
    eq. 10 through ``(t1, x_hat − x_F0)`` and ``(t2, 0)``, evaluated at ``t1 + elapsed`` (eq. 11)
    and added to ``x_F``."""
    if abs(x_hat - x_F0) < epsilon or elapsed >= t2 - t1:
        return x_F
    p1 = (0.0 - (x_hat - x_F0)) / (t2 - t1)  # eq. 10: slope …
    p2 = (x_hat - x_F0) - p1 * t1  # … and offset of the line
    return x_F + p1 * (t1 + elapsed) + p2  # eq. 11
