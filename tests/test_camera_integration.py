"""The eye-in-hand camera path in a real gateway: the synthetic stereo camera rendered in the
camera process, tracked by VO, published on ``tcp/slam`` and ``target``; a killed ORB-SLAM3
worker makes the source unavailable and is restarted while the core loop carries on."""

from __future__ import annotations

import os
import signal
import time

import cv2
import numpy as np
import pytest
from harness import GatewayProcess, Probe, children_of, make_config

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def _nearest_truth(probe: Probe, msg: dict) -> dict | None:
    with probe.lock:
        truths = [m for _t, m in probe.messages.get("sim/truth/tcp", ())]
    if not truths:
        return None
    return min(truths, key=lambda m: abs(m["t_ns"] - msg["t_ns"]))


def _wait_tracking(probe: Probe, timeout: float, what: str) -> dict:
    def check():
        h = probe.latest("health")
        return h if h and h["mode"] == "FUSED" and h["drivers"].get("slam", {}).get("state") == "OK" else None

    try:
        return probe.wait_for(check, timeout, what)
    except AssertionError as exc:
        h = probe.latest("health") or {}
        raise AssertionError(
            f"{exc}; last health: mode {h.get('mode')}, slam {h.get('drivers', {}).get('slam')}"
        ) from None


def _camera_config(
    tmp_path, timeout_ms: float | None = None, backend: dict | None = None, hold_ms: float | None = None
):
    def mutate(data):
        d = data["sources"]["slam"]["driver"]
        d["camera"]["fps"] = 10
        if backend is not None:
            d["backend"] = backend
        if timeout_ms is not None:
            data["sources"]["slam"]["timeout_ms"] = timeout_ms
        if hold_ms is not None:
            data["sources"]["slam"]["hold_ms"] = hold_ms

    return make_config(tmp_path, mutate, camera="rendered")


def test_rendered_camera_is_tracked_and_published_with_the_markers(tmp_path):
    # 10 frames/s here (CI has 2 cores): under that load a pose may be ~0.5 s old when the next comes
    path, data = _camera_config(tmp_path, timeout_ms=1000)
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(data["zenoh"]["listen"][0], f"hdlr/{data['machine']}/{data['boom']}")
        _wait_tracking(probe, 120, "FUSED with the VO tracking")
        t0 = time.monotonic()
        probe.wait_for(
            lambda: len([m for m in probe.since("tcp/slam", t0) if m["valid"]]) >= 60, 60, "60 valid tcp/slam messages"
        )
        pairs = []
        for msg in [m for m in probe.since("tcp/slam", t0) if m["valid"]]:
            truth = _nearest_truth(probe, msg)
            if truth is not None and abs(truth["t_ns"] - msg["t_ns"]) < 30e6:
                pairs.append((msg["position"], truth["position"]))
        assert len(pairs) >= 20
        est, true = np.array(pairs).transpose(1, 0, 2)
        # The VO TCP, mapped into base through the configured extrinsics, follows the true
        # TCP: its motion over the window matches the truth's to 1 cm + 10 % of the path.
        # (Its absolute pose drifts, as any VO does -- 1 to 10 cm after 20 s of this scene,
        # from run to run -- which the fusion's re-anchoring absorbs; it stays within the
        # core's plausibility gate.)
        travelled = float(np.linalg.norm(np.diff(true, axis=0), axis=1).sum())
        assert travelled > 0.05, travelled  # the crane moved and was followed
        follow = np.linalg.norm((est - est[0]) - (true - true[0]), axis=1)
        assert np.median(follow) < 0.01 + 0.1 * travelled, (np.percentile(follow, [50, 90, 100]), travelled)
        absolute = np.linalg.norm(est - true, axis=1)
        assert np.median(absolute) < data["sources"]["slam"]["max_deviation_m"], np.percentile(absolute, [50, 100])
        health = probe.latest("health")
        counters = health["drivers"]["slam"]["counters"]
        assert counters["frames"] >= counters["tracked"] > 0
        target = probe.wait_for(lambda: probe.latest("target"), 30, "a target message")
        assert target["frame"] == "cam" and target["tool"]["id"] == 0
        assert probe.wait_for(lambda: (t := probe.latest("target")) and t["tool"]["valid"], 30, "the tool marker seen")
        # the camera preview for the cabin UI: a JPEG of the left image at half size, at most
        # at the preview rate (2 Hz by default), with the markers drawn (the tool's in green)
        t1 = time.monotonic()
        raw = probe.wait_for(lambda: probe.latest("camera/left/jpeg"), 30, "a camera/left/jpeg image")["_raw"]
        image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (188, 336, 3), None if image is None else image.shape
        time.sleep(3.0)
        n = len(probe.since("camera/left/jpeg", t1))
        assert 1 <= n <= 2.0 * (time.monotonic() - t1) + 2, n
        assert probe.latest("health")["drivers"]["slam"]["counters"]["previews"] > 0
        assert gw.stop() == 0
        assert "Traceback" not in gw.log()
    finally:
        if probe is not None:
            probe.close()
        gw.close()


