"""``hdlr-gateway natnet dump`` (gateway/cli/natnet.py) on raw packet files, on a pcapng
capture that the test writes byte by byte itself, and live from the simulated Motive."""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import pytest
from harness import free_udp_ports

from drivers.natnet_protocol import FrameOfData, RigidBody, Version, encode_packet
from gateway.cli import natnet as natnet_cli
from gateway.tools.pcapng import CaptureError, PcapngWriter, read_udp
from sim_drivers.natnet_server import MovingPose, NatNetServer, NatNetServerConfig

TESTDATA = Path(__file__).resolve().parent / "data" / "natnet"  # real Motive captures, see its README.md


def capture(name: str) -> Path:
    path = TESTDATA / name
    if not path.is_file():
        pytest.fail(f"the real Motive capture {path} is missing from the repository")
    return path


def run_dump(capsys, *args: str) -> tuple[int, list[dict], str]:
    code = natnet_cli.main(["dump", *args])
    out, err = capsys.readouterr()
    return code, [json.loads(line) for line in out.splitlines()], err


REAL_FRAME = {"frame_number": 162734, "timestamp": pytest.approx(1356.117, abs=1e-3)}
REAL_BODY = {
    "id": 2,
    "position": pytest.approx([0.1744466, 1.4471314, -0.7343040], abs=1e-7),
    "quaternion": pytest.approx([-0.05459423, 0.5099482, 0.04370357, -0.8573577], abs=1e-7),
    "mean_error": pytest.approx(0.0005152203, rel=1e-6),
    "tracking_valid": True,
}


def test_dump_of_a_raw_frame_guesses_the_version(capsys):
    code, frames, err = run_dump(capsys, str(capture("mocapframe_packet_v3.bin")))
    assert code == 0
    assert len(frames) == 1
    frame = frames[0]
    assert frame == {**frame, **REAL_FRAME}
    assert frame["natnet_version"] == "3.0" and frame["version_guessed"] is True
    assert frame["rigid_bodies"] == [REAL_BODY]  # no MODELDEF given: no name
    assert frame["counts"]["labeled_markers"] == 6 and frame["counts"]["unlabeled_markers"] == 5
    assert "latency_ms" not in frame  # no SERVERINFO: no clock frequency
    assert "1 packets: 1 frames, 0 malformed" in err


def test_dump_with_serverinfo_and_modeldef_names_the_body_and_gives_motives_latency(capsys):
    files = [capture(n) for n in ("serverinfo_packet_v3.bin", "modeldef_packet_v3.bin", "mocapframe_packet_v3.bin")]
    code, frames, err = run_dump(capsys, *map(str, files))
    assert code == 0 and len(frames) == 1
    frame = frames[0]
    assert frame["rigid_bodies"] == [{**REAL_BODY, "name": "RaceQuad"}]
    assert frame["natnet_version"] == "3.0" and "version_guessed" not in frame
    # (transmit - mid-exposure) / 3312787 Hz
    assert frame["latency_ms"] == pytest.approx((1416497748722 - 1416497730518) / 3312787 * 1e3, abs=1e-3)
    assert "SERVERINFO Motive 2.1, NatNet 3.0, clock 3312787 Hz" in err and "'RaceQuad' (id 2)" in err


def test_dump_reports_malformed_packets_and_exits_1_without_frames(tmp_path, capsys):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(capture("mocapframe_packet_v3.bin").read_bytes()[:100])
    code, frames, err = run_dump(capsys, "--natnet-version", "3.0", str(bad))
    assert code == 1 and frames == []
    assert f"{bad}: malformed packet of 100 bytes: FRAMEOFDATA: header says 332 payload bytes" in err


def test_dump_refuses_bad_arguments(capsys):
    assert natnet_cli.main(["dump"]) == 2
    assert "give packet/capture files or --live" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        natnet_cli.main(["dump", "--natnet-version", "three", "x.bin"])
    assert natnet_cli.main(["dump", "/nonexistent/x.pcapng"]) == 2
    assert "No such file" in capsys.readouterr().err


# ------------------------------------------------------------------------------ pcapng
def handmade_pcapng(packets: list[tuple[float, str, int, str, int, bytes]], big_endian: bool = False) -> bytes:
    """A pcapng written here from the format's definition, independently of gateway.tools.pcapng:
    section header, an Ethernet interface with nanosecond timestamps, enhanced packet
    blocks of Ethernet/IPv4/UDP, plus a block type the reader must skip."""
    e = ">" if big_endian else "<"

    def block(block_type: int, body: bytes) -> bytes:
        body += b"\0" * (-len(body) % 4)
        return struct.pack(e + "II", block_type, len(body) + 12) + body + struct.pack(e + "I", len(body) + 12)

    def ip(addr: str) -> bytes:
        return bytes(int(x) for x in addr.split("."))

    out = block(0x0A0D0D0A, struct.pack(e + "IHHq", 0x1A2B3C4D, 1, 0, -1))
    tsresol = struct.pack(e + "HH", 9, 1) + b"\x09\0\0\0" + struct.pack(e + "HH", 0, 0)
    out += block(1, struct.pack(e + "HHI", 1, 0, 65535) + tsresol)
    out += block(0x00000BAD, b"custom block, skipped")
    for t_s, src, sport, dst, dport, payload in packets:
        udp = struct.pack(">HHHH", sport, dport, 8 + len(payload), 0) + payload
        ipv4 = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 1, 0, 64, 17, 0, ip(src), ip(dst)) + udp
        frame = b"\x02" * 6 + b"\x04" * 6 + b"\x08\x00" + ipv4
        ts = int(t_s * 1e9)
        out += block(6, struct.pack(e + "IIIII", 0, ts >> 32, ts & 0xFFFFFFFF, len(frame), len(frame)) + frame)
    return out


