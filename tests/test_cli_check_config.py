"""`hdlr-gateway check-config [PATH]` as a user runs it (a subprocess), and the lab config
config/hiab033.yaml, which must validate with its real drivers."""

from __future__ import annotations

import copy
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from drivers.registry import available_types
from gateway.cli import main as cli_main
from gateway.config import ConfigError, GatewayConfig, default_config_path, load_config

REPO = Path(__file__).resolve().parents[1]
DEFAULT_YAML = REPO / "config" / "default.yaml"
HIAB033_YAML = REPO / "config" / "hiab033.yaml"

# Driver block -> the driver type hiab033.yaml names there.
HIAB033_DRIVERS = {
    "encoders.driver": "canopen_encoders",
    "valves.driver": "modbus_valves",
    "sources.marker.driver": "natnet",
    "sources.slam.driver": "stereo_vo",
}


def check_config(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, "-m", "gateway.cli", "check-config", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def assert_refused(result: subprocess.CompletedProcess[str], path: Path, *parts: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert result.stdout == "", "nothing goes to stdout on error"
    assert "Traceback" not in result.stderr, result.stderr
    assert result.stderr.startswith(f"{path}: invalid configuration:"), result.stderr
    for part in parts:
        assert part in result.stderr, f"{part!r} not in:\n{result.stderr}"


# ------------------------------------------------------------------------------ OK
def test_check_config_accepts_the_repository_default():
    result = check_config("config/default.yaml")
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert result.stdout == (
        "config/default.yaml: OK (6 joints, key root hdlr/sim/boom1, drivers: "
        "encoders=canopen_encoders, valves=modbus_valves, slam=stereo_vo, marker=natnet)\n"
    )


def test_check_config_without_argument_checks_the_bundled_default(tmp_path):
    # Through the installed console script where there is one, from another directory.
    script = Path(sys.executable).with_name("hdlr-gateway")
    if script.exists():
        result = subprocess.run([str(script), "check-config"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    else:
        result = check_config(cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"{default_config_path()}: OK (6 joints, key root hdlr/sim/boom1")
    assert result.stderr == ""


# --------------------------------------------------------------------------- errors
def test_check_config_reports_every_problem_on_stderr_and_exits_2(tmp_path):
    data = yaml.safe_load(DEFAULT_YAML.read_text())
    data["loop"]["rate_hzz"] = data["loop"].pop("rate_hz")
    data["sources"]["marker"]["driver"]["noise"] = 0.1
    data["zenoh"]["rates_hz"]["jionts"] = 50
    path = tmp_path / "broken.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = check_config(str(path))
    assert_refused(
        result,
        path,
        "  - loop.rate_hzz: unknown key (value 1000); expected one of: rate_hz,",
        "  - sources.marker.driver.noise: unknown key (value 0.1)",
        "  - zenoh.rates_hz = {",
        "unknown keys ['jionts']",
    )
    assert len(re.findall(r"^  - ", result.stderr, re.M)) == 3


# The cases below call the same entry point in-process (one subprocess each would cost a
# second of interpreter start-up apiece).
def run_main(capsys, *args: str) -> subprocess.CompletedProcess[str]:
    code = cli_main(["check-config", *args])
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out, err)


def test_check_config_missing_file(tmp_path, capsys):
    path = tmp_path / "missing.yaml"
    assert_refused(run_main(capsys, str(path)), path, "cannot read the file: No such file or directory")


def test_check_config_yaml_syntax_error(tmp_path, capsys):
    path = tmp_path / "syntax.yaml"
    path.write_text("machine: sim\nboom: [boom1\n")
    assert_refused(run_main(capsys, str(path)), path, "not valid YAML", "line 2")


def test_check_config_empty_file(tmp_path, capsys):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    assert_refused(run_main(capsys, str(path)), path, "(top level): the file is empty")


def test_check_config_odd_values_never_crash(tmp_path, capsys):
    # A list where a driver type name belongs once escaped as a TypeError traceback.
    data = yaml.safe_load(DEFAULT_YAML.read_text())
    data["valves"]["driver"]["type"] = ["sim_valves"]
    path = tmp_path / "odd.yaml"
    path.write_text(yaml.safe_dump(data))
    assert_refused(
        run_main(capsys, str(path)), path, "valves.driver.type = ['sim_valves']: expected a driver type name"
    )


# ------------------------------------------------------------------- config/hiab033.yaml
def test_hiab033_validates_with_its_real_drivers():
    assert set(HIAB033_DRIVERS.values()) <= set(available_types())
    cfg = load_config(HIAB033_YAML)
    assert cfg.key_root == "hdlr/hiab033/boom1"
    blocks = cfg.driver_blocks()
    for where, type_name in HIAB033_DRIVERS.items():
        name = where.split(".")[-2]
        assert blocks[name]["type"] == type_name, where


def test_check_config_on_hiab033_passes():
    result = check_config("config/hiab033.yaml")
    assert result.returncode == 0, result.stderr
    assert "slam=stereo_vo" in result.stdout and "marker=natnet" in result.stdout


def test_hiab033_camera_block_refuses_what_the_camera_needs(tmp_path):
    data = yaml.safe_load(HIAB033_YAML.read_text())
    del data["sources"]["slam"]["driver"]["camera"]["calibration_file"]
    data["sources"]["slam"]["driver"]["backend"] = {"type": "orbslam3"}
    path = tmp_path / "hiab033-no-calib.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    text = str(info.value)
    assert "sources.slam.driver" in text and "backend.vocabulary" in text and "camera.calibration_file" in text


def test_hiab033_validates_with_simulated_drivers_in_their_place(tmp_path):
    # Everything but the driver blocks is valid: with the default's drivers swapped in,
    # the file loads, so registering the real drivers is all that is left to do.
    data = yaml.safe_load(HIAB033_YAML.read_text())
    default = yaml.safe_load(DEFAULT_YAML.read_text())
    data["encoders"]["driver"] = default["encoders"]["driver"]
    data["valves"]["driver"] = default["valves"]["driver"]
    for name in ("slam", "marker"):
        data["sources"][name]["driver"] = default["sources"][name]["driver"]
    path = tmp_path / "hiab033-sim-drivers.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_config(path)
    assert cfg.key_root == "hdlr/hiab033/boom1"
    assert cfg.sim is None


def test_hiab033_is_the_default_crane_with_real_drivers():
    hiab = yaml.safe_load(HIAB033_YAML.read_text())
    default = yaml.safe_load(DEFAULT_YAML.read_text())
    cfg = GatewayConfig.model_validate(copy.deepcopy(hiab))  # the schema, without the driver blocks

    assert (cfg.machine, cfg.boom, cfg.key_root) == ("hiab033", "boom1", "hdlr/hiab033/boom1")
    assert "sim" not in hiab and cfg.sim is None
    assert set(hiab) == set(default) - {"sim"}
    for section in ("kinematics", "loop", "processes", "pipeline"):
        assert hiab[section] == default[section], section
    # a source's freshness keys follow its device's rate and latency (the rendered camera of
    # the simulation is slower than a ZED on its own core); everything else is the crane's
    device_timing = {"driver", "timeout_ms", "hold_ms", "recover_ms"}
    for name in ("slam", "marker"):
        ours, theirs = hiab["sources"][name], default["sources"][name]
        assert set(ours) - device_timing == set(theirs) - device_timing
        assert {k: v for k, v in ours.items() if k not in device_timing} == {
            k: v for k, v in theirs.items() if k not in device_timing
        }
    assert {k: v for k, v in hiab["encoders"].items() if k != "driver"} == {
        k: v for k, v in default["encoders"].items() if k != "driver"
    }
    assert {k: v for k, v in hiab["valves"].items() if k != "driver"} == {
        k: v for k, v in default["valves"].items() if k != "driver"
    }

    assert cfg.zenoh.mode == "peer"
    assert cfg.zenoh.listen == ["tcp/0.0.0.0:7447"]
    assert cfg.zenoh.multicast_scouting is False
    assert cfg.zenoh.rates_hz == default["zenoh"]["rates_hz"]

    enc = hiab["encoders"]["driver"]
    assert enc["type"] == "canopen_encoders"
    assert enc["bus"] == {"interface": "socketcan", "channel": "can0", "bitrate": 500000}
    assert [n["joint"] for n in enc["nodes"]] == list(cfg.joint_names)
    assert sorted(n["node_id"] for n in enc["nodes"]) == list(range(1, 7))
    assert all("eds" not in n for n in enc["nodes"])  # the built-in CiA 406 dictionary
    assert enc["sync"]["producer"] is True and enc["sync"]["period_ms"] > 0

    natnet = hiab["sources"]["marker"]["driver"]
    assert natnet == {
        "type": "natnet",
        "server_address": "192.168.1.10",
        "local_address": "192.168.1.2",
        "command_port": 1510,
        "data_port": 1511,
        "rigid_body": "boom_tip",
        "multicast": False,
    }

    slam = hiab["sources"]["slam"]["driver"]
    assert slam["type"] == "stereo_vo" and slam["backend"]["type"] == "opencv"
    camera = slam["camera"]
    assert {k: camera[k] for k in ("type", "device", "resolution")} == {
        "type": "zed",
        "device": "/dev/video0",
        "resolution": "672x376",
    }
    assert camera["calibration_file"].endswith(".conf")  # the ZED's factory calibration
    assert slam["markers"]["tool_id"] not in slam["markers"]["ooi_ids"]

    valves = hiab["valves"]["driver"]
    assert valves["type"] == "modbus_valves"
    assert (valves["host"], valves["port"], valves["unit_id"]) == ("192.168.1.20", 502, 1)


def test_hiab033_header_says_which_issue_brings_each_driver():
    header = "".join(line for line in HIAB033_YAML.read_text().splitlines(keepends=True) if line.startswith("#"))
    for type_name, where in (
        ("canopen_encoders", "drivers/canopen_encoders.py"),
        ("modbus_valves", "drivers/modbus_valves.py"),
        ("natnet", "drivers/natnet.py"),
        ("stereo_vo", "drivers/stereo_vo.py"),
    ):
        assert type_name in header and where in header, f"{type_name}: the header does not say where it comes from"
