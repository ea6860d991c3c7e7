"""The CANopen encoder driver against simulated CiA 406 nodes, each side in its own process.

The hub and the nodes run in a spawned child (``can_sim_helper``); the driver runs here on
an asyncio loop of its own and writes a real shared-memory mailbox (``gateway.ipc.mailbox``
via ``gateway.ipc.links.SlotWriter``).  The true joint values are functions of the system-wide
monotonic clock, so the test knows what every sample should have said.  One driver lives
through the whole sequence of faults, as in the field; each test clears its fault and
checks the recovery.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from can_sim_helper import CanSimProcess, truth_value
from pydantic import ValidationError

from drivers.base import DriverContext, HealthState
from drivers.canopen_encoders import CanopenEncoders, WrongDeviceError
from gateway.ipc.links import SlotWriter
from gateway.ipc.mailbox import SegmentLayout, SharedSegment
from gateway.ipc.records import joints_dtype

EDS = str(Path(__file__).parent / "data" / "cia406_multiturn.eds")
JOINTS = ["rotation", "lift", "tilt", "telescope"]
SCALING: dict[str, dict[str, Any]] = {
    # multi-turn rotary through a 3:1 pinion, counting the other way round
    "rotation": {
        "node_id": 1,
        "counts_per_rev": 16384,
        "revolutions": 4096,
        "gear_ratio": 3.0,
        "direction": -1,
        "offset": 0.1,
    },
    # a linear encoder on the lift cylinder: the joint angle by the law of cosines
    "lift": {
        "node_id": 2,
        "counts_per_metre": 1e5,
        "offset": -1.0,
        "cylinder": {"a": 0.6, "b": 1.2, "length_at_zero": 0.7},
    },
    # the hand-written multi-turn EDS (8192 x 4096), zero in the middle of the range
    "tilt": {"node_id": 3, "counts_per_rev": 8192, "revolutions": 4096, "zero_counts": 1 << 24, "eds": EDS},
    # a prismatic joint with a linear encoder
    "telescope": {"node_id": 4, "counts_per_metre": 1e5},
}
SPEC = {
    "kind": "sine",
    "centre": [0.2, 0.6, -0.4, 0.5],
    "amplitude": [0.3, 0.25, 0.3, 0.2],
    "period_s": [4.0, 5.0, 4.5, 6.0],
}
EVENT_TIMER_MS, HEARTBEAT_MS, HB_TIMEOUT_MS, PDO_TIMEOUT_MS, SILENCE_MS = 5, 50, 250, 100, 400
SLACK_S = 0.4  # scheduling slack on a loaded, shared two-core machine, added to every timeout


def sim_config(port: int = 0) -> dict[str, Any]:
    return {"port": port, "nodes": [{"joint": j} | SCALING[j] for j in JOINTS]}


def driver_config(port: int, **over: Any) -> dict[str, Any]:
    return {
        "type": "canopen_encoders",
        "bus": {"interface": "socketcand", "host": "127.0.0.1", "port": port},
        "nodes": [{"joint": j} | SCALING[j] for j in JOINTS],
        "tpdo": {"mode": "event_timer", "event_timer_ms": EVENT_TIMER_MS},
        "heartbeat_ms": HEARTBEAT_MS,
        "heartbeat_timeout_ms": HB_TIMEOUT_MS,
        "pdo_timeout_ms": PDO_TIMEOUT_MS,
        "bus_silence_ms": SILENCE_MS,
        "reconnect_min_s": 0.2,
        "reconnect_max_s": 1.0,
    } | over


class DriverRunner:
    """The driver on its own asyncio loop (as in the io process), writing a shared-memory slot."""

    def __init__(self, config: dict[str, Any], joints: list[str] = JOINTS) -> None:
        layout = SegmentLayout()
        layout.add_slot("joints", joints_dtype(len(joints)))
        self.segment = SharedSegment(layout, create=True)
        self.slot = self.segment.slot("joints")
        cfg = CanopenEncoders.Config.model_validate(config)
        self.driver = CanopenEncoders(
            cfg, DriverContext(name="encoders", output=SlotWriter(self.slot), joint_names=tuple(joints))
        )
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="test-io-loop", daemon=True)
        self.thread.start()

    def call(self, coro, timeout_s: float = 15.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def record(self) -> np.void:
        return self.slot.read()[0]

    def valid(self) -> list[bool]:
        return [bool(v) for v in self.record()["valid"]]

    def close(self) -> None:
        try:
            self.call(self.driver.stop())
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5.0)
            self.loop.close()
            self.segment.close()
            self.segment.unlink()


def wait_for(pred: Callable[[], Any], timeout_s: float) -> float | None:
    """Seconds until ``pred()`` held (polled every 5 ms), None if it never did."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        time.sleep(0.005)
    return None


