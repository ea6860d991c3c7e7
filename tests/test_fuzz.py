"""Bounded fuzzing with hypothesis (issue 17): the CAN frame path of the encoder driver, the
simulated hub's socketcand parser, the config loader, the sim/fault payload and every
command payload of the gateway's command table.  (The NatNet decoder has its own in
tests/test_natnet_protocol.py.)  Each property says what may come out: a named refusal,
never another exception; values that pass are finite and within their bounds.  The long
runs are the atheris harnesses in fuzz/ (fuzz/README.md)."""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.base import DriverContext
from drivers.canopen_encoders import CanopenEncoders
from gateway.bus.commands import CommandError, CommandTable, SimFaultPayload, parse_payload
from gateway.config import ConfigError, default_config_path, load_config_text, parse_config

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DEFAULT = yaml.safe_load(default_config_path().read_text())


# -- the CAN frame path ---------------------------------------------------------------------
class Recorder:
    def __init__(self) -> None:
        self.records: list[tuple[int, np.ndarray, np.ndarray]] = []

    def write(self, t_ns, valid, **fields) -> None:
        self.records.append((int(t_ns), np.array(valid, bool), np.array(fields["positions"], float)))


def _driver():
    out = Recorder()
    now = [10_000_000_000]
    ctx = DriverContext(
        name="encoders",
        output=out,
        clock_ns=lambda: now[0],
        joint_names=tuple(j["name"] for j in DEFAULT["kinematics"]["joints"]),
    )
    drv = CanopenEncoders(CanopenEncoders.Config.model_validate(DEFAULT["encoders"]["driver"]), ctx)
    drv._channels = drv._build_channels()
    drv._bus_up = True
    for ch in drv._channels:
        ch.configured = True
    return drv, out, now


frames = st.lists(
    st.tuples(
        st.integers(0, len(DEFAULT["encoders"]["driver"]["nodes"]) - 1),  # which node's PDO
        st.binary(max_size=12),
        st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(0.0)),  # the bus timestamp
        st.integers(0, 50_000_000),  # ns until the next frame
    ),
    max_size=40,
)


@FUZZ
@given(frames)
def test_no_pdo_escapes_or_publishes_a_non_finite_valid_joint(seq):
    drv, out, now = _driver()
    callbacks = [drv._pdo_cb(ch) for ch in drv._channels]
    for node, data, ts, dt in seq:
        callbacks[node](0x180 + node + 1, bytearray(data), ts)
        now[0] += dt
    assert drv.counters["internal_errors"] == 0, drv._last_error
    last_t = 0
    for t_ns, valid, positions in out.records:
        assert np.all(np.isfinite(positions[valid])), (valid, positions)
        assert t_ns <= now[0]
        assert t_ns >= last_t or not valid.any()
        last_t = max(last_t, t_ns)


@FUZZ
@given(st.text(max_size=200))
def test_the_hub_parses_any_send_command_or_refuses_it_by_value_error(body):
    from sim_drivers.can_hub import parse_send

    try:
        frame = parse_send(body)
    except ValueError:
        return
    assert frame is not None


@FUZZ
@given(st.binary(max_size=16))
def test_emcy_decoding_refuses_by_value_error_only(data):
    from drivers.cia406 import decode_emcy

    try:
        code, register, extra = decode_emcy(data)
    except ValueError:
        return
    assert 0 <= code <= 0xFFFF and 0 <= register <= 0xFF


# -- the config loader -------------------------------------------------------------------------
def _mutate(data, path, value):
    node = data
    for key in path[:-1]:
        if isinstance(node, dict) and key in node:
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int) and key < len(node):
            node = node[key]
        else:
            return
    if isinstance(node, dict):
        node[path[-1]] = value
    elif isinstance(node, list) and isinstance(path[-1], int) and path[-1] < len(node):
        node[path[-1]] = value


def _paths(node, prefix=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


PATHS = list(_paths(DEFAULT))
json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=10),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
    max_leaves=10,
)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(PATHS), json_values), min_size=1, max_size=4))
def test_a_mutated_config_is_refused_by_config_error_only(mutations):
    data = json.loads(json.dumps(DEFAULT))
    for path, value in mutations:
        _mutate(data, path, value)
    try:
        cfg = parse_config(data, "fuzz.yaml")
    except ConfigError:
        return
    # what passes is whole: the core's parameters build from it
    from gateway.wiring import pipeline_params

    pipeline_params(cfg)


@FUZZ
@given(st.text(max_size=400) | st.binary(max_size=400).map(lambda b: b.decode("utf-8", "replace")))
def test_any_yaml_text_is_refused_by_config_error_only(text):
    try:
        load_config_text(text, "fuzz.yaml")
    except ConfigError:
        pass


# -- every command payload --------------------------------------------------------------------
def _table() -> CommandTable:
    """The gateway's own command table, its handlers replaced by recorders."""
    from gateway.runtime.io_process import IoService

    svc = IoService.__new__(IoService)
    svc.cfg = load_config_text(default_config_path().read_text(), default_config_path())
    svc.calibration = type(
        "C", (), {n: (lambda self, a: {}) for n in ("cmd_start", "cmd_stop", "cmd_status", "cmd_apply")}
    )()
    table = svc.command_table()
    table.rate_per_s, table.burst = 1e9, 10**9
    reached: list = []
    for name, c in list(table.commands.items()):
        table.commands[name] = type(c)(c.name, c.payload, lambda p, reached=reached: reached.append(p) or {}, c.summary)
        table._buckets[name].burst = table._buckets[name].tokens = 1e12
    table.reached = reached  # type: ignore[attr-defined]
    return table


TABLE = _table()
TABLE_LOCK = threading.Lock()
payload_values = st.dictionaries(
    st.sampled_from(["path", "joints", "controller", "source", "max_duration_s", "method", "estimate_delay", "x"]),
    json_values,
    max_size=4,
)


@FUZZ
@given(st.sampled_from(sorted(TABLE.commands)), st.one_of(payload_values.map(json.dumps), st.binary(max_size=200)))
def test_every_command_payload_is_refused_by_command_error_or_typed(name, raw):
    with TABLE_LOCK:
        TABLE.reached.clear()
        try:
            TABLE.handle(name, raw)
        except CommandError:
            assert not TABLE.reached, "a refused payload never reaches its handler"
            return
        (payload,) = TABLE.reached
    for field, value in payload:
        if isinstance(value, float):
            assert math.isfinite(value), (field, value)
        if field == "joints":
            assert all(isinstance(v, float) and math.isfinite(v) for v in value)


@FUZZ
@given(st.dictionaries(st.sampled_from(list(SimFaultPayload.model_fields) + ["bogus"]), json_values, max_size=4))
def test_sim_fault_flags_are_booleans_or_refused(flags):
    try:
        p = parse_payload(SimFaultPayload, json.dumps(flags))
    except CommandError:
        return
    assert all(v is None or isinstance(v, bool) for v in p.model_dump().values())
