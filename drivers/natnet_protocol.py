"""The NatNet wire format of OptiTrack Motive: pure decode and encode of UDP payloads.

Every packet is ``message id (u16) | payload size (u16) | payload``, little-endian.  The
layout of a frame (FRAMEOFDATA) and of the model definitions (MODELDEF) depends on the
NatNet version of the stream, which the client learns from SERVERINFO; the decoder
handles 2.0 to 4.x:

- 2.x: rigid bodies carry their markers; mean error (2.0), tracking flag (2.6), skeletons
  (2.1), labelled markers (2.3, flags 2.6), double timestamp (2.7), force plates (2.9),
  devices (2.11);
- 3.0: marker residuals, the three high-resolution camera timestamps, rigid-body markers
  moved to MODELDEF;
- 4.0: the precision timestamp, marker names in rigid-body descriptions;
- 4.1: assets, and a byte count after every list's count (and after every MODELDEF
  dataset's type), which the decoder checks against what the items took.

Bounds are checked before anything is read or allocated: every count is checked against
the bytes left (a count claiming 2**31 markers fails at once), strings must end within
their field, and a section that overruns its packet or its 4.1 byte count is an error.
Whatever is wrong, the decoder raises ``NatNetDecodeError`` and nothing else.  Shared by
the driver (``drivers.natnet``), the simulated server and the ``natnet dump`` tool.
"""

from __future__ import annotations

import enum
import socket
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

HEADER = struct.Struct("<HH")
MAX_PAYLOAD = 0xFFFF  # the header's size field is 16 bits
NAME_BYTES = 256  # szName of SERVERINFO / CONNECT
MAX_STRING = 256  # longest NUL-terminated name accepted inside a frame or MODELDEF
TRACKING_VALID = 0x01  # rigid-body params bit 0


class NatNetDecodeError(ValueError):
    """A NatNet packet is truncated, oversized or malformed (the message says where)."""


class MessageId(enum.IntEnum):
    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECTBYTIMEOUT = 11
    ECHOREQUEST = 12
    ECHORESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100


class Version(NamedTuple):
    major: int
    minor: int
    build: int = 0
    revision: int = 0

    def __str__(self) -> str:
        tail = f".{self.build}.{self.revision}" if (self.build or self.revision) else ""
        return f"{self.major}.{self.minor}{tail}"

    @classmethod
    def parse(cls, text: str) -> Version:
        try:
            parts = [int(p) for p in str(text).split(".")]
        except ValueError:
            raise ValueError(f"NatNet version {text!r} is not like '3.0' or '4.1'") from None
        if not 2 <= len(parts) <= 4 or any(not 0 <= p <= 255 for p in parts):
            raise ValueError(f"NatNet version {text!r} is not like '3.0' or '4.1'")
        return cls(*parts)


def check_stream_version(version: Version | None) -> Version:
    if version is None:
        raise NatNetDecodeError("stream version unknown: no SERVERINFO seen yet (give the NatNet version)")
    if not (2, 0) <= (version.major, version.minor) < (5, 0):
        raise NatNetDecodeError(f"NatNet {version} is not supported (2.0 to 4.x are)")
    return version


Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # qx, qy, qz, qw as Motive sends it


# -- frame of data ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class MarkerSet:
    name: str
    markers: tuple[Vec3, ...] = ()


@dataclass(frozen=True, slots=True)
class RigidBodyMarker:
    """A marker inside a NatNet 2.x rigid body (3.0+ sends them in MODELDEF only)."""

    id: int
    position: Vec3
    size: float


@dataclass(frozen=True, slots=True)
class RigidBody:
    id: int
    position: Vec3
    orientation: Quat
    mean_error: float = 0.0  # Motive's mean marker error [m]
    params: int = TRACKING_VALID  # before 2.6 there is no flag: taken as tracked
    markers: tuple[RigidBodyMarker, ...] = ()  # NatNet < 3.0 only

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & TRACKING_VALID)


@dataclass(frozen=True, slots=True)
class Skeleton:
    id: int
    rigid_bodies: tuple[RigidBody, ...] = ()


@dataclass(frozen=True, slots=True)
class AssetRigidBody:
    id: int
    position: Vec3
    orientation: Quat
    mean_error: float = 0.0
    params: int = TRACKING_VALID


@dataclass(frozen=True, slots=True)
class AssetMarker:
    id: int
    position: Vec3
    size: float = 0.0
    params: int = 0
    residual: float = 0.0


@dataclass(frozen=True, slots=True)
class Asset:
    id: int
    rigid_bodies: tuple[AssetRigidBody, ...] = ()
    markers: tuple[AssetMarker, ...] = ()


@dataclass(frozen=True, slots=True)
class LabeledMarker:
    id: int  # model id << 16 | marker id
    position: Vec3
    size: float = 0.0
    params: int = 0  # 0x01 occluded, 0x02 point-cloud solved, 0x04 model solved, 0x10 unlabelled
    residual: float = 0.0  # [m], NatNet 3.0+

    @property
    def model_id(self) -> int:
        return (self.id >> 16) & 0xFFFF

    @property
    def marker_id(self) -> int:
        return self.id & 0xFFFF


