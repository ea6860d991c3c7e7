"""Command hardening (issue 17): reload reads only regular, bounded YAML files from the
configured directories and never holds the io loop's lock while it reads; commands are
rate-limited (abort never); a handler's file I/O or spawn never holds the state lock;
sim/fault is strict; no command can set valve outputs; check-config's cross checks."""

from __future__ import annotations

import os
import threading
import time

import pytest
import yaml
from test_calibration_service import _feed, _service, cmd
from test_calibration_service import motion as motion  # noqa: F401  (the module fixture)

from gateway.bus.commands import CommandError, CommandTable, NoPayload, SimFaultPayload, parse_payload
from gateway.config import ConfigError, default_config_path, load_config, parse_config
from gateway.runtime.io_process import read_config_file_checked

DEFAULT = default_config_path().read_text()


def _write(path, text=DEFAULT):
    path.write_text(text)
    return str(path)


# -- reload: where from, what, how much ----------------------------------------------
def test_reload_reads_a_yaml_file_in_the_allowed_directories(tmp_path):
    path = _write(tmp_path / "gw.yaml")
    real, text = read_config_file_checked(path, [str(tmp_path)], 1 << 20)
    assert real == os.path.realpath(path) and text == DEFAULT


@pytest.mark.parametrize("target", ["/etc/shadow", "/etc/passwd", "/dev/zero", "/proc/self/environ"])
def test_reload_refuses_paths_outside_the_allowed_directories(tmp_path, target):
    with pytest.raises(CommandError, match="outside the directories a reload may read") as err:
        read_config_file_checked(target, [str(tmp_path)], 1 << 20)
    assert "root:" not in str(err.value)


def test_reload_refuses_a_symlink_out_and_dotdot(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    allowed = tmp_path / "cfg"
    allowed.mkdir()
    _write(outside / "secret.yaml")
    (allowed / "link.yaml").symlink_to(outside / "secret.yaml")
    for p in (allowed / "link.yaml", allowed / ".." / "outside" / "secret.yaml"):
        with pytest.raises(CommandError, match="outside the directories"):
            read_config_file_checked(str(p), [str(allowed)], 1 << 20)


def test_reload_refuses_a_fifo_at_once_a_directory_a_large_file_and_non_yaml(tmp_path):
    fifo = tmp_path / "pipe.yaml"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    with pytest.raises(CommandError, match="not a regular file"):
        read_config_file_checked(str(fifo), [str(tmp_path)], 1 << 20)
    assert time.monotonic() - t0 < 1.0, "a FIFO with no writer must not block the reader"
    (tmp_path / "dir.yaml").mkdir()
    with pytest.raises(CommandError, match="not a regular file"):
        read_config_file_checked(str(tmp_path / "dir.yaml"), [str(tmp_path)], 1 << 20)
    big = _write(tmp_path / "big.yaml", "a: " + "x" * 20000 + "\n")
    with pytest.raises(CommandError, match="more than commands.max_config_bytes = 10000"):
        read_config_file_checked(big, [str(tmp_path)], 10000)
    with pytest.raises(CommandError, match="not a .yaml/.yml file"):
        read_config_file_checked(_write(tmp_path / "gw.txt"), [str(tmp_path)], 1 << 20)
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"machine: \xff\xfe\n")
    with pytest.raises(CommandError, match="not UTF-8"):
        read_config_file_checked(str(bad), [str(tmp_path)], 1 << 20)


def test_no_directories_means_no_reload_from_a_path(tmp_path):
    with pytest.raises(CommandError, match="none: the gateway runs on the bundled default"):
        read_config_file_checked(_write(tmp_path / "gw.yaml"), [], 1 << 20)


# -- rate limits ----------------------------------------------------------------------
def test_commands_are_rate_limited_per_command_and_abort_never():
    now = [0.0]
    table = CommandTable(rate_per_s=2.0, burst=3, clock=lambda: now[0])
    calls = []
    table.add("status", NoPayload, lambda a: calls.append("status") or {}, "")
    table.add("positioning/abort", NoPayload, lambda a: calls.append("abort") or {}, "")
    for _ in range(3):
        table.handle("status", b"")
    with pytest.raises(CommandError, match="rate limited: at most 2 status commands per second"):
        table.handle("status", b"")
    for _ in range(100):
        table.handle("positioning/abort", b"")  # stopping always gets through
    now[0] += 0.5  # one token back
    table.handle("status", b"")
    with pytest.raises(CommandError, match="rate limited"):
        table.handle("status", b"")
    assert calls.count("status") == 4 and calls.count("abort") == 100 and table.refused_rate == 2


