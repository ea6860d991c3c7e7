"""The ZED stereo camera over plain UVC (no ZED SDK), and its factory calibration file.

The thesis's eye-in-hand camera is a ZED on the boom tip.  Over UVC it delivers one
side-by-side image (left | right, 2·width × height) per grab; this driver splits it, turns
it grey and stamps it.  The SDK is not used: it needs CUDA, and the gateway only needs the
raw pair and the factory calibration.

The factory calibration file ``SN<serial>.conf`` is read by
:func:`drivers.stereo_calibration_file.load_zed_conf`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import Field

from drivers.base import DriverContext
from drivers.stereo_calibration_file import ZED_RESOLUTIONS, load_calibration_file, parse_resolution
from drivers.stereo_types import CameraConfig, StereoCalibration, StereoCamera, StereoFrame

#  Frame rates the ZED firmware offers per mode (ZED / ZED 2 / ZED Mini datasheets).
ZED_FRAME_RATES = {"VGA": (15, 30, 60, 100), "HD": (15, 30, 60), "FHD": (15, 30), "2K": (15,)}


class ZedCameraError(RuntimeError):
    """The ZED cannot be opened, delivers the wrong images, or is gone for good."""


class ZedWrongImageError(ZedCameraError):
    """The device delivers images of the wrong size or kind: not a ZED, or not in this mode."""


# -- the camera ----------------------------------------------------------------------------


def _default_capture_factory(device: str | int, api: int) -> Any:
    import cv2

    return cv2.VideoCapture(device, api)


class ZedCameraConfig(CameraConfig):
    """``camera: {type: zed, ...}``: a ZED over UVC (side-by-side frames)."""

    device: str = "/dev/video0"  # the UVC device
    resolution: str = "672x376"  # per eye: 672x376, 1280x720, 1920x1080, 2208x1242
    fps: int = Field(default=30, gt=0, le=120)
    calibration_file: str  # the factory SN<serial>.conf, or the project's stereo YAML


class ZedCamera(StereoCamera):
    """A :class:`StereoCamera` over a ZED's UVC stream (``/dev/videoN``, via OpenCV's V4L2 backend).

    ``capture_factory(device, api)`` builds the capture object (``cv2.VideoCapture`` by
    default; tests inject a fake).  ``read`` stamps each frame with the monotonic clock
    right after ``grab`` returns, minus ``latency_ns`` (the camera's exposure-to-dequeue
    delay, if measured): the gateway's mailboxes and fusion all run on
    ``CLOCK_MONOTONIC``, while the driver's buffer stamps OpenCV exposes are on a clock it
    does not specify.  A failed grab makes ``read`` release and re-open the device and
    return ``None``; after ``max_reopen_failures`` re-opens in a row fail, ``read`` raises.
    """

    def __init__(
        self,
        device: str | int = "/dev/video0",
        resolution: str = "672x376",
        fps: int = 30,
        *,
        calibration_file: str | os.PathLike,
        capture_factory: Callable[[Any, int], Any] | None = None,
        latency_ns: int = 0,
        max_reopen_failures: int = 10,
        reopen_interval_s: float = 0.5,
    ) -> None:
        mode, width, height = parse_resolution(resolution)
        if mode is None:
            raise ValueError(
                f"resolution {resolution!r} is not a ZED mode; use one of "
                + ", ".join(f"{w}x{h} ({m})" for m, (w, h) in ZED_RESOLUTIONS.items())
            )
        if fps not in ZED_FRAME_RATES[mode]:
            raise ValueError(f"the ZED runs {mode} ({width}x{height}) at {ZED_FRAME_RATES[mode]} fps, not {fps}")
        if max_reopen_failures < 1:
            raise ValueError(f"max_reopen_failures must be at least 1, got {max_reopen_failures}")
        self.device = device
        self.mode, self.width, self.height, self.fps = mode, width, height, int(fps)
        self.calibration: StereoCalibration = load_calibration_file(calibration_file, f"{width}x{height}")
        self.latency_ns = int(latency_ns)
        self.max_reopen_failures = int(max_reopen_failures)
        self.reopen_interval_s = float(reopen_interval_s)
        self._capture_factory = capture_factory or _default_capture_factory
        self._capture: Any = None
        self._started = False
        self._index = 0
        self._reopen_failures = 0
        self._last_reopen = -float("inf")
        self.reopens = 0

    Config = ZedCameraConfig

    @classmethod
    def from_config(cls, config: ZedCameraConfig, ctx: DriverContext) -> ZedCamera:
        return cls(config.device, config.resolution, config.fps, calibration_file=config.calibration_file)

    # lifecycle
    def open(self) -> None:
        self._open_capture()
        self._started = True

    def _open_capture(self) -> None:
        import cv2

        capture = self._capture_factory(self.device, cv2.CAP_V4L2)
        if capture is None or not capture.isOpened():
            if capture is not None:
                capture.release()
            raise ZedCameraError(f"cannot open the ZED at {self.device} (V4L2): no such device or it is busy")
        capture.set(cv2.CAP_PROP_FRAME_WIDTH, 2 * self.width)
        capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        capture.set(cv2.CAP_PROP_FPS, self.fps)
        # With V4L2's default 4 queued buffers a slow reader grabs frames up to 4 periods old
        # and stamps them "now"; one buffer keeps the frame fresh and its stamp honest.
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        got = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if got != (2 * self.width, self.height):
            capture.release()
            raise ZedWrongImageError(self._size_message(*got))
        self._capture = capture

    def close(self) -> None:
        self._started = False
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def __enter__(self) -> ZedCamera:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # frames
    def _size_message(self, width: int, height: int) -> str:
        return (
            f"{self.device} delivers {width}x{height} images, but a ZED in {self.mode} gives"
            f" {2 * self.width}x{self.height} (two {self.width}x{self.height} eyes side by side);"
            " is this device a ZED, and is the mode supported?"
        )

    def split(self, side_by_side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One side-by-side UVC image → (left, right) uint8 grey, each (height, width)."""
        import cv2

        image = np.asarray(side_by_side)
        if image.ndim not in (2, 3) or image.shape[:2] != (self.height, 2 * self.width):
            raise ZedWrongImageError(
                self._size_message(image.shape[1] if image.ndim >= 2 else 0, image.shape[0] if image.ndim >= 1 else 0)
            )
        if image.dtype != np.uint8:
            raise ZedWrongImageError(f"{self.device} delivers {image.dtype} images, expected 8-bit")
        if image.ndim == 3:
            channels = image.shape[2]
            if channels == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            elif channels == 4:
                image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
            elif channels == 2:  # raw YUYV (CAP_PROP_CONVERT_RGB off): luma is channel 0
                image = image[:, :, 0]
            elif channels == 1:
                image = image[:, :, 0]
            else:
                raise ZedWrongImageError(
                    f"{self.device} delivers {channels}-channel images, expected grey, BGR or YUYV"
                )
        return (np.ascontiguousarray(image[:, : self.width]), np.ascontiguousarray(image[:, self.width :]))

    def read(self) -> StereoFrame | None:
        if not self._started:
            raise RuntimeError(f"ZedCamera({self.device}): call open() before read()")
        if self._capture is None:
            self._try_reopen()
            return None
        if not self._capture.grab():
            self._capture.release()
            self._capture = None
            self._try_reopen()
            return None
        t_ns = time.monotonic_ns() - self.latency_ns
        ok, image = self._capture.retrieve()
        if not ok or image is None:
            self._capture.release()
            self._capture = None
            self._try_reopen()
            return None
        left, right = self.split(image)
        frame = StereoFrame(t_ns=t_ns, left=left, right=right, index=self._index, rectified=False)
        self._index += 1
        return frame

    def _try_reopen(self) -> None:
        wait = self._last_reopen + self.reopen_interval_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._last_reopen = time.monotonic()
        try:
            self._open_capture()
        except ZedWrongImageError:
            raise  # a wrong device does not get better by retrying
        except ZedCameraError as exc:
            self._reopen_failures += 1
            if self._reopen_failures >= self.max_reopen_failures:
                raise ZedCameraError(
                    f"the ZED at {self.device} is lost: {self._reopen_failures} re-opens failed in a row ({exc})"
                ) from exc
            return
        self._reopen_failures = 0
        self.reopens += 1
