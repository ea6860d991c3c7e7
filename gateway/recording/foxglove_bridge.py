"""The live Foxglove bridge (``hdlr-gateway foxglove``; the ``foxglove`` extra).

A Zenoh client of the gateway that republishes its streams through ``foxglove-sdk``'s
WebSocket server (subprotocol ``foxglove.sdk.v1``) with the recorder's schemas: the TCP
poses as ``foxglove.PoseInFrame`` (``/tcp/<source>``) and ``foxglove.FrameTransforms``
(``/tf``: base -> ``tcp_<source>``), the boom as a ``foxglove.SceneUpdate`` (``/scene``:
the DH chain's links drawn from the joints, and one sphere per TCP estimate), and
``/fusion``, ``/health``, ``/target`` as the JSON they are on Zenoh.  Live messages carry
the bridge's wall-clock receipt time (Foxglove's live clock); a recording carries the
gateway's CLOCK_MONOTONIC.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

import numpy as np

from core.se3 import transform_from_pose
from gateway.recording.channels import frame_transform, pose_in_frame, schema_of

log = logging.getLogger("hdlr.foxglove")

TCP_SOURCES = ("kinematic", "slam", "marker", "fused")
SPHERE_COLOR = {
    "kinematic": (0.6, 0.6, 0.6),
    "slam": (0.12, 0.47, 0.71),
    "marker": (1.0, 0.5, 0.05),
    "fused": (0.17, 0.63, 0.17),
}
SCENE_TOPIC = "/scene"
PASS_THROUGH = {"fusion": "/fusion", "health": "/health", "target": "/target"}


def _v(p: Any) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


IDENTITY_POSE = {"position": _v((0, 0, 0)), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def boom_scene(chain: Any, q: np.ndarray, tcps: dict[str, np.ndarray], t_ns: int) -> dict[str, Any]:
    """The boom as a ``foxglove.SceneUpdate``: a line through the DH frames' origins (and the
    TCP), a sphere at each joint, and one sphere per TCP estimate."""
    frames = chain.frames(q)
    points = [frames[i][:3, 3] for i in range(len(frames))]
    points.append((frames[-1] @ chain.T_last_tcp)[:3, 3])
    stamp = {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
    lifetime = {"sec": 0, "nsec": 0}
    color = {"r": 0.9, "g": 0.75, "b": 0.1, "a": 1.0}
    boom = {
        "timestamp": stamp,
        "frame_id": "base",
        "id": "boom",
        "lifetime": lifetime,
        "frame_locked": False,
        "lines": [
            {
                "type": 0,
                "pose": IDENTITY_POSE,
                "thickness": 0.06,
                "scale_invariant": False,
                "points": [_v(p) for p in points],
                "color": color,
                "colors": [],
                "indices": [],
            }
        ],
        "spheres": [
            {"pose": {**IDENTITY_POSE, "position": _v(p)}, "size": _v((0.12, 0.12, 0.12)), "color": color}
            for p in points[:-1]
        ],
    }
    entities = [boom]
    for name, T in tcps.items():
        r, g, b = SPHERE_COLOR.get(name, (1.0, 1.0, 1.0))
        entities.append(
            {
                "timestamp": stamp,
                "frame_id": "base",
                "id": f"tcp_{name}",
                "lifetime": lifetime,
                "frame_locked": False,
                "lines": [],
                "spheres": [
                    {
                        "pose": {**IDENTITY_POSE, "position": _v(T[:3, 3])},
                        "size": _v((0.08, 0.08, 0.08)),
                        "color": {"r": r, "g": g, "b": b, "a": 0.9},
                    }
                ],
            }
        )
    return {"deletions": [], "entities": entities}


class FoxgloveBridge:
    def __init__(self, cfg: Any, connect: list[str], host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove
        import zenoh

        self.cfg = cfg
        self.root = cfg.key_root
        self.chain = cfg.kinematics.chain()
        self._foxglove = foxglove
        self.server = foxglove.start_server(name=f"hdlr-gateway {self.root}", host=host, port=port)
        self.port = self.server.port
        self.channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._tcps: dict[str, np.ndarray] = {}
        self.received = 0
        for topic in [*(f"/tcp/{s}" for s in TCP_SOURCES), "/tf", *PASS_THROUGH.values()]:
            self._channel(topic)
        self._channel(SCENE_TOPIC)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        self.session = zenoh.open(conf)
        self._sub = self.session.declare_subscriber(f"{self.root}/**", self._on_sample)

    def _channel(self, topic: str) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            schema = schema_of(topic) if topic != SCENE_TOPIC else _scene_schema()
            fs = self._foxglove.Schema(
                name=schema.get("title", "hdlr.Message"), encoding="jsonschema", data=json.dumps(schema).encode()
            )
            ch = self._foxglove.Channel(topic, schema=fs, message_encoding="json")
            self.channels[topic] = ch
        return ch

    def _log(self, topic: str, msg: dict[str, Any], t_ns: int) -> None:
        self.channels[topic].log(json.dumps(msg, separators=(",", ":")).encode(), log_time=t_ns)

    def _on_sample(self, sample: Any) -> None:
        try:
            key = str(sample.key_expr)[len(self.root) + 1 :]
            msg = json.loads(sample.payload.to_bytes())
            self.handle(key, msg)
        except Exception as exc:  # a malformed message never ends the bridge
            log.debug("dropped a message: %s", exc)

    def handle(self, key: str, msg: dict[str, Any], now_ns: int | None = None) -> None:
        """One Zenoh message (``key`` below the key root) into Foxglove messages."""
        t = time.time_ns() if now_ns is None else now_ns
        with self._lock:
            self.received += 1
            if key.startswith("tcp/"):
                source = key[4:]
                if source not in TCP_SOURCES or not msg.get("valid"):
                    return
                T = transform_from_pose(msg["position"], msg["quaternion"])
                self._tcps[source] = T
                self._log(f"/tcp/{source}", pose_in_frame(T, t), t)
                self._log("/tf", {"transforms": [frame_transform(T, t, "base", f"tcp_{source}")]}, t)
            elif key == "joints":
                q = np.asarray(msg["positions"], float)
                if np.isfinite(q).all() and len(q) == self.chain.n_joints:
                    self._log(SCENE_TOPIC, boom_scene(self.chain, q, dict(self._tcps), t), t)
            elif key in PASS_THROUGH:
                self._log(PASS_THROUGH[key], msg, t)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        finally:
            self.session.close()
            self.server.stop()


def _scene_schema() -> dict[str, Any]:
    from gateway.recording.schemas import SCENE_UPDATE

    return SCENE_UPDATE
