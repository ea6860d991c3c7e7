"""The command payload schemas: every malformed payload is a named refusal, never a crash,
and never reaches a handler."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.bus.commands import (
    MAX_JOINTS,
    MAX_PAYLOAD_BYTES,
    CalibrationStartPayload,
    CalibrationStopPayload,
    CommandError,
    CommandTable,
    GotoPayload,
    ModePayload,
    NoPayload,
    ReloadPayload,
    parse_payload,
)


@pytest.mark.parametrize(
    "model, raw, named",
    [
        (GotoPayload, "{}", 'give either "joints" (a joint target) or "ooi"'),
        (GotoPayload, '{"joints": [0.1], "ooi": "board1"}', 'give either "joints"'),
        (GotoPayload, '{"joints": [0.1], "standoff_m": 0.1}', "standoff_m: only with an ooi goal"),
        (GotoPayload, '{"ooi": "b", "tolerance_m": 0}', "tolerance_m: Input should be greater than 0"),
        (GotoPayload, '{"ooi": "b", "tolerance_m": -0.1}', "tolerance_m: Input should be greater than 0"),
        (GotoPayload, '{"ooi": "b", "tolerance_m": 0.51}', "tolerance_m: Input should be less than or equal to 0.5"),
        (GotoPayload, '{"ooi": "b", "tolerance_m": NaN}', "tolerance_m: Input should be a finite number"),
        (GotoPayload, '{"ooi": "b", "standoff_m": Infinity}', "standoff_m: Input should be a finite number"),
        (
            GotoPayload,
            '{"ooi": "b", "max_iterations": 0}',
            "max_iterations: Input should be greater than or equal to 1",
        ),
        (GotoPayload, '{"ooi": "b", "max_iterations": 21}', "max_iterations: Input should be less than or equal to 20"),
        (GotoPayload, '{"ooi": "b", "max_iterations": 2.5}', "max_iterations: Input should be a valid integer"),
        (GotoPayload, '{"ooi": "b", "calibration": "magic"}', "calibration: Input should be 'trajectory', 'line'"),
        (GotoPayload, '{"ooi": 3}', "ooi: Input should be a valid string"),
        (GotoPayload, '{"ooi": ""}', "ooi: String should have at least 1 character"),
        (GotoPayload, '{"joints": ["0.1", 0.2]}', "joints.0: Input should be a valid number"),
        (GotoPayload, '{"joints": [0.1, NaN]}', "joints.1: Input should be a finite number"),
        (GotoPayload, '{"joints": [1e999]}', "joints.0: Input should be a finite number"),
        (GotoPayload, '{"joints": [true]}', "joints.0: Input should be a valid number"),
        (GotoPayload, json.dumps({"joints": [0.0] * (MAX_JOINTS + 1)}), "joints: List should have at most"),
        (GotoPayload, '{"joints": []}', "joints: List should have at least 1 item"),
        (GotoPayload, '{"joints": [0.1], "speed": 2}', "speed: unknown key"),
        (ReloadPayload, '{"pth": "a.yaml"}', "pth: unknown key"),
        (ReloadPayload, '{"path": 5}', "path: Input should be a valid string"),
        (ModePayload, '{"controller": "joint_goto"}', "controller: Input should be 'idle' or 'hold'"),
        (CalibrationStartPayload, '{"source": "lidar"}', "source: Input should be 'slam' or 'marker'"),
        (
            CalibrationStartPayload,
            '{"source": "slam", "max_duration_s": 1e308}',
            "max_duration_s: Input should be less than",
        ),
        (
            CalibrationStartPayload,
            '{"source": "slam", "max_duration_s": -1}',
            "max_duration_s: Input should be greater",
        ),
        (CalibrationStopPayload, '{"method": "magic"}', "method: Value error, must be one of"),
        (CalibrationStopPayload, '{"estimate_delay": "false"}', "estimate_delay: Input should be a valid boolean"),
        (NoPayload, '{"now": true}', "now: unknown key"),
        (NoPayload, "[" * 10000 + "]" * 10000, "payload nests deeper than"),
        (NoPayload, b"\xff\xfe{}", "payload is not UTF-8"),
        (NoPayload, "7", "payload must be a JSON object, got int"),
        (NoPayload, "{", "payload is not JSON"),
    ],
)
def test_malformed_payloads_are_refused_naming_what_was_wrong(model, raw, named):
    with pytest.raises(CommandError, match=None) as info:
        parse_payload(model, raw)
    assert named in str(info.value), str(info.value)


def test_an_oversized_payload_is_refused_before_it_is_parsed():
    raw = json.dumps({"joints": [0.1] * 2_000_000})
    with pytest.raises(CommandError, match=f"payload too large: {len(raw)} bytes \\(at most {MAX_PAYLOAD_BYTES}\\)"):
        parse_payload(GotoPayload, raw)


def test_valid_payloads_are_typed():
    assert parse_payload(GotoPayload, '{"joints": [0, 0.5, -1]}').joints == [0.0, 0.5, -1.0]
    goto = parse_payload(GotoPayload, '{"ooi": "board1", "tolerance_m": 0.002, "calibration": "line"}')
    assert (goto.ooi, goto.tolerance_m, goto.max_iterations, goto.calibration, goto.standoff_m) == (
        "board1",
        0.002,
        3,
        "line",
        0.05,
    )
    assert parse_payload(NoPayload, b"") == NoPayload()
    assert parse_payload(NoPayload, None) == NoPayload()
    start = parse_payload(CalibrationStartPayload, '{"source": "marker"}')
    assert start.source == "marker" and start.max_duration_s is None
    assert parse_payload(CalibrationStopPayload, '{"method": "robust", "estimate_delay": true}').estimate_delay


def test_the_table_refuses_unknown_commands_and_twice_declared_ones():
    table = CommandTable()
    table.add("status", NoPayload, lambda p: {"mode": "HALT", "lateness": float("nan")}, "state")
    with pytest.raises(CommandError, match="unknown command 'statuss' \\(known: status\\)"):
        table.handle("statuss", b"")
    with pytest.raises(ValueError, match="declared twice"):
        table.add("status", NoPayload, lambda p: {}, "again")
    # NaN has no JSON spelling: the answer says null
    assert table.handle("status", b"{}") == {"mode": "HALT", "lateness": None}


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300)))
def test_no_payload_escapes_as_anything_but_a_command_error(raw):
    table = CommandTable()
    reached = []
    for name, model in [("goto", GotoPayload), ("start", CalibrationStartPayload), ("reload", ReloadPayload)]:
        table.add(name, model, lambda p: reached.append(p) or {}, name)
    for name in table.commands:
        try:
            table.handle(name, raw)
        except CommandError:
            pass


@settings(max_examples=200, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
        lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
        max_leaves=30,
    )
)
def test_no_json_value_escapes_the_goto_schema(value):
    raw = json.dumps({"joints": value}) if not isinstance(value, dict) else json.dumps(value)
    try:
        goto = parse_payload(GotoPayload, raw)
    except CommandError:
        return
    assert all(isinstance(v, float) for v in goto.joints) and 1 <= len(goto.joints) <= MAX_JOINTS
