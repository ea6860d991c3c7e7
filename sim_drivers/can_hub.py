"""A simulated CAN bus behind a socketcand-protocol server on 127.0.0.1.

The hub is one CAN bus: every frame a port sends reaches every other port (not the
sender, as on SocketCAN with ``recv_own_msgs`` off).  Two kinds of port:

* **TCP clients** speaking socketcand's raw mode -- python-can's ``socketcand`` interface,
  i.e. the gateway's CANopen driver exactly as it would talk to a real socketcand daemon;
* **local ports** (``HubPort``, a python-can ``BusABC``) for devices simulated in the
  hub's own process -- the CiA 406 encoder nodes -- like controllers wired to the bus
  the daemon serves.  A local port may carry an acceptance filter (a CAN controller's
  hardware filter) so a simulated node is not woken by every PDO on the bus.

Wire protocol (socketcand ``README``, and python-can's client, which this must satisfy):
the server greets ``< hi >``; the client sends ``< open can0 >`` -> ``< ok >`` and
``< rawmode >`` -> ``< ok >``, each reply alone in its own write (the client compares a
whole ``recv`` with the expected text); afterwards the client sends
``< send ID LEN B0 B1 ... >`` (bytes in hex without padding, space separated; a
zero-length frame is ``< send 123 0  >``) and receives ``< frame ID SECS.USECS DATA >``
with DATA in hex *without* spaces (empty for zero-length frames, hence two spaces before
``>``); the ID has 3 hex digits for standard frames and 8 for extended ones.  Error frames
are ``< error CLASS SECS.USECS >``.  python-can's client stops its receive thread on any
text it cannot parse after ``< frame `` or ``< error `` and on non-ASCII bytes, so the hub
sends nothing else; frames are not sent to a client before its handshake is over (its
first own frame, or ``activation_grace_s`` after the last ``< ok >``), so that no frame
shares a ``recv`` with an ``< ok >``.

A client that does not read is not queued for: beyond ``max_client_buffer`` bytes (64 KiB,
about 0.25 s of six 1 kHz encoders) its frames are dropped and counted as ``overruns``, as
a CAN controller's receive FIFO would lose them, rather than delivered seconds late.

Fault injection: ``set_bus_off(port, on)`` -- the port's controller is off the bus: its
frames are dropped both ways and it receives a bus-off error frame (``CAN_ERR_BUSOFF``),
then ``CAN_ERR_RESTARTED`` when the fault clears; the target ``"tcp"`` means every TCP
client, present and future (the gateway's own controller).  ``inject_wire_garbage`` sends
TCP clients text a socketcand client must skip (unknown commands, stray characters);
``drop_connections`` closes every TCP connection.  Malformed input from a client is
counted and dropped, never forwarded.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable

import can

log = logging.getLogger("hdlr.sim.canhub")

CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x040, 0x100
TCP = "tcp"
LOOPBACK = ("127.0.0.1", "localhost")
MAX_MESSAGE_CHARS = 256
WIRE_GARBAGE = ("< noise >", "stray-bytes-without-brackets ", "< ok >", "< hi >", "garbage> ")

Frame = tuple[int, bool, bytes]  # (arbitration id, extended, data) -- error frames travel separately


def format_frame(can_id: int, extended: bool, data: bytes, t_s: float) -> str:
    """``< frame ID SECS.USECS DATA >`` as socketcand sends it (DATA may be empty)."""
    secs = int(t_s)
    usecs = int((t_s - secs) * 1e6)
    ident = f"{can_id & 0x1FFFFFFF:08X}" if extended else f"{can_id & 0x7FF:03X}"
    return f"< frame {ident} {secs}.{usecs:06d} {bytes(data).hex().upper()} >"


def format_error(err_class: int, t_s: float) -> str:
    secs = int(t_s)
    return f"< error {err_class & 0x1FFFFFFF:08X} {secs}.{int((t_s - secs) * 1e6):06d} >"


def parse_send(body: str) -> Frame:
    """The frame of a ``send ID LEN B0 ...`` command body (without the brackets); ValueError if malformed."""
    tokens = body.split()
    if len(tokens) < 3 or tokens[0] != "send":
        raise ValueError(f"not a send command: {body!r}")
    ident, dlc = tokens[1], int(tokens[2], 16)
    if not ident or len(ident) > 8:
        raise ValueError(f"bad CAN id {ident!r}")
    can_id = int(ident, 16)
    extended = len(ident) > 3
    if can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise ValueError(f"CAN id {ident} out of range")
    data = bytes(int(b, 16) for b in tokens[3:])  # ValueError for a byte > 0xFF or non-hex
    if not 0 <= dlc <= 8 or len(data) != dlc:
        raise ValueError(f"length {dlc} with {len(data)} data bytes")
    return can_id, extended, data


class _Port:
    name: str
    bus_off = False

    def deliver(self, frames: list[Frame], t_s: float) -> None:
        raise NotImplementedError

    def deliver_error(self, err_class: int, t_s: float) -> None:
        raise NotImplementedError


class HubPort(can.BusABC, _Port):
    """A local port of the hub: a python-can bus for a device simulated in this process."""

    def __init__(self, hub: CanHub, name: str, accept: Callable[[int], bool] | None = None) -> None:
        self._hub = hub
        self.name = name
        self._accept = accept
        self._rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.channel_info = f"can hub port {name}"
        super().__init__(channel=name)

    # hub side (its loop thread)
    def deliver(self, frames: list[Frame], t_s: float) -> None:
        accept = self._accept
        for can_id, ext, data in frames:
            if accept is None or accept(can_id):
                self._rx.put(
                    can.Message(
                        timestamp=t_s,
                        arbitration_id=can_id,
                        is_extended_id=ext,
                        data=data,
                        is_rx=True,
                        channel=self.name,
                    )
                )

    def deliver_error(self, err_class: int, t_s: float) -> None:
        self._rx.put(
            can.Message(
                timestamp=t_s,
                arbitration_id=err_class,
                is_error_frame=True,
                is_extended_id=True,
                data=bytes(8),
                is_rx=True,
                channel=self.name,
            )
        )

    # device side (any thread)
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        self._hub.submit([(self, (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)))])

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        self._hub.detach(self)
        super().shutdown()


class _TcpClient(asyncio.Protocol, _Port):
    """One socketcand client connection."""

    def __init__(self, hub: CanHub) -> None:
        self.hub = hub
        self.transport: asyncio.Transport | None = None
        self.state = "hi"
        self.active = False
        self.buf = ""
        self.name = TCP

    # -- asyncio.Protocol
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.name = f"tcp:{transport.get_extra_info('peername')}"
        self.hub._clients.add(self)
        transport.write(b"< hi >")

    def connection_lost(self, exc: Exception | None) -> None:
        self.hub._clients.discard(self)
        self.transport = None

    def data_received(self, data: bytes) -> None:
        text = data.decode("ascii", "replace")
        self.buf += text
        frames: list[Frame] = []
        while self.buf:
            start = self.buf.find("<")
            if start < 0:
                self.hub.stats["garbage_in"] += 1 if self.buf.strip() else 0
                self.buf = ""
                break
            if self.buf[:start].strip():
                self.hub.stats["garbage_in"] += 1
            end = self.buf.find(">", start)
            if end < 0:
                if len(self.buf) - start > MAX_MESSAGE_CHARS:
                    self.hub.stats["garbage_in"] += 1
                    self.buf = ""
                else:
                    self.buf = self.buf[start:]
                break
            body = self.buf[start + 1 : end].strip()
            self.buf = self.buf[end + 1 :]
            frame = self._command(body)
            if frame is not None:
                frames.append(frame)
        if frames:
            if not self.active:
                self._activate()  # a client that sends frames has finished its handshake
            self.hub._route(self, frames)

    # -- protocol
    def _reply(self, text: str) -> None:
        if self.transport is not None:
            self.transport.write(text.encode("ascii"))

    def _command(self, body: str) -> Frame | None:
        hub = self.hub
        if self.state == "hi":
            words = body.split()
            if len(words) == 2 and words[0] == "open":
                if words[1] == hub.channel:
                    self.state = "open"
                    self._reply("< ok >")
                else:
                    self._reply("< error could not open bus >")  # python-can reports it at connect
                    self._close_soon()
                return None
        elif self.state == "open":
            if body == "rawmode":
                self.state = "raw"
                self._reply("< ok >")
                assert hub._loop is not None
                hub._loop.call_later(hub.activation_grace_s, self._activate)
                return None
        elif self.state == "raw":
            if body.startswith("send"):
                try:
                    return parse_send(body)
                except ValueError:
                    hub.stats["garbage_in"] += 1
                    return None
            if body == "echo":
                self._reply("< echo >")
                return None
        hub.stats["garbage_in"] += 1
        return None

    def _close_soon(self) -> None:
        if self.transport is not None:
            transport = self.transport
            assert self.hub._loop is not None
            self.hub._loop.call_later(0.05, transport.close)

    def _activate(self) -> None:
        if self.active or self.transport is None or self.state != "raw":
            return
        self.active = True
        if self.hub._bus_off_tcp:
            self.deliver_error(CAN_ERR_BUSOFF, time.time())

    @property
    def bus_off(self) -> bool:  # type: ignore[override]
        return self.hub._bus_off_tcp

    def deliver(self, frames: list[Frame], t_s: float) -> None:
        if not self.active or self.transport is None or self.transport.is_closing():
            return
        if self.transport.get_write_buffer_size() > self.hub.max_client_buffer:
            self.hub.stats["overruns"] += len(frames)  # a slow reader loses frames, as on a bus
            return
        self.transport.write("".join(format_frame(i, e, d, t_s) for i, e, d in frames).encode("ascii"))

    def deliver_error(self, err_class: int, t_s: float) -> None:
        if self.active and self.transport is not None and not self.transport.is_closing():
            self.transport.write(format_error(err_class, t_s).encode("ascii"))


class CanHub:
    """The bus and its socketcand server, run in a thread of its own (``start``/``stop``)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 29536,
        channel: str = "can0",
        activation_grace_s: float = 0.05,
        max_client_buffer: int = 1 << 16,
    ) -> None:
        if host not in LOOPBACK:
            raise ValueError(f"the simulated CAN hub listens on loopback only, not {host!r}")
        self.host, self.requested_port, self.channel = host, port, channel
        self.activation_grace_s = activation_grace_s
        self.max_client_buffer = max_client_buffer
        self.port: int | None = None
        self.stats = {"frames": 0, "garbage_in": 0, "dropped_bus_off": 0, "overruns": 0, "wire_garbage_out": 0}
        self._clients: set[_TcpClient] = set()
        self._locals: list[HubPort] = []
        self._bus_off_tcp = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None

    # -- lifecycle ----------------------------------------------------------------------
    def start(self, timeout_s: float = 5.0) -> CanHub:
        self._thread = threading.Thread(target=self._run, name=f"can-hub:{self.requested_port}", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("CAN hub did not start")
        if self._start_error is not None:
            self._thread.join(timeout_s)
            raise OSError(
                f"CAN hub cannot listen on {self.host}:{self.requested_port}: {self._start_error}"
            ) from self._start_error
        return self

    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        try:
            self._server = loop.run_until_complete(
                loop.create_server(lambda: _TcpClient(self), self.host, self.requested_port, reuse_address=True)
            )
            self.port = self._server.sockets[0].getsockname()[1]
        except OSError as exc:
            self._start_error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            for client in list(self._clients):
                if client.transport is not None:
                    client.transport.abort()
            self._server.close()
            loop.run_until_complete(self._server.wait_closed())
            loop.run_until_complete(asyncio.sleep(0))
            loop.close()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout_s)
        self._thread = None

    # -- ports --------------------------------------------------------------------------
    def attach_local(self, name: str, accept: Callable[[int], bool] | Iterable[int] | None = None) -> HubPort:
        """A local port; ``accept``: a predicate or a set of CAN ids (the acceptance filter)."""
        if accept is not None and not callable(accept):
            ids = frozenset(accept)
            accept = ids.__contains__
        port = HubPort(self, name, accept)
        self._call(self._locals.append, port)
        return port

    def detach(self, port: HubPort) -> None:
        self._call(lambda: self._locals.remove(port) if port in self._locals else None)

    def _call(self, fn: Callable, *args) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop closed meanwhile: nothing to deliver to
            pass

    def submit(self, items: list[tuple[_Port, Frame]]) -> None:
        """Frames sent by local ports (any thread): one loop wake-up for the batch."""
        self._call(self._submit_batch, items)

    def _submit_batch(self, items: list[tuple[_Port, Frame]]) -> None:
        by_port: dict[_Port, list[Frame]] = {}
        for port, frame in items:
            by_port.setdefault(port, []).append(frame)
        for port, frames in by_port.items():
            self._route(port, frames)

    def _route(self, src: _Port, frames: list[Frame]) -> None:
        if src.bus_off:
            self.stats["dropped_bus_off"] += len(frames)
            return
        self.stats["frames"] += len(frames)
        t_s = time.time()
        for dst in (*self._clients, *self._locals):
            if dst is not src and not dst.bus_off:
                dst.deliver(frames, t_s)

    # -- fault injection (any thread) ---------------------------------------------------
    def set_bus_off(self, target: str, on: bool) -> None:
        """Take a local port (by name) or every TCP client (``"tcp"``) off the bus, or back."""
        self._call(self._set_bus_off, target, on)

    def _set_bus_off(self, target: str, on: bool) -> None:
        t_s = time.time()
        if target == TCP:
            if self._bus_off_tcp == on:
                return
            self._bus_off_tcp = on
            for client in self._clients:
                client.deliver_error(CAN_ERR_BUSOFF if on else CAN_ERR_RESTARTED, t_s)
            return
        for port in self._locals:
            if port.name == target and port.bus_off != on:
                port.bus_off = on
                port.deliver_error(CAN_ERR_BUSOFF if on else CAN_ERR_RESTARTED, t_s)

    def inject_wire_garbage(self, count: int = 5) -> None:
        """Send every TCP client text that a socketcand client must skip."""
        self._call(self._wire_garbage, count)

    def _wire_garbage(self, count: int) -> None:
        for client in self._clients:
            if client.active and client.transport is not None:
                text = "".join(WIRE_GARBAGE[k % len(WIRE_GARBAGE)] for k in range(count))
                client.transport.write(text.encode("ascii"))
                self.stats["wire_garbage_out"] += count

    def drop_connections(self) -> None:
        """Close every TCP connection (the daemon restarted, a cable pulled)."""

        def abort_all() -> None:
            for c in list(self._clients):
                if c.transport is not None:
                    c.transport.abort()

        self._call(abort_all)

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    @property
    def n_active(self) -> int:
        """TCP clients past their handshake, receiving frames."""
        return sum(1 for c in list(self._clients) if c.active)

    def __enter__(self) -> CanHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
