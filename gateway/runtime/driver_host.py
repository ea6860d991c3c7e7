"""Runs a process's drivers: builds them from config, starts them, keeps their health.

Used by the io process and the camera process.  A driver whose ``start`` raises is not
fatal: it is FAULT in health, retried with backoff, and the pipeline acts on the missing
samples.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.base import Backoff, Driver, DriverContext, Health, HealthState
from drivers.registry import driver_class
from gateway.config import GatewayConfig, validate_driver_block
from gateway.ipc.links import JpegWriter, KinematicCameraPrediction, SimLink, SlotReader, SlotWriter, TargetWriter
from gateway.ipc.mailbox import SharedSegment, Slot
from gateway.ipc.records import MAX_COUNTERS, MAX_DRIVERS_PER_PROCESS

log = logging.getLogger("hdlr.drivers")
STARTUP_PATIENCE_S = 30.0  # a driver not up this long after start is an ERROR, not a start-up race
# Within this long of the start a failed start is the start-up race (the simulator's first
# truth, a camera warming up): INFO.  The stereo camera needed 2-3 tries on every start of
# the embedded simulation, and its second try was a WARNING an operator learnt to ignore.
STARTUP_RACE_S = 10.0

# Which mailbox each configured driver writes (sources) or reads (sinks).
MAILBOX_OF = {"encoders": "joints", "slam": "slam", "marker": "marker", "valves": "command"}
DRIVER_BLOCK_PATH = {"encoders": ("encoders", "driver"), "valves": ("valves", "driver")}


def make_driver(
    name: str,
    block: dict[str, Any],
    cfg: GatewayConfig,
    segment: SharedSegment,
    sim: SimLink | None,
    core_lost: Callable[[], bool] | None = None,
) -> Driver:
    """The driver of config block ``name`` with its context wired: its mailbox, and what
    its role needs (a valve sink: the command timeout and ``core_lost``; the eye-in-hand
    camera: the target mailbox and the kinematic camera prediction)."""
    dcfg, problems = validate_driver_block(
        DRIVER_BLOCK_PATH[name] if name in DRIVER_BLOCK_PATH else ("sources", name, "driver"), block
    )
    if dcfg is None:
        raise ValueError("; ".join(problems))
    cls = driver_class(block["type"])
    slot = segment.slot(MAILBOX_OF[name])
    is_camera = name == "slam"  # the eye-in-hand camera also sees the tool and OOI markers
    ctx = DriverContext(
        name=name,
        output=SlotWriter(slot) if cls.role == "source" else None,
        commands=SlotReader(slot) if cls.role == "sink" else None,
        logger=logging.getLogger(f"hdlr.driver.{name}"),
        joint_names=cfg.joint_names,
        prismatic=tuple(j.type.value == "prismatic" for j in cfg.kinematics.joints),
        command_timeout_ms=cfg.valves.command_timeout_ms if name == "valves" else None,
        core_lost=core_lost if name == "valves" else None,
        sim=sim,
        target=TargetWriter(segment.slot("target")) if is_camera else None,
        preview=JpegWriter(segment.slot("camera_jpeg")) if is_camera else None,
        predict_camera_pose=KinematicCameraPrediction(cfg, segment) if is_camera else None,
    )
    return cls(dcfg, ctx)


class DriverHost:
    def __init__(self, drivers: dict[str, Driver], health_slot: Slot) -> None:
        if len(drivers) > MAX_DRIVERS_PER_PROCESS:
            raise ValueError(f"at most {MAX_DRIVERS_PER_PROCESS} drivers per process")
        self.drivers = drivers
        self.health_slot = health_slot
        self.started: set[str] = set()
        self._retry_at: dict[str, float] = {}
        self._backoff = {name: Backoff(min_s=1.0, max_s=10.0) for name in drivers}
        self._failures: dict[str, int] = {}
        self._error_said: set[str] = set()
        self._created = time.monotonic()

    async def start_all(self) -> None:
        await asyncio.gather(*(self._start(name) for name in self.drivers))

    async def _start(self, name: str) -> None:
        drv = self.drivers[name]
        try:
            await drv.start()
            self.started.add(name)
            self._backoff[name].succeeded()
            if self._failures.pop(name, 0):
                log.info("driver %s started", name)
        except Exception as exc:  # a driver that cannot start is a health state, not a crash
            # The contract: a failed start leaves nothing running; stop() releases whatever
            # it did leave all the same, before the retry opens the device again.
            await self._stop_one(name)
            delay = self._backoff[name].failed()
            self._retry_at[name] = time.monotonic() + delay
            drv.set_health(HealthState.FAULT, f"start failed: {type(exc).__name__}: {exc}; retry in {delay:.1f} s")
            drv._health.errors += 1
            # Levels mean what they say: a device that is not up yet at start-up (the
            # simulator still starting, a camera warming up) is retried, and said at INFO
            # for STARTUP_RACE_S; one still failing after that is a WARNING; only a driver
            # down for STARTUP_PATIENCE_S is an ERROR, said once.
            failures = self._failures[name] = self._failures.get(name, 0) + 1
            waited = time.monotonic() - self._created
            if waited < STARTUP_RACE_S or (failures == 1 and waited < STARTUP_PATIENCE_S):
                level = logging.INFO
            elif waited < STARTUP_PATIENCE_S or name in self._error_said:
                level = logging.WARNING
            else:
                level = logging.ERROR
                self._error_said.add(name)
            log.log(level, "driver %s failed to start (attempt %d, retry in %.1f s): %s", name, failures, delay, exc)

    async def retry_failed(self) -> None:
        now = time.monotonic()
        for name in self.drivers:
            if name not in self.started and now >= self._retry_at.get(name, 0.0):
                await self._start(name)

    async def keep_retrying(self, stop: asyncio.Event, period_s: float = 0.05) -> None:
        """Retry failed drivers until ``stop``; run it as a task of its own: a start that
        waits seconds on its device must not pause the process's heartbeat."""
        while not stop.is_set():
            await self.retry_failed()
            await asyncio.sleep(period_s)

    def all_up(self) -> bool:
        return all(self.drivers[n].health().state in (HealthState.OK, HealthState.DEGRADED) for n in self.drivers)

    def write_health(self, now_ns: int) -> None:
        rec = self.health_slot.stage()
        rec["t_ns"] = now_ns
        rec["count"] = len(self.drivers)
        for i, (name, drv) in enumerate(self.drivers.items()):
            h = self._safe_health(drv)
            d = rec["drivers"][i]
            d["name"] = name.encode()[:32]
            d["state"] = int(h.state)
            d["last_sample_ns"] = h.last_sample_ns or 0
            d["errors"] = h.errors
            d["detail"] = h.detail.encode("utf-8", "replace")[:120]
            counters = list(h.counters.items())[:MAX_COUNTERS]
            d["n_counters"] = len(counters)
            for k, (key, value) in enumerate(counters):
                d["counters"][k]["name"] = str(key).encode()[:24]
                d["counters"][k]["value"] = int(value)
        self.health_slot.publish()

    @staticmethod
    def _safe_health(drv: Driver) -> Health:
        try:
            return drv.health()
        except Exception as exc:
            return Health(HealthState.FAULT, f"health() raised {type(exc).__name__}: {exc}")

    async def _stop_one(self, name: str) -> None:
        try:
            await asyncio.wait_for(self.drivers[name].stop(), timeout=2.0)
        except Exception as exc:
            log.error("driver %s did not stop cleanly: %s", name, exc)

    async def stop(self, names: list[str] | None = None) -> None:
        for name in names or list(self.drivers):
            await self._stop_one(name)
            self.started.discard(name)


def read_health_table(slot: Slot, now_ns: int) -> dict[str, dict[str, Any]]:
    """The drivers' health as another process wrote it; empty while no whole copy can be had
    (its writer is mid-write, or died mid-write and has not been restarted yet)."""
    out_rec = np.zeros(1, slot.dtype)
    if not slot.try_read(out_rec, retries=1000):
        return {}
    rec = out_rec[0]
    out: dict[str, dict[str, Any]] = {}
    for i in range(int(rec["count"])):
        d = rec["drivers"][i]
        last = int(d["last_sample_ns"])
        out[d["name"].decode()] = {
            "state": HealthState(int(d["state"])).name,
            "detail": d["detail"].decode("utf-8", "replace"),
            "last_sample_age_ms": round((now_ns - last) / 1e6, 3) if last else None,
            "errors": int(d["errors"]),
            "counters": {
                d["counters"][k]["name"].decode(): int(d["counters"][k]["value"])
                for k in range(min(int(d["n_counters"]), MAX_COUNTERS))
            },
        }
    return out
