"""The gateway as deployed: real processes, loopback Zenoh, the embedded simulation."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from harness import STARTUP_S, GatewayProcess, Probe, goto_until_driving, make_config, pid_alive, shm_entries
from harness import endpoint_of as _endpoint
from harness import root_of as _root
from harness import wait_mode as _wait_mode

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

POSE_FIELDS = {"t_ns": int, "frame": str, "position": list, "quaternion": list, "valid": bool, "source": str}
FUSION_FIELDS = {
    "t_ns": int,
    "mode": str,
    "state": str,
    "orientation": str,
    "variables": list,
    "sources": list,
    "contributing": list,
    "weights": dict,
    "variances": dict,
    "fused_variance": list,
    "window_lengths": list,
    "smoothing": list,
    "gate_rejections": dict,
}


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gw")
    path, data = make_config(
        tmp, lambda d: d["zenoh"]["rates_hz"].update({"joints": 50, "tcp/marker": 100, "health": 5})
    )
    before = shm_entries()
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(_endpoint(data), _root(data))
        _wait_mode(probe, {"FUSED"}, STARTUP_S)
        yield gw, probe, data, path, before
    finally:
        if probe is not None:
            probe.close()
        gw.close()


def test_publishes_every_state_key_with_the_documented_fields(running):
    gw, probe, data, _, _ = running
    keys = ("joints", "tcp/kinematic", "tcp/slam", "tcp/marker", "tcp/fused", "fusion")
    probe.wait_for(
        lambda: all(probe.count(k) > 5 and (probe.latest(k).get("valid") is not False) for k in keys),
        20,
        "all state keys, valid",
    )
    for key, source in (
        ("tcp/kinematic", "kinematic"),
        ("tcp/slam", "slam"),
        ("tcp/marker", "marker"),
        ("tcp/fused", "fused"),
    ):
        msg = probe.latest(key)
        for field, kind in POSE_FIELDS.items():
            assert isinstance(msg[field], kind), (key, field, msg)
        assert msg["frame"] == "base" and msg["source"] == source and msg["valid"] is True
        assert len(msg["position"]) == 3 and len(msg["quaternion"]) == 4
        assert abs(np.linalg.norm(msg["quaternion"]) - 1.0) < 1e-9
    joints = probe.latest("joints")
    assert joints["names"] == ["rotation", "lift", "tilt", "wrist1", "wrist2", "wrist3"]
    assert len(joints["positions"]) == 6 and joints["valid"] == [True] * 6
    health = probe.wait_for(
        lambda: (h := probe.latest("health")) and all(d["state"] == "OK" for d in h["drivers"].values()) and h,
        20,
        "every driver OK",
    )
    assert health["mode"] == "FUSED" and health["halt_reasons"] == [] and health["selected_source"] == "fused"
    assert health["stalled_joint"] is None
    assert set(health["drivers"]) == {"encoders", "slam", "marker", "valves"}
    for d in health["drivers"].values():
        assert set(d) >= {"state", "detail", "last_sample_age_ms"} and d["state"] == "OK"
    loop = health["loop"]
    assert loop["rate_hz"] == 1000.0
    assert set(loop["lateness_us"]) == {"p50", "p99", "max"} and set(loop["compute_us"]) == {"p50", "p99"}
    assert loop["lateness_us"]["p50"] <= loop["lateness_us"]["p99"] <= loop["lateness_us"]["max"]
    assert isinstance(loop["overruns"], int) and loop["ticks"] > 100
    # On a loaded machine the camera's samples can come late and the slam source drop out for a
    # moment (mode SLAM_ONLY / MARKER_ONLY, then FUSED again): look at messages of a fused tick.
    fused = probe.wait_for(
        lambda: (m := probe.latest("tcp/fused")) and m["state"] == "fused" and m, 10, "tcp/fused of a fused tick"
    )
    assert sorted(fused["contributing"]) == ["marker", "slam"]
    fusion = probe.wait_for(
        lambda: (m := probe.latest("fusion")) and m["state"] == "fused" and m, 10, "fusion of a fused tick"
    )
    for field, kind in FUSION_FIELDS.items():
        assert isinstance(fusion[field], kind), (field, fusion)
    assert fusion["mode"] == "FUSED" and fusion["state"] == "fused" and fusion["orientation"] == "so3"
    assert fusion["variables"] == ["x", "y", "z", "orientation"] and fusion["sources"] == ["marker", "slam"]
    for name in ("marker", "slam"):
        assert len(fusion["weights"][name]) == 4 and all(v > 0 for v in fusion["variances"][name])
    assert all(abs(fusion["weights"]["marker"][v] + fusion["weights"]["slam"][v] - 1.0) < 1e-9 for v in range(4))
    # the marker is far less noisy (0.5 mm, 0.05°) than the camera (3 mm, 0.3°): it dominates
    assert all(w > 0.8 for w in fusion["weights"]["marker"]), fusion["weights"]
    assert all(200 <= n <= 4000 for n in fusion["window_lengths"])
    assert all(
        f <= min(fusion["variances"]["marker"][v], fusion["variances"]["slam"][v]) + 1e-18
        for v, f in enumerate(fusion["fused_variance"])
    )


def test_visual_estimates_agree_with_the_simulated_truth(running):
    _, probe, _, _, _ = running
    probe.wait_for(
        lambda: (
            probe.latest("sim/truth/tcp")
            and probe.latest("tcp/marker")
            and (m := probe.latest("tcp/fused"))
            and m["valid"]
            and m["state"] == "fused"
        ),
        10,
        "truth, marker and fused",
    )
    truth, marker = probe.latest("sim/truth/tcp"), probe.latest("tcp/marker")
    kin, fused = probe.latest("tcp/kinematic"), probe.latest("tcp/fused")
    # The crane moves at < 1 m/s; messages are within ~50 ms of each other.
    assert np.linalg.norm(np.subtract(marker["position"], truth["position"])) < 0.06
    assert np.linalg.norm(np.subtract(fused["position"], truth["position"])) < 0.06
    # The kinematic model is off by DH errors and bending: centimetres, not metres.
    assert 0.001 < np.linalg.norm(np.subtract(kin["position"], truth["position"])) < 0.15


def test_keys_arrive_at_their_configured_rates(running):
    _, probe, data, _, _ = running
    t0 = time.monotonic()
    time.sleep(3.0)
    for key, rate in (
        ("joints", 50),
        ("tcp/marker", 100),
        ("tcp/kinematic", 50),
        ("tcp/slam", 50),
        ("tcp/fused", 50),
        ("fusion", 10),
    ):
        # Rates hold in the loop's own time (loop_t_ns of the tick): the io process may batch
        # its sends, so arrival times jitter while the stream's own clock does not.
        stamps = np.array([m["loop_t_ns"] for m in probe.since(key, t0)])
        assert len(stamps) > 20, (key, len(stamps))
        assert np.all(np.diff(stamps) > 0), key
        measured = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
        assert 0.9 * rate <= measured <= 1.1 * rate, (key, measured)
        median_ms = float(np.median(np.diff(stamps))) / 1e6
        assert abs(median_ms - 1000 / rate) <= 1.5, (key, median_ms)
    health = probe.since("health", t0)
    assert 0.5 * 5 * 3 <= len(health) <= 1.5 * 5 * 3 + 2, len(health)


def test_liveliness_token_and_status_query(running):
    _, probe, data, _, _ = running
    tokens = [str(r.ok.key_expr) for r in probe.session.liveliness().get(f"{_root(data)}/alive", timeout=5) if r.ok]
    assert tokens == [f"{_root(data)}/alive"]
    ok, status = probe.query("cmd/status")
    assert ok and status["ok"] is True and status["key_root"] == _root(data)
    assert status["processes"]["core"]["alive"] and status["processes"]["core"]["pid"]


def test_commands_refuse_bad_input_with_a_message(running):
    _, probe, _, _, _ = running
    ok, reply = probe.query("cmd/positioning/goto", {"joints": [0.0, 0.1]})
    assert not ok and "6 finite values" in reply["error"]
    ok, reply = probe.query("cmd/positioning/goto", {"joints": [0, 0.3, -0.8, 0, 9.0, 0]})
    assert not ok and "outside the joint limits" in reply["error"]
    ok, reply = probe.query("cmd/mode", {"controller": "dance"})
    assert not ok and "'dance'" in reply["error"]


def test_config_reload_validates_before_applying(running, tmp_path):
    gw, probe, data, path, _ = running
    import yaml

    # a reload reads only from the running config's own directory (or commands.reload_dirs)
    outside = tmp_path / "elsewhere.yaml"
    outside.write_text(path.read_text())
    ok, reply = probe.query("cmd/config/reload", {"path": str(outside)})
    assert not ok and "outside the directories a reload may read" in reply["error"], reply
    tmp_path = path.parent
    bad = tmp_path / "bad.yaml"
    broken = yaml.safe_load(path.read_text())
    broken["sources"]["marker"]["timeout_ms"] = -5
    bad.write_text(yaml.safe_dump(broken))
    ok, reply = probe.query("cmd/config/reload", {"path": str(bad)})
    assert not ok and "sources.marker.timeout_ms" in reply["error"] and "running one is kept" in reply["error"]

    restart = yaml.safe_load(path.read_text())
    restart["loop"]["rate_hz"] = 500
    (tmp_path / "restart.yaml").write_text(yaml.safe_dump(restart))
    ok, reply = probe.query("cmd/config/reload", {"path": str(tmp_path / "restart.yaml")})
    assert not ok and "loop" in reply["error"]

    good = yaml.safe_load(path.read_text())
    good["sources"]["marker"]["timeout_ms"] = 150
    (tmp_path / "good.yaml").write_text(yaml.safe_dump(good))
    ok, reply = probe.query("cmd/config/reload", {"path": str(tmp_path / "good.yaml")})
    assert ok and reply["generation"] == 1
    probe.wait_for(lambda: (probe.latest("health") or {}).get("config_generation") == 1, 10, "generation 1")
    _wait_mode(probe, {"FUSED"}, 15)  # the reloaded pipeline's fusion initialises again (4 s)


def test_halt_path_zeroes_the_valves(running):
    """Drive the crane, then lose every visual source and the encoders: HALT and zero valves."""
    _, probe, data, _, _ = running
    _wait_mode(probe, {"FUSED"}, 15)
    goto_until_driving(probe, [0.3, 0.5, -0.6, 0.2, 0.4, 0.1])

    def driving():
        j = probe.latest("joints")
        return j if j["valves_enabled"] and any(abs(v) > 0.05 for v in j["valves"]) else None

    probe.wait_for(driving, 5, "valves driving towards the goto target")

    ok, reply = probe.query("sim/fault", {"stop_encoders": True, "stop_marker": True, "stop_camera": True})
    assert ok, reply
    t_fault = time.monotonic()
    _wait_mode(probe, {"HALT"}, 3)
    # Encoders time out after 50 ms, the marker after 100 ms and the camera after 200 ms.
    both = {"joint encoders invalid or stale", "no visual TCP source available"}
    probe.wait_for(lambda: set(probe.latest("health")["halt_reasons"]) == both, 3, f"halt reasons {both}")
    probe.wait_for(lambda: not probe.latest("sim/truth/joints")["valves_enabled"], 3, "valves disabled at the device")
    # At least 0.3 s of messages after the first 0.5 s (the waits above can end sooner than 0.5 s).
    time.sleep(max(0.3, t_fault + 0.8 - time.monotonic()))
    # Every joints message since the HALT has zero valves, and the device saw zero.
    after = [m for m in probe.since("joints", t_fault + 0.5)]
    assert after and all(m["valves"] == [0.0] * 6 and not m["valves_enabled"] for m in after)
    assert probe.latest("sim/truth/joints")["valves"] == [0.0] * 6

    ok, _ = probe.query("sim/fault", {"stop_encoders": False, "stop_marker": False, "stop_camera": False})
    assert ok
    _wait_mode(probe, {"FUSED"}, 10)  # both rejoin the fusion after N_min ticks
    # Recovery does not resume the motion by itself: the operator must command again.
    assert probe.latest("health")["controller"] == "idle"
    assert not probe.latest("joints")["valves_enabled"]


def test_losing_the_preferred_source_falls_back_then_halts(running):
    _, probe, _, _, _ = running
    _wait_mode(probe, {"FUSED"}, 15)
    try:
        probe.query("sim/fault", {"invalid_marker": True})
        _wait_mode(probe, {"SLAM_ONLY"}, 3)
        assert probe.latest("tcp/marker")["valid"] is False or probe.wait_for(
            lambda: probe.latest("tcp/marker")["valid"] is False, 2, "marker invalid"
        )
        probe.query("sim/fault", {"stop_camera": True})
        h = _wait_mode(probe, {"HALT"}, 3)
        assert h["halt_reasons"] == ["no visual TCP source available"]
    finally:
        probe.query("sim/fault", {"invalid_marker": False, "stop_camera": False})
    _wait_mode(probe, {"FUSED"}, 10)


def test_a_crashed_child_is_detected_halted_and_restarted(running):
    _, probe, _, _, _ = running
    _wait_mode(probe, {"FUSED"}, 15)
    ok, status = probe.query("cmd/status")
    camera_pid = status["processes"]["camera"]["pid"]
    probe.clear()
    os.kill(camera_pid, signal.SIGKILL)
    # the camera is one visual source: its death is a source loss, not a HALT
    h = _wait_mode(probe, {"MARKER_ONLY"}, 3)
    assert h["halt_reasons"] == []

    def restarted():
        h = probe.latest("health")
        return (
            h if h["processes"]["camera"]["restarts"] == 1 and h["processes"]["camera"]["pid"] != camera_pid else None
        )

    probe.wait_for(restarted, STARTUP_S, "camera restarted")
    _wait_mode(probe, {"FUSED"}, STARTUP_S)
    assert not pid_alive(camera_pid)
