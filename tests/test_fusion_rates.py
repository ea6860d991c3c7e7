"""The fusion at real sensor rates (issue 13): unequal, unsynchronised rates and latencies,
sources held between samples on the 1 kHz loop, and transition smoothing that acts at
transitions only (docs/methods.md §4–5)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_fusion import S, run, source

from core.fusion import FusionParams, FusionSource, PoseFusion, Trajectory

MS = 1_000_000


def held_positions(tr: Trajectory, ticks: np.ndarray, latency_s: float = 0.0) -> np.ndarray:
    """The source's latest arrived sample at each tick, as the loop holds it."""
    idx = np.searchsorted(tr.t_ns + int(round(latency_s * 1e9)), ticks, side="right") - 1
    return tr.position[idx]


@pytest.mark.parametrize("mode", ["so3", "paper"])
@pytest.mark.parametrize("rates", [(20, 200), (50, 120), (200, 200)])
def test_in_steady_state_smoothing_is_inactive_and_the_output_is_the_fused_value(mode, rates):
    """Noisy sources (5 mm and 10 mm per axis) at 20–200 Hz, unsynchronised, with ε far
    below the noise (ε_calib 2 mm): the held-sample steps are many ε, yet once both take part
    the smoothing is inactive on ≥ 99 % of ticks and the output is the weighted average of
    the held values."""
    dur = 9.0
    good = source(rates[0], dur, 0.005, 0.1, seed=31, phase_s=0.0013)
    poor = source(rates[1], dur, 0.010, 0.2, seed=32, phase_s=0.0031)
    prm = FusionParams(orientation=mode, N_min=200, N_max=1000)
    r = run({"good": good, "poor": poor}, prm, epsilon_calib={"good": 0.002, "poor": 0.002})
    fused = r.state == 3
    t_join = r.t_ns[np.argmax(fused)]
    steady = fused & (r.t_ns > t_join + 0.6 * S)  # after the join's own transition (t2 − t1 = 0.5 s)
    assert steady.sum() > 7000
    # the held samples do step by more than ε on many ticks: the noise is there
    hp = held_positions(good, r.t_ns[steady])
    assert (np.linalg.norm(np.diff(hp, axis=0), axis=1) > 0.002).sum() > 50
    inactive = ~r.smoothing[steady].any(axis=1)
    assert inactive.mean() >= 0.99, inactive.mean()
    # the output is the fused value: eq. 1 on the held positions with the tick's weights
    # (except where the χ² gate dropped a sample: the last accepted one is held then)
    held = np.stack([held_positions(good, r.t_ns[steady]), held_positions(poor, r.t_ns[steady])], axis=1)
    expected = np.sum(r.weights[steady][:, :, :3] * held, axis=1)
    rejected = np.zeros(len(r.t_ns), bool)
    for k in np.nonzero(np.any(np.diff(r.rejections, axis=0) != 0, axis=1))[0] + 1:
        rejected[k : k + 100] = True  # until the source's next accepted sample
    check = inactive & ~rejected[steady]
    assert check.mean() > 0.95
    np.testing.assert_allclose(r.position[steady][check], expected[check], rtol=0, atol=1e-12)


@pytest.mark.parametrize("mode", ["so3", "paper"])
def test_held_ticks_do_not_change_a_sources_noise_estimate(mode):
    """A source's variance (what weights it) changes only with its own new samples (so3: on
    the tick after one, where its residual is booked) or when a window length changes --
    never on the ticks on which its value is merely held, nor on another source's samples."""
    dur = 5.0
    srcs = (source(20, dur, 0.004, 0.1, seed=41, phase_s=0.0021), source(50, dur, 0.008, 0.2, seed=42))
    fusion = PoseFusion(FusionParams(orientation=mode, N_min=100, N_max=800), [FusionSource("a"), FusionSource("b")])
    rows = [np.concatenate([tr.position, tr.quaternion], axis=1).tolist() for tr in srcs]
    stamps = [tr.t_ns.tolist() for tr in srcs]
    j = [-1, -1]
    var, new, N = [], [], []
    for k in range(int(dur * 1000)):
        t = k * MS
        fresh = [False, False]
        for i in range(2):
            while j[i] + 1 < len(stamps[i]) and stamps[i][j[i] + 1] <= t:
                j[i] += 1
                fresh[i] = True
        fusion.step(
            t,
            [x >= 0 for x in j],
            [stamps[i][max(x, 0)] for i, x in enumerate(j)],
            [rows[i][max(x, 0)] for i, x in enumerate(j)],
        )
        var.append([list(tr.var) for tr in fusion.tracks])
        new.append(fresh)
        N.append(list(fusion.N))
    var, new = np.array(var), np.array(new)
    window_changed = np.zeros(len(N), bool)
    window_changed[1:] = np.any(np.diff(np.array(N), axis=0) != 0, axis=1)
    for i in range(2):
        allowed = new[:, i] | window_changed
        if mode == "so3":
            allowed[1:] |= new[:-1, i]
        v = var[:, i]
        known = ~np.isnan(v).any(axis=1)
        changed = np.zeros(len(v), bool)
        changed[1:] = known[1:] & known[:-1] & np.any(v[1:] != v[:-1], axis=1)
        assert changed.sum() > 30  # it is estimated, and it moves
        assert not (changed & ~allowed).any(), np.nonzero(changed & ~allowed)[0][:10]
        assert (~allowed).sum() > 0.85 * len(v)  # held ticks outnumber the samples by far


