"""One gateway per key root, children that die with their parent, stale segments reclaimed,
and mailbox writes that publish whole records or nothing (issue 17)."""

from __future__ import annotations

import os
import signal
import time
from multiprocessing import shared_memory

import numpy as np
import pytest
from harness import GatewayProcess, Probe, children_of, descendants_of, make_config, pid_alive

from gateway.ipc.mailbox import SegmentLayout, SharedSegment, unlink_segment
from gateway.runtime.lifeline import AlreadyRunning, InstanceLock


@pytest.fixture
def lock_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("HDLR_GATEWAY_LOCK_DIR", str(tmp_path / "locks"))
    return tmp_path / "locks"


def test_a_second_holder_is_refused_and_the_lock_is_free_again_after_release(lock_dir):
    first = InstanceLock("root-hdlr/a/b", "key root hdlr/a/b").acquire()
    with pytest.raises(AlreadyRunning, match=f"already running: key root hdlr/a/b is held by process {os.getpid()}"):
        InstanceLock("root-hdlr/a/b", "key root hdlr/a/b").acquire()
    InstanceLock("root-hdlr/a/c", "another root").acquire().release()  # other roots are independent
    first.release()
    InstanceLock("root-hdlr/a/b", "key root hdlr/a/b").acquire().release()


def test_segments_of_a_dead_holder_are_reclaimed(lock_dir):
    name = f"hdlr-lifeline-test-{os.getpid()}"
    shm = shared_memory.SharedMemory(name=name, create=True, size=4096)
    shm.close()
    try:
        holder = InstanceLock("root-x", "x").acquire([name])
        holder.release(clean=False)  # as if killed: the kernel drops the lock, the record stays
        assert os.path.exists(f"/dev/shm/{name}")
        successor = InstanceLock("root-x", "x").acquire()
        assert successor.reclaimed == [name]
        assert not os.path.exists(f"/dev/shm/{name}")
        successor.release()
        # a clean release leaves nothing to reclaim
        assert InstanceLock("root-x", "x").acquire().reclaimed == []
    finally:
        unlink_segment(name, registered_here=True)


def _slot_segment():
    layout = SegmentLayout()
    layout.add_slot("s", np.dtype([("t_ns", np.int64), ("valid", np.bool_), ("q", np.float64, (3,))]))
    return SharedSegment(layout, create=True)


def test_a_failed_field_assignment_publishes_nothing():
    with _slot_segment() as seg:
        slot = seg.slot("s")
        slot.write(t_ns=5, valid=True, q=[1.0, 2.0, 3.0])
        seq = slot.sequence
        with pytest.raises(ValueError):
            slot.write(t_ns=99, valid=True, q=[1.0, 2.0])  # wrong shape: after t_ns was assigned
        assert slot.sequence == seq, "nothing was published"
        rec = slot.read()[0]
        assert int(rec["t_ns"]) == 5 and rec["q"].tolist() == [1.0, 2.0, 3.0]
        with pytest.raises((ValueError, TypeError)):
            slot.write_record(np.zeros(1, np.dtype([("x", np.int8)])))
        assert slot.sequence == seq and slot.sequence % 2 == 0
        slot.write(t_ns=6)  # the other fields are kept
        rec = slot.read()[0]
        assert int(rec["t_ns"]) == 6 and bool(rec["valid"]) and rec["q"].tolist() == [1.0, 2.0, 3.0]


def test_the_slot_writer_of_the_drivers_publishes_whole_records_only():
    from gateway.ipc.links import SlotWriter

    with _slot_segment() as seg:
        writer = SlotWriter(seg.slot("s"))
        writer.write(10, True, q=[0.1, 0.2, 0.3])
        seq = seg.slot("s").sequence
        with pytest.raises(ValueError):
            writer.write(20, True, q="not numbers")
        assert seg.slot("s").sequence == seq
        assert int(seg.slot("s").read()[0]["t_ns"]) == 10


def _segment_names(gw_pid: int, sim_name: str) -> set[str]:
    return {p for p in os.listdir("/dev/shm") if p == sim_name or p.startswith(f"hdlr-{gw_pid}-")}


def _wait_gone(pids, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive = [p for p in pids if pid_alive(p)]
        if not alive:
            return []
        time.sleep(0.05)
    return alive


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_one_gateway_per_root_children_die_with_the_supervisor_and_stale_segments_are_reclaimed(tmp_path):
    path, data = make_config(tmp_path)
    root = f"hdlr/{data['machine']}/{data['boom']}"
    sim_name = data["sim"]["shm_name"]
    endpoint = data["zenoh"]["listen"][0]
    gws = []
    probe = None
    try:
        first = GatewayProcess(path, log_dir=tmp_path)
        gws.append(first)
        probe = Probe(endpoint, root)
        probe.wait_for(lambda: (probe.latest("health") or {}).get("mode") == "FUSED", 90, "FUSED")

        # A second run beside it: refused before it touches a device, the first unharmed.
        (tmp_path / "second").mkdir()
        second = GatewayProcess(path, log_dir=tmp_path / "second")
        gws.append(second)
        assert second.proc.wait(timeout=60) == 4
        assert "already running: key root " + root in second.log()
        assert os.path.exists(f"/dev/shm/{sim_name}"), "the second run left the first's simulator segment"
        time.sleep(1.0)
        assert probe.latest("health")["mode"] == "FUSED"
        assert probe.latest("health")["processes"]["io"]["restarts"] == 0

        # SIGKILL of the supervisor: every child goes with it and takes its segment along.
        children = descendants_of(first.pid)
        assert len(children) >= 5, "core, io, camera, sim and the sim's CAN process"
        assert len(children) > len(children_of(first.pid)), "the sim's CAN process is a grandchild"
        os.kill(first.pid, signal.SIGKILL)
        first.proc.wait(timeout=10)
        left = _wait_gone(children, 10.0)
        assert not left, f"orphans still running 10 s after the supervisor's SIGKILL: {left}"
        deadline = time.monotonic() + 5
        while _segment_names(first.pid, sim_name) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _segment_names(first.pid, sim_name)

        # Everything SIGKILLed at once (the resource tracker too): the next start reclaims.
        probe.clear()
        third = GatewayProcess(path, log_dir=tmp_path)
        gws.append(third)
        probe.wait_for(lambda: (probe.latest("health") or {}).get("mode") == "FUSED", 90, "FUSED after restart")
        third.kill_all()
        assert _segment_names(third.pid, sim_name), "SIGKILL of every process leaves the segments"
        probe.clear()
        (tmp_path / "fourth").mkdir()
        fourth = GatewayProcess(path, log_dir=tmp_path / "fourth")
        gws.append(fourth)
        probe.wait_for(lambda: (probe.latest("health") or {}).get("mode") == "FUSED", 90, "FUSED after reclaim")
        assert not _segment_names(third.pid, sim_name) - {sim_name}, "the dead gateway's segment was reclaimed"
        assert "reclaimed shared-memory segment hdlr-" in fourth.log()
        assert fourth.stop() == 0
        assert not _segment_names(fourth.pid, sim_name)
        assert "Traceback" not in fourth.log()
    finally:
        if probe is not None:
            probe.close()
        for gw in gws:
            if gw.proc.poll() is None:
                gw.kill_all()
            gw.close()
        unlink_segment(sim_name)
