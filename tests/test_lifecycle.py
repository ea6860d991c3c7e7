"""A gateway's whole life, each test with a gateway of its own (and none other running: the
module of tests/test_integration.py keeps one up for all its tests): SIGTERM stops every
process and leaves no shared memory, a dead core zeroes the valves and ends the gateway
with status 3, systemd's READY and watchdog."""

from __future__ import annotations

import os
import signal
import socket
import time

import pytest
from harness import (
    STARTUP_S,
    UP,
    GatewayProcess,
    Probe,
    descendants_of,
    goto_until_driving,
    make_config,
    pid_alive,
    shm_entries,
)
from harness import endpoint_of as _endpoint
from harness import root_of as _root
from harness import wait_mode as _wait_mode

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def test_sigterm_stops_everything_and_leaves_no_shared_memory(tmp_path):
    path, data = make_config(tmp_path)
    before = shm_entries()
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(_endpoint(data), _root(data))
        _wait_mode(probe, UP, STARTUP_S)
        children = descendants_of(gw.pid)
        assert len(children) >= 5, children  # core, io, camera, sim, its CAN bus (+ the resource tracker)
        assert {f for f in shm_entries() if f.startswith(f"hdlr-{gw.pid}-")}, "the gateway's segment exists"
        assert data["sim"]["shm_name"] in shm_entries()
        code = gw.stop(signal.SIGTERM)
        assert code == 0, gw.log()[-3000:]
        # The resource tracker exits when it sees its pipe close, a moment after the supervisor.
        probe.wait_for(lambda: not [p for p in children if pid_alive(p)], 5, f"children {children} gone")
        ours = {e for e in shm_entries() - before if e.startswith(f"hdlr-{gw.pid}-") or e == data["sim"]["shm_name"]}
        assert ours == set(), ours
        log = gw.log()
        assert "Traceback" not in log, log[-3000:]
    finally:
        if probe is not None:
            probe.close()
        gw.close()


def test_core_death_zeroes_valves_and_exits_nonzero(tmp_path):
    path, data = make_config(tmp_path, lambda d: d["processes"].update({"restart_children": True}))
    before = shm_entries()
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(_endpoint(data), _root(data))
        _wait_mode(probe, UP, STARTUP_S)
        goto_until_driving(probe, [0.3, 0.5, -0.6, 0.2, 0.4, 0.1])
        core_pid = probe.query("cmd/status")[1]["processes"]["core"]["pid"]
        sim_pid = probe.query("cmd/status")[1]["processes"]["sim"]["pid"]
        os.kill(core_pid, signal.SIGKILL)
        # The simulated valve controller sees the valves zeroed and disabled before the end.
        last = probe.wait_for(
            lambda: (m := probe.latest("sim/truth/joints")) and not m["valves_enabled"] and m,
            3,
            "the device's last state: valves disabled",
        )
        assert last["valves"] == [0.0] * 6
        code = gw.proc.wait(timeout=30)
        assert code == 3, gw.log()[-3000:]
        assert "core process exited" in gw.log()
        assert not pid_alive(sim_pid)
        assert not {
            e for e in shm_entries() - before if e.startswith(f"hdlr-{gw.pid}-") or e == data["sim"]["shm_name"]
        }
    finally:
        if probe is not None:
            probe.close()
        gw.close()


def test_systemd_ready_and_heartbeat_watchdog(tmp_path):
    path, data = make_config(tmp_path)
    sock_path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(sock_path)
    server.settimeout(0.5)
    gw = GatewayProcess(path, env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "400000"})
    received: list[str] = []
    try:
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline and not (
            any("READY=1" in m for m in received) and sum("WATCHDOG=1" in m for m in received) >= 3
        ):
            try:
                received.append(server.recv(4096).decode())
            except TimeoutError:
                pass
        ready = [m for m in received if "READY=1" in m]
        assert ready, received
        assert "STATUS=mode " in ready[0]
        assert sum("WATCHDOG=1" in m for m in received) >= 3
        assert gw.stop() == 0
        try:
            while True:
                received.append(server.recv(4096).decode())
        except TimeoutError:
            pass
        assert any("STOPPING=1" in m for m in received)
    finally:
        server.close()
        gw.close()
