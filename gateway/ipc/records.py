"""Record types of the mailboxes and the layout of the gateway's segment.

Every process builds the same layout from the same config (``gateway_layout``), so
offsets agree without any negotiation.
"""

from __future__ import annotations

import numpy as np

from core.pipeline import HALT_ENCODERS, HALT_NO_VISUAL, HALT_OUTPUT_PATH, HALT_STALL, HALT_SUPERVISOR
from gateway.ipc.mailbox import SegmentLayout

MAX_DRIVERS_PER_PROCESS = 16
DETAIL_BYTES = 120
CONFIG_BLOB_BYTES = 1 << 16
LATENCY_HIST_BINS = 20001  # 1 µs bins up to 20 ms; the last bin collects the overflow

# HALT reasons: a bit mask (defined by the pipeline) so health can list all at once.
HALT_REASONS = {
    HALT_NO_VISUAL: "no visual TCP source available",
    HALT_ENCODERS: "joint encoders invalid or stale",
    HALT_OUTPUT_PATH: "valve output path down",
    HALT_SUPERVISOR: "a gateway process is down",
    HALT_STALL: "a joint does not follow its valve command (frozen encoder or blocked joint)",
}

MODES = ("HALT", "SLAM_ONLY", "MARKER_ONLY", "FUSED")
MODE_CODE = {name: i for i, name in enumerate(MODES)}
SOURCES = ("kinematic", "slam", "marker", "fused")

CONTROLLERS = ("idle", "hold", "joint_goto")

# The fusion's per-tick state (core.fusion.FusionOutput).  Arrays are indexed by source slot
# (FUSION_SOURCES) and by fused variable (so3: x y z orientation; paper: x y z a b c).
FUSION_SOURCES = ("slam", "marker")
FUSION_MAX_VARIABLES = 6
FUSION_STATES = ("none", "warmup", "single", "fused")
FUSION_STATE_CODE = {name: i for i, name in enumerate(FUSION_STATES)}
ORIENTATION_MODES = ("so3", "paper")
FUSION_VARIABLES = {"so3": ("x", "y", "z", "orientation"), "paper": ("x", "y", "z", "a", "b", "c")}
FUSION = np.dtype(
    [
        ("seq", "u8"),
        ("state", "i4"),
        ("orientation", "i4"),
        ("n_variables", "i4"),
        ("contributing", "u4"),
        ("weights", "f8", (len(FUSION_SOURCES), FUSION_MAX_VARIABLES)),
        ("variances", "f8", (len(FUSION_SOURCES), FUSION_MAX_VARIABLES)),
        ("fused_variance", "f8", (FUSION_MAX_VARIABLES,)),
        ("window", "i4", (FUSION_MAX_VARIABLES,)),
        ("smoothing", "?", (FUSION_MAX_VARIABLES,)),
        ("rejections", "u8", (len(FUSION_SOURCES),)),
    ]
)


def halt_reason_names(mask: int) -> list[str]:
    return [text for bit, text in HALT_REASONS.items() if mask & bit]


def joints_dtype(n: int) -> np.dtype:
    return np.dtype(
        [("t_ns", "i8"), ("positions", "f8", (n,)), ("velocities", "f8", (n,)), ("valid", "?", (n,)), ("count", "u8")]
    )


# A pose of a visual sensor in its own world frame (T_world_sensor), as the driver saw it.
POSE_SAMPLE = np.dtype(
    [
        ("t_ns", "i8"),
        ("position", "f8", (3,)),
        ("quaternion", "f8", (4,)),
        ("valid", "?"),
        ("quality", "f8"),
        ("latency_ns", "i8"),
        ("count", "u8"),
    ]
)


def command_dtype(m: int) -> np.dtype:
    return np.dtype([("t_ns", "i8"), ("valves", "f8", (m,)), ("enabled", "?"), ("mode", "i4")])


