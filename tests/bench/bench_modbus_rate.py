"""Benchmark: achieved Modbus write rate of the ``modbus_valves`` sink (cycles/s).

The simulated valve controller (``sim_drivers.modbus_valve_server``) runs in a spawn child
on 127.0.0.1, as in the tests.  Measured in the same run:

* baseline -- a bare pymodbus ``AsyncModbusTcpClient`` loop doing what one sink cycle does
  (one "write multiple registers" of heartbeat, enable and 6 set-points, one status read),
  back to back as fast as it goes; its round-trip times per cycle, p50/p99;
* the sink at each requested ``rate_hz``: cycles/s achieved (driver counter and what the
  controller accepted), with a fresh command from a core thread.

Prints figures, asserts nothing.  Run:
    .venv/bin/python tests/bench/bench_modbus_rate.py [--seconds 3] [--rates 100,200,500,1000]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # tests/: valve_rig


def block(port: int, rate_hz: float) -> dict:
    return {
        "type": "modbus_valves",
        "host": "127.0.0.1",
        "port": port,
        "rate_hz": rate_hz,
        "request_timeout_ms": 50,
        "channels": [{"address": 2 + i} for i in range(6)],
    }


async def baseline(port: int, seconds: float) -> tuple[float, list[float]]:
    from pymodbus.client import AsyncModbusTcpClient

    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0, reconnect_delay=0)
    await client.connect()
    rtt: list[float] = []
    n, hb = 0, 0
    t0 = time.perf_counter()
    try:
        while time.perf_counter() - t0 < seconds and n < 1_000_000:
            hb = (hb + 1) & 0xFFFF
            t = time.perf_counter()
            await client.write_registers(0, [hb, 1, 100, 200, 300, 400, 500, 600], device_id=1)
            await client.read_holding_registers(16, count=3, device_id=1)
            rtt.append(time.perf_counter() - t)
            n += 1
    finally:
        client.close()
    return n / (time.perf_counter() - t0), rtt


async def sink_rate(port: int, rate_hz: float, seconds: float, device) -> tuple[float, float, int]:
    import numpy as np
    from valve_rig import FakeCore

    from drivers.modbus_valves import ModbusValves, ModbusValvesConfig

    core = FakeCore()
    core.command(np.full(6, 0.3), enabled=True)
    core.start()
    drv = ModbusValves(ModbusValvesConfig.model_validate(block(port, rate_hz)), core.ctx())
    try:
        await drv.start()
        await asyncio.sleep(0.3)  # connected, re-armed, driving
        w0, d0, t0 = drv.counters["writes"], (await device.aoutputs()).writes, time.perf_counter()
        await asyncio.sleep(seconds)
        dt = time.perf_counter() - t0
        w1, d1 = drv.counters["writes"], (await device.aoutputs()).writes
        errors = drv.counters["link_errors"] + drv.counters["rejected"]
        return (w1 - w0) / dt, (d1 - d0) / dt, errors
    finally:
        await drv.stop()
        await core.stop()
        core.close()


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q / 100.0 * len(s)))] if s else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rates", default="100,200,500,1000")
    args = ap.parse_args()
    rates = [float(r) for r in args.rates.split(",") if r]

    import pymodbus
    from valve_rig import DeviceProcess

    print(
        f"python {platform.python_version()}, pymodbus {pymodbus.__version__}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    with DeviceProcess("modbus", block(1502, 200), {"watchdog_timeout_ms": 100}, port=0) as device:
        rate, rtt = asyncio.run(baseline(device.port, args.seconds))
        print(
            f"baseline: bare pymodbus client, write 8 + read 3 registers back to back: {rate:8.0f} cycles/s, "
            f"round trip p50 {pct(rtt, 50) * 1e3:.2f} ms, p99 {pct(rtt, 99) * 1e3:.2f} ms, "
            f"max {max(rtt) * 1e3:.2f} ms ({len(rtt)} cycles)"
        )
        for r in rates:
            achieved, accepted, errors = asyncio.run(sink_rate(device.port, r, args.seconds, device))
            print(
                f"modbus_valves rate_hz {r:6.0f}: {achieved:8.1f} cycles/s written, "
                f"{accepted:8.1f} writes/s accepted by the controller, {errors} errors"
            )


if __name__ == "__main__":
    main()
