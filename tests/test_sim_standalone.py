"""``hdlr-gateway sim`` on its own, and a gateway started separately that uses it."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from harness import REPO, GatewayProcess, Probe, make_config, shm_entries

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


@pytest.mark.parametrize("sim_first", [True, False], ids=["sim-first", "gateway-first"])
def test_separate_simulator_feeds_a_separately_started_gateway(tmp_path, sim_first):
    path, data = make_config(tmp_path, lambda d: d["sim"].update({"embedded": False}))
    root = f"hdlr/{data['machine']}/{data['boom']}"
    sim_log = open(tmp_path / "sim.log", "wb")
    sim = gw = probe = None

    def start_sim():
        return subprocess.Popen(
            [sys.executable, "-m", "gateway.cli", "sim", "--config", str(path)],
            stdout=sim_log,
            stderr=subprocess.STDOUT,
            cwd=REPO,
        )

    try:
        if sim_first:
            sim = start_sim()
        gw = GatewayProcess(path)
        if not sim_first:
            sim = start_sim()
        probe = Probe(data["zenoh"]["listen"][0], root)
        health = probe.wait_for(
            lambda: (h := probe.latest("health")) and h["mode"] != "HALT" and h, 60, "a mode other than HALT"
        )
        assert health["processes"]["sim"]["alive"] is False  # not the gateway's child
        assert probe.wait_for(lambda: probe.latest("sim/truth/tcp"), 10, "truth from the separate simulator")
        # The gateway has no sim child; the simulator's segment is its own.
        assert data["sim"]["shm_name"] in shm_entries()
        sim.send_signal(signal.SIGINT)
        assert sim.wait(timeout=20) == 0, (tmp_path / "sim.log").read_text()[-2000:]
        assert data["sim"]["shm_name"] not in shm_entries()
        # Without its devices the gateway halts, and says why.
        h = probe.wait_for(lambda: (h := probe.latest("health")) and h["mode"] == "HALT" and h, 10, "HALT")
        assert "joint encoders invalid or stale" in h["halt_reasons"]
        assert gw.stop() == 0
    finally:
        if probe is not None:
            probe.close()
        if gw is not None:
            gw.close()
        if sim is not None and sim.poll() is None:
            sim.kill()
            sim.wait(timeout=10)
        sim_log.close()
