"""The NatNet wire format (drivers/natnet_protocol.py): real Motive packets, round trips of
the 3.0 and 4.1 encodings, and a decoder that fails only with its own error, quickly and
without allocating what a lying count asks for."""

from __future__ import annotations

import struct
import time
import tracemalloc
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.natnet_protocol import (
    AnalogDevice,
    Asset,
    AssetDescription,
    AssetMarker,
    AssetRigidBody,
    CameraDescription,
    Connect,
    Control,
    DeviceDescription,
    EchoRequest,
    EchoResponse,
    ForcePlateDescription,
    FrameOfData,
    LabeledMarker,
    MarkerDescription,
    MarkerSet,
    MarkerSetDescription,
    MessageId,
    MessageString,
    ModelDef,
    NatNetDecodeError,
    Request,
    Response,
    RigidBody,
    RigidBodyDescription,
    RigidBodyMarker,
    RigidBodyMarkerDescription,
    ServerInfo,
    Skeleton,
    SkeletonDescription,
    UnknownDescription,
    UnknownMessage,
    Version,
    decode_packet,
    encode_packet,
)

TESTDATA = Path(__file__).resolve().parent / "data" / "natnet"  # real Motive captures, see its README.md
V30, V41 = Version(3, 0), Version(4, 1)
ALL_VERSIONS = [Version(2, 0), Version(2, 5), Version(2, 6), Version(2, 9), Version(2, 11), V30, Version(4, 0), V41]


def capture(name: str) -> bytes:
    path = TESTDATA / name
    if not path.is_file():
        pytest.fail(f"the real Motive capture {path} is missing from the repository")
    return path.read_bytes()


# ------------------------------------------------------------------ golden: real captures
def test_real_frame_decodes_to_the_values_motive_sent():
    frame = decode_packet(capture("mocapframe_packet_v3.bin"), V30)
    assert isinstance(frame, FrameOfData)
    assert frame.frame_number == 162734
    assert frame.marker_sets == () and frame.skeletons == () and len(frame.rigid_bodies) == 1
    assert len(frame.labeled_markers) == 6
    rb = frame.rigid_bodies[0]
    assert rb.id == 2
    assert rb.position == pytest.approx((0.1744466, 1.4471314, -0.7343040), abs=1e-7)
    assert rb.orientation == pytest.approx((-0.05459423, 0.5099482, 0.04370357, -0.8573577), abs=1e-7)
    assert rb.mean_error == pytest.approx(0.0005152203, rel=1e-6)
    assert rb.tracking_valid is True
    m0, m5 = frame.labeled_markers[0], frame.labeled_markers[5]
    assert (m0.model_id, m0.marker_id, m0.params) == (2, 1, 10)
    assert m0.position == pytest.approx((0.1272162, 1.5050275, -0.8858284), abs=1e-7)
    assert m0.size == pytest.approx(0.02143982, rel=1e-6) and m0.residual == pytest.approx(0.0002074828, rel=1e-6)
    assert (m5.model_id, m5.marker_id, m5.params) == (0, 50007, 18)
    assert m5.position == pytest.approx((0.1708117, 1.5076591, -0.8402346), abs=1e-7)
    assert m5.size == pytest.approx(0.02015734, rel=1e-6) and m5.residual == pytest.approx(0.0005593782, rel=1e-6)
    assert (frame.timecode, frame.timecode_subframe) == (0, 0)
    assert frame.timestamp == pytest.approx(1356.117, abs=1e-3)
    assert frame.camera_mid_exposure == 1416497730518
    assert frame.camera_data_received == 1416497745808
    assert frame.transmit == 1416497748722
    assert frame.params == 0
    assert frame.precision_timestamp_s is None and frame.assets == ()


