"""A simulated OptiTrack Motive: a NatNet server on the loopback interface.

It speaks the protocol of ``drivers.natnet_protocol`` on two UDP sockets: the command
port answers CONNECT with SERVERINFO, REQUEST_MODELDEF with MODELDEF, KEEPALIVE, echo and
DISCONNECT; the data port streams NatNet 3.0 or 4.1 frames at ``rate_hz`` to every
connected (unicast) client, at the address the client connected from, as Motive does.  A
client that sends nothing for ``client_timeout_s`` is dropped, so a client without
keep-alives stops receiving.

Frames carry the tracked rigid body (from a pose source: the plant's true
``rb_in_mocap`` in the simulation), a second, static "wand" body, the body's markers
(labelled and legacy lists), and Motive's timestamps.  The pose reported is the one of
``latency_ms`` ago, stamped with its time as camera mid-exposure and the send time as
transmit, so a client that subtracts Motive's latency recovers the acquisition time.

Faults: noise, occlusion drop-outs (the body missing from bursts of frames), tracking-
invalid frames, frames lost on the way, and malformed packets -- at random with the
configured probabilities, or on demand (``streaming``, ``tracking_invalid``,
``inject_malformed``, or the ``faults`` callable polled every frame).
"""

from __future__ import annotations

import ipaddress
import logging
import selectors
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from drivers.base import StrictModel
from drivers.natnet_protocol import (
    Connect,
    Control,
    EchoRequest,
    EchoResponse,
    FrameOfData,
    LabeledMarker,
    MarkerSetDescription,
    MessageId,
    ModelDef,
    NatNetDecodeError,
    Request,
    Response,
    RigidBody,
    RigidBodyDescription,
    RigidBodyMarkerDescription,
    ServerInfo,
    Version,
    decode_packet,
    encode_packet,
)

log = logging.getLogger("hdlr.sim.natnet")

CLOCK_HZ = 10_000_000  # the simulated high-resolution clock: 100 ns ticks of CLOCK_MONOTONIC
# The tracked body's markers in its own frame [m] (a boom-tip cluster of four).
MARKER_OFFSETS = np.array([[0.06, 0.0, 0.0], [-0.04, 0.05, 0.0], [-0.03, -0.05, 0.02], [0.0, 0.0, 0.08]])
MARKER_SIZE_M = 0.014
WAND_POSITION = (0.5, 0.0, 0.5)

# (t_ns when the pose was true, position [3], quaternion w-x-y-z [4]) in the mocap frame
PoseSample = tuple[int, np.ndarray, np.ndarray]


class NatNetServerConfig(StrictModel):
    """``sim.natnet`` of the config: the simulated Motive (README "sim.natnet")."""

    address: str = "127.0.0.1"
    command_port: int = Field(default=1510, ge=1, le=65535)
    data_port: int = Field(default=1511, ge=1, le=65535)
    natnet_version: Literal["3.0", "4.1"] = "4.1"
    rate_hz: float = Field(default=120.0, gt=0, le=1000)
    rigid_body_id: int = Field(default=1, ge=0, le=65534)
    rigid_body_name: str = Field(default="boom_tip", min_length=1, max_length=64)
    position_noise_m: float = Field(default=0.0005, ge=0)
    orientation_noise_deg: float = Field(default=0.05, ge=0)
    mean_error_m: float = Field(default=0.0005, ge=0)
    latency_ms: float = Field(default=5.0, ge=0, le=500)
    occlusion_probability: float = Field(default=0.0, ge=0, le=1)  # an occlusion starts in a frame
    occlusion_frames: int = Field(default=3, ge=1, le=10000)  # and lasts this many frames
    invalid_probability: float = Field(default=0.0, ge=0, le=1)  # a frame with tracking invalid
    drop_probability: float = Field(default=0.0, ge=0, le=1)  # a frame lost on the network
    malformed_probability: float = Field(default=0.0, ge=0, le=1)  # a malformed packet instead of a frame
    client_timeout_s: float = Field(default=10.0, gt=0)
    seed: int = 0

    @field_validator("address")
    @classmethod
    def _loopback(cls, value: str) -> str:
        try:
            ok = ipaddress.IPv4Address(value).is_loopback
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"{value!r}: the simulated Motive listens on a loopback address only (127.0.0.1)")
        return value

    @property
    def version(self) -> Version:
        return Version.parse(self.natnet_version)


