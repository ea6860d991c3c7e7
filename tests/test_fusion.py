"""Redundant pose fusion (core/fusion; P-II eq. 3–4, P-IV §2, docs/methods.md §2–5).

Sources are simulated here: a smoothly moving TCP, sampled by each source at its own rate
with white noise, and replayed on a 1 kHz loop clock with the latest sample held.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.fusion import (
    FusionParams,
    FusionSource,
    PoseFusion,
    Prefilter,
    Trajectory,
    fuse_trajectories,
    fused_variance,
    gma_filter,
    inverse_variance_weights,
    quat_average,
    quat_average2,
    smoothing_step,
    window_length,
)
from core.fusion.params import chi2_3_quantile
from core.fusion.rotations import euler_xyz_rows, quat_average_iter, rotvec_between, rows_from_euler_xyz
from core.se3 import euler_xyz_from_matrix, matrix_from_euler_xyz, so3_log

S = 1_000_000_000
RATE = 1000.0


# --------------------------------------------------------------------------- simulated sources
def truth(t: np.ndarray, speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A TCP moving a few cm/s (speed 1) with its orientation turning a few degrees."""
    p = np.stack(
        [
            1.5 + 0.10 * speed * np.sin(0.3 * t),
            -0.4 + 0.08 * speed * np.cos(0.2 * t),
            0.9 + 0.05 * speed * np.sin(0.25 * t + 1.0),
        ],
        axis=1,
    )
    e = np.stack(
        [
            0.1 + 0.05 * speed * np.sin(0.2 * t),
            -0.2 + 0.04 * speed * np.cos(0.15 * t),
            0.7 + 0.06 * speed * np.sin(0.1 * t),
        ],
        axis=1,
    )
    x, y, z, w = Rotation.from_euler("XYZ", e).as_quat().T
    return p, np.stack([w, x, y, z], axis=1)


def source(
    rate_hz: float,
    duration_s: float,
    sigma_m: float,
    sigma_deg: float = 0.0,
    seed: int = 0,
    bias=(0.0, 0.0, 0.0),
    phase_s: float = 0.0,
    speed: float = 1.0,
) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.arange(phase_s, duration_s, 1.0 / rate_hz)
    p, q = truth(t, speed)
    p = p + np.asarray(bias) + rng.normal(0.0, sigma_m, p.shape)
    if sigma_deg:
        noise = Rotation.from_rotvec(np.radians(rng.normal(0.0, sigma_deg, p.shape)))
        x, y, z, w = (Rotation.from_quat(np.roll(q, -1, axis=1)) * noise).as_quat().T
        q = np.stack([w, x, y, z], axis=1)
    return Trajectory((t * S).round().astype(np.int64), p, q)


def params(**kw) -> FusionParams:
    return FusionParams(**kw)


def run(sources: dict[str, Trajectory], prm: FusionParams, **kw):
    return fuse_trajectories(sources, prm, RATE, **kw)


def error_rms(run_, t0_s: float, speed: float = 1.0) -> float:
    keep = (run_.t_ns >= t0_s * S) & run_.valid
    p, _ = truth(run_.t_ns[keep] / S, speed)
    return float(np.sqrt(np.mean(np.sum((run_.position[keep] - p) ** 2, axis=1) / 3)))


# --------------------------------------------------------------------------- equations
variances = st.lists(st.floats(1e-12, 1e6, allow_nan=False), min_size=2, max_size=6)


@settings(max_examples=300, deadline=None)
@given(variances)
def test_weights_are_non_negative_sum_to_one_and_the_fused_variance_is_below_every_input(var):
    var = np.array(var)
    w = inverse_variance_weights(var)
    assert np.all(w >= 0) and abs(w.sum() - 1.0) < 1e-12
    # eq. 4 (corrected): w_i ∝ 1/σ_i²
    np.testing.assert_allclose(w * var, np.full(len(var), (w * var)[0]), rtol=1e-9)
    fv = fused_variance(w, var)
    assert fv <= var.min() * (1 + 1e-12)
    assert fv == pytest.approx(1.0 / np.sum(1.0 / var), rel=1e-9)


