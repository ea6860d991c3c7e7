"""OAK-D over depthai 3, host-only: the EEPROM calibration (built in memory, or as JSON)
becomes an OpenCV calibration that rectifies a synthetic pair; frames pair by sequence
number, IMU rows attach to the frame they precede; no device gives a clear, bounded error."""

from __future__ import annotations

import datetime
import json
import time

import cv2
import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from drivers.oakd_camera import (  # noqa: E402
    ImuBuffer,
    OakdCamera,
    OakdCameraError,
    StereoPairer,
    build_pipeline,
    calibration_from_handler,
    calibration_from_json,
    find_device,
    imu_rows,
    timedelta_to_ns,
)
from drivers.stereo_types import StereoCalibrationError  # noqa: E402

LEFT, RIGHT = dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C
# An OAK-D-like EEPROM: intrinsics at the sensor's 1280x800, rational distortion, right
# camera 7.5 cm to the right (stored, as depthai does, as p_right = R p_left + t in cm).
K_LEFT_800P = [[795.5, 0.0, 641.25], [0.0, 796.0, 398.5], [0.0, 0.0, 1.0]]
K_RIGHT_800P = [[797.0, 0.0, 638.0], [0.0, 797.5, 402.0], [0.0, 0.0, 1.0]]
D_LEFT = [-4.5, 14.0, -0.0005, 0.0003, -15.0, -4.55, 14.1, -14.9, 0, 0, 0, 0, 0, 0]
D_RIGHT = [0.05, -0.1, 0.0002, -0.0001, 0.02, 0, 0, 0, 0, 0, 0, 0, 0, 0]
RVEC = np.array([0.004, -0.012, 0.003])
CENTRE_RIGHT_CM = np.array([7.5, 0.05, -0.08])


def oak_handler(distortion_left=D_LEFT, distortion_right=D_RIGHT):
    R_left_right = cv2.Rodrigues(RVEC)[0]
    R = R_left_right.T
    t = -R @ CENTRE_RIGHT_CM
    handler = dai.CalibrationHandler()
    handler.setCameraIntrinsics(LEFT, K_LEFT_800P, 1280, 800)
    handler.setCameraIntrinsics(RIGHT, K_RIGHT_800P, 1280, 800)
    handler.setDistortionCoefficients(LEFT, list(distortion_left))
    handler.setDistortionCoefficients(RIGHT, list(distortion_right))
    handler.setCameraExtrinsics(LEFT, RIGHT, R.tolist(), t.tolist(), [-7.5, 0.0, 0.0])
    handler.setStereoLeft(LEFT, np.eye(3).tolist())
    handler.setStereoRight(RIGHT, np.eye(3).tolist())
    return handler


