"""EuRoC layout: what EurocWriter records, EurocSequence plays back identically; real
EuRoC sensor.yaml files (with their %YAML:1.0 header) give the published stereo extrinsics."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from drivers.euroc_sequence import (
    EurocSequence,
    EurocSequenceError,
    EurocWriter,
    read_euroc_calibration,
    read_sensor_yaml,
)
from drivers.stereo_types import StereoCalibration, StereoFrame, iterate

# mav0/cam0 and cam1 sensor.yaml of the EuRoC MAV "MH_01_easy" sequence, verbatim.
EUROC_CAM0_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""
EUROC_CAM1_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam1 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
         0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
        -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [457.587, 456.134, 379.999, 255.238] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28368365,  0.07451284, -0.00010473, -3.55590700e-05]
"""


def _calibration(width=64, height=48, k3=0.0) -> StereoCalibration:
    rvec = np.array([0.01, -0.02, 0.005])
    import cv2

    R, _ = cv2.Rodrigues(rvec)
    K_left = np.array([[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
    K_right = np.array([[49.0, 0, 32.0], [0, 49.5, 24.0], [0, 0, 1]])
    T_body_left = np.eye(4)
    T_body_left[:3, 3] = [0.1, -0.2, 0.3]
    return StereoCalibration(
        width,
        height,
        K_left,
        np.array([-0.1, 0.01, 1e-4, -2e-4, k3]),
        K_right,
        np.array([-0.12, 0.02, -1e-4, 3e-4, 0.0]),
        R,
        np.array([-0.12, 0.001, -0.002]),
        T_body_left=T_body_left,
    )


def _frames(count, width=64, height=48, t0=1_000_000_000, step=25_000_000):
    rng = np.random.default_rng(7)
    return [
        StereoFrame(
            t_ns=t0 + i * step,
            left=rng.integers(0, 256, (height, width), dtype=np.uint8),
            right=rng.integers(0, 256, (height, width), dtype=np.uint8),
            index=i,
        )
        for i in range(count)
    ]


def _write_real_euroc_layout(root, stamps_left, stamps_right):
    import cv2

    mav0 = root / "mav0"
    for cam, text, stamps in (("cam0", EUROC_CAM0_YAML, stamps_left), ("cam1", EUROC_CAM1_YAML, stamps_right)):
        (mav0 / cam / "data").mkdir(parents=True)
        (mav0 / cam / "sensor.yaml").write_text(text)
        rows = ["#timestamp [ns],filename"]
        for t in stamps:
            cv2.imwrite(str(mav0 / cam / "data" / f"{t}.png"), np.full((480, 752), t % 200, np.uint8))
            rows.append(f"{t},{t}.png")
        (mav0 / cam / "data.csv").write_text("\r\n".join(rows) + "\r\n")
    return mav0


def test_written_sequence_reads_back_identically(tmp_path):
    calib = _calibration()
    frames = _frames(5)
    with EurocWriter(tmp_path / "rec", calib, rate_hz=40) as writer:
        for frame in frames:
            writer.write(frame)
    assert writer.frames_written == 5

    sequence = EurocSequence(tmp_path / "rec")
    assert len(sequence) == 5
    sequence.open()
    played = list(iterate(sequence))
    assert sequence.read() is None
    sequence.close()
    assert [f.t_ns for f in played] == [f.t_ns for f in frames]
    assert [f.index for f in played] == list(range(5))
    for got, sent in zip(played, frames):
        np.testing.assert_array_equal(got.left, sent.left)
        np.testing.assert_array_equal(got.right, sent.right)
        assert not got.rectified

    back = sequence.calibration
    np.testing.assert_allclose(back.K_left, calib.K_left, atol=1e-12)
    np.testing.assert_allclose(back.K_right, calib.K_right, atol=1e-12)
    np.testing.assert_allclose(back.R, calib.R, atol=1e-12)
    np.testing.assert_allclose(back.T, calib.T, atol=1e-12)
    np.testing.assert_allclose(back.T_body_left, calib.T_body_left, atol=1e-12)
    np.testing.assert_allclose(back.D_left[:4], calib.D_left[:4], atol=1e-15)
    assert back.D_right.size == 4  # a zero k3 is dropped, as in EuRoC's files
    assert (back.width, back.height) == (64, 48)


def test_nonzero_k3_survives_the_recording(tmp_path):
    calib = _calibration(k3=0.005)
    EurocWriter(tmp_path, calib, rate_hz=20).close()
    back = read_euroc_calibration(tmp_path / "mav0")
    np.testing.assert_allclose(back.D_left, calib.D_left, atol=1e-15)


def test_sensor_yaml_is_in_euroc_form(tmp_path):
    calib = _calibration()
    EurocWriter(tmp_path, calib, rate_hz=40).close()
    text = (tmp_path / "mav0" / "cam0" / "sensor.yaml").read_text()
    assert text.startswith("%YAML:1.0\n")
    doc = yaml.safe_load(text.split("\n", 1)[1])
    assert doc["sensor_type"] == "camera"
    assert doc["camera_model"] == "pinhole"
    assert doc["distortion_model"] == "radial-tangential"
    assert doc["resolution"] == [64, 48]
    assert doc["rate_hz"] == 40
    assert doc["T_BS"]["cols"] == 4 and doc["T_BS"]["rows"] == 4
    np.testing.assert_allclose(doc["T_BS"]["data"], calib.T_body_left.reshape(-1))
    assert doc["intrinsics"] == [50.0, 51.0, 31.5, 23.5]
    assert (tmp_path / "mav0" / "cam1" / "data.csv").read_text() == "#timestamp [ns],filename\n"


def test_comment_with_yaml_syntax_stays_readable(tmp_path):
    EurocWriter(tmp_path, _calibration(), rate_hz=10, comment="boom tip: ZED #1").close()
    text = (tmp_path / "mav0" / "cam0" / "sensor.yaml").read_text()
    assert yaml.safe_load(text.split("\n", 1)[1])["comment"] == "boom tip: ZED #1 cam0 (left)"
    assert read_euroc_calibration(tmp_path / "mav0").width == 64


def test_real_euroc_sensor_yaml_gives_published_extrinsics(tmp_path):
    mav0 = _write_real_euroc_layout(tmp_path, [100, 200], [100, 200])
    calib = read_euroc_calibration(mav0)
    # T_cam1_cam0 of EuRoC as used by ORB-SLAM3's EuRoC.yaml (right camera 11 cm along +x).
    np.testing.assert_allclose(calib.T, [-0.110073808, 0.000399121547, -0.000853702503], atol=1e-9)
    assert calib.R[0, 1] == pytest.approx(0.00231206719, abs=1e-9)
    assert calib.K_left[0, 2] == pytest.approx(367.215)
    np.testing.assert_allclose(calib.D_right, [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05])
    assert read_sensor_yaml(mav0 / "cam0" / "sensor.yaml")["rate_hz"] == 20.0


def test_pairs_by_timestamp_and_skips_unpaired(tmp_path):
    _write_real_euroc_layout(tmp_path, [100, 200, 300, 400], [100, 300, 400, 500])
    sequence = EurocSequence(tmp_path / "mav0")
    assert sequence.timestamps_ns == [100, 300, 400]
    assert sequence.unpaired == 2
    with sequence:
        frames = list(iterate(sequence))
    assert [f.t_ns for f in frames] == [100, 300, 400]
    assert frames[1].left[0, 0] == 300 % 200


def test_rectified_rig_frames_are_flagged(tmp_path):
    calib = StereoCalibration.ideal(32, 24, fx=30.0, baseline_m=0.12)
    with EurocWriter(tmp_path, calib, rate_hz=10) as writer:
        for frame in _frames(2, 32, 24):
            writer.write(frame)
    with EurocSequence(tmp_path) as sequence:
        assert sequence.read().rectified


def test_given_calibration_overrides_sensor_yaml(tmp_path):
    with EurocWriter(tmp_path, _calibration(), rate_hz=10) as writer:
        writer.write(_frames(1)[0])
    other = StereoCalibration.ideal(64, 48, fx=40.0, baseline_m=0.3)
    assert EurocSequence(tmp_path, calibration=other).calibration is other


def test_missing_folder_is_named(tmp_path):
    with pytest.raises(EurocSequenceError, match="no such folder"):
        EurocSequence(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(EurocSequenceError, match="mav0"):
        EurocSequence(tmp_path / "empty")
    (tmp_path / "half" / "mav0" / "cam0" / "data").mkdir(parents=True)
    with pytest.raises(EurocSequenceError, match="cam1.*missing image folder"):
        EurocSequence(tmp_path / "half")


def test_unreadable_image_is_named(tmp_path):
    with EurocWriter(tmp_path, _calibration(), rate_hz=10) as writer:
        for frame in _frames(2):
            writer.write(frame)
    broken = tmp_path / "mav0" / "cam1" / "data" / f"{_frames(2)[1].t_ns}.png"
    broken.write_bytes(b"not a png")
    sequence = EurocSequence(tmp_path)
    sequence.open()
    assert sequence.read() is not None
    with pytest.raises(EurocSequenceError, match=f"{broken.name}: missing or unreadable"):
        sequence.read()


def test_unequal_image_sizes_are_refused(tmp_path):
    import cv2

    with EurocWriter(tmp_path, _calibration(), rate_hz=10) as writer:
        frame = _frames(1)[0]
        writer.write(frame)
    cv2.imwrite(str(tmp_path / "mav0" / "cam1" / "data" / f"{frame.t_ns}.png"), np.zeros((40, 64), np.uint8))
    with EurocSequence(tmp_path) as sequence, pytest.raises(EurocSequenceError, match="differ in size"):
        sequence.read()


def test_images_not_matching_calibration_are_refused(tmp_path):
    with EurocWriter(tmp_path, _calibration(), rate_hz=10) as writer:
        writer.write(_frames(1)[0])
    small = StereoCalibration.ideal(32, 24, fx=30.0, baseline_m=0.1)
    with (
        EurocSequence(tmp_path, calibration=small) as sequence,
        pytest.raises(EurocSequenceError, match="64x48 but the calibration is 32x24"),
    ):
        sequence.read()


def test_timestamps_not_increasing_are_refused(tmp_path):
    _write_real_euroc_layout(tmp_path, [100, 300, 200], [100, 200, 300])
    with pytest.raises(EurocSequenceError, match=r"cam0.data\.csv:4: timestamps not increasing"):
        EurocSequence(tmp_path)


def test_no_pairs_is_refused(tmp_path):
    _write_real_euroc_layout(tmp_path, [100, 200], [150, 250])
    with pytest.raises(EurocSequenceError, match="no cam0/cam1 image pairs"):
        EurocSequence(tmp_path)


def test_malformed_sensor_yaml_names_file_and_key(tmp_path):
    mav0 = _write_real_euroc_layout(tmp_path, [100], [100])
    (mav0 / "cam1" / "sensor.yaml").write_text(
        EUROC_CAM1_YAML.replace("intrinsics: [457.587, 456.134,", "intrinsics: [nan, 456.134,")
    )
    with pytest.raises(EurocSequenceError, match=r"cam1.sensor\.yaml: 'intrinsics' must hold 4 finite"):
        EurocSequence(tmp_path)
    (mav0 / "cam1" / "sensor.yaml").write_text(EUROC_CAM1_YAML.replace("resolution: [752, 480]\n", ""))
    with pytest.raises(EurocSequenceError, match="missing key 'resolution'"):
        EurocSequence(tmp_path)
    (mav0 / "cam1" / "sensor.yaml").write_text(EUROC_CAM1_YAML.replace("pinhole", "omni"))
    with pytest.raises(EurocSequenceError, match="camera_model 'omni'"):
        EurocSequence(tmp_path)


def test_malformed_data_csv_is_named(tmp_path):
    mav0 = _write_real_euroc_layout(tmp_path, [100], [100])
    (mav0 / "cam0" / "data.csv").write_text("#timestamp [ns],filename\nabc,abc.png\n")
    with pytest.raises(EurocSequenceError, match="timestamp 'abc' is not an integer"):
        EurocSequence(tmp_path)


def test_writer_refuses_bad_frames(tmp_path):
    writer = EurocWriter(tmp_path, _calibration(), rate_hz=10)
    first, second = _frames(2)
    writer.write(second)
    with pytest.raises(ValueError, match="timestamps must increase"):
        writer.write(first)
    with pytest.raises(ValueError, match=r"left image must be uint8 grey of shape \(48, 64\)"):
        writer.write(StereoFrame(t_ns=second.t_ns + 1, left=np.zeros((48, 64, 3), np.uint8), right=second.right))
    writer.close()
    with pytest.raises(RuntimeError, match="closed"):
        writer.write(StereoFrame(t_ns=second.t_ns + 2, left=second.left, right=second.right))
    with pytest.raises(ValueError, match="rate_hz"):
        EurocWriter(tmp_path / "x", _calibration(), rate_hz=0)


def test_read_before_open_is_an_error(tmp_path):
    with EurocWriter(tmp_path, _calibration(), rate_hz=10) as writer:
        writer.write(_frames(1)[0])
    with pytest.raises(RuntimeError, match="open"):
        EurocSequence(tmp_path).read()
