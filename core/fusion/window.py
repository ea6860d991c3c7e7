"""Sliding-window sums, means and sample variances at O(1) cost per sample for any N.

P-IV eq. 5–6 need, for every fused variable and every source, the mean and the sample
variance (divisor N−1) of the last N samples, where N itself changes after each window
(eq. 7).  Classic add-one/remove-one running sums cannot change N cheaply, and a plain
running sum drifts.  Here the sums are *prefix sums kept in a ring*: the sum of the last n
samples is ``P(m) − P(m − n)`` for any ``n ≤ capacity``, one subtraction whatever n is.

Numerical safety (docs/methods.md §4): the prefix sums are re-anchored every ``capacity``
samples (each epoch counts from zero, and a lookup into the previous epoch subtracts that
epoch's total), so their magnitude is bounded by two windows' worth of data however long
the gateway runs; every channel is re-centred on its first sample; and a variance is
clamped at zero, so it is never negative.  The error is therefore bounded and does not
grow with the number of samples (tests/test_fusion_window.py checks 10⁶ samples against a
direct recomputation).

Pure Python floats on purpose: for the few channels of a pose (3–6 per source) a scalar
loop costs less than numpy's per-call overhead.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["SlidingSums", "StampedWindow", "sample_variance"]


def sample_variance(s1: float, s2: float, n: int) -> float:
    """Sample variance (divisor n − 1, P-IV eq. 5) from the sum and the sum of squares of n
    samples (re-centred); 0 for n < 2 and never negative."""
    if n < 2:
        return 0.0
    v = (s2 - s1 * s1 / n) / (n - 1)
    return v if v > 0.0 else 0.0


class SlidingSums:
    """Σ(x − c) and Σ(x − c)² of the last n ≤ ``capacity`` samples of ``n_channels``
    channels, for any n, at O(1) per sample and per query.

    ``c`` is each channel's first sample since :meth:`reset` (re-centring).  ``m`` is the
    number of samples pushed since the reset; a query for more than ``min(m, capacity)``
    samples is clipped to that.
    """

    __slots__ = (
        "n_channels",
        "capacity",
        "squares",
        "m",
        "_size",
        "_p1",
        "_p2",
        "_base1",
        "_base2",
        "_centre",
        "_epoch",
    )

    def __init__(self, n_channels: int, capacity: int, squares: bool = True) -> None:
        if n_channels < 1 or capacity < 2:
            raise ValueError(
                f"SlidingSums needs at least one channel and a capacity of 2 or more, "
                f"got {n_channels} channels, capacity {capacity}"
            )
        self.n_channels = n_channels
        self.capacity = capacity
        self.squares = squares
        self._size = capacity + 1  # prefix indices m − capacity … m
        self._p1 = [[0.0] * self._size for _ in range(n_channels)]
        self._p2 = [[0.0] * self._size for _ in range(n_channels)] if squares else []
        self._base1 = [0.0] * n_channels
        self._base2 = [0.0] * n_channels
        self._centre = [0.0] * n_channels
        self.m = 0
        self._epoch = 0
        self.reset()

    def reset(self) -> None:
        """Forget every sample (a source was lost: its window restarts)."""
        self.m = 0
        self._epoch = 0
        for k in range(self.n_channels):
            self._p1[k][0] = 0.0
            if self.squares:
                self._p2[k][0] = 0.0

    @property
    def centre(self) -> list[float]:
        return list(self._centre)

    def push(self, values: Sequence[float]) -> None:
        """Append one sample (one value per channel)."""
        m = self.m
        c = self._centre
        if m == 0:
            c[:] = values
        size = self._size
        i0 = m % size
        m1 = m + 1
        i1 = m1 % size
        if self.squares:
            for p1, p2, x, ck in zip(self._p1, self._p2, values, c):
                d = x - ck
                p1[i1] = p1[i0] + d
                p2[i1] = p2[i0] + d * d
        else:
            for p1, x, ck in zip(self._p1, values, c):
                p1[i1] = p1[i0] + (x - ck)
        self.m = m1
        if m1 - self._epoch == self.capacity:
            # Re-anchor: the new epoch counts from zero; lookups into the old one subtract
            # its total (kept in base), so magnitudes stay bounded however long it runs.
            for k in range(self.n_channels):
                self._base1[k] = self._p1[k][i1]
                self._p1[k][i1] = 0.0
                if self.squares:
                    self._base2[k] = self._p2[k][i1]
                    self._p2[k][i1] = 0.0
            self._epoch = m1

    def mean_var_all(
        self, N: Sequence[int], means: list[float], variances: list[float], floors: Sequence[float]
    ) -> None:
        """Mean and sample variance of every channel k over its last ``N[k]`` samples (clipped
        to what it holds), the variance at least ``floors[k]``; written into the lists."""
        m = self.m
        size = self._size
        i = m % size
        epoch = self._epoch
        cap = self.capacity
        for k, (p1, p2, ck, b1, b2, n, fl) in enumerate(
            zip(self._p1, self._p2, self._centre, self._base1, self._base2, N, floors)
        ):
            if n > m:
                n = m
            if n > cap:
                n = cap
            if n < 2:
                means[k] = ck
                variances[k] = fl
                continue
            a = m - n
            j = a % size
            if a < epoch:
                s1 = p1[i] - p1[j] + b1
                s2 = p2[i] - p2[j] + b2
            else:
                s1 = p1[i] - p1[j]
                s2 = p2[i] - p2[j]
            means[k] = ck + s1 / n
            v = (s2 - s1 * s1 / n) / (n - 1)
            variances[k] = v if v > fl else fl

    def _clip(self, n: int) -> int:
        m = self.m
        if n > m:
            n = m
        if n > self.capacity:
            n = self.capacity
        return n

    def sums(self, k: int, n: int) -> tuple[int, float, float]:
        """(n used, Σ(x − c), Σ(x − c)²) over the last n samples of channel k."""
        n = self._clip(n)
        return (n,) + self._between(k, self.m - n)

    def sums_since(self, k: int, a: int) -> tuple[float, float]:
        """Sums over the samples after prefix index ``a`` (samples a+1 … m); ``a`` must be
        within the last ``capacity`` samples."""
        return self._between(k, a)

    def _between(self, k: int, a: int) -> tuple[float, float]:
        size = self._size
        m = self.m
        j = a % size
        i = m % size
        p1 = self._p1[k]
        if a < self._epoch:
            s1 = p1[i] - (p1[j] - self._base1[k])
        else:
            s1 = p1[i] - p1[j]
        if not self.squares:
            return s1, 0.0
        p2 = self._p2[k]
        if a < self._epoch:
            s2 = p2[i] - (p2[j] - self._base2[k])
        else:
            s2 = p2[i] - p2[j]
        return s1, s2

    def mean_var(self, k: int, n: int) -> tuple[int, float, float]:
        """(n used, mean, sample variance) of the last n samples of channel k (P-IV eq. 5–6)."""
        n = self._clip(n)
        if n == 0:
            return 0, 0.0, 0.0
        s1, s2 = self._between(k, self.m - n)
        return n, self._centre[k] + s1 / n, sample_variance(s1, s2, n)

    def mean(self, k: int, n: int) -> float:
        n = self._clip(n)
        if n == 0:
            return 0.0
        return self._centre[k] + self._between(k, self.m - n)[0] / n


class StampedWindow:
    """:class:`SlidingSums` over an irregular sample stream, windowed in *time*: the sums
    over the samples stamped within the last ``span`` (``stamp > now − span``; the fusion
    stamps each sample with its acquisition time in ns and spans N ticks as N·Ts).

    The fusion sees at most one new sample per tick, so a span of N_max ticks holds at most
    N_max samples; ``capacity`` also bounds the ``min_samples`` a window may be stretched to.
    Each of ``n_windows`` windows keeps its own start, which only moves forward as time passes
    (amortised O(1)); after its span changes (:meth:`respan`) it is found again by bisection
    (O(log capacity), once per window).
    """

    __slots__ = ("sums", "_stamps", "_start", "_rewind")

    def __init__(self, n_channels: int, capacity: int, n_windows: int) -> None:
        self.sums = SlidingSums(n_channels, capacity)
        self._stamps = [0] * (capacity + 1)
        self._start = [0] * n_windows
        self._rewind = [False] * n_windows

    def reset(self) -> None:
        self.sums.reset()
        for w in range(len(self._start)):
            self._start[w] = 0
            self._rewind[w] = False

    @property
    def m(self) -> int:
        return self.sums.m

    def push(self, stamp: int, values: Sequence[float]) -> None:
        self.sums.push(values)
        self._stamps[self.sums.m % len(self._stamps)] = stamp

    def respan(self, w: int) -> None:
        """Window ``w``'s span changed: find its start again on the next :meth:`start`."""
        self._rewind[w] = True

    def start(self, w: int, now: int, span: int, min_samples: int = 0) -> int:
        """Prefix index ``a`` such that samples ``a+1 … m`` are those of window ``w``
        (at least the last ``min_samples`` when the window holds fewer)."""
        m = self.sums.m
        size = len(self._stamps)
        stamps = self._stamps
        lo = m - self.sums.capacity
        if lo < 0:
            lo = 0
        limit = now - span
        if self._rewind[w]:
            a, hi = lo, m
            while a < hi:
                mid = (a + hi) // 2
                if stamps[(mid + 1) % size] <= limit:
                    a = mid + 1
                else:
                    hi = mid
            self._rewind[w] = False
        else:
            a = self._start[w]
            if a < lo:
                a = lo
            while a < m and stamps[(a + 1) % size] <= limit:
                a += 1
        self._start[w] = a
        if m - a < min_samples:
            a = m - min_samples if m - min_samples > lo else lo
        return a

    def variances_into(
        self,
        now: int,
        spans: Sequence[int],
        groups: Sequence[Sequence[int]],
        min_samples: int,
        out: list[float],
        first_window: int = 0,
    ) -> None:
        """Sample variance of every channel over its window (window ``first_window + w`` covers
        the channels ``groups[w]`` and spans ``spans[w]`` ticks), written into ``out``; one
        pass, inlined (this runs on every new sample of a source)."""
        s = self.sums
        m = s.m
        if m < 2:
            return
        size = s._size
        i = m % size
        epoch = s._epoch
        p1s, p2s, b1s, b2s = s._p1, s._p2, s._base1, s._base2
        stamps = self._stamps
        starts = self._start
        rewind = self._rewind
        lo = m - s.capacity
        if lo < 0:
            lo = 0
        prev_span, prev_a = -1, 0
        for w, chans in enumerate(groups, start=first_window):
            span = spans[w - first_window]
            if rewind[w]:
                a = self.start(w, now, span, min_samples)
            elif span == prev_span:
                # the window before had the same span: its start is this one's (the start of a
                # span is unique), so the scan is not repeated (x, y, z usually share N)
                starts[w] = starts[w - 1]
                a = prev_a
            else:  # the common case of start(), inlined: the window start only moves forward
                a = starts[w]
                if a < lo:
                    a = lo
                limit = now - span
                while a < m and stamps[(a + 1) % size] <= limit:
                    a += 1
                starts[w] = a
                if m - a < min_samples:
                    a = m - min_samples if m - min_samples > lo else lo
            prev_span, prev_a = span, a
            n = m - a
            if n < 2:
                for k in chans:
                    out[k] = 0.0
                continue
            j = a % size
            cross = a < epoch
            for k in chans:
                p1, p2 = p1s[k], p2s[k]
                if cross:
                    s1 = p1[i] - p1[j] + b1s[k]
                    s2 = p2[i] - p2[j] + b2s[k]
                else:
                    s1 = p1[i] - p1[j]
                    s2 = p2[i] - p2[j]
                v = (s2 - s1 * s1 / n) / (n - 1)
                out[k] = v if v > 0.0 else 0.0

    def mean_var_into(
        self,
        now: int,
        spans: Sequence[int],
        groups: Sequence[Sequence[int]],
        min_samples: int,
        means: list[float],
        variances: list[float] | None = None,
        first_window: int = 0,
    ) -> None:
        """Mean (and sample variance, when ``variances`` is given) of every channel over its
        window, as :meth:`variances_into`; an empty window gives mean 0 and variance 0."""
        s = self.sums
        m = s.m
        for w, chans in enumerate(groups, start=first_window):
            a = self.start(w, now, spans[w - first_window], min_samples) if m else 0
            n = m - a
            for k in chans:
                if n == 0:
                    means[k] = 0.0
                    if variances is not None:
                        variances[k] = 0.0
                    continue
                s1, s2 = s.sums_since(k, a)
                means[k] = s._centre[k] + s1 / n
                if variances is not None:
                    variances[k] = sample_variance(s1, s2, n)
