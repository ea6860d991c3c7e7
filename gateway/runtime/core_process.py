"""The core process: the fixed-rate loop and nothing else (docs/architecture.md "Processes" 1).

No asyncio, no other threads, no logging inside the loop, ``gc.freeze()`` after start-up,
preallocated records.  It sleeps to absolute CLOCK_MONOTONIC deadlines; when a tick wakes a
whole period or more late it skips whole periods and counts them (ros2_control), and the
pipeline is handed the measured period through the tick's own time.
"""

from __future__ import annotations

import ctypes
import gc
import json
import os
import signal
import sys
import time
from typing import Any

import numpy as np

from core.pipeline import HALT, ControlRequestError, Pipeline, PipelineInputs, SourceSample
from gateway.config import GatewayConfig, parse_config
from gateway.ipc.mailbox import LocalRecord, SharedSegment
from gateway.ipc.records import (
    CONTROLLERS,
    FUSION_SOURCES,
    FUSION_STATE_CODE,
    LATENCY_HIST_BINS,
    MODE_CODE,
    ORIENTATION_MODES,
    layout_for,
)
from gateway.wiring import pipeline_params

IO_WAIT_S = 60.0  # with recording.enabled, the first tick waits this long at most for io
SLOW_INPUT_EVERY = 8  # supervisor / io status / requests are read every n-th tick
SOURCE_CODE = {"slam": 1, "marker": 2, "fused": 3}
CONTROLLER_CODE = {name: i for i, name in enumerate(CONTROLLERS)}


