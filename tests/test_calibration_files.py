"""Calibration files: TUM trajectories, joint CSV, the extrinsics YAML and its loading
through the gateway's config (gateway/calibration/files.py)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import yaml

from core.calibration.trajectory import CalibrationResult
from core.se3 import make_transform, so3_exp
from gateway.calibration.files import (
    CalibrationFileError,
    extrinsics_document,
    read_extrinsics,
    read_joints_csv,
    read_tum,
    write_extrinsics,
    write_joints_csv,
    write_tum,
)
from gateway.config import ConfigError, default_config_path, load_config


def _poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.05, n))
    T = make_transform(so3_exp(rng.normal(0, 1.0, (n, 3))), rng.normal(0, 3.0, (n, 3)))
    return t, T


def _result() -> CalibrationResult:
    X = make_transform(so3_exp(np.array([0.1, -0.2, 1.5])), np.array([0.02, 0.05, 0.1]))
    Z = make_transform(so3_exp(np.array([1.0, 0.3, -0.4])), np.array([4.5, -0.1, 0.9]))
    return CalibrationResult(
        "robust",
        X,
        Z,
        time_offset_s=0.041,
        residual_position_m=np.array([0.001, -0.004, 0.002]),
        residual_orientation_rad=np.radians([0.1, 0.2, 0.05]),
        deflection={"lift": 1.2e-3},
        uncertainty={"T_tcp_sensor": [1e-4, 2e-4]},
        warnings=["little rotation about one axis"],
    )


def test_tum_round_trip_keeps_poses_and_stamps(tmp_path):
    t, T = _poses(50)
    path = write_tum(tmp_path / "a.tum", t, T, header=["test"])
    text = path.read_text().splitlines()
    assert text[0] == "# test" and len([ln for ln in text if not ln.startswith("#")]) == 50
    back = read_tum(path)
    np.testing.assert_allclose(back.t, t, atol=1e-9)
    np.testing.assert_allclose(back.T, T, atol=1e-8)


def test_tum_order_is_scalar_last(tmp_path):
    path = tmp_path / "one.tum"
    # 90° about z: (qx qy qz qw) = (0 0 sin45 cos45)
    path.write_text(
        "# comment\n1.0 1 2 3 0 0 0.7071067811865476 0.7071067811865476  # trailing comment\n2.0 1 2 3 0 0 0 1\n"
    )
    traj = read_tum(path)
    np.testing.assert_allclose(traj.T[0, :3, :3], so3_exp(np.array([0, 0, np.pi / 2])), atol=1e-12)
    np.testing.assert_allclose(traj.T[0, :3, 3], [1, 2, 3])


@pytest.mark.parametrize(
    "content, needle",
    [
        ("1.0 1 2 3 0 0 0\n", "one.tum:1: expected 8 numbers"),
        ("1.0 1 2 3 0 0 0 1\n2.0 1 2 x 0 0 0 1\n", "one.tum:2: not a number"),
        ("1.0 1 2 nan 0 0 0 1\n", "one.tum:1: NaN"),
        ("1.0 1 2 3 0 0 0 1\n1.0 1 2 3 0 0 0 1\n", "one.tum:2: time stamp"),
        ("1.0 1 2 3 0 0 0 2\n", "one.tum:1: quaternion"),
        ("# only a comment\n", "no poses"),
    ],
)
def test_tum_errors_name_file_and_line(tmp_path, content, needle):
    path = tmp_path / "one.tum"
    path.write_text(content)
    with pytest.raises(CalibrationFileError, match=needle.replace("(", r"\(")):
        read_tum(path)


def test_tum_missing_file_is_named(tmp_path):
    with pytest.raises(CalibrationFileError, match="missing.tum: cannot read"):
        read_tum(tmp_path / "missing.tum")


def test_tum_writer_refuses_nan_and_leaves_no_file(tmp_path):
    t, T = _poses(5)
    T[2, 0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        write_tum(tmp_path / "bad.tum", t, T)
    assert list(tmp_path.iterdir()) == []


def test_joints_csv_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(1)
    t = np.arange(20) * 0.01
    q = rng.normal(size=(20, 3))
    path = write_joints_csv(tmp_path / "j.csv", t, q, ["a", "b", "c"])
    t2, q2, names = read_joints_csv(path, n_joints=3)
    assert names == ["a", "b", "c"]
    np.testing.assert_allclose(t2, t, atol=1e-9)
    np.testing.assert_allclose(q2, q, rtol=1e-11)
    with pytest.raises(CalibrationFileError, match="3 joint columns, the chain has 6"):
        read_joints_csv(path, n_joints=6)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,a,b\n0.0,1,2\n0.1,1\n")
    with pytest.raises(CalibrationFileError, match="bad.csv:3: expected 3 values, got 2"):
        read_joints_csv(bad)
    bad.write_text("time,a\n0,1\n")
    with pytest.raises(CalibrationFileError, match="bad.csv:1: expected a header"):
        read_joints_csv(bad)


def test_extrinsics_yaml_has_every_documented_key(tmp_path):
    robot = tmp_path / "r.tum"
    robot.write_text("1 0 0 0 0 0 0 1\n")
    path = write_extrinsics(tmp_path / "ext.yaml", _result(), "eye-in-hand", {"robot": robot})
    doc = yaml.safe_load(path.read_text())
    for key in (
        "T_tcp_sensor",
        "T_base_world",
        "tcp_sensor",
        "base_world",
        "time_offset_s",
        "residuals",
        "epsilon_calib",
        "method",
        "kind",
        "date",
        "inputs",
        "uncertainty",
        "deflection",
        "warnings",
    ):
        assert key in doc, key
    assert doc["inputs"]["robot"]["sha256"] == hashlib.sha256(robot.read_bytes()).hexdigest()
    assert doc["epsilon_calib"] == pytest.approx(0.004)
    assert doc["residuals"]["position_max_m"] == pytest.approx(0.004)
    assert doc["time_offset_s"] == pytest.approx(0.041)
    assert doc["kind"] == "eye-in-hand" and doc["method"] == "robust"
    assert doc["warnings"] == ["little rotation about one axis"]
    assert "T" in doc["date"]  # ISO 8601
    back = read_extrinsics(path)
    np.testing.assert_allclose(back["T_tcp_sensor"], _result().T_tcp_sensor, atol=1e-12)
    np.testing.assert_allclose(back["T_base_world"], _result().T_base_world, atol=1e-12)
    with pytest.raises(ValueError, match="kind"):
        extrinsics_document(_result(), "eye-on-hand")


def test_written_extrinsics_load_through_the_gateway_config(tmp_path):
    result = _result()
    write_extrinsics(tmp_path / "slam-extrinsics.yaml", result, "eye-in-hand")
    data = yaml.safe_load(default_config_path().read_text())
    data["sources"]["slam"]["extrinsics"] = {"file": "slam-extrinsics.yaml"}
    cfg_path = tmp_path / "gw.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    ext = load_config(cfg_path).sources["slam"].extrinsics
    np.testing.assert_allclose(ext.T_tcp_sensor.matrix(), result.T_tcp_sensor, atol=1e-9)
    np.testing.assert_allclose(ext.T_base_world.matrix(), result.T_base_world, atol=1e-9)
    assert ext.epsilon_calib == pytest.approx(0.004)


def test_a_broken_extrinsics_file_is_refused_by_the_reader_and_the_config(tmp_path):
    path = write_extrinsics(tmp_path / "ext.yaml", _result(), "eye-to-hand")
    doc = yaml.safe_load(path.read_text())
    doc["T_base_world"][0][0] = 3.0  # no longer a rotation
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationFileError, match="T_base_world must be a rigid transform"):
        read_extrinsics(path)
    data = yaml.safe_load(default_config_path().read_text())
    data["sources"]["marker"]["extrinsics"] = {"file": str(path)}
    cfg_path = tmp_path / "gw.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="T_base_world"):
        load_config(cfg_path)


def test_extrinsics_writer_leaves_nothing_when_the_directory_is_missing(tmp_path):
    with pytest.raises(OSError):
        write_extrinsics(tmp_path / "nowhere" / "ext.yaml", _result(), "eye-in-hand")
    assert list(tmp_path.iterdir()) == []
