"""Redundant pose fusion, one tick at a time (P-II eq. 3–4, P-IV §2; docs/methods.md §2–5).

:class:`PoseFusion` takes, each tick, every source's availability, the acquisition time of
its latest sample and its pose in the common frame (samples are held between arrivals, as on
the real loop), and returns one fused pose with its weights, variances and window lengths.

Two ways to treat orientation and variance (``FusionParams.orientation``):

``paper``
    The thesis: x, y, z and the XYZ Euler angles a, b, c are fused one by one, each with
    the sliding-window sample variance of the (held) signal itself over the last N ticks
    (P-IV eq. 5–6); Euler angles are unwrapped per source so a ±π wrap is not averaged.
``so3`` (default)
    Positions per axis, orientation as Markley's weighted quaternion average; the variance
    of each source is its *noise* variance, estimated from its high-frequency residual (the
    deviation of each new sample from the constant-velocity prediction through its two
    previous samples) over the samples of the last N ticks, so that motion is not mistaken
    for noise.  A χ² gate on that innovation (3 dof each for position and rotation, against
    the source's noise variance over N_max ticks plus a floor) rejects gross outliers before
    fusion: a rejected sample is dropped and the source's last value held; after
    ``gate_max_consecutive`` rejections in a row the change is taken as real and the
    prediction restarts from it.  (With two sources their difference cannot say which one
    is noisy; each source's own residual can.)  The window length of eq. 7 uses the means of
    each source's difference from the first available one, held on the loop clock.
    Per-tick cost: a new sample is gated and fused on its tick; its residual goes into the
    noise window, and its difference into the eq. 7 means, on the next tick.

Common to both: weights ``w_i ∝ 1/σ_i²`` (eq. 4 as corrected), ``σ_F² = Σ w_i² σ_i²``
(eq. 3); variances have a small floor so a noise-free signal keeps a finite weight; each
variable's window length N starts at N_max and is updated after each window by eq. 7 (the
reference μ_1 is the first contributing source; with n > 2 the max over the others; the
window ends once two sources take part); the optional geometric moving average (eq. 12)
acts on each new sample of a source (in so3 its weight then uses α/(2 − α) of its noise
variance, what the filter leaves of white noise); a
source takes part once it has been available for N_max ticks the first time (P-IV: the
initialisation phase, weights zero until then) and N_min ticks after a loss; the output
passes through transition smoothing (eq. 8–11, docs/methods.md §5 reading) with
``ε = k_ε · max_i ε_calib,i`` for positions and ``k_ε · ε_calib_orientation`` for angles.

States (``FusionOutput.state``): ``none`` (no source available; output invalid), ``warmup``
(sources available, none taking part yet: the output passes the first available source
through, weights are zero), ``single`` (one source takes part) and ``fused`` (two or more).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np

from core.fusion.params import PAPER, FusionParams, FusionSource
from core.fusion.rotations import (
    euler_xyz_rows,
    nlerp,
    quat_average2,
    quat_average_iter,
    rows_from_euler_xyz,
    unwrap_to,
)
from core.fusion.track import PAIR_GROUPS, PAPER_GROUPS, PoseLike, Quat, Track
from core.se3 import _quat_from_rows, _rows_from_quat

__all__ = ["PoseFusion", "FusionOutput", "STATES"]

_IDENTITY = (1.0, 0.0, 0.0, 0.0)


def _qmul(a: Sequence[float], b: Sequence[float]) -> Quat:
    """Hamilton product a ⊗ b of quaternions ``(w, x, y, z)``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


STATE_NONE, STATE_WARMUP, STATE_SINGLE, STATE_FUSED = "none", "warmup", "single", "fused"
STATES = (STATE_NONE, STATE_WARMUP, STATE_SINGLE, STATE_FUSED)
NAN = math.nan
#: What a tick fuses to: ``(values,)`` (paper: x y z a b c) or ``(position, quaternion)`` (so3).
_Target = tuple[Sequence[float]] | tuple[list[float], Quat]


class FusionOutput:
    """What one tick of :class:`PoseFusion` produced (reused between ticks: copy to keep)."""

    def __init__(self, names: tuple[str, ...], variables: tuple[str, ...]) -> None:
        n, V = len(names), len(variables)
        self.names = names
        self.variables = variables
        self.valid = False
        self.t_ns = 0
        self.seq = 0  # counts the ticks on which weights / variances / state were recomputed
        self.state = STATE_NONE
        self.position = [0.0, 0.0, 0.0]
        self.quaternion = (1.0, 0.0, 0.0, 0.0)
        self.T = np.eye(4)
        self.contributing: list[int] = []
        self.passthrough: int | None = None
        self.weights = [[0.0] * V for _ in range(n)]
        self.variances = [[NAN] * V for _ in range(n)]
        self.fused_variance = [NAN] * V
        self.window = [0] * V
        self.rejections = [0] * n
        self.smoothing = [False] * V

    @property
    def contributing_names(self) -> list[str]:
        return [self.names[i] for i in self.contributing]


