"""The cabin UI's Zenoh side without a browser: key roots, the client config, what a site
view keeps of the messages it sees and of the gateways' liveliness."""

from __future__ import annotations

import json
import time

import zenoh
from harness import free_port

from gateway.ui.site import FUSION_HISTORY_S, Site, client_config, split_key


def test_split_key_finds_the_key_root():
    assert split_key("hdlr/m1/boom1/tcp/fused") == ("hdlr/m1/boom1", "tcp/fused")
    assert split_key("hdlr/m1/boom1/alive") == ("hdlr/m1/boom1", "alive")
    assert split_key("hdlr/m1/boom1") is None
    assert split_key("other/m1/boom1/health") is None


def test_client_config_is_a_client_without_multicast_and_takes_a_file(tmp_path):
    conf = client_config(None, connect=["tcp/127.0.0.1:7000"])
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    f = tmp_path / "r.json5"
    f.write_text(
        '{ transport: { auth: { usrpwd: { dictionary_file: "users.txt" } } }, scouting: {multicast: {enabled: true}} }'
    )
    conf = client_config(str(f), listen=["tcp/127.0.0.1:7001"], mode="router")
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(tmp_path / "users.txt")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False  # off whatever the file says
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]


def _peer(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(conf)


def _wait(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_a_site_follows_liveliness_keeps_the_latest_messages_and_retries_its_first_connection():
    port = free_port()
    # the site first: nothing answers yet, it keeps trying
    site = Site(client_config(None, connect=[f"tcp/127.0.0.1:{port}"])).open()
    try:
        time.sleep(1.5)
        assert not site.connected and site.summaries() == []
        gw = _peer(port)
        token = gw.liveliness().declare_token("hdlr/mx/b1/alive")
        assert _wait(lambda: site.connected and any(g["alive"] for g in site.summaries()), 20)
        for i in range(5):
            gw.put("hdlr/mx/b1/health", json.dumps({"mode": "HALT", "halt_reasons": ["x"], "controller": "idle"}))
            gw.put(
                "hdlr/mx/b1/fusion",
                json.dumps(
                    {"mode": "FUSED", "weights": {"slam": [i]}, "variances": {"slam": [1.0]}, "variables": ["x"]}
                ),
            )
            gw.put("hdlr/mx/b1/camera/left/jpeg", b"\xff\xd8 not really")
            time.sleep(0.05)
        assert _wait(lambda: (site.view_snapshot("hdlr/mx/b1") or {}).get("fusion_seq") == 5)
        view = site.view_snapshot("hdlr/mx/b1")
        assert view["mode"] == "FUSED"  # the fresher of health and fusion
        assert view["latest"]["health"]["halt_reasons"] == ["x"]
        assert [h["weights"]["slam"] for h in view["fusion_history"]] == [[0], [1], [2], [3], [4]]
        assert all(-FUSION_HISTORY_S <= h["t"] <= 0 for h in view["fusion_history"])
        assert [h["seq"] for h in site.view_snapshot("hdlr/mx/b1", fusion_after=3)["fusion_history"]] == [4, 5]
        seq, jpeg = site.jpeg("hdlr/mx/b1")
        assert seq == 5 and jpeg.startswith(b"\xff\xd8")
        # a command nobody serves gets no reply, said in words
        ok, answer = site.command("hdlr/mx/b1", "mode", {"controller": "hold"}, timeout=1.0)
        assert not ok and answer["no_reply"] and "no reply" in answer["error"]
        assert site.probe_commands("hdlr/mx/b1", timeout=1.0) is False
        token.undeclare()
        assert _wait(lambda: not site.summaries()[0]["alive"], 5)
        assert site.summaries()[0]["mode"] is None
        gw.close()
    finally:
        site.close()
