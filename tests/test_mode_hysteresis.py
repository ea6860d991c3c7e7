"""Mode hysteresis (issue 17): a flickering source does not make the mode flap; a stand-in
is bounded in time, carried by the encoders, and a disagreement is never bridged."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_pipeline import MARKER, MS, NOW, Q0, SLAM, fk, make_params, sample_from_tcp

from core.pipeline import HALT, MARKER_ONLY, SLAM_ONLY, Pipeline, PipelineInputs

HOLD, RECOVER = 100 * MS, 50 * MS
MARKER_H = dataclasses.replace(MARKER, hold_ns=HOLD, recover_ns=RECOVER)
SLAM_H = dataclasses.replace(SLAM, hold_ns=HOLD, recover_ns=RECOVER)


def moving_q(t_ns: int) -> np.ndarray:
    """The boom moving: about 0.2 rad/s on every joint."""
    s = (t_ns - NOW) * 1e-9
    return Q0 + 0.2 * np.sin(np.array([1.0, 0.8, 0.9, 1.1, 1.2, 0.7]) * s)


class Rig:
    """One source (``src``) on a moving boom; ``send`` decides per tick whether a new sample arrives."""

    def __init__(self, src, **param_overrides) -> None:
        self.src = src
        self.pipe = Pipeline(make_params(sources=(src,), preferred=(src.name,), **param_overrides))
        self.last_sample = None
        self.t = NOW

    def tick(self, send: bool, plausible: bool = True, valid: bool = True):
        t = self.t
        q = moving_q(t)
        T = fk(q)
        if send:
            T_reported = T.copy()
            if not plausible:
                T_reported[:3, 3] += [1.0, 0.0, 0.0]  # 1 m off the kinematic TCP
            self.last_sample = sample_from_tcp(self.src, T_reported, t - 1 * MS)
            self.last_sample.valid = valid
        sample = self.last_sample or sample_from_tcp(self.src, T, 0)
        inputs = PipelineInputs(t - 1 * MS, q, np.ones(len(q), bool), {self.src.name: sample})
        out = self.pipe.step(inputs, t)
        self.t += 1 * MS
        return out, T


def test_a_flickering_source_holds_its_mode_and_the_stand_in_follows_the_boom():
    rig = Rig(MARKER_H)
    for _ in range(400):  # warm-up: steady samples
        rig.tick(True)
    modes, worst, held = set(), 0.0, 0
    for k in range(5000):
        # 20 ms of samples, then 70 ms without (stale after 20 ms, held for the rest)
        out, T_true = rig.tick(k % 90 < 20)
        modes.add(out.mode)
        fused_est = out.sources["marker"]
        assert fused_est.available, f"tick {k}: {fused_est.why}"
        if fused_est.held:
            held += 1
            worst = max(worst, float(np.linalg.norm(fused_est.T_base_tcp[:3, 3] - T_true[:3, 3])))
    assert modes == {MARKER_ONLY}
    assert held > 2000
    # the stand-in is the last sample moved with the kinematic TCP since it arrived: on an
    # exact chain it is off only by the sample's own 1 ms of age (a fresh-but-old sample,
    # not held, lags by up to its timeout of motion instead)
    assert worst < 2e-3, worst


def test_a_loss_longer_than_the_hold_halts_at_its_bound_and_recovery_waits_recover_ms():
    rig = Rig(SLAM_H)
    for _ in range(400):
        out, _ = rig.tick(True)
    assert out.mode == SLAM_ONLY
    last_good = rig.t - 1 * MS  # the tick of the last sample
    t_halt = None
    for _ in range(400):
        out, _ = rig.tick(False)
        if out.mode == HALT:
            t_halt = rig.t - 1 * MS
            break
    assert t_halt is not None
    # stale after timeout_ns of sample age (the sample is 1 ms old at arrival), then held for HOLD
    expected = last_good - 1 * MS + SLAM.timeout_ns + HOLD
    assert expected <= t_halt <= expected + 2 * MS, (t_halt - last_good) / MS
    assert out.sources["slam"].why == "stale"
    # back: counted only after RECOVER of unbroken availability
    t_back = rig.t
    for _ in range(200):
        out, _ = rig.tick(True)
        if out.mode != HALT:
            break
    assert RECOVER <= rig.t - t_back <= RECOVER + 3 * MS
    assert out.mode == SLAM_ONLY


def test_a_short_gap_during_recovery_restarts_the_recovery():
    rig = Rig(SLAM_H)
    for _ in range(100):
        out, _ = rig.tick(False)
    assert out.mode == HALT
    for k in range(300):
        # 40 ms of valid samples, 10 ms of tracking-invalid ones: never RECOVER in a row
        out, _ = rig.tick(True, valid=k % 50 < 40)
        assert out.mode == HALT, k
    for _ in range(RECOVER // MS + 1):
        out, _ = rig.tick(True)
    assert out.mode == SLAM_ONLY


def test_a_disagreement_is_never_bridged():
    rig = Rig(MARKER_H)
    for _ in range(400):
        out, _ = rig.tick(True)
    assert out.mode == MARKER_ONLY
    out, _ = rig.tick(True, plausible=False)
    assert out.mode == HALT and out.sources["marker"].why.startswith("implausible")


def test_without_hysteresis_a_dropout_is_immediate():
    rig = Rig(MARKER)  # hold_ns = recover_ns = 0
    out, _ = rig.tick(True)
    assert out.mode == MARKER_ONLY
    for _ in range(MARKER.timeout_ns // MS):
        out, _ = rig.tick(False)
    out, _ = rig.tick(False)
    assert out.mode == HALT


def test_encoders_lost_during_a_hold_end_the_stand_in():
    rig = Rig(MARKER_H)
    for _ in range(400):
        rig.tick(True)
    for _ in range(30):
        out, _ = rig.tick(False)
    assert out.sources["marker"].held
    # encoders stale: no kinematic motion to carry the stand-in, so it ends at once
    q = moving_q(rig.t)
    inputs = PipelineInputs(rig.t - 500 * MS, q, np.ones(len(q), bool), {"marker": rig.last_sample})
    out = rig.pipe.step(inputs, rig.t)
    assert not out.sources["marker"].available and out.mode == HALT
