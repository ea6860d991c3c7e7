"""``hdlr-gateway natnet dump``: what Motive sends, one JSON object per frame.

Inputs: raw packet files (one UDP payload per file, e.g. saved from a socket), pcapng or
pcap captures (Wireshark, tcpdump; UDP to or from the NatNet ports), or live from a Motive
PC (CONNECT, model definitions, keep-alive, as the gateway does).

Each frame prints as ``{"frame_number", "timestamp", "natnet_version", "rigid_bodies":
[{"id", "name" (where a MODELDEF named it), "position" [x, y, z], "quaternion"
[qx, qy, qz, qw] as sent, "mean_error", "tracking_valid"}], "latency_ms" (Motive's own,
NatNet 3.0+ with a SERVERINFO), "counts" {...}, "t_capture" (pcap) or "t_received"
(live)}``.  The stream's NatNet version is taken from SERVERINFO; without one, from
``--natnet-version``, or guessed per frame (``"version_guessed": true``).  Malformed
packets and a summary go to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import socket
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from drivers.natnet_protocol import (
    Connect,
    Control,
    FrameOfData,
    MessageId,
    ModelDef,
    NatNetDecodeError,
    ServerInfo,
    Version,
    decode_packet,
    encode_packet,
    message_name,
)
from gateway.tools.pcapng import CaptureError, is_capture, read_udp

GUESS_ORDER = [
    Version(4, 1),
    Version(4, 0),
    Version(3, 0),
    Version(2, 11),
    Version(2, 9),
    Version(2, 7),
    Version(2, 6),
    Version(2, 3),
    Version(2, 1),
    Version(2, 0),
]
DEFAULT_PORTS = (1510, 1511)


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class Dumper:
    """Turns packets into JSON lines; keeps what SERVERINFO and MODELDEF told."""

    def __init__(self, out, err, version: Version | None = None, count: int | None = None) -> None:
        self.out, self.err = out, err
        self.forced = version
        self.info: ServerInfo | None = None
        self.names: dict[int, str] = {}
        self.count = count
        self.stats = {"packets": 0, "frames": 0, "malformed": 0, "other": 0}

    @property
    def version(self) -> Version | None:
        return self.info.natnet_version if self.info is not None else self.forced

    @property
    def done(self) -> bool:
        return self.count is not None and self.stats["frames"] >= self.count

    def _decode(self, data: bytes) -> tuple[Any, Version | None]:
        """(message, the version guessed for it, or None where the version was known)."""
        is_frame = int.from_bytes(data[:2], "little") in (MessageId.FRAMEOFDATA, MessageId.MODELDEF)
        if self.version is not None or not is_frame:
            return decode_packet(data, self.version), None
        for v in GUESS_ORDER:  # no SERVERINFO and no --natnet-version: the first layout that fits
            try:
                msg = decode_packet(data, v)
            except NatNetDecodeError:
                continue
            if isinstance(msg, (FrameOfData, ModelDef)) and _consumed_exactly(data, msg, v):
                return msg, v
        raise NatNetDecodeError("no NatNet version 2.0-4.1 decodes this frame (give --natnet-version)")

    def packet(self, data: bytes, where: str, extra: dict[str, Any] | None = None) -> None:
        self.stats["packets"] += 1
        try:
            msg, guessed = self._decode(data)
        except NatNetDecodeError as exc:
            self.stats["malformed"] += 1
            print(f"{where}: malformed packet of {len(data)} bytes: {exc}", file=self.err)
            return
        if isinstance(msg, FrameOfData):
            if not self.done:
                self.stats["frames"] += 1
                obj = self.frame_json(msg, guessed)
                obj.update(extra or {})
                print(json.dumps(obj, allow_nan=False), file=self.out, flush=True)
            return
        self.stats["other"] += 1
        if isinstance(msg, ServerInfo):
            self.info = msg
            conn = (
                f", clock {msg.clock_frequency_hz} Hz, data port {msg.data_port}, "
                f"{'multicast ' + str(msg.multicast_group) if msg.multicast else 'unicast'}"
                if msg.clock_frequency_hz is not None
                else ""
            )
            print(
                f"{where}: SERVERINFO {msg.app_name} {msg.app_version}, NatNet {msg.natnet_version}{conn}",
                file=self.err,
            )
        elif isinstance(msg, ModelDef):
            self.names.update(msg.rigid_body_names())
            bodies = ", ".join(f"{n!r} (id {i})" for i, n in sorted(msg.rigid_body_names().items())) or "none"
            print(f"{where}: MODELDEF: {len(msg.descriptions)} datasets, rigid bodies {bodies}", file=self.err)
        else:
            print(f"{where}: {message_name(int.from_bytes(data[:2], 'little'))}", file=self.err)

    def frame_json(self, f: FrameOfData, guessed: Version | None) -> dict[str, Any]:
        bodies = []
        for rb in f.rigid_bodies:
            body: dict[str, Any] = {"id": rb.id}
            if rb.id in self.names:
                body["name"] = self.names[rb.id]
            body.update(
                {
                    "position": [_num(x) for x in rb.position],
                    "quaternion": [_num(x) for x in rb.orientation],
                    "mean_error": _num(rb.mean_error),
                    "tracking_valid": rb.tracking_valid,
                }
            )
            bodies.append(body)
        version = guessed or self.version
        obj: dict[str, Any] = {
            "frame_number": f.frame_number,
            "timestamp": _num(f.timestamp),
            "rigid_bodies": bodies,
            "natnet_version": str(version),
        }
        if guessed:
            obj["version_guessed"] = True
        freq = self.info.clock_frequency_hz if self.info is not None else None
        if freq and f.transmit is not None and f.camera_mid_exposure is not None:
            obj["latency_ms"] = round((f.transmit - f.camera_mid_exposure) / freq * 1e3, 3)
        obj["timecode"] = [f.timecode, f.timecode_subframe]
        obj["counts"] = {
            "marker_sets": len(f.marker_sets),
            "unlabeled_markers": len(f.unlabeled_markers),
            "labeled_markers": len(f.labeled_markers),
            "skeletons": len(f.skeletons),
            "assets": len(f.assets),
            "force_plates": len(f.force_plates),
            "devices": len(f.devices),
        }
        return obj

    def summary(self) -> str:
        s = self.stats
        return f"{s['packets']} packets: {s['frames']} frames, {s['malformed']} malformed, {s['other']} other"


def _consumed_exactly(data: bytes, msg: FrameOfData | ModelDef, v: Version) -> bool:
    """A guessed layout must re-encode to the packet's size (frames end in a 4-byte tag)."""
    try:
        return len(encode_packet(msg, v)) == len(data)
    except (ValueError, TypeError):
        return False


