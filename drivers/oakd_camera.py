"""The Luxonis OAK-D stereo camera (its two global-shutter mono cameras and IMU) over depthai 3.

The pipeline runs the left (``CAM_B``) and right (``CAM_C``) mono cameras as raw GRAY8
outputs at one size and rate, plus, optionally, the raw accelerometer and gyroscope.  The
host pairs left and right by sequence number (the two sensors are hardware-synchronised,
so equal numbers mean the same exposure) and attaches the IMU samples received since the
previous frame.

Time: depthai stamps every message on the host's ``std::chrono::steady_clock`` (after its
own device-host clock sync), which on Linux is ``CLOCK_MONOTONIC`` — the gateway's clock.
Frames are stamped at the middle of the exposure.

Calibration comes from the device's EEPROM (``readCalibration``): intrinsics scaled to the
output size, the first coefficients of depthai's 14 (OpenCV order ``k1 k2 p1 p2 k3 k4 k5
k6 s1..s4 τx τy``), and ``getCameraExtrinsics(CAM_B, CAM_C)``, which depthai stores as
OpenCV's ``p_right = R p_left + T`` in centimetres (≈ ``[-7.5, 0, 0]`` on an OAK-D).
IMU samples stay in the IMU chip's own axes.
"""

from __future__ import annotations

import datetime
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from drivers.base import DriverContext
from drivers.stereo_calibration_file import parse_resolution
from drivers.stereo_types import CameraConfig, StereoCalibration, StereoCalibrationError, StereoCamera, StereoFrame

#  Output sizes of the OAK-D's OV9282 mono sensors (native 1280x800) that keep its aspect
#  ratio or crop to 720p; depthai scales the intrinsics accordingly.
OAKD_MONO_RESOLUTIONS = ((640, 400), (1280, 720), (1280, 800))
OAKD_MAX_FPS = 120
#  How long ``open`` waits for the device list; depthai's own default search is 10 s.
DEVICE_SEARCH_TIMEOUT_S = 3.0


class OakdCameraError(RuntimeError):
    """No OAK device, the wrong one, an unusable calibration, or the device was lost."""