def test_real_server_info_names_motive_its_clock_and_multicast_group():
    info = decode_packet(capture("serverinfo_packet_v3.bin"))
    assert isinstance(info, ServerInfo)
    assert info.app_name == "Motive"
    assert info.app_version == Version(2, 1, 0, 0) and info.natnet_version == Version(3, 0, 0, 0)
    assert info.clock_frequency_hz == 3312787
    assert info.data_port == 1511
    assert info.multicast is True and info.multicast_group == "239.255.42.99"


def test_real_model_definitions_name_the_rigid_body_of_the_frame():
    model = decode_packet(capture("modeldef_packet_v3.bin"), V30)
    assert isinstance(model, ModelDef)
    assert model.rigid_body_names() == {2: "RaceQuad"}  # id 2 is the body in the real frame
    rb, markerset, everything = model.descriptions
    assert isinstance(rb, RigidBodyDescription) and (rb.parent_id, len(rb.markers)) == (-1, 5)
    assert rb.markers[0].position == pytest.approx((0.161159, 0.0350516, -0.0321813), abs=1e-6)
    assert markerset == MarkerSetDescription("RaceQuad", ("Marker1", "Marker2", "Marker3", "Marker4", "Marker5"))
    assert everything.name == "all" and everything.marker_names[-1] == "RaceQuad_5"


def test_real_command_channel_packets():
    connect = decode_packet(capture("connect_packet_v3.bin"))
    assert connect == Connect("NatNetLib", Version(3, 0, 0, 0), Version(3, 0, 0, 0), b"")
    assert decode_packet(capture("echorequest_packet_v3.bin")) == EchoRequest(278554190)
    assert decode_packet(capture("echoresponse_packet_v3.bin")) == EchoResponse(278554190, 1416498545924)


@pytest.mark.parametrize(
    "name",
    [
        "mocapframe_packet_v3.bin",
        "modeldef_packet_v3.bin",
        "connect_packet_v3.bin",
        "echorequest_packet_v3.bin",
        "echoresponse_packet_v3.bin",
    ],
)
def test_the_encoder_rebuilds_motives_packets_byte_for_byte(name):
    raw = capture(name)
    assert encode_packet(decode_packet(raw, V30), V30) == raw


def test_server_info_encoding_keeps_every_field():
    # Motive leaves stale bytes after the name's NUL, so only the fields can match.
    info = decode_packet(capture("serverinfo_packet_v3.bin"))
    again = encode_packet(info)
    assert len(again) == len(capture("serverinfo_packet_v3.bin")) and decode_packet(again) == info


# ---------------------------------------------------------------------------- round trips
def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def v3(*xs: float) -> tuple[float, ...]:
    return tuple(f32(x) for x in xs)


def rich_frame(version: Version) -> FrameOfData:
    """A frame with every section the version carries, values exact in float32."""
    rb_markers = (RigidBodyMarker(7, v3(0.1, 0.2, 0.3), f32(0.014)),) if version.major < 3 else ()
    rb = RigidBody(3, v3(1.5, -0.25, 2.0), v3(0.0, 0.70710677, 0.0, 0.70710677), f32(0.00042), 1, rb_markers)
    untracked = RigidBody(4, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 0)
    assets = ()
    if version >= (4, 1):
        assets = (
            Asset(
                9,
                (AssetRigidBody(10, v3(1, 2, 3), v3(0, 0, 0, 1), f32(0.001), 1),),
                (AssetMarker(11, v3(4, 5, 6), f32(0.01), 2, f32(0.0003)),),
            ),
        )
    labeled = (
        LabeledMarker(
            (3 << 16) | 1, v3(1.56, -0.2, 2.01), f32(0.014), 0x0A, f32(0.0002) if version.major >= 3 else 0.0
        ),
        LabeledMarker(50007, v3(0.1, 0.1, 0.1), f32(0.02), 0x12, f32(0.0005) if version.major >= 3 else 0.0),
    )
    hires = version.major >= 3
    return FrameOfData(
        frame_number=424242,
        marker_sets=(MarkerSet("boom_tip", (v3(1, 2, 3), v3(4, 5, 6))), MarkerSet("all", ())),
        unlabeled_markers=(v3(7, 8, 9),),
        rigid_bodies=(rb, untracked),
        skeletons=(Skeleton(5, (rb,)),),
        assets=assets,
        labeled_markers=labeled,
        force_plates=(AnalogDevice(1, ((f32(1.5), f32(-2.5)), (f32(3.25),))),),
        devices=(AnalogDevice(2, ((f32(0.125),),)),),
        timecode=0x12345678,
        timecode_subframe=3,
        timestamp=1356.1166666666666,
        camera_mid_exposure=1416497730518 if hires else None,
        camera_data_received=1416497745808 if hires else None,
        transmit=1416497748722 if hires else None,
        precision_timestamp_s=1700000000 if version.major >= 4 else None,
        precision_timestamp_frac=123456789 if version.major >= 4 else None,
        params=0x02,
    )