def test_a_zero_variance_takes_all_the_weight():
    np.testing.assert_array_equal(inverse_variance_weights([0.0, 1.0, 0.0]), [0.5, 0.0, 0.5])
    with pytest.raises(ValueError):
        inverse_variance_weights([-1.0, 1.0])


def test_window_length_is_eq7_rounded_and_clamped():
    # means of 3 sources for 3 variables; source 0 is the reference μ_1
    mu = np.array([[0.0, 1.0, 5.0], [0.001, 1.0, 5.0 + 1e-9], [-0.004, 1.05, 5.0]])
    np.testing.assert_array_equal(window_length(mu, 30e4, 200, 4000), [1200, 4000, 200])
    assert window_length([[0.0], [0.00201]], 30e4, 200, 4000)[0] == 603


def test_gma_filter_is_the_geometric_moving_average():
    x = np.array([1.0, 3.0, 3.0, -1.0])
    a = 0.25
    expected = [1.0]
    for v in x[1:]:
        expected.append((1 - a) * expected[-1] + a * v)
    np.testing.assert_allclose(gma_filter(x, a), expected)
    np.testing.assert_allclose(gma_filter(np.stack([x, 2 * x], axis=1), a, axis=0)[:, 1], 2 * np.array(expected))


def test_smoothing_step_follows_the_line_through_t1_and_t2():
    # a jump below ε: the fused value itself
    assert smoothing_step(1.0, 1.004, 1.006, 0.001, 0.005, 0.0, 0.5) == 1.006
    # at or above ε: the fused value plus the transition's offset, decaying linearly to 0 at t2
    assert smoothing_step(1.0, 1.1, 1.1, 0.0, 0.005, 0.0, 0.5) == pytest.approx(1.0)
    assert smoothing_step(1.0, 1.1, 1.12, 0.1, 0.005, 0.0, 0.5) == pytest.approx(1.12 - 0.1 * 0.8)
    assert smoothing_step(1.0, 0.9, 0.9, 0.25, 0.005, 0.2, 0.7) == pytest.approx(0.9 + 0.1 * 0.5)
    assert smoothing_step(1.0, 0.9, 0.95, 0.5, 0.005, 0.2, 0.7) == 0.95  # over after t2 − t1


def test_chi2_quantile_matches_scipy():
    from scipy.stats import chi2

    for p in (0.9, 0.99, 0.9999):
        assert chi2_3_quantile(p) == pytest.approx(chi2.ppf(p, 3), rel=1e-9)


# --------------------------------------------------------------------------- rotations
def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def same_rotation(a, b, tol=1e-9) -> bool:
    return abs(abs(float(np.dot(a, b))) - 1.0) < tol


def test_two_quaternion_closed_form_equals_the_eigenvector_method_and_ignores_signs():
    rng = np.random.default_rng(0)
    for _ in range(200):
        qa, qb = random_quats(rng, 2)
        wa, wb = rng.uniform(0.01, 1.0, 2)
        ref = quat_average(np.array([qa, qb]), np.array([wa, wb]))
        for sa in (1, -1):
            for sb in (1, -1):
                got = quat_average2(tuple(sa * qa), tuple(sb * qb), wa, wb)
                assert same_rotation(got, ref, 1e-9)
    # the weighted mean of nearby rotations lies between them in proportion to the weights
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = np.array([math.cos(0.05), math.sin(0.05), 0.0, 0.0])  # 0.1 rad about x
    m = quat_average2(tuple(q0), tuple(q1), 0.75, 0.25)
    assert rotvec_between(tuple(q0), m)[0] == pytest.approx(0.025, rel=1e-3)


