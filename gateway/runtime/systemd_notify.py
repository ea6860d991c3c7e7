"""systemd readiness / status / watchdog notifications, without a dependency.

The protocol (sd_notify(3)) is one AF_UNIX datagram of newline-separated ``KEY=VALUE``
assignments sent to the socket named in ``$NOTIFY_SOCKET``: a filesystem path, or an
abstract-namespace name written with a leading ``@``.  systemd identifies the sender by the
kernel-supplied credentials, and with ``NotifyAccess=main`` only the main process (the
supervisor) is listened to, so children must not try.

Nothing here raises: a daemon that moves hydraulic valves must not die because the
service manager went away.  Failures return ``False`` and are kept in ``last_error``.

The watchdog is fed by :class:`WatchdogFeeder` from the core loop's heartbeat counter,
never from a timer alone: a supervisor that is alive while the 1 kHz loop is stuck must let
systemd's watchdog expire.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Mapping

__all__ = ["SystemdNotifier", "WatchdogFeeder", "watchdog_interval_s"]


def _format_value(value: object) -> str:
    if value is True:
        return "1"
    if value is False:
        return "0"
    # One assignment per line: a newline inside a value would start a bogus assignment.
    return str(value).replace("\r", " ").replace("\n", " ")


class SystemdNotifier:
    """Sends sd_notify messages to ``$NOTIFY_SOCKET`` (read once, at construction).

    ``address`` overrides the environment (tests, or a supervisor that cleared it from
    ``os.environ`` so that spawned children do not inherit it).
    """

    def __init__(self, address: str | None = None) -> None:
        raw = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.address_text: str = raw
        self.last_error: str | None = None
        self.sent: int = 0
        self._sock: socket.socket | None = None
        self._address: str | bytes | None
        if raw.startswith("/"):
            self._address = raw
        elif raw.startswith("@") and len(raw) > 1:
            # Abstract namespace: leading NUL, no terminating NUL, no padding.
            self._address = b"\0" + raw[1:].encode()
        else:
            # Unset, empty, or a transport this module does not speak (e.g. "vsock:").
            self._address = None
            if raw:
                self.last_error = f"unsupported NOTIFY_SOCKET address {raw!r}"

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; ``True`` if the kernel took it.

        Keys are upper-cased (``notify(ready=1)`` is ``READY=1``); ``True``/``False``
        become ``1``/``0``.  Never raises.
        """
        if self._address is None:
            if self.last_error is None:
                self.last_error = "NOTIFY_SOCKET is not set (not started by systemd Type=notify)"
            return False
        if not fields:
            return False
        try:
            payload = "".join(f"{str(k).upper()}={_format_value(v)}\n" for k, v in fields.items()).encode(
                "utf-8", "replace"
            )
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # A full receive queue must not stall the supervisor: fail, don't wait.
                sock.setblocking(False)
                self._sock = sock
            self._sock.sendto(payload, self._address)
        except Exception as exc:  # noqa: BLE001 - notify must never take the daemon down
            self.last_error = f"{type(exc).__name__}: {exc}"
            self._close_socket()
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        if status is None:
            return self.notify(READY=1)
        return self.notify(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        if status is None:
            return self.notify(STOPPING=1)
        return self.notify(STOPPING=1, STATUS=status)

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for more start/stop time (``EXTEND_TIMEOUT_USEC``), e.g. slow camera boot."""
        return self.notify(EXTEND_TIMEOUT_USEC=max(0, int(seconds * 1_000_000)))

    def errno(self, code: int, status: str | None = None) -> bool:
        if status is None:
            return self.notify(ERRNO=int(code))
        return self.notify(STATUS=status, ERRNO=int(code))

    def close(self) -> None:
        self._close_socket()

    def _close_socket(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def __enter__(self) -> SystemdNotifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SystemdNotifier(address={self.address_text!r}, enabled={self.enabled})"


def watchdog_interval_s(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout systemd expects (``WatchdogSec=``), in seconds, or ``None``.

    ``None`` when ``WATCHDOG_USEC`` is unset/invalid/zero, or when ``WATCHDOG_PID`` is set
    and is not this process (the variables were inherited by a child).  Ping at half of it.
    """
    env = os.environ if env is None else env
    usec_text = env.get("WATCHDOG_USEC", "").strip()
    if not usec_text:
        return None
    try:
        usec = int(usec_text)
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid_text = env.get("WATCHDOG_PID", "").strip()
    if pid_text:
        try:
            if int(pid_text) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 1_000_000


class WatchdogFeeder:
    """Sends ``WATCHDOG=1`` from the core loop's heartbeat, not from a timer.

    ``poll(now_s)`` is called by the supervisor as often as it likes (any clock, given by
    the caller, e.g. ``time.monotonic()``).  It pings when both hold:

    * at least ``interval_s / 2`` has passed since the last ping (first ping: any time);
    * the heartbeat differs from its value at the last ping (before the first ping: from
      the first value seen).  "Differs", not "greater", so a counter that wraps or a core
      process restarted with a fresh counter still counts as alive.

    If the heartbeat stops moving no ping is sent and systemd's watchdog expires.  A
    heartbeat callable that raises counts as "not advanced".
    """

    def __init__(
        self,
        notifier: SystemdNotifier,
        heartbeat: Callable[[], int],
        interval_s: float | None = None,
    ) -> None:
        self.notifier = notifier
        self.heartbeat = heartbeat
        self.interval_s = watchdog_interval_s() if interval_s is None else interval_s
        self.pings = 0
        self.last_error: str | None = None
        self._last_ping_s: float | None = None
        self._ref_beat: int | None = None  # heartbeat at the last ping (or first seen)
        self._last_beat: int | None = None
        self._last_advance_s: float | None = None

    @property
    def enabled(self) -> bool:
        return self.interval_s is not None and self.interval_s > 0 and self.notifier.enabled

    @property
    def ping_period_s(self) -> float | None:
        return None if self.interval_s is None else self.interval_s / 2

    def stalled_for_s(self, now_s: float) -> float | None:
        """Seconds since the heartbeat was last seen moving (``None`` before the first poll)."""
        if self._last_advance_s is None:
            return None
        return max(0.0, now_s - self._last_advance_s)

    def poll(self, now_s: float) -> bool:
        """Ping if due and the heartbeat advanced; ``True`` if a ping was sent."""
        if not self.enabled:
            return False
        try:
            beat = int(self.heartbeat())
        except Exception as exc:  # noqa: BLE001 - a bad read must not kill the supervisor
            self.last_error = f"heartbeat read failed: {type(exc).__name__}: {exc}"
            return False
        if self._last_beat is not None and beat != self._last_beat:
            self._last_advance_s = now_s
        elif self._last_beat is None:
            self._last_advance_s = now_s
        self._last_beat = beat
        if self._ref_beat is None:
            self._ref_beat = beat
            return False
        if beat == self._ref_beat:
            return False
        assert self.interval_s is not None
        if self._last_ping_s is not None and now_s - self._last_ping_s < self.interval_s / 2:
            return False
        if not self.notifier.watchdog():
            self.last_error = self.notifier.last_error
            return False
        self._last_ping_s = now_s
        self._ref_beat = beat
        self.pings += 1
        return True