@pytest.mark.parametrize("version", [V30, V41], ids=["3.0", "4.1"])
def test_frame_round_trip_with_every_section(version):
    frame = rich_frame(version)
    packet = encode_packet(frame, version)
    assert struct.unpack_from("<HH", packet) == (MessageId.FRAMEOFDATA, len(packet) - 4)
    assert decode_packet(packet, version) == frame
    assert frame.rigid_bodies[1].tracking_valid is False and frame.tracked_models_changed


def test_the_two_encodings_differ_where_natnet_41_adds_assets_byte_counts_and_precision_time():
    f30, f41 = rich_frame(V30), rich_frame(V41)
    p30, p41 = encode_packet(f30, V30), encode_packet(f41, V41)
    asset_bytes = len(encode_packet(FrameOfData(0, assets=f41.assets), V41)) - len(encode_packet(FrameOfData(0), V41))
    # a byte count after each of the 7 lists of 3.0, the asset list (count, byte count,
    # items) and the 8-byte precision timestamp
    assert len(p41) - len(p30) == 7 * 4 + (8 + asset_bytes) + 8
    with pytest.raises(NatNetDecodeError):
        decode_packet(p41, V30)
    with pytest.raises(NatNetDecodeError):
        decode_packet(p30, V41)


@pytest.mark.parametrize("version", ALL_VERSIONS, ids=str)
def test_older_layouts_round_trip_what_they_carry(version):
    rb = RigidBody(
        1,
        v3(1, 2, 3),
        v3(0, 0, 0, 1),
        f32(0.001),
        1,
        (RigidBodyMarker(5, v3(1, 1, 1), f32(0.01)),) if version.major < 3 else (),
    )
    lm = LabeledMarker(
        65537, v3(1, 2, 3), f32(0.01), 0x0A if version >= (2, 6) else 0, f32(0.0001) if version.major >= 3 else 0.0
    )
    frame = FrameOfData(
        17,
        rigid_bodies=(rb,),
        skeletons=(Skeleton(2, (rb,)),) if version >= (2, 1) else (),
        labeled_markers=(lm,) if version >= (2, 3) else (),
        timestamp=f32(12.5),
        camera_mid_exposure=1 if version.major >= 3 else None,
        camera_data_received=2 if version.major >= 3 else None,
        transmit=3 if version.major >= 3 else None,
        precision_timestamp_s=4 if version.major >= 4 else None,
        precision_timestamp_frac=5 if version.major >= 4 else None,
    )
    assert decode_packet(encode_packet(frame, version), version) == frame


