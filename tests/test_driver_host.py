"""The health table between processes: what a driver reports arrives whole on the other side."""

from __future__ import annotations

import time

import numpy as np

from drivers.base import Driver, HealthState
from gateway.ipc.mailbox import SegmentLayout, SharedSegment
from gateway.ipc.records import HEALTH_TABLE, MAX_COUNTERS
from gateway.runtime.driver_host import DriverHost, read_health_table


class _Counting(Driver):
    async def start(self) -> None:
        pass

    async def stop(self) -> None:
        pass


def _host(tmp_name: str, drivers: dict) -> tuple[SharedSegment, DriverHost]:
    layout = SegmentLayout()
    layout.add_slot("health", HEALTH_TABLE)
    seg = SharedSegment(layout, tmp_name, create=True)
    return seg, DriverHost(drivers, seg.slot("health"))


def test_counters_detail_and_age_cross_the_table():
    from drivers.base import DriverConfig, DriverContext

    drv = _Counting(DriverConfig(type="x"), DriverContext(name="slam"))
    now = time.monotonic_ns()
    drv.set_health(HealthState.DEGRADED, "tracking lost", last_sample_ns=now - 5_000_000)
    drv.health().counters.update(frames=120, tracked=100, lost=20)
    seg, host = _host(f"hdlr-test-health-{time.monotonic_ns()}", {"slam": drv})
    try:
        host.write_health(now)
        table = read_health_table(seg.slot("health"), now)
        d = table["slam"]
        assert d["state"] == "DEGRADED" and d["detail"] == "tracking lost"
        assert d["counters"] == {"frames": 120, "tracked": 100, "lost": 20}
        assert 4.9 < d["last_sample_age_ms"] < 5.1
    finally:
        seg.close()
        seg.unlink()


def test_only_the_first_counters_travel():
    from drivers.base import DriverConfig, DriverContext

    drv = _Counting(DriverConfig(type="x"), DriverContext(name="io"))
    drv.set_health(HealthState.OK, "")
    drv.health().counters.update({f"c{i}": i for i in range(MAX_COUNTERS + 3)})
    seg, host = _host(f"hdlr-test-health-{time.monotonic_ns()}", {"io": drv})
    try:
        host.write_health(time.monotonic_ns())
        counters = read_health_table(seg.slot("health"), time.monotonic_ns())["io"]["counters"]
        assert list(counters) == [f"c{i}" for i in range(MAX_COUNTERS)]
        assert np.array_equal(list(counters.values()), np.arange(MAX_COUNTERS))
    finally:
        seg.close()
        seg.unlink()


def test_kinematic_camera_prediction_follows_the_joints_and_a_reloaded_calibration():
    import json

    from gateway.config import default_config_path, load_config
    from gateway.ipc.links import KinematicCameraPrediction, SlotWriter
    from gateway.ipc.records import layout_for

    cfg = load_config(default_config_path())
    seg = SharedSegment(layout_for(cfg), f"hdlr-test-predict-{time.monotonic_ns()}", create=True)
    try:
        predict = KinematicCameraPrediction(cfg, seg)
        q = np.array([0.1, 0.3, -0.7, 0.05, 0.4, -0.2])
        now = time.monotonic_ns()
        assert predict(now) is None  # no joint sample yet
        SlotWriter(seg.slot("joints")).write(now, np.ones(6, bool), positions=q, velocities=np.zeros(6), count=1)
        ext = cfg.sources["slam"].extrinsics
        expected = (
            np.linalg.inv(ext.T_base_world.matrix()) @ cfg.kinematics.chain().forward(q) @ ext.T_tcp_sensor.matrix()
        )
        assert np.allclose(predict(now), expected)
        assert predict(now + 1_000_000_000) is None  # the joints are too old for that frame
        # an applied calibration moves the vo frame: the next prediction uses it
        data = cfg.model_dump(mode="json")
        data["sources"]["slam"]["extrinsics"]["T_base_world"]["position"] = [4.0, 0.0, 1.0]
        blob = json.dumps(data).encode()
        rec = seg.slot("config_blob").begin()
        rec["generation"], rec["length"] = 1, len(blob)
        rec["data"][: len(blob)] = np.frombuffer(blob, np.uint8)
        seg.slot("config_blob").commit()
        moved = predict(now)
        assert predict.generation == 1 and not np.allclose(moved, expected)
        T_base_world = cfg.kinematics.chain().forward(q) @ ext.T_tcp_sensor.matrix() @ np.linalg.inv(moved)
        assert np.allclose(T_base_world[:3, 3], [4.0, 0.0, 1.0])
    finally:
        seg.close()
        seg.unlink()


class _NotUpYet(Driver):
    async def start(self) -> None:
        raise ConnectionRefusedError("simulation not running (no truth published yet)")

    async def stop(self) -> None:
        pass


def test_a_failed_start_is_info_during_the_start_up_race_then_warning_then_one_error(caplog, monkeypatch):
    import asyncio
    import logging

    from drivers.base import DriverConfig, DriverContext
    from gateway.runtime import driver_host

    clock = [1000.0]
    monkeypatch.setattr(driver_host.time, "monotonic", lambda: clock[0])
    drv = _NotUpYet(DriverConfig(type="x"), DriverContext(name="slam"))
    seg, host = _host(f"hdlr-test-health-{time.monotonic_ns()}", {"slam": drv})
    caplog.set_level(logging.INFO, logger="hdlr.drivers")
    levels = []
    try:
        for at in (0.0, 2.0, 6.0, 12.0, 20.0, 31.0, 45.0):
            clock[0] = 1000.0 + at
            caplog.clear()
            asyncio.run(host._start("slam"))
            (record,) = [r for r in caplog.records if "failed to start" in r.getMessage()]
            levels.append(record.levelname)
        assert "simulation not running" in record.getMessage()
    finally:
        seg.close()
        seg.unlink()
    assert levels == ["INFO", "INFO", "INFO", "WARNING", "WARNING", "ERROR", "WARNING"]
    assert drv.health().state == HealthState.FAULT