# -- handlers never hold the loop's lock across I/O -------------------------------------
def test_a_slow_solver_start_does_not_hold_the_state_lock(tmp_path, motion):  # noqa: F811
    state_lock = threading.Lock()
    started = threading.Event()

    class SlowJob:
        def __init__(self, args):
            started.set()
            time.sleep(1.0)  # writing the recording, spawning a process

        def poll(self):
            return None

        def cancel(self):
            pass

    svc, slots, _ = _service(tmp_path, job_factory=SlowJob)
    svc._state = state_lock
    cmd(svc, "start", {"source": "slam"})
    _feed(svc, slots["slam"], motion)
    worker = threading.Thread(target=cmd, args=(svc, "stop", {}))
    worker.start()
    assert started.wait(5.0)
    t0 = time.monotonic()
    with state_lock:  # what the io loop does every 5 ms
        waited = time.monotonic() - t0
    worker.join(5.0)
    assert waited < 0.1, f"the io loop waited {waited:.3f} s for a command"
    assert svc.state == "solving" and svc.job is not None


# -- sim/fault and valves ---------------------------------------------------------------
def test_sim_fault_flags_are_booleans_only():
    assert parse_payload(SimFaultPayload, b'{"stop_marker": false}').stop_marker is False
    for raw in (b'{"stop_marker": "false"}', b'{"stop_marker": 1}', b'{"stop_marker": null, "x": true}'):
        with pytest.raises(CommandError, match="invalid payload"):
            parse_payload(SimFaultPayload, raw)


def test_no_command_can_set_valve_outputs():
    """The command table (the gateway's whole command surface): no payload carries valve
    outputs or an enable, so valves move only through a controller and its limits."""
    from gateway.runtime.io_process import IoService

    svc = IoService.__new__(IoService)  # a stand-in with what command_table reads
    svc.cfg = load_config(default_config_path())
    names = ("cmd_start", "cmd_stop", "cmd_status", "cmd_apply")
    svc.calibration = type("C", (), {n: (lambda self, a: {}) for n in names})()
    commands = svc.command_table().commands
    assert set(commands) == {
        "status",
        "config/reload",
        "positioning/goto",
        "positioning/abort",
        "mode",
        "calibration/start",
        "calibration/stop",
        "calibration/status",
        "calibration/apply",
        "recording/start",
        "recording/stop",
        "recording/status",
    }
    for c in commands.values():
        fields = set(c.payload.model_fields)
        assert not fields & {"valves", "valve", "outputs", "enable", "enabled", "command"}, (c.name, fields)


# -- check-config's cross checks --------------------------------------------------------
def _data():
    return yaml.safe_load(DEFAULT)


def _problems(mutate):
    data = _data()
    mutate(data)
    with pytest.raises(ConfigError) as err:
        parse_config(data, "x.yaml")
    return str(err.value)


def test_unknown_and_missing_joints_of_encoders_and_valves_are_refused():
    def enc(d):
        d["encoders"]["driver"]["nodes"][1]["joint"] = "lfit"

    msg = _problems(enc)
    assert "encoders.driver.nodes[1].joint = 'lfit': no such joint" in msg
    assert "no encoder node for joint(s) lift" in msg

    def valve_name(d):
        d["valves"]["driver"]["channels"][2]["joint"] = "tlit"

    assert "valves.driver.channels[2].joint = 'tlit': no such joint" in _problems(valve_name)

    def valve_missing(d):
        del d["valves"]["driver"]["channels"][5]

    assert "valves.driver.channels: 5 channel(s) for 6 joints" in _problems(valve_missing)

    def valve_order(d):
        ch = d["valves"]["driver"]["channels"]
        ch[0]["joint"], ch[1]["joint"] = ch[1]["joint"], ch[0]["joint"]

    assert "channels follow the joint order" in _problems(valve_order)


def test_colliding_ports_and_drivers_pointed_elsewhere_than_the_simulator_are_refused():
    def collide(d):
        d["sim"]["can"]["port"] = 7447  # the Zenoh listener's
        d["encoders"]["driver"]["bus"]["port"] = 7447

    assert "tcp port 7447 is used by zenoh.listen[0] and sim.can.port" in _problems(collide)

    def can_port(d):
        d["encoders"]["driver"]["bus"]["port"] = 29999

    assert "encoders.driver.bus.port = 29999, but the embedded simulator's CAN hub" in _problems(can_port)

    def natnet(d):
        d["sources"]["marker"]["driver"]["command_port"] = 1600

    assert "sources.marker.driver.command_port = 1600, but the embedded simulator's" in _problems(natnet)

    def modbus(d):
        d["valves"]["driver"]["port"] = 7447

    assert "tcp port 7447 is used by zenoh.listen[0] and valves.driver.port" in _problems(modbus)


def test_duplicate_yaml_keys_are_refused(tmp_path):
    text = DEFAULT.replace("  rate_hz: 1000 ", "  rate_hz: 1000\n  rate_hz: 500 ", 1)
    assert text != DEFAULT
    path = tmp_path / "dup.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="duplicate key 'rate_hz'"):
        load_config(path)


def test_the_shipped_configs_pass_the_cross_checks():
    from gateway.config import bundled_config_path

    for name in ("default.yaml", "hiab033.yaml"):
        load_config(bundled_config_path(name))
