"""``hdlr-gateway sim calibration-data`` and ``hdlr-gateway calibrate`` on a small simulated
data set (gateway/cli/calibrate.py, sim_drivers/calibration_data.py, gateway/calibration/report.py)."""

from __future__ import annotations

import argparse
import io

import numpy as np
import pytest
import yaml

from core.calibration.degeneracy import rotation_spread_deg
from core.se3 import transform_inverse
from gateway.calibration.files import read_extrinsics, read_joints_csv, read_tum
from gateway.cli.calibrate import data_main, main, register, register_calibration_data
from gateway.config import default_config_path, load_config
from gateway.tools.progress import ProgressBar
from sim_drivers.calibration_data import CalibrationDataOptions, simulate_calibration_data

POSES = 300  # 10 s at 30 Hz: enough rotation for every method, seconds per solve
DELTA_S = 0.04


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("calib")
    assert data_main(["--out", str(out), "--poses", str(POSES), "--time-offset-s", str(DELTA_S), "--seed", "3"]) == 0
    return out


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_simulated_data_obeys_the_calibration_model():
    cfg = load_config(default_config_path())
    chain = cfg.kinematics.chain()
    T_vo, T_mocap = cfg.sim.T_base_vo.matrix(), cfg.sim.T_base_mocap.matrix()
    opts = CalibrationDataOptions(
        poses=200, position_noise_m=0.01, orientation_noise_deg=0.5, outliers=0.05, time_offset_s=0.03, seed=5
    )
    d = simulate_calibration_data(chain, cfg.sim.plant, T_vo, T_mocap, opts)
    X_cam = np.asarray(d.truth["T_tcp_cam"])
    X_rb = np.asarray(d.truth["T_tcp_rb"])
    # T_base_tcp(t) · X = Z · T_world_sensor(t) on the noise-free poses, stamped t + δ
    np.testing.assert_allclose(d.T_base_tcp_true_at_sensor @ X_cam, T_vo @ d.T_vo_cam_true, atol=1e-9)
    np.testing.assert_allclose(d.T_base_tcp_true_at_sensor @ X_rb, T_mocap @ d.T_mocap_rb_true, atol=1e-9)
    np.testing.assert_allclose(d.t_sensor - d.t_sensor_true, 0.03, atol=1e-12)
    # the kinematic TCP is the nominal chain at the quantised readings, and it misses the bending
    np.testing.assert_allclose(d.T_base_tcp, chain.forward(d.q_robot), atol=1e-12)
    q_steps = d.q_robot / d.truth["encoder_resolution_rad"]
    np.testing.assert_allclose(q_steps, np.round(q_steps), atol=1e-6)
    droop = np.linalg.norm(d.T_base_tcp[:, :3, 3] - d.T_base_tcp_true[:, :3, 3], axis=1)
    assert droop.mean() > 0.003
    assert d.camera_outliers.sum() == 10 and d.rigid_body_outliers.sum() == 10
    inliers = ~d.camera_outliers
    noise = d.T_vo_cam[inliers, :3, 3] - d.T_vo_cam_true[inliers, :3, 3]
    assert 0.008 < noise.std() < 0.012
    jump = np.linalg.norm(d.T_vo_cam[~inliers, :3, 3] - d.T_vo_cam_true[~inliers, :3, 3], axis=1)
    assert jump.min() > 0.05
    # rich in rotation about at least two axes
    from core.calibration.trajectory import PoseTrajectory

    spread = rotation_spread_deg(PoseTrajectory(d.t_sensor_true, d.T_base_tcp_true_at_sensor))
    assert spread[1] > 5.0, spread


def test_no_bending_makes_the_kinematic_tcp_the_truth():
    cfg = load_config(default_config_path())
    d = simulate_calibration_data(
        cfg.kinematics.chain(),
        cfg.sim.plant,
        cfg.sim.T_base_vo.matrix(),
        cfg.sim.T_base_mocap.matrix(),
        CalibrationDataOptions(poses=30, bending=False),
    )
    err = np.linalg.norm(d.T_base_tcp[:, :3, 3] - d.T_base_tcp_true[:, :3, 3], axis=1)
    assert err.max() < 0.004  # the encoders' quantisation only
    assert d.truth["bending"]["enabled"] is False