@dataclass(frozen=True, slots=True)
class AnalogDevice:
    """A force plate or a device: channels of samples taken during the frame."""

    id: int
    channels: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True, slots=True)
class FrameOfData:
    frame_number: int
    marker_sets: tuple[MarkerSet, ...] = ()
    unlabeled_markers: tuple[Vec3, ...] = ()  # the legacy "other markers" list
    rigid_bodies: tuple[RigidBody, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogDevice, ...] = ()
    devices: tuple[AnalogDevice, ...] = ()
    timecode: int = 0
    timecode_subframe: int = 0
    timestamp: float = 0.0  # [s] since Motive started
    # NatNet 3.0+: high-resolution clock ticks (SERVERINFO gives the tick frequency).
    camera_mid_exposure: int | None = None
    camera_data_received: int | None = None
    transmit: int | None = None
    # NatNet 4.0+: the precision timestamp (PTP when Motive has it, else 0).
    precision_timestamp_s: int | None = None
    precision_timestamp_frac: int | None = None
    params: int = 0  # 0x01 recording, 0x02 tracked models changed

    @property
    def is_recording(self) -> bool:
        return bool(self.params & 0x01)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & 0x02)

    def rigid_body(self, rb_id: int) -> RigidBody | None:
        for rb in self.rigid_bodies:
            if rb.id == rb_id:
                return rb
        return None


# -- model definitions --------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class RigidBodyMarkerDescription:
    position: Vec3
    active_label: int = 0
    name: str = ""  # NatNet 4.0+


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    markers: tuple[RigidBodyMarkerDescription, ...] = ()  # NatNet 3.0+


@dataclass(frozen=True, slots=True)
class SkeletonDescription:
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()


@dataclass(frozen=True, slots=True)
class ForcePlateDescription:
    id: int
    serial: str
    width: float
    length: float
    origin: Vec3
    calibration_matrix: tuple[tuple[float, ...], ...]  # 12 x 12
    corners: tuple[Vec3, ...]  # 4
    plate_type: int
    channel_data_type: int
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class DeviceDescription:
    id: int
    name: str
    serial: str
    device_type: int
    channel_data_type: int
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class CameraDescription:
    name: str
    position: Vec3
    orientation: Quat


@dataclass(frozen=True, slots=True)
class MarkerDescription:
    name: str
    id: int
    position: Vec3
    size: float
    params: int


@dataclass(frozen=True, slots=True)
class AssetDescription:
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()
    markers: tuple[MarkerDescription, ...] = ()


@dataclass(frozen=True, slots=True)
class UnknownDescription:
    """A 4.1+ dataset of a type this decoder does not know, skipped by its byte count."""

    data_type: int
    raw: bytes


Description = (
    MarkerSetDescription
    | RigidBodyDescription
    | SkeletonDescription
    | ForcePlateDescription
    | DeviceDescription
    | CameraDescription
    | AssetDescription
    | UnknownDescription
)


@dataclass(frozen=True, slots=True)
class ModelDef:
    descriptions: tuple[Description, ...] = ()

    def rigid_body_names(self) -> dict[int, str]:
        """Rigid-body id -> name, of the top-level rigid bodies."""
        return {d.id: d.name for d in self.descriptions if isinstance(d, RigidBodyDescription)}


# -- command channel ----------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Connect:
    app_name: str = "hdlr-gateway"
    app_version: Version = Version(0, 0)
    natnet_version: Version = Version(0, 0)  # the version the client would like
    extra: bytes = b""


@dataclass(frozen=True, slots=True)
class ServerInfo:
    app_name: str
    app_version: Version
    natnet_version: Version
    # NatNet 3.0+ (absent in 2.x packets):
    clock_frequency_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None


@dataclass(frozen=True, slots=True)
class Request:
    command: str = ""


@dataclass(frozen=True, slots=True)
class Response:
    code: int | None = None
    text: str | None = None


@dataclass(frozen=True, slots=True)
class MessageString:
    text: str = ""


@dataclass(frozen=True, slots=True)
class Control:
    """A message without a payload: REQUEST_MODELDEF, KEEPALIVE, DISCONNECT, ..."""

    message_id: int


@dataclass(frozen=True, slots=True)
class EchoRequest:
    timestamp: int


@dataclass(frozen=True, slots=True)
class EchoResponse:
    request_timestamp: int
    received_timestamp: int  # server high-resolution ticks


@dataclass(frozen=True, slots=True)
class UnknownMessage:
    message_id: int
    payload: bytes


Message = (
    Connect
    | ServerInfo
    | Request
    | Response
    | MessageString
    | Control
    | EchoRequest
    | EchoResponse
    | ModelDef
    | FrameOfData
    | UnknownMessage
)
CONTROL_IDS = frozenset(
    {
        MessageId.REQUEST_MODELDEF,
        MessageId.REQUEST_FRAMEOFDATA,
        MessageId.DISCONNECT,
        MessageId.KEEPALIVE,
        MessageId.DISCONNECTBYTIMEOUT,
        MessageId.DISCOVERY,
        MessageId.UNRECOGNIZED_REQUEST,
    }
)


