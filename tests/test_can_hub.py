"""The socketcand-protocol CAN hub (sim_drivers/can_hub.py) against python-can's real client."""

from __future__ import annotations

import socket
import threading
import time

import can
import pytest

from sim_drivers.can_hub import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, CanHub, format_frame, parse_send


@pytest.fixture
def hub():
    before = set(threading.enumerate())
    h = CanHub(port=0, activation_grace_s=0.02).start()
    yield h
    h.stop()
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and set(threading.enumerate()) - before:
        time.sleep(0.02)
    assert not set(threading.enumerate()) - before, "threads left behind"


def client(hub: CanHub) -> can.BusABC:
    return can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=hub.port)


def settle(hub: CanHub, n: int) -> None:
    """Wait until ``n`` clients are connected and past the activation grace."""
    deadline = time.monotonic() + 5.0
    while hub.n_active < n and time.monotonic() < deadline:
        time.sleep(0.01)
    assert hub.n_active == n


def recv_all(bus: can.BusABC, n: int, timeout_s: float = 2.0) -> list[can.Message]:
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None:
            out.append(msg)
    return out


class RawClient:
    """A socketcand client by hand, to see the bytes."""

    def __init__(self, hub: CanHub, handshake: bool = True) -> None:
        self.sock = socket.create_connection(("127.0.0.1", hub.port), timeout=2.0)
        if handshake:
            assert self.sock.recv(256) == b"< hi >"
            self.sock.sendall(b"< open can0 >")
            assert self.sock.recv(256) == b"< ok >"
            self.sock.sendall(b"< rawmode >")
            assert self.sock.recv(256) == b"< ok >"

    def read_until(self, text: str, timeout_s: float = 2.0) -> str:
        buf = ""
        deadline = time.monotonic() + timeout_s
        self.sock.settimeout(0.05)
        while text not in buf and time.monotonic() < deadline:
            try:
                chunk = self.sock.recv(4096)
            except TimeoutError:
                continue
            if not chunk:
                break
            buf += chunk.decode("ascii")
        return buf

    def close(self) -> None:
        self.sock.close()


def test_handshake_is_one_reply_per_step(hub):
    raw = RawClient(hub, handshake=False)
    try:
        assert raw.sock.recv(256) == b"< hi >"
        raw.sock.sendall(b"< open can0 >")
        assert raw.sock.recv(256) == b"< ok >"
        raw.sock.sendall(b"< rawmode >")
        assert raw.sock.recv(256) == b"< ok >"
        raw.sock.sendall(b"< echo >")
        assert raw.read_until("< echo >") == "< echo >"
    finally:
        raw.close()


def test_wrong_bus_name_is_refused_at_connect(hub):
    with pytest.raises(can.CanError, match="could not open bus"):
        can.Bus(interface="socketcand", channel="vcan7", host="127.0.0.1", port=hub.port)


def test_clients_exchange_frames_like_one_bus(hub):
    a, b, c = client(hub), client(hub), client(hub)
    try:
        settle(hub, 3)
        frames = [
            can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(range(1, 9))),
            can.Message(arbitration_id=0x080, is_extended_id=False, data=b""),  # SYNC: zero length
            can.Message(arbitration_id=0x1ABCDE0, is_extended_id=True, data=b"\x00\xff\x10"),
        ]
        for f in frames:
            a.send(f)
        for bus in (b, c):
            got = recv_all(bus, 3)
            assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc) for m in got] == [
                (0x181, False, bytes(range(1, 9)), 8),
                (0x080, False, b"", 0),
                (0x1ABCDE0, True, b"\x00\xff\x10", 3),
            ]
        assert recv_all(a, 1, timeout_s=0.3) == []  # no echo to the sender
        b.send(can.Message(arbitration_id=0x701, is_extended_id=False, data=b"\x05"))
        assert [bytes(m.data) for m in recv_all(a, 1)] == [b"\x05"]
        assert hub.stats["frames"] == 4 and hub.stats["garbage_in"] == 0
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_wire_format_of_frames_sent_to_clients(hub):
    raw = RawClient(hub)
    sender = client(hub)
    try:
        settle(hub, 2)
        sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\xab"))
        sender.send(can.Message(arbitration_id=0x080, is_extended_id=False, data=b""))
        sender.send(can.Message(arbitration_id=0x12345, is_extended_id=True, data=bytes(8)))
        text = raw.read_until("00012345")
        text += raw.read_until(" >") if not text.rstrip().endswith(">") else ""
        parts = [p + ">" for p in text.split(">") if p.strip()]
        assert len(parts) == 3, text
        assert parts[0].startswith("< frame 123 ") and parts[0].endswith(" 01AB >")
        assert parts[1].startswith("< frame 080 ") and parts[1].endswith("  >")  # empty data field
        assert parts[2].startswith("< frame 00012345 ") and parts[2].endswith(" 0000000000000000 >")
        secs, usecs = parts[0].split()[3].split(".")
        assert len(usecs) == 6 and abs(int(secs) - time.time()) < 5
    finally:
        raw.close()
        sender.shutdown()


def test_send_command_parsing():
    assert parse_send("send 123 2 1 ab") == (0x123, False, b"\x01\xab")
    assert parse_send("send 080 0") == (0x80, False, b"")
    assert parse_send("send 00012345 1 ff") == (0x12345, True, b"\xff")
    for bad in (
        "send 123 2 1",
        "send 123 9 1 2 3 4 5 6 7 8 9",
        "send 800 0",
        "send zz 0",
        "send 123 1 100",
        "frame 123 0",
        "send 123456789 0",
    ):
        with pytest.raises(ValueError):
            parse_send(bad)
    assert format_frame(0x7FF, False, b"", 12.5) == "< frame 7FF 12.500000  >"