def timedelta_to_ns(delta: datetime.timedelta) -> int:
    """depthai's timestamps are ``timedelta`` since the steady clock's epoch → integer ns."""
    return (delta // datetime.timedelta(microseconds=1)) * 1000


# -- calibration ---------------------------------------------------------------------------


def _distortion(handler: Any, socket: Any, name: str) -> np.ndarray:
    import depthai as dai

    model = handler.getDistortionModel(socket)
    if model != dai.CameraModel.Perspective:
        raise StereoCalibrationError(
            f"OAK calibration: the {name} camera ({socket}) uses the {model} lens model;"
            " only the perspective (OpenCV rational) model is supported"
        )
    coefficients = np.asarray(handler.getDistortionCoefficients(socket), dtype=float)
    if coefficients.size < 5 or not np.all(np.isfinite(coefficients)):
        raise StereoCalibrationError(
            f"OAK calibration: the {name} camera ({socket}) has distortion"
            f" {coefficients.tolist()}, expected at least 5 finite coefficients"
        )
    if coefficients.size > 8 and np.any(coefficients[8:] != 0.0):
        raise StereoCalibrationError(
            f"OAK calibration: the {name} camera ({socket}) has thin-prism or tilt terms"
            f" {coefficients[8:].tolist()}, which this rectifier does not model"
        )
    # k4..k6 (OpenCV's rational model) are kept when present: dropping them would change
    # the undistortion, not merely simplify it.
    if coefficients.size >= 8 and np.any(coefficients[5:8] != 0.0):
        return coefficients[:8]
    return coefficients[:5]


def calibration_from_handler(
    handler: Any, width: int, height: int, left_socket: Any = None, right_socket: Any = None
) -> StereoCalibration:
    """A ``dai.CalibrationHandler`` → :class:`StereoCalibration` for ``width``×``height`` outputs.

    The sockets default to ``CAM_B`` (left) and ``CAM_C`` (right), the OAK-D's mono pair.
    """
    import depthai as dai

    left_socket = dai.CameraBoardSocket.CAM_B if left_socket is None else left_socket
    right_socket = dai.CameraBoardSocket.CAM_C if right_socket is None else right_socket
    try:
        K_left = np.asarray(handler.getCameraIntrinsics(left_socket, int(width), int(height)), dtype=float)
        K_right = np.asarray(handler.getCameraIntrinsics(right_socket, int(width), int(height)), dtype=float)
        extrinsics = np.asarray(handler.getCameraExtrinsics(left_socket, right_socket), dtype=float)
    except RuntimeError as exc:
        raise StereoCalibrationError(
            f"OAK calibration has no usable data for {left_socket} / {right_socket}: {exc}"
        ) from exc
    if extrinsics.shape != (4, 4):
        raise StereoCalibrationError(
            f"OAK calibration: extrinsics {left_socket} → {right_socket} are"
            f" {extrinsics.tolist()}, expected a 4x4 transform"
        )
    D_left = _distortion(handler, left_socket, "left")
    D_right = _distortion(handler, right_socket, "right")
    try:
        return StereoCalibration(
            int(width), int(height), K_left, D_left, K_right, D_right, extrinsics[:3, :3], extrinsics[:3, 3] / 100.0
        )  # cm → m
    except StereoCalibrationError as exc:
        raise StereoCalibrationError(f"OAK calibration ({left_socket} → {right_socket}): {exc}") from exc


def calibration_from_json(eeprom: dict | str | os.PathLike, width: int, height: int) -> StereoCalibration:
    """The OAK's EEPROM calibration as JSON (a dict, or a file from ``eepromToJsonFile``)."""
    import depthai as dai

    if not isinstance(eeprom, dict):
        path = Path(eeprom)
        try:
            eeprom = json.loads(path.read_text())
        except OSError as exc:
            raise StereoCalibrationError(f"{path}: cannot read the OAK calibration ({exc.strerror})") from exc
        except json.JSONDecodeError as exc:
            raise StereoCalibrationError(f"{path}: not valid JSON ({exc})") from exc
    try:
        handler = dai.CalibrationHandler.fromJson(eeprom)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise StereoCalibrationError(f"OAK calibration JSON rejected by depthai: {exc}") from exc
    return calibration_from_handler(handler, width, height)


# -- host-side pairing ---------------------------------------------------------------------


class StereoPairer:
    """Pairs left and right frames by sequence number; unmatched older frames are dropped.

    One camera can deliver a frame the other skipped (a USB hiccup); keeping at most
    ``depth`` unmatched frames per side bounds memory and latency.
    """

    def __init__(self, depth: int = 8) -> None:
        self.depth = depth
        self._left: dict[int, Any] = {}
        self._right: dict[int, Any] = {}
        self.dropped = 0

    def add(self, side: str, message: Any) -> None:
        pending = self._left if side == "left" else self._right
        pending[int(message.getSequenceNum())] = message
        while len(pending) > self.depth:
            del pending[min(pending)]
            self.dropped += 1

    def pop(self) -> tuple[Any, Any] | None:
        common = self._left.keys() & self._right.keys()
        if not common:
            return None
        sequence = min(common)
        for pending in (self._left, self._right):
            for stale in [s for s in pending if s < sequence]:
                del pending[stale]
                self.dropped += 1
        return self._left.pop(sequence), self._right.pop(sequence)


def imu_rows(imu_messages: list) -> np.ndarray:
    """``dai.IMUData`` messages → (k, 7) rows ``[t_s, gx, gy, gz, ax, ay, az]`` (rad/s, m/s²),
    each stamped with its gyroscope sample's time (the accelerometer of the same report is
    within one report period of it)."""
    rows = []
    for message in imu_messages:
        for packet in message.packets:
            gyro, accel = packet.gyroscope, packet.acceleroMeter
            t_s = timedelta_to_ns(gyro.getTimestamp()) * 1e-9
            rows.append((t_s, gyro.x, gyro.y, gyro.z, accel.x, accel.y, accel.z))
    return np.asarray(rows, dtype=float).reshape(-1, 7)


class ImuBuffer:
    """IMU rows waiting for the frame they precede."""

    def __init__(self) -> None:
        self._rows = np.zeros((0, 7))

    def extend(self, rows: np.ndarray) -> None:
        if len(rows):
            self._rows = np.vstack([self._rows, rows])

    def take_until(self, t_s: float) -> np.ndarray:
        """Rows up to ``t_s`` (inclusive), in time order; later ones stay for the next frame."""
        order = np.argsort(self._rows[:, 0], kind="stable")
        rows = self._rows[order]
        split = int(np.searchsorted(rows[:, 0], t_s, side="right"))
        self._rows = rows[split:]
        return rows[:split]


# -- device --------------------------------------------------------------------------------


def find_device(mxid: str | None, timeout_s: float = DEVICE_SEARCH_TIMEOUT_S) -> Any:
    """The ``dai.DeviceInfo`` of the OAK to open (the only one, or the one with ``mxid``),
    found within ``timeout_s`` — or a clear error."""
    import depthai as dai

    deadline = time.monotonic() + timeout_s
    while True:
        devices = dai.Device.getAllAvailableDevices()
        if mxid is None and devices:
            if len(devices) > 1:
                raise OakdCameraError(
                    "several OAK devices found ("
                    + ", ".join(d.getDeviceId() for d in devices)
                    + "); give the mxid of one"
                )
            return devices[0]
        for device in devices:
            if device.getDeviceId() == mxid or device.name == mxid:
                return device
        if time.monotonic() >= deadline:
            found = ", ".join(d.getDeviceId() for d in devices) or "none"
            wanted = f"OAK device {mxid}" if mxid else "any OAK device"
            raise OakdCameraError(
                f"{wanted} not found within {timeout_s:.1f} s (found: {found}); is it plugged in,"
                " powered, visible to this container (udev rules, /dev/bus/usb) and not in use"
                " by another process?"
            )
        time.sleep(0.2)


def build_pipeline(pipeline: Any, width: int, height: int, fps: float, imu_rate_hz: int | None) -> dict:
    """Add the mono pair (and the IMU when ``imu_rate_hz``) to ``pipeline``; return the host queues."""
    import depthai as dai

    queues = {}
    for side, socket in (("left", dai.CameraBoardSocket.CAM_B), ("right", dai.CameraBoardSocket.CAM_C)):
        camera = pipeline.create(dai.node.Camera).build(socket)
        output = camera.requestOutput((int(width), int(height)), dai.ImgFrame.Type.GRAY8, fps=float(fps))
        queues[side] = output.createOutputQueue(maxSize=4, blocking=False)
    if imu_rate_hz:
        imu = pipeline.create(dai.node.IMU)
        imu.enableIMUSensor([dai.IMUSensor.ACCELEROMETER_RAW, dai.IMUSensor.GYROSCOPE_RAW], int(imu_rate_hz))
        imu.setBatchReportThreshold(1)  # send every report at once: latency over USB efficiency
        imu.setMaxBatchReports(10)
        queues["imu"] = imu.out.createOutputQueue(maxSize=50, blocking=False)
    return queues


class OakdCameraConfig(CameraConfig):
    """``camera: {type: oakd, ...}``: a Luxonis OAK-D over depthai 3."""

    mxid: str | None = None  # the device's id (None: the first found)
    resolution: str = "640x400"
    fps: float = Field(default=30.0, gt=0, le=120)
    imu: bool = True  # stream the IMU where present


class OakdCamera(StereoCamera):
    """A :class:`StereoCamera` over an OAK-D's mono pair (``calibration`` is set by ``open``).

    ``read`` waits at most ``frame_timeout_s`` for a left/right pair and returns ``None``
    when none came; it raises :class:`OakdCameraError` when the device is gone.
    """

    def __init__(
        self,
        mxid: str | None = None,
        resolution: str = "640x400",
        fps: float = 30,
        imu: bool = True,
        imu_rate_hz: int = 200,
        frame_timeout_s: float = 1.0,
        search_timeout_s: float = DEVICE_SEARCH_TIMEOUT_S,
    ) -> None:
        _, width, height = parse_resolution(resolution)
        if (width, height) not in OAKD_MONO_RESOLUTIONS:
            raise ValueError(
                f"resolution {resolution!r} is not an OAK-D mono output; use one of "
                + ", ".join(f"{w}x{h}" for w, h in OAKD_MONO_RESOLUTIONS)
            )
        if not 0 < fps <= OAKD_MAX_FPS:
            raise ValueError(f"fps must be in (0, {OAKD_MAX_FPS}], got {fps}")
        if imu and not 0 < imu_rate_hz <= 500:
            raise ValueError(f"imu_rate_hz must be in (0, 500], got {imu_rate_hz}")
        self.mxid = mxid
        self.width, self.height, self.fps = width, height, float(fps)
        self.imu = bool(imu)
        self.imu_rate_hz = int(imu_rate_hz)
        self.frame_timeout_s = float(frame_timeout_s)
        self.search_timeout_s = float(search_timeout_s)
        self.calibration = None  # type: ignore[assignment]  # read from the device by open()
        self._device: Any = None
        self._pipeline: Any = None
        self._queues: dict = {}
        self._pairer = StereoPairer()
        self._imu_buffer = ImuBuffer()
        self._index = 0

    Config = OakdCameraConfig

    @classmethod
    def from_config(cls, config: OakdCameraConfig, ctx: DriverContext) -> OakdCamera:
        return cls(mxid=config.mxid, resolution=config.resolution, fps=config.fps, imu=config.imu)

    def open(self) -> None:
        import depthai as dai

        info = find_device(self.mxid, self.search_timeout_s)
        try:
            self._device = dai.Device(info)
            self.calibration = calibration_from_handler(self._device.readCalibration(), self.width, self.height)
            self._pipeline = dai.Pipeline(self._device)
            self._queues = build_pipeline(
                self._pipeline, self.width, self.height, self.fps, self.imu_rate_hz if self.imu else None
            )
            self._pipeline.start()
        except RuntimeError as exc:
            self.close()
            raise OakdCameraError(
                f"OAK device {info.getDeviceId()}: could not start the stereo pipeline: {exc}"
            ) from exc

    def read(self) -> StereoFrame | None:
        import depthai as dai

        if self._pipeline is None:
            raise RuntimeError("OakdCamera: call open() before read()")
        deadline = time.monotonic() + self.frame_timeout_s
        try:
            while True:
                for side in ("left", "right"):
                    for message in self._queues[side].tryGetAll():
                        self._pairer.add(side, message)
                if "imu" in self._queues:
                    self._imu_buffer.extend(imu_rows(self._queues["imu"].tryGetAll()))
                pair = self._pairer.pop()
                if pair is not None:
                    break
                if not self._pipeline.isRunning():
                    raise OakdCameraError("OAK pipeline stopped: the device was disconnected or crashed")
                if time.monotonic() >= deadline:
                    return None
                time.sleep(0.001)
        except OakdCameraError:
            raise
        except (RuntimeError, dai.MessageQueue.QueueException) as exc:
            # depthai closes the queues (QueueException) or raises an XLink RuntimeError
            # when the device goes away.
            raise OakdCameraError(f"OAK device lost: {exc}") from exc
        left, right = pair
        t_ns = timedelta_to_ns(left.getTimestamp(dai.CameraExposureOffset.MIDDLE))
        imu = self._imu_buffer.take_until(t_ns * 1e-9) if self.imu else None
        frame = StereoFrame(
            t_ns=t_ns,
            left=np.ascontiguousarray(left.getCvFrame()),
            right=np.ascontiguousarray(right.getCvFrame()),
            index=self._index,
            rectified=False,
            imu=imu,
        )
        for side, image in (("left", frame.left), ("right", frame.right)):
            if image.shape != (self.height, self.width) or image.dtype != np.uint8:
                raise OakdCameraError(
                    f"OAK {side} camera delivered {image.dtype} {image.shape}, expected uint8"
                    f" ({self.height}, {self.width})"
                )
        self._index += 1
        return frame

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass  # already stopped by a device loss; closing must still release the device
            self._pipeline = None
        if self._device is not None:
            self._device.close()
            self._device = None
        self._queues = {}

    def __enter__(self) -> OakdCamera:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
