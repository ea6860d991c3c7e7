"""The child side of ``valve_rig.DeviceProcess``: a simulated valve controller process.

Kept apart from ``valve_rig`` so that the spawn child imports only what a controller needs
(numpy, pymodbus or pyads, ``sim_drivers``), not the gateway.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

CHILD_IDLE_S = 30.0  # the child exits by itself when the pipe stays quiet this long


def device_main(kind: str, driver_block: dict, device_cfg: dict, port: int | None, with_plant: bool, conn: Any) -> None:
    import logging

    logging.basicConfig(level=logging.WARNING)
    plant = None
    plant_lock = threading.Lock()
    last = {"t": None}
    if with_plant:
        from sim_drivers.plant import Plant, default_hiab033_params

        plant = Plant(default_hiab033_params(), seed=0)

    def apply(t_ns: int, valves: np.ndarray, enabled: bool) -> None:
        if plant is None:
            return
        with plant_lock:
            if last["t"] is not None:
                dt = (t_ns - last["t"]) * 1e-9
                if dt > 0:
                    plant.step(min(dt, 0.02), valves if enabled else None, True)
            last["t"] = t_ns

    try:
        if kind == "modbus":
            from sim_drivers.modbus_valve_server import ModbusValveDevice

            dev: Any = ModbusValveDevice(driver_block, apply, port=port, config=device_cfg)
        else:
            from sim_drivers.ads_valve_device import AdsValveDevice

            dev = AdsValveDevice(driver_block, apply, port=48898 if port is None else port, config=device_cfg)
        dev.start()
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        conn.close()
        return
    conn.send(("ready", getattr(dev, "port", None)))
    deadline = time.monotonic() + 300.0
    try:
        while time.monotonic() < deadline and conn.poll(CHILD_IDLE_S):
            msg = conn.recv()
            op = msg[0]
            if op == "outputs":
                conn.send(dev.outputs())
            elif op == "fault":
                dev.set_fault(msg[1], msg[2])
                conn.send("ok")
            elif op == "plant":
                with plant_lock:
                    conn.send(None if plant is None else plant.q_link.copy())
            elif op == "stop":
                break
    except (EOFError, OSError):
        pass
    finally:
        dev.stop()
        try:
            conn.send("stopped")
        except (OSError, BrokenPipeError):
            pass
        conn.close()
