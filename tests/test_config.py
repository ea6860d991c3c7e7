"""Config schema and loader (gateway/config.py): the bundled default, every kind of error,
the extrinsics calibration file, and which changes need a restart (gateway/wiring.py).

Broken configs are built from config/default.yaml: load it with yaml.safe_load, change one
thing, write it to tmp_path, and check that the ConfigError names the file, the key path,
the value and what was expected - and that it reports nothing else.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from drivers.registry import available_types
from gateway.config import (
    DEFAULT_RATES_HZ,
    ConfigError,
    GatewayConfig,
    bundled_config_path,
    default_config_path,
    load_config,
    parse_config,
)
from gateway.wiring import pipeline_params, restart_only_changes

REPO = Path(__file__).resolve().parents[1]
DEFAULT_YAML = REPO / "config" / "default.yaml"
_DEFAULT_DATA = yaml.safe_load(DEFAULT_YAML.read_text())


def default_data() -> dict[str, Any]:
    return copy.deepcopy(_DEFAULT_DATA)


def write(tmp_path: Path, data: Any, name: str = "gateway.yaml") -> Path:
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def config_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    # The file is named once, at the start, for every kind of error.
    assert str(err).startswith(f"{path}: invalid configuration:"), str(err)
    assert err.path == str(path)
    assert err.problems, "a ConfigError lists at least one problem"
    return err


def only_problem(err: ConfigError) -> str:
    assert len(err.problems) == 1, f"expected exactly one problem, got:\n{err}"
    return err.problems[0]


def problem_with(err: ConfigError, *parts: str) -> str:
    """The problem line that contains every one of ``parts``."""
    for p in err.problems:
        if all(s in p for s in parts):
            return p
    raise AssertionError(f"no problem contains all of {parts!r}:\n{err}")


# ---------------------------------------------------------------------- the bundled default
def test_default_config_path_is_the_repository_default():
    path = default_config_path()
    assert path.name == "default.yaml"
    assert path.is_file()
    assert path.read_text() == DEFAULT_YAML.read_text()


def test_default_config_loads_with_the_values_of_the_file():
    cfg = load_config(default_config_path())
    assert isinstance(cfg, GatewayConfig)
    assert (cfg.machine, cfg.boom, cfg.key_root) == ("sim", "boom1", "hdlr/sim/boom1")
    assert cfg.log_level == "INFO"

    assert cfg.loop.rate_hz == 1000
    assert cfg.loop.sched_fifo_priority == 80
    assert cfg.loop.lock_memory is True
    assert cfg.loop.cpu_affinity is None
    assert cfg.loop.telemetry_ring == 4096
    assert (cfg.processes.max_restarts, cfg.processes.heartbeat_timeout_ms) == (5, 500.0)

    assert cfg.zenoh.mode == "peer"
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]
    assert cfg.zenoh.connect == []
    assert cfg.zenoh.multicast_scouting is False
    assert cfg.zenoh.rates_hz == {"joints": 50, "tcp/kinematic": 50, "tcp/slam": 50, "tcp/marker": 50, "health": 2}
    # Keys the file leaves out take the defaults.
    assert cfg.rate_hz("joints") == 50.0
    assert cfg.rate_hz("health") == 2.0
    assert cfg.rate_hz("fusion") == DEFAULT_RATES_HZ["fusion"] == 10.0
    assert cfg.rate_hz("tcp/fused") == 50.0

    assert cfg.joint_names == ("rotation", "lift", "tilt", "wrist1", "wrist2", "wrist3")
    assert len(cfg.kinematics.joints) == 6
    for joint, raw in zip(cfg.kinematics.joints, _DEFAULT_DATA["kinematics"]["joints"]):
        for key, value in raw.items():
            got = getattr(joint, key)
            assert (got.value if key == "type" else got) == value, (joint.name, key)
    tilt = cfg.kinematics.joints[2]
    assert tilt.offset == pytest.approx(math.pi / 2)
    assert (tilt.lower, tilt.upper) == (-2.4, 0.6)
    assert cfg.kinematics.chain().n_joints == 6

    assert cfg.encoders.timeout_ms == 50
    assert {k: v["type"] for k, v in cfg.driver_blocks().items()} == {
        "encoders": "canopen_encoders",
        "valves": "modbus_valves",
        "slam": "stereo_vo",
        "marker": "natnet",
    }
    assert [n["counts_per_rev"] for n in cfg.encoders.driver["nodes"] if "counts_per_rev" in n] == [16384] * 5
    assert set(cfg.sources) == {"slam", "marker"}
    marker, slam = cfg.sources["marker"], cfg.sources["slam"]
    assert (marker.timeout_ms, marker.max_quality, marker.extrinsics.epsilon_calib) == (100, 0.005, 0.01)
    assert (slam.timeout_ms, slam.hold_ms, slam.max_quality, slam.extrinsics.epsilon_calib) == (350, 500, None, 0.03)
    assert marker.extrinsics.T_base_world.position == (6.0, -3.0, 0.0)
    assert marker.extrinsics.T_base_world.quaternion == pytest.approx((0.70710678, 0.70710678, 0.0, 0.0), abs=1e-8)
    assert slam.extrinsics.T_tcp_sensor.position == (0.0, 0.05, 0.02)
    assert marker.extrinsics.file is None
    assert (cfg.valves.rate_hz, cfg.valves.command_timeout_ms) == (200, 50)
    assert cfg.pipeline.preferred_source == "marker"
    assert cfg.pipeline.controller.deadband_compensation == 0.06

    assert cfg.sim is not None and cfg.sim.embedded
    assert (cfg.sim.shm_name, cfg.sim.rate_hz, cfg.sim.truth_rate_hz) == ("hdlr-sim-boom1", 500, 50)
    assert cfg.sim.plant["q_initial"] == [0.0, 0.3, -0.8, 0.0, 0.5, 0.0]


def test_default_config_survives_the_json_round_trip_to_the_child_processes():
    # The supervisor hands children cfg.model_dump(mode="json"); they parse it again.
    cfg = load_config(default_config_path())
    again = parse_config(cfg.model_dump(mode="json"), "<core>")
    assert again.model_dump() == cfg.model_dump()


def test_bundled_lab_config_is_packaged():
    assert bundled_config_path("hiab033.yaml").read_text() == (REPO / "config" / "hiab033.yaml").read_text()


def test_limits_of_the_joint_count_are_accepted(tmp_path):
    for n in (1, 8):
        data = default_data()
        del data["sim"]  # the plant's defaults exist for 6 joints only
        data["kinematics"]["joints"] = [{"name": f"j{i}", "a": 0.5} for i in range(n)]
        # one encoder node and one valve channel per joint, by name (the cross checks)
        node = data["encoders"]["driver"]["nodes"][0]
        data["encoders"]["driver"]["nodes"] = [{**node, "joint": f"j{i}", "node_id": i + 1} for i in range(n)]
        channel = data["valves"]["driver"]["channels"][0]
        data["valves"]["driver"]["channels"] = [{**channel, "joint": f"j{i}", "address": 2 + i} for i in range(n)]
        cfg = load_config(write(tmp_path, data))
        assert cfg.joint_names == tuple(f"j{i}" for i in range(n))


def test_a_nearly_unit_quaternion_is_normalised(tmp_path):
    data = default_data()
    data["sources"]["marker"]["extrinsics"]["T_tcp_sensor"]["quaternion"] = [1.0005, 0.0, 0.0, 0.0]
    cfg = load_config(write(tmp_path, data))
    assert cfg.sources["marker"].extrinsics.T_tcp_sensor.quaternion == (1.0, 0.0, 0.0, 0.0)


# --------------------------------------------------------------- one error, precisely named
def _set(*path_and_value: Any) -> Callable[[dict], None]:
    *path, value = path_and_value

    def mutate(d: dict) -> None:
        for key in path[:-1]:
            d = d[key]
        d[path[-1]] = value

    return mutate


def _delete(*path: Any) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        for key in path[:-1]:
            d = d[key]
        del d[path[-1]]

    return mutate


NAN, INF = float("nan"), float("inf")

# id, change, the parts every one of which the single problem line must contain:
# the key path, the offending value (repr) and what was expected.
SINGLE_ERRORS = [
    (
        "unknown-top-level-key",
        _set("colour", "red"),
        ["colour: unknown key (value 'red')", "expected one of: machine, boom, loop", "kinematics"],
    ),
    (
        "unknown-nested-key",
        _set("loop", "rate_hzz", 1000),
        ["loop.rate_hzz: unknown key (value 1000)", "expected one of: rate_hz, sched_fifo_priority"],
    ),
    (
        "unknown-key-in-pipeline-controller",
        _set("pipeline", "controller", "kd", 0.1),
        ["pipeline.controller.kd: unknown key (value 0.1)", "kp, max_command"],
    ),
    (
        "unknown-key-in-a-source",
        _set("sources", "marker", "timeout", 100),
        ["sources.marker.timeout: unknown key (value 100)", "expected one of: driver, timeout_ms,"],
    ),
    (
        "unknown-key-in-sim-pose",
        _set("sim", "T_base_vo", "rotation", [0, 0, 0]),
        ["sim.T_base_vo.rotation: unknown key (value [0, 0, 0])", "expected one of: position, quaternion"],
    ),
    (
        "unknown-key-in-a-joint",
        _set("kinematics", "joints", 5, "limit", 1.0),
        ["kinematics.joints[5].limit: unknown key (value 1.0)", "lower, upper"],
    ),
    (
        "unknown-key-in-driver-block",
        _set("sources", "marker", "driver", "noise", 0.1),
        ["sources.marker.driver.noise: unknown key (value 0.1)", "server_address", "rigid_body"],
    ),
    (
        "unknown-key-in-encoder-driver",
        _set("encoders", "driver", "heartbeat", 100),
        ["encoders.driver.heartbeat: unknown key (value 100)", "heartbeat_ms"],
    ),
    (
        "unknown-driver-type",
        _set("sources", "marker", "driver", "type", "optitrack"),
        [
            "sources.marker.driver.type = 'optitrack'",
            "unknown driver type 'optitrack'",
            f"known types: {', '.join(available_types())}",
            "natnet",
            "sim_marker",
        ],
    ),
    (
        "driver-type-not-a-string",
        _set("valves", "driver", "type", ["sim_valves"]),
        ["valves.driver.type = ['sim_valves']", "expected a driver type name", "sim_valves"],
    ),
    ("driver-block-without-type", _delete("encoders", "driver", "type"), ["encoders.driver", "needs a 'type' key"]),
    (
        "driver-value-out-of-range",
        _set("valves", "driver", "rate_hz", 5000),
        ["valves.driver.rate_hz = 5000", "less than or equal to 1000"],
    ),
    ("wrong-type", _set("loop", "rate_hz", "fast"), ["loop.rate_hz = 'fast'", "500 or 1000"]),
    (
        "wrong-type-bool",
        _set("zenoh", "multicast_scouting", "sometimes"),
        ["zenoh.multicast_scouting = 'sometimes'", "valid boolean"],
    ),
    ("wrong-type-section", _set("loop", [1000]), ["loop = [1000]", "valid dictionary"]),
    (
        "priority-out-of-range",
        _set("loop", "sched_fifo_priority", 150),
        ["loop.sched_fifo_priority = 150", "less than or equal to 99"],
    ),
    ("rate-not-allowed", _set("loop", "rate_hz", 750), ["loop.rate_hz = 750", "500 or 1000"]),
    ("negative-timeout", _set("sources", "slam", "timeout_ms", -5), ["sources.slam.timeout_ms = -5", "greater than 0"]),
    (
        "nan-in-extrinsic-position",
        _set("sources", "marker", "extrinsics", "T_base_world", "position", [NAN, 0.0, 0.0]),
        ["sources.marker.extrinsics.T_base_world.position[0] = nan", "finite number"],
    ),
    (
        "inf-in-quaternion",
        _set("kinematics", "T_last_tcp", {"quaternion": [1.0, 0.0, INF, 0.0]}),
        ["kinematics.T_last_tcp.quaternion[2] = inf", "finite number"],
    ),
    (
        "nan-in-sim-pose",
        _set("sim", "T_base_mocap", "position", [0.0, 0.0, NAN]),
        ["sim.T_base_mocap.position[2] = nan", "finite number"],
    ),
    (
        "nan-in-dh-parameter",
        _set("kinematics", "joints", 1, "a", NAN),
        ["kinematics.joints[1].a = nan", "finite number"],
    ),
    (
        "short-position",
        _set("sources", "slam", "extrinsics", "T_tcp_sensor", "position", [0.0, 0.05]),
        ["sources.slam.extrinsics.T_tcp_sensor.position", "too few items, item 2 is missing"],
    ),
    (
        "non-unit-quaternion",
        _set("sources", "slam", "extrinsics", "T_tcp_sensor", "quaternion", [1, 1, 0, 0]),
        ["sources.slam.extrinsics.T_tcp_sensor.quaternion = [1, 1, 0, 0]", "must have unit norm", "1.414214"],
    ),
    (
        "zero-quaternion",
        _set("kinematics", "T_base_root", {"quaternion": [0, 0, 0, 0]}),
        ["kinematics.T_base_root.quaternion = [0, 0, 0, 0]", "unit norm", "0.000000"],
    ),
    (
        "joint-lower-equals-upper",
        _set("kinematics", "joints", 1, "lower", 1.3),
        ["kinematics.joints[1]", "joint 'lift': lower limit 1.3 must be below upper 1.3"],
    ),
    (
        "joint-lower-above-upper",
        _set("kinematics", "joints", 4, "lower", 2.5),
        ["kinematics.joints[4]", "joint 'wrist2': lower limit 2.5 must be below upper 2.0"],
    ),
    (
        "unknown-joint-type",
        _set("kinematics", "joints", 0, "type", "spherical"),
        ["kinematics.joints[0].type = 'spherical'", "'revolute' or 'prismatic'"],
    ),
    ("zero-joints", _set("kinematics", "joints", []), ["kinematics.joints = []", "at least 1 item"]),
    (
        "nine-joints",
        _set("kinematics", "joints", [{"name": f"j{i}"} for i in range(9)]),
        ["kinematics.joints = [{'name': 'j0'}", "at most 8 items", "not 9"],
    ),
    (
        "duplicate-joint-names",
        _set("kinematics", "joints", 2, "name", "lift"),
        ["kinematics.joints", "joint names must be unique", "'lift', 'lift'"],
    ),
    (
        "locator-without-protocol",
        _set("zenoh", "listen", ["127.0.0.1:7447"]),
        [
            "zenoh.listen = ['127.0.0.1:7447']",
            "endpoint '127.0.0.1:7447' is not a Zenoh locator",
            "'tcp/127.0.0.1:7447'",
        ],
    ),
    (
        "locator-unknown-protocol",
        _set("zenoh", "connect", ["http/10.0.0.1:80"]),
        ["zenoh.connect = ['http/10.0.0.1:80']", "not a Zenoh locator"],
    ),
    (
        "locator-without-address",
        _set("zenoh", "connect", ["tcp/"]),
        ["zenoh.connect = ['tcp/']", "endpoint 'tcp/' is not a Zenoh locator"],
    ),
    ("zenoh-mode", _set("zenoh", "mode", "router"), ["zenoh.mode = 'router'", "'peer' or 'client'"]),
    (
        "unknown-key-in-rates",
        _set("zenoh", "rates_hz", "jionts", 50),
        ["zenoh.rates_hz = {", "unknown keys ['jionts']", "expected some of ['joints', 'tcp/kinematic'"],
    ),
    (
        "rate-out-of-range",
        _set("zenoh", "rates_hz", "joints", 5000),
        ["zenoh.rates_hz.joints = 5000", "less than or equal to 1000"],
    ),
    ("missing-kinematics", _delete("kinematics"), ["kinematics: required key is missing"]),
    (
        "missing-joint-name",
        _delete("kinematics", "joints", 3, "name"),
        ["kinematics.joints[3].name: required key is missing"],
    ),
    (
        "unknown-source",
        _set("sources", "lidar", {"driver": {"type": "sim_marker"}}),
        ["sources.lidar = 'lidar'", "'slam' or 'marker'"],
    ),
    ("no-sources", _set("sources", {}), ["sources = {}", "at least one visual source"]),
    ("bad-machine-name", _set("machine", "lab/crane"), ["machine = 'lab/crane'", "should match pattern"]),
    (
        "bad-preferred-source",
        _set("pipeline", "preferred_source", "kinematic"),
        ["pipeline.preferred_source = 'kinematic'", "'marker' or 'slam'"],
    ),
    (
        "sim-plant-bad-value",
        _set("sim", "plant", "actuators", 2, "max_speed", -1.0),
        ["sim.plant: actuators[2].max_speed", "expected a number > 0.0, got -1.0"],
    ),
    (
        "sim-plant-unknown-key",
        _set("sim", "plant", "bending", "compliance_lfit", 1e-7),
        ["sim.plant: bending: unknown key 'compliance_lfit'", "compliance_lift"],
    ),
    (
        "sim-plant-q-outside-limits",
        _set("sim", "plant", "q_initial", [0.0, 0.3, -0.8, 0.0, 2.5, 0.0]),
        ["sim.plant: q_initial[4]: 2.5 outside joint 'wrist2' limits [-2.0, 2.0]"],
    ),
]


@pytest.mark.parametrize("change, parts", [pytest.param(m, p, id=i) for i, m, p in SINGLE_ERRORS])
def test_one_error_names_the_key_the_value_and_the_expectation(tmp_path, change, parts):
    data = default_data()
    change(data)
    path = write(tmp_path, data)
    err = config_error(path)
    problem = only_problem(err)
    for part in parts:
        assert part in problem, f"{part!r} not in {problem!r}"
    assert problem in str(err)


def test_nan_and_inf_written_as_yaml_literals(tmp_path):
    text = DEFAULT_YAML.read_text().replace(
        "T_tcp_sensor: {position: [0.1, 0.0, 0.0]", "T_tcp_sensor: {position: [.nan, 0.0, -.inf]"
    )
    path = tmp_path / "nan.yaml"
    path.write_text(text)
    err = config_error(path)
    assert len(err.problems) == 2
    problem_with(err, "sources.marker.extrinsics.T_tcp_sensor.position[0] = nan", "finite")
    problem_with(err, "sources.marker.extrinsics.T_tcp_sensor.position[2] = -inf", "finite")


# ------------------------------------------------------------------------ file-level errors
def test_yaml_syntax_error_names_the_file_and_the_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("machine: sim\nloop: {rate_hz: 1000\nboom: boom1\n")
    problem = only_problem(config_error(path))
    assert "not valid YAML" in problem
    assert "line 2" in problem


def test_tab_indentation_is_a_yaml_error(tmp_path):
    path = tmp_path / "tabs.yaml"
    path.write_text("machine: sim\nloop:\n\trate_hz: 1000\n")
    assert "not valid YAML" in only_problem(config_error(path))


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere" / "gateway.yaml"
    problem = only_problem(config_error(path))
    assert "cannot read the file" in problem
    assert "No such file or directory" in problem


def test_a_directory_is_not_a_config_file(tmp_path):
    problem = only_problem(config_error(tmp_path))
    assert "cannot read the file: Is a directory" in problem


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_file(tmp_path):
    path = write(tmp_path, default_data())
    path.chmod(0)
    try:
        assert "cannot read the file: Permission denied" in only_problem(config_error(path))
    finally:
        path.chmod(0o644)


def test_file_that_is_not_utf8(tmp_path):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"machine: \xff\xfe\n")
    assert "not UTF-8 text" in only_problem(config_error(path))


@pytest.mark.parametrize("text", ["", "\n# only a comment\n", "---\n"])
def test_empty_file(tmp_path, text):
    path = tmp_path / "empty.yaml"
    path.write_text(text)
    problem = only_problem(config_error(path))
    assert problem.startswith("(top level): the file is empty")
    assert "expected a mapping" in problem


@pytest.mark.parametrize(
    "text, kind", [("- machine: sim\n- boom: boom1\n", "list"), ("just text\n", "str"), ("42\n", "int")]
)
def test_top_level_must_be_a_mapping(tmp_path, text, kind):
    path = tmp_path / "notamap.yaml"
    path.write_text(text)
    assert only_problem(config_error(path)) == f"(top level) = {kind}: expected a mapping of keys"


def test_parse_config_names_the_given_source():
    with pytest.raises(ConfigError) as info:
        parse_config([1, 2], "<reload>")
    assert str(info.value).startswith("<reload>: invalid configuration:")


# ------------------------------------------------------------------- several errors at once
def test_every_problem_is_reported_at_once(tmp_path):
    data = default_data()
    data["colour"] = "red"
    data["loop"]["rate_hz"] = 750
    data["zenoh"]["listen"] = ["localhost:7447"]
    data["kinematics"]["joints"][1]["lower"] = 2.0
    data["sources"]["marker"]["driver"]["noise"] = 0.1  # a driver block ...
    data["encoders"]["driver"]["type"] = "canopen"  # ... and an unknown driver
    err = config_error(write(tmp_path, data))
    assert len(err.problems) == 6, str(err)
    problem_with(err, "colour: unknown key")
    problem_with(err, "loop.rate_hz = 750")
    problem_with(err, "zenoh.listen = ['localhost:7447']")
    problem_with(err, "kinematics.joints[1]", "lower limit 2.0")
    problem_with(err, "sources.marker.driver.noise: unknown key")
    problem_with(err, "encoders.driver.type = 'canopen'", "unknown driver type")
    for p in err.problems:  # one line per problem, each in the message
        assert f"  - {p}" in str(err)


def test_driver_and_plant_problems_are_reported_together(tmp_path):
    data = default_data()
    data["valves"]["driver"]["rate_hz"] = 0
    data["sources"]["slam"]["driver"]["type"] = "orbslam"
    data["sim"]["plant"]["actuators"][0]["deadband"] = 1.5
    err = config_error(write(tmp_path, data))
    assert len(err.problems) == 3, str(err)
    problem_with(err, "valves.driver.rate_hz = 0", "greater than 0")
    problem_with(err, "sources.slam.driver.type = 'orbslam'")
    problem_with(err, "sim.plant: actuators[0].deadband", "1.5")


# ---------------------------------------------------------------- extrinsics from a file
def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _transform(R: np.ndarray, p: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


T_TCP_RB = _transform(_rot_z(30.0), [0.12, -0.02, 0.05])
T_BASE_MOCAP = _transform(_rot_x(90.0), [6.5, -2.75, 0.1])


def _calibration(**over: Any) -> dict[str, Any]:
    doc = {
        "method": "hand-eye",
        "date": "2024-05-02",
        "residuals": {"max_m": 0.004, "rms_m": 0.0015},
        "T_tcp_sensor": T_TCP_RB.tolist(),
        "T_base_world": T_BASE_MOCAP.tolist(),
        "epsilon_calib": 0.004,
    }
    doc.update(over)
    return doc


def _with_calibration_file(
    tmp_path: Path, doc: Any, source: str = "marker", rel: str = "calib/marker.yaml", inline: dict | None = None
) -> Path:
    if doc is not None:
        calib = tmp_path / "cfg" / rel
        calib.parent.mkdir(parents=True, exist_ok=True)
        calib.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc))
    data = default_data()
    data["sources"][source]["extrinsics"] = {"file": rel, **(inline or {})}
    return write(tmp_path / "cfg", data)


def test_extrinsics_file_is_loaded_relative_to_the_config(tmp_path, monkeypatch):
    path = _with_calibration_file(tmp_path, _calibration())
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # relative to the config file, not to the working directory
    cfg = load_config(path)
    ext = cfg.sources["marker"].extrinsics
    assert ext.file == "calib/marker.yaml"
    assert ext.epsilon_calib == 0.004
    assert ext.T_tcp_sensor.position == pytest.approx((0.12, -0.02, 0.05), abs=1e-12)
    half = math.radians(15.0)
    assert ext.T_tcp_sensor.quaternion == pytest.approx((math.cos(half), 0.0, 0.0, math.sin(half)), abs=1e-12)
    assert ext.T_base_world.position == pytest.approx((6.5, -2.75, 0.1), abs=1e-12)
    assert ext.T_base_world.quaternion == pytest.approx((math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0), abs=1e-12)
    np.testing.assert_allclose(ext.T_tcp_sensor.matrix(), T_TCP_RB, atol=1e-12)
    np.testing.assert_allclose(ext.T_base_world.matrix(), T_BASE_MOCAP, atol=1e-12)
    # ... and it is what the pipeline gets; the other source keeps its inline extrinsics.
    params = {s.name: s for s in pipeline_params(cfg).sources}
    np.testing.assert_allclose(params["marker"].T_tcp_sensor, T_TCP_RB, atol=1e-12)
    np.testing.assert_allclose(params["marker"].T_base_world, T_BASE_MOCAP, atol=1e-12)
    assert cfg.sources["slam"].extrinsics.T_tcp_sensor.position == (0.0, 0.05, 0.02)
    # The children get the loaded numbers through the JSON round trip.
    again = parse_config(cfg.model_dump(mode="json"), "<core>")
    np.testing.assert_allclose(again.sources["marker"].extrinsics.T_tcp_sensor.matrix(), T_TCP_RB, atol=1e-12)


def test_extrinsics_file_absolute_path(tmp_path):
    calib = tmp_path / "abs" / "slam.yaml"
    calib.parent.mkdir()
    calib.write_text(yaml.safe_dump(_calibration(epsilon_calib=0.02)))
    path = _with_calibration_file(tmp_path, None, source="slam", rel=str(calib))
    ext = load_config(path).sources["slam"].extrinsics
    assert ext.epsilon_calib == 0.02
    np.testing.assert_allclose(ext.T_base_world.matrix(), T_BASE_MOCAP, atol=1e-12)


def test_extrinsics_file_without_epsilon_keeps_the_inline_one(tmp_path):
    doc = _calibration()
    del doc["epsilon_calib"]
    path = _with_calibration_file(tmp_path, doc, inline={"epsilon_calib": 0.02})
    assert load_config(path).sources["marker"].extrinsics.epsilon_calib == 0.02


WHERE = "sources.marker.extrinsics.file = 'calib/marker.yaml'"
EXTRINSICS_ERRORS = [
    ("missing-file", None, ["cannot read", "No such file or directory"]),
    ("not-yaml", "T_tcp_sensor: [[1, 0\n", ["is not valid YAML"]),
    ("not-a-mapping", "- 1\n- 2\n", ["expected a mapping with T_tcp_sensor and T_base_world"]),
    (
        "missing-matrix",
        {k: v for k, v in _calibration().items() if k != "T_base_world"},
        ["missing key 'T_base_world'"],
    ),
    (
        "3x4-matrix",
        _calibration(T_tcp_sensor=T_TCP_RB[:3].tolist()),
        ["T_tcp_sensor must be a rigid transform", "expected a 4x4 matrix, got shape (3, 4)"],
    ),
    ("ragged-matrix", _calibration(T_tcp_sensor=[[1, 0, 0, 0], [0, 1, 0]]), ["T_tcp_sensor must be a finite 4x4"]),
    (
        "flat-list",
        _calibration(T_base_world=np.eye(4).ravel().tolist()),
        ["T_base_world must be a rigid transform", "expected a 4x4 matrix, got shape (16,)"],
    ),
    (
        "nan-entry",
        _calibration(T_tcp_sensor=(T_TCP_RB * [[1, 1, 1, NAN], [1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1]]).tolist()),
        ["T_tcp_sensor must be a rigid transform", "NaN or infinite"],
    ),
    (
        "inf-entry",
        _calibration(T_base_world=(T_BASE_MOCAP + [[0, 0, 0, INF], [0] * 4, [0] * 4, [0] * 4]).tolist()),
        ["T_base_world must be a rigid transform", "NaN or infinite"],
    ),
    (
        "not-a-rotation",
        _calibration(T_tcp_sensor=_transform(2.0 * np.eye(3), [0, 0, 0]).tolist()),
        ["T_tcp_sensor must be a rigid transform"],
    ),
    (
        "reflection",
        _calibration(T_tcp_sensor=_transform(np.diag([1.0, 1.0, -1.0]), [0, 0, 0]).tolist()),
        ["T_tcp_sensor must be a rigid transform", "det R = -1.000"],
    ),
    (
        "bad-last-row",
        _calibration(T_base_world=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]),
        ["T_base_world must be a rigid transform", "last row [0.0, 0.0, 1.0, 1.0]"],
    ),
    ("negative-epsilon", _calibration(epsilon_calib=-0.1), ["epsilon_calib = -0.1", "greater than or equal to 0"]),
    ("nan-epsilon", _calibration(epsilon_calib=NAN), ["epsilon_calib = nan", "finite"]),
]


@pytest.mark.parametrize("doc, parts", [pytest.param(d, p, id=i) for i, d, p in EXTRINSICS_ERRORS])
def test_extrinsics_file_errors_name_the_key(tmp_path, doc, parts):
    path = _with_calibration_file(tmp_path, doc)
    problem = only_problem(config_error(path))
    assert problem.startswith(WHERE), problem
    assert str(tmp_path / "cfg" / "calib" / "marker.yaml") in problem  # the file actually tried
    for part in parts:
        assert part in problem, f"{part!r} not in {problem!r}"


def test_extrinsics_files_of_both_sources_are_all_reported(tmp_path):
    data = default_data()
    data["sources"]["marker"]["extrinsics"] = {"file": "no-marker.yaml"}
    data["sources"]["slam"]["extrinsics"] = {"file": "no-slam.yaml"}
    err = config_error(write(tmp_path, data))
    assert len(err.problems) == 2
    problem_with(err, "sources.marker.extrinsics.file = 'no-marker.yaml'", "cannot read")
    problem_with(err, "sources.slam.extrinsics.file = 'no-slam.yaml'", "cannot read")


# ---------------------------------------------------------------- restart-only changes
def _changed(tmp_path: Path, change: Callable[[dict], None]) -> list[str]:
    old = load_config(DEFAULT_YAML)
    data = default_data()
    change(data)
    return restart_only_changes(old, load_config(write(tmp_path, data)))


def _both(*changes: Callable[[dict], None]) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        for c in changes:
            c(d)

    return mutate


@pytest.mark.parametrize(
    "change, expected",
    [
        pytest.param(lambda d: None, [], id="nothing"),
        pytest.param(_set("loop", "rate_hz", 500), ["loop"], id="loop.rate_hz"),
        pytest.param(_set("loop", "sched_fifo_priority", None), ["loop"], id="loop.priority"),
        pytest.param(_set("machine", "lab"), ["machine"], id="machine"),
        pytest.param(_set("kinematics", "joints", 1, "a", 2.6), ["kinematics"], id="kinematics"),
        pytest.param(_set("processes", "max_restarts", 1), ["processes"], id="processes"),
        pytest.param(_set("sim", "seed", 3), ["sim"], id="sim"),
        pytest.param(_set("zenoh", "listen", ["tcp/127.0.0.1:7448"]), ["zenoh.listen"], id="zenoh.listen"),
        pytest.param(_set("zenoh", "multicast_scouting", True), ["zenoh.multicast_scouting"], id="zenoh.scouting"),
        pytest.param(_set("encoders", "driver", "heartbeat_ms", 50), ["encoders.driver"], id="encoders.driver"),
        pytest.param(_set("valves", "driver", "rate_hz", 100), ["valves.driver"], id="valves.driver"),
        pytest.param(
            _set("sources", "marker", "driver", "frame_timeout_ms", 400), ["sources.marker.driver"], id="marker.driver"
        ),
        pytest.param(_delete("sources", "slam"), ["sources (set of sources)"], id="a source removed"),
        pytest.param(_set("sources", "marker", "timeout_ms", 150), [], id="marker.timeout_ms"),
        pytest.param(_set("sources", "slam", "max_deviation_m", 0.1), [], id="slam.max_deviation_m"),
        pytest.param(_set("sources", "marker", "extrinsics", "epsilon_calib", 0.02), [], id="extrinsics"),
        pytest.param(_set("encoders", "timeout_ms", 80), [], id="encoders.timeout_ms"),
        pytest.param(_set("valves", "command_timeout_ms", 30), [], id="valves.command_timeout_ms"),
        pytest.param(_set("zenoh", "rates_hz", "joints", 100), [], id="zenoh.rates_hz"),
        pytest.param(_set("pipeline", "controller", "kp", 1.5), [], id="pipeline"),
        pytest.param(_set("log_level", "DEBUG"), ["log_level"], id="log_level"),
        pytest.param(
            _set("zenoh", "settings", {"transport/shared_memory/enabled": True}),
            ["zenoh.settings"],
            id="zenoh.settings",
        ),
        pytest.param(_set("commands", {"reload_dirs": ["/"]}), ["commands"], id="commands"),
        pytest.param(
            _set("calibration", {"output_dir": "/tmp/elsewhere"}), ["calibration.output_dir"], id="output_dir"
        ),
        pytest.param(_set("zenoh", "rates_hz", "health", 5), [], id="health rate (live)"),
        pytest.param(
            _both(
                _set("loop", "rate_hz", 500),
                _set("sources", "marker", "driver", "frame_timeout_ms", 400),
                _set("sources", "marker", "timeout_ms", 150),
                _set("zenoh", "connect", ["tcp/10.0.0.2:7447"]),
            ),
            ["loop", "zenoh.connect", "sources.marker.driver"],
            id="several",
        ),
    ],
)
def test_restart_only_changes(tmp_path, change, expected):
    assert _changed(tmp_path, change) == expected


def test_the_stall_check_keys_reach_the_pipeline_and_null_turns_it_off():
    data = default_data()
    data["pipeline"].setdefault("controller", {}).update(
        {"stall_min_command": 0.4, "stall_timeout_ms": 250, "stall_min_motion": 0.005}
    )
    c = pipeline_params(parse_config(data, "<test>")).controller
    assert (c.stall_min_command, c.stall_timeout_s, c.stall_min_motion) == (0.4, 0.25, 0.005)
    data["pipeline"]["controller"]["stall_timeout_ms"] = None
    assert pipeline_params(parse_config(data, "<test>")).controller.stall_timeout_s is None
    data["pipeline"]["controller"]["stall_min_command"] = 1.5
    with pytest.raises(ConfigError, match="stall_min_command"):
        parse_config(data, "<test>")