def test_malformed_input_is_dropped_and_the_bus_carries_on(hub):
    listener = client(hub)
    reader = can.BufferedReader()
    notifier = can.Notifier(listener, [reader], timeout=0.05)
    raw = RawClient(hub)
    try:
        settle(hub, 2)
        raw.sock.sendall(
            b"< send zz 1 01 >< send 123 3 1 2 >< send 123 1 1ff >noise< what >"
            b"\xff\xfe< send 124 1 \x80 >" + b"<" + b"x" * 300
        )
        raw.sock.sendall(b">< send 125 1 7 >")  # the overlong message was discarded; this one is fine
        got = []
        deadline = time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            msg = reader.get_message(0.05)
            if msg is not None:
                got.append(msg)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x125, b"\x07")]
        assert hub.stats["garbage_in"] >= 5
        assert notifier.exception is None
        assert all(t.is_alive() for t in notifier._readers)
    finally:
        notifier.stop()
        listener.shutdown()
        raw.close()


def test_injected_wire_garbage_does_not_stop_the_clients_receive_thread(hub):
    listener = client(hub)
    sender = client(hub)
    reader = can.BufferedReader()
    notifier = can.Notifier(listener, [reader], timeout=0.05)
    try:
        settle(hub, 2)
        for k in range(20):
            hub.inject_wire_garbage(3)
            sender.send(can.Message(arbitration_id=0x180 + (k % 8), is_extended_id=False, data=bytes([k])))
        got = []
        deadline = time.monotonic() + 3.0
        while len(got) < 20 and time.monotonic() < deadline:
            msg = reader.get_message(0.05)
            if msg is not None:
                got.append(bytes(msg.data)[0])
        assert got == list(range(20))
        deadline = time.monotonic() + 3.0  # the injections travel their own way into the hub's loop
        while hub.stats["wire_garbage_out"] < 60 * 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert hub.stats["wire_garbage_out"] == 60 * 2
        sender.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x99"))  # after all of it
        msg = reader.get_message(2.0)
        assert msg is not None and bytes(msg.data) == b"\x99"
        assert notifier.exception is None
        assert all(t.is_alive() for t in notifier._readers)
    finally:
        notifier.stop()
        listener.shutdown()
        sender.shutdown()


def test_bus_off_of_the_tcp_side_drops_frames_both_ways_and_reports_it(hub):
    tcp = client(hub)
    node = hub.attach_local("node1")
    try:
        settle(hub, 1)
        hub.set_bus_off("tcp", True)
        err = recv_all(tcp, 1)
        assert err and err[0].is_error_frame and err[0].arbitration_id & CAN_ERR_BUSOFF
        tcp.send(can.Message(arbitration_id=0x601, is_extended_id=False, data=b"\x40"))
        node.send(can.Message(arbitration_id=0x581, is_extended_id=False, data=b"\x43"))
        assert node.recv(0.3) is None
        assert recv_all(tcp, 1, timeout_s=0.3) == []
        hub.set_bus_off("tcp", False)
        err = recv_all(tcp, 1)
        assert err and err[0].is_error_frame and err[0].arbitration_id & CAN_ERR_RESTARTED
        node.send(can.Message(arbitration_id=0x581, is_extended_id=False, data=b"\x43"))
        assert [bytes(m.data) for m in recv_all(tcp, 1)] == [b"\x43"]
        assert hub.stats["dropped_bus_off"] == 1  # the frame the bus-off client sent
    finally:
        tcp.shutdown()
        node.shutdown()


def test_local_port_with_acceptance_filter_and_its_own_bus_off(hub):
    tcp = client(hub)
    node = hub.attach_local("node3", accept={0x000, 0x603})
    other = hub.attach_local("node4")
    try:
        settle(hub, 1)
        for can_id in (0x181, 0x603, 0x000):
            tcp.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=b"\x01\x03"))
        got = [node.recv(0.5), node.recv(0.5), node.recv(0.1)]
        assert [m.arbitration_id if m else None for m in got] == [0x603, 0x000, None]
        assert len([m for m in (other.recv(0.5), other.recv(0.5), other.recv(0.5)) if m]) == 3
        hub.set_bus_off("node3", True)
        m = node.recv(0.5)
        assert m is not None and m.is_error_frame and m.arbitration_id == CAN_ERR_BUSOFF
        node.send(can.Message(arbitration_id=0x583, is_extended_id=False, data=b"\x60"))
        assert recv_all(tcp, 1, timeout_s=0.3) == []
        hub.set_bus_off("node3", False)
        node.send(can.Message(arbitration_id=0x583, is_extended_id=False, data=b"\x60"))
        assert [m.arbitration_id for m in recv_all(tcp, 1)] == [0x583]
    finally:
        tcp.shutdown()
        node.shutdown()
        other.shutdown()


def test_dropped_connections_and_loopback_only(hub):
    raw = RawClient(hub)
    try:
        settle(hub, 1)
        hub.drop_connections()
        raw.sock.settimeout(2.0)
        try:
            assert raw.sock.recv(256) == b""
        except ConnectionResetError:
            pass
        deadline = time.monotonic() + 2.0
        while hub.n_clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert hub.n_clients == 0
    finally:
        raw.close()
    with pytest.raises(ValueError, match="loopback"):
        CanHub(host="0.0.0.0")
    with pytest.raises(OSError, match="cannot listen"):
        CanHub(port=hub.port).start()