# -- reading ------------------------------------------------------------------------------
_I16, _U16, _I32, _U32, _U64 = (struct.Struct(f) for f in ("<h", "<H", "<i", "<I", "<Q"))
_F32, _F64, _V3, _V4 = (struct.Struct(f) for f in ("<f", "<d", "<3f", "<4f"))
_U8, _B4 = struct.Struct("<B"), struct.Struct("<4B")


class _Reader:
    """A cursor over ``data[pos:end]`` that refuses to read past ``end``."""

    __slots__ = ("data", "pos", "end")

    def __init__(self, data: bytes, pos: int = 0, end: int | None = None) -> None:
        self.data = data
        self.pos = pos
        self.end = len(data) if end is None else end

    @property
    def left(self) -> int:
        return self.end - self.pos

    def _take(self, st: struct.Struct, what: str) -> tuple:
        if self.end - self.pos < st.size:
            raise NatNetDecodeError(
                f"{what}: truncated at byte {self.pos}: needs {st.size} bytes, {self.end - self.pos} left"
            )
        value = st.unpack_from(self.data, self.pos)
        self.pos += st.size
        return value

    def i16(self, what: str) -> int:
        return self._take(_I16, what)[0]

    def u16(self, what: str) -> int:
        return self._take(_U16, what)[0]

    def i32(self, what: str) -> int:
        return self._take(_I32, what)[0]

    def u32(self, what: str) -> int:
        return self._take(_U32, what)[0]

    def u64(self, what: str) -> int:
        return self._take(_U64, what)[0]

    def f32(self, what: str) -> float:
        return self._take(_F32, what)[0]

    def f64(self, what: str) -> float:
        return self._take(_F64, what)[0]

    def vec3(self, what: str) -> Vec3:
        return self._take(_V3, what)

    def quat(self, what: str) -> Quat:
        return self._take(_V4, what)

    def version(self, what: str) -> Version:
        return Version(*self._take(_B4, what))

    def count(self, what: str, min_item_bytes: int) -> int:
        """A list's item count, refused unless that many items could fit in what is left."""
        n = self.i32(f"{what} count")
        if n < 0:
            raise NatNetDecodeError(f"{what} count {n} at byte {self.pos - 4} is negative")
        if n * min_item_bytes > self.left:
            raise NatNetDecodeError(
                f"{what} count {n} at byte {self.pos - 4} cannot fit: {n} items need at "
                f"least {n * min_item_bytes} bytes, {self.left} left"
            )
        return n

    def cstring(self, what: str, max_len: int = MAX_STRING) -> str:
        stop = min(self.end, self.pos + max_len + 1)
        nul = self.data.find(b"\0", self.pos, stop)
        if nul < 0:
            raise NatNetDecodeError(f"{what}: no string terminator within {stop - self.pos} bytes at byte {self.pos}")
        text = self.data[self.pos : nul].decode("utf-8", "replace")
        self.pos = nul + 1
        return text

    def fixed_string(self, n: int, what: str) -> str:
        if self.left < n:
            raise NatNetDecodeError(f"{what}: truncated at byte {self.pos}: needs {n} bytes, {self.left} left")
        raw = self.data[self.pos : self.pos + n]
        self.pos += n
        return raw.split(b"\0", 1)[0].decode("utf-8", "replace")

    def bytes(self, n: int, what: str) -> bytes:
        if n < 0 or self.left < n:
            raise NatNetDecodeError(f"{what}: truncated at byte {self.pos}: needs {n} bytes, {self.left} left")
        raw = self.data[self.pos : self.pos + n]
        self.pos += n
        return raw

    def section(self, nbytes: int, what: str) -> _Reader:
        """A sub-reader of the next ``nbytes`` (a 4.1 byte count), advancing past them."""
        if nbytes < 0 or nbytes > self.left:
            raise NatNetDecodeError(
                f"{what}: byte count {nbytes} at byte {self.pos - 4} exceeds the {self.left} bytes left"
            )
        sub = _Reader(self.data, self.pos, self.pos + nbytes)
        self.pos += nbytes
        return sub


def _at_least(v: Version, major: int, minor: int) -> bool:
    return (v.major, v.minor) >= (major, minor)


def _read_list(r: _Reader, v: Version, what: str, min_item: int, item: Callable[[_Reader], Any]) -> tuple:
    """``count [byte count (4.1+)] items``; with a byte count the items must fill it exactly."""
    if not _at_least(v, 4, 1):
        return tuple(item(r) for _ in range(r.count(what, min_item)))
    n = r.i32(f"{what} count")
    if n < 0:
        raise NatNetDecodeError(f"{what} count {n} at byte {r.pos - 4} is negative")
    nbytes = r.i32(f"{what} byte count")
    sub = r.section(nbytes, what)
    if n * min_item > nbytes:
        raise NatNetDecodeError(f"{what} count {n} cannot fit in its byte count {nbytes}")
    items = tuple(item(sub) for _ in range(n))
    if sub.left:
        raise NatNetDecodeError(f"{what}: byte count {nbytes}, but the {n} items took {nbytes - sub.left}")
    return items