def rich_modeldef(version: Version) -> ModelDef:
    names = version.major >= 4
    rb = RigidBodyDescription(
        "boom_tip",
        1,
        -1,
        v3(0.0, 0.1, 0.0),
        tuple(RigidBodyMarkerDescription(v3(0.06 * k, 0, 0), k, f"Marker{k}" if names else "") for k in (1, 2, 3)),
    )
    descriptions = [
        MarkerSetDescription("boom_tip", ("Marker1", "Marker2", "Marker3")),
        rb,
        SkeletonDescription("skel", 7, (rb,)),
        ForcePlateDescription(
            3,
            "FP-001",
            f32(0.6),
            f32(0.4),
            v3(0, 0, 0),
            tuple(tuple(f32(i * 12 + j) for j in range(12)) for i in range(12)),
            (v3(0, 0, 0), v3(1, 0, 0), v3(1, 1, 0), v3(0, 1, 0)),
            1,
            2,
            ("Fx", "Fy", "Fz"),
        ),
        DeviceDescription(4, "daq", "SN42", 1, 2, ("ch1",)),
        CameraDescription("cam1", v3(1, 2, 3), v3(0, 0, 0, 1)),
        AssetDescription("asset", 1, 8, (rb,), (MarkerDescription("m", 1, v3(0, 0, 1), f32(0.01), 3),)),
    ]
    if version >= (4, 1):
        descriptions.append(UnknownDescription(42, b"future data"))
    return ModelDef(tuple(descriptions))


@pytest.mark.parametrize("version", [V30, V41], ids=["3.0", "4.1"])
def test_modeldef_round_trip_with_every_dataset_type(version):
    model = rich_modeldef(version)
    assert decode_packet(encode_packet(model, version), version) == model
    assert model.rigid_body_names() == {1: "boom_tip"}


def test_an_unknown_dataset_type_is_skipped_in_41_and_an_error_before():
    packet41 = encode_packet(
        ModelDef((UnknownDescription(42, b"abc"), RigidBodyDescription("b", 2, -1, (0.0, 0.0, 0.0)))), V41
    )
    assert decode_packet(packet41, V41).rigid_body_names() == {2: "b"}
    packet30 = struct.pack("<HHiii", MessageId.MODELDEF, 12, 1, 42, 0)
    with pytest.raises(NatNetDecodeError, match="dataset type 42 is unknown"):
        decode_packet(packet30, V30)


@pytest.mark.parametrize(
    "msg",
    [
        Connect("hdlr-gateway", Version(0, 1), Version(4, 1)),
        Request("Bitstream"),
        Response(code=0),
        Response(text="Bitstream,4.1"),
        MessageString("hello"),
        Control(MessageId.KEEPALIVE),
        Control(MessageId.REQUEST_MODELDEF),
        Control(MessageId.DISCONNECT),
        EchoRequest(5),
        EchoResponse(5, 7),
        ServerInfo("Motive", Version(3, 1, 0, 0), Version(4, 1, 0, 0), 10_000_000, 1511, False, "239.255.42.99"),
        ServerInfo("Motive", Version(1, 7, 0, 0), Version(2, 7, 0, 0)),
        UnknownMessage(77, b"\x01\x02"),
    ],
    ids=lambda m: type(m).__name__,
)
def test_command_channel_round_trips(msg):
    assert decode_packet(encode_packet(msg)) == msg


def test_requests_as_sdk_clients_send_them_are_accepted():
    # OptiTrack's sample client declares 0 bytes and sends a NUL anyway; others say "Ping".
    assert decode_packet(struct.pack("<HH", MessageId.REQUEST_MODELDEF, 0) + b"\0") == Control(4)
    assert decode_packet(struct.pack("<HH", MessageId.CONNECT, 5) + b"Ping\0").app_name == "Ping"