def test_dump_of_a_pcapng_written_by_the_test(tmp_path, capsys):
    motive, client = ("192.168.1.10", 1511), ("192.168.1.2", 50123)
    moved = FrameOfData(
        162735,
        rigid_bodies=(RigidBody(2, (0.5, 1.0, -0.25), (0.0, 0.0, 0.0, 1.0), 0.001, 0),),
        camera_mid_exposure=0,
        camera_data_received=0,
        transmit=3312787,
    )
    packets = [
        (1.0, motive[0], 1510, client[0], client[1], capture("serverinfo_packet_v3.bin").read_bytes()),
        (1.1, motive[0], 1510, client[0], client[1], capture("modeldef_packet_v3.bin").read_bytes()),
        (1.2, *motive, *client, capture("mocapframe_packet_v3.bin").read_bytes()),
        (1.3, "10.0.0.5", 5353, "224.0.0.251", 5353, b"mdns, not NatNet"),
        (1.4, *motive, *client, encode_packet(moved, Version(3, 0))),
    ]
    for big_endian in (False, True):
        path = tmp_path / f"motive-{'be' if big_endian else 'le'}.pcapng"
        path.write_bytes(handmade_pcapng(packets, big_endian))
        code, frames, err = run_dump(capsys, str(path))
        assert code == 0, err
        assert [f["frame_number"] for f in frames] == [162734, 162735]
        assert frames[0]["rigid_bodies"] == [{**REAL_BODY, "name": "RaceQuad"}]
        assert frames[0]["t_capture"] == pytest.approx(1.2) and frames[0]["src"] == "192.168.1.10:1511"
        assert frames[1]["rigid_bodies"][0] == {
            "id": 2,
            "name": "RaceQuad",
            "position": [0.5, 1.0, -0.25],
            "quaternion": [0.0, 0.0, 0.0, 1.0],
            "mean_error": pytest.approx(0.001),
            "tracking_valid": False,
        }
        assert frames[1]["latency_ms"] == pytest.approx(1000.0)
        assert "4 packets: 2 frames, 0 malformed, 2 other" in err  # the mDNS packet is not on 1510/1511
    code, frames, _ = run_dump(capsys, "--count", "1", str(path))
    assert [f["frame_number"] for f in frames] == [162734]


def test_pcapng_writer_and_reader_agree_and_fragments_are_reassembled(tmp_path):
    buf = io.BytesIO()
    w = PcapngWriter(buf)
    payload = bytes(range(256)) * 20  # 5120 bytes: larger than an Ethernet MTU
    w.write_udp(5.5, ("127.0.0.1", 1511), ("127.0.0.1", 40000), payload)
    # The same datagram in two IPv4 fragments, the second first.
    udp = struct.pack(">HHHH", 1511, 40000, 8 + 3000, 0) + payload[:3000]

    def head(flags_off: int, n: int) -> bytes:
        return struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + n, 77, flags_off, 64, 17, 0, b"\x7f\0\0\x01", b"\x7f\0\0\x01")

    eth = b"\0" * 12 + b"\x08\x00"
    first, second = udp[:1480], udp[1480:]
    w.write_frame(6.0, eth + head(1480 // 8, len(second)) + second)
    w.write_frame(6.1, eth + head(0x2000, len(first)) + first)
    buf.seek(0)
    got = list(read_udp(buf))
    assert [(d.t_s, d.src, d.dst, len(d.payload)) for d in got] == [
        (5.5, ("127.0.0.1", 1511), ("127.0.0.1", 40000), 5120),
        (6.1, ("127.0.0.1", 1511), ("127.0.0.1", 40000), 3000),
    ]
    assert got[0].payload == payload and got[1].payload == payload[:3000]


def test_a_broken_capture_is_a_clear_error(tmp_path, capsys):
    data = handmade_pcapng([(1.0, "1.2.3.4", 1511, "1.2.3.5", 9, b"x" * 40)])
    path = tmp_path / "cut.pcapng"
    path.write_bytes(data[:-10])
    with open(path, "rb") as f, pytest.raises(CaptureError, match="truncated"):
        list(read_udp(f))
    assert natnet_cli.main(["dump", str(path)]) == 2
    assert "truncated" in capsys.readouterr().err


# -------------------------------------------------------------------------------- live
def test_dump_live_from_the_simulated_motive(capsys):
    command_port, data_port = free_udp_ports(2)
    cfg = NatNetServerConfig(command_port=command_port, data_port=data_port, natnet_version="4.1")
    with NatNetServer(cfg, MovingPose()):
        code, frames, err = run_dump(
            capsys, "--live", f"127.0.0.1:{command_port}", "--local", "127.0.0.1", "--count", "5", "--duration", "10"
        )
    assert code == 0, err
    assert len(frames) == 5
    numbers = [f["frame_number"] for f in frames]
    assert numbers == sorted(numbers)
    for f in frames:
        assert f["natnet_version"] == "4.1"
        assert {b["id"] for b in f["rigid_bodies"]} == {1, 2}
        assert 4.0 <= f["latency_ms"] <= 500.0  # latency_ms 5 of the simulated Motive (+ a frame)
    # The model definitions are asked for after SERVERINFO: names come with the next frames.
    assert {b["id"]: b.get("name") for b in frames[-1]["rigid_bodies"]} == {1: "boom_tip", 2: "wand"}
    assert "SERVERINFO Motive 3.1, NatNet 4.1" in err


def test_register_plugs_into_the_gateway_command_line(capsys):
    import argparse

    from gateway.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert "natnet" in sub.choices
    args = parser.parse_args(["natnet", "dump", str(capture("mocapframe_packet_v3.bin"))])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["frame_number"] == 162734