@pytest.fixture(scope="module")
def vocabulary(tmp_path_factory):
    """A small site vocabulary, trained on renders of another wall (as on a real site)."""
    from drivers.orb_vocabulary import extract_orb_descriptors, save_vocabulary, train_vocabulary
    from drivers.stereo_types import StereoCalibration
    from sim_drivers.plant import Plant, default_hiab033_params
    from sim_drivers.stereo_render import StereoRenderer
    from sim_drivers.stereo_scene import Scene

    plant = Plant(default_hiab033_params())
    scene = Scene.facing_camera(plant.T_base_cam(), seed=7, wall_size_m=(20.0, 12.0), texel_m=0.006)
    renderer = StereoRenderer(scene, StereoCalibration.ideal(672, 376, 350.0, 0.12), seed=7)
    images = []
    for t in np.linspace(0.0, 20.0, 8):
        plant.reset(plant.params.script.position(t), t)
        images.append(renderer.render(plant.T_base_cam(), t)[0])
    desc, index = extract_orb_descriptors(images, n_features=800)
    path = tmp_path_factory.mktemp("voc") / "site_voc.txt"
    save_vocabulary(train_vocabulary(desc, index, k=8, levels=3), path)
    return path


def _worker_pid(camera_pid: int) -> int | None:
    for pid in children_of(camera_pid):
        try:
            cmdline = open(f"/proc/{pid}/cmdline", "rb").read()
        except OSError:
            continue
        if b"multiprocessing" in cmdline:
            return pid
    return None


def test_killed_orbslam3_worker_makes_slam_unavailable_and_is_restarted(tmp_path, vocabulary):
    # ORB-SLAM3 with its mapping threads shares these 2 cores with the whole gateway: a pose
    # arrives up to ~0.5 s after its frame here, so the source's freshness bound is relaxed
    # and its own hold: the default's (250 ms), not default.yaml's 500 ms for the opencv VO --
    # once, inside the whole suite, no invalid tcp/slam came within 20 s of the kill with 500
    path, data = _camera_config(
        tmp_path,
        timeout_ms=1500,
        backend={"type": "orbslam3", "vocabulary": str(vocabulary), "features": 1000},
        hold_ms=250,
    )
    gw = GatewayProcess(path)
    probe = None
    try:
        probe = Probe(data["zenoh"]["listen"][0], f"hdlr/{data['machine']}/{data['boom']}")
        # ORB-SLAM3 on these loaded cores drifts by centimetres and the fusion's gate drops
        # some of its poses, so FUSED comes and goes: what matters is that it tracks
        probe.wait_for(
            lambda: (
                (h := probe.latest("health"))
                and h["drivers"].get("slam", {}).get("state") == "OK"
                and (m := probe.latest("tcp/slam"))
                and m["valid"]
            ),
            150,
            "ORB-SLAM3 tracking",
        )
        status = probe.query("cmd/status")[1]
        camera_pid = status["processes"]["camera"]["pid"]
        ticks_before = status["loop"]["ticks"]
        worker = probe.wait_for(lambda: _worker_pid(camera_pid), 10, "the ORB-SLAM3 worker process")
        os.kill(worker, signal.SIGKILL)
        t_kill = time.monotonic()
        # the source becomes unavailable: tcp/slam invalid, the marker carries on alone
        probe.wait_for(
            lambda: any(not m["valid"] for m in probe.since("tcp/slam", t_kill)), 20, "tcp/slam invalid after the kill"
        )
        probe.wait_for(
            lambda: any(h["mode"] == "MARKER_ONLY" for h in probe.since("health", t_kill)),
            20,
            "MARKER_ONLY while ORB-SLAM3 restarts",
        )
        # ... and is back with a new worker, re-anchored in the same vo frame
        probe.wait_for(
            lambda: (
                (h := probe.latest("health"))
                and h["drivers"]["slam"]["state"] == "OK"
                and h["drivers"]["slam"]["counters"].get("vo_restarts", 0) >= 1
                and h
            ),
            150,
            "the restarted worker tracking again",
        )
        new_worker = _worker_pid(camera_pid)
        assert new_worker is not None and new_worker != worker
        t_back = time.monotonic()
        probe.wait_for(lambda: any(m["valid"] for m in probe.since("tcp/slam", t_back)), 20, "tcp/slam valid again")
        # the core loop and the camera process carried on: no restart, ticks went on
        status = probe.query("cmd/status")[1]
        assert status["processes"]["camera"]["restarts"] == 0 and status["processes"]["core"]["restarts"] == 0
        assert status["processes"]["camera"]["pid"] == camera_pid
        assert status["loop"]["ticks"] > ticks_before
        halts = [m for m in probe.since("health", t_kill) if m["mode"] == "HALT"]
        assert not halts, "the marker kept the gateway out of HALT"
        assert gw.stop() == 0
        assert "Traceback" not in gw.log()
    finally:
        if probe is not None:
            probe.close()
        gw.close()
