"""Recorded or simulated pose trajectories through :class:`PoseFusion`, on a loop clock.

The same code as the live gateway: each source is sampled onto the loop clock with its
latest sample held (the latest sample that has *arrived* by the tick: acquired at ``t_ns``
and delivered ``latency`` later), it is available while that sample's acquisition time is at
most ``timeout`` old -- so a source whose samples stop is lost, and the transition smoothing
applies -- and each tick goes through ``PoseFusion.step`` with the samples' acquisition
times, as the mailboxes give them to the loop.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.fusion.fusion import STATES, PoseFusion
from core.fusion.params import FusionParams, FusionSource, Prefilter

__all__ = ["Trajectory", "FusedRun", "fuse_trajectories"]


@dataclass
class Trajectory:
    """Poses with their own timestamps: ``t_ns`` (M,) increasing, ``position`` (M, 3) [m],
    ``quaternion`` (M, 4) ``[w, x, y, z]``."""

    t_ns: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        self.position = np.asarray(self.position, dtype=float)
        self.quaternion = np.asarray(self.quaternion, dtype=float)
        M = len(self.t_ns)
        if self.position.shape != (M, 3) or self.quaternion.shape != (M, 4):
            raise ValueError(
                f"trajectory: {M} timestamps but positions {self.position.shape} and "
                f"quaternions {self.quaternion.shape}; expected (M, 3) and (M, 4)"
            )
        if M and np.any(np.diff(self.t_ns) <= 0):
            k = int(np.nonzero(np.diff(self.t_ns) <= 0)[0][0])
            raise ValueError(
                f"trajectory: timestamps must increase, but sample {k + 1} "
                f"({self.t_ns[k + 1]} ns) is not after sample {k} ({self.t_ns[k]} ns)"
            )
        if not (np.isfinite(self.position).all() and np.isfinite(self.quaternion).all()):
            raise ValueError("trajectory: positions and quaternions must be finite")
        norms = np.linalg.norm(self.quaternion, axis=1)
        if M and norms.min() < 1e-9:
            raise ValueError(f"trajectory: quaternion of sample {int(np.argmin(norms))} is zero")


@dataclass
class FusedRun:
    """Per tick: the fused pose and the fusion's state (arrays over ticks K)."""

    names: tuple[str, ...]
    variables: tuple[str, ...]
    t_ns: np.ndarray  # (K,)
    valid: np.ndarray  # (K,)
    position: np.ndarray  # (K, 3)
    quaternion: np.ndarray  # (K, 4)
    state: np.ndarray  # (K,) index into core.fusion.STATES
    selected: list[str | None]  # (K,) "fused", a source name, or None
    available: np.ndarray  # (K, n)
    weights: np.ndarray  # (K, n, V)
    variances: np.ndarray  # (K, n, V)
    fused_variance: np.ndarray  # (K, V)
    window: np.ndarray  # (K, V)
    smoothing: np.ndarray  # (K, V)
    rejections: np.ndarray  # (K, n)
    euler: np.ndarray  # (K, 3) the output's XYZ Euler angles (paper: as fused)