class PoseFusion:
    def __init__(self, params: FusionParams, sources: Sequence[FusionSource]) -> None:
        if not sources:
            raise ValueError("PoseFusion needs at least one source")
        names = tuple(s.name for s in sources)
        if len(set(names)) != len(names):
            raise ValueError(f"source names must be unique, got {names}")
        self.params = params
        self.sources = tuple(sources)
        self.names = names
        self.paper = params.orientation == PAPER
        self.variables = params.variables
        V = len(self.variables)
        self.V = V
        eps_p = params.k_epsilon * max(s.epsilon_calib for s in sources)
        eps_q = params.k_epsilon * params.epsilon_calib_orientation
        self.epsilon = [eps_p] * 3 + [eps_q] * (V - 3)
        self._eps_p2 = eps_p * eps_p
        self._cos_half_eps_q = math.cos(min(eps_q, math.pi) / 2.0)  # |q̂·q_F| ≤ this ⇔ angle ≥ ε
        self.tracks = [Track(i, s, params) for i, s in enumerate(sources)]
        self.out = FusionOutput(names, self.variables)
        self._T12 = self.out.T.reshape(16)[:12]  # a view: the first three rows, written flat
        self._floors = [params.variance_floor_position] * 3 + [params.variance_floor_orientation] * (V - 3)
        self._nans = [NAN] * V
        self._zeros = [0.0] * V
        self._ones = [1.0] * V
        self.reset()

    def reset(self) -> None:
        p = self.params
        for tr in self.tracks:
            tr.deactivate()
            tr.joined_before = False
            tr.rejections = tr.reseeds = 0
        self.N = [p.N_max] * self.V  # P-IV Fig. 6: start at N_max
        self._spans = [self._span(n) for n in self.N]
        self.tick = 0
        self._last_t: int | None = None
        self._has_output = False
        self._xhat = [0.0] * 6  # paper: last output x y z a b c
        self._phat = [0.0, 0.0, 0.0]  # so3: last output position …
        self._qhat = (1.0, 0.0, 0.0, 0.0)  # … and orientation
        self._target: _Target | None = None
        self._mask = 0
        self._passthrough: int | None = None
        self._transition = False  # continue_from: the next output is a transition
        self._window_means: list[list[float]] = []  # eq. 7's means at the last window end
        # Transition smoothing (eq. 8–11): the offset of the output from the fused value at
        # the transition, decaying linearly to zero over t2 − t1 (``_left``: 1 → 0).
        self._left = 0.0
        self._off = [0.0] * 6  # paper: per variable; so3: the position offset in [0:3]
        self._off_q = (1.0, 0.0, 0.0, 0.0)  # so3: q_F⁻¹ ⊗ q̂ at the transition
        self._smooth = [False] * self.V  # which variables are being smoothed
        self._window_end = [self.N[v] for v in range(self.V)]
        self._next_window_end = min(self._window_end)
        self.out.contributing = []
        self.out.window[:] = self.N

    def _span(self, n_ticks: int) -> int:
        """N ticks of the loop as a span of time [ns]: windows hold the samples of that span."""
        return int(round(n_ticks * self.params.Ts * 1e9))

    def continue_from(self, previous: PoseFusion) -> None:
        """Start from ``previous``'s last output (a configuration reload: new extrinsics or
        fusion parameters): the first output of this fusion is then a transition, smoothed
        from where the old one left off, instead of a jump."""
        o = previous.out
        if not (previous._has_output and o.valid):
            return
        self._phat = list(o.position)
        self._qhat = o.quaternion
        e = previous.euler()
        self._xhat = [o.position[0], o.position[1], o.position[2], e[0], e[1], e[2]]
        self._has_output = True
        self._transition = True

    # -- one tick -------------------------------------------------------------------------
    def step(
        self, t_ns: int, available: Sequence[bool], sample_t_ns: Sequence[int], poses: Sequence[PoseLike]
    ) -> FusionOutput:
        """Fuse one tick.  ``poses[i]``: source i's pose in the common frame, a 4x4 transform
        or ``(px, py, pz, qw, qx, qy, qz)``; read only when ``sample_t_ns[i]`` (its acquisition
        time) is new."""
        prm = self.params
        last = self._last_t
        dt = prm.Ts if last is None or t_ns <= last else (t_ns - last) * 1e-9
        self._last_t = t_ns
        self.tick += 1
        tick = self.tick
        spans = self._spans
        paper = self.paper
        dirty = False
        transition = self._transition
        self._transition = False
        contributing: list[Track] = []
        mask = 0
        first: Track | None = None
        N_min, N_max = prm.N_min, prm.N_max
        for tr in self.tracks:
            i = tr.index
            if not available[i]:
                if tr.active:
                    tr.deactivate()
                    dirty = True
                continue
            tr.active = True
            if not paper and tr.pending is not None:
                # the residual of last tick's sample: new noise variances, which weight the next
                # new value rather than recomputing the output for them alone
                tr.flush_noise(t_ns, spans)
            st = sample_t_ns[i]
            if st != tr.last_sample_t:
                tr.last_sample_t = st
                if paper:
                    tr.sample_paper(st, poses[i], self._xhat[3:] if self._has_output else None)
                    tr.value_t = st
                else:
                    reseeds = tr.reseeds
                    if tr.sample_so3(st, poses[i]):
                        tr.value_t = st
                    if tr.reseeds != reseeds and tr.jumped and (tr.joined or tr.index == self._passthrough):
                        transition = True  # after a rejection burst the source's value jumps
                tr.changed = dirty = True  # a new value, or a rejection (the count changed)
            else:
                tr.changed = False
            tr.count += 1
            if not tr.have_value:
                continue
            if first is None:
                first = tr
            if not tr.joined and tr.count >= (N_min if tr.joined_before else N_max):
                if tr.noise_ready if not paper else tr.stats.m >= 2:
                    tr.joined = tr.joined_before = dirty = True
            if tr.joined:
                contributing.append(tr)
                mask |= 1 << i

        if not paper and first is not None:
            # eq. 7 in so3: each source's difference from the first one, compared at their
            # acquisition times (Track.book_pair), on each new value of either.
            first.pair_ref = None  # the reference's own difference is zero
            for tr in self.tracks:
                if tr is first or not tr.active or not tr.have_value:
                    continue
                if tr.pair_ref is not first:
                    tr.pair.reset()
                    tr.pair_ref = first
                    tr.pair_t = -1
                    tr.book_pair(first)
                elif first.changed or tr.changed:
                    tr.book_pair(first)
        # A window length changed (eq. 7): every variance is now taken over another span, and
        # after a disagreement between the sources the weights move by tenths in one tick, the
        # fused value by that share of the disagreement: a transition where that jump is ≥ ε.
        reweighted = False
        if tick >= self._next_window_end and self._update_windows(contributing, tick, t_ns):
            dirty = True
            reweighted = self._has_output
        out = self.out
        if not contributing and first is None:
            return self._invalid(out)
        assert first is not None  # a contributing source is also the first one
        passthrough = None if contributing else first.index
        if mask != self._mask or passthrough != self._passthrough:
            # The set of sources behind the output changed (a loss, a return, a source
            # joining after its warm-up): a transition.
            dirty = True
            transition = transition or self._has_output
            self._mask = mask
            self._passthrough = passthrough
            out.contributing = [tr.index for tr in contributing]
        if dirty or self._target is None:
            out.seq += 1
            if paper:
                for tr in contributing:
                    # a source's statistics move with its own new samples only (and when it
                    # joins, or a window length changed), never on a tick it is merely held
                    if tr.changed or tr.stats_due:
                        tr.paper_stats(t_ns, spans, self._floors)
            # paper: every new sample moves its window's variance, and a step leaving the
            # window collapses it in one tick (P-IV case 3: 0.34 → 0.5 at once); so3: only a
            # window length change moves the weights at once
            check = (reweighted or paper) and len(contributing) > 1 and not transition and prm.smoothing
            before = [list(out.weights[tr.index]) for tr in contributing] if check else None
            if contributing:
                self._target = self._weighted(contributing, out)
                out.state = STATE_FUSED if len(contributing) > 1 else STATE_SINGLE
                out.passthrough = None
            else:
                self._zero_weights(out)
                self._target = (tuple(first.value),) if paper else (first.p, first.q)
                out.state = STATE_WARMUP
                out.passthrough = first.index
            for tr in self.tracks:
                if tr.var_seq != tr.var_seq_out:  # new variances, or the source lost
                    tr.var_seq_out = tr.var_seq
                    out.variances[tr.index][:] = tr.var if tr.active else self._nans
                out.rejections[tr.index] = tr.rejections
            t_src = 0
            for tr in contributing or (first,):
                if tr.value_t > t_src:
                    t_src = tr.value_t
            out.t_ns = t_src
            if before is not None:
                means = [tr.mean for tr in contributing] if paper else self._window_means
                transition = self._reweighting_jumps(contributing, before, means)
            self._emit(out, self._target, dt, transition)
        elif self._left > 0.0:
            self._emit(out, self._target, dt, False)
        out.valid = True
        return out

    # -- pieces ---------------------------------------------------------------------------
    def _invalid(self, out: FusionOutput) -> FusionOutput:
        if out.state != STATE_NONE or out.seq == 0:
            out.seq += 1
        out.valid = False
        out.state = STATE_NONE
        out.passthrough = None
        out.contributing = []
        self._zero_weights(out)
        self._has_output = False
        self._left = 0.0
        self._target = None
        self._mask = 0
        self._passthrough = None
        for v in range(self.V):
            out.smoothing[v] = self._smooth[v] = False
        for tr in self.tracks:
            out.rejections[tr.index] = tr.rejections
            out.variances[tr.index][:] = self._nans
        return out

    def _zero_weights(self, out: FusionOutput) -> None:
        zeros = self._zeros
        for ws in out.weights:
            ws[:] = zeros
        out.fused_variance[:] = self._nans

    def _weighted(self, contributing: list[Track], out: FusionOutput) -> _Target:
        """Inverse-variance weights per variable (eq. 4 corrected), fused values (eq. 1) and
        fused variances (eq. 3).  Returns the fused target: (values,) or (position, q)."""
        V = self.V
        paper = self.paper
        n = len(contributing)
        fv = out.fused_variance
        if n == 1:
            tr = contributing[0]
            self._zero_weights(out)
            out.weights[tr.index][:] = self._ones
            fv[:] = tr.var
            return (tuple(tr.value),) if paper else (tr.p, tr.q)
        if not paper and n == 2:
            return self._weighted_so3_pair(contributing[0], contributing[1], out)
        for ws in out.weights:
            ws[:] = self._zeros
        vals = [tr.value if paper else tr.p for tr in contributing]
        fused = [0.0] * V
        if n == 2:
            a, b = contributing
            va, vb = a.var, b.var
            wa_out, wb_out = out.weights[a.index], out.weights[b.index]
            xa, xb = vals
            for v in range(V):
                x, y = va[v], vb[v]
                wa = y / (x + y)  # (1/x) / (1/x + 1/y)
                wb = 1.0 - wa
                wa_out[v] = wa
                wb_out[v] = wb
                fv[v] = wa * wa * x + wb * wb * y
                if v < 3 or paper:
                    fused[v] = wa * xa[v] + wb * xb[v]
        else:
            for v in range(V):
                s = 0.0
                for tr in contributing:
                    s += 1.0 / tr.var[v]
                x = f = 0.0
                for tr, val in zip(contributing, vals):
                    w = (1.0 / tr.var[v]) / s
                    out.weights[tr.index][v] = w
                    f += w * w * tr.var[v]
                    if v < 3 or paper:
                        x += w * val[v]
                fused[v] = x
                fv[v] = f
        if paper:
            return (fused,)
        if n == 2:
            a, b = contributing
            q = quat_average2(a.q, b.q, out.weights[a.index][3], out.weights[b.index][3])
        else:
            start = self._qhat if self._has_output else contributing[0].q
            q = quat_average_iter(
                [tr.q for tr in contributing], [out.weights[tr.index][3] for tr in contributing], start
            )
        return (fused[:3], q)

    def _weighted_so3_pair(self, a: Track, b: Track, out: FusionOutput) -> tuple[list[float], Quat]:
        """:meth:`_weighted` for two sources in so3 mode, unrolled (the common case, per sample)."""
        if len(self.tracks) > 2:
            for ws in out.weights:
                ws[:] = self._zeros
        va, vb = a.var, b.var
        pa, pb = a.p, b.p
        fv = out.fused_variance
        wo_a, wo_b = out.weights[a.index], out.weights[b.index]
        x, y = va[0], vb[0]
        w0 = y / (x + y)  # (1/x) / (1/x + 1/y), eq. 4
        x, y = va[1], vb[1]
        w1 = y / (x + y)
        x, y = va[2], vb[2]
        w2 = y / (x + y)
        x, y = va[3], vb[3]
        w3 = y / (x + y)
        u0, u1, u2, u3 = 1.0 - w0, 1.0 - w1, 1.0 - w2, 1.0 - w3
        wo_a[:] = (w0, w1, w2, w3)
        wo_b[:] = (u0, u1, u2, u3)
        fv[:] = (
            w0 * w0 * va[0] + u0 * u0 * vb[0],
            w1 * w1 * va[1] + u1 * u1 * vb[1],
            w2 * w2 * va[2] + u2 * u2 * vb[2],
            w3 * w3 * va[3] + u3 * u3 * vb[3],
        )
        p = [w0 * pa[0] + u0 * pb[0], w1 * pa[1] + u1 * pb[1], w2 * pa[2] + u2 * pb[2]]
        return (p, quat_average2(a.q, b.q, w3, u3))

    def _update_windows(self, contributing: list[Track], tick: int, now_ns: int) -> bool:
        """After each window, N = round(k_N · max_j |μ_1 − μ_j|) clamped (P-IV eq. 7), the
        means over the samples of the last N·Ts.  Returns whether a window length changed."""
        prm = self.params
        N = self.N
        changed = False
        if len(contributing) < 2:
            return False  # eq. 7 needs two sources: the window ends once they are there
        spans = self._spans
        mins = prm.noise_min_samples
        means: list[list[float]] = []
        for tr in contributing:
            mu = [0.0] * 6
            if self.paper:
                tr.stats.mean_var_into(now_ns, spans, PAPER_GROUPS, mins, mu)
            elif tr.pair_ref is not None:  # (the reference's own difference is zero)
                tr.pair.mean_var_into(now_ns, spans, PAIR_GROUPS, mins, mu)
            means.append(mu)
        self._window_means = means
        m1 = means[0]
        for v in range(self.V):
            if tick < self._window_end[v]:
                continue
            d = 0.0
            for mu in means[1:]:
                if v < 3 or self.paper:
                    dj = abs(mu[v] - m1[v])
                else:  # so3 orientation: the norm of the mean rotation-vector difference
                    dx, dy, dz = mu[3] - m1[3], mu[4] - m1[4], mu[5] - m1[5]
                    dj = math.sqrt(dx * dx + dy * dy + dz * dz)
                d = dj if dj > d else d
            new = int(round(prm.k_N * d))
            new = prm.N_min if new < prm.N_min else prm.N_max if new > prm.N_max else new
            if new != N[v]:
                N[v] = new
                spans[v] = self._span(new)
                changed = True
                for tr in self.tracks:
                    if tr.active:
                        if self.paper:
                            tr.stats.respan(v)
                            tr.stats_due = True
                        else:
                            tr.noise.respan(v)
                            tr.pair.respan(v)
            self._window_end[v] = tick + N[v]
        if changed and not self.paper:
            for tr in self.tracks:
                if tr.active:
                    tr.update_noise(now_ns, spans)
        self._next_window_end = min(self._window_end)
        if changed:
            self.out.window[:] = N
        return changed

    def _emit(self, out: FusionOutput, target: _Target, dt: float, transition: bool) -> None:
        """Transition smoothing (eq. 8–11, docs/methods.md §5) and the output pose.

        Only a transition starts it: then, where the output would jump by ε or more
        (eq. 8), the offset of the last output from the new fused value is kept and decays
        linearly to zero over t2 − t1 (eq. 10–11: the line from the previous output at t1 to
        the fused value at t2), on top of the fused value, which the output keeps following.
        Otherwise -- in steady state, whatever the sensor noise -- the output is the fused
        value."""
        prm = self.params
        smooth = self._smooth
        if transition and prm.smoothing and self._has_output:
            self._start_transition(target)
        elif self._left > 0.0:
            left = self._left - dt / (prm.t2 - prm.t1)
            if left > 0.0:
                self._left = left
            else:
                self._left = 0.0
                for v in range(self.V):
                    smooth[v] = False
        left = self._left
        off = self._off
        if self.paper:
            (values,) = cast("tuple[Sequence[float]]", target)  # paper
            xh = self._xhat
            for v in range(6):
                x = values[v]
                if v >= 3 and self._has_output:
                    x = unwrap_to(x, xh[v])
                xh[v] = x + off[v] * left if smooth[v] else x
            r = rows_from_euler_xyz(xh[3], xh[4], xh[5])
            q = _quat_from_rows(*r)
            if self._has_output:
                q0 = out.quaternion
                if q[0] * q0[0] + q[1] * q0[1] + q[2] * q0[2] + q[3] * q0[3] < 0.0:
                    q = (-q[0], -q[1], -q[2], -q[3])
            p = xh[:3]
        else:
            p_t, q_t = cast("tuple[list[float], Quat]", target)  # so3
            p, q = p_t, q_t
            if smooth[0]:
                p = [p_t[0] + off[0] * left, p_t[1] + off[1] * left, p_t[2] + off[2] * left]
            if smooth[3]:
                q = _qmul(q_t, nlerp(_IDENTITY, self._off_q, left))
            qh = self._qhat if self._has_output else _IDENTITY
            if qh[0] * q[0] + qh[1] * q[1] + qh[2] * q[2] + qh[3] * q[3] < 0.0:
                q = (-q[0], -q[1], -q[2], -q[3])
            self._phat, self._qhat = p, q
            r = _rows_from_quat(*q)
        sm = out.smoothing
        if sm != smooth:
            sm[:] = smooth
        self._has_output = True
        out.position = p  # a new list each time (never changed in place)
        out.quaternion = q
        self._T12[:] = (r[0], r[1], r[2], p[0], r[3], r[4], r[5], p[1], r[6], r[7], r[8], p[2])

    def _reweighting_jumps(
        self, contributing: list[Track], before: list[list[float]], means: Sequence[Sequence[float]]
    ) -> bool:
        """Whether the change of the weights alone moves the fused value by ε or more: eq. 8's
        test on Σᵢ Δwᵢ·(μᵢ − μ₁), with the window means μ (paper: eq. 5's of each variable;
        so3: eq. 7's of each source's difference from the reference) -- the disagreement the
        new weights shift the output by, not this tick's noise (Σᵢ Δwᵢ = 0)."""
        eps = self.epsilon
        if len(means) != len(contributing):
            return False
        m1 = means[0]
        w = self.out.weights
        if self.paper:
            for v in range(6):
                jump = 0.0
                for tr, w0, mu in zip(contributing, before, means):
                    jump += (w[tr.index][v] - w0[v]) * (mu[v] - m1[v])
                if abs(jump) >= eps[v]:
                    return True
            return False
        j = [0.0] * 6
        for tr, w0, mu in zip(contributing, before, means):
            wi = w[tr.index]
            for k in range(6):
                j[k] += (wi[k if k < 3 else 3] - w0[k if k < 3 else 3]) * (mu[k] - m1[k])
        if j[0] * j[0] + j[1] * j[1] + j[2] * j[2] >= self._eps_p2:
            return True
        return math.sqrt(j[3] * j[3] + j[4] * j[4] + j[5] * j[5]) >= eps[3]

    def _start_transition(self, target: _Target) -> None:
        """eq. 8 at a transition: smooth each variable (so3: the position vector and the
        orientation) whose jump from the last output to the new fused value is ≥ ε."""
        smooth, off, eps = self._smooth, self._off, self.epsilon
        if self.paper:
            (values,) = cast("tuple[Sequence[float]]", target)
            xh = self._xhat
            for v in range(6):
                x = unwrap_to(values[v], xh[v]) if v >= 3 else values[v]
                off[v] = xh[v] - x
                smooth[v] = abs(off[v]) >= eps[v]
        else:
            p_t, q_t = cast("tuple[list[float], Quat]", target)
            ph, qh = self._phat, self._qhat
            dx, dy, dz = ph[0] - p_t[0], ph[1] - p_t[1], ph[2] - p_t[2]
            off[0], off[1], off[2] = dx, dy, dz
            smooth[0] = smooth[1] = smooth[2] = dx * dx + dy * dy + dz * dz >= self._eps_p2
            d = _qmul((q_t[0], -q_t[1], -q_t[2], -q_t[3]), qh)  # q_F⁻¹ ⊗ q̂
            if d[0] < 0.0:
                d = (-d[0], -d[1], -d[2], -d[3])
            self._off_q = d
            smooth[3] = d[0] <= self._cos_half_eps_q  # rotation angle ≥ ε
        self._left = 1.0 if any(smooth) else 0.0

    # -- introspection --------------------------------------------------------------------
    def euler(self) -> list[float]:
        """Output orientation as XYZ Euler angles (paper mode: unwrapped, continuous)."""
        if self.paper:
            return self._xhat[3:]
        return list(euler_xyz_rows(*_rows_from_quat(*self.out.quaternion)))
