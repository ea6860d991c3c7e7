"""JSON schemas of the recorder's channels (MCAP schema encoding ``jsonschema``, message
encoding ``json``).

Foxglove's well-known schemas (``foxglove.PoseInFrame``, ``foxglove.FrameTransforms``,
``foxglove.SceneUpdate``) are written out here in their JSON form, field for field as
Foxglove defines them, so that a recording dropped into Foxglove shows the boom without
setup; the gateway's own streams have ``hdlr.*`` schemas.  A number that is not finite
(NaN: a variance while a source is unavailable) is written as ``null``.
"""

from __future__ import annotations

from typing import Any

NUM = {"type": "number"}
NUM_OR_NULL = {"type": ["number", "null"]}
INT = {"type": "integer"}
BOOL = {"type": "boolean"}
STR = {"type": "string"}


def _obj(props: dict[str, Any], required: list[str] | None = None, title: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props, "required": required or list(props)}
    if title:
        out = {"title": title, **out}
    return out


def _arr(item: dict[str, Any], n: int | None = None) -> dict[str, Any]:
    a: dict[str, Any] = {"type": "array", "items": item}
    if n is not None:
        a["minItems"] = a["maxItems"] = n
    return a


TIME = _obj({"sec": INT, "nsec": INT})
VECTOR3 = _obj({"x": NUM, "y": NUM, "z": NUM})
QUATERNION = _obj({"x": NUM, "y": NUM, "z": NUM, "w": NUM})
POSE = _obj({"position": VECTOR3, "orientation": QUATERNION})
COLOR = _obj({"r": NUM, "g": NUM, "b": NUM, "a": NUM})

POSE_IN_FRAME = _obj({"timestamp": TIME, "frame_id": STR, "pose": POSE}, title="foxglove.PoseInFrame")
# foxglove.CompressedImage in its JSON encoding: the bytes base64 (Foxglove's JSON schema)
COMPRESSED_IMAGE = _obj(
    {"timestamp": TIME, "frame_id": STR, "data": {"type": "string", "contentEncoding": "base64"}, "format": STR},
    title="foxglove.CompressedImage",
)
FRAME_TRANSFORM = _obj(
    {"timestamp": TIME, "parent_frame_id": STR, "child_frame_id": STR, "translation": VECTOR3, "rotation": QUATERNION}
)
FRAME_TRANSFORMS = _obj({"transforms": _arr(FRAME_TRANSFORM)}, title="foxglove.FrameTransforms")
_LINE = _obj(
    {
        "type": INT,  # 0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST
        "pose": POSE,
        "thickness": NUM,
        "scale_invariant": BOOL,
        "points": _arr(VECTOR3),
        "color": COLOR,
        "colors": _arr(COLOR),
        "indices": _arr(INT),
    }
)
_SPHERE = _obj({"pose": POSE, "size": VECTOR3, "color": COLOR})
SCENE_UPDATE = _obj(
    {
        "deletions": _arr(_obj({"timestamp": TIME, "type": INT, "id": STR})),
        "entities": _arr(
            _obj(
                {
                    "timestamp": TIME,
                    "frame_id": STR,
                    "id": STR,
                    "lifetime": _obj({"sec": INT, "nsec": INT}),
                    "frame_locked": BOOL,
                    "lines": _arr(_LINE),
                    "spheres": _arr(_SPHERE),
                },
                required=["timestamp", "frame_id", "id"],
            )
        ),
    },
    title="foxglove.SceneUpdate",
)

# -- the gateway's own streams --------------------------------------------------------

TELEMETRY_POSE = _obj({"T": {**_arr(NUM, 16), "description": "4x4 T_base_tcp, row-major"}, "valid": BOOL, "t_ns": INT})
TELEMETRY = _obj(
    {
        "tick": INT,
        "t_ns": {**INT, "description": "the tick's time (CLOCK_MONOTONIC ns): the pipeline's t_ns"},
        "dt_ns": INT,
        "lateness_ns": INT,
        "compute_ns": INT,
        "overruns": INT,
        "mode": STR,
        "halt_mask": INT,
        "selected": {"type": ["string", "null"]},
        "controller": STR,
        "joints_t_ns": INT,
        "joints_count": INT,
        "joint_positions": _arr(NUM),
        "joint_valid": _arr(BOOL),
        "valves": _arr(NUM),
        "valves_enabled": BOOL,
        "output_path_ok": BOOL,
        "external_halt": BOOL,
        "request": INT,
        "request_controller": STR,
        "request_target": _arr(NUM),
        "config_generation": INT,
        "kinematic": TELEMETRY_POSE,
        "slam": TELEMETRY_POSE,
        "marker": TELEMETRY_POSE,
        "fused": TELEMETRY_POSE,
        "fusion": _obj(
            {
                "seq": INT,
                "state": STR,
                "orientation": STR,
                "n_variables": INT,
                "contributing": _arr(STR),
                "weights": {"type": "object", "additionalProperties": _arr(NUM)},
                "variances": {"type": "object", "additionalProperties": _arr(NUM_OR_NULL)},
                "fused_variance": _arr(NUM_OR_NULL),
                "window": _arr(INT),
                "smoothing": _arr(BOOL),
                "rejections": {"type": "object", "additionalProperties": INT},
            }
        ),
    },
    title="hdlr.Telemetry",
)
JOINTS_INPUT = _obj(
    {
        "tick": {**INT, "description": "the first tick that consumed this sample"},
        "loop_t_ns": INT,
        "t_ns": {**INT, "description": "acquisition time of the sample"},
        "count": INT,
        "names": _arr(STR),
        "positions": _arr(NUM),
        "valid": _arr(BOOL),
    },
    title="hdlr.JointsInput",
)
SENSOR_POSE_INPUT = _obj(
    {
        "tick": {**INT, "description": "the first tick that consumed this sample"},
        "loop_t_ns": INT,
        "source": STR,
        "frame": {**STR, "description": "the sensor's own world frame (vo, mocap)"},
        "t_ns": INT,
        "position": _arr(NUM_OR_NULL, 3),
        "quaternion": {**_arr(NUM_OR_NULL, 4), "description": "w, x, y, z of T_world_sensor"},
        "valid": BOOL,
        "quality": NUM_OR_NULL,
        "latency_ns": INT,
        "count": INT,
    },
    title="hdlr.SensorPoseInput",
)
OPEN_OBJECT: dict[str, Any] = {"type": "object"}
FUSION = {**OPEN_OBJECT, "title": "hdlr.Fusion", "description": "the Zenoh `fusion` message (README)"}
HEALTH = {**OPEN_OBJECT, "title": "hdlr.Health", "description": "the Zenoh `health` message (README)"}
TARGET = {**OPEN_OBJECT, "title": "hdlr.Target", "description": "the Zenoh `target` message (README)"}
POSITIONING = {**OPEN_OBJECT, "title": "hdlr.Positioning", "description": "the Zenoh `positioning` message (README)"}
TRUTH = {**OPEN_OBJECT, "title": "hdlr.Truth", "description": "a sim/truth/** message as the simulator published it"}
COMMAND = _obj(
    {"t_ns": INT, "name": STR, "payload": {"type": ["object", "string", "null"]}, "ok": BOOL, "reply": OPEN_OBJECT},
    title="hdlr.Command",
)
CONFIG = _obj(
    {"t_ns": INT, "generation": INT, "reason": STR, "config": OPEN_OBJECT, "extrinsics": OPEN_OBJECT},
    title="hdlr.Config",
)