def _file_packets(paths: Iterable[str], ports: set[int] | None) -> Iterator[tuple[bytes, str, dict[str, Any]]]:
    for p in paths:
        path = Path(p)
        with open(path, "rb") as f:
            head = f.read(4)
            f.seek(0)
            if not is_capture(head):
                data = f.read(0x10000 + 5)
                yield data, str(path), {}
                continue
            for i, d in enumerate(read_udp(f)):
                if ports is not None and d.src[1] not in ports and d.dst[1] not in ports:
                    continue
                extra = {"t_capture": d.t_s, "src": f"{d.src[0]}:{d.src[1]}", "dst": f"{d.dst[0]}:{d.dst[1]}"}
                yield d.payload, f"{path}#{i + 1}", extra


def dump_files(
    paths: list[str], out, err, version: Version | None, count: int | None, ports: set[int] | None
) -> Dumper:
    dumper = Dumper(out, err, version, count)
    for data, where, extra in _file_packets(paths, ports):
        dumper.packet(data, where, extra)
        if dumper.done:
            break
    return dumper


def dump_live(
    server: str,
    command_port: int,
    local: str,
    multicast: str | None,
    out,
    err,
    version: Version | None,
    count: int | None,
    duration_s: float | None,
) -> Dumper:
    """CONNECT to Motive, ask for the model definitions, keep alive, print frames."""
    dumper = Dumper(out, err, version, count)
    cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    data_sock = None
    try:
        cmd.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        cmd.bind((local, 0))
        socks = [cmd]
        addr = (server, command_port)

        def send(msg) -> None:
            try:
                cmd.sendto(encode_packet(msg), addr)
            except OSError as exc:
                print(f"send to {server}:{command_port} failed: {exc}", file=err)

        send(Connect("hdlr-gateway natnet dump", Version(0, 1), Version(4, 1)))
        start = time.monotonic()
        last_keepalive = last_connect = start
        asked_modeldef = False
        while not dumper.done and (duration_s is None or time.monotonic() - start < duration_s):
            now = time.monotonic()
            if dumper.info is None and now - last_connect >= 1.0:
                send(Connect("hdlr-gateway natnet dump", Version(0, 1), Version(4, 1)))
                last_connect = now
            if dumper.info is not None and not asked_modeldef:
                send(Control(MessageId.REQUEST_MODELDEF))
                asked_modeldef = True
                if multicast and data_sock is None:
                    data_sock = _join(multicast, dumper.info.data_port or 1511, local)
                    socks.append(data_sock)
            if now - last_keepalive >= 1.0:
                send(Control(MessageId.KEEPALIVE))
                last_keepalive = now
            readable, _, _ = select.select(socks, [], [], 0.1)
            for s in readable:
                try:
                    data, src = s.recvfrom(0x10000 + 64)
                except OSError as exc:
                    print(f"receive failed: {exc}", file=err)
                    continue
                dumper.packet(data, f"{src[0]}:{src[1]}", {"t_received": time.time()})
        if dumper.info is None:
            print(f"no SERVERINFO from {server}:{command_port}: is Motive streaming there?", file=err)
        send(Control(MessageId.DISCONNECT))
    finally:
        cmd.close()
        if data_sock is not None:
            data_sock.close()
    return dumper


