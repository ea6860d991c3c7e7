"""The stereo_vo driver's own logic, with scripted parts in place of camera and VO backend:
what reaches the SLAM mailbox, when it is valid, which frame it is in, and health."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from core.se3 import make_transform, so3_exp, transform_from_pose
from drivers.base import DriverContext, HealthState
from drivers.stereo_types import StereoCalibration, StereoCamera, StereoFrame, TrackingState, VoBackend, VoResult
from drivers.stereo_vo import StereoVo, StereoVoConfig
from gateway.config import ConfigError, parse_config


class _Writer:
    def __init__(self) -> None:
        self.samples: list[dict] = []

    def write(self, t_ns, valid, **fields):
        self.samples.append({"t_ns": t_ns, "valid": bool(valid), **fields})


class _ScriptedSource(StereoCamera):
    """Frames 0..n-1 (then the end, like a recording), optionally failing once."""

    fps = 30.0

    def __init__(self, n: int, calibration: StereoCalibration, rectified: bool = True, fail_at: int | None = None):
        self.n, self.calibration, self.rectified, self.fail_at = n, calibration, rectified, fail_at
        self.i = 0
        self.opened = self.closed = False

    def open(self):
        self.opened = True

    def read(self):
        if self.fail_at is not None and self.i == self.fail_at:
            self.fail_at = None
            raise OSError("USB cable pulled")
        if self.i >= self.n:
            return None
        img = np.full((self.calibration.height, self.calibration.width), self.i % 256, np.uint8)
        frame = StereoFrame(
            t_ns=1_000_000_000 + self.i * 33_000_000, left=img, right=img, index=self.i, rectified=self.rectified
        )
        self.i += 1
        return frame

    def close(self):
        self.closed = True

    @classmethod
    def from_config(cls, config, ctx):
        raise AssertionError("the tests build their source themselves")


class _ScriptedVO(VoBackend):
    """Returns the poses (or states) it was given, one per frame."""

    def __init__(self, script):
        self.script = list(script)
        self.calls = 0
        self.closed = False

    def track(self, left, right, t_s):
        item = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        if isinstance(item, TrackingState):
            return VoResult(None, item, 0.0, "scripted")
        return VoResult(item, TrackingState.OK, 123.0)

    def reset(self):
        pass

    def close(self):
        self.closed = True

    @classmethod
    def from_config(cls, config, setup):
        raise AssertionError("the tests build their backend themselves")


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    return make_transform(so3_exp(np.array([0.0, 0.0, yaw])), np.array([x, 0.0, 0.0]))


def _driver(source, vo, initial=None, live=False, markers=None):
    class Scripted(StereoVo):
        def make_source(self):
            return source

        def make_backend(self, setup):
            self.backend_args = (setup.K, setup.baseline_m, setup.width, setup.height)
            return vo

        def anchor_pose(self, frame, first):
            self.anchor_calls.append(first)
            return initial if first else None

        def live_clock(self):
            return live

    cfg = StereoVoConfig(type="stereo_vo", camera={"type": "euroc", "sequence": "/nonexistent"}, markers=markers)
    writer = _Writer()
    drv = Scripted(cfg, DriverContext(name="slam", output=writer))
    drv.anchor_calls = []
    return drv, writer


def _run_to_end(drv, timeout=5.0):
    async def go():
        await drv.start()
        deadline = time.monotonic() + timeout
        while drv._thread.is_alive() and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        await drv.stop()

    asyncio.run(go())


def _poses(writer):
    return [transform_from_pose(np.asarray(s["position"]), np.asarray(s["quaternion"])) for s in writer.samples]


CALIB = StereoCalibration.ideal(64, 48, 50.0, 0.12)


def test_tracked_poses_are_anchored_at_the_known_start_pose():
    T_vo_start = _pose(0.5, 0.3)
    session = [np.eye(4), _pose(0.1), _pose(0.2, 0.1)]
    drv, w = _driver(_ScriptedSource(3, CALIB), _ScriptedVO(session), initial=T_vo_start)
    _run_to_end(drv)
    got = _poses(w)
    assert [s["valid"] for s in w.samples] == [True, True, True]
    for T, S in zip(got, session):
        assert np.allclose(T, T_vo_start @ S, atol=1e-9)
    assert w.samples[0]["quality"] == 123.0 and w.samples[-1]["count"] == 3


def test_without_a_known_start_the_vo_frame_is_the_first_camera_pose():
    session = [_pose(1.0), _pose(1.1)]  # a backend whose first pose is not the identity
    drv, w = _driver(_ScriptedSource(2, CALIB), _ScriptedVO(session))
    _run_to_end(drv)
    got = _poses(w)
    assert np.allclose(got[0], session[0]) and np.allclose(got[1], session[1])


def test_lost_tracking_writes_invalid_samples_and_a_new_session_is_re_anchored():
    script = [
        np.eye(4),
        _pose(0.3),
        TrackingState.LOST,
        TrackingState.NOT_INITIALIZED,
        np.eye(4),
        _pose(0.05),
    ]  # the backend restarted: its new origin is where it was
    drv, w = _driver(_ScriptedSource(6, CALIB), _ScriptedVO(script))
    _run_to_end(drv)
    assert [s["valid"] for s in w.samples] == [True, True, False, False, True, True]
    got = _poses(w)
    assert np.allclose(got[2], got[1]) and np.allclose(got[3], got[1])  # the last good pose is held
    # re-anchored on the last good pose: odometry continues in the same vo frame
    assert np.allclose(got[4], got[1]) and np.allclose(got[5], got[1] @ _pose(0.05))
    assert drv.lost == 1 and drv.tracked == 4 and drv.frames == 6


def test_a_new_session_is_anchored_where_the_encoders_put_the_camera():
    # live camera: the gateway's kinematic prediction anchors every session (start and restart)
    predicted = {"calls": 0}

    def predict(t_ns):
        predicted["calls"] += 1
        return _pose(2.0 + predicted["calls"], 0.2)  # where the encoders say the camera is

    class Live(StereoVo):
        def make_source(self):
            return _ScriptedSource(5, CALIB)

        def make_backend(self, setup):
            return _ScriptedVO([np.eye(4), _pose(0.1), TrackingState.NOT_INITIALIZED, _pose(5.0), _pose(5.1)])

    cfg = StereoVoConfig(type="stereo_vo", camera={"type": "euroc", "sequence": "/nonexistent"})
    w = _Writer()
    drv = Live(cfg, DriverContext(name="slam", output=w, predict_camera_pose=predict))

    async def go():
        await drv.start()
        while drv.frames < 5:
            await asyncio.sleep(0.005)
        await drv.stop()

    drv.live_clock = lambda: True
    asyncio.run(go())
    got = _poses(w)
    assert predicted["calls"] == 2 and drv.anchors == 2
    assert np.allclose(got[0], _pose(3.0, 0.2))  # session 1 at the prediction
    assert np.allclose(got[1], _pose(3.0, 0.2) @ _pose(0.1))
    assert np.allclose(got[3], _pose(4.0, 0.2))  # session 2 at the new prediction,
    assert np.allclose(got[4], _pose(4.0, 0.2) @ np.linalg.inv(_pose(5.0)) @ _pose(5.1))  # not at 5.0


def test_a_session_the_backend_re_anchored_itself_is_anchored_from_the_encoders():
    # ORB-SLAM3's restarted worker goes on from its last good pose (sessions 1 -> 2): the
    # camera moved meanwhile, so the driver anchors the new session at the prediction
    class Restarting(_ScriptedVO):
        sessions = 1

        def track(self, left, right, t_s):
            if self.calls == 2:
                self.sessions = 2
            return super().track(left, right, t_s)

    class Live(StereoVo):
        def make_source(self):
            return _ScriptedSource(4, CALIB)

        def make_backend(self, setup):
            return Restarting([np.eye(4), _pose(0.1), _pose(0.1), _pose(0.15)])

    predictions = iter([_pose(1.0), _pose(7.0)])
    cfg = StereoVoConfig(type="stereo_vo", camera={"type": "euroc", "sequence": "/nonexistent"})
    w = _Writer()
    drv = Live(cfg, DriverContext(name="slam", output=w, predict_camera_pose=lambda t: next(predictions)))
    drv.live_clock = lambda: True

    async def go():
        await drv.start()
        while drv.frames < 4:
            await asyncio.sleep(0.005)
        await drv.stop()

    asyncio.run(go())
    got = _poses(w)
    assert drv.anchors == 2
    assert np.allclose(got[1], _pose(1.0) @ _pose(0.1))
    assert np.allclose(got[2], _pose(7.0))  # the new session, where the encoders say
    assert np.allclose(got[3], _pose(7.0) @ np.linalg.inv(_pose(0.1)) @ _pose(0.15))


def test_health_follows_tracking_and_the_end_of_a_recording():
    drv, w = _driver(_ScriptedSource(2, CALIB), _ScriptedVO([np.eye(4), TrackingState.LOST]))
    _run_to_end(drv)
    h = drv.health()
    assert h.state == HealthState.STOPPED
    assert h.counters == {"frames": 2, "tracked": 1, "lost": 1, "anchors": 1, "previews": 0}


def test_a_camera_error_is_a_fault_and_capture_goes_on():
    source = _ScriptedSource(3, CALIB, fail_at=1)
    drv, w = _driver(source, _ScriptedVO([np.eye(4)]), live=True)
    seen = []

    async def go():
        await drv.start()
        for _ in range(300):
            seen.append(drv.health().state)
            if drv.frames >= 3:
                break
            await asyncio.sleep(0.005)
        await drv.stop()

    asyncio.run(go())
    assert HealthState.FAULT in seen and drv.frames == 3 and drv._health.errors == 1
    assert source.closed


def test_unrectified_frames_are_rectified_and_poses_are_of_the_physical_left_camera():
    # a rig whose right camera is toed in: rectification rotates the left camera (R_left)
    R = so3_exp(np.array([0.0, 0.05, 0.0]))
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    calib = StereoCalibration(64, 48, K, np.zeros(5), K, np.zeros(5), R, np.array([-0.12, 0.0, 0.0]))
    session = [np.eye(4), _pose(0.2, 0.1)]
    drv, w = _driver(_ScriptedSource(2, calib, rectified=False), _ScriptedVO(session))
    _run_to_end(drv)
    R1 = calib.rectifier().R_left
    assert not np.allclose(R1, np.eye(3))
    T_rect_cam = np.eye(4)
    T_rect_cam[:3, :3] = R1
    expected = np.linalg.inv(T_rect_cam) @ session[1] @ T_rect_cam
    assert np.allclose(_poses(w)[1], expected, atol=1e-9)
    K_rect, baseline, width, height = drv.backend_args
    assert (width, height) == (64, 48) and baseline == pytest.approx(0.12, rel=1e-6)


def test_recorded_stamps_are_replaced_by_receipt_time_and_live_stamps_kept():
    drv, w = _driver(_ScriptedSource(1, CALIB), _ScriptedVO([np.eye(4)]), live=False)
    before = time.monotonic_ns()
    _run_to_end(drv)
    assert w.samples[0]["t_ns"] >= before  # a recording's clock is not this machine's
    drv, w = _driver(_ScriptedSource(1, CALIB), _ScriptedVO([np.eye(4)]), live=True)

    async def go():
        await drv.start()
        while drv.frames < 1:
            await asyncio.sleep(0.005)
        await drv.stop()

    asyncio.run(go())
    assert w.samples[0]["t_ns"] == 1_000_000_000


def _camera_config(driver: dict) -> dict:
    import yaml
    from harness import DEFAULT_YAML

    data = yaml.safe_load(DEFAULT_YAML.read_text())
    data["sources"]["slam"]["driver"] = driver
    return data


@pytest.mark.parametrize(
    "driver, expected",
    [
        ({"type": "stereo_vo", "camera": {"type": "zed"}}, "camera.calibration_file: required key is missing"),
        ({"type": "stereo_vo", "camera": {"type": "euroc"}}, "camera.sequence: required key is missing"),
        (
            {
                "type": "stereo_vo",
                "camera": {"type": "zed", "calibration_file": "SN1.conf"},
                "backend": {"type": "orbslam3"},
            },
            "backend.vocabulary: required key is missing",
        ),
        ({"type": "stereo_vo", "camera": {"type": "webcam"}}, "camera.type = 'webcam': unknown camera type"),
        ({"type": "stereo_vo", "camera": {"type": "euroc", "sequnce": "d"}}, "camera.sequnce: unknown key"),
        ({"type": "stereo_vo", "camera": "zed"}, "expected a block like {type: zed, ...}"),
        (
            {
                "type": "stereo_vo",
                "camera": {"type": "euroc", "sequence": "d"},
                "markers": {"tool_id": 1, "ooi_ids": [1, 2]},
            },
            "tool_id 1 is also listed",
        ),
    ],
)
def test_config_errors_name_the_missing_or_wrong_key(driver, expected):
    with pytest.raises(ConfigError) as info:
        parse_config(_camera_config(driver), "gw.yaml")
    assert "sources.slam.driver" in str(info.value) and expected in str(info.value)
