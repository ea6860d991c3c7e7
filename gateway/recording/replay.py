"""Deterministic replay: the same ``core.pipeline.Pipeline`` on a recording's inputs.

The core writes into each telemetry record what its pipeline consumed on that tick (the
joints sample, each source's raw sample, the slow inputs, the last controller request and
the configuration generation); the recorder keeps every tick (``/telemetry``) and each new
input once (``/inputs/*``, stamped with the first tick that consumed it).  Replay rebuilds
the inputs tick by tick, applies requests and configuration changes where the core applied
them, and steps the pipeline at the recorded tick times.  With the recorded configuration
the outputs equal the live ones (the comparison is part of the result); with another one
(other fusion parameters, other extrinsics) they are the what-if answer.

Exact equality needs the recording to hold the pipeline's start: the core's tick 0 (a
recording enabled in the configuration), or a configuration change (the core builds a new
pipeline then).  A recording started later begins with a fresh pipeline whose fusion has no
history; ``exact_from_tick`` says from where the comparison is meaningful.  A gap in the
ticks (records the ring or the recorder dropped) ends the exact span.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.pipeline import ControlRequestError, Pipeline, PipelineInputs, PipelineOutputs
from gateway.config import GatewayConfig, parse_config
from gateway.ipc.records import (
    CONTROLLERS,
    FUSION_SOURCES,
    FUSION_STATE_CODE,
    MODE_CODE,
    ORIENTATION_MODES,
    telemetry_dtype,
)
from gateway.recording.channels import POSE_SOURCES, telemetry_message
from gateway.recording.reader import Recording
from gateway.wiring import pipeline_params

SOURCE_CODE = {"slam": 1, "marker": 2, "fused": 3}
COMPARED = ("mode", "halt_mask", "selected", "controller", "valves_enabled")


def _f(x: float | None) -> float:
    return math.nan if x is None else float(x)


@dataclass
class ReplayResult:
    ticks: int = 0
    first_tick: int = -1
    last_tick: int = -1
    gaps: list[tuple[int, int]] = field(default_factory=list)  # (after tick, next tick)
    exact_from_tick: int | None = None
    exact_until_tick: int | None = None
    compared_ticks: int = 0
    max_abs_diff: dict[str, float] = field(default_factory=dict)  # per pose source, over T
    max_valve_diff: float = 0.0
    mismatches: dict[str, int] = field(default_factory=dict)  # validity / mode / ... disagreements
    first_mismatch: dict[str, Any] | None = None
    config_changes: list[int] = field(default_factory=list)
    what_if: bool = False
    telemetry: list[dict[str, Any]] = field(default_factory=list)  # the replayed /telemetry messages

    @property
    def equal(self) -> bool:
        return (
            self.compared_ticks > 0
            and not self.mismatches
            and all(v <= 1e-9 for v in self.max_abs_diff.values())
            and self.max_valve_diff <= 1e-9
        )

    def summary(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "first_tick": self.first_tick,
            "last_tick": self.last_tick,
            "gaps": self.gaps[:20],
            "n_gaps": len(self.gaps),
            "exact_from_tick": self.exact_from_tick,
            "exact_until_tick": self.exact_until_tick,
            "compared_ticks": self.compared_ticks,
            "max_abs_diff": self.max_abs_diff,
            "max_valve_diff": self.max_valve_diff,
            "mismatches": self.mismatches,
            "first_mismatch": self.first_mismatch,
            "config_changes": self.config_changes,
            "what_if": self.what_if,
            "equal": None if self.what_if else self.equal,
        }


class TelemetryFiller:
    """Pipeline outputs into a telemetry record, as the core writes them."""

    def __init__(self, n: int, fused_names: tuple[str, ...]) -> None:
        self.rec = np.zeros(1, telemetry_dtype(n, n))
        self.fused_names = fused_names
        self._fusion_seq = -1
        self.rec["fusion"]["variances"] = np.nan

    def set_fusion_static(self, pipeline: Pipeline) -> None:
        self.fused_names = pipeline.fused_names
        self._fusion_seq = -1
        if pipeline.fusion is not None:
            self.rec["fusion"]["orientation"] = ORIENTATION_MODES.index(pipeline.fusion.params.orientation)
            self.rec["fusion"]["n_variables"] = pipeline.fusion.V

    def fill(self, out: PipelineOutputs, inputs: PipelineInputs, msg: dict[str, Any]) -> np.void:
        r = self.rec[0]
        r["t_ns"], r["tick"], r["dt_ns"] = out.t_ns, msg["tick"], out.dt_ns
        r["lateness_ns"], r["compute_ns"], r["overruns"] = msg["lateness_ns"], msg["compute_ns"], msg["overruns"]
        r["mode"], r["halt_mask"] = MODE_CODE[out.mode], out.halt_mask
        r["selected"] = SOURCE_CODE.get(out.selected, 0)  # type: ignore[arg-type]
        r["controller"] = CONTROLLERS.index(out.controller)
        r["joints_t_ns"] = inputs.joints_t_ns
        r["joint_positions"], r["joint_valid"] = inputs.joint_positions, inputs.joint_valid
        r["valves"], r["valves_enabled"] = out.valves, out.valves_enabled
        for name in ("output_path_ok", "external_halt", "request", "config_generation", "joints_count"):
            r[name] = msg[name]
        r["request_controller"] = CONTROLLERS.index(msg["request_controller"])
        r["request_target"] = msg["request_target"]
        poses = {"kinematic": out.kinematic, "fused": out.fused, **out.sources}
        for name in POSE_SOURCES:
            est = poses.get(name)
            if est is not None:
                r[name]["T"], r[name]["valid"], r[name]["t_ns"] = est.T_base_tcp, est.available, est.t_ns
        fo = out.fusion
        if fo is not None and fo.seq != self._fusion_seq:
            self._fusion_seq = fo.seq
            tf = r["fusion"]
            V = len(fo.variables)
            tf["seq"], tf["state"] = fo.seq, FUSION_STATE_CODE[fo.state]
            mask = 0
            for k in fo.contributing:
                mask |= 1 << FUSION_SOURCES.index(self.fused_names[k])
            tf["contributing"] = mask
            for k, name in enumerate(self.fused_names):
                slot = FUSION_SOURCES.index(name)
                tf["weights"][slot, :V] = fo.weights[k]
                tf["variances"][slot, :V] = fo.variances[k]
                tf["rejections"][slot] = fo.rejections[k]
            tf["fused_variance"][:V] = fo.fused_variance
            tf["window"][:V] = fo.window
            tf["smoothing"][:V] = fo.smoothing
        return r


def _apply(inputs: PipelineInputs, stream: str, m: dict[str, Any]) -> None:
    """One recorded input into the pipeline's inputs, as the core's mailbox read does."""
    if stream == "joints":
        inputs.joints_t_ns = int(m["t_ns"])
        inputs.joint_positions[:] = [_f(x) for x in m["positions"]]
        inputs.joint_valid[:] = m["valid"]
    else:
        sample = inputs.sources[stream]
        sample.t_ns = int(m["t_ns"])
        sample.position[:] = [_f(x) for x in m["position"]]
        sample.quaternion[:] = [_f(x) for x in m["quaternion"]]
        sample.valid = bool(m["valid"])
        sample.quality = _f(m["quality"])


def _config(rec: Recording, generation: int, override: GatewayConfig | None) -> GatewayConfig:
    if override is not None:
        return override
    return parse_config(rec.config(generation), "<recording>")


def replay(
    rec: Recording,
    override: GatewayConfig | None = None,
    speed: float | None = None,
    on_tick: Callable[[np.void, dict[str, Any]], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    keep_telemetry: bool = False,
) -> ReplayResult:
    """Replay ``rec``.  ``speed``: None as fast as possible, else recorded time / speed.
    ``on_tick(record, recorded_message)`` is called with each replayed telemetry record."""
    tele = rec.topic("/telemetry")
    if not tele:
        raise ValueError("the recording has no /telemetry channel: it cannot be replayed")
    res = ReplayResult(what_if=override is not None)
    generation = int(tele[0]["config_generation"])
    cfg = _config(rec, generation, override)
    pipeline = Pipeline(pipeline_params(cfg))
    inputs = PipelineInputs.empty(pipeline.params)
    filler = TelemetryFiller(pipeline.n, pipeline.fused_names)
    filler.set_fusion_static(pipeline)
    streams = {"joints": rec.topic("/inputs/joints")}
    for s in inputs.sources:
        streams[s] = rec.topic(f"/inputs/{s}")
    cursor = {k: 0 for k in streams}
    latest: dict[str, dict[str, Any] | None] = {k: None for k in streams}
    restore = False
    last_request = int(tele[0]["request"])
    res.first_tick = int(tele[0]["tick"])
    res.exact_from_tick = res.first_tick if res.first_tick == 0 else None
    prev_tick: int | None = None
    start_wall = time.monotonic()
    t0 = int(tele[0]["t_ns"])
    n = len(tele)
    for i, msg in enumerate(tele):
        tick = int(msg["tick"])
        if prev_tick is not None and tick != prev_tick + 1:
            res.gaps.append((prev_tick, tick))
            if res.exact_from_tick is not None and res.exact_until_tick is None:
                res.exact_until_tick = prev_tick
        prev_tick = tick
        for k, items in streams.items():
            c = cursor[k]
            while c < len(items) and items[c]["tick"] <= tick:
                latest[k] = items[c]
                _apply(inputs, k, items[c])
                c += 1
            last = latest[k]
            if c == cursor[k] and restore and last is not None:
                _apply(inputs, k, last)  # the tick after a reload reads every mailbox again
            cursor[k] = c
        restore = False
        if int(msg["request"]) != last_request:
            last_request = int(msg["request"])
            try:
                pipeline.request_controller(msg["request_controller"], np.asarray(msg["request_target"], float))
            except ControlRequestError:
                pass  # refused live too
        if int(msg["config_generation"]) != generation:
            generation = int(msg["config_generation"])
            cfg = _config(rec, generation, override)
            pipeline = Pipeline(pipeline_params(cfg))
            filler.set_fusion_static(pipeline)
            # The core rebinds fresh inputs on a reload: on that tick the pipeline sees no sample
            # times and no valid source (the values stay: they are views on the mailbox copies).
            inputs.joints_t_ns = 0
            for sample in inputs.sources.values():
                sample.t_ns, sample.valid, sample.quality = 0, False, 0.0
            restore = True
            res.config_changes.append(tick)
            if res.exact_from_tick is None and not res.gaps:
                res.exact_from_tick = tick  # a fresh pipeline, live and here
        inputs.output_path_ok = bool(msg["output_path_ok"])
        inputs.external_halt = bool(msg["external_halt"])
        if speed is not None:
            ahead = (int(msg["t_ns"]) - t0) / 1e9 / speed - (time.monotonic() - start_wall)
            if ahead > 0:
                time.sleep(ahead)
        out = pipeline.step(inputs, int(msg["t_ns"]))
        r = filler.fill(out, inputs, msg)
        res.ticks += 1
        if on_tick is not None:
            on_tick(r, msg)
        if keep_telemetry or not res.what_if:
            mine = telemetry_message(r, filler.fused_names)
            if keep_telemetry:
                res.telemetry.append(mine)
            if not res.what_if and res.exact_from_tick is not None and tick >= res.exact_from_tick:
                if res.exact_until_tick is None or tick <= res.exact_until_tick:
                    _compare(res, msg, mine)
        if progress is not None and i % 1000 == 0:
            progress(i, n)
    res.last_tick = prev_tick if prev_tick is not None else -1
    if res.exact_from_tick is not None and res.exact_until_tick is None:
        res.exact_until_tick = res.last_tick
    return res


def _compare(res: ReplayResult, live: dict[str, Any], mine: dict[str, Any]) -> None:
    res.compared_ticks += 1
    for name in POSE_SOURCES:
        a, b = live[name], mine[name]
        d = max(abs(x - y) for x, y in zip(a["T"], b["T"]))
        res.max_abs_diff[name] = max(d, res.max_abs_diff.get(name, 0.0))
        if a["valid"] != b["valid"]:
            _mismatch(res, f"{name}.valid", live, mine)
    vd = max((abs(x - y) for x, y in zip(live["valves"], mine["valves"])), default=0.0)
    res.max_valve_diff = max(res.max_valve_diff, vd)
    for key in COMPARED:
        if live[key] != mine[key]:
            _mismatch(res, key, live, mine)


def _mismatch(res: ReplayResult, what: str, live: dict[str, Any], mine: dict[str, Any]) -> None:
    res.mismatches[what] = res.mismatches.get(what, 0) + 1
    if res.first_mismatch is None:
        key = what.split(".")[0]
        res.first_mismatch = {"tick": live["tick"], "what": what, "live": live.get(key), "replay": mine.get(key)}