def telemetry_dtype(n: int, m: int) -> np.dtype:
    # Poses travel as 4x4 transforms: the core copies them as they are and the io process,
    # which has the time, turns them into quaternions for the messages.
    pose = [("T", "f8", (4, 4)), ("valid", "?"), ("t_ns", "i8")]
    return np.dtype(
        [
            ("t_ns", "i8"),
            ("tick", "u8"),
            ("dt_ns", "i8"),
            ("lateness_ns", "i8"),
            ("compute_ns", "i8"),
            ("overruns", "u8"),
            ("mode", "i4"),
            ("halt_mask", "u4"),
            ("selected", "i4"),
            ("controller", "i4"),
            ("joints_t_ns", "i8"),
            ("joint_positions", "f8", (n,)),
            ("joint_valid", "?", (n,)),
            ("kinematic", pose),
            ("slam", pose),
            ("marker", pose),
            ("fused", pose),
            ("fusion", FUSION),
            ("valves", "f8", (m,)),
            ("valves_enabled", "?"),
            # What the pipeline consumed this tick besides the joints above, so that a recording
            # of the ring replays it exactly (gateway/recording): each visual source's raw sample
            # (T_world_sensor as its mailbox held it), the slow inputs in force, the last
            # controller request applied and the configuration generation running.
            ("joints_count", "u8"),
            ("raw_slam", POSE_SAMPLE),
            ("raw_marker", POSE_SAMPLE),
            ("output_path_ok", "?"),
            ("external_halt", "?"),
            ("request", "u8"),
            ("request_controller", "i4"),
            ("request_target", "f8", (n,)),
            ("config_generation", "u8"),
        ]
    )


CORE_STATUS = np.dtype(
    [
        ("heartbeat", "u8"),
        ("t_ns", "i8"),
        ("mode", "i4"),
        ("halt_mask", "u4"),
        ("ticks", "u8"),
        ("overruns", "u8"),
        ("rate_hz", "f8"),
        ("sched_fifo", "?"),
        ("memory_locked", "?"),
        ("config_generation", "u8"),
        ("pid", "i8"),
        ("stalled_joint", "i4"),  # index + 1 of the joint behind a stall HALT; 0 none
    ]
)
CORE_HIST = np.dtype(
    [
        ("lateness_us", "u8", (LATENCY_HIST_BINS,)),
        ("compute_us", "u8", (LATENCY_HIST_BINS,)),
        ("samples", "u8"),
        ("overruns", "u8"),
    ]
)
PROCESS_STATUS = np.dtype(
    [("heartbeat", "u8"), ("t_ns", "i8"), ("pid", "i8"), ("ready", "?"), ("output_path_ok", "?"), ("valves_safe", "?")]
)
MAX_COUNTERS = 8  # a driver's named counters (Health.counters) carried to the health message
COUNTER = np.dtype([("name", "S24"), ("value", "i8")])
DRIVER_HEALTH = np.dtype(
    [
        ("name", "S32"),
        ("state", "i4"),
        ("last_sample_ns", "i8"),
        ("errors", "u8"),
        ("detail", f"S{DETAIL_BYTES}"),
        ("n_counters", "i4"),
        ("counters", COUNTER, (MAX_COUNTERS,)),
    ]
)
HEALTH_TABLE = np.dtype([("t_ns", "i8"), ("count", "i4"), ("drivers", DRIVER_HEALTH, (MAX_DRIVERS_PER_PROCESS,))])
SUPERVISOR = np.dtype(
    [
        ("t_ns", "i8"),
        ("shutdown", "?"),
        ("halt_mask", "u4"),
        ("core_dead", "?"),
        ("restarts", "u4", (4,)),
        ("alive", "?", (4,)),
        ("pids", "i8", (4,)),
        ("supervisor_pid", "i8"),
    ]
)
PROCESS_NAMES = ("core", "io", "camera", "sim")
CONFIG_BLOB = np.dtype([("generation", "u8"), ("length", "u4"), ("data", "u1", (CONFIG_BLOB_BYTES,))])


# The camera process's marker view (drivers/aruco_markers.py TargetEstimator): the tool
# marker and the OOI markers in the camera frame, and the tool-to-OOI offset.
MAX_OOI_MARKERS = 8
MARKER_POSE = np.dtype(
    [
        ("id", "i4"),
        ("seen", "?"),
        ("valid", "?"),
        ("position", "f8", (3,)),
        ("quaternion", "f8", (4,)),
        ("age_ms", "f8"),
    ]
)
TARGET = np.dtype(
    [
        ("t_ns", "i8"),
        ("valid", "?"),
        ("count", "u8"),
        ("tool", MARKER_POSE),
        ("n_ooi", "i4"),
        ("ooi", MARKER_POSE, (MAX_OOI_MARKERS,)),
        ("offset", "f8", (3,)),
        ("distance_m", "f8"),
    ]
)