def test_iterative_average_of_many_equals_the_eigenvector_method():
    rng = np.random.default_rng(1)
    base = random_quats(rng, 1)[0]
    for _ in range(50):
        noise = Rotation.from_rotvec(rng.normal(0, 0.05, (4, 3)))
        q = (Rotation.from_quat(np.roll(base, -1)) * noise).as_quat()
        q = np.roll(q, 1, axis=1) * rng.choice([-1.0, 1.0], size=(4, 1))
        w = rng.uniform(0.1, 1.0, 4)
        ref = quat_average(q, w)
        got = quat_average_iter(q.tolist(), w.tolist(), tuple(base))
        assert same_rotation(got, ref, 1e-9)


def test_scalar_euler_and_rotvec_helpers_agree_with_se3():
    rng = np.random.default_rng(2)
    for ang in rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1], size=(200, 3)):
        R = matrix_from_euler_xyz(ang)
        np.testing.assert_allclose(rows_from_euler_xyz(*ang), R.ravel(), atol=1e-14)
        np.testing.assert_allclose(euler_xyz_rows(*R.ravel()), euler_xyz_from_matrix(R), atol=1e-12)
    for qa, qb in zip(random_quats(rng, 100), random_quats(rng, 100)):
        Ra = Rotation.from_quat(np.roll(qa, -1)).as_matrix()
        Rb = Rotation.from_quat(np.roll(qb, -1)).as_matrix()
        np.testing.assert_allclose(rotvec_between(tuple(qa), tuple(-qb)), so3_log(Ra.T @ Rb), atol=1e-9)


# --------------------------------------------------------------------------- the filter
def test_parameters_are_checked():
    with pytest.raises(ValueError, match="N_min <= N_max"):
        FusionParams(N_min=500, N_max=200)
    with pytest.raises(ValueError, match="orientation"):
        FusionParams(orientation="euler")
    with pytest.raises(ValueError, match="t2"):
        FusionParams(t1=0.5, t2=0.5)
    with pytest.raises(ValueError, match="unique"):
        PoseFusion(FusionParams(), [FusionSource("a"), FusionSource("a")])


@pytest.mark.parametrize("mode", ["so3", "paper"])
def test_equal_inputs_give_that_input(mode):
    a = source(100, 6.0, 0.004, 0.2, seed=3)
    # (no smoothing and no gate: this is about the weighted average itself)
    r = run({"a": a, "b": a}, params(orientation=mode, N_min=50, N_max=400, smoothing=False, gate=False))
    fused = r.state == 3
    assert fused.sum() > 5000
    idx = np.searchsorted(a.t_ns, r.t_ns[fused], side="right") - 1
    np.testing.assert_allclose(r.position[fused], a.position[idx], rtol=0, atol=1e-12)
    dots = np.abs(np.sum(r.quaternion[fused] * a.quaternion[idx], axis=1))
    assert np.all(dots > 1 - 1e-12)
    np.testing.assert_allclose(r.weights[fused], 0.5, atol=1e-12)


@pytest.mark.parametrize("mode", ["so3", "paper"])
def test_weights_of_every_fused_tick_sum_to_one_and_the_fused_variance_is_below_both(mode):
    r = run(
        {"a": source(120, 8.0, 0.003, 0.3, seed=1), "b": source(40, 8.0, 0.008, 0.1, seed=2, phase_s=0.004)},
        params(orientation=mode, N_min=100, N_max=1000),
    )
    fused = r.state == 3
    assert fused.sum() > 6000
    w = r.weights[fused]
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(r.fused_variance[fused] <= r.variances[fused].min(axis=1) * (1 + 1e-12))


@pytest.mark.parametrize("mode", ["so3", "paper"])
def test_quaternion_sign_flips_of_an_input_do_not_change_the_output(mode):
    a = source(100, 5.0, 0.003, 0.3, seed=4)
    b = source(50, 5.0, 0.006, 0.1, seed=5, phase_s=0.003)
    flipped = Trajectory(
        b.t_ns, b.position, b.quaternion * np.random.default_rng(0).choice([-1.0, 1.0], size=(len(b.t_ns), 1))
    )
    prm = params(orientation=mode, N_min=100, N_max=500)
    r1, r2 = run({"a": a, "b": b}, prm), run({"a": a, "b": flipped}, prm)
    assert (r1.state == 3).sum() > 4000
    np.testing.assert_array_equal(r1.position, r2.position)
    np.testing.assert_array_equal(r1.quaternion, r2.quaternion)