def test_data_set_files_and_truth(dataset):
    names = {p.name for p in dataset.iterdir()}
    assert {"robot_tcp.tum", "joints.csv", "camera.tum", "rigid_body.tum", "true_tcp.tum", "truth.yaml"} <= names
    truth = yaml.safe_load((dataset / "truth.yaml").read_text())
    for key in ("T_tcp_cam", "T_base_vo", "T_tcp_rb", "T_base_mocap", "time_offset_s", "bending"):
        assert key in truth
    camera, camera_true = read_tum(dataset / "camera.tum"), read_tum(dataset / "camera_true.tum")
    assert len(camera) == POSES
    np.testing.assert_allclose(camera.t - camera_true.t, DELTA_S, atol=1e-8)
    robot = read_tum(dataset / "robot_tcp.tum")
    t, q, joint_names = read_joints_csv(dataset / "joints.csv")
    chain = load_config(default_config_path()).kinematics.chain()
    assert tuple(joint_names) == tuple(chain.names)
    np.testing.assert_allclose(robot.t, t, atol=1e-8)
    np.testing.assert_allclose(robot.T, chain.forward(q), atol=1e-7)


def test_bad_data_options_exit_2(tmp_path, capsys):
    assert data_main(["--out", str(tmp_path / "x"), "--poses", "5"]) == 2
    assert "poses" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_the_sim_subcommand_registers_on_a_parser(tmp_path):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    sim = sub.add_parser("sim")
    register_calibration_data(sim.add_subparsers(dest="sim_command"))
    register(sub)
    args = parser.parse_args(["sim", "calibration-data", "--out", str(tmp_path), "--poses", "40", "--no-bending"])
    assert args.func(args) == 0
    assert yaml.safe_load((tmp_path / "truth.yaml").read_text())["bending"]["enabled"] is False
    args = parser.parse_args(["calibrate", "--robot", "r", "--sensor", "s", "--kind", "eye-to-hand", "--out", "o.yaml"])
    assert args.method == "robust"


@pytest.mark.parametrize(
    "method, extra", [("robust", []), ("hmm", ["--correspondence"]), ("hmm", []), ("cpd", []), ("lsq", []), ("icp", [])]
)
def test_each_method_writes_loadable_extrinsics(dataset, tmp_path, capsys, method, extra):
    out = tmp_path / "ext.yaml"
    rc, stdout, stderr = _run(
        capsys,
        "--robot",
        str(dataset / "robot_tcp.tum"),
        "--sensor",
        str(dataset / "camera.tum"),
        "--kind",
        "eye-in-hand",
        "--method",
        method,
        *extra,
        "--out",
        str(out),
    )
    assert rc == 0, stderr
    assert "position RMSE" in stdout and f"wrote {out}" in stdout
    assert "\r" in stderr  # the progress bar
    doc = read_extrinsics(out)
    assert doc["kind"] == "eye-in-hand" and doc["method"].startswith(method)
    assert set(doc["inputs"]) == {"robot", "sensor"}
    truth = yaml.safe_load((dataset / "truth.yaml").read_text())
    # the frame is found: the registration methods start from the config's nominal camera
    # mount (rolled 90° on the wrist); their zero-lever-arm model leaves centimetres
    Z_true = np.asarray(truth["T_base_vo"])
    assert np.linalg.norm(doc["T_base_world"][:3, 3] - Z_true[:3, 3]) < 0.1