@pytest.fixture(scope="module")
def rig():
    """The simulator child and one driver for the whole module; checks nothing is left over."""
    threads_before = set(threading.enumerate())
    escaped: list[str] = []
    old_hook = threading.excepthook
    threading.excepthook = lambda args: escaped.append(f"{args.thread}: {args.exc_type.__name__}: {args.exc_value}")
    sim = CanSimProcess(sim_config(), JOINTS, SPEC).start()
    runner = DriverRunner(driver_config(sim.port))
    state = {"sim": sim, "runner": runner}
    try:
        runner.call(runner.driver.start())
        yield state
    finally:
        runner.close()
        state["sim"].stop()
        threading.excepthook = old_hook
        leftover = lambda: set(threading.enumerate()) - threads_before  # noqa: E731
        wait_for(lambda: not leftover(), 3.0)
        assert not leftover(), f"threads left behind: {leftover()}"
        assert not escaped, f"exceptions escaped in threads: {escaped}"
        assert runner.driver.counters["internal_errors"] == 0


def healthy(runner: DriverRunner) -> bool:
    return runner.driver.health().state == HealthState.OK and all(runner.valid())


def test_encoder_values_reach_the_joints_mailbox_through_socketcand_and_canopen(rig):
    runner, sim = rig["runner"], rig["sim"]
    assert wait_for(lambda: healthy(runner), 5.0) is not None, runner.driver.health()
    h = runner.driver.health()
    assert h.detail == "4/4 joints valid"
    # the nodes were configured over SDO as the config asks (the EDS node too)
    nodes = sim.status()["nodes"]
    for nid in (1, 3):
        assert nodes[nid]["state"] == "OPERATIONAL" and nodes[nid]["heartbeat_ms"] == HEARTBEAT_MS
        assert nodes[nid]["tpdo"] == {
            "cob_id": 0x180 + nid,
            "enabled": True,
            "trans_type": 254,
            "event_timer_ms": EVENT_TIMER_MS,
            "mapping": ["6004:0", "6030:1"],
        }
    # every sample says what the plant's truth was when it arrived (within motion over a few ms)
    count0 = int(runner.record()["count"])
    worst_q, worst_v, n_valid = 0.0, 0.0, 0
    for _ in range(40):
        rec = runner.record()
        t_s = time.monotonic()
        q_true = truth_value(SPEC, t_s)
        dq_true = [
            a * 2 * math.pi / p * math.cos(2 * math.pi * t_s / p) for a, p in zip(SPEC["amplitude"], SPEC["period_s"])
        ]
        time.sleep(0.02)
        if not all(rec["valid"]):  # a stall of this machine longer than the PDO timeout
            continue
        n_valid += 1
        # t_ns is the receipt time of the oldest valid joint: never in the future, fresh
        # unless this whole machine stalled (then the core's own freshness test catches it)
        assert 0 <= time.monotonic_ns() - int(rec["t_ns"]) < (PDO_TIMEOUT_MS / 1000 + SLACK_S) * 1e9
        worst_q = max(worst_q, float(np.max(np.abs(rec["positions"] - q_true))))
        worst_v = max(worst_v, float(np.max(np.abs(rec["velocities"] - dq_true))))
    assert n_valid >= 30, n_valid
    assert worst_q < 0.02, worst_q  # a wrong gear, direction, offset or wrap is off by > 0.1
    assert worst_v < 0.15, worst_v
    rate = (int(runner.record()["count"]) - count0) / 0.8
    assert rate > 0.5 * len(JOINTS) * 1000 / EVENT_TIMER_MS  # one write per received PDO
    assert h.counters["bad_frames"] == 0 and h.counters["config_failures"] == 0


