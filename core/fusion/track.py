"""The state the fusion keeps for each source: its current (filtered) value, its windows,
and in ``so3`` mode its noise estimate and χ² gate."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from core.fusion.params import NOISE_READY_SAMPLES, PAPER, FusionParams, FusionSource
from core.fusion.rotations import euler_xyz_rows, nlerp, rotvec_between, unwrap_to
from core.fusion.window import HeldMean, SlidingSums, StampedWindow
from core.se3 import _quat_from_rows, _rows_from_quat

NAN = math.nan
#: so3 noise windows: x, y, z (one channel each) and orientation (the three rotation axes).
NOISE_GROUPS = ((0,), (1,), (2,), (3, 4, 5))
#: … and the gate's, over N_max ticks: a variance from a short window has heavy tails (an
#: F rather than a χ² statistic), which would reject good samples.
GATE_GROUPS = ((0, 1, 2), (3, 4, 5))
GATE_EVERY = 8  # the gate's long windows change slowly: refreshed every 8th residual

#: A unit quaternion ``(w, x, y, z)`` as Python floats.
Quat = tuple[float, float, float, float]
#: A source's pose as :func:`read_pose` takes it: a 4x4 transform, or 7 numbers ``px py pz qw qx qy qz``.
PoseLike = npt.NDArray[np.float64] | Sequence[float]


def read_pose(pose: PoseLike) -> tuple[list[float], Quat]:
    """(position, unit quaternion w-x-y-z) of a 4x4 transform or of 7 numbers
    ``px py pz qw qx qy qz``."""
    if type(pose) is np.ndarray and pose.shape == (4, 4):
        (a, b, c, x), (d, e, f, y), (g, h, i, z), _ = pose.tolist()
        return [x, y, z], _quat_from_rows(a, b, c, d, e, f, g, h, i)
    px, py, pz, w, qx, qy, qz = pose
    n = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    if not (n > 1e-12 and n < math.inf):
        raise ValueError(f"pose quaternion has norm {n!r}")
    return [float(px), float(py), float(pz)], (w / n, qx / n, qy / n, qz / n)


class Track:
    """One source inside :class:`~core.fusion.fusion.PoseFusion`."""

    def __init__(self, index: int, source: FusionSource, params: FusionParams) -> None:
        self.index = index
        self.name = source.name
        self.params = params
        self.paper = params.orientation == PAPER
        pf = source.prefilter
        self.alpha_p = pf.alpha if pf is not None and pf.position else 0.0
        self.alpha_q = pf.alpha if pf is not None and pf.orientation else 0.0
        # GMA on white noise leaves α/(2 − α) of its variance (used by so3 to weight it).
        self.scale_p = self.alpha_p / (2.0 - self.alpha_p) if self.alpha_p else 1.0
        self.scale_q = self.alpha_q / (2.0 - self.alpha_q) if self.alpha_q else 1.0
        self.rejections = 0
        self.reseeds = 0
        self.joined_before = False
        if self.paper:
            self.stats = SlidingSums(6, params.N_max)
        else:
            self.noise = StampedWindow(6, params.N_max, 6)
            self._gate_spans = (params.N_max, params.N_max)
            self.pair = HeldMean(6, params.N_max)
        self.deactivate()

    # -- availability ---------------------------------------------------------------------
    def deactivate(self) -> None:
        """The source is unavailable: its windows and history restart when it returns."""
        self.active = False
        self.joined = False
        self.count = 0
        self.last_sample_t: int | None = None
        self.value_t = 0  # acquisition time of the sample behind the value
        self.changed = False
        self.p = [0.0, 0.0, 0.0]
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.value = [0.0] * 6  # paper: x y z a b c (filtered)
        V = len(self.params.variables)
        self.var = [NAN] * V  # per fused variable, for the weights
        self.mean = [NAN] * V
        self.have_value = False
        self.pair_ref: Track | None = None
        # so3: a change of the difference to book (eq. 7): (tick, reference p, q, own p, q)
        self.pair_due: tuple[int, list[float], Quat, list[float], Quat] | None = None
        self.var_seq = getattr(self, "var_seq", 0) + 1  # counts changes of ``var``
        self.var_seq_out = -1
        self.consecutive = 0
        self._h1: tuple[int, list[float], Quat] | None = None  # so3: last accepted sample (t, p, q)
        self._h2: tuple[int, list[float], Quat] | None = None  # … and the one before
        self._omega = (0.0, 0.0, 0.0)  # body-frame rotation increment h2 → h1
        self.raw_var = [NAN] * 6  # so3: per-channel noise variance of the raw samples
        self.gate_var = [NAN] * 6  # so3: the same over N_max ticks, for the gate
        self.pending: tuple[int, tuple[float, ...]] | None = None  # so3: residual not yet in the window
        if self.paper:
            self.stats.reset()
        else:
            self.noise.reset()
            self.pair.reset()

    # -- samples ----------------------------------------------------------------------------
    def sample_paper(self, pose: PoseLike, output_euler: list[float] | None) -> None:
        p, q = read_pose(pose)
        r = _rows_from_quat(*q)
        a, b, c = euler_xyz_rows(*r)
        v = self.value
        ref: list[float] | None
        if self.have_value:
            ref = v[3:]
        else:
            ref = output_euler  # a (re)starting source joins the output's branch of the angles
        if ref is not None:
            a, b, c = unwrap_to(a, ref[0]), unwrap_to(b, ref[1]), unwrap_to(c, ref[2])
        new = (p[0], p[1], p[2], a, b, c)
        if not self.have_value:
            v[:] = new
            self.have_value = True
            return
        ap, aq = self.alpha_p, self.alpha_q
        for k in range(6):
            alpha = ap if k < 3 else aq
            v[k] = new[k] if alpha == 0.0 else v[k] + alpha * (new[k] - v[k])

    def sample_so3(self, t_ns: int, pose: PoseLike, tick: int) -> bool:
        """A new sample: χ² gate against the source's own constant-velocity prediction, then
        the value (after the prefilter); its residual goes into the noise window on the
        next tick.  Returns False when the gate rejected it (the last value is held)."""
        p, q = read_pose(pose)
        prm = self.params
        h1, h2 = self._h1, self._h2
        residual = None
        if h1 is not None and t_ns > h1[0]:
            omega = rotvec_between(h1[2], q)
            if h2 is not None:
                rho = (t_ns - h1[0]) / (h1[0] - h2[0])
                s = 1.0 / math.sqrt(1.0 + (1.0 + rho) ** 2 + rho * rho)  # residual std / noise std
                p1, p2 = h1[1], h2[1]
                w0 = self._omega
                residual = (
                    (p[0] - p1[0] - rho * (p1[0] - p2[0])) * s,
                    (p[1] - p1[1] - rho * (p1[1] - p2[1])) * s,
                    (p[2] - p1[2] - rho * (p1[2] - p2[2])) * s,
                    (omega[0] - rho * w0[0]) * s,
                    (omega[1] - rho * w0[1]) * s,
                    (omega[2] - rho * w0[2]) * s,
                )
                if prm.gate and self.noise.m >= prm.noise_min_samples and self._rejected(residual):
                    # As if the sample had not come: the source's last accepted value is held.
                    self.rejections += 1
                    self.consecutive += 1
                    if self.consecutive < prm.gate_max_consecutive:
                        return False
                    # A persistent change, not an outlier: start the prediction afresh here.
                    self.reseeds += 1
                    residual = None
                    h1 = None
            self._omega = omega
        self.consecutive = 0
        if h1 is None or t_ns <= h1[0]:
            self._h1, self._h2 = (t_ns, p, q), None
        else:
            self._h1, self._h2 = (t_ns, p, q), h1
        if residual is not None:
            # Into the noise window on the next tick (flush_noise): this tick has the gate and
            # the new value to fuse; splitting the work keeps the worst tick short.
            self.pending = (tick, residual)
        # value (GMA prefilter, P-IV eq. 12)
        if not self.have_value:
            self.p, self.q, self.have_value = p, q, True
        else:
            ap = self.alpha_p
            if ap:
                cp = self.p
                self.p = [cp[0] + ap * (p[0] - cp[0]), cp[1] + ap * (p[1] - cp[1]), cp[2] + ap * (p[2] - cp[2])]
            else:
                self.p = p
            self.q = nlerp(self.q, q, self.alpha_q) if self.alpha_q else q
        return True

    def flush_noise(self, tick: int, N: list[int]) -> None:
        """so3: the residual of the last sample into the noise window, and new variances."""
        assert self.pending is not None  # PoseFusion.step calls this only when a residual is pending
        stamp, residual = self.pending
        self.pending = None
        self.noise.push(stamp, residual)
        self.update_noise(tick, N)

    def _rejected(self, r: Sequence[float]) -> bool:
        prm = self.params
        v = self.gate_var
        fm, fr = prm.gate_floor_m**2, prm.gate_floor_rad**2
        chi_p = r[0] * r[0] / (v[0] + fm) + r[1] * r[1] / (v[1] + fm) + r[2] * r[2] / (v[2] + fm)
        chi_q = r[3] * r[3] / (v[3] + fr) + r[4] * r[4] / (v[4] + fr) + r[5] * r[5] / (v[5] + fr)
        return not (chi_p <= prm.gate_threshold and chi_q <= prm.gate_threshold)

    def update_noise(self, tick: int, N: list[int]) -> None:
        """so3: each channel's noise variance over the residuals of the last N ticks
        (N of its fused variable), and the variances that weight this source."""
        prm = self.params
        rv = self.raw_var
        nw = self.noise
        nw.variances_into(tick, N, NOISE_GROUPS, prm.noise_min_samples, rv)
        if nw.m < 64 or nw.m % GATE_EVERY == 0:
            nw.variances_into(tick, self._gate_spans, GATE_GROUPS, prm.noise_min_samples, self.gate_var, 4)
        fp, fq = prm.variance_floor_position, prm.variance_floor_orientation
        var = self.var
        sp = self.scale_p
        x = rv[0] * sp
        var[0] = x if x > fp else fp
        x = rv[1] * sp
        var[1] = x if x > fp else fp
        x = rv[2] * sp
        var[2] = x if x > fp else fp
        x = (rv[3] + rv[4] + rv[5]) * (self.scale_q / 3.0)
        var[3] = x if x > fq else fq
        self.var_seq += 1

    @property
    def noise_ready(self) -> bool:
        return self.noise.m >= NOISE_READY_SAMPLES

    def pair_diff(self, ref: Track) -> tuple[float, ...]:
        return pair_diff(ref.p, ref.q, self.p, self.q)


def pair_diff(rp: Sequence[float], rq: Sequence[float], p: Sequence[float], q: Sequence[float]) -> tuple[float, ...]:
    """so3, eq. 7: a source's difference from the reference source: position, and the
    rotation vector of its orientation seen from the reference's."""
    r = rotvec_between(rq, q)
    return (rp[0] - p[0], rp[1] - p[1], rp[2] - p[2], r[0], r[1], r[2])
