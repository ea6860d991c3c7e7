"""The camera process (docs/architecture.md "Processes" 3): the eye-in-hand source.

Capture, rectification, visual odometry and marker detection are heavy OpenCV work; they
run here so they never hold the io process's event loop or the core loop.  This process
runs the ``sources.slam`` driver, writes its health and a heartbeat.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import time

from gateway.config import parse_config
from gateway.ipc.links import SimLink
from gateway.ipc.mailbox import SharedSegment
from gateway.ipc.records import layout_for
from gateway.runtime.driver_host import DriverHost, make_driver


def camera_main(config_json: str, segment_name: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from gateway.runtime.lifeline import ParentWatch, die_with_parent

    die_with_parent(signal.SIGTERM)
    parent = ParentWatch()
    cfg = parse_config(json.loads(config_json), "<camera>")
    logging.basicConfig(level=cfg.log_level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    segment = SharedSegment(layout_for(cfg), segment_name)
    sim = SimLink(cfg.sim.shm_name, len(cfg.kinematics.joints)) if cfg.sim is not None else None
    drivers = {}
    if "slam" in cfg.sources:
        drivers["slam"] = make_driver("slam", cfg.sources["slam"].driver, cfg, segment, sim)
    host = DriverHost(drivers, segment.slot("camera_health"))
    status = segment.slot("camera_status")
    supervisor = segment.slot("supervisor")
    stop = asyncio.Event()

    async def beat() -> None:
        # Its own task: a camera that takes seconds to open (a scene to build, a vocabulary
        # to load), at start or on a retry, must not look like a hung process meanwhile.
        heartbeat = 0
        while not stop.is_set():
            heartbeat += 1
            now = time.monotonic_ns()
            status.write(
                heartbeat=heartbeat,
                t_ns=now,
                pid=os.getpid(),
                ready=host.all_up(),
                output_path_ok=True,
                valves_safe=True,
            )
            host.write_health(now)
            if supervisor.read()[0]["shutdown"] or parent.orphaned():
                stop.set()
            await asyncio.sleep(0.01)

    async def main() -> None:
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        beating = asyncio.create_task(beat())
        try:
            await host.start_all()
            await host.keep_retrying(stop)
        finally:
            stop.set()
            await beating
            await host.stop()
            if sim is not None:
                sim.close()

    asyncio.run(main())
    segment.close()