def _rb_min_bytes(v: Version) -> int:
    return 32 + (4 if v.major < 3 else 0) + 4 + (2 if _at_least(v, 2, 6) else 0)


def _labeled_min_bytes(v: Version) -> int:
    return 20 + (2 if _at_least(v, 2, 6) else 0) + (4 if v.major >= 3 else 0)


_RB3 = struct.Struct("<i3f4ffh")  # a 3.0+ rigid body in one piece
_LM3 = struct.Struct("<i3ffhf")  # a 3.0+ labelled marker


def _read_rigid_body(r: _Reader, v: Version) -> RigidBody:
    if v.major >= 3:
        i, x, y, z, qx, qy, qz, qw, err, params = r._take(_RB3, "rigid body")
        return RigidBody(i, (x, y, z), (qx, qy, qz, qw), err, params)
    rb_id = r.i32("rigid body id")
    pos, rot = r.vec3("rigid body position"), r.quat("rigid body orientation")
    markers: tuple[RigidBodyMarker, ...] = ()
    if v.major < 3:
        n = r.count("rigid body markers", 20)
        positions = [r.vec3("rigid body marker position") for _ in range(n)]
        ids = [r.i32("rigid body marker id") for _ in range(n)]
        sizes = [r.f32("rigid body marker size") for _ in range(n)]
        markers = tuple(RigidBodyMarker(i, p, s) for p, i, s in zip(positions, ids, sizes))
    mean_error = r.f32("rigid body mean error")
    params = r.i16("rigid body params") if _at_least(v, 2, 6) else TRACKING_VALID
    return RigidBody(rb_id, pos, rot, mean_error, params, markers)


def _read_analog(r: _Reader, what: str) -> AnalogDevice:
    dev_id = r.i32(f"{what} id")
    channels = []
    for _ in range(r.count(f"{what} channels", 4)):
        n = r.count(f"{what} channel frames", 4)
        channels.append(tuple(r.f32(f"{what} sample") for _ in range(n)))
    return AnalogDevice(dev_id, tuple(channels))


def _read_asset(r: _Reader) -> Asset:
    asset_id = r.i32("asset id")
    rbs = tuple(
        AssetRigidBody(
            r.i32("asset rigid body id"),
            r.vec3("asset rigid body position"),
            r.quat("asset rigid body orientation"),
            r.f32("asset rigid body mean error"),
            r.i16("asset rigid body params"),
        )
        for _ in range(r.count("asset rigid bodies", 38))
    )
    markers = tuple(
        AssetMarker(
            r.i32("asset marker id"),
            r.vec3("asset marker position"),
            r.f32("asset marker size"),
            r.i16("asset marker params"),
            r.f32("asset marker residual"),
        )
        for _ in range(r.count("asset markers", 26))
    )
    return Asset(asset_id, rbs, markers)


def _read_labeled(r: _Reader, v: Version) -> LabeledMarker:
    if v.major >= 3:
        i, x, y, z, size, params, residual = r._take(_LM3, "labeled marker")
        return LabeledMarker(i, (x, y, z), size, params, residual)
    lm_id, pos, size = r.i32("labeled marker id"), r.vec3("labeled marker position"), r.f32("labeled marker size")
    params = r.i16("labeled marker params") if _at_least(v, 2, 6) else 0
    residual = r.f32("labeled marker residual") if v.major >= 3 else 0.0
    return LabeledMarker(lm_id, pos, size, params, residual)


def decode_frame(payload: bytes, version: Version | None) -> FrameOfData:
    """FRAMEOFDATA payload (without the 4-byte header) of a stream of ``version``."""
    v = check_stream_version(version)
    r = _Reader(payload)
    frame_number = r.i32("frame number")
    marker_sets = _read_list(
        r,
        v,
        "marker sets",
        5,
        lambda r: MarkerSet(
            r.cstring("marker set name"),
            tuple(r.vec3("marker set marker") for _ in range(r.count("marker set markers", 12))),
        ),
    )
    unlabeled = _read_list(r, v, "unlabeled markers", 12, lambda r: r.vec3("unlabeled marker"))
    rigid_bodies = _read_list(r, v, "rigid bodies", _rb_min_bytes(v), lambda r: _read_rigid_body(r, v))
    skeletons: tuple = ()
    if _at_least(v, 2, 1):
        skeletons = _read_list(
            r,
            v,
            "skeletons",
            8,
            lambda r: Skeleton(
                r.i32("skeleton id"),
                tuple(_read_rigid_body(r, v) for _ in range(r.count("skeleton rigid bodies", _rb_min_bytes(v)))),
            ),
        )
    assets = _read_list(r, v, "assets", 12, _read_asset) if _at_least(v, 4, 1) else ()
    labeled = (
        _read_list(r, v, "labeled markers", _labeled_min_bytes(v), lambda r: _read_labeled(r, v))
        if _at_least(v, 2, 3)
        else ()
    )
    force_plates = (
        _read_list(r, v, "force plates", 8, lambda r: _read_analog(r, "force plate")) if _at_least(v, 2, 9) else ()
    )
    devices = _read_list(r, v, "devices", 8, lambda r: _read_analog(r, "device")) if _at_least(v, 2, 11) else ()
    timecode, subframe = r.u32("timecode"), r.u32("timecode subframe")
    timestamp = r.f64("timestamp") if _at_least(v, 2, 7) else r.f32("timestamp")
    stamps: tuple[int | None, ...] = (None, None, None)
    if v.major >= 3:
        stamps = (
            r.u64("camera mid-exposure timestamp"),
            r.u64("camera data received timestamp"),
            r.u64("transmit timestamp"),
        )
    precision: tuple[int | None, int | None] = (None, None)
    if v.major >= 4:
        precision = (r.u32("precision timestamp seconds"), r.u32("precision timestamp fraction"))
    params = r.i16("frame params")
    if r.left >= 4:
        r.i32("end-of-data tag")  # Motive ends a frame with a 32-bit zero
    return FrameOfData(
        frame_number,
        marker_sets,
        unlabeled,
        rigid_bodies,
        skeletons,
        assets,
        labeled,
        force_plates,
        devices,
        timecode,
        subframe,
        timestamp,
        stamps[0],
        stamps[1],
        stamps[2],
        precision[0],
        precision[1],
        params,
    )