def _fault_cycle(rig, node: int, fault: str, timeout_ms: float, expect_detail: str, min_ms: float = 0.0) -> None:
    """Inject ``fault``; the node's joint must turn invalid within ``timeout_ms`` (+ slack) and
    not before ``min_ms``, the others stay valid; clear it; all valid and OK again."""
    runner, sim = rig["runner"], rig["sim"]
    assert wait_for(lambda: healthy(runner), 5.0) is not None, runner.driver.health()
    j = node - 1
    try:
        sim.fault(node, fault, True)
        t_invalid = wait_for(lambda: not runner.valid()[j], timeout_ms / 1000 + SLACK_S)
        assert t_invalid is not None, f"{JOINTS[j]} still valid {timeout_ms} ms after {fault}"
        assert t_invalid * 1000 >= min_ms, f"invalid after {t_invalid * 1000:.0f} ms, before its timeout"
        others = lambda: all(v for k, v in enumerate(runner.valid()) if k != j)  # noqa: E731
        assert wait_for(others, SLACK_S) is not None, runner.valid()  # (a machine stall may flap them)
        assert wait_for(lambda: expect_detail in runner.driver.health().detail, 1.0) is not None, (
            runner.driver.health().detail
        )
        assert runner.driver.health().state == HealthState.DEGRADED
    finally:
        sim.fault(node, fault, False)
    assert wait_for(lambda: healthy(runner), 3.0) is not None, runner.driver.health()


def test_lost_heartbeat_makes_its_joint_invalid_within_the_consumer_timeout(rig):
    before = rig["runner"].driver.health().counters["heartbeat_losses"]
    _fault_cycle(rig, 3, "stop_heartbeat", HB_TIMEOUT_MS, "tilt#3 hb lost", min_ms=HB_TIMEOUT_MS - HEARTBEAT_MS - 20)
    assert rig["runner"].driver.health().counters["heartbeat_losses"] == before + 1


def test_stopped_pdos_make_their_joint_invalid_within_the_staleness_timeout(rig):
    before = rig["runner"].driver.health().counters["pdo_timeouts"]
    _fault_cycle(rig, 2, "stop_pdo", PDO_TIMEOUT_MS, "lift#2 no PDO", min_ms=PDO_TIMEOUT_MS - 2 * EVENT_TIMER_MS - 10)
    assert rig["runner"].driver.health().counters["pdo_timeouts"] >= before + 1


def test_node_bus_off_makes_its_joint_invalid_and_its_recovery_emcy_is_reported(rig):
    runner = rig["runner"]
    before = runner.driver.status()["nodes"]["telescope"]["counters"]["emcy"]
    _fault_cycle(rig, 4, "bus_off", PDO_TIMEOUT_MS, "telescope#4", min_ms=PDO_TIMEOUT_MS - 2 * EVENT_TIMER_MS - 10)
    node = runner.driver.status()["nodes"]["telescope"]
    assert node["counters"]["emcy"] == before + 2  # "recovered from bus off", then the error reset
    assert node["emcy_active"] == 0 and node["emcy_last"].startswith("0x0000")


def test_frozen_encoder_stays_valid_at_the_can_level(rig):
    """A frozen value is invisible on the bus (heartbeat and PDOs go on): documented as OK and
    valid; only the pipeline's kinematic-vs-visual cross-check can catch it."""
    runner, sim = rig["runner"], rig["sim"]
    assert wait_for(lambda: healthy(runner), 5.0) is not None
    try:
        sim.fault("rotation", "freeze", True)
        time.sleep(0.1)
        held = float(runner.record()["positions"][0])
        t0 = time.monotonic()
        moved = 0.0
        while time.monotonic() - t0 < 0.6:
            rec = runner.record()
            assert float(rec["positions"][0]) == held and bool(rec["valid"][0])
            moved = max(moved, abs(truth_value(SPEC, time.monotonic())[0] - held))
            time.sleep(0.02)
        assert moved > 0.01  # the joint moved, the encoder did not say so
        assert runner.driver.health().state == HealthState.OK
    finally:
        sim.fault("rotation", "freeze", False)
    assert (
        wait_for(
            lambda: abs(float(runner.record()["positions"][0]) - truth_value(SPEC, time.monotonic())[0]) < 0.02, 1.0
        )
        is not None
    ), runner.record()["positions"][0]


