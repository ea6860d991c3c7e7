"""The write cycle shared by the field-bus valve sinks (Modbus TCP, Beckhoff ADS).

A valve controller on a field bus is driven the same way whatever the protocol: at a fixed
rate the sink reads the core's latest command, decides whether it may drive it
(``ValveSink.must_be_safe``), writes the set-points, the enable and a comms heartbeat in
one go, and now and then reads the controller's status back.  Only the transactions
differ; a protocol module implements ``_open`` / ``_close`` / ``_write_outputs`` /
``_read_status`` and classifies its failures into the three exceptions below.

"On any doubt the outputs go to zero and the enable is cleared" (issue 3), in this order
of events:

* the command is stale, disabled, unreadable or not finite, or the core is lost
  -> this cycle writes zero set-points and enable cleared (health OK, detail says why);
* the controller answers a write with an error (``Rejected``) -> the same cycle writes the
  safe outputs once more, ``output_path_ok`` is False (a HALT reason) and health FAULT
  until a write is accepted again;
* the status read back shows a fault bit, or outputs enabled after we cleared the enable
  -> health FAULT, ``output_path_ok`` False, safe outputs until the status is clean;
* no answer in time (``NoAnswer``) while driving -> up to ``missed_answers_allowed``
  in a row are tolerated: the connection stays, health is DEGRADED and ``output_path_ok``
  unchanged.  A request timeout is as often this computer's own scheduling hiccup as the
  controller's, and tearing the link down for one would HALT the machine and drop the
  operator's motion command for a late packet; the controller's comms watchdog still
  zeroes its outputs if the writes really stop.  The next one in a row is a lost link:
* the link is lost (``LinkDown``: the connection drops, or too many answers missed) ->
  the transport is closed, ``output_path_ok`` is False and health FAULT with the time of
  the next attempt; reconnects back off from ``reconnect_min_ms`` doubling to
  ``reconnect_max_ms``.

After every one of these, and after every (re)connection, one safe cycle is written
before the command is driven again ("re-arming"), so a controller that latches its
outputs off after a watchdog trip sees the enable edge it needs.  No exception leaves the
sink: anything unforeseen is a FAULT with the exception in its detail.
"""

from __future__ import annotations

import abc
import asyncio
import math
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from drivers.base import Backoff, DriverConfig, DriverContext, HealthState, StrictModel, ValveSink, cancel_and_wait


class LinkDown(Exception):
    """The controller cannot be reached: not connected, no answer in time, connection lost."""


class NoAnswer(LinkDown):
    """A request got no answer in time (or the answer to an earlier, timed-out one)."""


class Rejected(Exception):
    """The controller answered, but with an error (Modbus exception, ADS error code)."""


class MapMismatch(Exception):
    """The register map / symbol names of the config do not exist on the controller."""


class ChannelScale(StrictModel):
    """Signed scaling of one valve channel: ``full_scale`` counts are +100 % spool opening."""

    full_scale: int = Field(default=10000, ge=1, le=32767)
    invert: bool = False  # spool mounted the other way round: + command = - counts
    joint: str | None = None  # optional: the joint this channel drives (checked at start)

    def counts(self, fraction: float) -> int:
        value = int(round(min(max(fraction, -1.0), 1.0) * self.full_scale))
        return -value if self.invert else value

    def fraction(self, counts: int) -> float:
        value = counts / self.full_scale
        value = -value if self.invert else value
        return min(max(value, -1.0), 1.0)


class StatusBits(StrictModel):
    """How the controller's status word is read (bit masks on the first status value)."""

    every: int = Field(default=1, ge=1, le=1000)  # read status every n-th cycle
    enabled_mask: int = Field(default=0x0001, ge=0, le=0xFFFF)  # outputs live
    watchdog_mask: int = Field(default=0x0002, ge=0, le=0xFFFF)  # its comms watchdog tripped
    fault_mask: int = Field(default=0x0004, ge=0, le=0xFFFF)  # controller fault
    enable_grace_cycles: int = Field(default=3, ge=1, le=100)  # cycles an enable may take


