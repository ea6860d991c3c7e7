"""The state the fusion keeps for each source: its current (filtered) value, its windows,
and in ``so3`` mode its noise estimate and χ² gate."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from core.fusion.params import NOISE_READY_SAMPLES, PAPER, FusionParams, FusionSource
from core.fusion.rotations import euler_xyz_rows, nlerp, rotvec_between, unwrap_to
from core.fusion.window import StampedWindow
from core.se3 import _quat_from_rows, _rows_from_quat

NAN = math.nan
#: so3 noise windows: x, y, z (one channel each) and orientation (the three rotation axes).
NOISE_GROUPS = ((0,), (1,), (2,), (3, 4, 5))
#: … and the gate's, over N_max ticks: a variance from a short window has heavy tails (an
#: F rather than a χ² statistic), which would reject good samples.
GATE_GROUPS = ((0, 1, 2), (3, 4, 5))
GATE_EVERY = 8  # the gate's long windows change slowly: refreshed every 8th residual
#: paper: one window per fused variable (x y z a b c); so3 eq. 7: x, y, z and the rotation vector.
PAPER_GROUPS = ((0,), (1,), (2,), (3,), (4,), (5,))
PAIR_GROUPS = NOISE_GROUPS
#: Accepted samples kept per source to interpolate it at another source's acquisition time
#: (eq. 7 in so3): at 1 kHz, 256 samples reach back past any latency or sample period we meet.
HISTORY = 256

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
        # Every window holds the source's *new* samples, stamped with their acquisition times,
        # over a span of N ticks of time (N·Ts): a held value is not a new measurement.
        cap = max(params.N_max, params.noise_min_samples) + 1
        if self.paper:
            self.stats = StampedWindow(6, cap, 6)  # the filtered values x y z a b c
        else:
            self.noise = StampedWindow(6, cap, 6)  # residuals: x, y, z, rotation; gate: 2 more
            span = int(round(params.N_max * params.Ts * 1e9))
            self._gate_spans = (span, span)
            self.pair = StampedWindow(6, cap, 4)  # eq. 7: differences from the reference source
        # so3: the last HISTORY accepted values (t, p, q), oldest first
        self._hist: deque[tuple[int, list[float], Quat]] = deque(maxlen=HISTORY)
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
        self.pair_t = -1  # so3: acquisition time of the last difference booked (eq. 7)
        self.var_seq = getattr(self, "var_seq", 0) + 1  # counts changes of ``var``
        self.stats_due = True  # paper: the window statistics are to be (re)computed
        self.var_seq_out = -1
        self.consecutive = 0
        self.jumped = False  # so3: the last re-seed jumped beyond the noise (a transition)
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
            self._hist.clear()

    # -- samples ----------------------------------------------------------------------------
    def sample_paper(self, t_ns: int, pose: PoseLike, output_euler: list[float] | None) -> None:
        """A new sample: the value (after the prefilter), and into the window statistics."""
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
        else:
            ap, aq = self.alpha_p, self.alpha_q
            for k in range(6):
                alpha = ap if k < 3 else aq
                v[k] = new[k] if alpha == 0.0 else v[k] + alpha * (new[k] - v[k])
        self.stats.push(t_ns, v)

    def sample_so3(self, t_ns: int, pose: PoseLike) -> bool:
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
                    self.jumped = self._jump(p, q)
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
            # the new value to fuse; splitting the work keeps the worst tick short.  Stamped
            # with the acquisition time: the window is the samples of the last N·Ts.
            self.pending = (t_ns, residual)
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
        hist = self._hist
        if hist and t_ns <= hist[-1][0]:
            hist.clear()  # a clock that went back: no interpolation across it
        hist.append((t_ns, self.p, self.q))
        return True

    def value_at(self, t_ns: int) -> tuple[list[float], Quat] | None:
        """so3: the source's value at acquisition time ``t_ns``, interpolated linearly (nlerp
        for the orientation) between the accepted samples around it; None outside them."""
        hist = self._hist
        k = len(hist) - 1
        if k < 0 or t_ns > hist[k][0]:
            return None
        # Written out (no bisect with a key): the time sought is nearly always among the last few.
        while k > 0 and hist[k - 1][0] > t_ns:
            k -= 1
        t1, p1, q1 = hist[k]
        if t1 == t_ns:
            return p1, q1
        if k == 0:
            return None
        t0, p0, q0 = hist[k - 1]
        f = (t_ns - t0) / (t1 - t0)
        g = 1.0 - f
        return [g * p0[0] + f * p1[0], g * p0[1] + f * p1[1], g * p0[2] + f * p1[2]], nlerp(q0, q1, f)

    def book_pair(self, ref: Track) -> None:
        """so3, eq. 7: this source's difference from the reference, at the later of the two
        sources' common acquisition times -- the older of their latest samples, the other
        source interpolated there -- so that unequal latencies and sample rates do not enter
        the difference (the tick at which a held value is seen does not matter)."""
        t_c = ref.value_t if ref.value_t < self.value_t else self.value_t
        if t_c <= self.pair_t:
            return
        self.pair_t = t_c
        a = ref.value_at(t_c) if ref.value_t != t_c else (ref.p, ref.q)
        b = self.value_at(t_c) if self.value_t != t_c else (self.p, self.q)
        if a is None or b is None:
            return  # one of them has no samples around t_c yet (it just started)
        self.pair.push(t_c, pair_diff(a[0], a[1], b[0], b[1]))

    def flush_noise(self, now_ns: int, spans: list[int]) -> None:
        """so3: the residual of the last sample into the noise window, and new variances."""
        assert self.pending is not None  # PoseFusion.step calls this only when a residual is pending
        stamp, residual = self.pending
        self.pending = None
        self.noise.push(stamp, residual)
        self.update_noise(now_ns, spans)

    def _jump(self, p: Sequence[float], q: Quat) -> bool:
        """After a rejection burst: is the accepted sample a jump from the held value beyond
        what the noise explains (χ² of the difference of two noisy samples, 2σ² per channel)?
        Only then is the re-seed a transition; a burst that followed one unlucky accepted
        sample (which skews the prediction for the next few) is not."""
        prm = self.params
        v = self.gate_var
        fm, fr = prm.gate_floor_m**2, prm.gate_floor_rad**2
        cp = self.p
        r = rotvec_between(self.q, q)
        d0, d1, d2 = p[0] - cp[0], p[1] - cp[1], p[2] - cp[2]
        chi_p = (d0 * d0 / (v[0] + fm) + d1 * d1 / (v[1] + fm) + d2 * d2 / (v[2] + fm)) / 2.0
        chi_q = (r[0] * r[0] / (v[3] + fr) + r[1] * r[1] / (v[4] + fr) + r[2] * r[2] / (v[5] + fr)) / 2.0
        return not (chi_p <= prm.gate_threshold and chi_q <= prm.gate_threshold)

    def _rejected(self, r: Sequence[float]) -> bool:
        prm = self.params
        v = self.gate_var
        fm, fr = prm.gate_floor_m**2, prm.gate_floor_rad**2
        chi_p = r[0] * r[0] / (v[0] + fm) + r[1] * r[1] / (v[1] + fm) + r[2] * r[2] / (v[2] + fm)
        chi_q = r[3] * r[3] / (v[3] + fr) + r[4] * r[4] / (v[4] + fr) + r[5] * r[5] / (v[5] + fr)
        return not (chi_p <= prm.gate_threshold and chi_q <= prm.gate_threshold)

    def update_noise(self, now_ns: int, spans: list[int]) -> None:
        """so3: each channel's noise variance over the residuals of the samples acquired in
        the last N·Ts (N of its fused variable; ``spans`` in ns), at least
        ``noise_min_samples`` of them, and the variances that weight this source."""
        prm = self.params
        rv = self.raw_var
        nw = self.noise
        nw.variances_into(now_ns, spans, NOISE_GROUPS, prm.noise_min_samples, rv)
        if nw.m < 64 or nw.m % GATE_EVERY == 0:
            nw.variances_into(now_ns, self._gate_spans, GATE_GROUPS, prm.noise_min_samples, self.gate_var, 4)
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

    def paper_stats(self, now_ns: int, spans: list[int], floors: Sequence[float]) -> None:
        """paper: mean and sample variance (P-IV eq. 5–6) of each variable over the samples
        acquired in the last N·Ts (at least ``noise_min_samples``), the variance floored."""
        self.stats.mean_var_into(now_ns, spans, PAPER_GROUPS, self.params.noise_min_samples, self.mean, self.var)
        var = self.var
        for k in range(6):
            if not var[k] > floors[k]:
                var[k] = floors[k]
        self.var_seq += 1
        self.stats_due = False

    @property
    def noise_ready(self) -> bool:
        return self.noise.m >= NOISE_READY_SAMPLES


def pair_diff(rp: Sequence[float], rq: Sequence[float], p: Sequence[float], q: Sequence[float]) -> tuple[float, ...]:
    """so3, eq. 7: a source's difference from the reference source: position, and the
    rotation vector of its orientation seen from the reference's."""
    r = rotvec_between(rq, q)
    return (rp[0] - p[0], rp[1] - p[1], rp[2] - p[2], r[0], r[1], r[2])
