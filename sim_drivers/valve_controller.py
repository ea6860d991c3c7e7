"""The logic of a simulated valve controller, shared by its protocol adapters.

``sim_drivers.modbus_valve_server`` (Modbus TCP) and ``sim_drivers.ads_valve_device`` (ADS)
are the same valve amplifier behind two field buses.  :class:`ValveController` is that
amplifier without any protocol:

* the **comms watchdog** -- every accepted write hands over the heartbeat value; a change
  feeds the watchdog, and outputs are live only while the last change is at most
  ``watchdog_timeout_ms`` old;
* the **fault latch** -- a watchdog trip is latched (``latch_after_watchdog``): outputs stay
  zero until a write with the enable cleared and a fresh heartbeat re-arms the controller;
  trips are counted;
* **applying the outputs** -- live only while the written enable equals ``enable_value``,
  the watchdog is fed, not tripped and no ``controller_fault`` is injected; then each
  channel's written set-point (counts, ``full_scale`` = 100 %) is scaled to a fraction in
  [-1, 1], else every output is zero.  The outputs go to the plant through
  ``apply(t_ns, valves, enabled)``; calls are serialised and their times never go back;
* the **status words** -- [status word (bit 0 outputs live, bit 1 watchdog tripped, bit 2
  controller fault), watchdog trips (mod 2^16), last heartbeat, actual output of each channel
  in counts...].

An adapter serves the protocol, keeps what the client wrote, and tells the controller
through three hooks, all called with ``self._lock`` held: :meth:`_enable_word` and
:meth:`_setpoint_counts` read what was written, :meth:`_outputs_changed_locked` publishes
the new state (default: nothing).  It calls :meth:`_feed_locked` with the heartbeat after
every accepted write, :meth:`_evaluate` after it and at ``apply_rate_hz`` (see
:func:`next_tick`), and :meth:`_switch_off` when it stops.
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from drivers.base import StrictModel

FAULTS = ("drop_connection", "stop_answering", "answer_late", "reject_writes", "controller_fault")
STATUS_ENABLED, STATUS_WATCHDOG, STATUS_FAULT = 0x0001, 0x0002, 0x0004
STATUS_FIXED_WORDS = 3  # status word, watchdog trips, last heartbeat; then one output per channel

Apply = Callable[[int, np.ndarray, bool], None]


class ValveControllerConfig(StrictModel):
    """What every simulated valve controller has, whatever its protocol."""

    watchdog_timeout_ms: float = Field(default=100.0, gt=0, le=60000)
    apply_rate_hz: float = Field(default=500.0, gt=0, le=5000)
    latch_after_watchdog: bool = True
    late_answer_ms: float = Field(default=80.0, gt=0, le=10000)  # fault answer_late: each answer this late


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


def next_tick(deadline: float, period: float, now: float) -> float:
    """The evaluation deadline after ``deadline``: one period on, or ``now`` when the loop has
    fallen more than a period behind (it then does not try to catch up)."""
    deadline += period
    return now if deadline < now - period else deadline


class ValveController(abc.ABC):
    """The controller's state machine and its outputs; subclasses add a protocol.

    State under ``self._lock``; the counters ``_writes``, ``_rejected``
    and ``_dropped`` are the adapter's to increment.
    """

    log: ClassVar[logging.Logger] = logging.getLogger("hdlr.sim.valves")
    _reentrant_lock: ClassVar[bool] = False  # an adapter that re-enters its lock sets True

    def __init__(
        self, channels: Sequence[Any], enable_value: int, config: ValveControllerConfig, apply: Apply | None
    ) -> None:
        self.cfg = config
        self.apply = apply
        self.n = len(channels)
        self._channels = list(channels)  # ChannelScale: counts() and fraction()
        self._enable_value = enable_value
        self._lock: Any = threading.RLock() if self._reentrant_lock else threading.Lock()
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

    # -- what the adapter wrote (called with self._lock held) ------------------------------
    @abc.abstractmethod
    def _enable_word(self) -> int:
        """The enable as last written."""

    @abc.abstractmethod
    def _setpoint_counts(self, channel: int) -> int:
        """The set-point of ``channel`` as last written, in signed counts."""

    def _outputs_changed_locked(self) -> None:  # noqa: B027  (optional hook: by default nothing)
        """Called at the end of every evaluation, lock held (e.g. to refresh status variables)."""

    # -- faults ----------------------------------------------------------------------------
    def faults(self) -> dict[str, bool]:
        return dict(self._faults)

    @staticmethod
    def _check_fault_name(name: str) -> None:
        if name not in FAULTS:
            raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")

    def _set_fault_flag(self, name: str, on: bool) -> bool:
        """Set an injected fault's flag (ValueError for an unknown one); returns the previous."""
        self._check_fault_name(name)
        with self._lock:
            was = self._faults[name]
            self._faults[name] = bool(on)
        return was

    # -- status ----------------------------------------------------------------------------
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

    def _status_word(self) -> int:
        word = STATUS_ENABLED if self._live else 0
        if self._tripped:
            word |= STATUS_WATCHDOG
        if self._faults["controller_fault"]:
            word |= STATUS_FAULT
        return word

    def _status_register(self, k: int) -> int:
        """Status word ``k`` (0: status word, 1: watchdog trips, 2: last heartbeat, then the
        actual output of each channel in counts; 0 beyond), as an unsigned 16-bit value."""
        if k == 0:
            return self._status_word()
        if k == 1:
            return self._trips & 0xFFFF
        if k == 2:
            return int(self._last_heartbeat or 0)
        ch = k - STATUS_FIXED_WORDS
        if 0 <= ch < self.n:
            return self._channels[ch].counts(float(self._outputs[ch])) & 0xFFFF
        return 0

    # -- the controller's logic ------------------------------------------------------------
    def _feed_locked(self, heartbeat: int, now_ns: int) -> None:
        """After an accepted write (lock held): a changed heartbeat feeds the watchdog."""
        if heartbeat != self._last_heartbeat:
            self._last_heartbeat = heartbeat
            self._last_feed_ns = now_ns

    def _evaluate(self, now_ns: int) -> None:
        """Watchdog, latch and outputs at ``now_ns``; then the outputs go to the plant."""
        with self._lock:
            fresh = self._last_feed_ns is not None and now_ns - self._last_feed_ns <= int(
                self.cfg.watchdog_timeout_ms * 1e6
            )
            enable_word = self._enable_word() == self._enable_value
            if self._last_feed_ns is not None and not fresh and not self._tripped:
                self._tripped = True
                self._trips += 1
            if self._tripped and fresh and (not enable_word or not self.cfg.latch_after_watchdog):
                self._tripped = False
            live = enable_word and fresh and not self._tripped and not self._faults["controller_fault"]
            self._live = live
            if live:
                for i, ch in enumerate(self._channels):
                    self._outputs[i] = ch.fraction(self._setpoint_counts(i))
            else:
                self._outputs[:] = 0.0
            self._outputs_changed_locked()
        self._apply(now_ns)

    def _switch_off(self) -> None:
        """The controller stops: outputs zero and not live, and the plant sees it."""
        with self._lock:
            self._live = False
            self._outputs[:] = 0.0
        self._apply(time.monotonic_ns())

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
                    self.log.error("simulated valve controller: apply() raised %s: %s", type(exc).__name__, exc)
