"""The recorder's channels: topics, schemas, and telemetry records turned into messages.

The same conversion serves the recorder (io process), the replay's ``--publish`` and the
Foxglove bridge, so every consumer sees the same messages.  README "Recording" lists the
channels.
"""

from __future__ import annotations

import fnmatch
import math
from typing import Any

import numpy as np
from numpy.lib.recfunctions import repack_fields

from core.se3 import quat_from_matrix
from gateway.bus.messages import fusion_message
from gateway.bus.session import RateGate
from gateway.ipc.records import (
    CONTROLLERS,
    FUSION_SOURCES,
    FUSION_STATES,
    FUSION_VARIABLES,
    MODES,
    ORIENTATION_MODES,
)
from gateway.recording import schemas

PROFILE = "hdlr"  # MCAP header profile
FORMAT_VERSION = "1"
POSE_SOURCES = ("kinematic", "slam", "marker", "fused")
SELECTED = {0: None, 1: "slam", 2: "marker", 3: "fused"}
WORLD_FRAME = {"slam": "vo", "marker": "mocap"}

# topic -> schema.  Topics under /sim/truth/ take the schema hdlr.Truth.
CHANNELS: dict[str, dict[str, Any]] = {
    "/telemetry": schemas.TELEMETRY,
    "/inputs/joints": schemas.JOINTS_INPUT,
    "/inputs/slam": schemas.SENSOR_POSE_INPUT,
    "/inputs/marker": schemas.SENSOR_POSE_INPUT,
    "/tcp/kinematic": schemas.POSE_IN_FRAME,
    "/tcp/slam": schemas.POSE_IN_FRAME,
    "/tcp/marker": schemas.POSE_IN_FRAME,
    "/tcp/fused": schemas.POSE_IN_FRAME,
    "/tf": schemas.FRAME_TRANSFORMS,
    "/fusion": schemas.FUSION,
    "/health": schemas.HEALTH,
    "/target": schemas.TARGET,
    "/positioning": schemas.POSITIONING,
    "/camera/left": schemas.COMPRESSED_IMAGE,
    "/commands": schemas.COMMAND,
    "/config": schemas.CONFIG,
}
TRUTH_PREFIX = "/sim/truth/"
# what replay needs: without these a recording still plays in Foxglove but does not replay
REPLAY_TOPICS = ("/telemetry", "/inputs/joints", "/inputs/slam", "/inputs/marker", "/config")


def compressed_image(jpeg: bytes, t_ns: int, frame_id: str = "cam") -> dict[str, Any]:
    """The camera preview as a ``foxglove.CompressedImage`` message (JSON: the JPEG base64)."""
    import base64

    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "data": base64.b64encode(jpeg).decode("ascii"),
        "format": "jpeg",
    }


def schema_of(topic: str) -> dict[str, Any]:
    if topic in CHANNELS:
        return CHANNELS[topic]
    if topic.startswith(TRUTH_PREFIX):
        return schemas.TRUTH
    raise KeyError(f"no channel {topic}")


def wanted(topic: str, patterns: list[str]) -> bool:
    """``recording.channels`` holds shell patterns matched against the topic without its
    leading slash (``*`` matches across ``/``): ``["*"]`` records everything."""
    name = topic.lstrip("/")
    return any(fnmatch.fnmatchcase(name, p.lstrip("/")) for p in patterns)


def stamp(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns) // 1_000_000_000, "nsec": int(t_ns) % 1_000_000_000}


def _fin(x: float) -> float | None:
    return x if math.isfinite(x) else None


def pose_in_frame(T: np.ndarray, t_ns: int, frame: str = "base") -> dict[str, Any]:
    q = quat_from_matrix(np.asarray(T)[:3, :3])
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame,
        "pose": {
            "position": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
            "orientation": {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])},
        },
    }


