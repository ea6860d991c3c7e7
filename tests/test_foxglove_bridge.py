"""The Foxglove bridge serves a WebSocket (subprotocol foxglove.sdk.v1) from which a plain
WebSocket client receives foxglove.PoseInFrame messages republished from Zenoh."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
import websocket
import zenoh

from gateway.config import load_config
from gateway.recording.foxglove_bridge import boom_scene
from tests.harness import REPO, free_port, make_config, wait_for_port

pytestmark = pytest.mark.timeout(120)


def _recv_json(ws: websocket.WebSocket, op: str, deadline: float) -> dict:
    while time.monotonic() < deadline:
        frame = ws.recv()
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == op:
                return msg
    raise AssertionError(f"no {op} message")


def test_bridge_republishes_poses_to_a_plain_websocket_client(tmp_path):
    cfg_path, data = make_config(tmp_path)
    zport, wport = free_port(), free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{zport}"]))
    session = zenoh.open(conf)  # stands in for the gateway's io process
    root = f"hdlr/{data['machine']}/{data['boom']}"
    bridge = subprocess.Popen(
        [sys.executable, "-m", "gateway.cli", "foxglove", "--config", str(cfg_path)]
        + ["--listen", f"127.0.0.1:{wport}", "--connect", f"tcp/127.0.0.1:{zport}", "--duration", "90"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    ws = None
    try:
        wait_for_port(f"tcp/127.0.0.1:{wport}", 30)
        ws = websocket.create_connection(f"ws://127.0.0.1:{wport}", subprotocols=["foxglove.sdk.v1"], timeout=10)
        assert ws.getsubprotocol() == "foxglove.sdk.v1"
        deadline = time.monotonic() + 30
        info = _recv_json(ws, "serverInfo", deadline)
        assert root in info["name"]
        channels = {}
        while "/tcp/fused" not in channels:
            adv = _recv_json(ws, "advertise", deadline)
            channels.update({c["topic"]: c for c in adv["channels"]})
        fused = channels["/tcp/fused"]
        assert fused["schemaName"] == "foxglove.PoseInFrame"
        assert fused["encoding"] == "json"
        assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": fused["id"]}]}))
        pub = session.declare_publisher(f"{root}/tcp/fused")
        pose = {"t_ns": 1, "loop_t_ns": 1, "frame": "base", "position": [4.5, 0.25, 1.0]}
        pose |= {"quaternion": [0.0, 1.0, 0.0, 0.0], "valid": True, "source": "fused", "state": "fused"}
        ws.settimeout(0.5)
        got = None
        while got is None and time.monotonic() < deadline:
            pub.put(json.dumps(pose))  # until the bridge's Zenoh session is routed to ours
            try:
                frame = ws.recv()
            except websocket.WebSocketTimeoutException:
                continue
            if isinstance(frame, bytes) and frame[0] == 0x01:
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 7 and log_time > 0
                got = json.loads(frame[13:])
        assert got is not None, "no PoseInFrame arrived"
        assert got["frame_id"] == "base"
        assert got["pose"]["position"] == {"x": 4.5, "y": 0.25, "z": 1.0}
        q = got["pose"]["orientation"]  # w-x-y-z [0, 1, 0, 0] is x-y-z-w [1, 0, 0, 0]
        assert abs(abs(q["x"]) - 1.0) < 1e-12 and abs(q["w"]) < 1e-12
        pub.undeclare()
    finally:
        if ws is not None:
            ws.close()
        bridge.terminate()
        out = bridge.communicate(timeout=20)[0].decode(errors="replace")
        session.close()
    assert bridge.returncode == 0, out


def test_boom_scene_draws_the_dh_chain_to_the_tcp(tmp_path):
    cfg_path, _ = make_config(tmp_path)
    cfg = load_config(cfg_path)
    chain = cfg.kinematics.chain()
    q = np.array([0.3, 0.5, -0.4, 0.1, 0.2, 0.0])
    T = chain.forward(q)
    scene = boom_scene(chain, q, {"fused": T}, 5_000_000_123)
    boom = scene["entities"][0]
    end = boom["lines"][0]["points"][-1]
    assert np.allclose([end["x"], end["y"], end["z"]], T[:3, 3])
    assert len(boom["lines"][0]["points"]) == chain.n_joints + 2
    assert scene["entities"][1]["id"] == "tcp_fused"
    assert boom["timestamp"] == {"sec": 5, "nsec": 123}