# ----------------------------------------------------------------------- bounds checking
def test_truncated_packets_say_what_is_missing():
    raw = capture("mocapframe_packet_v3.bin")
    with pytest.raises(NatNetDecodeError, match="header says 332 payload bytes, packet has 300"):
        decode_packet(raw[:304], V30)
    shortened = struct.pack("<HH", 7, 200) + raw[4:204]  # consistent header, frame cut inside
    with pytest.raises(NatNetDecodeError, match="FRAMEOFDATA: .*(truncated|cannot fit)"):
        decode_packet(shortened, V30)
    with pytest.raises(NatNetDecodeError, match="shorter than the 4-byte header"):
        decode_packet(b"\x07\x00")
    with pytest.raises(NatNetDecodeError, match="exceeds the largest NatNet packet"):
        decode_packet(b"\x07\x00\xff\xff" + bytes(0x10000))


def test_a_frame_needs_the_stream_version_and_a_supported_one():
    raw = capture("mocapframe_packet_v3.bin")
    with pytest.raises(NatNetDecodeError, match="no SERVERINFO"):
        decode_packet(raw, None)
    with pytest.raises(NatNetDecodeError, match="NatNet 5.0 is not supported"):
        decode_packet(raw, Version(5, 0))


def _labeled_count_offset() -> int:
    # frame number, marker sets (0), 5 legacy markers, 1 rigid body of 38 bytes, 0 skeletons
    return 4 + 4 + 4 + 4 + 5 * 12 + 4 + 38 + 4


def test_a_count_of_2_31_markers_is_refused_by_bounds_not_allocated():
    raw = bytearray(capture("mocapframe_packet_v3.bin"))
    at = _labeled_count_offset()
    assert struct.unpack_from("<i", raw, at)[0] == 6
    struct.pack_into("<i", raw, at, 0x7FFFFFFF)
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(NatNetDecodeError, match="labeled markers count 2147483647 .* cannot fit"):
        decode_packet(bytes(raw), V30)
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # Refused by the bounds check, not by allocating: the peak is what shows it (time is
    # not asserted on a shared machine; a hang would hit pytest-timeout).
    assert peak < 256 * 1024, (elapsed, peak)
    struct.pack_into("<i", raw, at, -1)
    with pytest.raises(NatNetDecodeError, match="is negative"):
        decode_packet(bytes(raw), V30)


def test_a_41_byte_count_that_disagrees_with_the_items_is_an_error():
    good = encode_packet(rich_frame(V41), V41)
    bad = bytearray(good)
    # frame number, marker set count 2, its byte count: one byte too many
    struct.pack_into("<i", bad, 12, struct.unpack_from("<i", good, 12)[0] + 1)
    with pytest.raises(NatNetDecodeError, match="marker sets: byte count"):
        decode_packet(bytes(bad), V41)
    struct.pack_into("<i", bad, 12, 10_000)
    with pytest.raises(NatNetDecodeError, match="exceeds the .* bytes left"):
        decode_packet(bytes(bad), V41)


def test_a_name_without_terminator_is_an_error():
    payload = struct.pack("<ii", 1, 0) + b"x" * 300  # one dataset, a marker set whose name never ends
    with pytest.raises(NatNetDecodeError, match="no string terminator"):
        decode_packet(struct.pack("<HH", MessageId.MODELDEF, len(payload)) + payload, V30)


# -------------------------------------------------------------------------------- fuzzing
REAL = [
    "mocapframe_packet_v3.bin",
    "modeldef_packet_v3.bin",
    "serverinfo_packet_v3.bin",
    "connect_packet_v3.bin",
    "echoresponse_packet_v3.bin",
]
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def decode_or_own_error(data: bytes, version: Version | None) -> None:
    t0 = time.perf_counter()
    try:
        decode_packet(data, version)
    except NatNetDecodeError:
        pass
    assert time.perf_counter() - t0 < 10.0, "a decode must not hang"


@FUZZ
@given(st.binary(max_size=2048), st.sampled_from([None, *ALL_VERSIONS]))
def test_random_bytes_raise_nothing_but_the_decoders_error(data, version):
    decode_or_own_error(data, version)