def fuse_trajectories(
    sources: Mapping[str, Trajectory],
    params: FusionParams,
    rate_hz: float,
    timeout_s: float = 0.1,
    epsilon_calib: Mapping[str, float] | None = None,
    prefilter: Mapping[str, Prefilter] | None = None,
    t_start_ns: int | None = None,
    t_end_ns: int | None = None,
    latency_s: Mapping[str, float] | None = None,
) -> FusedRun:
    """Fuse ``sources`` (in preference order) on a loop clock of ``rate_hz``, from the first to
    the last sample of any source unless ``t_start_ns`` / ``t_end_ns`` are given.
    ``latency_s``: per source, the delay from acquisition to arrival (default 0)."""
    if not sources:
        raise ValueError("fuse_trajectories needs at least one source")
    names = tuple(sources)
    eps = epsilon_calib or {}
    pf = prefilter or {}
    fusion = PoseFusion(params, [FusionSource(n, eps.get(n, 0.01), pf.get(n)) for n in names])
    trajs = [sources[n] for n in names]
    nonempty = [tr for tr in trajs if len(tr.t_ns)]
    if not nonempty:
        raise ValueError("every source trajectory is empty")
    t0 = min(int(tr.t_ns[0]) for tr in nonempty) if t_start_ns is None else int(t_start_ns)
    t1 = max(int(tr.t_ns[-1]) for tr in nonempty) if t_end_ns is None else int(t_end_ns)
    period = int(round(1e9 / rate_hz))
    ticks = t0 + period * np.arange((t1 - t0) // period + 1, dtype=np.int64)
    K, n = len(ticks), len(names)
    timeout_ns = int(round(timeout_s * 1e9))
    idx = np.empty((K, n), dtype=np.int64)
    avail = np.zeros((K, n), dtype=bool)
    lat = latency_s or {}
    for i, tr in enumerate(trajs):
        arrival = tr.t_ns + int(round(lat.get(names[i], 0.0) * 1e9))
        idx[:, i] = np.searchsorted(arrival, ticks, side="right") - 1
        ok = idx[:, i] >= 0
        last_t = np.where(ok, tr.t_ns[np.maximum(idx[:, i], 0)] if len(tr.t_ns) else 0, 0)
        avail[:, i] = ok & (ticks - last_t <= timeout_ns)
    samples = [np.concatenate([tr.position, tr.quaternion], axis=1).tolist() for tr in trajs]
    stamps = [tr.t_ns.tolist() for tr in trajs]
    V = fusion.V
    out_sel: list[str | None]
    out_valid, out_state, out_sel = [], [], []
    out_p, out_q, out_e = [], [], []
    out_w, out_v, out_fv, out_N, out_s, out_r = [], [], [], [], [], []
    state_code = {s: k for k, s in enumerate(STATES)}
    poses: list[Any] = [None] * n  # None until a source's first sample: it is unavailable then, not read
    st = [0] * n
    idx_l = idx.tolist()
    avail_l = avail.tolist()
    for k, t in enumerate(ticks.tolist()):
        row, a_row = idx_l[k], avail_l[k]
        for i in range(n):
            j = row[i]
            if j >= 0:
                poses[i] = samples[i][j]
                st[i] = stamps[i][j]
        o = fusion.step(t, a_row, st, poses)
        out_valid.append(o.valid)
        out_state.append(state_code[o.state])
        if not o.valid:
            out_sel.append(None)
        elif o.state == "fused":
            out_sel.append("fused")
        else:
            out_sel.append(names[o.passthrough if o.passthrough is not None else o.contributing[0]])
        out_p.append(o.position)
        out_q.append(o.quaternion)
        out_e.append(fusion.euler() if o.valid else (np.nan, np.nan, np.nan))
        out_w.append([list(w) for w in o.weights])
        out_v.append([list(v) for v in o.variances])
        out_fv.append(list(o.fused_variance))
        out_N.append(list(o.window))
        out_s.append(list(o.smoothing))
        out_r.append(list(o.rejections))
    valid = np.array(out_valid, dtype=bool)
    position = np.array(out_p, dtype=float).reshape(K, 3)
    quaternion = np.array(out_q, dtype=float).reshape(K, 4)
    position[~valid] = np.nan
    quaternion[~valid] = np.nan
    return FusedRun(
        names=names,
        variables=fusion.variables,
        t_ns=ticks,
        valid=valid,
        position=position,
        quaternion=quaternion,
        state=np.array(out_state, dtype=np.int8),
        selected=out_sel,
        available=avail,
        weights=np.array(out_w, dtype=float).reshape(K, n, V),
        variances=np.array(out_v, dtype=float).reshape(K, n, V),
        fused_variance=np.array(out_fv, dtype=float).reshape(K, V),
        window=np.array(out_N, dtype=np.int64).reshape(K, V),
        smoothing=np.array(out_s, dtype=bool).reshape(K, V),
        rejections=np.array(out_r, dtype=np.int64).reshape(K, n),
        euler=np.array(out_e, dtype=float).reshape(K, 3),
    )