def test_so3_fusion_of_5_mm_and_10_mm_sources_beats_the_better_one():
    """The inverse-variance optimum is 1/sqrt(1/25 + 1/100) = 4.47 mm = 0.894 × 5 mm.  The
    TCP moves (a few cm/s): so3 estimates each source's noise from its own residual, so the
    motion does not dilute the weights."""
    dur = 24.0
    good, poor = source(100, dur, 0.005, seed=11), source(100, dur, 0.010, seed=12, phase_s=0.005)
    # ε = k_ε · ε_calib = 3 cm (default.yaml's camera): the smoothing stays out of the noise
    r = run({"good": good, "poor": poor}, params(orientation="so3"), epsilon_calib={"good": 0.03, "poor": 0.03})
    fused_rms = error_rms(r, 5.0)
    keep = good.t_ns >= 5 * S
    better = float(np.sqrt(np.mean((good.position[keep] - truth(good.t_ns[keep] / S)[0]) ** 2)))
    ratio = fused_rms / better
    w_good = r.weights[r.state == 3, 0, :3].mean()
    print(
        f"so3: fused RMS {fused_rms * 1e3:.2f} mm, better source {better * 1e3:.2f} mm, ratio {ratio:.3f}, "
        f"mean weight of the better source {w_good:.3f} (optimum 0.800)"
    )
    assert ratio < 0.95, ratio
    assert 0.7 < w_good < 0.9


def test_initialisation_phase_weights_are_zero_until_N_max_ticks():
    N_max = 300
    r = run({"a": source(100, 1.0, 0.003, seed=1), "b": source(100, 1.0, 0.003, seed=2)}, params(N_min=50, N_max=N_max))
    first_fused = int(np.argmax(r.state == 3))
    assert first_fused == N_max - 1  # both available from the first tick: the N_max-th tick fuses
    assert np.all(r.weights[:first_fused] == 0.0) and np.all(r.state[:first_fused] == 1)  # warmup
    assert r.valid[:first_fused].all() and r.selected[:first_fused] == ["a"] * first_fused
    np.testing.assert_allclose(r.weights[first_fused:].sum(axis=1), 1.0)


def test_a_source_that_returns_rejoins_after_N_min_ticks():
    a = source(100, 4.0, 0.003, seed=1)
    b = source(100, 4.0, 0.003, seed=2)
    gap = (b.t_ns >= 2.0 * S) & (b.t_ns < 2.5 * S)
    b = Trajectory(b.t_ns[~gap], b.position[~gap], b.quaternion[~gap])
    r = run({"a": a, "b": b}, params(N_min=100, N_max=500), timeout_s=0.05)
    t = r.t_ns / S
    lost = np.nonzero(~r.available[:, 1] & (t > 1.0))[0]
    back = lost[-1] + 1
    assert r.state[lost[0] - 1] == 3 and np.all(r.state[lost] == 2)  # fused -> single
    assert np.all(r.state[back : back + 99] == 2) and r.state[back + 99] == 3  # N_min = 100 ticks


@pytest.mark.parametrize("mode", ["paper", "so3"])
def test_window_length_after_the_first_window_follows_eq7(mode):
    """Two sources 5 mm apart in x and equal elsewhere: after the start-up window the x window
    is round(k_N · 0.005) = 1500 ticks, the others N_min (P-IV eq. 7)."""
    a = source(100, 5.0, 1e-5, seed=1)
    b = source(100, 5.0, 1e-5, seed=2, bias=(0.005, 0.0, 0.0))
    r = run({"a": a, "b": b}, params(orientation=mode, N_min=200, N_max=2000))
    k = 2000  # the first window ends when the fusion starts
    assert np.all(r.window[: k - 1] == 2000)
    N = r.window[k + 10]
    assert abs(N[0] - 1500) <= 2, N
    assert np.all(N[1:] == 200), N