def test_robust_with_delay_recovers_the_time_offset_and_deflection_writes_it(dataset, tmp_path, capsys):
    out = tmp_path / "ext.yaml"
    rc, stdout, stderr = _run(
        capsys,
        "--robot",
        str(dataset / "robot_tcp.tum"),
        "--sensor",
        str(dataset / "camera.tum"),
        "--kind",
        "eye-in-hand",
        "--estimate-delay",
        "--estimate-deflection",
        "--joints",
        str(dataset / "joints.csv"),
        "--out",
        str(out),
        "--quiet",
    )
    assert rc == 0, stderr
    doc = read_extrinsics(out)
    assert doc["time_offset_s"] == pytest.approx(DELTA_S, abs=0.005)
    assert set(doc["deflection"]) and "joints" in doc["inputs"]
    truth = yaml.safe_load((dataset / "truth.yaml").read_text())
    X_true = np.asarray(truth["T_tcp_cam"])
    assert np.linalg.norm(doc["T_tcp_sensor"][:3, 3] - X_true[:3, 3]) < 0.02
    R_err = doc["T_tcp_sensor"][:3, :3].T @ X_true[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.5


def test_eye_to_hand_with_the_rigid_body(dataset, tmp_path, capsys):
    out = tmp_path / "ext.yaml"
    rc, _, stderr = _run(
        capsys,
        "--robot",
        str(dataset / "robot_tcp.tum"),
        "--sensor",
        str(dataset / "rigid_body.tum"),
        "--kind",
        "eye-to-hand",
        "--estimate-delay",
        "--out",
        str(out),
        "--quiet",
    )
    assert rc == 0, stderr
    doc = read_extrinsics(out)
    truth = yaml.safe_load((dataset / "truth.yaml").read_text())
    T = doc["T_base_world"] @ transform_inverse(np.asarray(truth["T_base_mocap"]))
    assert np.linalg.norm(T[:3, 3]) < 0.02


def test_report_writes_the_figures(dataset, tmp_path, capsys):
    report = tmp_path / "figures"
    rc, stdout, stderr = _run(
        capsys,
        "--robot",
        str(dataset / "robot_tcp.tum"),
        "--sensor",
        str(dataset / "camera.tum"),
        "--kind",
        "eye-in-hand",
        "--method",
        "lsq",
        "--out",
        str(tmp_path / "e.yaml"),
        "--report",
        str(report),
        "--quiet",
    )
    assert rc == 0, stderr
    pngs = sorted(p.name for p in report.iterdir())
    assert pngs == ["histograms.png", "orientation_residuals.png", "position_residuals.png", "trajectories.png"]
    for p in report.iterdir():
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_bad_input_exits_2_with_one_line_and_no_output(dataset, tmp_path, capsys):
    out = tmp_path / "ext.yaml"
    out.write_text("previous: result\n")
    robot, camera = str(dataset / "robot_tcp.tum"), str(dataset / "camera.tum")
    broken = tmp_path / "broken.tum"
    broken.write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0\n")
    cases = [
        (["--robot", str(tmp_path / "nope.tum"), "--sensor", camera], "nope.tum: cannot read"),
        (["--robot", robot, "--sensor", str(broken)], "broken.tum:2: expected 8 numbers"),
        (["--robot", robot, "--sensor", camera, "--estimate-deflection"], "needs --joints"),
        (["--robot", robot, "--sensor", camera, "--method", "hmm", "--estimate-delay"], "--estimate-delay needs"),
        (["--robot", robot, "--sensor", camera, "--method", "lsq", "--correspondence"], "--correspondence"),
        (
            [
                "--robot",
                robot,
                "--sensor",
                str(dataset / "robot_tcp.tum"),
                "--method",
                "robust",
                "--estimate-deflection",
                "--joints",
                str(broken),
            ],
            "broken.tum:1: expected a header",
        ),
    ]
    for argv, needle in cases:
        rc, _, stderr = _run(capsys, *argv, "--kind", "eye-in-hand", "--out", str(out), "--quiet")
        assert rc == 2, (argv, stderr)
        lines = [ln for ln in stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0], (needle, stderr)
        assert out.read_text() == "previous: result\n"
    rc, _, stderr = _run(
        capsys,
        "--robot",
        robot,
        "--sensor",
        camera,
        "--kind",
        "eye-in-hand",
        "--out",
        str(tmp_path / "missing" / "e.yaml"),
    )
    assert rc == 2 and "does not exist" in stderr


def test_degenerate_motion_exits_2(tmp_path, capsys):
    from gateway.calibration.files import write_tum

    t = np.arange(100) * 0.01
    T = np.tile(np.eye(4), (100, 1, 1))
    T[:, 0, 3] = t  # pure translation: no rotation at all
    write_tum(tmp_path / "r.tum", t, T)
    write_tum(tmp_path / "s.tum", t, T)
    rc, _, stderr = _run(
        capsys,
        "--robot",
        str(tmp_path / "r.tum"),
        "--sensor",
        str(tmp_path / "s.tum"),
        "--kind",
        "eye-in-hand",
        "--out",
        str(tmp_path / "e.yaml"),
        "--quiet",
    )
    assert rc == 2 and "rotation" in stderr
    assert not (tmp_path / "e.yaml").exists()


def test_progress_bar_accepts_fraction_and_counts():
    stream = io.StringIO()
    bar = ProgressBar("test", stream, min_interval_s=0.0)
    bar(0.25, "stage one")
    bar(3, 4)
    bar.close()
    text = stream.getvalue()
    assert text.count("\r") == 3 and " 25.0%" in text and " 75.0%" in text and "100.0%" in text
    assert "stage one" in text and text.endswith("\n")


def test_report_without_matplotlib_is_refused_before_solving(dataset, tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as on an install without the figures extra
    out = tmp_path / "e.yaml"
    rc, stdout, stderr = _run(
        capsys,
        "--robot",
        str(dataset / "robot_tcp.tum"),
        "--sensor",
        str(dataset / "camera.tum"),
        "--kind",
        "eye-in-hand",
        "--method",
        "lsq",
        "--out",
        str(out),
        "--report",
        str(tmp_path / "figures"),
        "--quiet",
    )
    assert rc == 2 and "hdlr-gateway[figures]" in stderr
    assert not out.exists()
