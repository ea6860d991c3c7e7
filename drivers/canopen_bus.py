"""The CAN side of the CANopen driver: opening the python-can bus, listening, producing SYNC.

Kept apart from the encoder logic so that every python-can interface detail sits in one
place: socketcand's client quirks (a refused connection retried for 10 s without pause, a
warning for every ``recv`` that ends inside a frame) and error frames / receive errors,
which canopen's own listener ignores.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import canopen

from drivers.canopen_encoders_config import BusConfig

SOCKETCAND_PORT = 29536


class _DropSplitFrameWarnings(logging.Filter):
    """python-can's socketcand client warns whenever a 1024-byte ``recv`` ends inside a frame
    -- normal at any load, and it would flood the log; its other warnings pass."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Got incomplete message")


_SOCKETCAND_LOG = logging.getLogger("can.interfaces.socketcand.socketcand")
if not any(isinstance(f, _DropSplitFrameWarnings) for f in _SOCKETCAND_LOG.filters):
    _SOCKETCAND_LOG.addFilter(_DropSplitFrameWarnings())


def open_bus(b: BusConfig) -> can.BusABC:
    """A python-can bus from the config (raises what python-can raises)."""
    kwargs: dict[str, Any] = dict(b.options)
    if b.bitrate is not None:
        kwargs["bitrate"] = b.bitrate
    if b.interface == "socketcand":
        host, port = b.host or "127.0.0.1", b.port or SOCKETCAND_PORT
        # python-can's client retries a refused connection for 10 s without pause: find out
        # first, within a second.
        socket.create_connection((host, port), timeout=1.0).close()
        kwargs.update(host=host, port=port)
        kwargs.setdefault("tcp_tune", True)  # TCP_NODELAY: SDO requests are small and wait for answers
    return can.Bus(interface=b.interface, channel=b.channel, **kwargs)


class BusListener(can.Listener):
    """Every frame (a sign of life; error frames included) to ``on_frame``; a receive error to
    ``on_fault`` -- handling it here keeps python-can's receive thread from dying with a
    traceback, and the driver closes the bus."""

    def __init__(self, on_frame: Callable[[can.Message], None], on_fault: Callable[[str], None]) -> None:
        self.on_frame, self.on_fault = on_frame, on_fault

    def on_message_received(self, msg: can.Message) -> None:
        self.on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self.on_fault(f"receive error: {type(exc).__name__}: {str(exc)[:60]}")

    def stop(self) -> None:
        pass


class SyncProducer(threading.Thread):
    """SYNC (zero-length frame) to absolute deadlines; a send error ends it and is reported."""

    def __init__(
        self,
        network: canopen.Network,
        cob_id: int,
        period_s: float,
        on_fault: Callable[[str], None],
        name: str = "canopen-sync",
    ) -> None:
        super().__init__(name=name, daemon=True)
        self.network, self.cob_id, self.period_ns, self.on_fault = network, cob_id, int(period_s * 1e9), on_fault
        self.halt = threading.Event()
        self.sent = 0

    def run(self) -> None:
        deadline = time.monotonic_ns()
        while not self.halt.is_set():
            try:
                self.network.send_message(self.cob_id, b"")
                self.sent += 1
            except Exception as exc:
                self.on_fault(f"SYNC send failed: {type(exc).__name__}: {exc}")
                return
            deadline += self.period_ns
            delay = deadline - time.monotonic_ns()
            if delay < -self.period_ns:
                deadline = time.monotonic_ns()  # fell behind: skip, do not burst
            elif delay > 0:
                self.halt.wait(delay * 1e-9)