def test_garbage_frames_are_counted_and_ignored(rig):
    runner, sim = rig["runner"], rig["sim"]
    assert wait_for(lambda: healthy(runner), 5.0) is not None
    before = runner.driver.health().counters["bad_frames"]
    try:
        sim.fault(2, "garbage", True)
        for _ in range(5):
            sim.gateway_fault("wire_garbage", True)  # text python-can's client must skip
            time.sleep(0.05)
        assert wait_for(lambda: runner.driver.health().counters["bad_frames"] > before + 20, 2.0) is not None
        assert all(runner.valid())  # the good PDOs in between still count
        h = runner.driver.health()
        assert h.state == HealthState.DEGRADED and "lift#2 bad frames" in h.detail, h.detail
        assert runner.driver.status()["bus_up"]  # the receive thread survived the wire garbage
    finally:
        sim.fault(2, "garbage", False)
    assert wait_for(lambda: healthy(runner), 3.0) is not None, runner.driver.health()
    assert runner.driver.counters["internal_errors"] == 0


def test_rebooted_node_is_reported_and_configured_again(rig):
    runner, sim = rig["runner"], rig["sim"]
    assert wait_for(lambda: healthy(runner), 5.0) is not None
    c0 = runner.driver.status()["nodes"]["rotation"]["counters"]
    sim.fault(1, "reboot", True)  # boot-up, configuration lost, PRE-OPERATIONAL
    assert wait_for(lambda: not runner.valid()[0], 0.5) is not None
    assert wait_for(lambda: healthy(runner), 3.0) is not None, runner.driver.health()
    c1 = runner.driver.status()["nodes"]["rotation"]["counters"]
    assert c1["restarts"] == c0["restarts"] + 1 and c1["configs"] == c0["configs"] + 1
    assert c1["nmt_changes"] >= c0["nmt_changes"] + 2  # -> boot-up -> ... -> operational
    assert sim.status()["nodes"][1]["tpdo"]["event_timer_ms"] == EVENT_TIMER_MS


def test_node_whose_tpdo_another_master_disabled_is_configured_again(rig):
    import canopen

    from drivers.cia406 import cia406_dictionary

    runner, sim = rig["runner"], rig["sim"]
    assert wait_for(lambda: healthy(runner), 5.0) is not None
    c0 = runner.driver.status()["nodes"]["telescope"]["counters"]
    other = canopen.Network()
    other.NOTIFIER_CYCLE = 0.1
    other.connect(interface="socketcand", channel="can0", host="127.0.0.1", port=sim.port)
    try:
        node = other.add_node(4, cia406_dictionary(4))
        node.sdo[0x1800][1].raw = 0x80000184  # TPDO1 invalid: the node stays OPERATIONAL, silent
    finally:
        other.disconnect()
    assert wait_for(lambda: not runner.valid()[3], PDO_TIMEOUT_MS / 1000 + SLACK_S) is not None
    # after a quiet second with a live OPERATIONAL heartbeat, the driver configures it again
    assert wait_for(lambda: healthy(runner), 3.0) is not None, runner.driver.health()
    c1 = runner.driver.status()["nodes"]["telescope"]["counters"]
    assert c1["restarts"] == c0["restarts"] + 1 and c1["configs"] == c0["configs"] + 1


