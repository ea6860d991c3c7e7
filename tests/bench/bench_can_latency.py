"""Benchmark: encoder sample latency from the simulated node to the joints mailbox.

Six CiA 406 nodes (``sim_drivers.can_devices`` in a spawned child: hub + nodes) send TPDOs
by a 1 ms event timer; the ``canopen_encoders`` driver in this process (python-can's
``socketcand`` client + canopen) writes a real shared-memory mailbox.  The true joint
value is a ramp of the system-wide monotonic clock, 1 count per µs (linear encoder,
1e6 counts/m, 1 m/s), so each position value says when the node sampled it; the latency
of a write is the time of the write minus the sample time of the newest value in it.

Baseline, measured in the same run on the same nodes after the driver stopped: a bare
python-can socketcand client whose receive thread decodes the same PDOs (no canopen,
no mailbox) -- what the transport alone costs.

Prints figures, asserts nothing.  Run:
    .venv/bin/python tests/bench/bench_can_latency.py [--seconds 5] [--nodes 6] [--event-timer-ms 1]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import struct
import sys
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ (can_sim_helper)
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository

from can_sim_helper import CanSimProcess  # noqa: E402

from drivers.base import DriverContext  # noqa: E402
from drivers.canopen_encoders import CanopenEncoders  # noqa: E402
from gateway.ipc.links import SlotWriter  # noqa: E402
from gateway.ipc.mailbox import SegmentLayout, SharedSegment  # noqa: E402
from gateway.ipc.records import joints_dtype  # noqa: E402

SCALING = {"counts_per_metre": 1e6, "wrap": "none"}  # 1 count = 1 µm = 1 µs of the 1 m/s ramp


class TimedWriter:
    """The real mailbox writer, plus the time each write finished and the newest value in it."""

    def __init__(self, slot, capacity: int) -> None:
        self.inner = SlotWriter(slot)
        self.t_write = np.zeros(capacity, np.int64)
        self.newest = np.zeros(capacity)
        self.n = 0

    def write(self, t_ns: int, valid, **fields) -> None:
        self.inner.write(t_ns, valid, **fields)
        i = self.n
        if i < len(self.t_write):
            self.t_write[i] = time.monotonic_ns()
            pos = fields["positions"]
            self.newest[i] = pos.max() if valid.all() else (pos[valid].max() if valid.any() else np.nan)
            self.n = i + 1


def stats_us(lat_ns: np.ndarray) -> str:
    us = lat_ns / 1e3
    p = np.percentile(us, [50, 90, 99, 99.9])
    return (
        f"p50 {p[0]:7.0f}  p90 {p[1]:7.0f}  p99 {p[2]:7.0f}  p99.9 {p[3]:7.0f}  max {us.max():7.0f} us  (n={len(us)})"
    )


def pdos_sent(sim: CanSimProcess) -> int:
    return sum(n["pdos"] for n in sim.status()["nodes"].values())


async def run_driver(
    sim: CanSimProcess, n_nodes: int, names: list[str], event_ms: int, seconds: float, t0_ns: int, warmup_s: float
) -> tuple[np.ndarray, dict, float]:
    port = sim.port
    layout = SegmentLayout()
    layout.add_slot("joints", joints_dtype(n_nodes))
    seg = SharedSegment(layout, create=True)
    writer = TimedWriter(seg.slot("joints"), int((seconds + warmup_s + 2) * n_nodes * 1000 / event_ms * 1.5))
    cfg = CanopenEncoders.Config.model_validate(
        {
            "type": "canopen_encoders",
            "bus": {"interface": "socketcand", "port": port},
            "nodes": [{"joint": j, "node_id": i + 1} | SCALING for i, j in enumerate(names)],
            "tpdo": {"event_timer_ms": event_ms, "speed": "off"},
            "heartbeat_ms": 100,
            "pdo_timeout_ms": 50,
        }
    )
    drv = CanopenEncoders(cfg, DriverContext(name="encoders", output=writer, joint_names=tuple(names)))
    try:
        await drv.start()
        await asyncio.sleep(warmup_s)
        i0, c0, w0, s0 = writer.n, time.process_time(), time.monotonic(), pdos_sent(sim)
        await asyncio.sleep(seconds)
        i1, cpu, s1 = writer.n, (time.process_time() - c0) / (time.monotonic() - w0), pdos_sent(sim)
        health = drv.health()
    finally:
        await drv.stop()
        seg.close()
        seg.unlink()
    t_sample = t0_ns + writer.newest[i0:i1] * 1e9  # metres of the 1 m/s ramp -> ns after t0
    lat = writer.t_write[i0:i1] - t_sample
    return (
        lat[np.isfinite(lat)],
        {
            "writes": i1 - i0,
            "sent": s1 - s0,
            "state": health.state.name,
            "detail": health.detail,
            "counters": health.counters,
        },
        cpu,
    )


def run_baseline(sim: CanSimProcess, n_nodes: int, seconds: float, t0_ns: int) -> tuple[np.ndarray, float, int]:
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=sim.port, tcp_tune=True)
    times = np.zeros(int(seconds * n_nodes * 1000 * 2), np.int64)
    values = np.zeros(len(times))
    n = [0]
    cobs = {0x180 + k + 1 for k in range(n_nodes)}
    unpack = struct.Struct("<L").unpack_from

    def on_message(msg: can.Message) -> None:
        if msg.arbitration_id in cobs and len(msg.data) >= 4 and n[0] < len(times):
            times[n[0]] = time.monotonic_ns()
            values[n[0]] = unpack(msg.data)[0]
            n[0] += 1

    notifier = can.Notifier(bus, [on_message], timeout=0.1)
    time.sleep(0.5)
    i0, c0, w0, s0 = n[0], time.process_time(), time.monotonic(), pdos_sent(sim)
    time.sleep(seconds)
    i1, cpu, s1 = n[0], (time.process_time() - c0) / (time.monotonic() - w0), pdos_sent(sim)
    notifier.stop()
    bus.shutdown()
    lat = times[i0:i1] - (t0_ns + values[i0:i1] * 1e3)  # counts are µs after t0
    return lat, cpu, s1 - s0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--nodes", type=int, default=6)
    ap.add_argument("--event-timer-ms", type=int, default=1)
    args = ap.parse_args()
    names = [f"j{k + 1}" for k in range(args.nodes)]
    t0_ns = time.monotonic_ns()
    spec = {"kind": "ramp", "t0_s": t0_ns / 1e9, "rate": 1.0, "n": args.nodes}
    sim = CanSimProcess(
        {"port": 0, "nodes": [{"joint": j, "node_id": i + 1, "speed": False} | SCALING for i, j in enumerate(names)]},
        names,
        spec,
    ).start()
    try:
        lat_drv, info, cpu_drv = asyncio.run(
            run_driver(sim, args.nodes, names, args.event_timer_ms, args.seconds, t0_ns, warmup_s=1.0)
        )
        lat_base, cpu_base, sent_base = run_baseline(sim, args.nodes, args.seconds, t0_ns)
        hub = sim.status()["hub"]
    finally:
        sim.stop()
    expected = args.nodes * 1000 / args.event_timer_ms
    print(
        f"python {platform.python_version()}, python-can {can.__version__}, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; {args.nodes} nodes x "
        f"{1000 / args.event_timer_ms:.0f} Hz event timer over socketcand 127.0.0.1, {args.seconds:.0f} s each"
    )
    print(f"baseline: python-can socketcand client, decode only   {stats_us(lat_base)}")
    print(
        f"          received {len(lat_base) / args.seconds:7.0f} PDO/s; the nodes sent {sent_base / args.seconds:.0f}"
        f" PDO/s ({expected:.0f} nominal); receiving process CPU {100 * cpu_base:.0f} %"
    )
    print(f"driver:   node sample -> joints mailbox write        {stats_us(lat_drv)}")
    print(
        f"          {info['writes'] / args.seconds:7.0f} writes/s (one per PDO); the nodes sent "
        f"{info['sent'] / args.seconds:.0f} PDO/s; driver process CPU "
        f"{100 * cpu_drv:.0f} %; health {info['state']}: {info['detail']}"
    )
    c = info["counters"]
    print(
        f"          counters: pdo_timeouts {c.get('pdo_timeouts')}, late_frames {c.get('late_frames')}, "
        f"bad_frames {c.get('bad_frames')}; hub: {hub['frames']} frames, {hub['overruns']} overruns"
    )
    print(
        "driver overhead over the baseline: "
        f"p50 {np.percentile(lat_drv, 50) / 1e3 - np.percentile(lat_base, 50) / 1e3:+.0f} us, "
        f"p99 {np.percentile(lat_drv, 99) / 1e3 - np.percentile(lat_base, 99) / 1e3:+.0f} us"
    )


if __name__ == "__main__":
    main()
