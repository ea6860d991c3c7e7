"""Modbus TCP valve controller (pymodbus asyncio client): ``type: modbus_valves``.

Register map (all holding registers, 16 bit, configurable per address):

* one set-point per valve channel, signed int16 (two's complement), ``full_scale`` counts
  = +100 % spool opening (default 10000, so 1 count = 0.01 %);
* the enable word: ``enable_value`` = outputs enabled, 0 = disabled;
* a comms heartbeat, incremented (mod 2^16) every write cycle, for the controller's own
  watchdog;
* status registers read back (holding or input registers): the first is the status word
  whose bits ``status.enabled_mask`` / ``watchdog_mask`` / ``fault_mask`` the sink acts on;
  all of them are reported in ``health().counters`` as ``status0``, ``status1``, ...

The written registers are grouped into runs of consecutive addresses, each run one
"write multiple registers" (function 16); with the default map (heartbeat 0, enable 1,
set-points 2..) a cycle is one write and one status read.  When disabling, the run holding
the enable goes first; when enabling, last.  The cycle, the safe-state rules and the health
states are those of ``drivers.valve_link``.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any, Literal

from pydantic import Field, model_validator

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

MAX_REGS_PER_WRITE = 123  # Modbus application protocol, function 16
MAX_REGS_PER_READ = 125  # function 3 / 4
EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge",
    6: "server device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}
MAP_EXCEPTIONS = {1, 2, 3}  # the register map does not fit the device
# pymodbus says these (ModbusIOException) when a request went unanswered in its own time, or
# when the answer to an earlier request that we gave up on arrives in place of this one's.
_UNANSWERED_TEXTS = ("no response received", "transaction id")


def _link_error(what: str, exc: Exception) -> LinkDown:
    """A pymodbus exception as the sink's: a missed answer, or a link that is down."""
    text = str(exc)
    if any(t in text.lower() for t in _UNANSWERED_TEXTS):
        late = "transaction id" in text.lower()
        return NoAnswer(f"{what}: {'a late answer to an earlier request' if late else 'no answer'} ({text})")
    return LinkDown(f"{what}: {text}")


class ModbusChannel(ChannelScale):
    address: int = Field(ge=0, le=0xFFFF)  # holding register of the set-point


class ModbusStatus(StatusBits):
    address: int = Field(default=16, ge=0, le=0xFFFF)
    count: int = Field(default=3, ge=1, le=MAX_REGS_PER_READ)
    function: Literal["holding", "input"] = "holding"


class ModbusValvesConfig(ValveLinkConfig):
    host: str = "127.0.0.1"
    port: int = Field(default=502, ge=1, le=65535)
    unit_id: int = Field(default=1, ge=0, le=255)
    heartbeat_address: int = Field(default=0, ge=0, le=0xFFFF)
    enable_address: int = Field(default=1, ge=0, le=0xFFFF)
    enable_value: int = Field(default=1, ge=1, le=0xFFFF)
    channels: list[ModbusChannel] = Field(min_length=1, max_length=8)
    status: ModbusStatus | None = ModbusStatus()

    @model_validator(mode="after")
    def _distinct(self) -> ModbusValvesConfig:
        written = {"heartbeat_address": self.heartbeat_address, "enable_address": self.enable_address}
        for i, ch in enumerate(self.channels):
            written[f"channels[{i}].address"] = ch.address
        seen: dict[int, str] = {}
        for key, addr in written.items():
            if addr in seen:
                raise ValueError(f"{key} = {addr} is also {seen[addr]}: every written register needs its own address")
            seen[addr] = key
        if self.status is not None and self.status.function == "holding":
            lo, hi = self.status.address, self.status.address + self.status.count - 1
            for key, addr in written.items():
                if lo <= addr <= hi:
                    raise ValueError(f"{key} = {addr} lies in the status registers {lo}..{hi}")
        if self.reconnect_max_ms < self.reconnect_min_ms:
            raise ValueError("reconnect_max_ms must not be below reconnect_min_ms")
        return self

    def written_registers(self, counts: list[int], enable: bool, heartbeat: int) -> dict[int, int]:
        """Address -> 16-bit register value of one write cycle."""
        regs = {self.heartbeat_address: heartbeat & 0xFFFF, self.enable_address: self.enable_value if enable else 0}
        for ch, c in zip(self.channels, counts):
            regs[ch.address] = c & 0xFFFF
        return regs


