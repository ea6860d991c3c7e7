"""Simulated TwinCAT PLC valve controller over ADS: pyads' test server on 127.0.0.1.

The symbols of ``drivers.ads_valves`` (the same ``AdsValvesConfig`` describes both sides)
with the register semantics of ``sim_drivers.modbus_valve_server``: INT set-points
(``full_scale`` = 100 %), the enable (BOOL), a UINT heartbeat whose change feeds the comms
watchdog (``watchdog_timeout_ms``, trip latched until a write with the enable cleared),
and read-only status symbols, by position: [status word (bit 0 outputs live, bit 1
watchdog tripped, bit 2 controller fault), watchdog trips, last heartbeat, actual output
of each channel in counts...].  Outputs go to the plant through ``apply(t_ns, valves,
enabled)`` at ``apply_rate_hz`` and after every accepted write, from the device's own
thread.

pyads' ``AdsTestServer`` listens on TCP 48898 by default, the port a TwinCAT router
listens on; ``port=0`` takes a free one (read ``device.port`` after ``start``), which the
driver reaches with ``ip_address: "127.0.0.1:<port>"`` (AdsLib's router on Linux accepts
``host:port``).

Fault injection, as far as the test server allows: ``drop_connection`` (client sockets
closed and the listener shut until the fault clears), ``stop_answering`` (requests read
and left without a response, so the client's ADS timeout elapses), ``reject_writes``
(every write answered with ADS error ``reject_error_code``, default 0x704 "reading/writing
not permitted"), ``controller_fault`` (status fault bit set, outputs zero).  An unknown
symbol is answered with ADS error 0x710 "symbol not found", as a PLC does (the stock test
server would let the connection's thread die instead).
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import Field

from drivers.ads_valves import AdsValvesConfig, import_pyads
from drivers.base import StrictModel
from sim_drivers.modbus_valve_server import (
    FAULTS,
    STATUS_ENABLED,
    STATUS_FAULT,
    STATUS_WATCHDOG,
    ValveOutputs,
)

log = logging.getLogger("hdlr.sim.ads_valves")
ADS_TCP_PORT = 48898
ADSERR_DEVICE_INVALIDACCESS = 0x704
ADSERR_DEVICE_SYMBOLNOTFOUND = 0x710

Apply = Callable[[int, np.ndarray, bool], None]


class AdsValveDeviceConfig(StrictModel):
    watchdog_timeout_ms: float = Field(default=100.0, gt=0, le=60000)
    apply_rate_hz: float = Field(default=500.0, gt=0, le=5000)
    latch_after_watchdog: bool = True
    reject_error_code: int = Field(default=ADSERR_DEVICE_INVALIDACCESS, ge=0x700, le=0x73F)


def _make_handler(device: AdsValveDevice) -> Any:
    import_pyads()
    from pyads import constants
    from pyads.testserver import AdvancedHandler
    from pyads.testserver.handler import AmsResponseData

    writes = {constants.ADSCOMMAND_WRITE, constants.ADSCOMMAND_READWRITE}
    lookups = {
        constants.ADSIGRP_SYM_HNDBYNAME,
        constants.ADSIGRP_SYM_INFOBYNAMEEX,
        constants.ADSIGRP_SYM_RELEASEHND,
        constants.ADSIGRP_SUMUP_READ,
    }

    class ValveHandler(AdvancedHandler):
        """AdvancedHandler with the controller's faults and PLC-like error answers."""

        def handle_request(self, request: Any) -> Any:
            command = struct.unpack("<H", request.ams_header.command_id)[0]
            data = request.ams_header.data
            group = struct.unpack("<I", data[:4])[0] if len(data) >= 4 else 0
            is_write = command in writes and group not in lookups
            with device._lock:
                if device._faults["stop_answering"]:
                    device._dropped += 1
                    return None  # the server sends nothing; the client's timeout elapses
                if is_write and device._faults["reject_writes"]:
                    device._rejected += 1
                    return self._error(request, command, device.cfg.reject_error_code)
                device._refresh_status_locked()
                try:
                    response = super().handle_request(request)
                except KeyError:
                    return self._error(request, command, ADSERR_DEVICE_SYMBOLNOTFOUND)
                if is_write:
                    device._writes += 1
            if is_write:
                device._on_write(time.monotonic_ns())
            return response

        @staticmethod
        def _error(request: Any, command: int, code: int) -> Any:
            state = struct.pack("<H", struct.unpack("<H", request.ams_header.state_flags)[0] | 0x0001)
            # A write answer is the result alone; read and read-write answers add a length.
            body = struct.pack("<I", code) if command == constants.ADSCOMMAND_WRITE else struct.pack("<II", code, 0)
            return AmsResponseData(state, request.ams_header.error_code, body)

    return ValveHandler()