def frame_transform(T: np.ndarray, t_ns: int, parent: str, child: str) -> dict[str, Any]:
    p = pose_in_frame(T, t_ns)["pose"]
    return {
        "timestamp": stamp(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": p["position"],
        "rotation": p["orientation"],
    }


def telemetry_message(rec: Any, sources: tuple[str, ...]) -> dict[str, Any]:
    """One telemetry record (one tick) as the ``/telemetry`` message (exact floats)."""
    return telemetry_messages(np.asarray(rec).reshape(1), sources)[0]


def _fusion_part(f: Any, sources: tuple[str, ...]) -> dict[str, Any]:
    orientation = ORIENTATION_MODES[int(f["orientation"])]
    mask = int(f["contributing"])
    V = int(f["n_variables"])
    slot = {n: FUSION_SOURCES.index(n) for n in sources}
    return {
        "seq": int(f["seq"]),
        "state": FUSION_STATES[int(f["state"])],
        "orientation": orientation,
        "n_variables": V,
        "variables": list(FUSION_VARIABLES[orientation][:V]),
        "contributing": [n for s, n in enumerate(FUSION_SOURCES) if mask & (1 << s)],
        "weights": {n: f["weights"][slot[n], :V].tolist() for n in sources},
        "variances": {n: [_fin(x) for x in f["variances"][slot[n], :V].tolist()] for n in sources},
        "fused_variance": [_fin(x) for x in f["fused_variance"][:V].tolist()],
        "window": f["window"][:V].tolist(),
        "smoothing": f["smoothing"][:V].tolist(),
        "rejections": {n: int(f["rejections"][slot[n]]) for n in sources},
    }


_SCALARS = (
    "tick", "t_ns", "dt_ns", "lateness_ns", "compute_ns", "overruns", "halt_mask", "joints_t_ns",
    "joints_count", "valves_enabled", "output_path_ok", "external_halt", "request", "config_generation",
)  # fmt: skip
_ARRAYS = ("joint_positions", "joint_valid", "valves", "request_target")


def telemetry_messages(recs: np.ndarray, sources: tuple[str, ...], cache: dict | None = None) -> list[dict[str, Any]]:
    """Telemetry records as ``/telemetry`` messages: whole columns converted at once (a
    per-field read of a structured record costs a microsecond each)."""
    k = len(recs)
    cols = {name: recs[name].tolist() for name in _SCALARS}
    arrs = {name: recs[name].reshape(k, -1).tolist() for name in _ARRAYS}
    modes = [MODES[c] for c in recs["mode"].tolist()]
    selected = [SELECTED.get(c) for c in recs["selected"].tolist()]
    controller = [CONTROLLERS[c] for c in recs["controller"].tolist()]
    req_controller = [CONTROLLERS[c] for c in recs["request_controller"].tolist()]
    poses = {}
    for name in POSE_SOURCES:
        p = recs[name]
        poses[name] = (p["T"].reshape(k, 16).tolist(), p["valid"].tolist(), p["t_ns"].tolist())
    seqs = recs["fusion"]["seq"].tolist()
    cache = cache if cache is not None else {}
    out = []
    for i in range(k):
        seq = seqs[i]
        fusion = cache.get("fusion") if cache.get("seq") == seq else None
        if fusion is None:
            fusion = _fusion_part(recs[i]["fusion"], sources)
            cache["seq"], cache["fusion"] = seq, fusion
        m: dict[str, Any] = {name: cols[name][i] for name in _SCALARS}
        m["mode"], m["selected"], m["controller"] = modes[i], selected[i], controller[i]
        m["request_controller"] = req_controller[i]
        for name in _ARRAYS:
            m[name] = arrs[name][i]
        for name, (T, valid, t_ns) in poses.items():
            m[name] = {"T": T[i], "valid": valid[i], "t_ns": t_ns[i]}
        m["fusion"] = fusion
        out.append(m)
    return out


def joints_input(rec: Any, names: tuple[str, ...]) -> dict[str, Any]:
    return {
        "tick": int(rec["tick"]),
        "loop_t_ns": int(rec["t_ns"]),
        "t_ns": int(rec["joints_t_ns"]),
        "count": int(rec["joints_count"]),
        "names": list(names),
        "positions": [_fin(x) for x in rec["joint_positions"].tolist()],
        "valid": rec["joint_valid"].tolist(),
    }


def sensor_input(rec: Any, source: str) -> dict[str, Any]:
    raw = rec[f"raw_{source}"]
    return {
        "tick": int(rec["tick"]),
        "loop_t_ns": int(rec["t_ns"]),
        "source": source,
        "frame": WORLD_FRAME[source],
        "t_ns": int(raw["t_ns"]),
        "position": [_fin(x) for x in raw["position"].tolist()],
        "quaternion": [_fin(x) for x in raw["quaternion"].tolist()],
        "valid": bool(raw["valid"]),
        "quality": _fin(float(raw["quality"])),
        "latency_ns": int(raw["latency_ns"]),
        "count": int(raw["count"]),
    }


class TelemetryEncoder:
    """Telemetry records -> (topic, log_time_ns, message) for the recorder.

    ``/telemetry`` every tick; ``/inputs/*`` whenever what the core consumed changed (each
    new joints sample, each new raw sensor pose); the Foxglove poses (``/tcp/*``, ``/tf``)
    and ``/fusion`` at the key's Zenoh rate.
    """

    def __init__(self, sources: tuple[str, ...], fused: tuple[str, ...], names: tuple[str, ...], rates: dict) -> None:
        self.sources = sources
        self.fused = fused
        self.names = names
        self.gates = {k: RateGate(rates[k]) for k in ("tcp", "fusion")}
        self._prev: dict[str, bytes] = {}
        self._fusion_cache: dict[str, Any] = {}

    def reset(self) -> None:
        """A new file starts: its first tick writes every input again."""
        self._prev = {}

    def _changed(self, rows: np.ndarray, key: str) -> np.ndarray:
        """Indices of the rows (bytes of one input per tick) that differ from the row before."""
        prev = self._prev.get(key)
        first = prev is None or rows[0].tobytes() != prev
        diff = np.any(rows[1:] != rows[:-1], axis=1)
        self._prev[key] = rows[-1].tobytes()
        return np.flatnonzero(np.concatenate(([first], diff)))

    def encode(self, recs: np.ndarray, want: Any) -> list[tuple[str, int, dict[str, Any]]]:
        out: list[tuple[str, int, dict[str, Any]]] = []
        k = len(recs)
        if k == 0:
            return out
        ts = recs["t_ns"].tolist()
        # the input part of each record, as bytes, to find where an input changed
        jkey = repack_fields(recs[["joints_t_ns", "joints_count", "joint_positions", "joint_valid"]])
        events: list[tuple[int, int, str]] = []  # (tick index, order, what)
        for i in self._changed(jkey.view(np.uint8).reshape(k, -1), "joints").tolist():
            events.append((i, 0, "joints"))
        for n, s in enumerate(self.sources):
            rows = np.ascontiguousarray(recs[f"raw_{s}"]).view(np.uint8).reshape(k, -1)
            for i in self._changed(rows, s).tolist():
                events.append((i, 1 + n, s))
        events.sort()
        w_tele = want("/telemetry")
        tele = telemetry_messages(recs, self.fused, self._fusion_cache) if w_tele else None
        w_joints = want("/inputs/joints")
        w_raw = {s: want(f"/inputs/{s}") for s in self.sources}
        w_tcp = {n: want(f"/tcp/{n}") for n in ("kinematic", *self.sources, "fused")}
        w_tf, w_fusion = want("/tf"), want("/fusion") and bool(self.fused)
        ev = 0
        for i in range(k):
            t = ts[i]
            while ev < len(events) and events[ev][0] == i:
                what = events[ev][2]
                if what == "joints":
                    if w_joints:
                        out.append(("/inputs/joints", t, joints_input(recs[i], self.names)))
                elif w_raw[what]:
                    out.append((f"/inputs/{what}", t, sensor_input(recs[i], what)))
                ev += 1
            if tele is not None:
                out.append(("/telemetry", t, tele[i]))
            if self.gates["tcp"].due(t):
                rec = recs[i]
                transforms = []
                for name, w in w_tcp.items():
                    p = rec[name]
                    if not bool(p["valid"]):
                        continue
                    if w:
                        out.append((f"/tcp/{name}", t, pose_in_frame(p["T"], t)))
                    transforms.append(frame_transform(p["T"], t, "base", f"tcp_{name}"))
                if w_tf and transforms:
                    out.append(("/tf", t, {"transforms": transforms}))
            if w_fusion and self.gates["fusion"].due(t):
                out.append(("/fusion", t, fusion_message(recs[i], self.fused)))
        return out
