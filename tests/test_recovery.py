"""A crashed io or simulation process is restarted and the gateway carries on."""

from __future__ import annotations

import os
import signal
import time

import pytest
from harness import GatewayProcess, Probe, make_config, pid_alive

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


def _mode(probe: Probe, mode: str, timeout: float, **processes_restarts: int) -> dict:
    def check():
        h = probe.latest("health")
        if not h or h["mode"] != mode:
            return None
        if any(h["processes"][name]["restarts"] != n for name, n in processes_restarts.items()):
            return None
        return h

    return probe.wait_for(check, timeout, f"mode {mode} with restarts {processes_restarts}")


def test_io_and_sim_crashes_are_survived(tmp_path):
    path, data = make_config(tmp_path)
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(data["zenoh"]["listen"][0], f"hdlr/{data['machine']}/{data['boom']}")
        _mode(probe, "FUSED", 60)
        pids = {k: v["pid"] for k, v in probe.query("cmd/status")[1]["processes"].items()}

        # io carries the Zenoh session: the client reconnects to the restarted one by itself.
        os.kill(pids["io"], signal.SIGKILL)
        t_kill = time.monotonic()
        h = _mode(probe, "FUSED", 60, io=1)
        assert h["processes"]["io"]["pid"] != pids["io"] and not pid_alive(pids["io"])
        # health is the first key the new io publishes; the state keys follow at their rates
        probe.wait_for(lambda: probe.since("tcp/marker", t_kill), 10, "state keys flowing again after the io restart")

        # The simulation (the devices) dies: HALT while it is gone, then back.
        os.kill(pids["sim"], signal.SIGKILL)
        _mode(probe, "FUSED", 60, io=1, sim=1)
        assert probe.query("cmd/status")[1]["processes"]["core"]["pid"] == pids["core"], "the core never restarted"
        assert gw.stop() == 0
        assert "Traceback" not in gw.log()
    finally:
        if probe is not None:
            probe.close()
        gw.close()


def test_a_hung_camera_process_is_restarted_after_its_own_timeout(tmp_path):
    def mutate(data):
        data["processes"]["camera_heartbeat_timeout_ms"] = 2500

    path, data = make_config(tmp_path, mutate)
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(data["zenoh"]["listen"][0], f"hdlr/{data['machine']}/{data['boom']}")
        _mode(probe, "FUSED", 60)
        camera = probe.query("cmd/status")[1]["processes"]["camera"]["pid"]
        os.kill(camera, signal.SIGSTOP)  # hung: alive, but no heartbeat
        t_stop = time.monotonic()
        h = probe.wait_for(
            lambda: (h := probe.latest("health")) and h["processes"]["camera"]["restarts"] == 1 and h,
            30,
            "the hung camera process restarted",
        )
        waited = time.monotonic() - t_stop
        # not at the io/core timeout (0.5 s): the camera's own, longer one
        assert waited > 2.0, waited
        assert h["processes"]["camera"]["pid"] != camera and not pid_alive(camera)
        _mode(probe, "FUSED", 60, camera=1)
        assert gw.stop() == 0
    finally:
        if probe is not None:
            probe.close()
        gw.close()


SLOW_DRIVER = '''
import asyncio
from drivers.base import PoseSource


class SlowToFail(PoseSource):
    """A plugin source whose device never comes up, and whose every retry waits 2 s on it
    (a connect timeout on a real network) before it fails."""

    attempts = 0

    async def start(self):
        SlowToFail.attempts += 1
        if SlowToFail.attempts > 1:
            await asyncio.sleep(2.0)
        raise ConnectionError(f"device unreachable (attempt {SlowToFail.attempts})")

    async def stop(self):
        pass
'''


def test_a_driver_retrying_slowly_does_not_make_io_look_hung(tmp_path):
    # A third-party driver (entry point hdlr_gateway.drivers) whose start takes seconds to
    # fail: the retries must not pause io's heartbeat (0.5 s) and get io restarted.
    plugin = tmp_path / "plugin"
    (plugin / "slowdrv-0.dist-info").mkdir(parents=True)
    (plugin / "slowdrv-0.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: slowdrv\nVersion: 0\n")
    (plugin / "slowdrv-0.dist-info" / "entry_points.txt").write_text(
        "[hdlr_gateway.drivers]\nslow_to_fail = slowdrv_module:SlowToFail\n"
    )
    (plugin / "slowdrv_module.py").write_text(SLOW_DRIVER)

    def mutate(data):
        data["sources"]["marker"]["driver"] = {"type": "slow_to_fail"}

    path, data = make_config(tmp_path, mutate)
    env = {"PYTHONPATH": os.pathsep.join(filter(None, [str(plugin), os.environ.get("PYTHONPATH")]))}
    gw = GatewayProcess(path, env=env)
    probe = None
    try:
        probe = Probe(data["zenoh"]["listen"][0], f"hdlr/{data['machine']}/{data['boom']}")
        h = probe.wait_for(
            lambda: (h := probe.latest("health")) and "attempt 3" in h["drivers"]["marker"]["detail"] and h,
            60,
            "the plugin driver retried twice",
        )
        assert h["drivers"]["marker"]["state"] == "FAULT"
        assert h["processes"]["io"]["restarts"] == 0, h["processes"]
        # the pipeline acts on the missing source: the camera alone carries the TCP
        _mode(probe, "SLAM_ONLY", 30, io=0)
        assert gw.stop() == 0
    finally:
        if probe is not None:
            probe.close()
        gw.close()
