"""The Zenoh side of the io process, on a loopback port, without the rest of the gateway."""

from __future__ import annotations

import json
import time

import pytest
import zenoh
from harness import free_port

from gateway.bus.commands import CommandError, CommandTable, Payload
from gateway.bus.session import RateGate, ZenohBus, zenoh_config
from gateway.config import ZenohConfig


def test_rate_gate_passes_one_record_per_period_of_record_time():
    gate = RateGate(50.0)  # 20 ms
    stamps = range(0, 1_000_000_000, 1_000_000)  # one second of 1 kHz ticks
    passed = [t for t in stamps if gate.due(t)]
    assert len(passed) == 50
    assert all(b - a == 20_000_000 for a, b in zip(passed, passed[1:]))


def test_rate_gate_reanchors_after_a_pause_instead_of_bursting():
    gate = RateGate(100.0)
    assert gate.due(0)
    assert not gate.due(5_000_000)
    assert gate.due(10_000_000)
    # The stream paused for a second: one record, then the normal period again (no catch-up burst).
    assert gate.due(1_010_000_000)
    assert not gate.due(1_011_000_000)
    assert gate.due(1_020_000_000)


def test_zenoh_config_turns_multicast_scouting_off_and_sets_endpoints():
    conf = zenoh_config(ZenohConfig(listen=["tcp/127.0.0.1:7999"], connect=["tcp/127.0.0.1:7998"]))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7998"]
    # a peer given no listen endpoint listens nowhere (Zenoh's own default: every interface)
    conf = zenoh_config(ZenohConfig(connect=["tcp/127.0.0.1:7998"]))
    assert json.loads(conf.get_json("listen/endpoints")) == []


def test_the_simulator_logs_in_as_the_gateway_and_takes_no_other_setting():
    from gateway.runtime.sim_process import sim_zenoh_config

    class Cfg:
        zenoh = ZenohConfig(
            connect=["tcp/127.0.0.1:7447"],
            settings={
                "transport/auth/usrpwd": {"user": "gateway", "password": "pw", "dictionary_file": "/etc/users.txt"},
                "access_control": {"enabled": False},
            },
        )

    z = sim_zenoh_config(Cfg)
    assert z.mode == "peer" and z.connect == ["tcp/127.0.0.1:7447"]
    assert z.settings == {"transport/auth/usrpwd": {"user": "gateway", "password": "pw"}}


def test_zenoh_settings_pass_through_and_bad_ones_are_refused_at_validation():
    conf = zenoh_config(ZenohConfig(settings={"transport/unicast/max_links": 3}))
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 3
    with pytest.raises(ValueError, match="no/such/key"):
        ZenohConfig(settings={"no/such/key": 1})


@pytest.fixture
def bus_and_client():
    port = free_port()
    bus = ZenohBus(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"]), "hdlr/t/b")
    bus.open()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    client = zenoh.open(conf)
    try:
        yield bus, client
    finally:
        client.close()
        bus.close()


def _ask(client, key: str, payload: str | None = None):
    kwargs = {"timeout": 5.0}
    if payload is not None:
        kwargs["payload"] = payload
    replies = list(client.get(key, **kwargs))
    assert len(replies) == 1
    r = replies[0]
    return (
        (True, json.loads(r.ok.payload.to_string()))
        if r.ok is not None
        else (False, json.loads(r.err.payload.to_string()))
    )


class ThingPayload(Payload):
    x: int = 0


def test_commands_answer_results_and_refusals_with_their_message(bus_and_client):
    bus, client = bus_and_client
    calls = []

    def handler(args: ThingPayload):
        calls.append(args.x)
        if args.x < 0:
            raise CommandError("x must be >= 0")
        if args.x == 13:
            raise RuntimeError("handler bug")
        return {"doubled": 2 * args.x}

    table = CommandTable()
    table.add("thing", ThingPayload, handler, "doubles x")
    bus.serve(table)
    time.sleep(0.3)
    assert _ask(client, "hdlr/t/b/cmd/thing", json.dumps({"x": 4})) == (True, {"ok": True, "doubled": 8})
    assert _ask(client, "hdlr/t/b/cmd/thing") == (True, {"ok": True, "doubled": 0})
    assert _ask(client, "hdlr/t/b/cmd/thing", json.dumps({"x": -1})) == (
        False,
        {"ok": False, "error": "x must be >= 0"},
    )
    ok, reply = _ask(client, "hdlr/t/b/cmd/thing", "{not json")
    assert not ok and reply["error"].startswith("payload is not JSON")
    ok, reply = _ask(client, "hdlr/t/b/cmd/thing", "[1, 2]")
    assert not ok and reply["error"] == "payload must be a JSON object, got list"
    ok, reply = _ask(client, "hdlr/t/b/cmd/thing", json.dumps({"y": 1}))
    assert not ok and reply["error"] == "invalid payload: y: unknown key"
    ok, reply = _ask(client, "hdlr/t/b/cmd/thing", json.dumps({"x": 13}))
    assert not ok and "internal error: RuntimeError: handler bug" in reply["error"]
    # refusals by the schema never reach the handler
    assert calls == [4, 0, -1, 13]


def test_published_messages_are_json_under_the_key_root_with_liveliness(bus_and_client):
    bus, client = bus_and_client
    got = []
    sub = client.declare_subscriber(
        "hdlr/t/b/**", lambda s: got.append((str(s.key_expr), s.encoding, s.payload.to_string()))
    )
    time.sleep(0.3)
    bus.put("health", {"mode": "HALT"})
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        time.sleep(0.02)
    sub.undeclare()
    key, encoding, payload = got[0]
    assert key == "hdlr/t/b/health" and json.loads(payload) == {"mode": "HALT"}
    assert str(encoding) == "application/json"
    assert bus.published == {"health": 1}
    alive = [str(r.ok.key_expr) for r in client.liveliness().get("hdlr/t/b/alive", timeout=5) if r.ok]
    assert alive == ["hdlr/t/b/alive"]