def _bus_fault_cycle(rig, inject: Callable[[], None], clear: Callable[[], None], within_s: float, expect: str) -> None:
    runner = rig["runner"]
    assert wait_for(lambda: healthy(runner), 5.0) is not None, runner.driver.health()
    reconnects = runner.driver.counters["reconnects"]
    try:
        inject()
        # every joint invalid (the PDO timeouts come first), and the bus reported down
        assert wait_for(lambda: not any(runner.valid()), within_s + SLACK_S) is not None, runner.valid()
        assert (
            wait_for(lambda: runner.driver.health().detail.startswith("bus down:"), within_s + SLACK_S) is not None
        ), runner.driver.health().detail
        h = runner.driver.health()
        assert h.state == HealthState.FAULT and expect in h.detail, h.detail
        assert wait_for(lambda: runner.driver.counters["reconnects"] > reconnects, 2.0) is not None
    finally:
        clear()
    # reconnect with backoff (<= reconnect_max_s), configure, valid again
    assert wait_for(lambda: healthy(runner), 6.0) is not None, runner.driver.health()


def test_bus_off_of_the_gateway_side_reconnects_with_backoff(rig):
    sim = rig["sim"]
    _bus_fault_cycle(
        rig, lambda: sim.gateway_fault("bus_off", True), lambda: sim.gateway_fault("bus_off", False), 0.05, "bus-off"
    )
    assert rig["runner"].driver.counters["bus_off"] >= 1


def test_dropped_connection_is_found_by_silence_and_reconnected(rig):
    sim = rig["sim"]
    _bus_fault_cycle(
        rig, lambda: sim.gateway_fault("drop_connection", True), lambda: None, SILENCE_MS / 1000, "no frame for"
    )


def test_killed_hub_process_then_a_new_one_on_the_same_port(rig):
    port = rig["sim"].port

    def restart() -> None:
        time.sleep(0.5)  # the driver retries against a closed port meanwhile
        rig["sim"] = CanSimProcess(sim_config(port), JOINTS, SPEC).start()

    _bus_fault_cycle(rig, rig["sim"].kill, restart, SILENCE_MS / 1000, "")
    assert rig["runner"].driver.counters["connect_failures"] >= 1


def test_wrong_device_is_refused_at_start(rig):
    bad = driver_config(rig["sim"].port)
    bad["nodes"][0] = bad["nodes"][0] | {"counts_per_rev": 4096}  # the node has 16384
    runner = DriverRunner(bad)
    try:
        with pytest.raises(
            WrongDeviceError, match=r"rotation#1: 0x6001 = 16384 units/rev, config counts_per_rev = 4096"
        ):
            runner.call(runner.driver.start())
    finally:
        runner.close()
    # the fleet driver saw node 1 sent to PRE-OPERATIONAL by the other master, and took it back
    assert wait_for(lambda: healthy(rig["runner"]), 5.0) is not None, rig["runner"].driver.health()


def test_sync_mode_with_the_drivers_own_sync_producer():
    """TPDOs on every 2nd SYNC of a 2 ms SYNC the driver produces: one PDO per node per 4 ms."""
    sim = CanSimProcess(sim_config(), JOINTS, SPEC).start()
    runner = DriverRunner(
        driver_config(sim.port, tpdo={"mode": "sync", "sync_every": 2}, sync={"producer": True, "period_ms": 2.0})
    )
    try:
        runner.call(runner.driver.start())
        assert wait_for(lambda: healthy(runner), 5.0) is not None, runner.driver.health()
        nodes = sim.status()["nodes"]
        assert all(n["tpdo"]["trans_type"] == 2 for n in nodes.values())
        p0, s0, t0 = runner.driver.health().counters["pdos"], runner.driver.status()["syncs_sent"], time.monotonic()
        time.sleep(1.0)
        pdos = (runner.driver.health().counters["pdos"] - p0) / len(JOINTS)
        syncs = runner.driver.status()["syncs_sent"] - s0
        assert syncs <= 1.05 * (time.monotonic() - t0) / 0.002 and syncs > 100, syncs  # 500 Hz nominal
        assert abs(pdos - syncs / 2) <= 0.05 * syncs / 2 + 3, (pdos, syncs)  # a PDO per node per 2nd SYNC
        assert wait_for(lambda: all(runner.valid()), SLACK_S) is not None
        assert np.max(np.abs(runner.record()["positions"] - truth_value(SPEC, time.monotonic()))) < 0.02
    finally:
        runner.close()
        sim.stop()