def _read_rb_description(r: _Reader, v: Version) -> RigidBodyDescription:
    name = r.cstring("rigid body name")
    rb_id, parent, offset = r.i32("rigid body id"), r.i32("rigid body parent id"), r.vec3("rigid body offset")
    markers: tuple[RigidBodyMarkerDescription, ...] = ()
    if v.major >= 3:
        n = r.count("rigid body description markers", 16 + (1 if v.major >= 4 else 0))
        positions = [r.vec3("rigid body marker offset") for _ in range(n)]
        labels = [r.i32("rigid body marker active label") for _ in range(n)]
        names = [r.cstring("rigid body marker name") for _ in range(n)] if v.major >= 4 else [""] * n
        markers = tuple(RigidBodyMarkerDescription(p, a, s) for p, a, s in zip(positions, labels, names))
    return RigidBodyDescription(name, rb_id, parent, offset, markers)


def _read_names(r: _Reader, what: str) -> tuple[str, ...]:
    return tuple(r.cstring(what) for _ in range(r.count(what, 1)))


def _read_description(r: _Reader, v: Version, data_type: int) -> Description:
    if data_type == 0:
        return MarkerSetDescription(r.cstring("marker set name"), _read_names(r, "marker set marker names"))
    if data_type == 1:
        return _read_rb_description(r, v)
    if data_type == 2:
        name, sk_id = r.cstring("skeleton name"), r.i32("skeleton id")
        n = r.count("skeleton bones", 21)
        return SkeletonDescription(name, sk_id, tuple(_read_rb_description(r, v) for _ in range(n)))
    if data_type == 3:
        fp_id, serial = r.i32("force plate id"), r.cstring("force plate serial")
        width, length, origin = r.f32("force plate width"), r.f32("force plate length"), r.vec3("force plate origin")
        cal = tuple(tuple(r.f32("force plate calibration") for _ in range(12)) for _ in range(12))
        corners = tuple(r.vec3("force plate corner") for _ in range(4))
        plate_type, data_type_ = r.i32("force plate type"), r.i32("force plate channel data type")
        return ForcePlateDescription(
            fp_id,
            serial,
            width,
            length,
            origin,
            cal,
            corners,
            plate_type,
            data_type_,
            _read_names(r, "force plate channel names"),
        )
    if data_type == 4:
        dev_id, name, serial = r.i32("device id"), r.cstring("device name"), r.cstring("device serial")
        dev_type, data_type_ = r.i32("device type"), r.i32("device channel data type")
        return DeviceDescription(dev_id, name, serial, dev_type, data_type_, _read_names(r, "device channel names"))
    if data_type == 5:
        return CameraDescription(r.cstring("camera name"), r.vec3("camera position"), r.quat("camera orientation"))
    if data_type == 6:
        name, asset_type, asset_id = r.cstring("asset name"), r.i32("asset type"), r.i32("asset id")
        rbs = tuple(_read_rb_description(r, v) for _ in range(r.count("asset rigid bodies", 21)))
        markers = tuple(
            MarkerDescription(
                r.cstring("asset marker name"),
                r.i32("asset marker id"),
                r.vec3("asset marker position"),
                r.f32("asset marker size"),
                r.i16("asset marker params"),
            )
            for _ in range(r.count("asset markers", 23))
        )
        return AssetDescription(name, asset_type, asset_id, rbs, markers)
    if _at_least(v, 4, 1):
        return UnknownDescription(data_type, r.bytes(r.left, "unknown dataset"))
    raise NatNetDecodeError(f"MODELDEF dataset type {data_type} is unknown (0-6 are defined)")


def decode_modeldef(payload: bytes, version: Version | None) -> ModelDef:
    v = check_stream_version(version)
    r = _Reader(payload)
    out = []
    for i in range(r.count("MODELDEF datasets", 8)):
        data_type = r.i32(f"dataset {i} type")
        if _at_least(v, 4, 1):
            sub = r.section(r.i32(f"dataset {i} byte count"), f"dataset {i}")
            out.append(_read_description(sub, v, data_type))
            if sub.left:
                raise NatNetDecodeError(f"dataset {i} (type {data_type}) ends {sub.left} bytes before its byte count")
        else:
            out.append(_read_description(r, v, data_type))
    return ModelDef(tuple(out))