def test_a_step_leaving_the_variance_window_is_smoothed_in_paper_mode():
    """paper: one source steps by 15 cm at 3 s; when the step leaves its eq. 5–6 window (N_max
    = 1 s later) its variance collapses and the weights move by tenths in one tick.  That
    reweighting, not a measurement, would jump the output by a share of the step: it is a
    transition, and no tick's step exceeds ε (1 cm per variable); without smoothing it does."""
    a = source(200, 8.0, 0.002, 0.05, seed=1, speed=0.0)
    b = source(200, 8.0, 0.004, 0.1, seed=2, speed=0.0)
    stepped = b.position.copy()
    stepped[b.t_ns >= 3.0 * S] += (0.15, 0.0, 0.0)
    b = Trajectory(b.t_ns, stepped, b.quaternion)
    steps = {}
    for smoothing in (True, False):
        r = run(
            {"a": a, "b": b},
            params(orientation="paper", N_min=200, N_max=1000, smoothing=smoothing),
            epsilon_calib={"a": 0.01, "b": 0.01},
        )
        keep = (r.t_ns > 3.2 * S) & r.valid  # after the step's own arrival
        per_axis = np.abs(np.diff(r.position[keep], axis=0)).max(axis=1)
        steps[smoothing] = (per_axis.max(), r.t_ns[keep][np.argmax(per_axis) + 1] / S)
    assert steps[True][0] < 0.01, steps
    assert steps[False][0] > 0.02 and 3.9 < steps[False][1] < 4.1, steps  # the window's end: the test can fail


@pytest.mark.parametrize("mode", ["so3", "paper"])
def test_output_never_jumps_more_than_epsilon_on_a_source_loss_and_return_with_smoothing(mode):
    """Sources 8 cm / 3° apart; at 3 s the better one is lost, at 4.5 s it returns.  With
    smoothing every tick's step is below ε (here ε = k_ε · 0.01 m, and 2° for angles) and the
    approach ends t2 − t1 after each transition; without smoothing the output jumps."""
    dur = 7.0
    a = source(200, dur, 0.0002, 0.02, seed=1, speed=0.0)
    b = source(200, dur, 0.0008, 0.05, seed=2, bias=(0.08, 0.0, 0.0), speed=0.0)
    b.quaternion = (
        Rotation.from_quat(np.roll(b.quaternion, -1, axis=1)) * Rotation.from_euler("z", 3, degrees=True)
    ).as_quat()[:, [3, 0, 1, 2]]
    gap = (a.t_ns >= 3.0 * S) & (a.t_ns < 4.5 * S)
    a = Trajectory(a.t_ns[~gap], a.position[~gap], a.quaternion[~gap])
    eps = {"a": 0.01, "b": 0.005}
    steps, runs = {}, {}
    for smoothing in (True, False):
        r = runs[smoothing] = run(
            {"a": a, "b": b},
            params(orientation=mode, N_min=100, N_max=500, smoothing=smoothing),
            epsilon_calib=eps,
            timeout_s=0.02,
        )
        after = r.t_ns > 1.0 * S
        d = np.diff(r.position[after], axis=0)
        # paper: each variable is smoothed on its own (per axis); so3: the position vector
        dp = np.abs(d).max(axis=1) if mode == "paper" else np.linalg.norm(d, axis=1)
        dq = np.abs(np.sum(r.quaternion[after][1:] * r.quaternion[after][:-1], axis=1))
        da = 2 * np.arccos(np.clip(dq, -1, 1))
        steps[smoothing] = (dp.max(), da.max())
        if smoothing:
            t = r.t_ns / S
            on = r.smoothing[:, 0]
            # lost at 3.02 s (timeout), back at 4.5 s, taking part again N_min ticks later
            assert on[(t > 3.05) & (t < 3.4)].all() and on[(t > 4.7) & (t < 5.0)].all()
            # each approach ends t2 − t1 = 0.5 s after its transition; in between, the fused value
            assert not on[(t > 3.6) & (t < 4.5)].any() and not on[t > 5.2].any()
    end = runs[True].t_ns > 5.2 * S
    np.testing.assert_array_equal(runs[True].position[end], runs[False].position[end])
    eps_p, eps_q = 0.01, math.radians(2.0)
    assert steps[True][0] <= eps_p and steps[True][1] <= eps_q + 1e-9, steps
    assert steps[False][0] > 2 * eps_p, steps  # the test can fail: without smoothing it jumps


