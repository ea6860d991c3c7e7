"""P-V in the embedded simulation through the real paths: encoders over CANopen, valves over
Modbus, the rendered eye-in-hand camera with VO and ArUco markers in the camera process, the
sequence in the io process.  ``cmd/positioning/goto`` on an OOI board must end within 10 mm of
the goal by the simulator's truth (``sim/truth/ooi/<NAME>``, ``sim/truth/tool``)."""

from __future__ import annotations

import numpy as np
import pytest
from harness import GatewayProcess, Probe, make_config

# Not in the default run (pyproject: -m 'not hil'): this one gateway needs about 1.7 cores
# with the crane still.  On the 2-core machine of 2026-12-20, with the simulated CAN bus in a
# process of its own, it passed 3 of 3 runs on its own (about 60 s each) but failed once
# inside the full suite (the board's markers not seen within 60 s of reaching the viewing
# pose; the message now says what was seen).  `pytest -m hil tests/test_positioning_integration.py`
# runs it; issue 12 stays open on it.
pytestmark = [pytest.mark.integration, pytest.mark.hil, pytest.mark.timeout(600)]

Q_VIEW = [0.0, 0.3, -0.8, 0.0, 0.5, 0.0]  # sim.plant.q_initial: the VO start pose the wall faces
STANDOFF = 0.05


def _config(tmp_path):
    def mutate(data):
        d = data["sources"]["slam"]["driver"]
        cam = d["camera"]
        cam["fps"] = 10
        # the wall 0.75 m ahead of the start view, one board of three 4 cm markers round a point
        # within the tool's reach; the single big wall markers are left out of this scene
        cam["wall_distance_m"] = 0.75
        cam["ooi_markers"] = []
        cam["ooi_boards"] = [{"name": "board1", "x_m": 0.1, "y_m": -0.1, "marker_ids": [10, 11, 12]}]
        d["markers"]["ooi_ids"] = [10, 11, 12]
        d["markers"]["sizes_m"] = {0: 0.04, 10: 0.04, 11: 0.04, 12: 0.04}
        d["markers"]["every_n_frames"] = 1
        data["sources"]["slam"]["timeout_ms"] = 500
        # On the shared 2-core machine the rendered camera and its VO take a core: the encoder
        # frames then come up to ~50 ms apart now and then (the gateway's journal showed
        # "HALT (joint encoders invalid or stale)" several times a second with the defaults,
        # 30 ms per PDO and 50 ms per sample), and every HALT drops the motion
        data["encoders"]["timeout_ms"] = 150
        data["encoders"]["driver"]["pdo_timeout_ms"] = 120
        # The simulator stands for the machine's own controllers, which have CPUs of their own:
        # a high CPU share keeps the camera process from starving its CAN nodes (at real-time
        # priority it starves the camera instead: no VO for a minute)
        data["sim"]["nice"] = -15
        data["positioning"] = {
            "oois": {"board1": {"marker_ids": [10, 11, 12]}},
            "tool_point_tcp": [0.0, 0.0, 0.25],  # sim.plant.T_tcp_tool: the marker is on the tip
            "look_frames": 4,
            "settle_s": 0.8,
            "target_timeout_s": 5.0,
        }
        data["pipeline"]["controller"] = {
            "law": "pt1",
            "kp": 6.0,
            "time_constant_s": 0.02,
            "feedforward": [4.0, 5.0, 4.0, 2.0, 2.0, 2.0],
            "deadband_compensation": [0.07, 0.06, 0.06, 0.09, 0.09, 0.09],  # a little above the valves' dead zones
            "goto_tolerance": 0.0005,
            "max_command": 0.8,
            "rate_limit_per_s": 10.0,
            "max_speed": [0.15, 0.12, 0.15, 0.3, 0.3, 0.3],
            "max_accel": [0.3, 0.25, 0.3, 0.6, 0.6, 0.6],
        }

    return make_config(tmp_path, mutate, camera="rendered")


def test_goto_ooi_ends_within_10_mm_of_the_goal_by_the_truth(tmp_path):
    path, data = _config(tmp_path)
    gw = GatewayProcess(path)
    probe = None
    try:
        # the rendered camera, VO and the simulation start together: give the listener time
        probe = Probe(data["zenoh"]["listen"][0], f"hdlr/{data['machine']}/{data['boom']}", wait_s=180)
        probe.wait_for(lambda: (h := probe.latest("health")) and h["mode"] != "HALT", 120, "the gateway out of HALT")
        ok, reply = probe.query("cmd/positioning/goto", {"joints": Q_VIEW})
        assert ok, reply

        def at_view():
            j = probe.latest("joints")
            return j and max(abs(a - b) for a, b in zip(j["positions"], Q_VIEW)) < 0.003

        probe.wait_for(at_view, 60, "the crane at the viewing pose")

        def board_seen():
            t = probe.latest("target")
            return t and all(m["valid"] for m in t["ooi"]) and t["tool"]["valid"]

        try:
            probe.wait_for(board_seen, 60, "the tool and the board's markers seen")
        except AssertionError as exc:
            t, h = probe.latest("target") or {}, probe.latest("health") or {}
            seen = {m.get("id"): (m.get("valid"), m.get("age_ms")) for m in [t.get("tool") or {}, *t.get("ooi", [])]}
            slam = h.get("drivers", {}).get("slam", {})
            raise AssertionError(
                f"{exc}; markers (valid, age ms): {seen}; mode {h.get('mode')} {h.get('halt_reasons')}; "
                f"slam {slam.get('state')} {slam.get('detail')!r}, sample age {slam.get('last_sample_age_ms')} ms"
            ) from None
        # refused before anything moves: an unknown OOI, a bad tolerance
        ok, reply = probe.query("cmd/positioning/goto", {"ooi": "nowhere"})
        assert not ok and "ooi: unknown OOI 'nowhere'" in reply["error"]
        ok, reply = probe.query("cmd/positioning/goto", {"ooi": "board1", "tolerance_m": 0.0})
        assert not ok and "tolerance_m" in reply["error"]

        ok, reply = probe.query(
            "cmd/positioning/goto",
            {
                "ooi": "board1",
                "tolerance_m": 0.003,
                "max_iterations": 5,
                "calibration": "trajectory",
                "standoff_m": STANDOFF,
            },
        )
        assert ok, reply
        final = probe.wait_for(
            lambda: (m := probe.latest("positioning")) and m["phase"] in ("done", "failed", "aborted") and m,
            420,
            "the positioning to end",
        )
        board = probe.latest("sim/truth/ooi/board1")
        tool = probe.latest("sim/truth/tool")
        assert board is not None and tool is not None
        from scipy.spatial.transform import Rotation

        w, x, y, z = board["quaternion"]
        normal = Rotation.from_quat([x, y, z, w]).as_matrix()[:, 2]
        goal = np.asarray(board["position"]) + STANDOFF * normal
        error = float(np.linalg.norm(np.asarray(tool["position"]) - goal))
        print(f"positioning: {final}\ntrue tool-to-goal error {error * 1000:.1f} mm")
        assert final["phase"] == "done", final
        assert error <= 0.010, (error, final)
        assert final["calibration"]["method"] == "trajectory" and final["visual_control_inputs"] >= 1
        assert gw.stop() == 0
        assert "Traceback" not in gw.log()
    finally:
        if probe is not None:
            probe.close()
        gw.close()