@FUZZ
@given(
    st.sampled_from(
        [
            MessageId.FRAMEOFDATA,
            MessageId.MODELDEF,
            MessageId.SERVERINFO,
            MessageId.CONNECT,
            MessageId.RESPONSE,
            MessageId.ECHORESPONSE,
        ]
    ),
    st.binary(max_size=1024),
    st.sampled_from(ALL_VERSIONS),
)
def test_random_payloads_behind_a_valid_header_raise_nothing_but_the_decoders_error(message_id, payload, version):
    decode_or_own_error(struct.pack("<HH", message_id, len(payload)) + payload, version)


def _mutations():
    originals = [capture(n) for n in REAL] + [
        encode_packet(rich_frame(V41), V41),
        encode_packet(rich_frame(V30), V30),
        encode_packet(rich_modeldef(V41), V41),
    ]
    edit = st.one_of(
        st.tuples(st.just("flip"), st.integers(0, 1 << 16), st.integers(1, 255)),
        st.tuples(
            st.just("int32"),
            st.integers(0, 1 << 16),
            st.sampled_from([0x7FFFFFFF, -1, -0x80000000, 1 << 20, 65535, 0, 1]),
        ),
        st.tuples(st.just("cut"), st.integers(0, 1 << 16), st.just(0)),
        st.tuples(st.just("insert"), st.integers(0, 1 << 16), st.integers(0, 255)),
        st.tuples(st.just("delete"), st.integers(0, 1 << 16), st.integers(1, 16)),
    )
    return st.tuples(
        st.sampled_from(originals),
        st.lists(edit, min_size=1, max_size=6),
        st.sampled_from([V30, V41, Version(2, 11), Version(4, 0)]),
        st.booleans(),
    )


def _apply(packet: bytes, edits, fix_header: bool) -> bytes:
    data = bytearray(packet)
    for kind, where, value in edits:
        at = where % (len(data) + 1)
        if kind == "flip" and at < len(data):
            data[at] ^= value
        elif kind == "int32" and at + 4 <= len(data):
            struct.pack_into("<i", data, at, value)
        elif kind == "cut":
            del data[at:]
        elif kind == "insert":
            data[at:at] = bytes([value])
        elif kind == "delete":
            del data[at : at + value]
    if fix_header and len(data) >= 4:
        struct.pack_into("<H", data, 2, min(len(data) - 4, 0xFFFF))  # get past the size check
    return bytes(data)


@FUZZ
@given(_mutations())
def test_mutated_real_and_encoded_packets_raise_nothing_but_the_decoders_error(case):
    packet, edits, version, fix_header = case
    decode_or_own_error(_apply(packet, edits, fix_header), version)


def test_a_thousand_mutations_decode_quickly_and_in_little_memory():
    import random

    rng = random.Random(1234)
    originals = [capture(n) for n in REAL] + [encode_packet(rich_frame(V41), V41)]
    tracemalloc.start()
    times, errors = [], 0
    for _ in range(1000):
        data = bytearray(rng.choice(originals))
        for _ in range(rng.randint(1, 4)):
            at = rng.randrange(len(data))
            if at + 4 <= len(data) and rng.random() < 0.5:
                struct.pack_into("<i", data, at, rng.choice([0x7FFFFFFF, 1 << 24, -5, 65535]))
            else:
                data[at] = rng.randrange(256)
        struct.pack_into("<H", data, 2, len(data) - 4)
        t0 = time.perf_counter()
        try:
            decode_packet(bytes(data), rng.choice([V30, V41]))
        except NatNetDecodeError:
            errors += 1
        times.append(time.perf_counter() - t0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # Many mutations only change numbers and still decode; the rest fail with our error
    # (any other exception would have ended the test).
    assert 200 < errors < 1000
    # Typically tens of microseconds; only hangs are asserted, not speed (a shared machine
    # pauses processes), so the bound is generous.
    assert max(times) < 10.0, max(times)
    assert peak < 4 * 1024 * 1024, f"decoding mutated packets peaked at {peak} bytes"