def test_so3_gate_rejects_an_injected_0_3_m_outlier():
    a = source(100, 5.0, 0.001, 0.1, seed=1)
    b = source(40, 5.0, 0.004, 0.2, seed=2, phase_s=0.002)
    k = int(np.searchsorted(a.t_ns, 3 * S))
    bad = Trajectory(a.t_ns, a.position.copy(), a.quaternion)
    bad.position[k, 0] += 0.3
    # without transition smoothing, which would also damp the outlier
    prm = params(orientation="so3", N_min=100, N_max=1000, smoothing=False)
    clean, gated = run({"a": a, "b": b}, prm), run({"a": bad, "b": b}, prm)
    assert gated.rejections[-1, 0] == clean.rejections[-1, 0] + 1
    assert gated.rejections[-1, 1] == clean.rejections[-1, 1]
    dev = np.linalg.norm(gated.position - clean.position, axis=1)
    assert np.nanmax(dev) < 0.01, np.nanmax(dev)  # the held previous sample instead of the outlier
    after = (gated.t_ns > 3 * S) & (gated.t_ns < 4 * S)
    assert gated.weights[after, 0, 0].min() > 0.8  # and the noise estimate of "a" is untouched
    # without the gate the outlier enters the output and "a"'s noise estimate, which then
    # wrongly hands the weight to the noisier source for a whole window
    ungated = run({"a": bad, "b": b}, params(orientation="so3", N_min=100, N_max=1000, smoothing=False, gate=False))
    assert np.nanmax(np.linalg.norm(ungated.position - clean.position, axis=1)) > 0.01
    assert ungated.weights[after, 0, 0].min() < 0.1


def test_a_persistent_step_is_rejected_a_few_times_then_accepted():
    a = source(100, 6.0, 0.003, seed=1)
    stepped = a.position.copy()
    stepped[a.t_ns >= 3 * S] += 0.15
    r = run(
        {"a": Trajectory(a.t_ns, stepped, a.quaternion), "b": source(100, 6.0, 0.003, seed=2)},
        params(orientation="so3", N_min=100, N_max=1000, gate_max_consecutive=5),
    )
    assert r.rejections[-1, 0] == 5
    assert r.state[-1] == 3  # both fuse again


def test_prefilter_is_a_geometric_moving_average_of_the_samples():
    t = np.arange(0, 0.2, 0.01)
    p = np.zeros((len(t), 3))
    p[5:, 0] = 1.0
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    traj = Trajectory((t * S).astype(np.int64), p, q)
    r = run(
        {"a": traj},
        params(orientation="paper", N_min=2, N_max=2, smoothing=False),
        prefilter={"a": Prefilter(alpha=0.5, position=True, orientation=False)},
    )
    idx = np.searchsorted(traj.t_ns, r.t_ns, side="right") - 1
    expected = gma_filter(p[:, 0], 0.5)[idx]
    keep = r.valid
    np.testing.assert_allclose(r.position[keep, 0], expected[keep], atol=1e-12)


