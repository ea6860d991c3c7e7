"""Export of a recording: TUM trajectories (readable by evo) and CSV tables (for pandas).

TUM lines are ``t x y z qx qy qz qw`` (seconds; the quaternion scalar last, as TUM orders
it): one file per TCP source in ``base`` (``tcp_<source>.tum``, at the tick's time, valid
ticks only), the raw sensor poses in their own world frames (``sensor_<source>.tum``, at
the sample's acquisition time, each sample once) and, from a simulation, the true TCP
(``truth_tcp.tum``).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from core.se3 import quat_from_matrix
from gateway.recording.channels import POSE_SOURCES, schema_of
from gateway.recording.reader import Recording


def _tum_line(t_ns: int, p: Iterable[float], q_wxyz: Iterable[float]) -> str:
    x, y, z = p
    w, qx, qy, qz = q_wxyz
    return f"{t_ns / 1e9:.9f} {x!r} {y!r} {z!r} {qx!r} {qy!r} {qz!r} {w!r}\n"


def tcp_poses(rec: Recording, source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, positions (k,3), quaternions w-x-y-z (k,4)) of a TCP source's valid ticks."""
    ts, ps, qs = [], [], []
    for m in rec.topic("/telemetry"):
        p = m[source]
        if not p["valid"]:
            continue
        T = np.asarray(p["T"], float).reshape(4, 4)
        ts.append(m["t_ns"])
        ps.append(T[:3, 3])
        qs.append(quat_from_matrix(T[:3, :3]))
    if not ts:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4))
    return np.asarray(ts, np.int64), np.asarray(ps), np.asarray(qs)


def truth_poses(rec: Recording, what: str = "tcp") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ts, ps, qs = [], [], []
    for m in rec.topic(f"/sim/truth/{what}"):
        if m.get("position") is None or m.get("quaternion") is None:
            continue
        ts.append(int(m["t_ns"]))
        ps.append(m["position"])
        qs.append(m["quaternion"])
    if not ts:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4))
    return np.asarray(ts, np.int64), np.asarray(ps, float), np.asarray(qs, float)


def write_tum(path: Path, t_ns: np.ndarray, p: np.ndarray, q: np.ndarray) -> int:
    with open(path, "w") as f:
        for t, pp, qq in zip(t_ns.tolist(), p.tolist(), q.tolist()):
            f.write(_tum_line(t, pp, qq))
    return len(t_ns)


def export_tum(rec: Recording, out: Path) -> dict[str, int]:
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for source in POSE_SOURCES:
        t, p, q = tcp_poses(rec, source)
        if len(t):
            written[f"tcp_{source}.tum"] = write_tum(out / f"tcp_{source}.tum", t, p, q)
    for source in ("slam", "marker"):
        lines = []
        for m in rec.topic(f"/inputs/{source}"):
            vals = [*m["position"], *m["quaternion"]]
            if m["valid"] and all(v is not None and math.isfinite(v) for v in vals) and m["t_ns"] > 0:
                lines.append(_tum_line(m["t_ns"], m["position"], m["quaternion"]))
        if lines:
            (out / f"sensor_{source}.tum").write_text("".join(lines))
            written[f"sensor_{source}.tum"] = len(lines)
    t, p, q = truth_poses(rec)
    if len(t):
        written["truth_tcp.tum"] = write_tum(out / "truth_tcp.tum", t, p, q)
    return written


def _pose_columns(prefix: str) -> list[str]:
    return [f"{prefix}_{c}" for c in ("valid", "x", "y", "z", "qw", "qx", "qy", "qz")]


def export_csv(rec: Recording, out: Path) -> dict[str, int]:
    out.mkdir(parents=True, exist_ok=True)
    tele = rec.topic("/telemetry")
    names = rec.joint_names or [f"j{i}" for i in range(len(tele[0]["joint_positions"]) if tele else 0)]
    head = ["tick", "t_ns", "dt_ns", "lateness_ns", "compute_ns", "overruns", "mode", "halt_mask", "selected"]
    head += ["controller", "joints_t_ns", *[f"q_{n}" for n in names], *[f"valid_{n}" for n in names]]
    head += [f"valve_{n}" for n in names] + ["valves_enabled", "output_path_ok", "external_halt", "config_generation"]
    for s in POSE_SOURCES:
        head += _pose_columns(s)
    with open(out / "telemetry.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for m in tele:
            row: list[Any] = [m[k] for k in head[:11]]
            row += m["joint_positions"] + [int(v) for v in m["joint_valid"]] + m["valves"]
            row += [int(m["valves_enabled"]), int(m["output_path_ok"]), int(m["external_halt"]), m["config_generation"]]
            for s in POSE_SOURCES:
                T = np.asarray(m[s]["T"], float).reshape(4, 4)
                row += [int(m[s]["valid"]), *T[:3, 3].tolist(), *quat_from_matrix(T[:3, :3]).tolist()]
            w.writerow(row)
    written = {"telemetry.csv": len(tele)}
    if tele and tele[0]["fusion"]["n_variables"]:
        fu0 = tele[0]["fusion"]
        sources, variables = list(fu0["weights"]), fu0["variables"]
        head = ["tick", "t_ns", "seq", "state", "contributing"]
        for kind in ("weight", "variance"):
            head += [f"{kind}_{s}_{v}" for s in sources for v in variables]
        head += [f"fused_variance_{v}" for v in variables] + [f"window_{v}" for v in variables]
        head += [f"smoothing_{v}" for v in variables] + [f"rejections_{s}" for s in sources]
        with open(out / "fusion.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(head)
            last = None
            rows = 0
            for m in tele:
                fu = m["fusion"]
                if fu["seq"] == last:
                    continue  # one row per fusion update
                last = fu["seq"]
                row = [m["tick"], m["t_ns"], fu["seq"], fu["state"], "+".join(fu["contributing"])]
                row += [x for s in sources for x in fu["weights"][s]]
                row += ["" if x is None else x for s in sources for x in fu["variances"][s]]
                row += ["" if x is None else x for x in fu["fused_variance"]] + fu["window"]
                row += [int(x) for x in fu["smoothing"]] + [fu["rejections"][s] for s in sources]
                w.writerow(row)
                rows += 1
        written["fusion.csv"] = rows
    return written


def write_replay(out: Path, rec: Recording, res: Any) -> None:
    """``replay --out``: the comparison (replay.json) and the replayed telemetry as a
    recording of its own (replay.mcap: same channels and metadata, so export and report
    read it like any recording)."""
    from mcap.writer import CompressionType, Writer

    out.mkdir(parents=True, exist_ok=True)
    (out / "replay.json").write_text(json.dumps(res.summary(), indent=1))
    with open(out / "replay.mcap", "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="hdlr", library="hdlr-gateway replay")
        for name, meta in rec.metadata.items():
            w.add_metadata(name, meta)
        ids: dict[str, int] = {}

        def channel(topic: str) -> int:
            if topic not in ids:
                schema = schema_of(topic)
                sid = w.register_schema(schema.get("title", "hdlr.Message"), "jsonschema", json.dumps(schema).encode())
                ids[topic] = w.register_channel(topic, "json", sid)
            return ids[topic]

        for topic in ("/config", "/inputs/joints", "/inputs/slam", "/inputs/marker"):
            for t, m in rec.messages.get(topic, []):
                w.add_message(channel(topic), log_time=t, data=json.dumps(m).encode(), publish_time=t)
        for m in res.telemetry:
            t = m["t_ns"]
            w.add_message(channel("/telemetry"), log_time=t, data=json.dumps(m).encode(), publish_time=t)
        w.finish()