def _set_timer_slack_ns(ns: int) -> bool:
    # Default timer slack (50 µs) would add that much to every wake-up of a SCHED_OTHER loop.
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_TIMERSLACK = 29
        return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class CoreLoop:
    def __init__(self, cfg: GatewayConfig, segment: SharedSegment) -> None:
        self.cfg = cfg
        self.seg = segment
        self.period_ns = int(round(1e9 / cfg.loop.rate_hz))
        self.pipeline = Pipeline(pipeline_params(cfg))
        self.source_names = tuple(s.name for s in self.pipeline.params.sources)
        self.n = self.pipeline.n
        # Mailboxes, each with a private record that the loop reads into / writes from.
        self.joints_slot = segment.slot("joints")
        self.joints = self.joints_slot.local()
        self.source_slots = {name: segment.slot(name) for name in self.source_names}
        self.source_locals = {name: slot.local() for name, slot in self.source_slots.items()}
        self.command_slot = segment.slot("command")
        self.command = self.command_slot.local()
        self.status_slot = segment.slot("core_status")
        self.status = self.status_slot.local()
        self.supervisor_slot = segment.slot("supervisor")
        self.supervisor = self.supervisor_slot.local()
        self.io_status_slot = segment.slot("io_status")
        self.io_status = self.io_status_slot.local()
        self.request_slot = segment.slot("control_request")
        self.request = self.request_slot.local()
        self.config_slot = segment.slot("config_blob")
        self.config_generation = int(self.config_slot.record["generation"])
        self.last_request = int(self.request_slot.record["request"])
        self.telemetry = segment.ring("telemetry")
        self.tele = LocalRecord(self.telemetry.dtype)
        self._bind_inputs()
        # The histogram lives in shared memory and only this process writes it (counters
        # that only grow need no seqlock; a reader sees each bin's latest value).
        hist = segment.slot("core_hist").record
        self.hist_lateness = hist["lateness_us"]
        self.hist_compute = hist["compute_us"]
        self.ticks = 0
        self.overruns = 0
        self.heartbeat = 0
        self.stop_requested = False
        self.io_heartbeat_seen = (0, 0)
        self.heartbeat_timeout_ns = int(cfg.processes.heartbeat_timeout_ms * 1e6)
        self.rt_report: Any = None  # the RealtimeReport once the loop runs
        self.rejected_generation = 0
        from gateway.runtime.lifeline import ParentWatch

        self.parent = ParentWatch()
        # The slow inputs and the generation live in the telemetry record from tick to tick.
        tf = self.tele.fields
        tf["output_path_ok"][0] = self.inputs.output_path_ok
        tf["config_generation"][0] = self.config_generation
        tf["request"][0] = self.last_request

    def _bind_inputs(self) -> None:
        """Pipeline inputs whose arrays are views on the local records: no copies per tick."""
        j = self.joints
        sources = {}
        for name in self.source_names:
            f = self.source_locals[name]
            sources[name] = SourceSample(position=f["position"], quaternion=f["quaternion"])
        self.inputs = PipelineInputs(0, j["positions"], j["valid"], sources)
        self._src_scalars = [
            (
                self.inputs.sources[n],
                self.source_locals[n]["t_ns"],
                self.source_locals[n]["valid"],
                self.source_locals[n]["quality"],
            )
            for n in self.source_names
        ]
        t = self.tele
        # Each source's raw sample is copied into the telemetry as the mailbox held it (one
        # memcpy each): the recorder's input channels and the replay's inputs (gateway/recording).
        self._raw_copies = []
        fields = t.dtype.fields
        assert fields is not None  # a structured record
        for name in self.source_names:
            offset = fields[f"raw_{name}"][1]
            local = self.source_locals[name]
            self._raw_copies.append((t.bytes[offset : offset + local.dtype.itemsize], local.bytes))
        self._tele_poses = {"kinematic": t.sub("kinematic")} | {n: t.sub(n) for n in self.source_names}
        self._tele_poses_order = [(self._tele_poses[n], n) for n in self.source_names]
        self._tele_fused = t.sub("fused")
        tf = self._tele_fusion = t.sub("fusion")
        fusion = self.pipeline.fusion
        self._fusion_seq = -1
        # (fusion output index, telemetry slot) of each fused source
        self._fusion_slots = [(k, FUSION_SOURCES.index(n)) for k, n in enumerate(self.pipeline.fused_names)]
        for key in ("weights", "fused_variance"):
            tf[key][...] = 0.0
        tf["variances"][...] = np.nan
        if fusion is not None:
            tf["orientation"][0] = ORIENTATION_MODES.index(fusion.params.orientation)
            tf["n_variables"][0] = fusion.V

    # -- inputs -------------------------------------------------------------------------
    def _read_fast_inputs(self) -> None:
        # A torn read keeps last tick's record: its timestamp ages and availability acts on it.
        self.joints_slot.read_local(self.joints)
        self.inputs.joints_t_ns = int(self.joints["t_ns"][0])
        for name in self.source_names:
            self.source_slots[name].read_local(self.source_locals[name])
        for sample, t_ns, valid, quality in self._src_scalars:
            sample.t_ns = int(t_ns[0])
            sample.valid = bool(valid[0])
            sample.quality = float(quality[0])

    def _read_slow_inputs(self, now_ns: int) -> None:
        self.supervisor_slot.read_local(self.supervisor)
        sup = self.supervisor
        self.inputs.external_halt = bool(sup["halt_mask"][0])
        if sup["shutdown"][0] or self.parent.orphaned():
            self.stop_requested = True
        self.io_status_slot.read_local(self.io_status)
        hb = int(self.io_status["heartbeat"][0])
        if hb != self.io_heartbeat_seen[0]:
            self.io_heartbeat_seen = (hb, now_ns)
        io_alive = hb > 0 and now_ns - self.io_heartbeat_seen[1] <= self.heartbeat_timeout_ns
        self.inputs.output_path_ok = bool(self.io_status["output_path_ok"][0]) and io_alive
        tf = self.tele.fields
        tf["output_path_ok"][0] = self.inputs.output_path_ok
        tf["external_halt"][0] = self.inputs.external_halt
        if self.request_slot.read_local(self.request) and int(self.request["request"][0]) != self.last_request:
            self.last_request = int(self.request["request"][0])
            tf["request"][0] = self.last_request
            tf["request_controller"][0] = self.request["controller"][0]
            tf["request_target"][:] = self.request["target"]
            try:
                self.pipeline.request_controller(
                    CONTROLLERS[int(self.request["controller"][0])], self.request["target"].copy()
                )
            except (ControlRequestError, IndexError):
                pass  # the io process validated it already; a bad one is dropped, never applied
        pending = int(self.config_slot.record["generation"])
        if self.config_slot.sequence != 0 and pending not in (self.config_generation, self.rejected_generation):
            self._reload_config()

    def _reload_config(self) -> None:
        # Takes a few ms: this tick is late and the skipped periods are counted as overruns.
        blob = np.zeros(1, self.config_slot.dtype)
        if not self.config_slot.try_read(blob):
            return  # io is writing it: next slow tick
        generation = int(blob[0]["generation"])
        try:
            data = json.loads(bytes(blob[0]["data"][: int(blob[0]["length"])]).decode())
            cfg = parse_config(data, "<reload>")
            pipeline = Pipeline(pipeline_params(cfg))
            pipeline.continue_from(self.pipeline)  # a transition: smoothed, not a jump
        except (ValueError, UnicodeDecodeError):
            # io validated this config before handing it over; if it still does not build,
            # the running one stays (the generation is not acknowledged in core_status).
            self.rejected_generation = generation
            return
        self.config_generation = generation
        self.cfg = cfg
        self.pipeline = pipeline
        self._bind_inputs()
        tf = self.tele.fields
        tf["config_generation"][0] = generation
        # the new inputs start from their defaults until the next slow tick: recorded as such
        tf["output_path_ok"][0] = self.inputs.output_path_ok
        tf["external_halt"][0] = self.inputs.external_halt

    # -- outputs ------------------------------------------------------------------------
    def _write_outputs(self, out, lateness_ns: int, compute_ns: int) -> None:
        c = self.command.fields
        c["t_ns"][0] = out.t_ns
        c["valves"][:] = out.valves
        c["enabled"][0] = out.valves_enabled
        c["mode"][0] = MODE_CODE[out.mode]
        self.command_slot.write_local(self.command)

        t = self.tele.fields
        t["t_ns"][0] = out.t_ns
        t["tick"][0] = self.ticks
        t["dt_ns"][0] = out.dt_ns
        t["lateness_ns"][0] = lateness_ns
        t["compute_ns"][0] = compute_ns
        t["overruns"][0] = self.overruns
        t["mode"][0] = MODE_CODE[out.mode]
        t["halt_mask"][0] = out.halt_mask
        t["selected"][0] = SOURCE_CODE.get(out.selected, 0)
        t["controller"][0] = CONTROLLER_CODE[out.controller]
        t["joints_t_ns"][0] = self.inputs.joints_t_ns
        t["valves"][:] = out.valves
        t["valves_enabled"][0] = out.valves_enabled
        kin, tk = out.kinematic, self._tele_poses["kinematic"]
        tk["T"][:] = kin.T_base_tcp
        tk["valid"][0] = kin.available
        tk["t_ns"][0] = kin.t_ns
        for tp, name in self._tele_poses_order:
            est = out.sources[name]
            tp["T"][:] = est.T_base_tcp
            tp["valid"][0] = est.available
            tp["t_ns"][0] = est.t_ns
        fu, tp = out.fused, self._tele_fused
        tp["T"][:] = fu.T_base_tcp
        tp["valid"][0] = fu.available
        tp["t_ns"][0] = fu.t_ns
        fo = out.fusion
        if fo is not None and fo.seq != self._fusion_seq:
            self._write_fusion(fo)
        t["joint_positions"][:] = self.inputs.joint_positions
        t["joint_valid"][:] = self.inputs.joint_valid
        t["joints_count"][0] = self.joints["count"][0]
        for dst, src in self._raw_copies:
            dst[:] = src
        self.telemetry.push_local(self.tele)

    def _write_fusion(self, fo) -> None:
        """The fusion's weights, variances, windows (only on ticks where they changed)."""
        self._fusion_seq = fo.seq
        tf = self._tele_fusion
        V = len(fo.variables)
        tf["seq"][0] = fo.seq
        tf["state"][0] = FUSION_STATE_CODE[fo.state]
        mask = 0
        for k in fo.contributing:
            mask |= 1 << self._fusion_slots[k][1]
        tf["contributing"][0] = mask
        w, var, rej = tf["weights"], tf["variances"], tf["rejections"]
        for k, slot in self._fusion_slots:
            w[slot, :V] = fo.weights[k]
            var[slot, :V] = fo.variances[k]
            rej[slot] = fo.rejections[k]
        tf["fused_variance"][:V] = fo.fused_variance
        tf["window"][:V] = fo.window
        tf["smoothing"][:V] = fo.smoothing

    def _write_status(self, now_ns: int, mode: str, halt_mask: int) -> None:
        st = self.status.fields
        st["heartbeat"][0] = self.heartbeat
        st["t_ns"][0] = now_ns
        st["mode"][0] = MODE_CODE[mode]
        st["halt_mask"][0] = halt_mask
        st["ticks"][0] = self.ticks
        st["overruns"][0] = self.overruns
        st["config_generation"][0] = self.config_generation
        st["stalled_joint"][0] = self.pipeline.outputs.stalled_joint + 1
        self.status_slot.write_local(self.status)

    def write_safe_command(self) -> None:
        c = self.command.fields
        c["t_ns"][0] = time.monotonic_ns()
        c["valves"][:] = 0.0
        c["enabled"][0] = False
        c["mode"][0] = MODE_CODE[HALT]
        self.command_slot.write_local(self.command)

    def tick(self, wake_ns: int, lateness_ns: int) -> None:
        """One period's work: inputs, pipeline, outputs (also used by benchmarks)."""
        self._read_fast_inputs()
        if self.ticks % SLOW_INPUT_EVERY == 0:
            self._read_slow_inputs(wake_ns)
        out = self.pipeline.step(self.inputs, wake_ns)
        compute = time.monotonic_ns() - wake_ns
        self._write_outputs(out, lateness_ns, compute)
        self.ticks += 1
        if self.ticks % SLOW_INPUT_EVERY == 0:
            self.heartbeat += 1
            self._write_status(wake_ns, out.mode, out.halt_mask)
        hist_last = LATENCY_HIST_BINS - 1
        self.hist_lateness[min(max(lateness_ns, 0) // 1000, hist_last)] += 1
        self.hist_compute[min(compute // 1000, hist_last)] += 1

    # -- the loop -----------------------------------------------------------------------
    def wait_for_io(self, timeout_s: float) -> bool:
        """Before the first tick, wait until the io process has started its recorder (with
        ``recording.enabled``; io then writes its pid into its status slot): the recording then
        holds the ring from tick 0, starts with the pipeline and replays exactly.  The core's
        heartbeat goes on meanwhile; a shutdown ends the wait."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.io_status_slot.read_local(self.io_status)
            if int(self.io_status["pid"][0]) > 0:
                return True
            self.supervisor_slot.read_local(self.supervisor)
            if self.supervisor["shutdown"][0] or self.stop_requested:
                return False
            self.heartbeat += 1
            self._write_status(time.monotonic_ns(), HALT, 0)
            time.sleep(0.01)
        return False

    def run(self, max_ticks: int | None = None) -> None:
        period = self.period_ns
        monotonic_ns = time.monotonic_ns
        sleep = time.sleep
        tick = self.tick
        deadline = monotonic_ns() + period
        while not self.stop_requested:
            remaining = deadline - monotonic_ns()
            if remaining > 0:
                sleep(remaining * 1e-9)
            wake = monotonic_ns()
            lateness = wake - deadline
            if lateness >= period:
                skipped = lateness // period  # ros2_control: skip whole periods, count them
                self.overruns += skipped
                deadline += skipped * period
            tick(wake, lateness)
            deadline += period
            if max_ticks is not None and self.ticks >= max_ticks:
                break
        self.write_safe_command()
        self._write_status(monotonic_ns(), HALT, 0)


def core_main(config_json: str, segment_name: str) -> None:
    """Entry point of the spawned core process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor orchestrates shutdown
    from gateway.runtime.lifeline import die_with_parent

    # SIGTERM: the loop writes its zero command and returns (the handler is set below;
    # until then the default action ends the process, which zeroes nothing but commands nothing)
    die_with_parent(signal.SIGTERM)
    cfg = parse_config(json.loads(config_json), "<core>")
    segment = SharedSegment(layout_for(cfg), segment_name)
    loop = CoreLoop(cfg, segment)
    signal.signal(signal.SIGTERM, lambda *_: setattr(loop, "stop_requested", True))
    from gateway.runtime.realtime import apply_realtime

    report = apply_realtime(cfg.loop.sched_fifo_priority, cfg.loop.lock_memory, cfg.loop.cpu_affinity)
    loop.rt_report = report
    _set_timer_slack_ns(1)
    for msg in report.messages:  # said once, at start-up, never from inside the loop
        print(f"hdlr-gateway core: {msg}", file=sys.stderr, flush=True)
    st = loop.status.fields
    st["pid"][0] = os.getpid()
    st["rate_hz"][0] = cfg.loop.rate_hz
    st["sched_fifo"][0] = report.sched_fifo
    st["memory_locked"][0] = report.memory_locked
    loop.status_slot.write_local(loop.status)
    if cfg.recording.enabled and not loop.wait_for_io(IO_WAIT_S):
        print(
            f"hdlr-gateway core: io did not start within {IO_WAIT_S:.0f} s; the recording misses the first ticks",
            file=sys.stderr,
            flush=True,
        )
    gc.collect()
    gc.freeze()
    gc.disable()  # the loop allocates no reference cycles; a collection would be a latency spike
    try:
        loop.run()
    finally:
        segment.close()