def decode_server_info(payload: bytes) -> ServerInfo:
    r = _Reader(payload)
    name = r.fixed_string(NAME_BYTES, "server name")
    app, natnet = r.version("server version"), r.version("NatNet version")
    if r.left < 15:  # NatNet 2.x: no connection info
        return ServerInfo(name, app, natnet)
    freq, port, multicast = r.u64("clock frequency"), r.u16("data port"), r._take(_U8, "multicast")[0]
    group = socket.inet_ntoa(r.bytes(4, "multicast group"))
    return ServerInfo(name, app, natnet, freq, port, bool(multicast), group)


def decode_connect(payload: bytes) -> Connect:
    if len(payload) >= NAME_BYTES + 8:
        r = _Reader(payload)
        name = r.fixed_string(NAME_BYTES, "client name")
        app, natnet = r.version("client version"), r.version("client NatNet version")
        return Connect(name, app, natnet, payload[r.pos :])
    return Connect(payload.split(b"\0", 1)[0].decode("utf-8", "replace"), extra=b"")


def _text(payload: bytes) -> str:
    return payload.split(b"\0", 1)[0].decode("utf-8", "replace")


def decode_packet(data: bytes | bytearray | memoryview, version: Version | None = None) -> Message:
    """One UDP payload -> its message.  ``version`` is the stream's NatNet version (from
    SERVERINFO), needed for FRAMEOFDATA and MODELDEF only.  Raises ``NatNetDecodeError``."""
    data = bytes(data)
    if len(data) < HEADER.size:
        raise NatNetDecodeError(f"packet of {len(data)} bytes is shorter than the 4-byte header")
    if len(data) > HEADER.size + MAX_PAYLOAD:
        raise NatNetDecodeError(
            f"packet of {len(data)} bytes exceeds the largest NatNet packet ({HEADER.size + MAX_PAYLOAD})"
        )
    message_id, size = HEADER.unpack_from(data)
    if size > len(data) - HEADER.size:
        raise NatNetDecodeError(
            f"{message_name(message_id)}: header says {size} payload bytes, packet has "
            f"{len(data) - HEADER.size} (truncated)"
        )
    payload = data[HEADER.size : HEADER.size + size]
    try:
        return _decode_payload(message_id, payload, version)
    except NatNetDecodeError as exc:
        raise NatNetDecodeError(f"{message_name(message_id)}: {exc}") from None
    except (struct.error, ValueError, OSError, IndexError) as exc:  # should not happen: bounds come first
        raise NatNetDecodeError(f"message {message_id}: {type(exc).__name__}: {exc}") from None


def _decode_payload(message_id: int, payload: bytes, version: Version | None) -> Message:
    if message_id == MessageId.FRAMEOFDATA:
        return decode_frame(payload, version)
    if message_id == MessageId.MODELDEF:
        return decode_modeldef(payload, version)
    if message_id == MessageId.SERVERINFO:
        return decode_server_info(payload)
    if message_id == MessageId.CONNECT:
        return decode_connect(payload)
    if message_id == MessageId.REQUEST:
        return Request(_text(payload))
    if message_id == MessageId.RESPONSE:
        if len(payload) == 4:
            return Response(code=_I32.unpack(payload)[0])
        return Response(text=_text(payload))
    if message_id == MessageId.MESSAGESTRING:
        return MessageString(_text(payload))
    if message_id == MessageId.ECHOREQUEST:
        return EchoRequest(_Reader(payload).u64("echo timestamp"))
    if message_id == MessageId.ECHORESPONSE:
        r = _Reader(payload)
        return EchoResponse(r.u64("echo request timestamp"), r.u64("echo received timestamp"))
    if message_id in CONTROL_IDS:
        return Control(message_id)
    return UnknownMessage(message_id, payload)


# -- writing ------------------------------------------------------------------------------
class _Writer:
    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray()

    def put(self, st: struct.Struct, *values: Any) -> None:
        self.buf += st.pack(*values)

    def cstring(self, text: str) -> None:
        raw = text.encode("utf-8")
        if b"\0" in raw or len(raw) > MAX_STRING:
            raise ValueError(f"name {text!r} must be at most {MAX_STRING} bytes and contain no NUL")
        self.buf += raw + b"\0"

    def fixed_string(self, text: str, n: int = NAME_BYTES) -> None:
        raw = text.encode("utf-8")[: n - 1]
        self.buf += raw + b"\0" * (n - len(raw))


def _write_list(w: _Writer, v: Version, items: tuple, item: Callable[[_Writer, Any], None]) -> None:
    body = _Writer()
    for it in items:
        item(body, it)
    w.put(_I32, len(items))
    if _at_least(v, 4, 1):
        w.put(_I32, len(body.buf))
    w.buf += body.buf