def _join(group: str, port: int, local: str) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("", port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + socket.inet_aton(local))
    return s


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, "1510"
    try:
        socket.inet_aton(host)
        return host, int(port)
    except (OSError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not an address like 192.168.1.10[:1510]") from None


def _version(text: str) -> Version | None:
    if text == "auto":
        return None
    try:
        return Version.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _ports(text: str) -> set[int] | None:
    if text == "any":
        return None
    try:
        return {int(p) for p in text.split(",") if p}
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give ports like 1510,1511 or 'any'") from None


def cmd_dump(args: argparse.Namespace) -> int:
    out, err = sys.stdout, sys.stderr
    if bool(args.files) == bool(args.live):
        print("natnet dump: give packet/capture files or --live ADDRESS (one of the two)", file=err)
        return 2
    try:
        if args.live:
            host, port = args.live
            dumper = dump_live(
                host, port, args.local, args.multicast, out, err, args.natnet_version, args.count, args.duration
            )
        else:
            dumper = dump_files(args.files, out, err, args.natnet_version, args.count, args.ports)
    except (OSError, CaptureError) as exc:
        print(f"natnet dump: {exc}", file=err)
        return 2
    except KeyboardInterrupt:
        return 130
    print(f"natnet dump: {dumper.summary()}", file=err)
    return 0 if dumper.stats["frames"] else 1


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds ``natnet`` (with ``dump``) to the ``hdlr-gateway`` command line."""
    n = subparsers.add_parser("natnet", help="OptiTrack NatNet field tools")
    nsub = n.add_subparsers(dest="natnet_command", required=True)
    d = nsub.add_parser(
        "dump",
        help="print Motive's frames as JSON lines (files, captures, or live)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d.add_argument("files", nargs="*", help="raw NatNet packet files (one UDP payload each) or .pcapng/.pcap")
    d.add_argument(
        "--live",
        type=_address,
        metavar="ADDRESS[:PORT]",
        help="connect to Motive at this address (command port 1510 by default)",
    )
    d.add_argument("--local", default="0.0.0.0", help="local address to bind (live; default any)")
    d.add_argument("--multicast", metavar="GROUP", help="live: join this multicast group for the frames")
    d.add_argument(
        "--natnet-version",
        type=_version,
        default=None,
        metavar="auto|3.0|4.1",
        help="the stream's version when the input holds no SERVERINFO (default: auto)",
    )
    d.add_argument("--count", type=int, help="stop after this many frames")
    d.add_argument("--duration", type=float, help="live: stop after this many seconds")
    d.add_argument(
        "--ports",
        type=_ports,
        default=set(DEFAULT_PORTS),
        help="captures: UDP ports to or from which packets are NatNet (default 1510,1511; 'any')",
    )
    d.set_defaults(func=cmd_dump)
    return n


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hdlr-gateway")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv if argv[:1] == ["natnet"] else ["natnet", *argv])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
