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

Fault injection (``set_fault(name, on)``):

* ``drop_connection`` -- every client connection is closed and nothing listens until the
  fault clears (connection refused);
* ``stop_answering`` -- requests are read and dropped: no response, nothing applied;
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
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field

from drivers.base import StrictModel
from drivers.modbus_valves import ModbusValvesConfig

log = logging.getLogger("hdlr.sim.modbus_valves")

FAULTS = ("drop_connection", "stop_answering", "reject_writes", "controller_fault")
STATUS_ENABLED, STATUS_WATCHDOG, STATUS_FAULT = 0x0001, 0x0002, 0x0004
STATUS_FIXED_WORDS = 3  # status word, watchdog trips, last heartbeat; then one output per channel

Apply = Callable[[int, np.ndarray, bool], None]


class ModbusValveDeviceConfig(StrictModel):
    """The simulated controller's own settings (its register map is the driver's)."""

    watchdog_timeout_ms: float = Field(default=100.0, gt=0, le=60000)
    apply_rate_hz: float = Field(default=500.0, gt=0, le=5000)
    latch_after_watchdog: bool = True
    reject_exception_code: int = Field(default=4, ge=1, le=11)


@dataclass(frozen=True)
class ValveOutputs:
    """What the simulated controller drives, as the plant sees it."""

    t_ns: int
    valves: np.ndarray  # fraction per channel, -1..1 (zero unless live)
    enabled: bool  # outputs live
    status_word: int
    watchdog_trips: int
    heartbeat: int
    writes: int  # accepted write requests
    rejected: int  # write requests answered with an exception
    dropped: int  # requests left unanswered (stop_answering)


def _int16(v: int) -> int:
    v &= 0xFFFF
    return v - 0x10000 if v & 0x8000 else v


class ModbusValveDevice:
    """A Modbus TCP valve controller in its own thread and asyncio loop."""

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
        self.cfg = (
            config
            if isinstance(config, ModbusValveDeviceConfig)
            else ModbusValveDeviceConfig.model_validate(config or {})
        )
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the simulated valve controller listens on loopback only, not {host!r}")
        self.host = host
        self.port = self.map.port if port is None else port
        self.apply = apply
        n = len(self.map.channels)
        self.n = n
        self._written = {self.map.heartbeat_address: 0, self.map.enable_address: 0}
        for ch in self.map.channels:
            self._written[ch.address] = 0
        st = self.map.status
        self.status_address = st.address if st is not None else 16
        self.status_count = STATUS_FIXED_WORDS + n
        self._faults = {name: False for name in FAULTS}
        self._lock = threading.Lock()
        self._outputs = np.zeros(n)
        self._live = False
        self._tripped = False
        self._trips = 0
        self._last_heartbeat: int | None = None
        self._last_feed_ns: int | None = None
        self._writes = self._rejected = self._dropped = 0
        self._apply_errors = 0
        self._apply_lock = threading.Lock()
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
        if name not in FAULTS:
            raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")
        if self._loop is None or self._thread is None:
            self._faults[name] = bool(on)
            return
        fut = asyncio.run_coroutine_threadsafe(self._set_fault(name, bool(on)), self._loop)
        fut.result(timeout_s)

    def faults(self) -> dict[str, bool]:
        return dict(self._faults)

    def outputs(self) -> ValveOutputs:
        with self._lock:
            return ValveOutputs(
                t_ns=time.monotonic_ns(),
                valves=self._outputs.copy(),
                enabled=self._live,
                status_word=self._status_word(),
                watchdog_trips=self._trips,
                heartbeat=int(self._written[self.map.heartbeat_address]),
                writes=self._writes,
                rejected=self._rejected,
                dropped=self._dropped,
            )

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
                deadline += period
                now = loop.time()
                if deadline < now - period:
                    deadline = now
                try:
                    await asyncio.wait_for(self._stop_evt.wait(), timeout=max(deadline - now, 0.0))
                except TimeoutError:
                    pass
        finally:
            await self._unlisten()
            with self._lock:
                self._live = False
                self._outputs[:] = 0.0
            self._apply(time.monotonic_ns())  # switched off: the plant sees zero, disabled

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
        was = self._faults[name]
        self._faults[name] = on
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
                hb = self._written[self.map.heartbeat_address]
                if hb != self._last_heartbeat:
                    self._last_heartbeat = hb
                    self._last_feed_ns = now
            self._evaluate(now)
            return None
        with self._lock:
            for i in range(count):
                registers[address + i - start_address] = self._register(address + i)
        return None

    # -- the controller's logic (device thread; state under self._lock) ---------------------
    def _register(self, address: int) -> int:
        if address in self._written:
            return self._written[address]
        k = address - self.status_address
        if k == 0:
            return self._status_word()
        if k == 1:
            return self._trips & 0xFFFF
        if k == 2:
            return self._written[self.map.heartbeat_address]
        ch = k - STATUS_FIXED_WORDS
        if 0 <= ch < self.n:
            return self.map.channels[ch].counts(float(self._outputs[ch])) & 0xFFFF
        return 0

    def _status_word(self) -> int:
        word = STATUS_ENABLED if self._live else 0
        if self._tripped:
            word |= STATUS_WATCHDOG
        if self._faults["controller_fault"]:
            word |= STATUS_FAULT
        return word

    def _evaluate(self, now_ns: int) -> None:
        m = self.map
        with self._lock:
            fresh = self._last_feed_ns is not None and now_ns - self._last_feed_ns <= int(
                self.cfg.watchdog_timeout_ms * 1e6
            )
            enable_word = self._written[m.enable_address] == m.enable_value
            if self._last_feed_ns is not None and not fresh and not self._tripped:
                self._tripped = True
                self._trips += 1
            if self._tripped and fresh and (not enable_word or not self.cfg.latch_after_watchdog):
                self._tripped = False
            live = enable_word and fresh and not self._tripped and not self._faults["controller_fault"]
            self._live = live
            if live:
                for i, ch in enumerate(m.channels):
                    self._outputs[i] = ch.fraction(_int16(self._written[ch.address]))
            else:
                self._outputs[:] = 0.0
        self._apply(now_ns)

    def _apply(self, now_ns: int) -> None:
        """Hand the outputs to the plant; calls are serialised and their times never go back."""
        if self.apply is None:
            return
        with self._apply_lock:
            with self._lock:
                valves, live = self._outputs.copy(), self._live
            try:
                self.apply(time.monotonic_ns(), valves, live)
            except Exception as exc:  # the controller keeps running whatever its consumer does
                self._apply_errors += 1
                if self._apply_errors == 1:
                    log.error("simulated valve controller: apply() raised %s: %s", type(exc).__name__, exc)
