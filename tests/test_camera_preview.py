"""The camera preview (``camera/left/jpeg``): the left image with the detected markers drawn,
JPEG-encoded by the stereo_vo driver at its preview rate, handed to io through shared memory."""

from __future__ import annotations

import asyncio
import math
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from test_stereo_vo_driver import CALIB, _pose, _ScriptedSource, _ScriptedVO, _Writer

from drivers.base import DriverContext
from drivers.stereo_vo import MarkersConfig, StereoVo, StereoVoConfig, render_preview
from gateway.ipc.links import JpegWriter
from gateway.ipc.mailbox import SegmentLayout, SharedSegment
from gateway.ipc.records import CAMERA_JPEG, CAMERA_JPEG_BYTES
from sim_drivers.stereo_render import render_marker_view

WIDTH, HEIGHT = 640, 360
K = np.array([[500.0, 0.0, (WIDTH - 1) / 2.0], [0.0, 500.0, (HEIGHT - 1) / 2.0], [0.0, 0.0, 1.0]])


def _facing(position):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", math.pi).as_matrix()
    T[:3, 3] = position
    return T


def _scene():
    """A tool marker (id 0) on the left, an OOI marker (id 1) on the right."""
    image = np.full((HEIGHT, WIDTH), 128, np.uint8)
    for marker_id, x in ((0, -0.25), (1, 0.25)):
        view = render_marker_view(K, _facing([x, 0.0, 1.0]), marker_id, 0.15, WIDTH, HEIGHT)
        image = np.where(view != 128, view, image)
    return image


def _decode(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a JPEG"
    return img


def test_the_preview_draws_each_detected_marker_in_its_role_colour():
    from drivers.aruco_markers import MarkerDetector

    image = _scene()
    detections = [(o.id, o.corners) for o in MarkerDetector(K, np.zeros(5), default_size_m=0.15).detect(image)]
    assert sorted(i for i, _ in detections) == [0, 1]
    markers = MarkersConfig(tool_id=0, ooi_ids=[1, 2, 3])
    jpeg, (w, h) = render_preview(image, detections, markers, 0.5, 80)
    assert jpeg[:2] == b"\xff\xd8" and (w, h) == (WIDTH // 2, HEIGHT // 2)
    img = _decode(jpeg).astype(int)
    assert img.shape == (HEIGHT // 2, WIDTH // 2, 3)
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    green = (g > 150) & (r < 140) & (b < 140)
    orange = (r > 200) & (g > 100) & (g < 200) & (b < 90)
    left, right = slice(0, WIDTH // 4), slice(WIDTH // 4, WIDTH // 2)
    # the tool's outline is green and on the left, the OOI's orange and on the right
    assert green[:, left].sum() > 50 and green[:, right].sum() < 10
    assert orange[:, right].sum() > 50 and orange[:, left].sum() < 10
    # with nothing detected nothing is drawn: the image stays grey
    plain = _decode(render_preview(image, [], markers, 0.5, 80)[0]).astype(int)
    assert (np.abs(plain[..., 1] - plain[..., 2]) < 25).all()


def test_the_driver_limits_the_preview_to_its_rate():
    class Paced(_ScriptedSource):
        def read(self):
            time.sleep(0.01)  # 100 frames/s
            return super().read()

    class Driver(StereoVo):
        def make_source(self):
            return source

        def make_backend(self, setup):
            return _ScriptedVO([_pose(0.01 * i) for i in range(300)])

        def anchor_pose(self, frame, first):
            return None

        def live_clock(self):
            return False

    source = Paced(150, CALIB)
    images: list[tuple[bytes, int, int]] = []

    def preview(jpeg, w, h, t_ns):
        images.append((jpeg, w, h))
        return True

    cfg = StereoVoConfig(
        type="stereo_vo",
        camera={"type": "euroc", "sequence": "/nonexistent"},
        preview={"rate_hz": 4.0, "scale": 0.5, "quality": 60},
    )
    drv = Driver(cfg, DriverContext(name="slam", output=_Writer(), preview=preview))

    async def go():
        await drv.start()
        t0 = time.monotonic()
        while drv._thread.is_alive() and time.monotonic() - t0 < 10:
            await asyncio.sleep(0.01)
        await drv.stop()
        return time.monotonic() - t0

    elapsed = asyncio.run(go())
    assert drv.frames == 150
    expected = elapsed * 4.0
    assert 2 <= len(images) <= expected + 2, (len(images), elapsed)
    for jpeg, w, h in images:
        assert (w, h) == (CALIB.width // 2, CALIB.height // 2)
        assert _decode(jpeg).shape[:2] == (h, w)
    assert drv.health().counters["previews"] == len(images)


def test_a_disabled_preview_encodes_nothing():
    cfg = StereoVoConfig(type="stereo_vo", camera={"type": "euroc", "sequence": "/x"}, preview={"enabled": False})
    calls = []
    drv = StereoVo(cfg, DriverContext(name="slam", output=_Writer(), preview=lambda *a: calls.append(a) or True))
    drv._maybe_preview(np.zeros((48, 64), np.uint8), 0)
    assert calls == []


def test_the_jpeg_slot_carries_the_image_and_refuses_one_too_large():
    layout = SegmentLayout()
    layout.add_slot("camera_jpeg", CAMERA_JPEG)
    seg = SharedSegment(layout, f"hdlr-test-jpeg-{time.monotonic_ns()}", create=True)
    try:
        slot = seg.slot("camera_jpeg")
        writer = JpegWriter(slot)
        jpeg = render_preview(_scene(), [], None, 1.0, 70)[0]
        assert writer(jpeg, WIDTH, HEIGHT, 123)
        rec = slot.read()[0]
        assert int(rec["count"]) == 1 and int(rec["t_ns"]) == 123
        assert (int(rec["width"]), int(rec["height"])) == (WIDTH, HEIGHT)
        assert rec["data"][: int(rec["length"])].tobytes() == jpeg
        assert not writer(b"\xff" * (CAMERA_JPEG_BYTES + 1), 1, 1, 124)
        assert int(slot.read()[0]["count"]) == 1  # the old image stands
    finally:
        seg.close()
        seg.unlink()