def _quat_times_small_rotation(q: np.ndarray, half: np.ndarray) -> np.ndarray:
    """q (w-x-y-z) times the rotation of half-angles ``half`` (first order), normalised."""
    w1, x1, y1, z1 = q
    n = np.sqrt(1.0 + half @ half)
    w2, x2, y2, z2 = 1.0 / n, half[0] / n, half[1] / n, half[2] / n
    out = np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
    return out / np.sqrt(out @ out)


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _ticks(t_ns: int) -> int:
    return t_ns // (1_000_000_000 // CLOCK_HZ)


class NatNetServer:
    """One simulated Motive.  ``open()`` binds, ``start()`` serves in a thread, ``close()``."""

    def __init__(
        self,
        cfg: NatNetServerConfig,
        pose_source: Callable[[], PoseSample | None],
        faults: Callable[[], Mapping[str, bool]] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.cfg = cfg
        self.version = cfg.version
        self.pose_source = pose_source
        self.faults = faults
        self.clock_ns = clock_ns
        self.rng = np.random.default_rng(cfg.seed)
        # Faults on demand (any thread may set them).
        self.streaming = True
        self.tracking_invalid = False
        self._malformed_pending = 0
        self._lock = threading.Lock()
        self.clients: dict[tuple[str, int], int] = {}
        self.stats = dict.fromkeys(
            (
                "frames_sent",
                "frames_dropped",
                "frames_occluded",
                "frames_invalid",
                "malformed_sent",
                "connects",
                "modeldefs",
                "keepalives",
                "bad_commands",
                "clients_timed_out",
            ),
            0,
        )
        self.frame_number = 0
        self._history: deque[PoseSample] = deque(maxlen=4096)
        self._occluded_left = 0
        self._t0 = clock_ns()
        sp, so = cfg.position_noise_m, np.radians(cfg.orientation_noise_deg) / 2  # (half angles)
        self._noise_sigma = np.array([sp, sp, sp, so, so, so, 0.2 * cfg.mean_error_m])
        self._noise_mean_error = cfg.mean_error_m
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- lifecycle --------------------------------------------------------------------------
    def open(self) -> NatNetServer:
        cfg = self.cfg
        socks = []
        try:
            for port in (cfg.command_port, cfg.data_port):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((cfg.address, port))
                s.setblocking(False)
        except OSError as exc:
            for s in socks:
                s.close()
            raise OSError(
                exc.errno,
                f"simulated Motive cannot bind {cfg.address} ports {cfg.command_port}/{cfg.data_port}: {exc.strerror}",
            ) from None
        self._cmd, self._data = socks
        return self

    def start(self) -> NatNetServer:
        if self._cmd is None:
            self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve, name="natnet-server", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None

    def __enter__(self) -> NatNetServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def inject_malformed(self, n: int = 1) -> None:
        with self._lock:
            self._malformed_pending += n

    def serve(self, duration_s: float | None = None) -> None:
        """Answer commands and stream frames until ``close()`` (or for ``duration_s``)."""
        if self._cmd is None:
            self.open()
        period = int(1e9 / self.cfg.rate_hz)
        end = None if duration_s is None else self.clock_ns() + int(duration_s * 1e9)
        assert self._cmd is not None  # opened above
        sel = selectors.DefaultSelector()
        sel.register(self._cmd, selectors.EVENT_READ)
        next_ns = self.clock_ns()
        try:
            while not self._stop.is_set():
                now = self.clock_ns()
                if end is not None and now >= end:
                    break
                wait = min(max(next_ns - now, 0) / 1e9, 0.05)
                if sel.select(wait):
                    self._drain_commands()
                now = self.clock_ns()
                if now >= next_ns:
                    try:
                        self._tick(now)
                    except Exception as exc:  # the simulated device keeps running
                        log.exception("simulated Motive: frame failed: %s", exc)
                    next_ns += period
                    if now - next_ns > 10 * period:
                        next_ns = now + period
        finally:
            sel.close()

    # -- command channel --------------------------------------------------------------------
    def _reply(self, msg, addr: tuple[str, int]) -> None:
        if self._cmd is None:  # closed meanwhile
            return
        try:
            self._cmd.sendto(encode_packet(msg, self.version), addr)
        except OSError as exc:
            log.debug("simulated Motive: reply to %s failed: %s", addr, exc)

    def _drain_commands(self) -> None:
        for _ in range(256):  # bounded: frames go out even under a flood of commands
            if self._cmd is None:  # closed meanwhile
                return
            try:
                data, addr = self._cmd.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self._on_command(data, addr)

    def _on_command(self, data: bytes, addr: tuple[str, int]) -> None:
        now = self.clock_ns()
        try:
            msg = decode_packet(data, self.version)
        except NatNetDecodeError as exc:
            self.stats["bad_commands"] += 1
            log.debug("simulated Motive: bad command from %s: %s", addr, exc)
            return
        if isinstance(msg, Connect):
            self.stats["connects"] += 1
            self.clients[addr] = now
            self._reply(self.server_info(), addr)
        elif isinstance(msg, Control) and msg.message_id == MessageId.REQUEST_MODELDEF:
            self.stats["modeldefs"] += 1
            self._reply(self.model_def(), addr)
        elif isinstance(msg, Control) and msg.message_id == MessageId.KEEPALIVE:
            self.stats["keepalives"] += 1
            if addr in self.clients:
                self.clients[addr] = now
        elif isinstance(msg, Control) and msg.message_id == MessageId.DISCONNECT:
            self.clients.pop(addr, None)
        elif isinstance(msg, EchoRequest):
            self._reply(EchoResponse(msg.timestamp, _ticks(now)), addr)
        elif isinstance(msg, Request):
            if msg.command.strip().lower() == "bitstream":
                self._reply(Response(text=f"Bitstream,{self.version}"), addr)
            else:
                self._reply(Control(MessageId.UNRECOGNIZED_REQUEST), addr)
        else:
            self.stats["bad_commands"] += 1

    def server_info(self) -> ServerInfo:
        app = Version(3, 1, 0, 0) if self.version >= (4, 0) else Version(2, 1, 0, 0)
        return ServerInfo(
            "Motive",
            app,
            Version(self.version.major, self.version.minor, 0, 0),
            CLOCK_HZ,
            self.cfg.data_port,
            False,
            "239.255.42.99",
        )

    def model_def(self) -> ModelDef:
        cfg = self.cfg
        names = tuple(f"Marker{i + 1}" for i in range(len(MARKER_OFFSETS)))
        markers = tuple(
            RigidBodyMarkerDescription((float(o[0]), float(o[1]), float(o[2])), 0, n)
            for o, n in zip(MARKER_OFFSETS, names)
        )
        return ModelDef(
            (
                RigidBodyDescription(cfg.rigid_body_name, cfg.rigid_body_id, -1, (0.0, 0.0, 0.0), markers),
                RigidBodyDescription("wand", cfg.rigid_body_id + 1, -1, (0.0, 0.0, 0.0), ()),
                MarkerSetDescription(cfg.rigid_body_name, names),
                MarkerSetDescription("all", tuple(f"{cfg.rigid_body_name}_{i + 1}" for i in range(len(names)))),
            )
        )

    # -- data stream ------------------------------------------------------------------------
    def _exposure_sample(self, now: int) -> PoseSample | None:
        sample = self.pose_source()
        if sample is not None and (not self._history or sample[0] > self._history[-1][0]):
            self._history.append(sample)
        exposure = now - int(self.cfg.latency_ms * 1e6)
        chosen = None
        while self._history and self._history[0][0] <= exposure:
            chosen = self._history.popleft()
        if chosen is not None:
            self._history.appendleft(chosen)  # keep it: the next frame may need it again
        return chosen

    def _tick(self, now: int) -> None:
        sample = self._exposure_sample(now)
        self.frame_number += 1
        timeout = int(self.cfg.client_timeout_s * 1e9)
        for addr in [a for a, seen in self.clients.items() if now - seen > timeout]:
            del self.clients[addr]
            self.stats["clients_timed_out"] += 1
        stop, invalid = not self.streaming, self.tracking_invalid
        flood = False
        if self.faults is not None:
            f = self.faults()
            stop, invalid = stop or bool(f.get("stop")), invalid or bool(f.get("invalid"))
            flood = bool(f.get("malformed"))  # a flood: every frame malformed, 4 packets each
        if stop or not self.clients or sample is None:
            return
        if self.rng.random() < self.cfg.drop_probability:
            self.stats["frames_dropped"] += 1
            return
        with self._lock:
            malformed = self._malformed_pending > 0
            if malformed:
                self._malformed_pending -= 1
        packets = []
        if flood or malformed or self.rng.random() < self.cfg.malformed_probability:
            for _ in range(4 if flood else 1):
                packets.append(self.malformed_packet(self.frame(now, sample, invalid)))
                self.stats["malformed_sent"] += 1
        else:
            packets.append(encode_packet(self.frame(now, sample, invalid), self.version))
            self.stats["frames_sent"] += 1
        data_socket = self._data
        if data_socket is None:  # closed meanwhile
            return
        for addr in list(self.clients):
            for packet in packets:
                try:
                    data_socket.sendto(packet, addr)
                except OSError as exc:
                    log.debug("simulated Motive: frame to %s failed: %s", addr, exc)

    def frame(self, now: int, sample: PoseSample, invalid: bool = False) -> FrameOfData:
        cfg, rng = self.cfg, self.rng
        t_exposure, p_true, q_true = sample
        if self._occluded_left > 0:
            self._occluded_left -= 1
            occluded = True
        else:
            occluded = rng.random() < cfg.occlusion_probability
            if occluded:
                self._occluded_left = cfg.occlusion_frames - 1
        tracked = not invalid and not rng.random() < cfg.invalid_probability
        bodies, labeled = [], []
        if occluded:
            self.stats["frames_occluded"] += 1
        elif not tracked:
            self.stats["frames_invalid"] += 1
            bodies.append(RigidBody(cfg.rigid_body_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 0))
        else:
            noise = rng.normal(0.0, self._noise_sigma)
            noise[6] += self._noise_mean_error
            p = np.asarray(p_true, float) + noise[:3]
            q = _quat_times_small_rotation(np.asarray(q_true, float), noise[3:])
            mean_error = abs(float(noise[6])) if cfg.mean_error_m > 0 else 0.0
            bodies.append(
                RigidBody(
                    cfg.rigid_body_id,
                    tuple(p.tolist()),
                    (float(q[1]), float(q[2]), float(q[3]), float(q[0])),
                    mean_error,
                    1,
                )
            )
            world = p + MARKER_OFFSETS @ _rotation(q).T
            for k, m in enumerate(world.tolist()):
                labeled.append(
                    LabeledMarker((cfg.rigid_body_id << 16) | (k + 1), tuple(m), MARKER_SIZE_M, 0x0A, mean_error)
                )
        bodies.append(RigidBody(cfg.rigid_body_id + 1, WAND_POSITION, (0.0, 0.0, 0.0, 1.0), 0.0002, 1))
        wall = time.time()
        precise = (int(wall), int((wall % 1.0) * 2**32)) if self.version >= (4, 0) else (None, None)
        hires = self.version.major >= 3
        return FrameOfData(
            frame_number=self.frame_number,
            unlabeled_markers=tuple(m.position for m in labeled),
            rigid_bodies=tuple(bodies),
            labeled_markers=tuple(labeled),
            timestamp=(t_exposure - self._t0) / 1e9,
            camera_mid_exposure=_ticks(t_exposure) if hires else None,
            camera_data_received=_ticks(t_exposure + (now - t_exposure) // 3) if hires else None,
            transmit=_ticks(now) if hires else None,
            precision_timestamp_s=precise[0],
            precision_timestamp_frac=precise[1],
        )

    def malformed_packet(self, frame: FrameOfData) -> bytes:
        """A packet no NatNet decoder may accept: truncated, lying, huge counts or garbage."""
        good = encode_packet(frame, self.version)
        kind = int(self.rng.integers(4))
        if kind == 0:  # truncated in flight: the header still claims the whole payload
            return good[: int(self.rng.integers(4, len(good)))]
        if kind == 1:  # the header claims more than was sent
            return struct.pack("<HH", MessageId.FRAMEOFDATA, len(good) - 4 + 1 + int(self.rng.integers(64))) + good[4:]
        if kind == 2:  # a count of 2**31 - 1 markers in the legacy marker list
            bad = bytearray(good)
            at = 4 + 4 + 4 + (4 if self.version >= (4, 1) else 0)  # frame number, marker sets [, bytes]
            bad[at : at + 4] = struct.pack("<i", 0x7FFFFFFF)
            return bytes(bad)
        garbage = self.rng.integers(0, 256, int(self.rng.integers(8, 200)), dtype=np.uint8).tobytes()
        packet = struct.pack("<HH", MessageId.FRAMEOFDATA, len(garbage)) + garbage
        try:
            decode_packet(packet, self.version)
        except NatNetDecodeError:
            return packet
        return good[:-1]  # (random bytes that happened to decode: truncate a good one instead)


class MovingPose:
    """A pose source for tests and stand-alone runs: a circle in the mocap frame, a function
    of the clock, so a client can check the acquisition time it derived (``at(t_ns)``)."""

    def __init__(
        self,
        centre=(1.0, 1.2, -0.5),
        radius_m: float = 0.3,
        period_s: float = 4.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.centre, self.radius, self.omega = np.asarray(centre, float), radius_m, 2 * np.pi / period_s
        self.clock_ns = clock_ns

    def at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        a = self.omega * (t_ns * 1e-9)
        p = self.centre + self.radius * np.array([np.cos(a), 0.0, np.sin(a)])
        q = np.array([np.cos(a / 2), 0.0, np.sin(a / 2), 0.0])  # about y, Motive's up axis
        return p, q

    def __call__(self) -> PoseSample:
        t = self.clock_ns()
        p, q = self.at(t)
        return t, p, q


def serve_standalone(config: dict, control=None, duration_s: float = 60.0) -> None:
    """Entry point of a server process (tests): a ``MovingPose`` body, commands from a
    ``multiprocessing`` connection: {"streaming": bool}, {"tracking_invalid": bool},
    {"malformed": n}, {"stats": True} (answered with the stats), {"quit": True}."""
    server = NatNetServer(NatNetServerConfig.model_validate(config), MovingPose()).start()
    if control is not None:
        control.send({"ready": True, "ports": (server.cfg.command_port, server.cfg.data_port)})
    deadline = time.monotonic() + duration_s
    try:
        while time.monotonic() < deadline:
            if control is None:
                time.sleep(0.05)
                continue
            if not control.poll(0.05):
                continue
            cmd = control.recv()
            if cmd.get("quit"):
                break
            if "streaming" in cmd:
                server.streaming = bool(cmd["streaming"])
            if "tracking_invalid" in cmd:
                server.tracking_invalid = bool(cmd["tracking_invalid"])
            if "malformed" in cmd:
                server.inject_malformed(int(cmd["malformed"]))
            control.send(
                {"stats": dict(server.stats), "frame_number": server.frame_number, "clients": len(server.clients)}
            )
    finally:
        server.close()
