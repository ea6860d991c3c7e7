"""Simulated TwinCAT PLC valve controller over ADS: pyads' test server on 127.0.0.1.

The symbols of ``drivers.ads_valves`` (the same ``AdsValvesConfig`` describes both sides)
with the register semantics of ``sim_drivers.modbus_valve_server``: INT set-points
(``full_scale`` = 100 %), the enable (BOOL), a UINT heartbeat whose change feeds the comms
watchdog (``watchdog_timeout_ms``, trip latched until a write with the enable cleared),
and read-only status symbols, by position: [status word (bit 0 outputs live, bit 1
watchdog tripped, bit 2 controller fault), watchdog trips, last heartbeat, actual output
of each channel in counts...].  Outputs go to the plant through ``apply(t_ns, valves,
enabled)`` at ``apply_rate_hz`` and after every accepted write, from the device's own
thread.  The controller's logic (watchdog, latch, outputs, status words) is
``sim_drivers.valve_controller.ValveController``; this module is its ADS adapter.

pyads' ``AdsTestServer`` listens on TCP 48898 by default, the port a TwinCAT router
listens on; ``port=0`` takes a free one (read ``device.port`` after ``start``), which the
driver reaches with ``ip_address: "127.0.0.1:<port>"`` (AdsLib's router on Linux accepts
``host:port``).

Fault injection, as far as the test server allows: ``drop_connection`` (client sockets
closed and the listener shut until the fault clears), ``stop_answering`` (requests read
and left without a response, so the client's ADS timeout elapses), ``answer_late`` (each
request served ``late_answer_ms`` after it arrives), ``reject_writes``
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
from typing import Any

from pydantic import Field

from drivers.ads_valves import AdsValvesConfig, import_pyads
from sim_drivers.valve_controller import Apply, ValveController, ValveControllerConfig, next_tick

log = logging.getLogger("hdlr.sim.ads_valves")
ADS_TCP_PORT = 48898
ADSERR_DEVICE_INVALIDACCESS = 0x704
ADSERR_DEVICE_SYMBOLNOTFOUND = 0x710


class AdsValveDeviceConfig(ValveControllerConfig):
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
            if device._faults["answer_late"]:
                time.sleep(device.cfg.late_answer_ms / 1000.0)  # the test server's own thread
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


class AdsValveDevice(ValveController):
    """A TwinCAT-like valve controller behind pyads' ADS test server, in its own threads."""

    log = log  # the controller logs (apply() errors) under this module's logger
    _reentrant_lock = True  # as it always was here: the handler holds the lock across pyads serving a request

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
        cfg = config if isinstance(config, AdsValveDeviceConfig) else AdsValveDeviceConfig.model_validate(config or {})
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the simulated ADS valve controller listens on loopback only, not {host!r}")
        super().__init__(self.map.channels, self.map.enable_value, cfg, apply)
        self.cfg: AdsValveDeviceConfig = cfg
        self.host, self.port = host, port
        self._status_names: list[str] = []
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
        for i, name in enumerate(self._status_names):
            self._vars[name].value = struct.pack("<H", self._status_register(i))

    # the controller's view of the written symbols (lock held)
    def _enable_word(self) -> int:
        return self._value(self.map.enable_symbol)

    def _setpoint_counts(self, channel: int) -> int:
        return self._value(self.map.channels[channel].symbol)

    def _outputs_changed_locked(self) -> None:
        if self._vars:
            self._refresh_status_locked()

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
        self._switch_off()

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
        was = self._set_fault_flag(name, on)
        if name == "drop_connection" and bool(on) != was and self._tick is not None:
            if on:
                self._unlisten()
            else:
                self._listen()
        self._evaluate(time.monotonic_ns())

    # -- feeding the controller ---------------------------------------------------------------
    def _tick_main(self) -> None:
        period = 1.0 / self.cfg.apply_rate_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            self._evaluate(time.monotonic_ns())
            now = time.monotonic()
            deadline = next_tick(deadline, period, now)
            self._stop.wait(max(deadline - now, 0.0))

    def _on_write(self, now_ns: int) -> None:
        with self._lock:
            self._feed_locked(self._value(self.map.heartbeat_symbol), now_ns)
        self._evaluate(now_ns)