class AdsValveDevice:
    """A TwinCAT-like valve controller behind pyads' ADS test server, in its own threads."""

    def __init__(
        self,
        symbol_map: AdsValvesConfig | dict[str, Any],
        apply: Apply | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = ADS_TCP_PORT,
        config: AdsValveDeviceConfig | dict[str, Any] | None = None,
    ) -> None:
        self.map = symbol_map if isinstance(symbol_map, AdsValvesConfig) else AdsValvesConfig.model_validate(symbol_map)
        self.cfg = (
            config if isinstance(config, AdsValveDeviceConfig) else AdsValveDeviceConfig.model_validate(config or {})
        )
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the simulated ADS valve controller listens on loopback only, not {host!r}")
        self.host, self.port = host, port
        self.apply = apply
        self.n = len(self.map.channels)
        self._lock = threading.RLock()
        self._faults = {name: False for name in FAULTS}
        self._outputs = np.zeros(self.n)
        self._live = False
        self._tripped = False
        self._trips = 0
        self._last_heartbeat: int | None = None
        self._last_feed_ns: int | None = None
        self._writes = self._rejected = self._dropped = 0
        self._apply_errors = 0
        self._apply_lock = threading.Lock()
        self._handler: Any = None
        self._vars: dict[str, Any] = {}
        self._formats: dict[str, str] = {}
        self._server: Any = None
        self._tick: threading.Thread | None = None
        self._stop = threading.Event()

    @classmethod
    def from_config(
        cls,
        driver_block: AdsValvesConfig | dict[str, Any],
        device: AdsValveDeviceConfig | dict[str, Any] | None,
        apply: Apply | None,
    ) -> AdsValveDevice:
        return cls(driver_block, apply, config=device)

    # -- the PLC variables ------------------------------------------------------------------
    def _build_variables(self) -> None:
        from pyads import constants
        from pyads.testserver import PLCVariable

        m = self.map
        self._handler = _make_handler(self)

        def add(name: str, value: Any, ads_type: int, plc_type: str, fmt: str) -> None:
            var = PLCVariable(name, value, ads_type, plc_type)
            self._handler.add_variable(var)
            self._vars[name] = var
            self._formats[name] = fmt

        add(m.heartbeat_symbol, 0, constants.ADST_UINT16, "UINT", "<H")
        add(m.enable_symbol, False, constants.ADST_BIT, "BOOL", "<B")
        for ch in m.channels:
            add(ch.symbol, 0, constants.ADST_INT16, "INT", "<h")
        self._status_names = list(m.status.symbols) if m.status is not None else []
        for i, name in enumerate(self._status_names):
            add(name, 0, constants.ADST_UINT16, "WORD" if i == 0 else "UINT", "<H")

    def _value(self, name: str) -> int:
        fmt = self._formats[name]
        raw = self._vars[name].value
        size = struct.calcsize(fmt)
        if len(raw) < size:  # a short write: what arrived, zero-padded
            raw = raw + bytes(size - len(raw))
        return struct.unpack(fmt, raw[:size])[0]

    def _refresh_status_locked(self) -> None:
        words = [self._status_word(), self._trips & 0xFFFF, self._last_heartbeat or 0]
        words += [self.map.channels[i].counts(float(self._outputs[i])) & 0xFFFF for i in range(self.n)]
        for i, name in enumerate(self._status_names):
            w = words[i] if i < len(words) else 0
            self._vars[name].value = struct.pack("<H", w)

    def _status_word(self) -> int:
        word = STATUS_ENABLED if self._live else 0
        if self._tripped:
            word |= STATUS_WATCHDOG
        if self._faults["controller_fault"]:
            word |= STATUS_FAULT
        return word

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        if self._tick is not None:
            raise RuntimeError("the simulated ADS valve controller is already started")
        self._build_variables()
        self._listen()
        self._stop.clear()
        self._tick = threading.Thread(target=self._tick_main, name="sim-ads-valves", daemon=True)
        self._tick.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        if self._tick is not None:
            self._tick.join(timeout_s)
            self._tick = None
        self._unlisten()
        with self._lock:
            self._live = False
            self._outputs[:] = 0.0
        self._apply(time.monotonic_ns())

    def __enter__(self) -> AdsValveDevice:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _listen(self) -> None:
        from pyads.testserver import AdsTestServer

        # With logging=False the test server logs to its "null" logger, which still
        # propagates to the root logger: "stop_answering" would log every dropped request.
        logging.getLogger("pyads.testserver.handler_null").propagate = False
        server = AdsTestServer(handler=self._handler, ip_address=self.host, port=self.port, logging=False)
        self.port = int(server.server.getsockname()[1])  # the one taken when port=0
        server.start()
        self._server = server

    def _unlisten(self) -> None:
        server, self._server = self._server, None
        if server is None:
            return
        # Let the accept loop leave its select() before the socket goes (AdsTestServer.close
        # closes it under a running select and the thread dies with a traceback).
        server._run = False
        server.join(2.0)
        for client in list(server.clients):
            try:
                client.close()
            except Exception:
                pass
        server.clients = []
        try:
            server.server.close()
        except Exception:
            pass

    def set_fault(self, name: str, on: bool, timeout_s: float = 5.0) -> None:
        if name not in FAULTS:
            raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")
        with self._lock:
            was = self._faults[name]
            self._faults[name] = bool(on)
        if name == "drop_connection" and bool(on) != was and self._tick is not None:
            if on:
                self._unlisten()
            else:
                self._listen()
        self._evaluate(time.monotonic_ns())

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
                heartbeat=int(self._last_heartbeat or 0),
                writes=self._writes,
                rejected=self._rejected,
                dropped=self._dropped,
            )

    # -- the controller's logic ---------------------------------------------------------------
    def _tick_main(self) -> None:
        period = 1.0 / self.cfg.apply_rate_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            self._evaluate(time.monotonic_ns())
            deadline += period
            now = time.monotonic()
            if deadline < now - period:
                deadline = now
            self._stop.wait(max(deadline - now, 0.0))

    def _on_write(self, now_ns: int) -> None:
        with self._lock:
            hb = self._value(self.map.heartbeat_symbol)
            if hb != self._last_heartbeat:
                self._last_heartbeat = hb
                self._last_feed_ns = now_ns
        self._evaluate(now_ns)

    def _evaluate(self, now_ns: int) -> None:
        m = self.map
        with self._lock:
            fresh = self._last_feed_ns is not None and now_ns - self._last_feed_ns <= int(
                self.cfg.watchdog_timeout_ms * 1e6
            )
            enable_word = self._value(m.enable_symbol) == m.enable_value
            if self._last_feed_ns is not None and not fresh and not self._tripped:
                self._tripped = True
                self._trips += 1
            if self._tripped and fresh and (not enable_word or not self.cfg.latch_after_watchdog):
                self._tripped = False
            live = enable_word and fresh and not self._tripped and not self._faults["controller_fault"]
            self._live = live
            if live:
                for i, ch in enumerate(m.channels):
                    self._outputs[i] = ch.fraction(self._value(ch.symbol))
            else:
                self._outputs[:] = 0.0
            if self._vars:
                self._refresh_status_locked()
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
