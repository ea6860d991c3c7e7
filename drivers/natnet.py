"""OptiTrack Motive over NatNet: the eye-to-hand marker source (P-II, P-IV).

The driver talks to Motive's command port from one UDP socket: CONNECT until SERVERINFO
answers (it names the stream's NatNet version and clock), REQUEST_MODELDEF to map rigid-
body names to ids, and a keep-alive once a second so that Motive keeps streaming unicast
frames, which arrive on that same socket (Motive sends them to the address the client
connected from).  With ``multicast: true`` (hardware only) the frames come instead on the
data port of a multicast group joined on ``local_address``.

Each frame's pose of the configured rigid body goes to the marker mailbox:
``t_ns`` = receipt time minus Motive's own latency (camera mid-exposure to transmit, from
the 3.0+ high-resolution timestamps and SERVERINFO's clock frequency; 0 where the stream
has none), ``valid`` = the tracking-valid flag (and a finite pose), ``quality`` = Motive's
mean marker error [m], ``latency_ns``, and the quaternion turned from Motive's x-y-z-w
into w-x-y-z.  Network transit (sub-millisecond on a LAN) is not measured.

A malformed packet is counted and dropped with a rate-limited log; no frame within
``frame_timeout_ms`` is FAULT and the driver re-sends CONNECT until frames come back.
Nothing raises out of the driver once ``start`` returned.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import socket
import time
from typing import Any

from pydantic import Field, StrictInt, StrictStr, field_validator

from drivers.base import DriverConfig, HealthState, PoseSource, cancel_and_wait
from drivers.natnet_protocol import (
    Connect,
    Control,
    FrameOfData,
    MessageId,
    MessageString,
    ModelDef,
    NatNetDecodeError,
    Response,
    ServerInfo,
    Version,
    check_stream_version,
    decode_packet,
    encode_packet,
)

RECV_BYTES = 65536 + 64
TICK_S = 0.05  # the watchdog's period: timeouts, keep-alive, reconnects


class NatNetConfig(DriverConfig):
    """Config block of ``type: natnet`` (README "natnet driver")."""

    server_address: str = "127.0.0.1"  # the Motive PC
    local_address: str = "0.0.0.0"  # this machine's address towards Motive (multicast: the interface)
    command_port: int = Field(default=1510, ge=1, le=65535)
    data_port: int = Field(default=1511, ge=1, le=65535)  # multicast data port
    multicast: bool = False
    multicast_group: str = "239.255.42.99"
    rigid_body: StrictInt | StrictStr  # Motive's name (needs MODELDEF) or streaming id
    frame_timeout_ms: float = Field(default=500.0, gt=0, le=60000)
    keepalive_interval_s: float = Field(default=1.0, gt=0, le=30)
    connect_retry_s: float = Field(default=1.0, gt=0, le=60)
    receive_buffer_bytes: int = Field(default=1 << 20, ge=1 << 16, le=1 << 28)
    log_interval_s: float = Field(default=5.0, ge=0)  # at most one malformed-packet warning per interval

    @field_validator("server_address", "local_address")
    @classmethod
    def _ipv4(cls, value: str) -> str:
        try:
            ipaddress.IPv4Address(value)
        except ValueError:
            raise ValueError(f"{value!r} is not an IPv4 address like '192.168.1.10'") from None
        return value

    @field_validator("multicast_group")
    @classmethod
    def _group(cls, value: str) -> str:
        try:
            ok = ipaddress.IPv4Address(value).is_multicast
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"{value!r} is not an IPv4 multicast group like '239.255.42.99'")
        return value

    @field_validator("rigid_body")
    @classmethod
    def _rigid_body(cls, value: int | str) -> int | str:
        if isinstance(value, str) and not 0 < len(value.encode()) <= 255:
            raise ValueError("the rigid body's name must be 1 to 255 bytes (or give its streaming id)")
        return value


class _RateLimitedLog:
    def __init__(self, logger: logging.Logger, interval_s: float) -> None:
        self.logger, self.interval_s = logger, interval_s
        self._last = -math.inf
        self.suppressed = 0

    def warning(self, msg: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last < self.interval_s:
            self.suppressed += 1
            return
        if self.suppressed:
            msg += f" ({self.suppressed} more since the last warning)"
        self.logger.warning(msg, *args)
        self._last, self.suppressed = now, 0


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, driver: NatNetMarker, multicast_data: bool = False) -> None:
        self.driver = driver
        self.multicast_data = multicast_data

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.driver._on_datagram(data, addr, self.multicast_data)

    def error_received(self, exc: Exception) -> None:
        self.driver._on_socket_error(exc)


COUNTERS = (
    "frames",
    "malformed",
    "dropped",
    "out_of_order",
    "missing_body",
    "tracking_invalid",
    "foreign",
    "early_frames",
    "socket_errors",
    "internal_errors",
    "connects_sent",
    "reconnects",
    "modeldefs",
    "last_frame_number",
)


class NatNetMarker(PoseSource):
    """Motive's pose of one rigid body -> the marker mailbox."""

    Config = NatNetConfig

    def __init__(self, config: NatNetConfig, ctx) -> None:
        super().__init__(config, ctx)
        self.cfg: NatNetConfig = config
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.counters["last_frame_number"] = -1
        self._health.counters = self.counters
        self.server_info: ServerInfo | None = None
        self.version: Version | None = None
        self.rb_names: dict[int, str] = {}
        self.rb_id: int | None = config.rigid_body if isinstance(config.rigid_body, int) else None
        self.samples = 0
        self._log = _RateLimitedLog(ctx.logger, config.log_interval_s)
        self._cmd: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task | None = None
        self._server = (config.server_address, config.command_port)
        self._last_connect_ns = 0
        self._last_keepalive_ns = 0
        self._last_modeldef_ns = 0
        self._last_frame_ns: int | None = None
        self._last_body_ns: int | None = None
        self._started_ns = 0
        self._outage = False
        self._stale_streak = 0
        self._unsupported: str | None = None

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.receive_buffer_bytes)
            sock.bind((cfg.local_address, 0))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise ConnectionError(
                f"{self.name}: cannot open the NatNet command socket on {cfg.local_address}: "
                f"{exc.strerror or exc} (check local_address)"
            ) from None
        self._cmd, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        if cfg.multicast:
            try:
                self._data, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self, True), sock=self._multicast_socket()
                )
            except OSError as exc:
                self._cmd.close()
                raise ConnectionError(
                    f"{self.name}: cannot join multicast group {cfg.multicast_group} on "
                    f"{cfg.local_address} port {cfg.data_port}: {exc.strerror or exc}"
                ) from None
        self._started_ns = self.ctx.clock_ns()
        self.set_health(HealthState.STARTING, f"connecting to Motive at {self._where()}")
        self._send_connect(self._started_ns)
        self._task = asyncio.create_task(self._watch(), name=f"driver-{self.name}")

    def _multicast_socket(self) -> socket.socket:
        cfg = self.cfg
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.receive_buffer_bytes)
            sock.bind(("", cfg.data_port))
            mreq = socket.inet_aton(cfg.multicast_group) + socket.inet_aton(cfg.local_address)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        return sock

    async def stop(self) -> None:
        await cancel_and_wait(self._task)
        self._task = None
        if self._cmd is not None and self.server_info is not None:
            self._send(Control(MessageId.DISCONNECT))
        for transport in (self._cmd, self._data):
            if transport is not None:
                transport.close()
        self._cmd = self._data = None
        self.set_health(HealthState.STOPPED, "stopped")

    def _where(self) -> str:
        return f"{self.cfg.server_address}:{self.cfg.command_port}"

    # -- sending ----------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        if self._cmd is None:
            return
        try:
            self._cmd.sendto(encode_packet(msg), self._server)
        except OSError as exc:
            self._on_socket_error(exc)

    def _send_connect(self, now: int) -> None:
        self._last_connect_ns = now
        self.counters["connects_sent"] += 1
        self._send(Connect("hdlr-gateway", Version(0, 1), Version(4, 1)))

    def _request_modeldef(self, now: int) -> None:
        self._last_modeldef_ns = now
        self._send(Control(MessageId.REQUEST_MODELDEF))

    # -- watchdog ---------------------------------------------------------------------------
    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(TICK_S)
            try:
                self._tick(self.ctx.clock_ns())
            except Exception as exc:  # nothing escapes the driver
                self._internal_error(exc)

    def _tick(self, now: int) -> None:
        cfg = self.cfg
        retry_ns = int(cfg.connect_retry_s * 1e9)
        timeout_ns = int(cfg.frame_timeout_ms * 1e6)
        if self._unsupported:
            return
        if self.server_info is None:
            if now - self._last_connect_ns >= retry_ns:
                self._send_connect(now)
            if now - self._started_ns >= timeout_ns:
                self.set_health(
                    HealthState.FAULT,
                    f"no SERVERINFO from Motive at {self._where()} ({self.counters['connects_sent']} CONNECT sent)",
                )
            return
        if not cfg.multicast and now - self._last_keepalive_ns >= int(cfg.keepalive_interval_s * 1e9):
            self._last_keepalive_ns = now
            self._send(Control(MessageId.KEEPALIVE))
        if self.rb_id is None and now - self._last_modeldef_ns >= retry_ns:
            self._request_modeldef(now)
        last = self._last_frame_ns if self._last_frame_ns is not None else self._started_ns
        if now - last > timeout_ns:
            if not self._outage:
                self._outage = True
                self.counters["reconnects"] += 1
            age = "never" if self._last_frame_ns is None else f"for {(now - last) / 1e6:.0f} ms"
            self.set_health(
                HealthState.FAULT,
                f"no frames from Motive at {self._where()} {age} "
                f"(last frame {self.counters['last_frame_number']}); reconnecting",
            )
            if now - self._last_connect_ns >= retry_ns:
                self._send_connect(now)
            return
        if self.rb_id is not None:
            body_last = self._last_body_ns if self._last_body_ns is not None else self._started_ns
            if now - body_last > timeout_ns:
                self.set_health(
                    HealthState.FAULT,
                    f"rigid body {self._rb_label()} not in Motive's frames for "
                    f"{(now - body_last) / 1e6:.0f} ms (occluded or not streamed)",
                )

    # -- receiving --------------------------------------------------------------------------
    def _on_socket_error(self, exc: Exception) -> None:
        self.counters["socket_errors"] += 1
        self._health.errors += 1
        self._log.warning("%s: NatNet socket error: %s", self.name, exc)

    def _internal_error(self, exc: Exception) -> None:
        self.counters["internal_errors"] += 1
        self._health.errors += 1
        self._log.warning("%s: NatNet driver error: %s: %s", self.name, type(exc).__name__, exc)

    def _on_datagram(self, data: bytes, addr: tuple[str, int], multicast_data: bool = False) -> None:
        try:
            self._handle(data, addr, self.ctx.clock_ns(), multicast_data)
        except Exception as exc:  # nothing escapes the driver
            self._internal_error(exc)

    def _handle(self, data: bytes, addr: tuple[str, int], now: int, multicast_data: bool = False) -> None:
        # The group filters multicast frames (Motive may send them from another of its
        # interfaces); on the command socket only the configured server is heard.
        if not multicast_data and addr[0] != self.cfg.server_address:
            self.counters["foreign"] += 1
            return
        if self.version is None and int.from_bytes(data[:2], "little") == MessageId.FRAMEOFDATA:
            self.counters["early_frames"] += 1  # frames before SERVERINFO cannot be decoded yet
            return
        try:
            msg = decode_packet(data, self.version)
        except NatNetDecodeError as exc:
            self.counters["malformed"] += 1
            self._health.errors += 1
            self._log.warning(
                "%s: malformed NatNet packet of %d bytes from %s:%d dropped: %s",
                self.name,
                len(data),
                addr[0],
                addr[1],
                exc,
            )
            return
        if isinstance(msg, FrameOfData):
            self._on_frame(msg, now)
        elif isinstance(msg, ServerInfo):
            self._on_server_info(msg, now)
        elif isinstance(msg, ModelDef):
            self._on_modeldef(msg)
        elif isinstance(msg, (Response, MessageString)):
            self.ctx.logger.debug("%s: Motive says %s", self.name, msg)

    def _on_server_info(self, info: ServerInfo, now: int) -> None:
        try:
            check_stream_version(info.natnet_version)
        except NatNetDecodeError as exc:
            self._unsupported = str(exc)
            self.set_health(HealthState.FAULT, f"{info.app_name} {info.app_version} at {self._where()}: {exc}")
            return
        self._unsupported = None
        first = self.server_info is None or self._outage or info.natnet_version != self.version
        self.server_info, self.version = info, info.natnet_version
        if first:
            self.ctx.logger.info(
                "%s: %s %s at %s streams NatNet %s%s",
                self.name,
                info.app_name,
                info.app_version,
                self._where(),
                info.natnet_version,
                f" (multicast {info.multicast_group}:{info.data_port})" if info.multicast else "",
            )
            self._request_modeldef(now)
            if self.health().state == HealthState.STARTING:
                self.set_health(
                    HealthState.STARTING,
                    f"connected to {info.app_name} {info.app_version}, "
                    f"NatNet {info.natnet_version}; waiting for frames",
                )

    def _on_modeldef(self, model: ModelDef) -> None:
        self.counters["modeldefs"] += 1
        self.rb_names = model.rigid_body_names()
        wanted = self.cfg.rigid_body
        if isinstance(wanted, int):
            return
        ids = [i for i, n in self.rb_names.items() if n == wanted]
        if ids:
            self.rb_id = ids[0]
            return
        self.rb_id = None
        known = ", ".join(f"{n!r} (id {i})" for i, n in sorted(self.rb_names.items())) or "none"
        self.set_health(HealthState.FAULT, f"Motive has no rigid body named {wanted!r}; it streams: {known}")

    def _rb_label(self) -> str:
        name = self.rb_names.get(
            -1 if self.rb_id is None else self.rb_id,
            self.cfg.rigid_body if isinstance(self.cfg.rigid_body, str) else "",
        )
        if len(name) > 24:
            name = name[:23] + "…"
        return f"{name!r} (id {self.rb_id})" if name else f"id {self.rb_id}"

    def _latency_ns(self, frame: FrameOfData) -> int:
        freq = self.server_info.clock_frequency_hz if self.server_info is not None else None
        if not freq or frame.transmit is None or frame.camera_mid_exposure is None:
            return 0
        ticks = frame.transmit - frame.camera_mid_exposure
        if not 0 <= ticks <= freq:  # over a second, or negative: not a latency
            return 0
        return ticks * 1_000_000_000 // freq

    def _on_frame(self, frame: FrameOfData, now: int) -> None:
        c = self.counters
        last = c["last_frame_number"]
        n = frame.frame_number
        if last >= 0 and not self._outage:
            if n <= last and last - n < 10_000 and self._stale_streak < 100:
                c["out_of_order"] += 1  # older than what we have: never overwrite a newer pose
                self._stale_streak += 1
                return
            if last < n <= last + 10_000:
                c["dropped"] += n - last - 1
        self._stale_streak = 0  # (100 stale frames in a row: Motive restarted its numbering)
        c["frames"] += 1
        c["last_frame_number"] = n
        self._last_frame_ns = now
        self._outage = False
        if frame.tracked_models_changed and now - self._last_modeldef_ns > int(self.cfg.connect_retry_s * 1e9):
            self._request_modeldef(now)
        if self.rb_id is None:
            return  # the name is not resolved yet (health says why)
        rb = frame.rigid_body(self.rb_id)
        if rb is None:
            c["missing_body"] += 1
            return
        self._last_body_ns = now
        qx, qy, qz, qw = rb.orientation
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        finite = all(math.isfinite(x) for x in rb.position) and math.isfinite(norm)
        valid = rb.tracking_valid and finite and norm > 0.5
        quaternion = (qw / norm, qx / norm, qy / norm, qz / norm) if finite and norm > 0.5 else (1.0, 0.0, 0.0, 0.0)
        position = rb.position if finite else (0.0, 0.0, 0.0)
        latency = self._latency_ns(frame)
        self.samples += 1
        self.output.write(
            now - latency,
            valid,
            position=position,
            quaternion=quaternion,
            quality=rb.mean_error if math.isfinite(rb.mean_error) else math.inf,
            latency_ns=latency,
            count=self.samples,
        )
        if not rb.tracking_valid:
            c["tracking_invalid"] += 1
        # The health table carries state, detail (120 bytes) and errors: the counters that
        # matter on site go into the detail.
        tally = f"frame {n}; {c['frames']} frames, {c['malformed']} malformed, {c['dropped']} dropped"
        if valid:
            self.set_health(HealthState.OK, f"{self._rb_label()} NatNet {self.version}, {tally}", last_sample_ns=now)
        else:
            why = "tracking lost" if not rb.tracking_valid else "non-finite pose"
            self.set_health(HealthState.DEGRADED, f"{self._rb_label()}: {why}, {tally}", last_sample_ns=now)