def test_literal_frames_on_a_python_can_virtual_bus_decode_to_joint_values():
    """Any python-can interface by name: here ``virtual``.  The node is a bare canopen LocalNode
    from the EDS (SDO, NMT, heartbeat); the PDO, heartbeat and EMCY bytes are written out by
    hand from CiA 301/406, not produced by the simulator's encoder."""
    import canopen

    net = canopen.Network()
    net.connect(interface="virtual", channel="hdlr-test-vbus")
    node = canopen.LocalNode(3, canopen.import_od(EDS, 3))
    net.add_node(node)
    node.nmt.send_command(0x80)  # PRE-OPERATIONAL
    cfg = {
        "type": "canopen_encoders",
        "bus": {"interface": "virtual", "channel": "hdlr-test-vbus"},
        "nodes": [{"joint": "tilt"} | SCALING["tilt"]],
        "tpdo": {"event_timer_ms": 5},
        "heartbeat_ms": 50,
        "heartbeat_timeout_ms": 5000,
        "pdo_timeout_ms": 2000,
    }
    runner = DriverRunner(cfg, ["tilt"])
    try:
        runner.call(runner.driver.start())
        assert node.nmt.state == "OPERATIONAL"
        assert node.sdo[0x1800][5].raw == 5 and node.sdo[0x1A00][2].raw == 0x60300110
        # position (1 << 24) + 8192 = one turn above zero_counts, speed -100 steps/s
        net.send_message(0x183, bytes.fromhex("00200001 9CFF".replace(" ", "")))
        assert wait_for(lambda: all(runner.valid()), 2.0) is not None, runner.driver.health()
        rec = runner.record()
        assert rec["positions"][0] == pytest.approx(2 * math.pi)
        assert rec["velocities"][0] == pytest.approx(-100 * 2 * math.pi / 8192)
        # raw 0x00FFF000: 4096 steps below zero_counts, half a turn back
        net.send_message(0x183, bytes.fromhex("00F0FF000000"))
        assert wait_for(lambda: runner.record()["positions"][0] == pytest.approx(-math.pi), 1.0) is not None
        for can_id, data in ((0x183, "00F0FF"), (0x183, ""), (0x703, ""), (0x703, "42"), (0x83, "408111")):
            net.send_message(can_id, bytes.fromhex(data))  # short PDO, empty ones, bad NMT state, short EMCY
        net.send_message(0x83, bytes.fromhex("1081110000000000"))  # EMCY 0x8110 CAN overrun, register 0x11
        st = lambda: runner.driver.status()["nodes"]["tilt"]  # noqa: E731
        assert (
            wait_for(lambda: st()["counters"]["bad_frames"] == 5 and st()["counters"]["emcy"] == 1, 1.0) is not None
        ), st()
        assert st()["emcy_active"] == 0x8110 and "CAN overrun" in st()["emcy_last"]
        assert runner.record()["positions"][0] == pytest.approx(-math.pi)  # the short PDO was not used
        assert "tilt#3 EMCY 0x8110" in runner.driver.health().detail
        net.send_message(0x83, bytes(8))  # error reset
        assert wait_for(lambda: st()["emcy_active"] == 0, 1.0) is not None
        # bus timestamps: a PDO that waited in a buffer longer than the PDO timeout, older than
        # the sample already used, is not used (a late one that is the newest is, dated back);
        # one stamped by another clock (more than 5 s off) is taken at its receipt time
        raw_bus = can.Bus(interface="virtual", channel="hdlr-test-vbus", preserve_timestamps=True)
        try:
            raw_bus.send(
                can.Message(
                    arbitration_id=0x183,
                    is_extended_id=False,
                    data=bytes.fromhex("002000010000"),
                    timestamp=time.time() - 5.5,
                )
            )
            assert wait_for(lambda: st()["counters"]["bad_timestamps"] == 1, 1.0) is not None, st()
            assert wait_for(lambda: runner.record()["positions"][0] == pytest.approx(2 * math.pi), 1.0) is not None
            time.sleep(0.1)
            raw_bus.send(
                can.Message(
                    arbitration_id=0x183,
                    is_extended_id=False,
                    data=bytes.fromhex("00F0FF000000"),
                    timestamp=time.time() - 0.02,
                )
            )  # 20 ms in a queue: used, dated back
            assert wait_for(lambda: runner.record()["positions"][0] == pytest.approx(-math.pi), 1.0) is not None
            assert time.monotonic_ns() - int(runner.record()["t_ns"]) >= 20_000_000
            raw_bus.send(
                can.Message(
                    arbitration_id=0x183,
                    is_extended_id=False,
                    data=bytes.fromhex("002000010000"),
                    timestamp=time.time() - 3.0,
                )
            )  # 3 s late: a backlog
            assert wait_for(lambda: st()["counters"]["late_frames"] == 1, 1.0) is not None, st()
            assert runner.record()["positions"][0] == pytest.approx(-math.pi)
            assert "tilt#3 late frames" in runner.driver.health().detail
            t_before = int(runner.record()["t_ns"])
            time.sleep(0.2)
            raw_bus.send(
                can.Message(
                    arbitration_id=0x183,
                    is_extended_id=False,
                    data=bytes.fromhex("002000010000"),
                    timestamp=time.time() - 0.1,
                )
            )  # 100 ms late (a stalled receiver), within pdo_timeout_ms, newer than the last sample:
            # used at its bus time, not counted as late
            assert wait_for(lambda: runner.record()["positions"][0] == pytest.approx(2 * math.pi), 1.0) is not None
            assert st()["counters"]["late_frames"] == 1, st()
            age_ns = time.monotonic_ns() - int(runner.record()["t_ns"])
            assert int(runner.record()["t_ns"]) > t_before and age_ns >= 100_000_000
        finally:
            raw_bus.shutdown()
    finally:
        runner.close()
        node.nmt.stop_heartbeat()
        net.disconnect()