# The camera's preview image (``camera/left/jpeg``): one JPEG, written by the eye-in-hand
# driver at its preview rate, published by io.  An image that does not fit is not written.
CAMERA_JPEG_BYTES = 128 * 1024
CAMERA_JPEG = np.dtype(
    [
        ("count", "u8"),
        ("t_ns", "i8"),
        ("width", "u4"),
        ("height", "u4"),
        ("length", "u4"),
        ("data", "u1", (CAMERA_JPEG_BYTES,)),
    ]
)


def control_request_dtype(n: int) -> np.dtype:
    return np.dtype([("request", "u8"), ("controller", "i4"), ("target", "f8", (n,))])


def gateway_layout(n_joints: int, n_valves: int, ring_capacity: int) -> SegmentLayout:
    layout = SegmentLayout()
    layout.add_slot("joints", joints_dtype(n_joints))
    layout.add_slot("slam", POSE_SAMPLE)
    layout.add_slot("marker", POSE_SAMPLE)
    layout.add_slot("command", command_dtype(n_valves))
    layout.add_ring("telemetry", telemetry_dtype(n_joints, n_valves), ring_capacity)
    layout.add_slot("core_status", CORE_STATUS)
    layout.add_slot("core_hist", CORE_HIST)
    for proc in ("io", "camera"):
        layout.add_slot(f"{proc}_status", PROCESS_STATUS)
        layout.add_slot(f"{proc}_health", HEALTH_TABLE)
    layout.add_slot("supervisor", SUPERVISOR)
    layout.add_slot("config_blob", CONFIG_BLOB)
    layout.add_slot("control_request", control_request_dtype(n_joints))
    layout.add_slot("target", TARGET)
    layout.add_slot("camera_jpeg", CAMERA_JPEG)
    return layout


def layout_for(cfg) -> SegmentLayout:
    n = len(cfg.kinematics.joints)
    return gateway_layout(n, n, cfg.loop.telemetry_ring)


# -- the simulation's own segment (owned by the sim process) --------------------------


def sim_truth_dtype(n: int) -> np.dtype:
    pose = [("position", "f8", (3,)), ("quaternion", "f8", (4,))]
    return np.dtype(
        [
            ("t_ns", "i8"),
            ("t_sim_s", "f8"),
            ("q_link", "f8", (n,)),
            ("qd", "f8", (n,)),
            ("tcp", pose),
            ("camera", pose),
            ("marker", pose),
            ("tool", pose),
            ("camera_in_vo", pose),
            ("rb_in_mocap", pose),
            ("valves_enabled", "?"),
        ]
    )


def sim_valves_dtype(m: int) -> np.dtype:
    return np.dtype([("t_ns", "i8"), ("valves", "f8", (m,)), ("enabled", "?")])


SIM_FAULT_FLAGS = (
    "stop_encoders",  # every CAN node stops its PDOs
    "stop_marker",  # no NatNet frames
    "stop_camera",  # no camera frames
    "invalid_marker",  # tracking-invalid NatNet frames
    "invalid_camera",  # black frames
    "reject_valves",  # the Modbus controller answers writes with an exception
    # device faults of the protocol devices (the fault table, issue 17)
    "freeze_encoder",  # the first joint's node keeps sending PDOs with a frozen value
    "encoder_heartbeat_lost",  # the first joint's node stops its heartbeat (PDOs go on)
    "can_garbage",  # the first joint's node sends garbage frames beside its PDOs
    "can_hub_down",  # the socketcand hub and its nodes are gone (restarted when cleared)
    "modbus_gone",  # the Modbus valve controller is gone (restarted when cleared)
    "valve_watchdog",  # the controller stops taking writes: its comms watchdog trips
    "malformed_marker",  # the simulated Motive floods malformed packets
)
SIM_FAULTS = np.dtype([(flag, "?") for flag in SIM_FAULT_FLAGS])


def sim_layout(n_joints: int) -> SegmentLayout:
    layout = SegmentLayout()
    layout.add_slot("truth", sim_truth_dtype(n_joints))
    layout.add_slot("faults", SIM_FAULTS)
    layout.add_slot("valves", sim_valves_dtype(n_joints))
    layout.add_slot("status", PROCESS_STATUS)
    return layout