def test_eeprom_calibration_scaled_and_in_metres():
    calib = calibration_from_handler(oak_handler(), 640, 400)
    assert (calib.width, calib.height) == (640, 400)
    np.testing.assert_allclose(calib.K_left, [[397.75, 0, 320.625], [0, 398.0, 199.25], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(calib.K_right[0, 0], 398.5, rtol=1e-6)
    np.testing.assert_allclose(calib.D_left, D_LEFT[:8], rtol=1e-6)  # rational terms kept
    np.testing.assert_allclose(calib.D_right, D_RIGHT[:5], rtol=1e-6)  # plain k1..k3
    np.testing.assert_allclose(-calib.R.T @ calib.T, CENTRE_RIGHT_CM / 100, atol=1e-7)
    assert calib.T[0] == pytest.approx(-0.075, abs=0.001)
    np.testing.assert_allclose(calib.R, cv2.Rodrigues(RVEC)[0].T, atol=1e-6)


def test_json_calibration_matches_handler(tmp_path):
    eeprom = oak_handler().eepromToJson()
    from_dict = calibration_from_json(eeprom, 1280, 800)
    np.testing.assert_allclose(from_dict.K_left, K_LEFT_800P, rtol=1e-6)
    path = tmp_path / "oak.json"
    path.write_text(json.dumps(eeprom))
    from_file = calibration_from_json(path, 1280, 800)
    np.testing.assert_array_equal(from_file.T, from_dict.T)
    path.write_text("{not json")
    with pytest.raises(StereoCalibrationError, match="oak.json: not valid JSON"):
        calibration_from_json(path, 640, 400)
    with pytest.raises(StereoCalibrationError, match="cannot read"):
        calibration_from_json(tmp_path / "missing.json", 640, 400)


def test_rectified_synthetic_pair_has_aligned_rows():
    from test_zed_camera import render_plane_pair, row_offsets

    calib = calibration_from_handler(
        oak_handler(distortion_left=[-0.05, 0.02, 0.0005, -0.0003, 0.0] + [0] * 9), 640, 400
    )
    left, right = render_plane_pair(calib, cv2.Rodrigues(RVEC)[0], CENTRE_RIGHT_CM / 100, depth_m=1.0)
    raw_dy, _ = row_offsets(left, right)
    assert np.median(np.abs(raw_dy)) > 1.0
    rectifier = calib.rectifier()
    dy, dx = row_offsets(*rectifier.rectify(left, right))
    assert np.median(np.abs(dy)) < 0.15
    assert np.median(-dx) == pytest.approx(rectifier.K_rect[0, 0] * rectifier.baseline_m / 1.0, rel=0.03)


def test_unsupported_lens_data_is_refused():
    with pytest.raises(StereoCalibrationError, match="thin-prism or tilt terms"):
        calibration_from_handler(oak_handler(distortion_left=[0.1] * 14), 640, 400)
    handler = oak_handler()
    handler.setCameraType(LEFT, dai.CameraModel.Fisheye)
    with pytest.raises(
        StereoCalibrationError, match=r"left camera \(CameraBoardSocket.CAM_B\) uses the CameraModel.Fisheye"
    ):
        calibration_from_handler(handler, 640, 400)
    empty = dai.CalibrationHandler()
    with pytest.raises(StereoCalibrationError, match="OAK calibration"):
        calibration_from_handler(empty, 640, 400)


def _img_frame(sequence, t_s, value=0, shape=(400, 640)):
    frame = dai.ImgFrame()
    frame.setCvFrame(np.full(shape, value, np.uint8), dai.ImgFrame.Type.GRAY8)
    frame.setSequenceNum(sequence)
    frame.setTimestamp(datetime.timedelta(seconds=t_s))
    return frame


def test_pairer_matches_sequence_numbers_and_drops_orphans():
    pairer = StereoPairer(depth=3)
    pairer.add("left", _img_frame(1, 1.0))
    pairer.add("left", _img_frame(2, 1.1))
    assert pairer.pop() is None
    pairer.add("right", _img_frame(2, 1.1))
    left, right = pairer.pop()
    assert left.getSequenceNum() == right.getSequenceNum() == 2
    assert pairer.dropped == 1  # left 1 never got its right frame
    for sequence in range(3, 8):
        pairer.add("right", _img_frame(sequence, 2.0))
    assert pairer.dropped == 3  # only the newest `depth` wait
    pairer.add("left", _img_frame(7, 2.0))
    assert pairer.pop()[0].getSequenceNum() == 7


def _imu_message(samples):
    message = dai.IMUData()
    packets = []
    for t_s, gyro, accel in samples:
        packet = dai.IMUPacket()
        g, a = packet.gyroscope, packet.acceleroMeter
        g.x, g.y, g.z = gyro
        a.x, a.y, a.z = accel
        stamp = dai.Timestamp()
        stamp.sec, stamp.nsec = int(t_s), int(round((t_s % 1) * 1e9))
        g.timestamp = stamp
        packet.gyroscope, packet.acceleroMeter = g, a
        packets.append(packet)
    message.packets = packets
    return message


def test_imu_rows_and_buffer():
    rows = imu_rows(
        [_imu_message([(10.005, (0.1, 0.2, 0.3), (0.0, 0.0, 9.81)), (10.010, (0.4, 0.5, 0.6), (1.0, 0.0, 9.8))])]
    )
    np.testing.assert_allclose(
        rows, [[10.005, 0.1, 0.2, 0.3, 0.0, 0.0, 9.81], [10.010, 0.4, 0.5, 0.6, 1.0, 0.0, 9.8]], rtol=1e-6
    )
    assert imu_rows([]).shape == (0, 7)
    buffer = ImuBuffer()
    buffer.extend(rows)
    buffer.extend(np.array([[10.020, 0, 0, 0, 0, 0, 0]]))
    assert buffer.take_until(10.010)[:, 0].tolist() == pytest.approx([10.005, 10.010])
    assert buffer.take_until(10.015).shape == (0, 7)
    assert buffer.take_until(11.0)[:, 0].tolist() == pytest.approx([10.020])


def test_timedelta_to_ns():
    assert timedelta_to_ns(datetime.timedelta(seconds=12, microseconds=345678)) == 12_345_678_000


class FakeQueue:
    def __init__(self, messages):
        self.messages = list(messages)

    def tryGetAll(self):
        out, self.messages = self.messages, []
        return out


class FakePipeline:
    def __init__(self, running=True):
        self.running = running
        self.stopped = False

    def isRunning(self):
        return self.running

    def stop(self):
        self.stopped = True


def _camera_with_queues(left, right, imu=(), running=True):
    # open() needs a device; read()'s pairing, stamping and IMU slicing are exercised by
    # handing the camera the queues open() would have created.
    camera = OakdCamera(frame_timeout_s=0.05)
    camera._pipeline = FakePipeline(running)
    camera._queues = {"left": FakeQueue(left), "right": FakeQueue(right), "imu": FakeQueue(imu)}
    return camera


def test_read_pairs_stamps_and_attaches_imu():
    imu = [
        _imu_message(
            [(99.990, (0, 0, 1), (0, 0, 9.8)), (100.000, (0, 0, 2), (0, 0, 9.8)), (100.020, (0, 0, 3), (0, 0, 9.8))]
        )
    ]
    camera = _camera_with_queues(
        [_img_frame(4, 100.0, 10), _img_frame(5, 100.033, 11)], [_img_frame(5, 100.033, 21)], imu
    )
    frame = camera.read()
    assert frame.t_ns == 100_033_000_000
    assert frame.left[0, 0] == 11 and frame.right[0, 0] == 21 and frame.left.shape == (400, 640)
    assert frame.index == 0 and not frame.rectified
    assert frame.imu[:, 3].tolist() == [1, 2, 3]  # all three precede the frame
    assert camera.read() is None  # nothing more within the timeout
    camera.close()
    assert camera._pipeline is None


class LostQueue:
    def tryGetAll(self):
        raise RuntimeError(
            "Communication exception - possible device error/misconfiguration. Original message"
            " 'Couldn't read data from stream: '__x_0_raw' (X_LINK_ERROR)'"
        )


def test_device_loss_while_reading_is_an_oakd_error():
    camera = _camera_with_queues([], [])
    camera._queues["right"] = LostQueue()
    with pytest.raises(OakdCameraError, match="OAK device lost: .*X_LINK_ERROR"):
        camera.read()


def test_read_reports_stopped_pipeline_and_wrong_size():
    with pytest.raises(OakdCameraError, match="pipeline stopped"):
        _camera_with_queues([], [], running=False).read()
    camera = _camera_with_queues([_img_frame(1, 1.0, shape=(800, 1280))], [_img_frame(1, 1.0, shape=(800, 1280))])
    with pytest.raises(
        OakdCameraError, match=r"left camera delivered uint8 \(800, 1280\), expected uint8 \(400, 640\)"
    ):
        camera.read()
    with pytest.raises(RuntimeError, match="open"):
        OakdCamera().read()


class Recorder:
    """Records the depthai calls build_pipeline makes on a pipeline."""

    def __init__(self, log, name):
        self.log, self.name = log, name

    def __getattr__(self, attribute):
        return Recorder(self.log, f"{self.name}.{attribute}")

    def __call__(self, *args, **kwargs):
        self.log.append((self.name, self.name.rsplit(".", 1)[-1], args, kwargs))
        return Recorder(self.log, f"{self.name}()")


def test_pipeline_requests_grey_pair_and_raw_imu():
    log = []
    queues = build_pipeline(Recorder(log, "pipeline"), 640, 400, 30, 200)
    assert set(queues) == {"left", "right", "imu"}
    builds = [entry for entry in log if entry[1] == "build"]
    assert [entry[2] for entry in builds] == [(LEFT,), (RIGHT,)]
    outputs = [entry for entry in log if entry[1] == "requestOutput"]
    assert all(entry[2] == ((640, 400), dai.ImgFrame.Type.GRAY8) and entry[3] == {"fps": 30.0} for entry in outputs)
    assert len(outputs) == 2
    sensors = [entry for entry in log if entry[1] == "enableIMUSensor"]
    assert sensors[0][2] == ([dai.IMUSensor.ACCELEROMETER_RAW, dai.IMUSensor.GYROSCOPE_RAW], 200)
    assert set(build_pipeline(Recorder([], "p"), 640, 400, 30, None)) == {"left", "right"}


def test_depthai_api_used_exists():
    """The real depthai 3 offers what the driver calls (a renamed API fails here, not on the boom)."""
    for owner, name in (
        (dai.node.Camera, "build"),
        (dai.node.Camera, "requestOutput"),
        (dai.Node.Output, "createOutputQueue"),
        (dai.node.IMU, "enableIMUSensor"),
        (dai.node.IMU, "setBatchReportThreshold"),
        (dai.node.IMU, "setMaxBatchReports"),
        (dai.Pipeline, "start"),
        (dai.Pipeline, "stop"),
        (dai.Pipeline, "isRunning"),
        (dai.MessageQueue, "tryGetAll"),
        (dai.Device, "readCalibration"),
        (dai.Device, "getAllAvailableDevices"),
        (dai.DeviceInfo, "getDeviceId"),
    ):
        assert hasattr(owner, name), f"{owner.__name__}.{name}"
    assert dai.CameraExposureOffset.MIDDLE is not None
    # Without a device, depthai refuses device nodes: this is as far as the pipeline goes here.
    with pytest.raises(RuntimeError, match="host only"):
        dai.Pipeline(False).create(dai.node.Camera).build(LEFT)


def test_no_device_is_a_clear_bounded_error():
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK device is attached")
    start = time.monotonic()
    with pytest.raises(OakdCameraError, match="OAK device 18443010D1A3F50F00 not found within 0.5 s"):
        find_device("18443010D1A3F50F00", timeout_s=0.5)
    camera = OakdCamera(search_timeout_s=0.3)
    with pytest.raises(OakdCameraError, match="any OAK device not found"):
        camera.open()
    assert time.monotonic() - start < 6.0
    assert camera.calibration is None


def test_parameters_are_checked():
    with pytest.raises(ValueError, match="not an OAK-D mono output"):
        OakdCamera(resolution="672x376")
    with pytest.raises(ValueError, match="fps"):
        OakdCamera(fps=0)
    with pytest.raises(ValueError, match="imu_rate_hz"):
        OakdCamera(imu_rate_hz=1000)
