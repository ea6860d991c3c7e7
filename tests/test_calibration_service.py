"""Live calibration over Zenoh (gateway/calibration/service.py): the state machine fed with
fake telemetry and mailbox slots, one spawned solve, and one run on a real gateway."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
import yaml

from core.calibration.trajectory import CalibrationResult
from core.se3 import pose_from_transform, transform_inverse
from gateway.bus.commands import (
    CalibrationStartPayload,
    CalibrationStopPayload,
    CommandError,
    NoPayload,
    parse_payload,
)
from gateway.calibration.files import read_extrinsics
from gateway.calibration.service import CalibrationService, ProcessSolveJob, solve_recording
from gateway.config import default_config_path, load_config, parse_config
from gateway.ipc.records import POSE_SAMPLE, telemetry_dtype
from sim_drivers.calibration_data import CalibrationDataOptions, simulate_calibration_data


class FakeSlot:
    def __init__(self) -> None:
        self.rec = np.zeros(1, POSE_SAMPLE)
        self.rec[0]["quaternion"] = (1.0, 0.0, 0.0, 0.0)

    def publish(self, t_ns: int, T: np.ndarray, valid: bool = True) -> None:
        p, q = pose_from_transform(T)
        self.rec[0]["t_ns"], self.rec[0]["position"], self.rec[0]["quaternion"] = t_ns, p, q
        self.rec[0]["valid"] = valid
        self.rec[0]["count"] += 1

    def read(self) -> np.ndarray:
        return self.rec.copy()


class InlineJob:
    """Solves at once in this process (the state machine, not the worker, is under test)."""

    def __init__(self, args: tuple) -> None:
        self.args = args
        try:
            self.answer = ("ok", solve_recording(*args))
        except Exception as exc:
            self.answer = ("error", f"{type(exc).__name__}: {exc}")
        self.cancelled = False

    def poll(self):
        return self.answer

    def cancel(self) -> None:
        self.cancelled = True


PAYLOADS = {"start": CalibrationStartPayload, "stop": CalibrationStopPayload, "status": NoPayload, "apply": NoPayload}


def cmd(svc, name, payload):
    """A calibration command as a Zenoh client sends it: through its payload schema."""
    return getattr(svc, f"cmd_{name}")(parse_payload(PAYLOADS[name], json.dumps(payload)))


def _cfg(tmp_path, **calibration):
    data = yaml.safe_load(default_config_path().read_text())
    data["calibration"] = {"output_dir": str(tmp_path / "calibration"), **calibration}
    return parse_config(data)


def _service(tmp_path, job_factory=InlineJob, **calibration):
    applied = []

    def apply_config(new):
        applied.append(new)
        return {"generation": len(applied)}

    slots = {"slam": FakeSlot(), "marker": FakeSlot()}
    svc = CalibrationService(_cfg(tmp_path, **calibration), slots, apply_config, job_factory)
    return svc, slots, applied


def _records(t_ns: np.ndarray, T: np.ndarray, valid=True) -> np.ndarray:
    recs = np.zeros(len(t_ns), telemetry_dtype(6, 6))
    recs["t_ns"] = t_ns
    recs["kinematic"]["T"] = T
    recs["kinematic"]["valid"] = valid
    return recs


@pytest.fixture(scope="module")
def motion():
    cfg = load_config(default_config_path())
    opts = CalibrationDataOptions(
        poses=240,
        rate_hz=30.0,
        robot_rate_hz=1000.0,
        position_noise_m=0.002,
        orientation_noise_deg=0.1,
        outliers=0.0,
        time_offset_s=0.0,
        bending=False,
    )
    return simulate_calibration_data(
        cfg.kinematics.chain(), cfg.sim.plant, cfg.sim.T_base_vo.matrix(), cfg.sim.T_base_mocap.matrix(), opts
    )


def _feed(svc, slot, d, sensor="camera"):
    """The live pipeline in fast-forward: 1 kHz telemetry in batches of 5, the sensor's slot
    updated at its own stamps and polled after each batch."""
    t0 = svc._start_ns + 1_000_000
    robot_ns = t0 + np.round(d.t_robot * 1e9).astype(np.int64)
    sensor_ns = t0 + np.round(d.t_sensor * 1e9).astype(np.int64)
    T_sensor = d.T_vo_cam if sensor == "camera" else d.T_mocap_rb
    j = 0
    for i in range(0, len(robot_ns), 5):
        svc.on_telemetry(_records(robot_ns[i : i + 5], d.T_base_tcp[i : i + 5]))
        while j < len(sensor_ns) and sensor_ns[j] <= robot_ns[min(i + 4, len(robot_ns) - 1)]:
            slot.publish(int(sensor_ns[j]), T_sensor[j])
            j += 1
            svc.poll(int(robot_ns[i]))
        svc.poll(int(robot_ns[i]))
    return robot_ns, sensor_ns


def test_refusals_name_the_problem(tmp_path):
    svc, _, _ = _service(tmp_path)
    with pytest.raises(CommandError, match="no calibration is recording"):
        cmd(svc, "stop", {})
    with pytest.raises(CommandError, match="no calibration result"):
        cmd(svc, "apply", {})
    with pytest.raises(CommandError, match="source"):
        cmd(svc, "start", {"source": "lidar"})
    with pytest.raises(CommandError, match="max_duration_s"):
        cmd(svc, "start", {"source": "slam", "max_duration_s": -1})
    assert cmd(svc, "start", {"source": "slam"})["state"] == "recording"
    with pytest.raises(CommandError, match="already recording"):
        cmd(svc, "start", {"source": "marker"})
    with pytest.raises(CommandError, match="method"):
        cmd(svc, "stop", {"method": "magic"})
    with pytest.raises(CommandError, match="too few poses.*0 kinematic and 0 slam"):
        cmd(svc, "stop", {})
    assert cmd(svc, "status", {})["state"] == "recording"  # the recording goes on


def test_recording_subsamples_the_robot_and_takes_each_sensor_sample_once(tmp_path):
    svc, slots, _ = _service(tmp_path, robot_rate_hz=100.0)
    slots["marker"].publish(time.monotonic_ns() - 10_000_000, np.eye(4))  # before the start: ignored
    cmd(svc, "start", {"source": "marker"})
    t0 = svc._start_ns
    t = t0 + np.arange(1000) * 1_000_000  # 1 s at 1 kHz
    valid = np.ones(1000, bool)
    valid[500:520] = False
    svc.on_telemetry(_records(t, np.tile(np.eye(4), (1000, 1, 1)), valid))
    for k in range(20):
        slots["marker"].publish(int(t0 + k * 8_000_000), np.eye(4), valid=(k != 7))
        svc.poll(int(t0))
        svc.poll(int(t0))  # the same count twice: taken once
    status = cmd(svc, "status", {})
    assert status["poses"] == {"kinematic": 98, "sensor": 19}
    kept_ms = (np.asarray(svc.robot_t) - t0) // 1_000_000  # 100 Hz, resumed after the invalid gap
    np.testing.assert_array_equal(kept_ms, np.r_[np.arange(0, 500, 10), np.arange(520, 1000, 10)])
    assert status["duration_s"] == pytest.approx(0.99, abs=0.011)


def test_a_recording_ends_at_its_max_duration(tmp_path):
    svc, slots, _ = _service(tmp_path)
    cmd(svc, "start", {"source": "slam", "max_duration_s": 0.5})
    t0 = svc._start_ns
    svc.on_telemetry(_records(t0 + np.arange(200) * 5_000_000, np.tile(np.eye(4), (200, 1, 1))))
    assert svc.state == "recorded"
    n = len(svc.robot_t)
    svc.on_telemetry(_records(t0 + 2_000_000_000 + np.arange(10) * 5_000_000, np.tile(np.eye(4), (10, 1, 1))))
    assert len(svc.robot_t) == n


def test_stop_solves_and_apply_writes_and_hands_over_the_config(tmp_path, motion):
    svc, slots, applied = _service(tmp_path)
    cmd(svc, "start", {"source": "slam"})
    _feed(svc, slots["slam"], motion)
    answer = cmd(svc, "stop", {"method": "robust", "estimate_delay": True})
    assert answer["state"] == "solving"
    status = cmd(svc, "status", {})
    assert status["state"] == "done", status
    res = status["result"]
    assert res["residuals"]["position_rmse_m"] < 0.01
    assert abs(res["time_offset_s"]) < 0.005
    X_true = np.asarray(motion.truth["T_tcp_cam"])
    assert np.linalg.norm(np.asarray(res["T_tcp_sensor"]["position"]) - X_true[:3, 3]) < 0.01
    # a later stop answers with the same result
    assert cmd(svc, "stop", {})["result"] == res

    out = cmd(svc, "apply", {})
    assert out["state"] == "applied" and out["generation"] == 1
    path = tmp_path / "calibration" / out["file"].rsplit("/", 1)[1]
    assert path.exists() and out["file"] == str(path)
    doc = read_extrinsics(path)
    assert doc["kind"] == "eye-in-hand"
    new = applied[0]
    ext = new.sources["slam"].extrinsics
    np.testing.assert_allclose(ext.T_tcp_sensor.matrix(), doc["T_tcp_sensor"], atol=1e-9)
    np.testing.assert_allclose(ext.T_base_world.matrix(), doc["T_base_world"], atol=1e-9)
    assert ext.epsilon_calib == pytest.approx(doc["epsilon_calib"])
    Z = ext.T_base_world.matrix() @ transform_inverse(np.asarray(motion.truth["T_base_vo"]))
    assert np.linalg.norm(Z[:3, 3]) < 0.01
    # the marker source is untouched
    assert new.sources["marker"].extrinsics.model_dump() == _cfg(tmp_path).sources["marker"].extrinsics.model_dump()


def test_a_failed_solve_is_reported_and_cannot_be_applied(tmp_path):
    svc, slots, _ = _service(tmp_path)
    cmd(svc, "start", {"source": "marker"})
    t0 = svc._start_ns
    n = 120
    t = t0 + np.arange(n) * 10_000_000
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.linspace(0, 1, n)  # translation only: degenerate
    svc.on_telemetry(_records(t, T))
    for k in range(n):
        slots["marker"].publish(int(t[k]), T[k])
        svc.poll(int(t[k]))
    cmd(svc, "stop", {"method": "lsq", "estimate_delay": False})
    status = cmd(svc, "status", {})
    assert status["state"] == "failed" and "rotation" in status["error"]
    with pytest.raises(CommandError, match="no calibration result.*rotation"):
        cmd(svc, "apply", {})
    assert cmd(svc, "start", {"source": "marker"})["state"] == "recording"  # a new try is allowed


def test_the_spawned_worker_answers_and_can_be_cancelled(motion):
    robot_t, sensor_t = motion.t_robot[::10], motion.t_sensor
    job = ProcessSolveJob(("lsq", robot_t, motion.T_base_tcp[::10], sensor_t, motion.T_mocap_rb, False, np.eye(4)))
    deadline = time.monotonic() + 60
    while (answer := job.poll()) is None:
        assert time.monotonic() < deadline, "the worker did not answer within 60 s"
        time.sleep(0.05)
    kind, result = answer
    assert kind == "ok", result
    assert isinstance(result, CalibrationResult) and result.method == "lsq"
    assert not job.process.is_alive()
    assert not os.path.exists(job._dir)  # the recording's file is removed
    # the same answer as solving here (lsq fits positions with a zero lever arm, so the frame
    # is off by about the rigid body's 0.1 m offset: what is tested is the worker's transport)
    here = solve_recording("lsq", robot_t, motion.T_base_tcp[::10], sensor_t, motion.T_mocap_rb, False)
    np.testing.assert_allclose(result.T_base_world, here.T_base_world, atol=1e-12)
    np.testing.assert_allclose(result.residual_position_m, here.residual_position_m, atol=1e-12)
    slow = ProcessSolveJob(("robust", robot_t, motion.T_base_tcp[::10], sensor_t, motion.T_mocap_rb, True, np.eye(4)))
    slow.cancel()
    assert not slow.process.is_alive() and not os.path.exists(slow._dir)


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_live_calibration_on_a_running_gateway(tmp_path):
    from harness import GatewayProcess, Probe, make_config

    out_dir = tmp_path / "calibration"
    path, data = make_config(tmp_path, lambda d: d.update({"calibration": {"output_dir": str(out_dir)}}))
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(data["zenoh"]["listen"][0], f"hdlr/{data['machine']}/{data['boom']}")
        probe.wait_for(
            lambda: (h := probe.latest("health")) and h["mode"] in {"MARKER_ONLY", "FUSED"},
            60.0,
            f"the gateway up (last health: {probe.latest('health')})",
        )
        generation = probe.latest("health")["config_generation"]
        ok, msg = probe.query("cmd/calibration/apply", {})
        assert not ok and "no calibration result" in msg["error"]
        ok, msg = probe.query("cmd/calibration/start", {"source": "marker"})
        assert ok and msg["state"] == "recording", msg
        ok, msg = probe.query("cmd/calibration/start", {"source": "marker"})
        assert not ok and "already recording" in msg["error"]
        time.sleep(8.0)
        ok, msg = probe.query("cmd/calibration/stop", {"method": "robust", "estimate_delay": True}, timeout=15.0)
        assert ok and msg["state"] == "solving", msg
        assert msg["poses"]["kinematic"] > 300 and msg["poses"]["sensor"] > 300, msg
        # io keeps publishing health while the worker solves
        before = probe.count("health")
        replies: list[dict] = []

        def finished():
            time.sleep(0.2)  # a poll, within the command table's rate limit
            replies.append(probe.query("cmd/calibration/status", timeout=15.0)[1])
            return replies[-1].get("state") in ("done", "failed") and replies[-1]

        status = probe.wait_for(finished, 60.0, "the calibration result")
        # nothing but the rate limiter may refuse a status poll
        refused = [r for r in replies if "state" not in r]
        assert all(r["error"].startswith("rate limited") for r in refused), refused
        assert status["state"] == "done", status
        assert probe.count("health") > before
        # the kinematic TCP is the nominal chain and the plant has DH errors and bending: the
        # residuals are centimetres, not the tracker's 0.5 mm
        print("live calibration:", status)
        assert status["result"]["residuals"]["position_rmse_m"] < 0.1, status
        ok, msg = probe.query("cmd/calibration/apply", {}, timeout=15.0)
        assert ok, msg
        assert msg["generation"] == generation + 1
        assert (out_dir / msg["file"].rsplit("/", 1)[1]).exists()
        read_extrinsics(msg["file"])
        probe.wait_for(
            lambda: probe.latest("health")["config_generation"] == generation + 1,
            10.0,
            "health's config_generation to increase",
        )
        probe.wait_for(
            lambda: probe.latest("health")["mode"] in {"MARKER_ONLY", "FUSED"},
            20.0,
            "the gateway up again after the new extrinsics",
        )
    finally:
        if probe is not None:
            probe.close()
        gw.close()
