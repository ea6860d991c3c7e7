"""JSON messages of the Zenoh contract (docs/architecture.md "Zenoh interface"; README documents them)."""

from __future__ import annotations

from typing import Any

import numpy as np

from core.se3 import quat_from_matrix
from gateway.ipc.records import (
    FUSION_SOURCES,
    FUSION_STATES,
    FUSION_VARIABLES,
    MODES,
    ORIENTATION_MODES,
    halt_reason_names,
)

SOURCE_OF_CODE = {0: None, 1: "slam", 2: "marker", 3: "fused"}


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in a]


def pose_message(field: Any, source: str, loop_t_ns: int, frame: str = "base") -> dict[str, Any]:
    """A telemetry pose (4x4 ``T``, ``valid``, ``t_ns``) as the contract's pose message.

    ``t_ns`` is the acquisition time of the sample behind the pose; ``loop_t_ns`` the time
    of the core tick that produced the message (the clock the per-key rates follow).
    """
    T = np.asarray(field["T"])
    return {
        "t_ns": int(field["t_ns"]),
        "loop_t_ns": int(loop_t_ns),
        "frame": frame,
        "position": _floats(T[:3, 3]),
        "quaternion": _floats(quat_from_matrix(T[:3, :3])),
        "valid": bool(field["valid"]),
        "source": source,
    }


def _contributing(fusion: Any) -> list[str]:
    mask = int(fusion["contributing"])
    return [name for slot, name in enumerate(FUSION_SOURCES) if mask & (1 << slot)]


def _finite_or_none(a: np.ndarray) -> list[float | None]:
    return [float(x) if np.isfinite(x) else None for x in a]


def fused_pose_message(rec: Any) -> dict[str, Any]:
    """``tcp/fused``: the pose message of the fused TCP, plus the fusion ``state`` and the
    sources that took part (``contributing``)."""
    msg = pose_message(rec["fused"], "fused", int(rec["t_ns"]))
    msg["state"] = FUSION_STATES[int(rec["fusion"]["state"])]
    msg["contributing"] = _contributing(rec["fusion"])
    return msg


def fusion_message(rec: Any, sources: tuple[str, ...]) -> dict[str, Any]:
    """``fusion``: weights, variances, window lengths, mode and gate rejections of one tick.

    ``sources``: the fused sources (in preference order).  Per-variable lists follow
    ``variables``; variances are in m² for x, y, z and rad² for the orientation variables,
    ``null`` where a source has no estimate (unavailable).
    """
    f = rec["fusion"]
    orientation = ORIENTATION_MODES[int(f["orientation"])]
    V = int(f["n_variables"])
    slot = {name: FUSION_SOURCES.index(name) for name in sources}
    return {
        "t_ns": int(rec["t_ns"]),
        "loop_t_ns": int(rec["t_ns"]),
        "mode": MODES[int(rec["mode"])],
        "state": FUSION_STATES[int(f["state"])],
        "orientation": orientation,
        "variables": list(FUSION_VARIABLES[orientation][:V]),
        "sources": list(sources),
        "contributing": _contributing(f),
        "weights": {n: _floats(f["weights"][slot[n], :V]) for n in sources},
        "variances": {n: _finite_or_none(f["variances"][slot[n], :V]) for n in sources},
        "fused_variance": _finite_or_none(f["fused_variance"][:V]),
        "window_lengths": [int(x) for x in f["window"][:V]],
        "smoothing": [bool(x) for x in f["smoothing"][:V]],
        "gate_rejections": {n: int(f["rejections"][slot[n]]) for n in sources},
    }


def joints_message(rec: Any, names: tuple[str, ...]) -> dict[str, Any]:
    return {
        "t_ns": int(rec["joints_t_ns"]),
        "loop_t_ns": int(rec["t_ns"]),
        "names": list(names),
        "positions": _floats(rec["joint_positions"]),
        "valid": [bool(v) for v in rec["joint_valid"]],
        "valves": _floats(rec["valves"]),
        "valves_enabled": bool(rec["valves_enabled"]),
    }


def loop_stats(
    lateness_ns: np.ndarray,
    compute_ns: np.ndarray,
    rate_hz: float,
    overruns: int,
    ticks: int,
    sched_fifo: bool,
    memory_locked: bool,
) -> dict[str, Any]:
    def pct(a: np.ndarray, q: float) -> float | None:
        return float(np.percentile(a, q)) / 1e3 if len(a) else None

    return {
        "rate_hz": rate_hz,
        "lateness_us": {
            "p50": pct(lateness_ns, 50),
            "p99": pct(lateness_ns, 99),
            "max": float(lateness_ns.max()) / 1e3 if len(lateness_ns) else None,
        },
        "overruns": int(overruns),
        "compute_us": {"p50": pct(compute_ns, 50), "p99": pct(compute_ns, 99)},
        "ticks": int(ticks),
        "window_ticks": int(len(lateness_ns)),
        "sched_fifo": bool(sched_fifo),
        "memory_locked": bool(memory_locked),
    }


def mode_name(code: int) -> str:
    return MODES[int(code)]


def health_message(
    t_ns: int,
    mode_code: int,
    halt_mask: int,
    drivers: dict[str, dict[str, Any]],
    loop: dict[str, Any],
    processes: dict[str, Any],
    controller: str,
) -> dict[str, Any]:
    return {
        "t_ns": int(t_ns),
        "mode": mode_name(mode_code),
        "halt_reasons": halt_reason_names(int(halt_mask)),
        "controller": controller,
        "drivers": drivers,
        "loop": loop,
        "processes": processes,
    }


def _marker(m: Any) -> dict[str, Any]:
    seen = bool(m["seen"])
    return {
        "id": int(m["id"]),
        "position": _floats(m["position"]) if seen else None,
        "quaternion": _floats(m["quaternion"]) if seen else None,
        "valid": bool(m["valid"]),
        "age_ms": float(m["age_ms"]) if seen and np.isfinite(m["age_ms"]) else None,
    }


def target_message(rec: Any) -> dict[str, Any]:
    """``target``: the tool marker and the OOI markers in the camera frame (P-V), and the
    tool-to-OOI offset (tool marker to the OOI markers' mean pose, in the camera frame;
    null until the tool and every OOI marker have been seen)."""
    n = int(rec["n_ooi"])
    known = bool(np.isfinite(rec["distance_m"]))
    return {
        "t_ns": int(rec["t_ns"]),
        "frame": "cam",
        "valid": bool(rec["valid"]),
        "tool": _marker(rec["tool"]),
        "ooi": [_marker(rec["ooi"][i]) for i in range(n)],
        "offset": {
            "position": _floats(rec["offset"]) if known else None,
            "distance_m": float(rec["distance_m"]) if known else None,
        },
        "count": int(rec["count"]),
    }
