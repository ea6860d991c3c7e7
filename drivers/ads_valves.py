"""Beckhoff ADS valve outputs through a TwinCAT PLC (pyads): ``type: ads_valves``.

The same semantics as ``drivers.modbus_valves`` with PLC symbol names instead of register
addresses: one INT set-point symbol per channel (``full_scale`` counts = +100 %), an
enable symbol (BOOL, or a WORD compared with ``enable_value``), a heartbeat symbol (UINT)
incremented every write cycle for the PLC's comms watchdog, and status symbols read back,
the first being the status word whose bits the sink acts on.  A write cycle is one ADS sum
write (``write_list_by_name``), a status read one sum read; the cycle, the safe-state rules
and the health states are those of ``drivers.valve_link``.

pyads is an optional extra (``pip install 'hdlr-gateway[ads]'``) imported only when the
driver starts.  Its calls are blocking (ctypes into AdsLib / the TwinCAT router), so they
run one at a time in a worker thread of their own, never on the io process's event loop;
AdsLib's own timeout (``request_timeout_ms``) bounds each call.

Routing: on Linux pyads' built-in router adds a route to ``ip_address`` (default: the
first four bytes of ``ams_net_id``) on TCP port 48898, or on the port given as
``"host:port"``; the PLC needs a route back to this machine's AMS net id
(``local_ams_net_id``, set in TwinCAT's route table).  On Windows the
local TwinCAT router is used and routes are TwinCAT's.  AdsLib is process-global: one
``ads_valves`` driver per AMS net id per process.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from typing import Any

from pydantic import Field, field_validator, model_validator

from drivers.valve_link import (
    ChannelScale,
    CyclicValveSink,
    LinkDown,
    MapMismatch,
    NoAnswer,
    Rejected,
    StatusBits,
    ValveLinkConfig,
)

AMS_NET_ID = r"^\d{1,3}(\.\d{1,3}){5}$"
# ADS return codes (Beckhoff "ADS Return Codes"): 0x700..0x73F are answers of the device.
MAP_ERRORS = {0x702, 0x703, 0x710, 0x711, 0x722}  # index group/offset, symbol not found/version
DEVICE_ERRORS = range(0x700, 0x740)
ADSERR_CLIENT_SYNCTIMEOUT = 0x745  # "timeout elapsed": the request went unanswered in time
NO_ERROR = "no error"


class AdsChannel(ChannelScale):
    symbol: str = Field(min_length=1, max_length=255)  # INT set-point, e.g. "GVL_Valves.aSetpoint[1]"


class AdsStatus(StatusBits):
    symbols: list[str] = Field(default=["GVL_Valves.nStatus", "GVL_Valves.nWatchdogTrips"], min_length=1)


class AdsValvesConfig(ValveLinkConfig):
    ams_net_id: str = Field(default="127.0.0.1.1.1", pattern=AMS_NET_ID)
    ams_port: int = Field(default=851, ge=1, le=65535)  # 851: TwinCAT 3 PLC runtime 1
    ip_address: str | None = None  # route target "host" or "host:port"; default from ams_net_id
    local_ams_net_id: str | None = Field(default=None, pattern=AMS_NET_ID)  # Linux only
    heartbeat_symbol: str = "GVL_Valves.nHeartbeat"
    enable_symbol: str = "GVL_Valves.bEnable"
    enable_value: int = Field(default=1, ge=1, le=0xFFFF)
    channels: list[AdsChannel] = Field(min_length=1, max_length=8)
    status: AdsStatus | None = AdsStatus()

    @field_validator("ams_net_id", "local_ams_net_id")
    @classmethod
    def _bytes(cls, v: str | None) -> str | None:
        if v is not None and any(int(part) > 255 for part in v.split(".")):
            raise ValueError(f"AMS net id {v!r}: each of the six parts must be 0..255")
        return v

    @model_validator(mode="after")
    def _distinct(self) -> AdsValvesConfig:
        written = {"heartbeat_symbol": self.heartbeat_symbol, "enable_symbol": self.enable_symbol}
        for i, ch in enumerate(self.channels):
            written[f"channels[{i}].symbol"] = ch.symbol
        seen: dict[str, str] = {}
        for key, name in written.items():
            if name.lower() in seen:  # TwinCAT symbol names are case-insensitive
                raise ValueError(f"{key} = {name!r} is also {seen[name.lower()]}: every written symbol must differ")
            seen[name.lower()] = key
        if self.status is not None:
            for name in self.status.symbols:
                if name.lower() in seen:
                    raise ValueError(f"status symbol {name!r} is also {seen[name.lower()]}, which is written")
        if self.reconnect_max_ms < self.reconnect_min_ms:
            raise ValueError("reconnect_max_ms must not be below reconnect_min_ms")
        return self

    def route_ip(self) -> str:
        return self.ip_address or ".".join(self.ams_net_id.split(".")[:4])

    def written_symbols(self, counts: list[int], enable: bool, heartbeat: int) -> dict[str, int]:
        """Symbol -> value of one write cycle, the enable first when disabling, last when enabling."""
        setpoints = {ch.symbol: int(c) for ch, c in zip(self.channels, counts)}
        en = {self.enable_symbol: self.enable_value if enable else 0}
        hb = {self.heartbeat_symbol: heartbeat & 0xFFFF}
        return {**hb, **setpoints, **en} if enable else {**en, **hb, **setpoints}


def import_pyads() -> Any:
    try:
        import pyads
    except ImportError as exc:
        raise RuntimeError(
            "the ads_valves driver needs pyads, an optional extra: "
            f"pip install 'hdlr-gateway[ads]' (import failed: {exc})"
        ) from None
    return pyads


def classify_ads_error(exc: Exception, what: str) -> Exception:
    code = getattr(exc, "err_code", None)
    text = f"{what}: {(getattr(exc, 'msg', '') or str(exc)).strip().rstrip('.')}"
    if code in MAP_ERRORS:
        return MapMismatch(text)
    if isinstance(code, int) and code in DEVICE_ERRORS:
        return Rejected(text)
    if code == ADSERR_CLIENT_SYNCTIMEOUT:
        return NoAnswer(text)
    return LinkDown(text)  # router and client errors: timeout, no route, port not open, lost


class AdsValves(CyclicValveSink):
    """Valve outputs over Beckhoff ADS (pyads ``Connection``, sum read/write by name)."""

    Config = AdsValvesConfig

    def __init__(self, config: AdsValvesConfig, ctx) -> None:
        super().__init__(config, ctx)
        self.config: AdsValvesConfig = config
        self._pyads: Any = None
        self._conn: Any = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None

    def endpoint(self) -> str:
        return f"ads {self.config.ams_net_id}:{self.config.ams_port} via {self.config.route_ip()}"

    async def start(self) -> None:
        self._pyads = import_pyads()
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"ads-{self.name}")
        try:
            await super().start()
        except BaseException:
            self._shutdown_executor()
            raise

    async def stop(self) -> None:
        await super().stop()
        self._shutdown_executor()

    def _shutdown_executor(self) -> None:
        ex, self._executor = self._executor, None
        if ex is not None:
            ex.shutdown(wait=False, cancel_futures=True)

    def _timeout_s(self) -> float:
        # AdsLib times each call itself; this outer bound only catches a call that hangs.
        return self._request_s() * 2 + 0.25

    async def _call(self, fn: Any, *args: Any) -> Any:
        if self._executor is None:
            raise LinkDown("driver not started")
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    # -- blocking parts, in the worker thread --------------------------------------------
    def _open_sync(self) -> Any:
        pyads, cfg = self._pyads, self.config
        try:
            if cfg.local_ams_net_id:
                pyads.set_local_address(cfg.local_ams_net_id)
            conn = pyads.Connection(cfg.ams_net_id, cfg.ams_port, cfg.route_ip())
            conn.open()
            conn.set_timeout(max(1, int(round(cfg.request_timeout_ms))))
        except pyads.ADSError as exc:
            raise classify_ads_error(exc, "open") from None
        return conn

    def _close_sync(self, conn: Any) -> None:
        try:
            conn.close()
        except Exception:
            pass

    def _write_sync(self, conn: Any, values: dict[str, int]) -> None:
        pyads = self._pyads
        try:
            results = conn.write_list_by_name(values)
        except pyads.ADSError as exc:
            raise classify_ads_error(exc, "sum write") from None
        bad = {name: err for name, err in (results or {}).items() if err != NO_ERROR}
        if bad:
            name, err = next(iter(bad.items()))
            raise Rejected(f"write {name}: {err}")

    def _read_sync(self, conn: Any, names: list[str]) -> list[int]:
        pyads = self._pyads
        try:
            values = conn.read_list_by_name(names)
        except pyads.ADSError as exc:
            raise classify_ads_error(exc, "status read") from None
        return [int(values[n]) & 0xFFFF for n in names]

    # -- CyclicValveSink ------------------------------------------------------------------
    async def _open(self) -> None:
        await self._close()
        self._conn = await self._call(self._open_sync)

    async def _close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None and self._executor is not None:
            await self._call(self._close_sync, conn)

    def _live_conn(self) -> Any:
        if self._conn is None:
            raise LinkDown("connection closed")
        return self._conn

    async def _write_outputs(self, counts: list[int], enable: bool, heartbeat: int) -> None:
        values = self.config.written_symbols(counts, enable, heartbeat)
        await self._call(self._write_sync, self._live_conn(), values)

    async def _read_status(self) -> list[int]:
        assert self.config.status is not None
        words = await self._call(self._read_sync, self._live_conn(), list(self.config.status.symbols))
        for i, w in enumerate(words):
            self.counters[f"status{i}"] = w
        return words