def register_runs(
    regs: dict[int, int], first_address: int | None = None, last_address: int | None = None
) -> list[tuple[int, list[int]]]:
    """Consecutive addresses grouped into (start, values) runs of at most 123 registers.

    The run containing ``first_address`` is moved to the front, the one containing
    ``last_address`` to the back.
    """
    runs: list[tuple[int, list[int]]] = []
    for addr in sorted(regs):
        if runs and addr == runs[-1][0] + len(runs[-1][1]) and len(runs[-1][1]) < MAX_REGS_PER_WRITE:
            runs[-1][1].append(regs[addr])
        else:
            runs.append((addr, [regs[addr]]))

    def holds(run: tuple[int, list[int]], addr: int | None) -> bool:
        return addr is not None and run[0] <= addr < run[0] + len(run[1])

    runs.sort(key=lambda r: 0 if holds(r, first_address) else 2 if holds(r, last_address) else 1)
    return runs


class ModbusValves(CyclicValveSink):
    """Valve outputs over Modbus TCP (pymodbus ``AsyncModbusTcpClient``)."""

    Config = ModbusValvesConfig

    def __init__(self, config: ModbusValvesConfig, ctx) -> None:
        super().__init__(config, ctx)
        self.config: ModbusValvesConfig = config
        self._client: Any = None
        # pymodbus logs every failed request at ERROR; health says it once, clearly.  Left
        # alone where the application has set a level for it.
        pymodbus_log = logging.getLogger("pymodbus")
        if pymodbus_log.level == logging.NOTSET:
            pymodbus_log.setLevel(logging.CRITICAL)

    def endpoint(self) -> str:
        return f"modbus {self.config.host}:{self.config.port} unit {self.config.unit_id}"

    async def _open(self) -> None:
        from pymodbus.client import AsyncModbusTcpClient

        await self._close()
        # pymodbus' own reconnect is off (reconnect_delay=0): the sink reconnects with its
        # backoff and reports it.  ``timeout`` bounds the connect; each request is bounded
        # by request_timeout_ms around it.
        client = AsyncModbusTcpClient(
            self.config.host,
            port=self.config.port,
            timeout=self.config.connect_timeout_ms / 1000.0,
            retries=0,
            reconnect_delay=0,
            name=self.name,
        )
        self._client = client
        try:
            ok = await client.connect()
        except Exception as exc:
            raise LinkDown(f"{type(exc).__name__}: {exc}") from None
        if not ok or not client.connected:
            raise LinkDown("connection refused or timed out")

    async def _close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                client.close()
            except Exception:
                pass

    def _live_client(self) -> Any:
        client = self._client
        if client is None or not client.connected:
            raise LinkDown("connection lost")
        return client

    @staticmethod
    def _raise_if_error(rr: Any, what: str) -> None:
        if rr is None:
            raise LinkDown(f"{what}: no response")
        if rr.isError():
            code = int(getattr(rr, "exception_code", 0) or 0)
            text = f"{what}: Modbus exception {code} ({EXCEPTION_NAMES.get(code, 'unknown')})"
            if code in MAP_EXCEPTIONS:
                raise MapMismatch(text)
            raise Rejected(text)

    async def _write_outputs(self, counts: list[int], enable: bool, heartbeat: int) -> None:
        from pymodbus.exceptions import ModbusException

        cfg = self.config
        regs = cfg.written_registers(counts, enable, heartbeat)
        runs = register_runs(
            regs,
            first_address=None if enable else cfg.enable_address,
            last_address=cfg.enable_address if enable else None,
        )
        client = self._live_client()
        for start, values in runs:
            try:
                rr = await client.write_registers(start, values, device_id=cfg.unit_id)
            except ModbusException as exc:
                raise _link_error(f"write {start}..{start + len(values) - 1}", exc) from None
            self._raise_if_error(rr, f"write {start}..{start + len(values) - 1}")

    async def _read_status(self) -> list[int]:
        from pymodbus.exceptions import ModbusException

        st = self.config.status
        assert st is not None
        client = self._live_client()
        read = client.read_holding_registers if st.function == "holding" else client.read_input_registers
        try:
            rr = await read(st.address, count=st.count, device_id=self.config.unit_id)
        except ModbusException as exc:
            raise _link_error("status read", exc) from None
        self._raise_if_error(rr, f"status read {st.address}..{st.address + st.count - 1}")
        words = [int(v) & 0xFFFF for v in rr.registers[: st.count]]
        for i, w in enumerate(words):
            self.counters[f"status{i}"] = w
        return words

    async def _timed(self, coro: Any, what: str) -> Any:
        try:
            return await super()._timed(coro, what)
        except LinkDown:
            raise
        except (ConnectionError, OSError, asyncio.IncompleteReadError) as exc:
            raise LinkDown(f"{what}: {type(exc).__name__}: {exc}") from None