def test_unreachable_bus_is_a_health_state_not_an_exception():
    runner = DriverRunner(driver_config(1))  # nothing listens on port 1
    try:
        runner.call(runner.driver.start())
        h = runner.driver.health()
        assert h.state == HealthState.FAULT and "cannot open socketcand can0" in h.detail, h.detail
        assert not any(runner.valid())
        assert wait_for(lambda: runner.driver.counters["connect_failures"] >= 2, 3.0) is not None
    finally:
        runner.close()
    assert runner.driver.health().state == HealthState.STOPPED


def test_config_errors_name_the_key():
    base = driver_config(29536)
    with pytest.raises(ValidationError, match="node_id used more than once"):
        CanopenEncoders.Config.model_validate(base | {"nodes": [base["nodes"][0], base["nodes"][0] | {"joint": "x"}]})
    with pytest.raises(ValidationError, match="must exceed heartbeat_ms"):
        CanopenEncoders.Config.model_validate(base | {"heartbeat_timeout_ms": 40})
    with pytest.raises(ValidationError, match="Extra inputs"):
        CanopenEncoders.Config.model_validate(base | {"bitrate": 500000})
    cfg = CanopenEncoders.Config.model_validate(base | {"nodes": base["nodes"][:3]})
    drv = CanopenEncoders(cfg, DriverContext(name="encoders", joint_names=tuple(JOINTS)))
    with pytest.raises(ValueError, match=r"joint\(s\) \['telescope'\] have no encoder node"):
        asyncio.run(drv.start())
    speed_on = base | {"nodes": [n | {"tpdo": {"speed": "on"}} for n in base["nodes"]]}
    speed_on["nodes"][3]["eds"] = str(Path(__file__).parent / "data" / "missing.eds")
    drv = CanopenEncoders(
        CanopenEncoders.Config.model_validate(speed_on), DriverContext(name="encoders", joint_names=tuple(JOINTS))
    )
    with pytest.raises(ValueError, match="missing.eds' not found"):
        asyncio.run(drv.start())