def test_four_sources_fuse_to_the_inverse_variance_optimum():
    sig = [0.004, 0.008, 0.008, 0.016]
    src = {f"s{i}": source(100, 20.0, s, 0.1, seed=20 + i, phase_s=0.002 * i) for i, s in enumerate(sig)}
    r = run(src, params(orientation="so3"), epsilon_calib={n: 0.03 for n in src})
    opt = 1 / math.sqrt(sum(1 / s**2 for s in sig))
    fused = error_rms(r, 5.0)
    w = r.weights[r.state == 3][:, :, 0].mean(axis=0)
    print(f"4 sources: fused {fused * 1e3:.2f} mm, optimum {opt * 1e3:.2f} mm, mean weights {np.round(w, 3)}")
    assert fused < 1.1 * opt
    np.testing.assert_allclose(w, (1 / np.array(sig) ** 2) / np.sum(1 / np.array(sig) ** 2), atol=0.06)


def test_paper_mode_equals_a_direct_computation_of_eq_1_to_6():
    """On a tick with a new sample, the paper mode's weights and fused x equal those computed
    directly from each source's sample variance over its *samples* acquired in the last N
    ticks of time, at least ``noise_min_samples`` of them (eq. 5–6, not the held ticks), and
    eq. 1, 4."""
    a = source(100, 3.0, 0.003, seed=1)
    b = source(40, 3.0, 0.006, seed=2, phase_s=0.003)
    N = 300
    prm = params(orientation="paper", N_min=N, N_max=N, smoothing=False)
    r = run({"a": a, "b": b}, prm)
    k = int(np.searchsorted(r.t_ns, a.t_ns[-7]))  # a tick on which a new sample of a arrives
    assert r.t_ns[k] == a.t_ns[-7]
    now = r.t_ns[k]
    var, latest = [], []
    for tr in (a, b):
        seen = tr.t_ns <= now
        inside = seen & (tr.t_ns > now - N * 1_000_000)
        n_min = prm.noise_min_samples
        x = tr.position[inside, 0] if inside.sum() >= n_min else tr.position[seen, 0][-n_min:]
        var.append(x.var(ddof=1))
        latest.append(tr.position[seen, 0][-1])
    assert ((b.t_ns <= now) & (b.t_ns > now - N * 1_000_000)).sum() < 30  # b: stretched to the minimum
    var = np.array(var)
    w = (1 / var) / np.sum(1 / var)
    np.testing.assert_allclose(r.weights[k, :, 0], w, rtol=1e-7)
    assert r.position[k, 0] == pytest.approx(w[0] * latest[0] + w[1] * latest[1], abs=1e-12)
    assert r.fused_variance[k, 0] == pytest.approx(np.sum(w**2 * var), rel=1e-7)


def test_no_source_gives_an_invalid_output_and_a_single_one_passes_through():
    f = PoseFusion(params(N_min=2, N_max=3), [FusionSource("a"), FusionSource("b")])
    pose = (1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0)
    out = f.step(0, [False, False], [0, 0], [pose, pose])
    assert not out.valid and out.state == "none"
    out = f.step(1_000_000, [False, True], [0, 1], [pose, pose])
    assert out.valid and out.state == "warmup" and out.passthrough == 1
    assert out.position == [1.0, 2.0, 3.0]


def test_motion_dilutes_the_paper_weights_but_not_the_so3_ones():
    """A faster TCP (±40 cm): the paper's signal variance sees the motion in both sources and
    drifts towards equal weights; so3's residual noise estimate keeps the optimum (0.8)."""
    dur = 24.0
    good = source(100, dur, 0.005, seed=11, speed=4.0)
    poor = source(100, dur, 0.010, seed=12, phase_s=0.005, speed=4.0)
    eps = {"good": 0.03, "poor": 0.03}
    w = {}
    for mode in ("so3", "paper"):
        r = run({"good": good, "poor": poor}, params(orientation=mode), epsilon_calib=eps)
        w[mode] = r.weights[r.state == 3, 0, :3].mean()
        if mode == "so3":
            keep = good.t_ns >= 5 * S
            better = float(np.sqrt(np.mean((good.position[keep] - truth(good.t_ns[keep] / S, 4.0)[0]) ** 2)))
            assert error_rms(r, 5.0, 4.0) < 0.95 * better
    assert 0.75 < w["so3"] < 0.85 and w["paper"] < w["so3"] - 0.08, w
