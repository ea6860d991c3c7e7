"""The simulation's CAN bus in a process of its own (gateway/runtime/sim_can_process.py)."""

from __future__ import annotations

import multiprocessing as mp
import os
import secrets
import signal
import socket
import time

import pytest
from harness import pid_alive

from gateway.ipc.mailbox import SharedSegment
from gateway.ipc.records import sim_layout
from gateway.runtime.sim_can_process import CAN_FAULT_FLAGS, CanDeviceProcess, CanProcessArgs

pytestmark = pytest.mark.timeout(90)

JOINTS = ("rotation", "lift")


@pytest.fixture
def segment():
    seg = SharedSegment(sim_layout(len(JOINTS)), f"hdlr-test-can-{secrets.token_hex(4)}", create=True)
    yield seg
    seg.close()
    seg.unlink()


def _args(segment_name: str, port: int = 0) -> CanProcessArgs:
    nodes = [
        {"joint": "rotation", "node_id": 1, "counts_per_rev": 16384, "revolutions": 4096},
        {"joint": "lift", "node_id": 2, "counts_per_rev": 16384, "revolutions": 4096},
    ]
    return CanProcessArgs(
        can={"port": port, "channel": "can0", "nodes": nodes}, joint_names=JOINTS, segment_name=segment_name
    )


def _greeting(port: int, timeout_s: float = 1.0) -> bytes | None:
    """What the hub says first (socketcand: ``< hi >``), None if nothing listens."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
            return s.recv(64)
    except OSError:
        return None


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        time.sleep(0.05)


def test_the_bus_serves_from_its_own_process_and_follows_the_hub_down_flag(segment):
    can = CanDeviceProcess(_args(segment.name)).start()
    try:
        assert can.alive() and can.port
        assert _greeting(can.port) == b"< hi >"
        down = dict.fromkeys(CAN_FAULT_FLAGS, False) | {"can_hub_down": True}
        can.set_faults(down)
        _wait(lambda: _greeting(can.port, 0.2) is None, 5.0, "the hub to go down")
        assert can.alive(), "the hub is down, not its process"
        can.set_faults(dict.fromkeys(CAN_FAULT_FLAGS, False))
        _wait(lambda: _greeting(can.port, 0.5) == b"< hi >", 10.0, "the hub to come back")
    finally:
        can.stop()
    assert not can.alive()


def test_a_port_in_use_fails_the_start_with_the_childs_reason(segment):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(RuntimeError, match="OSError|[Aa]ddress"):
            CanDeviceProcess(_args(segment.name, port)).start()


def _parent_of_a_bus(segment_name: str, conn) -> None:
    can = CanDeviceProcess(_args(segment_name)).start()
    conn.send((can._process.pid, can.port))
    time.sleep(60)  # until the test kills this process


def test_the_bus_goes_with_the_simulation_process_and_stops_cleanly(segment, capfd):
    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe()
    parent = ctx.Process(target=_parent_of_a_bus, args=(segment.name, there))
    parent.start()
    try:
        assert here.poll(30), "the simulated CAN process did not start"
        can_pid, port = here.recv()
        assert pid_alive(can_pid) and _greeting(port) == b"< hi >"
        with socket.create_connection(("127.0.0.1", port), timeout=2.0) as client:  # as io is, while it dies
            assert client.recv(64) == b"< hi >"
            os.kill(parent.pid, signal.SIGKILL)
            parent.join(10)
            _wait(lambda: not pid_alive(can_pid), 5.0, "the CAN process to exit after its parent's SIGKILL")
        assert _greeting(port, 0.2) is None
        # its stop ran to the end: a second SIGTERM during it once left the segment to
        # SharedMemory.__del__ ("Exception ignored ... BufferError") in the gateway's journal
        err = capfd.readouterr().err
        assert "Traceback" not in err and "Exception ignored" not in err, err
    finally:
        if parent.is_alive():
            parent.kill()
        parent.join(5)
