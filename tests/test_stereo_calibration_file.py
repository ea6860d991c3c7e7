"""The project's stereo calibration YAML round-trips exactly; bad files name file and key;
load_calibration_file tells a ZED .conf from the YAML."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from drivers.stereo_calibration_file import (
    load_calibration_file,
    load_stereo_calibration,
    parse_resolution,
    save_stereo_calibration,
)
from drivers.stereo_types import StereoCalibration, StereoCalibrationError


def _calibration() -> StereoCalibration:
    import cv2

    R = cv2.Rodrigues(np.array([0.003, -0.004, 0.001]))[0]
    T_body_left = np.eye(4)
    T_body_left[:3, 3] = [0.05, 0.0, 0.12]
    return StereoCalibration(
        672,
        376,
        np.array([[350.123456789, 0, 336.5], [0, 350.5, 188.25], [0, 0, 1]]),
        np.array([-0.1734, 0.0276, 0.00122, 8.16e-05, 1e-7]),
        np.array([[349.9, 0, 335.1], [0, 349.8, 189.0], [0, 0, 1]]),
        np.array([-0.17, 0.026, -0.0003, 0.0005]),
        R,
        np.array([-0.1199, 0.0001, -0.0003]),
        T_body_left=T_body_left,
    )


def _write(path, **overrides):
    calib = _calibration()
    save_stereo_calibration(path, calib)
    doc = yaml.safe_load(path.read_text())
    for key, value in overrides.items():
        if value is None:
            doc.pop(key)
        else:
            doc[key] = value
    path.write_text(yaml.safe_dump(doc))
    return path


def test_round_trip_is_exact(tmp_path):
    calib = _calibration()
    path = tmp_path / "stereo.yaml"
    save_stereo_calibration(path, calib)
    back = load_stereo_calibration(path)
    assert (back.width, back.height) == (672, 376)
    for name in ("K_left", "D_left", "K_right", "D_right", "R", "T", "T_body_left"):
        np.testing.assert_array_equal(getattr(back, name), getattr(calib, name), err_msg=name)
    assert back.D_right.size == 4
    assert "p_right = R p_left + T" in path.read_text()


def test_T_body_left_is_optional(tmp_path):
    back = load_stereo_calibration(_write(tmp_path / "s.yaml", T_body_left=None))
    np.testing.assert_array_equal(back.T_body_left, np.eye(4))


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"R": None}, r"s\.yaml: missing key R"),
        ({"K_left": [[1, 2], [3, 4]]}, r"s\.yaml: 'K_left' must be 9 finite numbers"),
        ({"D_left": [0.1, 0.2, 0.3]}, r"'D_left' must hold 4, 5 or 8 coefficients"),
        ({"T": [0.1, "x", 0.0]}, r"'T' must be numbers of shape \(3,\)"),
        ({"T": [float("nan"), 0.0, 0.0]}, r"'T' must be 3 finite numbers"),
        ({"width": 0}, r"'width' must be a positive integer"),
        ({"height": 376.5}, r"'height' must be a positive integer"),
        ({"baseline": 0.12}, r"unknown key baseline"),
        ({"K_right": [[-350, 0, 336], [0, 350, 188], [0, 0, 1]]}, r"'K_right' must be \[\[fx, 0, cx\]"),
        ({"K_left": [[350, 0, 336], [0, 350, 188], [0, 0, 2]]}, r"'K_left' must be \[\[fx, 0, cx\]"),
        ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, r"s\.yaml: R must be a rotation matrix"),
        ({"T": [0.0, 0.0, 0.0]}, r"s\.yaml: T \(stereo baseline\)"),
    ],
)
def test_bad_files_name_file_and_key(tmp_path, overrides, message):
    path = _write(tmp_path / "s.yaml", **overrides)
    with pytest.raises(StereoCalibrationError, match=message):
        load_stereo_calibration(path)


def test_unreadable_or_malformed_files(tmp_path):
    with pytest.raises(StereoCalibrationError, match="nothere.yaml: cannot read"):
        load_stereo_calibration(tmp_path / "nothere.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(StereoCalibrationError, match="list.yaml: expected a mapping"):
        load_stereo_calibration(tmp_path / "list.yaml")
    (tmp_path / "broken.yaml").write_text("width: [1, 2\n")
    with pytest.raises(StereoCalibrationError, match="broken.yaml: not valid YAML"):
        load_stereo_calibration(tmp_path / "broken.yaml")


def test_dispatch_yaml_and_resolution_check(tmp_path):
    path = _write(tmp_path / "s.yaml")
    assert load_calibration_file(path).K_left[0, 0] == pytest.approx(350.123456789)
    assert load_calibration_file(path, "VGA").width == 672
    with pytest.raises(StereoCalibrationError, match="calibrated for 672x376, but the camera runs at 1280x720"):
        load_calibration_file(path, "1280x720")
    with pytest.raises(StereoCalibrationError, match="no such calibration file"):
        load_calibration_file(tmp_path / "none.conf")


def test_dispatch_zed_conf_by_suffix_and_content(tmp_path):
    from test_zed_camera import factory_conf_text

    conf = tmp_path / "SN1.conf"
    conf.write_text(factory_conf_text())
    assert load_calibration_file(conf).width == 672  # VGA when no resolution is given
    assert load_calibration_file(conf, "HD").width == 1280
    renamed = tmp_path / "zed_factory.txt"  # an INI with another suffix
    renamed.write_text(factory_conf_text())
    assert load_calibration_file(renamed, "FHD").height == 1080


def test_parse_resolution():
    assert parse_resolution("672x376") == ("VGA", 672, 376)
    assert parse_resolution("hd720") == ("HD", 1280, 720)
    assert parse_resolution("2208X1242") == ("2K", 2208, 1242)
    assert parse_resolution("640x400") == (None, 640, 400)
    with pytest.raises(ValueError, match="neither 'WIDTHxHEIGHT'"):
        parse_resolution("big")
