"""Simulated Modbus TCP valve controller: a pymodbus server on 127.0.0.1.

It holds the register map of ``drivers.modbus_valves`` (the same ``ModbusValvesConfig``
describes both sides) and behaves like a valve amplifier with a comms watchdog:

* set-points (int16, ``full_scale`` = 100 %), enable word and heartbeat are writable; the
  status registers are read-only (a write to them is "illegal data address");
* outputs are live only while the enable word equals ``enable_value`` and the heartbeat
  register has changed within ``watchdog_timeout_ms``; otherwise they are zero.  A watchdog
  trip is latched (``latch_after_watchdog``): outputs stay zero until a write with the
  enable cleared and a fresh heartbeat re-arms the controller;
* status registers at ``status.address``: [status word, watchdog trips (mod 2^16), last
  heartbeat, actual output per channel in counts...]; status word bit 0 outputs live,
  bit 1 watchdog tripped (latched), bit 2 controller fault.

It feeds the plant through ``apply(t_ns, valves, enabled)`` -- valve fractions in
[-1, 1] per channel -- at ``apply_rate_hz`` and after every accepted write, from its own
thread, so the caller's loop (the sim process's plant loop) is never blocked by Modbus.
The controller's logic (watchdog, latch, outputs, status words) is
``sim_drivers.valve_controller.ValveController``; this module is its Modbus adapter.

Fault injection (``set_fault(name, on)``):

* ``drop_connection`` -- every client connection is closed and nothing listens until the
  fault clears (connection refused);
* ``stop_answering`` -- requests are read and dropped: no response, nothing applied;
* ``answer_late`` -- every request is served ``late_answer_ms`` (default 80) after it
  arrives: applied, and answered, late (a device or network hiccup);
* ``reject_writes`` -- every write is answered with Modbus exception
  ``reject_exception_code`` (default 4, server device failure) and not applied; reads
  still answer;
* ``controller_fault`` -- the controller reports a fault (status bit 2) and holds its
  outputs at zero; reads and writes still answer.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import Any

from pydantic import Field

from drivers.modbus_valves import ModbusValvesConfig
from sim_drivers.valve_controller import (
    FAULTS,
    STATUS_ENABLED,
    STATUS_FAULT,
    STATUS_FIXED_WORDS,
    STATUS_WATCHDOG,
    Apply,
    ValveController,
    ValveControllerConfig,
    ValveOutputs,
    next_tick,
)

log = logging.getLogger("hdlr.sim.modbus_valves")

# The controller's constants and outputs, also importable from here as before.
__all__ = [
    "FAULTS",
    "STATUS_ENABLED",
    "STATUS_FAULT",
    "STATUS_FIXED_WORDS",
    "STATUS_WATCHDOG",
    "Apply",
    "ModbusValveDevice",
    "ModbusValveDeviceConfig",
    "ValveOutputs",
]


class ModbusValveDeviceConfig(ValveControllerConfig):
    """The simulated controller's own settings (its register map is the driver's)."""

    reject_exception_code: int = Field(default=4, ge=1, le=11)


def _int16(v: int) -> int:
    v &= 0xFFFF
    return v - 0x10000 if v & 0x8000 else v


class ModbusValveDevice(ValveController):
    """A Modbus TCP valve controller in its own thread and asyncio loop."""

    log = log  # the controller logs (apply() errors) under this module's logger

    def __init__(
        self,
        register_map: ModbusValvesConfig | dict[str, Any],
        apply: Apply | None = None,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
        config: ModbusValveDeviceConfig | dict[str, Any] | None = None,
    ) -> None:
        self.map = (
            register_map
            if isinstance(register_map, ModbusValvesConfig)
            else ModbusValvesConfig.model_validate(register_map)
        )
        cfg = (
            config
            if isinstance(config, ModbusValveDeviceConfig)
            else ModbusValveDeviceConfig.model_validate(config or {})
        )
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the simulated valve controller listens on loopback only, not {host!r}")
        super().__init__(self.map.channels, self.map.enable_value, cfg, apply)
        self.cfg: ModbusValveDeviceConfig = cfg
        self.host = host
        self.port = self.map.port if port is None else port
        self._written = {self.map.heartbeat_address: 0, self.map.enable_address: 0}
        for ch in self.map.channels:
            self._written[ch.address] = 0
        st = self.map.status
        self.status_address = st.address if st is not None else 16
        self.status_count = STATUS_FIXED_WORDS + self.n
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Any = None
        self._stop_evt: asyncio.Event | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None

    @classmethod
    def from_config(
        cls,
        driver_block: ModbusValvesConfig | dict[str, Any],
        device: ModbusValveDeviceConfig | dict[str, Any] | None,
        apply: Apply | None,
    ) -> ModbusValveDevice:
        """The controller the gateway's ``valves.driver`` block (``type: modbus_valves``) talks to."""
        return cls(driver_block, apply, host="127.0.0.1", config=device)

    # -- lifecycle (any thread) ----------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        if self._thread is not None:
            raise RuntimeError("the simulated valve controller is already started")
        self._ready.clear()
        self._thread = threading.Thread(target=self._thread_main, name="sim-modbus-valves", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"simulated Modbus valve controller did not start within {timeout_s} s")
        if self._start_error is not None:
            self._thread.join(timeout_s)
            self._thread = None
            raise RuntimeError(
                f"simulated Modbus valve controller cannot listen on {self.host}:{self.port}: {self._start_error}"
            )

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._thread is None:
            return
        loop, evt = self._loop, self._stop_evt
        if loop is not None and evt is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(evt.set)
            except RuntimeError:
                pass
        self._thread.join(timeout_s)
        self._thread = None

    def set_fault(self, name: str, on: bool, timeout_s: float = 5.0) -> None:
        self._check_fault_name(name)
        if self._loop is None or self._thread is None:
            self._set_fault_flag(name, on)
            return
        fut = asyncio.run_coroutine_threadsafe(self._set_fault(name, bool(on)), self._loop)
        fut.result(timeout_s)

    def __enter__(self) -> ModbusValveDevice:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the device thread ---------------------------------------------------------------
    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        except BaseException as exc:  # reported through start(); the thread ends
            self._start_error = self._start_error or exc
            self._ready.set()
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()

    async def _main(self) -> None:
        self._stop_evt = asyncio.Event()
        try:
            await self._listen()
        except BaseException as exc:
            self._start_error = exc
            self._ready.set()
            return
        self._ready.set()
        period = 1.0 / self.cfg.apply_rate_hz
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        try:
            while not self._stop_evt.is_set():
                self._evaluate(time.monotonic_ns())
                now = loop.time()
                deadline = next_tick(deadline, period, now)
                try:
                    await asyncio.wait_for(self._stop_evt.wait(), timeout=max(deadline - now, 0.0))
                except TimeoutError:
                    pass
        finally:
            await self._unlisten()
            self._switch_off()  # the plant sees zero, disabled

    async def _listen(self) -> None:
        from pymodbus.server import ModbusTcpServer

        server = ModbusTcpServer(self._sim_device(), address=(self.host, self.port), ignore_missing_devices=True)
        await server.serve_forever(background=True)
        sockets = getattr(server.transport, "sockets", None) or ()
        if sockets:
            self.port = int(sockets[0].getsockname()[1])
        self._server = server

    async def _unlisten(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            try:
                await server.shutdown()
            except Exception as exc:
                log.debug("modbus valve server shutdown: %s", exc)

    async def _set_fault(self, name: str, on: bool) -> None:
        was = self._set_fault_flag(name, on)
        if name == "drop_connection" and on != was:
            if on:
                await self._unlisten()
            else:
                await self._listen()
        self._evaluate(time.monotonic_ns())

    def _sim_device(self) -> Any:
        from pymodbus.simulator import DataType, SimData, SimDevice

        blocks = [SimData(address=a, values=0, datatype=DataType.REGISTERS) for a in sorted(self._written)]
        blocks.append(
            SimData(
                address=self.status_address,
                count=self.status_count,
                values=0,
                datatype=DataType.REGISTERS,
                readonly=True,
            )
        )
        return SimDevice(id=self.map.unit_id, simdata=blocks, action=self._action)

    async def _action(
        self, function_code: int, start_address: int, address: int, count: int, registers: list[int], set_values: Any
    ) -> Any:
        """pymodbus calls this for every register access, before it reads or writes."""
        from pymodbus.constants import ExcCodes
        from pymodbus.exceptions import NoSuchIdException

        if self._faults["stop_answering"]:
            with self._lock:
                self._dropped += 1
            # With ignore_missing_devices the server sends nothing back (the client times out).
            raise NoSuchIdException("stop_answering (injected fault)")
        if self._faults["answer_late"]:
            await asyncio.sleep(self.cfg.late_answer_ms / 1000.0)
        now = time.monotonic_ns()
        if set_values is not None:
            if self._faults["reject_writes"]:
                with self._lock:
                    self._rejected += 1
                return ExcCodes(self.cfg.reject_exception_code)
            values = list(set_values) if isinstance(set_values, (list, tuple)) else [set_values]
            with self._lock:
                for i, v in enumerate(values):
                    if address + i in self._written:
                        self._written[address + i] = int(v) & 0xFFFF
                self._writes += 1
                self._feed_locked(self._written[self.map.heartbeat_address], now)
            self._evaluate(now)
            return None
        with self._lock:
            for i in range(count):
                registers[address + i - start_address] = self._register(address + i)
        return None

    # -- the registers (device thread; state under self._lock) ----------------------------
    def _register(self, address: int) -> int:
        if address in self._written:
            return self._written[address]
        return self._status_register(address - self.status_address)

    def _enable_word(self) -> int:
        return self._written[self.map.enable_address]

    def _setpoint_counts(self, channel: int) -> int:
        return _int16(self._written[self.map.channels[channel].address])