class ValveLinkConfig(DriverConfig):
    """Keys common to the field-bus valve sinks (times in ms, rates in Hz)."""

    rate_hz: float = Field(default=200.0, gt=0, le=1000)
    connect_timeout_ms: float = Field(default=1000.0, gt=0, le=60000)
    request_timeout_ms: float = Field(default=50.0, gt=0, le=10000)
    reconnect_min_ms: float = Field(default=100.0, gt=0, le=60000)
    reconnect_max_ms: float = Field(default=5000.0, gt=0, le=600000)
    # Unanswered requests in a row tolerated while connected before the link counts as lost.
    # A single late answer costs two (its own, and the next request's, which receives it);
    # worst case before a reconnect: (missed_answers_allowed + 1) * request_timeout_ms.
    missed_answers_allowed: int = Field(default=3, ge=0, le=100)


def _status_text(words: list[int]) -> str:
    return "0x" + format(words[0], "04X") if words else "-"


class CyclicValveSink(ValveSink):
    """A ``ValveSink`` that writes a field-bus valve controller at ``rate_hz``."""

    Config: ClassVar[type[ValveLinkConfig]] = ValveLinkConfig

    def __init__(self, config: ValveLinkConfig, ctx: DriverContext) -> None:
        super().__init__(config, ctx)
        self.config: Any = config
        self._task: asyncio.Task | None = None
        self._stop: asyncio.Event | None = None
        self._lock: asyncio.Lock | None = None
        self._connected = False
        self._rearm = True
        self._heartbeat = 0
        self._cycle_no = 0
        self._enable_misses = 0
        self._missed_answers = 0  # in a row, while connected
        self._backoff = Backoff(self.config.reconnect_min_ms / 1000.0, self.config.reconnect_max_ms / 1000.0)
        self._next_connect = 0.0
        self._last_written_safe = True  # the last write the controller accepted was zero/disabled
        self.status_words: list[int] = []
        self.counters = {
            "cycles": 0,
            "writes": 0,
            "safe_writes": 0,
            "rejected": 0,
            "link_errors": 0,
            "missed_answers": 0,
            "connects": 0,
            "status_faults": 0,
            "watchdog_trips_seen": 0,
        }
        self._health.counters = self.counters

    # -- what a protocol module provides --------------------------------------------------
    # Both protocol configs carry ``channels`` and ``status``.
    @property
    def channels(self) -> list[ChannelScale]:
        """The valve channels, in the order of the command's ``valves``."""
        return list(self.config.channels)

    @property
    def status_bits(self) -> StatusBits | None:
        """None: the controller's status is not read back."""
        return self.config.status

    @abc.abstractmethod
    def endpoint(self) -> str:
        """Where the controller is, for health and errors (``host:port``, AMS address)."""

    @abc.abstractmethod
    async def _open(self) -> None:
        """Connect (bounded by ``connect_timeout_ms``); raise ``LinkDown`` if it cannot."""

    @abc.abstractmethod
    async def _close(self) -> None:
        """Release the connection; never raises."""

    @abc.abstractmethod
    async def _write_outputs(self, counts: list[int], enable: bool, heartbeat: int) -> None:
        """Write set-points (counts per channel), enable and heartbeat in one cycle."""

    @abc.abstractmethod
    async def _read_status(self) -> list[int]:
        """The controller's status values; the first is the status word."""

    # -- lifecycle --------------------------------------------------------------------------
    def _check_channels(self) -> None:
        cmd = self.ctx.commands.read() if self.ctx.commands is not None else None
        if cmd is None:
            raise RuntimeError(f"{self.name}: a valve sink needs the command mailbox (ctx.commands)")
        n = len(cmd["valves"])
        if n != len(self.channels):
            raise ValueError(
                f"{self.name}: the config maps {len(self.channels)} valve channels "
                f"but the core commands {n} valves (one per joint); list one channel per joint"
            )
        names = self.ctx.joint_names
        for i, ch in enumerate(self.channels):
            if ch.joint is not None and names and (i >= len(names) or ch.joint != names[i]):
                raise ValueError(
                    f"{self.name}: channels[{i}].joint = {ch.joint!r}, but joint {i} is "
                    f"{names[i] if i < len(names) else None!r}; channels follow the joint order "
                    f"{list(names)}"
                )

    async def start(self) -> None:
        self._check_channels()
        self._stop = asyncio.Event()
        self._lock = asyncio.Lock()
        self.set_health(HealthState.STARTING, f"connecting to {self.endpoint()}")
        try:
            await self._connect_once()
        except MapMismatch as exc:
            self._connected = False
            self.output_path_ok = False
            await self._close_quietly()
            raise RuntimeError(f"{self.name}: {exc}") from None
        self._task = asyncio.create_task(self._run(), name=f"driver-{self.name}")

    async def stop(self) -> None:
        """Stop writing, then zero and disable the outputs, then close."""
        if self._stop is not None:
            self._stop.set()
        if self._task is not None:
            period = 1.0 / self.config.rate_hz
            try:
                await asyncio.wait_for(asyncio.shield(self._task), timeout=period + 2 * self._timeout_s() + 0.1)
            except (TimeoutError, Exception):
                await cancel_and_wait(self._task)
            self._task = None
        safe = False
        if self._connected:
            safe = await self._write_safe_now()
        await self._close_quietly()
        self._connected = False
        self.output_path_ok = False
        self.outputs_safe = safe or self._last_written_safe
        detail = (
            "outputs zero, disabled"
            if self.outputs_safe
            else "stopped; outputs NOT confirmed zero (controller unreachable; its comms watchdog zeroes them)"
        )
        self.set_health(HealthState.STOPPED, detail)

    async def safe_state(self) -> None:
        """Zero and disable now (core lost, shutdown); bounded by the request timeout."""
        self._rearm = True
        if not self._connected or self._lock is None:
            return
        await self._write_safe_now()

    # -- internals ---------------------------------------------------------------------------
    def _request_s(self) -> float:
        return self.config.request_timeout_ms / 1000.0

    async def _timed(self, coro: Any, what: str) -> Any:
        loop = asyncio.get_running_loop()
        bound = self._timeout_s()
        start = loop.time()
        no_answer = f"{what}: no answer within {self.config.request_timeout_ms:g} ms"
        try:
            async with asyncio.timeout(bound):
                return await coro
        except TimeoutError:
            raise NoAnswer(no_answer) from None
        except Exception as exc:
            # Some client libraries turn the cancellation of a timed-out request into an
            # error of their own (pymodbus 3.13: "Request cancelled outside library").
            if loop.time() - start >= bound and not isinstance(exc, (Rejected, MapMismatch)):
                raise NoAnswer(no_answer) from None
            raise

    def _timeout_s(self) -> float:
        """The bound put on one transaction (a protocol with its own timer may widen it)."""
        return self._request_s()

    async def _close_quietly(self) -> None:
        try:
            await asyncio.wait_for(self._close(), timeout=self._timeout_s() + 0.5)
        except Exception:
            pass

    async def _write_safe_now(self) -> bool:
        assert self._lock is not None
        try:
            async with self._lock:
                if not self._connected:
                    return False
                await self._write_cycle([0] * len(self.channels), False)
                self.outputs_safe = True
                return True
        except Exception as exc:  # nothing escapes: it becomes a health state
            await self._link_problem(exc)
            return False

    async def _write_cycle(self, counts: list[int], enable: bool) -> None:
        self._heartbeat = (self._heartbeat + 1) & 0xFFFF
        await self._timed(self._write_outputs(counts, enable, self._heartbeat), "write")
        self._last_written_safe = not enable
        self.counters["writes"] += 1
        if not enable:
            self.counters["safe_writes"] += 1

    async def _connect_once(self) -> bool:
        loop = asyncio.get_running_loop()
        try:
            await asyncio.wait_for(self._open(), timeout=self.config.connect_timeout_ms / 1000.0 + 0.5)
        except MapMismatch:
            raise
        except Exception as exc:
            await self._link_down(f"cannot connect to {self.endpoint()}: {_describe(exc)}")
            return False
        self._connected = True
        self.counters["connects"] += 1
        self._rearm = True
        try:
            # First transaction of a connection: zero and disabled, and the status read back
            # -- an address or symbol the controller does not have shows up here.
            await self._write_cycle([0] * len(self.channels), False)
            self.outputs_safe = True
            if self.status_bits is not None:
                self.status_words = list(await self._timed(self._read_status(), "status read"))
        except MapMismatch:
            raise
        except Exception as exc:
            await self._link_problem(exc)
            return False
        self._next_connect = loop.time()
        self.output_path_ok = True
        self.set_health(
            HealthState.OK, f"connected to {self.endpoint()}; outputs zero", last_sample_ns=self.ctx.clock_ns()
        )
        return True

    async def _link_down(self, reason: str) -> None:
        self._connected = False
        self._missed_answers = 0
        self.output_path_ok = False
        self.outputs_safe = self._last_written_safe
        self._rearm = True
        self.counters["link_errors"] += 1
        self._health.errors += 1
        loop = asyncio.get_running_loop()
        delay = self._backoff.failed()
        self.set_health(HealthState.FAULT, f"{reason}; reconnect in {delay:.1f} s")
        await self._close_quietly()
        self._next_connect = loop.time() + delay

    async def _link_problem(self, exc: BaseException) -> None:
        """A transaction failed: classify it into a health state."""
        if isinstance(exc, Rejected):
            self._rejected(f"controller rejects writes: {exc}")
        elif isinstance(exc, MapMismatch):
            await self._link_down(f"register map mismatch: {exc}")
        elif isinstance(exc, LinkDown):
            await self._link_down(str(exc))
        else:
            await self._link_down(f"{type(exc).__name__}: {exc}")

    def _missed_answer(self, exc: NoAnswer) -> None:
        self._missed_answers += 1
        self.counters["missed_answers"] += 1
        self._health.errors += 1
        allowed = self.config.missed_answers_allowed
        if self._missed_answers <= allowed:
            self.set_health(
                HealthState.DEGRADED, f"{exc} ({self._missed_answers} in a row of {allowed} tolerated); link kept"
            )

    def _rejected(self, detail: str) -> None:
        self.counters["rejected"] += 1
        self._health.errors += 1
        self.output_path_ok = False
        self._rearm = True
        self.set_health(HealthState.FAULT, detail)

    async def _run(self) -> None:
        assert self._stop is not None and self._lock is not None
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.rate_hz
        deadline = loop.time()
        while not self._stop.is_set():
            try:
                if not self._connected:
                    if loop.time() >= self._next_connect:
                        await self._connect_once()
                else:
                    async with self._lock:
                        if self._connected:
                            await self._cycle()
            except asyncio.CancelledError:
                raise
            except NoAnswer as exc:
                self._missed_answer(exc)
                if self._missed_answers > self.config.missed_answers_allowed:
                    allowed = self.config.missed_answers_allowed
                    await self._link_down(f"{exc} ({self._missed_answers} in a row, {allowed} tolerated)")
            except Exception as exc:  # a fault becomes a health state, never an escape
                try:
                    await self._link_problem(exc)
                except Exception:
                    self._connected = False
                    self.output_path_ok = False
            deadline += period
            now = loop.time()
            if deadline < now - period:  # fell behind: skip whole periods rather than burst
                deadline = now
            # stop() sets the event and waits: at most one period passes before the loop ends.
            await asyncio.sleep(max(deadline - now, 0.0))

    def _decide(self) -> tuple[int, list[int], str | None]:
        """Time, counts to write and why they are zero (None: drive the command).

        The time is taken after the command is read: taken before, a command the core
        wrote in between would look as if from the future, hence stale.
        """
        now_ns = self.ctx.clock_ns()
        try:
            cmd = self.commands.read()
            now_ns = self.ctx.clock_ns()
            why = self.must_be_safe(cmd, now_ns)
            values = np.asarray(cmd["valves"], dtype=float)
        except Exception as exc:
            return now_ns, [0] * len(self.channels), f"command unreadable ({type(exc).__name__})"
        if why is None and not bool(np.all(np.isfinite(values))):
            why = "command not finite"
        if why is None and self._rearm:
            why = "re-arming"
        if why is not None:
            return now_ns, [0] * len(self.channels), why
        return now_ns, [ch.counts(float(v)) for ch, v in zip(self.channels, values)], None

    async def _cycle(self) -> None:
        self.counters["cycles"] += 1
        self._cycle_no += 1
        now, counts, why = self._decide()
        drive = why is None
        try:
            await self._write_cycle(counts, drive)
        except Rejected as exc:
            self._missed_answers = 0  # an answer, if an unwelcome one
            self.outputs_safe = False
            if drive:
                try:
                    await self._write_cycle([0] * len(self.channels), False)
                    self.outputs_safe = True
                except Rejected:
                    pass
            detail = f"controller rejects writes: {exc}"
            if not self.outputs_safe and self.status_bits is not None:
                # It still answers reads: its status tells whether its outputs are live.
                try:
                    self.status_words = list(await self._timed(self._read_status(), "status read"))
                    live = bool(self.status_words and self.status_words[0] & self.status_bits.enabled_mask)
                    self.outputs_safe = not live
                    detail += f"; outputs {'LIVE' if live else 'off'} (status {_status_text(self.status_words)})"
                except Rejected:
                    pass
            self._rejected(detail)
            return
        self._missed_answers = 0
        self.outputs_safe = not drive
        if why == "re-arming":
            self._rearm = False
        bits = self.status_bits
        if bits is not None and (self._cycle_no % bits.every == 0 or not drive):
            try:
                self.status_words = list(await self._timed(self._read_status(), "status read"))
            except Rejected as exc:
                self._rejected(f"controller rejects the status read: {exc}")
                return
            problem = self._check_status(bits, drive)
            if problem is not None:
                return
        self.output_path_ok = True
        self._backoff.succeeded()
        detail = "driving" if drive else f"outputs zero: {why}"
        self.set_health(HealthState.OK, detail, last_sample_ns=now)

    def _check_status(self, bits: StatusBits, drove: bool) -> str | None:
        """Act on the status word; returns the problem (health already set) or None."""
        word = self.status_words[0] if self.status_words else 0
        text = _status_text(self.status_words)
        if word & bits.fault_mask:
            self.counters["status_faults"] += 1
            self._health.errors += 1
            self.output_path_ok = False
            self._rearm = True
            self.set_health(HealthState.FAULT, f"controller reports a fault (status {text}); outputs zero")
            return "fault"
        if not drove and bits.enabled_mask and word & bits.enabled_mask:
            self.counters["status_faults"] += 1
            self._health.errors += 1
            self.outputs_safe = False
            self.output_path_ok = False
            self._rearm = True
            self.set_health(HealthState.FAULT, f"controller reports outputs enabled after disable (status {text})")
            return "enabled after disable"
        if word & bits.watchdog_mask:
            self.counters["watchdog_trips_seen"] += 1
            self._rearm = True
            self.output_path_ok = True
            self.set_health(HealthState.DEGRADED, f"controller comms watchdog tripped (status {text}); re-arming")
            return "watchdog"
        if drove and bits.enabled_mask and not word & bits.enabled_mask:
            self._enable_misses += 1
            if self._enable_misses >= bits.enable_grace_cycles:
                self._enable_misses = 0
                self._rearm = True
                self.set_health(
                    HealthState.DEGRADED, f"controller did not enable its outputs (status {text}); re-arming"
                )
                return "not enabled"
        else:
            self._enable_misses = 0
        return None


def _describe(exc: BaseException) -> str:
    text = str(exc)
    if isinstance(exc, (LinkDown, Rejected, MapMismatch)) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def fractions_resolution(channels: list[ChannelScale]) -> float:
    """The coarsest step of the channels' scaling, as a valve fraction."""
    return max(1.0 / ch.full_scale for ch in channels) if channels else math.inf