def _write_rigid_body(w: _Writer, rb: RigidBody, v: Version) -> None:
    if v.major >= 3:
        w.put(_RB3, rb.id, *rb.position, *rb.orientation, rb.mean_error, rb.params)
        return
    w.put(_I32, rb.id)
    w.put(_V3, *rb.position)
    w.put(_V4, *rb.orientation)
    if v.major < 3:
        w.put(_I32, len(rb.markers))
        for m in rb.markers:
            w.put(_V3, *m.position)
        for m in rb.markers:
            w.put(_I32, m.id)
        for m in rb.markers:
            w.put(_F32, m.size)
    w.put(_F32, rb.mean_error)
    if _at_least(v, 2, 6):
        w.put(_I16, rb.params)


def _write_analog(w: _Writer, dev: AnalogDevice) -> None:
    w.put(_I32, dev.id)
    w.put(_I32, len(dev.channels))
    for channel in dev.channels:
        w.put(_I32, len(channel))
        for sample in channel:
            w.put(_F32, sample)


def _write_asset(w: _Writer, a: Asset) -> None:
    w.put(_I32, a.id)
    w.put(_I32, len(a.rigid_bodies))
    for rb in a.rigid_bodies:
        w.put(_I32, rb.id)
        w.put(_V3, *rb.position)
        w.put(_V4, *rb.orientation)
        w.put(_F32, rb.mean_error)
        w.put(_I16, rb.params)
    w.put(_I32, len(a.markers))
    for m in a.markers:
        w.put(_I32, m.id)
        w.put(_V3, *m.position)
        w.put(_F32, m.size)
        w.put(_I16, m.params)
        w.put(_F32, m.residual)


def _write_labeled(w: _Writer, m: LabeledMarker, v: Version) -> None:
    if v.major >= 3:
        w.put(_LM3, m.id, *m.position, m.size, m.params, m.residual)
        return
    w.put(_I32, m.id)
    w.put(_V3, *m.position)
    w.put(_F32, m.size)
    if _at_least(v, 2, 6):
        w.put(_I16, m.params)
    if v.major >= 3:
        w.put(_F32, m.residual)


def _write_marker_set(w: _Writer, ms: MarkerSet) -> None:
    w.cstring(ms.name)
    w.put(_I32, len(ms.markers))
    for p in ms.markers:
        w.put(_V3, *p)


def encode_frame(frame: FrameOfData, version: Version) -> bytes:
    v = check_stream_version(version)
    w = _Writer()
    w.put(_I32, frame.frame_number)
    _write_list(w, v, frame.marker_sets, _write_marker_set)
    _write_list(w, v, frame.unlabeled_markers, lambda w, p: w.put(_V3, *p))
    _write_list(w, v, frame.rigid_bodies, lambda w, rb: _write_rigid_body(w, rb, v))
    if _at_least(v, 2, 1):

        def skeleton(w: _Writer, sk: Skeleton) -> None:
            w.put(_I32, sk.id)
            w.put(_I32, len(sk.rigid_bodies))
            for rb in sk.rigid_bodies:
                _write_rigid_body(w, rb, v)

        _write_list(w, v, frame.skeletons, skeleton)
    if _at_least(v, 4, 1):
        _write_list(w, v, frame.assets, _write_asset)
    if _at_least(v, 2, 3):
        _write_list(w, v, frame.labeled_markers, lambda w, m: _write_labeled(w, m, v))
    if _at_least(v, 2, 9):
        _write_list(w, v, frame.force_plates, _write_analog)
    if _at_least(v, 2, 11):
        _write_list(w, v, frame.devices, _write_analog)
    w.put(_U32, frame.timecode)
    w.put(_U32, frame.timecode_subframe)
    w.put(_F64 if _at_least(v, 2, 7) else _F32, frame.timestamp)
    if v.major >= 3:
        for stamp in (frame.camera_mid_exposure, frame.camera_data_received, frame.transmit):
            w.put(_U64, stamp or 0)
    if v.major >= 4:
        w.put(_U32, frame.precision_timestamp_s or 0)
        w.put(_U32, frame.precision_timestamp_frac or 0)
    w.put(_I16, frame.params)
    w.put(_I32, 0)  # end-of-data tag
    return bytes(w.buf)


def _write_rb_description(w: _Writer, d: RigidBodyDescription, v: Version) -> None:
    w.cstring(d.name)
    w.put(_I32, d.id)
    w.put(_I32, d.parent_id)
    w.put(_V3, *d.offset)
    if v.major >= 3:
        w.put(_I32, len(d.markers))
        for m in d.markers:
            w.put(_V3, *m.position)
        for m in d.markers:
            w.put(_I32, m.active_label)
        if v.major >= 4:
            for m in d.markers:
                w.cstring(m.name)


def _write_names(w: _Writer, names: tuple[str, ...]) -> None:
    w.put(_I32, len(names))
    for n in names:
        w.cstring(n)