def test_unequal_latencies_are_aligned_at_acquisition_time():
    """Two near noise-free sources of a TCP moving at about 0.1 m/s, one delivered 30 ms late
    but stamped with its acquisition time: compared at acquisition times (eq. 7) they agree
    and the windows stay at N_min.  The same samples stamped with their arrival time (what a
    comparison at the tick sees) disagree by the motion of 30 ms, and eq. 7 lengthens the
    windows accordingly."""
    dur, speed, lat = 8.0, 4.0, 0.030
    a = source(100, dur, 2e-5, 0.001, seed=51, speed=speed)
    b = source(100, dur, 2e-5, 0.001, seed=52, phase_s=0.004, speed=speed)
    prm = FusionParams(orientation="so3", N_min=100, N_max=1000)
    aligned = run({"a": a, "b": b}, prm, latency_s={"b": lat}, epsilon_calib={"a": 0.03, "b": 0.03})
    late = Trajectory(b.t_ns + int(lat * 1e9), b.position, b.quaternion)
    at_tick = run({"a": a, "b": late}, prm, epsilon_calib={"a": 0.03, "b": 0.03})
    steady = (aligned.state == 3) & (aligned.t_ns > 3 * S)
    assert steady.sum() > 4000
    N_aligned = np.median(aligned.window[steady, :3], axis=0)
    steady_at_tick = (at_tick.state == 3) & (at_tick.t_ns > 3 * S)
    N_at_tick = np.median(at_tick.window[steady_at_tick, :3], axis=0)
    assert np.all(N_aligned <= 110), N_aligned
    assert N_at_tick.max() > 400, N_at_tick
    # the late source is not taken for a noisy one: its weight stays near 1/2
    assert 0.3 < aligned.weights[steady, 1, :3].mean() < 0.7


def test_a_reload_continues_the_output_through_the_transition_smoothing():
    """A new fusion (new extrinsics: the sources now map 6 cm further in x) that continues the
    old one's output starts where it left off and approaches the new fused value, never
    stepping by ε; a fresh fusion would jump."""
    prm = FusionParams(N_min=20, N_max=50)
    srcs = [FusionSource("a", 0.01), FusionSource("b", 0.01)]
    pose = (1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0)
    old = PoseFusion(prm, srcs)
    t = 0
    for k in range(200):
        t = k * MS
        old.step(t, [True, True], [t, t], [pose, pose])
    assert old.out.state == "fused" and old.out.position == [1.0, 2.0, 3.0]
    moved = (1.06, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0)
    for continued in (True, False):
        new = PoseFusion(prm, srcs)
        if continued:
            new.continue_from(old)
        xs = []
        for k in range(200, 1000):
            tk = k * MS
            xs.append(new.step(tk, [True, True], [tk, tk], [moved, moved]).position[0])
        steps = np.abs(np.diff([old.out.position[0], *xs]))
        if continued:
            assert steps.max() < 0.01 and xs[0] == pytest.approx(1.0)
            assert xs[-1] == 1.06 and not new.out.smoothing[0]  # over after t2 − t1
        else:
            assert steps.max() == pytest.approx(0.06)


def test_a_gate_rejection_burst_is_a_transition():
    """A persistent 15 cm step in one source: rejected five times, then accepted (re-seeded);
    the output then approaches the new fused value through the smoothing instead of jumping."""
    a = source(100, 6.0, 0.001, seed=61)
    stepped = a.position.copy()
    stepped[a.t_ns >= 3 * S] += 0.15
    srcs = {"a": Trajectory(a.t_ns, stepped, a.quaternion), "b": source(100, 6.0, 0.001, seed=62, phase_s=0.005)}
    prm = FusionParams(orientation="so3", N_min=100, N_max=1000)
    steps = {}
    for smoothing in (True, False):
        r = run(srcs, dataclasses.replace(prm, smoothing=smoothing), epsilon_calib={"a": 0.01, "b": 0.01})
        assert r.rejections[-1, 0] == 5
        around = (r.t_ns > 2.9 * S) & (r.t_ns < 3.7 * S)
        steps[smoothing] = np.linalg.norm(np.diff(r.position[around], axis=0), axis=1).max()
        if smoothing:
            assert r.smoothing[(r.t_ns > 3.1 * S) & (r.t_ns < 3.4 * S), 0].all()
    assert steps[True] < 0.01 < steps[False], steps


def test_the_fusion_rates_sweep_quick_subset_meets_its_criteria(tmp_path):
    """``sim scenario fusion-rates --quick``: unequal rates (20/200, 50/1000 Hz), a 1:2 noise
    ratio, ε_calib 2 mm (below the noise), with and without 30 ms latency, both modes."""
    from gateway.scenarios.fusion_rates import main

    assert main(["--out", str(tmp_path), "--quick", "--duration", "10", "--jobs", "1"]) == 0
    for name in ("fusion_rates.md", "fusion_rates.csv", "fusion_rates_so3.png", "fusion_rates_paper.png"):
        assert (tmp_path / name).stat().st_size > 0
    import csv

    rows = list(csv.DictReader(open(tmp_path / "fusion_rates.csv")))
    assert len(rows) == 8
    for r in rows:
        fb, fo = float(r["fused_vs_better"]), float(r["fused_vs_optimum"])
        assert float(r["smoothing_share"]) < 0.01, r
        if r["mode"] == "so3":
            assert fb <= 0.97 and fo <= 1.03, r
        else:
            assert fb <= 1.0, r
