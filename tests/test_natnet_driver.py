"""The NatNet driver (drivers/natnet.py) against the simulated Motive
(sim_drivers/natnet_server.py) running in another process, on 127.0.0.1 only."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing as mp
import time
from typing import Any

import numpy as np
import pytest
from harness import free_udp_ports

from drivers.base import DriverContext, HealthState
from drivers.natnet import NatNetConfig, NatNetMarker
from sim_drivers.natnet_server import WAND_POSITION, MovingPose, serve_standalone

pytestmark = pytest.mark.timeout(60)
SPAWN = mp.get_context("spawn")


class Mailbox:
    """Stands in for the marker mailbox: every sample the driver writes."""

    def __init__(self) -> None:
        self.samples: list[tuple[int, bool, dict[str, Any]]] = []

    def write(self, t_ns: int, valid: bool, **fields: Any) -> None:
        self.samples.append((t_ns, bool(valid), fields))

    def since(self, t_ns: int) -> list[tuple[int, bool, dict[str, Any]]]:
        return [s for s in self.samples if s[0] >= t_ns]


class ServerProcess:
    """The simulated Motive in a spawned process, steered through a pipe."""

    def __init__(self, ports: tuple[int, int], **cfg: Any) -> None:
        self.cfg = {
            "command_port": ports[0],
            "data_port": ports[1],
            "position_noise_m": 0.0,
            "orientation_noise_deg": 0.0,
            **cfg,
        }
        self.conn, child = SPAWN.Pipe()
        self.proc = SPAWN.Process(target=serve_standalone, args=(self.cfg, child, 50.0), daemon=True)
        self.proc.start()
        child.close()
        if not self.conn.poll(30):
            self.close()
            raise AssertionError("the simulated Motive did not start within 30 s")
        assert self.conn.recv()["ready"]

    def command(self, **cmd: Any) -> dict[str, Any]:
        self.conn.send(cmd)
        assert self.conn.poll(10), f"no answer from the simulated Motive to {cmd}"
        return self.conn.recv()

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                self.conn.send({"quit": True})
            except (BrokenPipeError, OSError):
                pass
            self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        self.conn.close()


@contextlib.contextmanager
def motive(ports: tuple[int, int], **cfg: Any):
    server = ServerProcess(ports, **cfg)
    try:
        yield server
    finally:
        server.close()


def make_driver(ports: tuple[int, int], mailbox: Mailbox, **cfg: Any) -> NatNetMarker:
    config = NatNetConfig.model_validate(
        {
            "type": "natnet",
            "server_address": "127.0.0.1",
            "local_address": "127.0.0.1",
            "command_port": ports[0],
            "data_port": ports[1],
            "rigid_body": "boom_tip",
            **cfg,
        }
    )
    return NatNetMarker(config, DriverContext("marker", output=mailbox, logger=logging.getLogger("test.natnet")))


async def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        await asyncio.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def ports() -> tuple[int, int]:
    return tuple(free_udp_ports(2))


# ------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("version", ["3.0", "4.1"])
def test_simulator_to_driver_round_trip(ports, version):
    """Poses arrive as sent, stamped with their acquisition time, at the simulated rate."""
    mailbox, trajectory = Mailbox(), MovingPose()

    async def run() -> None:
        drv = make_driver(ports, mailbox)
        await drv.start()
        try:
            await wait_for(lambda: drv.health().state == HealthState.OK, 10, "driver OK")
            t0 = time.monotonic_ns()
            await asyncio.sleep(1.0)
            h = drv.health()
            assert h.state == HealthState.OK, h.detail
            assert f"NatNet {version}" in h.detail and "'boom_tip' (id 1)" in h.detail
            assert drv.server_info.app_name == "Motive" and str(drv.version) == version
            got = mailbox.since(t0)
            assert 100 <= len(got) <= 130, len(got)  # 120 Hz for 1 s
            assert h.counters["malformed"] == 0 and h.counters["dropped"] == 0
            assert h.counters["modeldefs"] >= 1 and drv.rb_id == 1
            errors, errors_at_receipt, angles = [], [], []
            for t_ns, valid, f in got:
                p_true, q_true = trajectory.at(t_ns)
                assert valid
                errors.append(np.linalg.norm(np.asarray(f["position"]) - p_true))
                errors_at_receipt.append(
                    np.linalg.norm(np.asarray(f["position"]) - trajectory.at(t_ns + f["latency_ns"])[0])
                )
                angles.append(2 * np.arccos(min(1.0, abs(float(np.dot(f["quaternion"], q_true))))))
                assert 5e6 <= f["latency_ns"] <= 500e6  # latency_ms 5 (+ a frame period, + scheduling)
                assert 0.0 < f["quality"] < 0.001  # Motive's mean error, sim mean 0.5 mm
            # t_ns is the exposure time the driver derived from Motive's timestamps: the pose
            # of the moving body (0.47 m/s) then matches to a fraction of a millimetre, where
            # the receipt time would be ~6 ms (3 mm) late.  (A loaded machine delays some
            # receipts by milliseconds: transit, which Motive's stamps do not cover.)
            p50, p75 = np.percentile(errors, [50, 75])
            assert p50 < 0.0005 and p75 < 0.001, (p50, p75, np.max(errors))
            assert np.median(angles) < np.radians(0.1)  # the body turns at 90°/s
            assert np.median(errors_at_receipt) > 0.002 and np.median(errors_at_receipt) > 4 * p50
            assert 5e6 <= np.median([f["latency_ns"] for _, _, f in got]) <= 5e6 + 1e9 / 120 + 1e6
            counts = [f["count"] for _, _, f in got]
            assert counts == sorted(counts) and len(set(counts)) == len(counts)
        finally:
            await drv.stop()
        assert drv.health().state == HealthState.STOPPED

    with motive(ports, natnet_version=version):
        asyncio.run(run())


def test_rigid_body_chosen_by_name_or_id_through_modeldef(ports):
    wand, by_id, missing = Mailbox(), Mailbox(), Mailbox()

    async def run() -> None:
        drivers = [
            make_driver(ports, wand, rigid_body="wand"),
            make_driver(ports, by_id, rigid_body=1),
            make_driver(ports, missing, rigid_body="boom_tip_2"),
        ]
        for d in drivers:
            await d.start()
        try:
            await wait_for(lambda: len(wand.samples) > 20 and len(by_id.samples) > 20, 10, "samples")
            await wait_for(lambda: drivers[2].health().state == HealthState.FAULT, 5, "missing body FAULT")
            detail = drivers[2].health().detail
        finally:
            for d in drivers:
                await d.stop()
        assert drivers[0].rb_id == 2  # the server's second body, found by its MODELDEF name
        assert all(np.allclose(f["position"], WAND_POSITION, atol=1e-6) for _, _, f in wand.samples)
        assert np.ptp([f["position"][0] for _, _, f in by_id.samples]) > 0.001  # the moving boom tip
        assert drivers[1].rb_names == {1: "boom_tip", 2: "wand"}
        assert missing.samples == []
        assert "no rigid body named 'boom_tip_2'" in detail and "'boom_tip' (id 1)" in detail and "'wand'" in detail

    with motive(ports, natnet_version="4.1"):
        asyncio.run(run())


# ---------------------------------------------------------------------------- faults
def test_malformed_packets_are_counted_dropped_and_logged_at_a_limited_rate(ports, caplog):
    mailbox = Mailbox()

    async def run(server: ServerProcess) -> None:
        drv = make_driver(ports, mailbox, log_interval_s=60)
        await drv.start()
        try:
            await wait_for(lambda: drv.health().state == HealthState.OK, 10, "driver OK")
            before = len(mailbox.samples)
            server.command(malformed=12)
            await wait_for(lambda: drv.health().counters["malformed"] >= 12, 5, "12 malformed packets counted")
            await asyncio.sleep(0.3)
            h = drv.health()
            assert h.counters["malformed"] == 12 and h.errors >= 12
            assert h.counters["internal_errors"] == 0
            # The 12 frame numbers that carried garbage count as lost frames.
            assert h.counters["dropped"] == 12
            assert h.state == HealthState.OK and len(mailbox.samples) > before + 20
        finally:
            await drv.stop()

    with caplog.at_level(logging.WARNING, logger="test.natnet"), motive(ports, natnet_version="4.1") as server:
        asyncio.run(run(server))
    warnings = [r for r in caplog.records if "malformed NatNet packet" in r.getMessage()]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]  # 12 packets, one warning per 60 s


def test_tracking_invalid_frames_write_invalid_samples(ports):
    mailbox = Mailbox()

    async def run(server: ServerProcess) -> None:
        drv = make_driver(ports, mailbox)
        await drv.start()
        try:
            await wait_for(lambda: drv.health().state == HealthState.OK, 10, "driver OK")
            server.command(tracking_invalid=True)
            await wait_for(lambda: drv.health().state == HealthState.DEGRADED, 3, "DEGRADED")
            t = time.monotonic_ns()
            await asyncio.sleep(0.2)
            assert mailbox.since(t) and all(not valid for _, valid, _ in mailbox.since(t))
            assert "tracking lost" in drv.health().detail
            server.command(tracking_invalid=False)
            await wait_for(lambda: drv.health().state == HealthState.OK, 3, "OK again")
            assert mailbox.samples[-1][1] is True and drv.health().counters["tracking_invalid"] > 10
        finally:
            await drv.stop()

    with motive(ports, natnet_version="3.0") as server:
        asyncio.run(run(server))


def test_fault_when_frames_stop_and_recovery_after_a_server_restart(ports):
    """No frames for frame_timeout_ms is FAULT; the driver CONNECTs again and recovers,
    also from a new server process that never heard of it."""
    mailbox = Mailbox()

    async def run() -> None:
        drv = make_driver(ports, mailbox, frame_timeout_ms=300, connect_retry_s=0.3)
        await drv.start()
        try:
            with motive(ports, natnet_version="4.1") as server:
                await wait_for(lambda: drv.health().state == HealthState.OK, 10, "driver OK")
                server.command(streaming=False)
                t_stop = time.monotonic()
                await wait_for(lambda: drv.health().state == HealthState.FAULT, 3, "FAULT")
                assert 0.25 <= time.monotonic() - t_stop <= 2.0  # frame_timeout_ms 300 (+ a loaded machine)
                assert "no frames from Motive at 127.0.0.1" in drv.health().detail
                server.command(streaming=True)
                await wait_for(lambda: drv.health().state == HealthState.OK, 3, "OK after streaming again")
            # The server process is gone: FAULT again, then a fresh one on the same ports.
            await wait_for(lambda: drv.health().state == HealthState.FAULT, 3, "FAULT without a server")
            connects = drv.health().counters["connects_sent"]
            with motive(ports, natnet_version="3.0"):
                t = time.monotonic_ns()
                await wait_for(lambda: drv.health().state == HealthState.OK, 10, "OK with the new server")
                assert str(drv.version) == "3.0"  # the new server's stream version was taken
                await wait_for(lambda: len(mailbox.since(t)) > 10, 3, "samples from the new server")
            h = drv.health()
            assert h.counters["connects_sent"] > connects and h.counters["reconnects"] >= 2
            assert h.counters["internal_errors"] == 0
        finally:
            await drv.stop()

    asyncio.run(run())


def test_keepalives_keep_the_unicast_stream_and_a_silent_client_is_dropped(ports):
    """The server drops clients it has not heard from for 1.5 s.  A driver sending
    keep-alives every 0.5 s keeps its stream (one CONNECT, no reconnect) and does not send
    one per frame; a driver that (practically) never sends one is dropped and reconnects."""
    kept, silent = Mailbox(), Mailbox()

    async def run(server: ServerProcess) -> None:
        a = make_driver(ports, kept, keepalive_interval_s=0.5, frame_timeout_ms=1000)
        b = make_driver(ports, silent, keepalive_interval_s=30, frame_timeout_ms=1000, connect_retry_s=0.5)
        await a.start()
        await b.start()
        try:
            await wait_for(
                lambda: a.health().state == HealthState.OK and b.health().state == HealthState.OK, 10, "drivers OK"
            )
            t0 = time.monotonic_ns()
            await wait_for(lambda: b.health().counters["reconnects"] >= 1, 6, "the silent driver dropped")
            await asyncio.sleep(max(0.0, 3.5 - (time.monotonic_ns() - t0) / 1e9))
            stats = server.command(stats=True)["stats"]
            ca, cb = a.health().counters, b.health().counters
            assert ca["connects_sent"] == 1 and ca["reconnects"] == 0, ca
            assert stats["clients_timed_out"] >= 1 and cb["connects_sent"] >= 2, (stats, cb)
            assert len(kept.since(t0)) > 200  # 120 Hz for 3.5 s, with room for a loaded machine
            assert 6 <= stats["keepalives"] <= 20, stats  # ~2 per second from a, 1 from b: not 120
            await wait_for(lambda: b.health().state == HealthState.OK, 5, "the silent driver back")
        finally:
            await a.stop()
            await b.stop()

    with motive(ports, natnet_version="4.1", client_timeout_s=1.5) as server:
        asyncio.run(run(server))


def test_occlusions_and_lost_frames_are_counted(ports):
    mailbox = Mailbox()

    async def run(server: ServerProcess) -> None:
        drv = make_driver(ports, mailbox)
        await drv.start()
        try:
            await wait_for(lambda: drv.health().counters["frames"] > 100, 10, "100 frames")
            await asyncio.sleep(0.5)
            stats = server.command(stats=True)["stats"]
        finally:
            await drv.stop()
        c = drv.health().counters
        assert c["missing_body"] > 5 and stats["frames_occluded"] > 5
        # Every occluded frame the driver received lacked the body; lost frames show as gaps.
        assert abs(c["missing_body"] - stats["frames_occluded"]) <= 3
        assert c["dropped"] > 5 and abs(c["dropped"] - stats["frames_dropped"]) <= 3
        assert len(mailbox.samples) == c["frames"] - c["missing_body"]

    with motive(
        ports, natnet_version="4.1", occlusion_probability=0.05, occlusion_frames=2, drop_probability=0.05, seed=3
    ) as server:
        asyncio.run(run(server))


def test_config_refuses_wrong_addresses_and_names():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="not an IPv4 address"):
        NatNetConfig.model_validate({"type": "natnet", "server_address": "motive-pc", "rigid_body": 1})
    with pytest.raises(ValidationError, match="multicast group"):
        NatNetConfig.model_validate({"type": "natnet", "multicast_group": "192.168.1.1", "rigid_body": 1})
    with pytest.raises(ValidationError, match="rigid_body"):
        NatNetConfig.model_validate({"type": "natnet"})
    with pytest.raises(ValidationError, match="Extra inputs"):
        NatNetConfig.model_validate({"type": "natnet", "rigid_body": 1, "rigid_body_name": "x"})
    cfg = NatNetConfig.model_validate({"type": "natnet", "rigid_body": "7"})
    assert cfg.rigid_body == "7"  # a name, however it looks


# ----------------------------------------------- packet handling, without sockets or a loop
def _fed_driver(mailbox: Any, rigid_body: int | str = 2) -> NatNetMarker:
    drv = make_driver((1510, 1511), mailbox, rigid_body=rigid_body)
    drv._started_ns = time.monotonic_ns()
    return drv


def _feed(drv: NatNetMarker, msg: Any, version: str | None = "3.0", addr: str = "127.0.0.1") -> None:
    from drivers.natnet_protocol import Version, encode_packet

    drv._on_datagram(encode_packet(msg, Version.parse(version) if version else None), (addr, 1511))


def _frame(number: int, position=(1.0, 2.0, 3.0), params: int = 1, mid: int = 1000, transmit: int = 21000):
    from drivers.natnet_protocol import FrameOfData, RigidBody

    return FrameOfData(
        number,
        rigid_bodies=(RigidBody(2, position, (0.0, 0.0, 0.0, 1.0), 0.0004, params),),
        camera_mid_exposure=mid,
        camera_data_received=mid,
        transmit=transmit,
    )


def _server_info(version=(3, 0)):
    from drivers.natnet_protocol import ServerInfo, Version

    return ServerInfo("Motive", Version(2, 1), Version(*version), 1_000_000, 1511, False, "239.255.42.99")


def test_packets_from_elsewhere_and_frames_before_serverinfo_are_set_aside():
    mailbox = Mailbox()
    drv = _fed_driver(mailbox)
    _feed(drv, _frame(1))
    assert drv.health().counters["early_frames"] == 1 and drv.health().counters["malformed"] == 0
    _feed(drv, _server_info(), addr="127.0.0.2")
    assert drv.health().counters["foreign"] == 1 and drv.server_info is None
    _feed(drv, _server_info())
    _feed(drv, _frame(2))
    assert len(mailbox.samples) == 1
    t_ns, valid, f = mailbox.samples[0]
    assert valid and f["position"] == (1.0, 2.0, 3.0) and f["quaternion"] == (1.0, 0.0, 0.0, 0.0)
    assert f["latency_ns"] == 20_000_000  # 20000 ticks of a 1 MHz clock
    assert f["quality"] == pytest.approx(0.0004)


def test_older_frames_never_overwrite_newer_ones_and_gaps_count_as_drops():
    mailbox = Mailbox()
    drv = _fed_driver(mailbox)
    _feed(drv, _server_info())
    for n in (10, 11, 15, 12, 16):
        _feed(drv, _frame(n, position=(float(n), 0.0, 0.0)))
    c = drv.health().counters
    assert [f["position"][0] for _, _, f in mailbox.samples] == [10.0, 11.0, 15.0, 16.0]
    assert (c["dropped"], c["out_of_order"], c["last_frame_number"]) == (3, 1, 16)


def test_bad_values_become_invalid_samples_and_errors_stay_inside():
    mailbox = Mailbox()
    drv = _fed_driver(mailbox)
    _feed(drv, _server_info())
    _feed(drv, _frame(1, position=(float("nan"), 0.0, 0.0)))
    assert mailbox.samples[-1][1] is False and drv.health().state == HealthState.DEGRADED
    assert "non-finite pose" in drv.health().detail
    _feed(drv, _frame(2, params=0))
    assert mailbox.samples[-1][1] is False and "tracking lost" in drv.health().detail
    _feed(drv, _frame(3, mid=5000, transmit=1000))  # a transmit before the exposure: no latency
    assert mailbox.samples[-1][2]["latency_ns"] == 0

    class Broken:
        def write(self, *a, **k):
            raise RuntimeError("mailbox gone")

    drv.ctx.output = Broken()
    _feed(drv, _frame(4))  # must not raise
    assert drv.health().counters["internal_errors"] == 1 and drv.health().errors >= 1
    drv._on_datagram(b"\x07\x00\x10\x00garbage", ("127.0.0.1", 1511))
    assert drv.health().counters["malformed"] == 1


def test_an_unsupported_natnet_version_is_a_clear_fault():
    drv = _fed_driver(Mailbox())
    _feed(drv, _server_info((5, 0)))
    h = drv.health()
    assert h.state == HealthState.FAULT and "NatNet 5.0 is not supported (2.0 to 4.x are)" in h.detail


# ---------------------------------------------------------- the embedded simulation's Motive
def test_embedded_simulation_serves_the_plants_rigid_body_and_follows_its_fault_flags(ports, tmp_path):
    import os
    import threading

    import yaml
    from harness import DEFAULT_YAML

    from gateway.config import parse_config
    from gateway.runtime.sim_process import Simulation

    data = yaml.safe_load(DEFAULT_YAML.read_text())
    data["sim"]["shm_name"] = f"hdlr-test-natnet-{os.getpid()}-{ports[0]}"
    data["sim"]["natnet"].update(
        {"command_port": ports[0], "data_port": ports[1], "position_noise_m": 0.0, "orientation_noise_deg": 0.0}
    )
    # the config loader refuses a driver pointed elsewhere than the embedded simulator
    data["sources"]["marker"]["driver"].update({"command_port": ports[0], "data_port": ports[1]})
    # in this process: the simulator must not raise the test runner's threads to SCHED_FIFO
    data["sim"]["sched_fifo_priority"] = None
    sim = Simulation(parse_config(data, "<test>"))
    assert sim.uses_natnet()
    thread = threading.Thread(target=sim.run, kwargs={"duration_s": 30.0}, daemon=True)
    thread.start()
    mailbox = Mailbox()
    truth_out = np.zeros(1, sim.truth.dtype)

    async def run() -> None:
        block = {**data["sources"]["marker"]["driver"], "command_port": ports[0], "frame_timeout_ms": 300}
        drv = NatNetMarker(NatNetConfig.model_validate(block), DriverContext("marker", output=mailbox))
        await drv.start()
        try:
            await wait_for(lambda: drv.health().state == HealthState.OK, 10, "driver OK")
            await asyncio.sleep(0.3)
            t_ns, valid, f = mailbox.samples[-1]
            truth = sim.truth.read(truth_out)[0]["rb_in_mocap"].copy()
            await asyncio.sleep(0.05)
            later = sim.truth.read(truth_out)[0]["rb_in_mocap"].copy()
            # The rigid body in the mocap frame, as the plant has it.  The sample is tens of ms
            # old (Motive latency, frame period, the loaded io loop) and the crane moves, so the
            # bound is 5 mm plus how far the body moves in 100 ms.
            speed = np.linalg.norm(later["position"] - truth["position"]) / 0.05
            assert valid and np.linalg.norm(np.asarray(f["position"]) - truth["position"]) < 0.005 + 0.1 * speed
            assert abs(abs(float(np.dot(f["quaternion"], truth["quaternion"]))) - 1.0) < 1e-3
            assert str(drv.version) == data["sim"]["natnet"]["natnet_version"]
            sim.set_faults(stop_marker=True)
            await wait_for(lambda: drv.health().state == HealthState.FAULT, 3, "FAULT on stop_marker")
            sim.set_faults(stop_marker=False, invalid_marker=True)
            await wait_for(lambda: drv.health().state == HealthState.DEGRADED, 3, "DEGRADED on invalid_marker")
            assert mailbox.samples[-1][1] is False
            sim.set_faults(invalid_marker=False)
            await wait_for(lambda: drv.health().state == HealthState.OK and mailbox.samples[-1][1], 3, "OK again")
        finally:
            await drv.stop()

    try:
        asyncio.run(run())
    finally:
        sim.stop_requested = True
        thread.join(10)
        sim.close()
    assert not thread.is_alive() and sim.natnet is None
