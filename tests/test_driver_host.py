"""The health table between processes: what a driver reports arrives whole on the other side."""

from __future__ import annotations

import time

import numpy as np

from drivers.base import Driver, HealthState
from gateway.driver_host import DriverHost, read_health_table
from gateway.mailbox import SegmentLayout, SharedSegment
from gateway.records import HEALTH_TABLE, MAX_COUNTERS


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