def _write_description(w: _Writer, d: Description, v: Version) -> int:
    """Writes ``d``; returns its dataset type."""
    if isinstance(d, MarkerSetDescription):
        w.cstring(d.name)
        _write_names(w, d.marker_names)
        return 0
    if isinstance(d, RigidBodyDescription):
        _write_rb_description(w, d, v)
        return 1
    if isinstance(d, SkeletonDescription):
        w.cstring(d.name)
        w.put(_I32, d.id)
        w.put(_I32, len(d.rigid_bodies))
        for rb in d.rigid_bodies:
            _write_rb_description(w, rb, v)
        return 2
    if isinstance(d, ForcePlateDescription):
        w.put(_I32, d.id)
        w.cstring(d.serial)
        w.put(_F32, d.width)
        w.put(_F32, d.length)
        w.put(_V3, *d.origin)
        for row in d.calibration_matrix:
            for x in row:
                w.put(_F32, x)
        for c in d.corners:
            w.put(_V3, *c)
        w.put(_I32, d.plate_type)
        w.put(_I32, d.channel_data_type)
        _write_names(w, d.channel_names)
        return 3
    if isinstance(d, DeviceDescription):
        w.put(_I32, d.id)
        w.cstring(d.name)
        w.cstring(d.serial)
        w.put(_I32, d.device_type)
        w.put(_I32, d.channel_data_type)
        _write_names(w, d.channel_names)
        return 4
    if isinstance(d, CameraDescription):
        w.cstring(d.name)
        w.put(_V3, *d.position)
        w.put(_V4, *d.orientation)
        return 5
    if isinstance(d, AssetDescription):
        w.cstring(d.name)
        w.put(_I32, d.asset_type)
        w.put(_I32, d.id)
        w.put(_I32, len(d.rigid_bodies))
        for rb in d.rigid_bodies:
            _write_rb_description(w, rb, v)
        w.put(_I32, len(d.markers))
        for m in d.markers:
            w.cstring(m.name)
            w.put(_I32, m.id)
            w.put(_V3, *m.position)
            w.put(_F32, m.size)
            w.put(_I16, m.params)
        return 6
    if isinstance(d, UnknownDescription):
        w.buf += d.raw
        return d.data_type
    raise TypeError(f"not a MODELDEF description: {d!r}")


def encode_modeldef(model: ModelDef, version: Version) -> bytes:
    v = check_stream_version(version)
    w = _Writer()
    w.put(_I32, len(model.descriptions))
    for d in model.descriptions:
        body = _Writer()
        data_type = _write_description(body, d, v)
        w.put(_I32, data_type)
        if _at_least(v, 4, 1):
            w.put(_I32, len(body.buf))
        w.buf += body.buf
    return bytes(w.buf)


def _write_versions(w: _Writer, *versions: Version) -> None:
    for ver in versions:
        w.put(_B4, *(tuple(ver) + (0, 0, 0, 0))[:4])


def encode_server_info(info: ServerInfo) -> bytes:
    w = _Writer()
    w.fixed_string(info.app_name)
    _write_versions(w, info.app_version, info.natnet_version)
    if info.clock_frequency_hz is not None:
        w.put(_U64, info.clock_frequency_hz)
        w.put(_U16, info.data_port or 0)
        w.buf.append(1 if info.multicast else 0)
        w.buf += socket.inet_aton(info.multicast_group or "0.0.0.0")
    return bytes(w.buf)


def encode_payload(msg: Message, version: Version | None = None) -> tuple[int, bytes]:
    """(message id, payload) of ``msg``; ``version`` is needed for frames and MODELDEF."""
    if isinstance(msg, FrameOfData):
        return MessageId.FRAMEOFDATA, encode_frame(msg, check_stream_version(version))
    if isinstance(msg, ModelDef):
        return MessageId.MODELDEF, encode_modeldef(msg, check_stream_version(version))
    if isinstance(msg, ServerInfo):
        return MessageId.SERVERINFO, encode_server_info(msg)
    if isinstance(msg, Connect):
        w = _Writer()
        w.fixed_string(msg.app_name)
        _write_versions(w, msg.app_version, msg.natnet_version)
        return MessageId.CONNECT, bytes(w.buf) + msg.extra
    if isinstance(msg, Request):
        return MessageId.REQUEST, msg.command.encode("utf-8") + b"\0"
    if isinstance(msg, Response):
        if msg.code is not None:
            return MessageId.RESPONSE, _I32.pack(msg.code)
        return MessageId.RESPONSE, (msg.text or "").encode("utf-8") + b"\0"
    if isinstance(msg, MessageString):
        return MessageId.MESSAGESTRING, msg.text.encode("utf-8") + b"\0"
    if isinstance(msg, Control):
        return msg.message_id, b""
    if isinstance(msg, EchoRequest):
        return MessageId.ECHOREQUEST, _U64.pack(msg.timestamp)
    if isinstance(msg, EchoResponse):
        return MessageId.ECHORESPONSE, _U64.pack(msg.request_timestamp) + _U64.pack(msg.received_timestamp)
    if isinstance(msg, UnknownMessage):
        return msg.message_id, msg.payload
    raise TypeError(f"not a NatNet message: {msg!r}")


def encode_packet(msg: Message, version: Version | None = None) -> bytes:
    message_id, payload = encode_payload(msg, version)
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return HEADER.pack(int(message_id), len(payload)) + payload


def message_name(message_id: int) -> str:
    try:
        return MessageId(message_id).name
    except ValueError:
        return f"UNKNOWN({message_id})"
