"""Sliding-window statistics of the fusion (core/fusion/window.py; P-IV eq. 5–6, docs/methods.md §4).

References are direct recomputations with numpy over the window.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.fusion.window import SlidingSums, StampedWindow, sample_variance


def direct(x: np.ndarray, n: int) -> tuple[float, float]:
    w = x[len(x) - n :]
    return float(w.mean()), float(w.var(ddof=1))


def test_a_million_samples_match_a_direct_recomputation_with_a_changing_window():
    """10⁶ samples of a drifting, noisy signal (a TCP coordinate moving 0.8 m with 5 mm noise),
    the window length changing between N_min and N_max as eq. 7 would: at every checkpoint the
    O(1) mean and variance equal the direct ones, and the error does not grow with time."""
    rng = np.random.default_rng(7)
    total, cap = 1_000_000, 4000
    k = np.arange(total)
    x = 2.5 + 0.4 * np.sin(2 * np.pi * k / 50_000) + 0.005 * rng.standard_normal(total)
    s = SlidingSums(1, cap)
    push = s.push
    check = np.zeros(total + 1, bool)
    check[cap::997] = check[total] = True
    Ns = rng.integers(200, cap + 1, size=total + 1)
    errors = []
    for i, (row, c) in enumerate(zip(x[:, None].tolist(), check[1:].tolist()), start=1):
        push(row)
        if c:
            n = int(Ns[i])
            got_n, mean, var = s.mean_var(0, n)
            ref_mean, ref_var = direct(x[:i], n)
            assert got_n == n
            errors.append((i, abs(mean - ref_mean), abs(var - ref_var) / ref_var))
    err = np.array(errors)
    assert err[:, 1].max() < 1e-12, err[:, 1].max()
    assert err[:, 2].max() < 1e-7, err[:, 2].max()
    early, late = err[err[:, 0] < 100_000, 2].max(), err[err[:, 0] > 900_000, 2].max()
    assert late < 10 * early + 1e-9, (early, late)  # bounded: re-anchored every N_max samples


def test_variance_is_never_negative_and_exactly_zero_for_a_constant():
    s = SlidingSums(2, 300)
    rng = np.random.default_rng(1)
    for _ in range(1500):
        s.push((0.123456789, 7.0 + 1e-13 * rng.standard_normal()))
        for n in (2, 7, 150, 300):
            assert s.mean_var(0, n)[2] == 0.0
            assert s.mean_var(1, n)[2] >= 0.0
    assert sample_variance(1.0, 0.0, 4) == 0.0  # a rounding-negative variance is clamped


def test_window_is_clipped_to_what_the_channel_holds_and_reset_forgets():
    s = SlidingSums(1, 10)
    for v in (1.0, 2.0, 4.0):
        s.push((v,))
    n, mean, var = s.mean_var(0, 10)
    assert (n, mean) == (3, pytest.approx(7 / 3)) and var == pytest.approx(np.var([1, 2, 4], ddof=1))
    assert s.sums(0, 2)[0] == 2
    s.reset()
    assert s.mean_var(0, 5) == (0, 0.0, 0.0)
    s.push((10.0,))
    assert s.mean_var(0, 5)[:2] == (1, 10.0)


def test_mean_var_all_equals_the_per_channel_query():
    rng = np.random.default_rng(3)
    s = SlidingSums(3, 500)
    data = rng.normal([0.0, 5.0, -2.0], [1.0, 0.1, 3.0], size=(2345, 3))
    for row in data.tolist():
        s.push(row)
    means, variances = [0.0] * 3, [0.0] * 3
    s.mean_var_all([17, 250, 500], means, variances, [0.0, 0.0, 100.0])
    for k, n in enumerate((17, 250, 500)):
        m, v = direct(data[:, k], n)
        assert means[k] == pytest.approx(m, abs=1e-12)
        assert variances[k] == pytest.approx(max(v, 100.0 if k == 2 else 0.0), rel=1e-10)


def test_stamped_window_covers_the_samples_of_the_last_span_ticks():
    """An irregular stream (a 40 Hz camera on a 1 kHz loop, with jitter and dropouts): the
    window holds exactly the samples stamped within the last span ticks, also after the span
    grows or shrinks."""
    rng = np.random.default_rng(5)
    w = StampedWindow(1, 4000, 1)
    stamps, values = [], []
    tick = 0
    span = 1000
    for step in range(1200):
        tick += int(rng.integers(10, 40))
        v = float(rng.normal())
        w.push(tick, (v,))
        stamps.append(tick)
        values.append(v)
        if step % 50 == 0:
            span = int(rng.integers(200, 4001))
            w.respan(0)
        if step % 7 == 0:
            a = w.start(0, tick, span)
            st = np.array(stamps)
            inside = np.nonzero(st > tick - span)[0]
            assert w.m - a == len(inside)
            s1, s2 = w.sums.sums_since(0, a)
            c = w.sums.centre[0]
            assert s1 == pytest.approx(float(np.sum(np.array(values)[inside] - c)), abs=1e-9)
    # at least min_samples even when the window is empty in time
    assert w.m - w.start(0, tick + 10_000, 200, min_samples=5) == 5


def test_stamped_window_mean_and_variance_are_those_of_the_samples_in_the_span():
    """Stamps in ns (acquisition times): means and sample variances over the samples of the
    last span, with a minimum count, against a direct computation."""
    rng = np.random.default_rng(6)
    w = StampedWindow(2, 500, 2)
    t, stamps, values = 0, [], []
    for _ in range(800):
        t += int(rng.integers(5, 50)) * 1_000_000
        v = rng.normal(size=2) * (1.0, 3.0) + (10.0, -4.0)
        w.push(t, v)
        stamps.append(t)
        values.append(v)
    st, vals = np.array(stamps), np.array(values)
    for span, mins in ((200_000_000, 2), (1_500_000_000, 2), (50_000_000, 30)):
        means, var = [0.0, 0.0], [0.0, 0.0]
        w.respan(0)
        w.respan(1)
        w.mean_var_into(t, (span, span), ((0,), (1,)), mins, means, var)
        inside = vals[st > t - span]
        if len(inside) < mins:
            inside = vals[-mins:]
        np.testing.assert_allclose(means, inside.mean(axis=0), rtol=1e-9)
        np.testing.assert_allclose(var, inside.var(axis=0, ddof=1), rtol=1e-7)
