"""The fusion in the core loop and on the Zenoh contract: telemetry record, ``tcp/fused`` and
``fusion`` messages, config keys (gateway/ipc/records.py, core_process.py, messages.py, config.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from core.se3 import pose_from_transform, transform_inverse
from gateway.bus.messages import fused_pose_message, fusion_message
from gateway.config import ConfigError, default_config_path, parse_config
from gateway.ipc.mailbox import SharedSegment
from gateway.ipc.records import layout_for
from gateway.runtime.core_process import CoreLoop
from gateway.wiring import pipeline_params

MS = 1_000_000


def default_data() -> dict:
    return yaml.safe_load(default_config_path().read_text())


def config(**fusion) -> object:
    data = default_data()
    data.setdefault("pipeline", {})["fusion"] = fusion
    # these tests are about the telemetry, not the mode hysteresis (tests/test_mode_hysteresis.py):
    # a source counts from its first good sample
    for source in data["sources"].values():
        source["recover_ms"] = 0
    return parse_config(data, "<test>")


def test_fusion_defaults_are_table_1_of_P_IV():
    f = parse_config(default_data(), "<test>").pipeline.fusion
    assert (f.orientation, f.N_min, f.N_max, f.k_N, f.k_epsilon, f.t1, f.t2) == ("so3", 200, 4000, 30e4, 1.0, 0.0, 0.5)
    assert f.smoothing and f.gate.enabled and f.prefilter == {}
    p = pipeline_params(parse_config(default_data(), "<test>"))
    assert p.fusion.Ts == 1e-3  # Table 1's Ts: the loop period (loop.rate_hz 1000)
    assert {s.name: s.epsilon_calib for s in p.sources} == {"slam": 0.03, "marker": 0.01}


def test_fusion_config_reaches_the_core_parameters():
    cfg = config(
        orientation="paper",
        N_min=100,
        N_max=2000,
        k_N=1e5,
        k_epsilon=2.0,
        t2=1.0,
        smoothing=False,
        epsilon_calib_orientation_deg=3.0,
        prefilter={"marker": {"alpha": 0.02}},
        gate={"enabled": False, "probability": 0.999, "max_consecutive": 3, "floor_m": 0.002},
    )
    data = cfg.model_dump(mode="json")
    data["loop"]["rate_hz"] = 500
    p = pipeline_params(parse_config(data, "<test>"))
    f = p.fusion
    assert (f.orientation, f.N_min, f.N_max, f.k_N, f.k_epsilon, f.t2, f.smoothing) == (
        "paper",
        100,
        2000,
        1e5,
        2.0,
        1.0,
        False,
    )
    assert f.Ts == 0.002 and f.epsilon_calib_orientation == pytest.approx(math.radians(3.0))
    assert (f.gate, f.gate_probability, f.gate_max_consecutive, f.gate_floor_m) == (False, 0.999, 3, 0.002)
    marker = next(s for s in p.sources if s.name == "marker")
    assert marker.prefilter.alpha == 0.02 and marker.prefilter.orientation and not marker.prefilter.position


@pytest.mark.parametrize(
    "fusion,message",
    [
        ({"N_min": 500, "N_max": 200}, "N_min (500) must not exceed N_max (200)"),
        ({"orientation": "euler"}, "pipeline.fusion.orientation"),
        ({"windw": 3}, "pipeline.fusion.windw: unknown key"),
        ({"gate": {"probabilty": 0.9}}, "pipeline.fusion.gate.probabilty: unknown key"),
        ({"prefilter": {"marker": {"alpha": 0.0}}}, "pipeline.fusion.prefilter.marker.alpha"),
        ({"prefilter": {"camera": {"alpha": 0.1}}}, "pipeline.fusion.prefilter"),
        ({"t1": 0.5, "t2": 0.2}, "t2 (0.2 s) must be after t1 (0.5 s)"),
    ],
)
def test_bad_fusion_config_is_refused_with_the_key(fusion, message):
    with pytest.raises(ConfigError) as exc:
        config(**fusion)
    assert message in str(exc.value), str(exc.value)


def _feed(seg, loop, t_ns, T, offsets):
    seg.slot("joints").write(t_ns=t_ns, positions=np.array(loop.cfg.sim.plant["q_initial"]), valid=np.ones(6, bool))
    seg.slot("io_status").write(heartbeat=t_ns // MS, output_path_ok=True)
    for sp in loop.pipeline.params.sources:
        Tt = T.copy()
        Tt[:3, 3] += offsets[sp.name]
        p, q = pose_from_transform(transform_inverse(sp.T_base_world) @ Tt @ sp.T_tcp_sensor)
        seg.slot(sp.name).write(t_ns=t_ns - MS, position=p, quaternion=q, valid=True, quality=0.0)


def test_core_loop_publishes_the_fused_pose_and_the_fusion_state():
    """CoreLoop ticks on simulated time: the telemetry carries the fused pose, and the io
    process's messages give the documented fields."""
    cfg = config(N_min=20, N_max=50)
    offsets = {"marker": np.array([0.001, 0.0, 0.0]), "slam": np.array([-0.003, 0.0, 0.002])}
    with SharedSegment(layout_for(cfg), create=True) as seg:
        loop = CoreLoop(cfg, seg)
        ring = seg.ring("telemetry")
        ring.start_at_head()
        q0 = np.array(cfg.sim.plant["q_initial"])
        T = loop.pipeline.params.chain.forward(q0)
        t0 = 10_000 * MS
        for k in range(60):
            t = t0 + k * MS
            _feed(seg, loop, t, T, offsets)
            loop.tick(t, 0)
        recs = ring.pop_all()
        sources = loop.pipeline.fused_names
    assert sources == ("marker", "slam")
    first, last = recs[0], recs[-1]
    warm = fusion_message(first, sources)
    assert warm["mode"] == "MARKER_ONLY" and warm["state"] == "warmup"
    assert warm["weights"] == {"marker": [0.0] * 4, "slam": [0.0] * 4}
    msg = fusion_message(last, sources)
    json.dumps(msg)  # JSON-able: no NaN
    assert msg["mode"] == "FUSED" and msg["state"] == "fused" and msg["orientation"] == "so3"
    assert msg["variables"] == ["x", "y", "z", "orientation"] and msg["sources"] == ["marker", "slam"]
    assert sorted(msg["contributing"]) == ["marker", "slam"]
    # eq. 7 after the first window: k_N · 4 mm (x), 2 mm (z) → N_max; 0 (y, orientation) → N_min
    assert msg["window_lengths"] == [50, 20, 50, 20]
    assert msg["gate_rejections"] == {"marker": 0, "slam": 0} and msg["smoothing"] == [False] * 4
    for v in range(4):
        w = msg["weights"]["marker"][v] + msg["weights"]["slam"][v]
        assert w == pytest.approx(1.0)
        assert msg["fused_variance"][v] <= min(msg["variances"]["marker"][v], msg["variances"]["slam"][v])
    pose = fused_pose_message(last)
    assert pose["source"] == "fused" and pose["frame"] == "base" and pose["valid"] is True
    assert pose["state"] == "fused" and sorted(pose["contributing"]) == ["marker", "slam"]
    # the acquisition time of the newest fused sample (1 ms before the tick), and the tick's
    assert pose["t_ns"] == t0 + 59 * MS - MS and pose["loop_t_ns"] == t0 + 59 * MS
    # noise-free, equally weighted: the midpoint of what the two sources see
    np.testing.assert_allclose(pose["position"], T[:3, 3] + (offsets["marker"] + offsets["slam"]) / 2, atol=1e-9)
    assert abs(np.linalg.norm(pose["quaternion"]) - 1.0) < 1e-12
