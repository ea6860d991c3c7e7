"""A small reader and writer of packet captures: pcapng (and classic pcap) to UDP payloads.

Enough of the formats for ``natnet dump`` on a Wireshark/tcpdump capture of Motive's
traffic: section header, interface description (link type, timestamp resolution),
enhanced/simple/obsolete packet blocks, both byte orders; Ethernet (with VLAN tags), raw
IPv4, BSD loopback and Linux cooked (SLL, SLL2) link layers; IPv4 with reassembly of
fragmented datagrams (a NatNet frame larger than the MTU arrives in fragments); UDP.
Every length is checked against what is there; a broken capture raises ``CaptureError``.
The writer produces pcapng with Ethernet/IPv4/UDP framing, for tests and tools.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import BinaryIO

PCAPNG_SHB = 0x0A0D0D0A
BYTE_ORDER_MAGIC = 0x1A2B3C4D
MAX_BLOCK = 16 << 20  # larger blocks are not packets of ours: refuse rather than allocate
LINK_NULL, LINK_ETHERNET, LINK_RAW, LINK_RAW_ALT, LINK_SLL, LINK_IPV4, LINK_SLL2 = 0, 1, 101, 12, 113, 228, 276
MAX_PENDING_FRAGMENTS = 64


class CaptureError(ValueError):
    """The capture file is not pcap/pcapng, or is truncated or inconsistent."""


@dataclass(frozen=True, slots=True)
class UdpDatagram:
    t_s: float | None  # capture time (epoch seconds), None if the block has none
    src: tuple[str, int]
    dst: tuple[str, int]
    payload: bytes


def _ip(raw: bytes) -> str:
    return ".".join(str(b) for b in raw)


class _Reassembler:
    """IPv4 datagrams out of link-layer frames, fragments put back together."""

    def __init__(self) -> None:
        self.pending: dict[tuple, dict[int, bytes]] = {}
        self.last: dict[tuple, bool] = {}

    def ipv4(self, pkt: bytes) -> tuple[bytes, bytes, int, bytes] | None:
        """(src, dst, protocol, whole payload) or None (not IPv4, or a fragment so far)."""
        if len(pkt) < 20 or pkt[0] >> 4 != 4:
            return None
        ihl = (pkt[0] & 0x0F) * 4
        total = struct.unpack_from(">H", pkt, 2)[0]
        if ihl < 20 or total < ihl or total > len(pkt):
            return None
        ident, flags_frag = struct.unpack_from(">HH", pkt, 4)
        proto, src, dst = pkt[9], pkt[12:16], pkt[16:20]
        body = pkt[ihl:total]
        more, offset = bool(flags_frag & 0x2000), (flags_frag & 0x1FFF) * 8
        if not more and offset == 0:
            return src, dst, proto, body
        key = (src, dst, proto, ident)
        if key not in self.pending and len(self.pending) >= MAX_PENDING_FRAGMENTS:
            oldest = next(iter(self.pending))  # drop the oldest incomplete datagram
            self.pending.pop(oldest)
            self.last.pop(oldest, None)
        parts = self.pending.setdefault(key, {})
        if offset + len(body) > 0xFFFF:
            return None
        parts[offset] = body
        if not more:
            self.last[key] = True
        if not self.last.get(key):
            return None
        data, at = bytearray(), 0
        for off in sorted(parts):
            if off != at:
                return None  # a hole: wait for the missing fragment
            data += parts[off]
            at = off + len(parts[off])
        del self.pending[key]
        self.last.pop(key, None)
        return src, dst, proto, bytes(data)


def _network_layer(link: int, frame: bytes) -> bytes | None:
    if link == LINK_ETHERNET:
        at, ethertype = 12, None
        while len(frame) >= at + 2:
            ethertype = struct.unpack_from(">H", frame, at)[0]
            if ethertype in (0x8100, 0x88A8):  # VLAN tag(s)
                at += 4
                continue
            break
        return frame[at + 2 :] if ethertype == 0x0800 else None
    if link in (LINK_RAW, LINK_RAW_ALT, LINK_IPV4):
        return frame
    if link == LINK_NULL:
        return frame[4:] if len(frame) >= 4 else None
    if link == LINK_SLL:
        return frame[16:] if len(frame) >= 16 and struct.unpack_from(">H", frame, 14)[0] == 0x0800 else None
    if link == LINK_SLL2:
        return frame[20:] if len(frame) >= 20 and struct.unpack_from(">H", frame, 0)[0] == 0x0800 else None
    return None


def udp_from_frames(frames: Iterator[tuple[int, float | None, bytes]]) -> Iterator[UdpDatagram]:
    """UDP datagrams from (link type, time, link-layer frame) triples."""
    ip = _Reassembler()
    for link, t_s, frame in frames:
        net = _network_layer(link, frame)
        if net is None:
            continue
        whole = ip.ipv4(net)
        if whole is None:
            continue
        src, dst, proto, body = whole
        if proto != 17 or len(body) < 8:
            continue
        sport, dport, length = struct.unpack_from(">HHH", body, 0)
        if length < 8 or length > len(body):
            continue
        yield UdpDatagram(t_s, (_ip(src), sport), (_ip(dst), dport), body[8:length])


def _read_exact(f: BinaryIO, n: int, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise CaptureError(f"{what}: truncated (needs {n} bytes, {len(data)} left)")
    return data


def _pcapng_frames(f: BinaryIO) -> Iterator[tuple[int, float | None, bytes]]:
    endian = "<"
    interfaces: list[tuple[int, float]] = []  # (link type, seconds per timestamp unit)
    first = True
    while True:
        head = f.read(8)
        if not head:
            return
        if len(head) < 8:
            raise CaptureError("pcapng: truncated block header")
        if first or struct.unpack_from("<I", head)[0] == PCAPNG_SHB:
            magic = _read_exact(f, 4, "section header")
            if struct.unpack("<I", magic)[0] == BYTE_ORDER_MAGIC:
                endian = "<"
            elif struct.unpack(">I", magic)[0] == BYTE_ORDER_MAGIC:
                endian = ">"
            else:
                raise CaptureError("pcapng: section header without the byte-order magic")
            block_type, length = struct.unpack(endian + "II", head)
            if block_type != PCAPNG_SHB:
                raise CaptureError("not a pcapng file (no section header block)")
            if length < 28 or length % 4 or length > MAX_BLOCK:
                raise CaptureError(f"pcapng: section header length {length} is invalid")
            _read_exact(f, length - 12, "section header")
            interfaces = []
            first = False
            continue
        block_type, length = struct.unpack(endian + "II", head)
        if length < 12 or length % 4 or length > MAX_BLOCK:
            raise CaptureError(f"pcapng: block of type {block_type:#x} has an invalid length {length}")
        body = _read_exact(f, length - 12, f"block of type {block_type:#x}")
        trailer = _read_exact(f, 4, "block trailer")
        if struct.unpack(endian + "I", trailer)[0] != length:
            raise CaptureError(f"pcapng: block of type {block_type:#x}: trailing length differs from {length}")
        if block_type == 1:  # interface description
            if len(body) < 8:
                raise CaptureError("pcapng: short interface description block")
            link = struct.unpack_from(endian + "H", body, 0)[0]
            resolution = 1e-6
            at = 8
            while at + 4 <= len(body):
                code, olen = struct.unpack_from(endian + "HH", body, at)
                at += 4
                if code == 0:
                    break
                if code == 9 and olen >= 1 and at < len(body):
                    r = body[at]
                    resolution = 2.0 ** -(r & 0x7F) if r & 0x80 else 10.0**-r
                at += (olen + 3) // 4 * 4
            interfaces.append((link, resolution))
        elif block_type in (6, 2):  # enhanced packet / obsolete packet
            if len(body) < 20:
                raise CaptureError("pcapng: short packet block")
            if block_type == 6:
                iface, hi, lo, cap = struct.unpack_from(endian + "IIII", body, 0)
            else:
                iface, _drops, hi, lo, cap = struct.unpack_from(endian + "HHIII", body, 0)
            if cap > len(body) - 20:
                raise CaptureError(f"pcapng: packet claims {cap} captured bytes, block has {len(body) - 20}")
            if iface >= len(interfaces):
                raise CaptureError(f"pcapng: packet on interface {iface}, only {len(interfaces)} described")
            link, res = interfaces[iface]
            yield link, ((hi << 32) | lo) * res, body[20 : 20 + cap]
        elif block_type == 3:  # simple packet: interface 0, no time
            if not interfaces:
                raise CaptureError("pcapng: simple packet block before any interface description")
            if len(body) < 4:
                raise CaptureError("pcapng: short simple packet block")
            orig = struct.unpack_from(endian + "I", body, 0)[0]
            yield interfaces[0][0], None, body[4 : 4 + min(orig, len(body) - 4)]


def _pcap_frames(f: BinaryIO) -> Iterator[tuple[int, float | None, bytes]]:
    head = _read_exact(f, 24, "pcap file header")
    magic = struct.unpack_from("<I", head)[0]
    table = {0xA1B2C3D4: ("<", 1e-6), 0xA1B23C4D: ("<", 1e-9)}
    swapped = {0xD4C3B2A1: (">", 1e-6), 0x4D3CB2A1: (">", 1e-9)}
    endian, res = table.get(magic) or swapped.get(magic) or (None, None)
    if endian is None:
        raise CaptureError("not a pcap file (unknown magic)")
    link = struct.unpack_from(endian + "I", head, 20)[0] & 0x0FFFFFFF
    while True:
        rec = f.read(16)
        if not rec:
            return
        if len(rec) < 16:
            raise CaptureError("pcap: truncated record header")
        sec, frac, cap, _orig = struct.unpack(endian + "IIII", rec)
        if cap > MAX_BLOCK:
            raise CaptureError(f"pcap: record of {cap} bytes is not plausible")
        yield link, sec + frac * res, _read_exact(f, cap, "pcap record")


def is_capture(head: bytes) -> bool:
    if len(head) < 4:
        return False
    magic = struct.unpack_from("<I", head)[0]
    return magic in (PCAPNG_SHB, 0xA1B2C3D4, 0xA1B23C4D, 0xD4C3B2A1, 0x4D3CB2A1)


def read_udp(f: BinaryIO) -> Iterator[UdpDatagram]:
    """The UDP datagrams of a pcapng or pcap capture, in capture order."""
    head = f.read(4)
    f.seek(-len(head), 1)
    if len(head) == 4 and struct.unpack_from("<I", head)[0] == PCAPNG_SHB:
        yield from udp_from_frames(_pcapng_frames(f))
    else:
        yield from udp_from_frames(_pcap_frames(f))


# -- writing ------------------------------------------------------------------------------
def _checksum(data: bytes) -> int:
    if len(data) % 2:
        data += b"\0"
    s = sum(struct.unpack(f">{len(data) // 2}H", data))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return ~s & 0xFFFF


def ethernet_udp_frame(src: tuple[str, int], dst: tuple[str, int], payload: bytes, ident: int = 0) -> bytes:
    """An Ethernet II / IPv4 / UDP frame carrying ``payload`` (unfragmented, up to 65507 bytes)."""
    udp = struct.pack(">HHHH", src[1], dst[1], 8 + len(payload), 0) + payload
    total = 20 + len(udp)
    if total > 0xFFFF:
        raise ValueError(f"UDP payload of {len(payload)} bytes does not fit in one IPv4 datagram")
    saddr, daddr = bytes(int(x) for x in src[0].split(".")), bytes(int(x) for x in dst[0].split("."))
    header = struct.pack(">BBHHHBBH4s4s", 0x45, 0, total, ident & 0xFFFF, 0, 64, 17, 0, saddr, daddr)
    header = header[:10] + struct.pack(">H", _checksum(header)) + header[12:]
    return b"\x00\x00\x00\x00\x00\x02" + b"\x00\x00\x00\x00\x00\x01" + b"\x08\x00" + header + udp


class PcapngWriter:
    """Writes one section with one Ethernet interface (microsecond timestamps)."""

    def __init__(self, f: BinaryIO) -> None:
        self.f = f
        self.count = 0
        self._block(PCAPNG_SHB, struct.pack("<IHHq", BYTE_ORDER_MAGIC, 1, 0, -1))
        self._block(1, struct.pack("<HHI", LINK_ETHERNET, 0, 0))

    def _block(self, block_type: int, body: bytes) -> None:
        body += b"\0" * (-len(body) % 4)
        length = len(body) + 12
        self.f.write(struct.pack("<II", block_type, length) + body + struct.pack("<I", length))

    def write_frame(self, t_s: float, frame: bytes) -> None:
        ts = int(round(t_s * 1e6))
        self._block(6, struct.pack("<IIIII", 0, ts >> 32, ts & 0xFFFFFFFF, len(frame), len(frame)) + frame)
        self.count += 1

    def write_udp(self, t_s: float, src: tuple[str, int], dst: tuple[str, int], payload: bytes) -> None:
        self.write_frame(t_s, ethernet_udp_frame(src, dst, payload, ident=self.count))
