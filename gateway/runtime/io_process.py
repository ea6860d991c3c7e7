"""The io process (docs/architecture.md "Processes" 2): drivers, the Zenoh bus, commands.

asyncio throughout.  It drains the core's telemetry ring, publishes each key at its own
rate, publishes ``health``, answers the ``cmd/`` queryables, and owns the valve sink: when
the supervisor reports the core dead, or on shutdown, the valves go to their safe state
before anything else happens.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import stat
import time
from typing import Any

import numpy as np

from core.pipeline import ControlRequestError, Pipeline
from drivers.base import ValveSink, cancel_and_wait
from gateway.bus.commands import (
    CalibrationStartPayload,
    CalibrationStopPayload,
    CommandError,
    CommandTable,
    GotoPayload,
    ModePayload,
    NoPayload,
    RecordingStartPayload,
    ReloadPayload,
)
from gateway.bus.messages import (
    SOURCE_OF_CODE,
    fused_pose_message,
    fusion_message,
    health_message,
    joints_message,
    loop_stats,
    mode_name,
    pose_message,
    target_message,
)
from gateway.bus.session import RateGate, ZenohBus
from gateway.calibration.service import CalibrationService
from gateway.config import ConfigError, GatewayConfig, load_config_text, parse_config
from gateway.ipc.links import SimLink
from gateway.ipc.mailbox import SharedSegment
from gateway.ipc.records import CONFIG_BLOB_BYTES, CONTROLLERS, PROCESS_NAMES, layout_for
from gateway.recording.channels import compressed_image
from gateway.recording.recorder import Recorder, RecordingPathError
from gateway.runtime.driver_host import DriverHost, make_driver, read_health_table
from gateway.runtime.lifeline import ParentWatch, die_with_parent
from gateway.runtime.mode_log import ModeLog
from gateway.runtime.positioning_service import PositioningService
from gateway.wiring import pipeline_params, restart_only_changes

log = logging.getLogger("hdlr.io")

POSE_KEYS = {"tcp/kinematic": "kinematic", "tcp/slam": "slam", "tcp/marker": "marker"}
STATS_WINDOW = 2000  # ticks of lateness/compute kept for the health percentiles


def read_config_file_checked(path: str, allowed_dirs: list[str], max_bytes: int) -> tuple[str, str]:
    """(resolved path, text) of a config file a command names, or a ``CommandError``.

    Only a regular file (not a FIFO, a device or a directory) under one of ``allowed_dirs``
    after resolving symbolic links, named ``*.yaml``/``*.yml``, of at most ``max_bytes``,
    UTF-8.  Opened non-blocking, so a FIFO cannot stall the reader before it is refused;
    the refusal never says what a file outside the directories contains.
    """
    real = os.path.realpath(path)
    if not any(os.path.commonpath([real, d]) == d for d in allowed_dirs):
        raise CommandError(
            f"refused: {path} is outside the directories a reload may read "
            f"({', '.join(allowed_dirs) or 'none: the gateway runs on the bundled default'}; "
            "commands.reload_dirs adds more)"
        )
    if not real.endswith((".yaml", ".yml")):
        raise CommandError(f"refused: {path} is not a .yaml/.yml file")
    try:
        fd = os.open(real, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        raise CommandError(f"refused: cannot open {path}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CommandError(f"refused: {path} is not a regular file")
        if st.st_size > max_bytes:
            raise CommandError(
                f"refused: {path} has {st.st_size} bytes, more than commands.max_config_bytes = {max_bytes}"
            )
        data = os.read(fd, max_bytes + 1)
        if len(data) > max_bytes:
            raise CommandError(f"refused: {path} grew beyond commands.max_config_bytes = {max_bytes}")
    finally:
        os.close(fd)
    try:
        return real, data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CommandError(f"config refused: {path} is not UTF-8 text (byte {exc.start})") from None


def io_driver_names(cfg: GatewayConfig) -> list[str]:
    names = ["valves", "encoders"]
    names += [n for n in cfg.sources if not (n == "slam" and cfg.processes.camera_process)]
    return names


class IoService:
    def __init__(self, cfg: GatewayConfig, config_path: str | None, segment_name: str) -> None:
        self.cfg = cfg
        self.config_path = config_path
        self.segment = SharedSegment(layout_for(cfg), segment_name)
        self.sim = SimLink(cfg.sim.shm_name, len(cfg.kinematics.joints)) if cfg.sim is not None else None
        blocks = cfg.driver_blocks()
        self.supervisor_slot = self.segment.slot("supervisor")
        drivers = {
            name: make_driver(name, blocks[name], cfg, self.segment, self.sim, core_lost=self._core_dead)
            for name in io_driver_names(cfg)
        }
        valves = drivers["valves"]
        if not isinstance(valves, ValveSink):  # the config loader refuses this; never drive anything else
            raise TypeError(f"valves.driver {type(valves).__name__} is not a ValveSink")
        self.valves: ValveSink = valves
        self.host = DriverHost(drivers, self.segment.slot("io_health"))
        self.bus = ZenohBus(cfg.zenoh, cfg.key_root)
        self.telemetry = self.segment.ring("telemetry")
        self.status_slot = self.segment.slot("io_status")
        self.core_status_slot = self.segment.slot("core_status")
        self.request_slot = self.segment.slot("control_request")
        self.config_slot = self.segment.slot("config_blob")
        self.target_slot = self.segment.slot("target")
        self._target = np.zeros(1, self.target_slot.dtype)
        self._target_count = 0
        self.heartbeat = 0
        self.gates = self._make_gates(cfg)
        self.lateness = np.zeros(STATS_WINDOW, np.int64)
        self.compute = np.zeros(STATS_WINDOW, np.int64)
        self.stats_filled = 0
        self.stats_pos = 0
        self.last_rec: np.ndarray | None = None
        self.stop_event = asyncio.Event()
        self.parent = ParentWatch()
        self.config_generation = 0
        self.request_counter = 0
        self.goto_target: np.ndarray | None = None  # the joint target of the running joint_goto
        self._commands: tuple[str, ...] = ()
        self.jpeg_slot = self.segment.slot("camera_jpeg")
        self._jpeg = np.zeros(1, self.jpeg_slot.dtype)
        self._jpeg_count = 0
        self._next_jpeg_check = 0.0
        slam = cfg.sources.get("slam")
        preview = (
            slam.driver.get("preview", {}) if slam is not None and slam.driver.get("type") == "stereo_vo" else None
        )
        self.camera_jpeg_enabled = preview is not None and bool(preview.get("enabled", True))
        self._validator = Pipeline(pipeline_params(cfg))
        self.calibration = CalibrationService(
            cfg,
            {name: self.segment.slot(name) for name in cfg.sources},
            self.hand_config_to_core,
            state_lock=self.bus.lock,
        )
        # The recorder (gateway/recording): a thread of its own behind a bounded queue.
        self.recorder = Recorder(cfg, config_path, self.config_generation)
        self.mode_log = ModeLog(log)
        self._truth_sub: Any = None
        self.positioning = PositioningService(cfg)

    @staticmethod
    def _make_gates(cfg: GatewayConfig) -> dict[str, RateGate]:
        keys = ["joints", *POSE_KEYS, "tcp/fused", "fusion", "target", "positioning"]
        return {k: RateGate(cfg.rate_hz(k)) for k in keys}

    def _core_dead(self) -> bool:
        return bool(self.supervisor_slot.read()[0]["core_dead"])

    # -- publishing ---------------------------------------------------------------------
    def drain_telemetry(self) -> None:
        recs = self.telemetry.pop_all()
        if len(recs) == 0:
            return
        k = len(recs)
        lat, comp = recs["lateness_ns"], recs["compute_ns"]
        if k >= STATS_WINDOW:
            self.lateness[:] = lat[-STATS_WINDOW:]
            self.compute[:] = comp[-STATS_WINDOW:]
            self.stats_pos, self.stats_filled = 0, STATS_WINDOW
        else:
            idx = (self.stats_pos + np.arange(k)) % STATS_WINDOW
            self.lateness[idx] = lat
            self.compute[idx] = comp
            self.stats_pos = (self.stats_pos + k) % STATS_WINDOW
            self.stats_filled = min(STATS_WINDOW, self.stats_filled + k)
        names = self.cfg.joint_names
        fused_sources = self._validator.fused_names
        for rec in recs:
            t = int(rec["t_ns"])
            if self.gates["joints"].due(t):
                self.bus.put("joints", joints_message(rec, names))
            for key, src in POSE_KEYS.items():
                if src != "kinematic" and src not in self.cfg.sources:
                    continue
                if self.gates[key].due(t):
                    self.bus.put(key, pose_message(rec[src], src, t))
            if fused_sources:
                if self.gates["tcp/fused"].due(t):
                    self.bus.put("tcp/fused", fused_pose_message(rec))
                if self.gates["fusion"].due(t):
                    self.bus.put("fusion", fusion_message(rec, fused_sources))
        self.last_rec = recs[-1:].copy()
        self.calibration.on_telemetry(recs)
        self.recorder.on_telemetry(recs)
        self.mode_log.on_telemetry(recs)

    def publish_target(self) -> None:
        """The camera process's marker view (``target``), each new record once, at its rate."""
        rec = self.target_slot.read(self._target)[0]
        count = int(rec["count"])
        if count == 0 or count == self._target_count:
            return
        self._target_count = count
        if self.gates["target"].due(int(rec["t_ns"])):
            msg = target_message(rec)
            self.bus.put("target", msg)
            self.recorder.on_message("/target", msg, msg["t_ns"])

    def publish_jpeg(self) -> None:
        """The camera's preview (``camera/left/jpeg``): each new image once, as the camera
        process wrote it (it limits the rate where the encoding costs)."""
        now = time.monotonic()
        if not self.camera_jpeg_enabled or now < self._next_jpeg_check:
            return
        self._next_jpeg_check = now + 0.05  # the slot is large: looked at 20 times a second
        rec = self.jpeg_slot.read(self._jpeg)[0]
        count = int(rec["count"])
        if count == 0 or count == self._jpeg_count:
            return
        self._jpeg_count = count
        n = int(rec["length"])
        jpeg = rec["data"][:n].tobytes()
        self.bus.put_bytes("camera/left/jpeg", jpeg)
        if self.recorder.active:
            t_ns = int(rec["t_ns"])
            self.recorder.on_message("/camera/left", compressed_image(jpeg, t_ns), t_ns)

    def health(self) -> dict[str, Any]:
        now = time.monotonic_ns()
        drivers = read_health_table(self.segment.slot("io_health"), now)
        if self.cfg.processes.camera_process and "slam" in self.cfg.sources:
            drivers.update(read_health_table(self.segment.slot("camera_health"), now))
        core = self.core_status_slot.read()[0]
        sup = self.supervisor_slot.read()[0]
        n = self.stats_filled
        stats = loop_stats(
            self.lateness[:n],
            self.compute[:n],
            float(self.cfg.loop.rate_hz),
            int(core["overruns"]),
            int(core["ticks"]),
            bool(core["sched_fifo"]),
            bool(core["memory_locked"]),
        )
        processes = {
            name: {
                "alive": bool(sup["alive"][i]),
                "restarts": int(sup["restarts"][i]),
                "pid": int(sup["pids"][i]) or None,
            }
            for i, name in enumerate(PROCESS_NAMES)
        }
        if self.last_rec is not None:
            rec = self.last_rec[0]
            mode_code, halt_mask = int(rec["mode"]), int(rec["halt_mask"])
            controller = CONTROLLERS[int(rec["controller"])]
            selected = SOURCE_OF_CODE[int(rec["selected"])]
        else:
            mode_code, halt_mask, controller, selected = 0, int(core["halt_mask"]), "idle", None
        msg = health_message(now, mode_code, halt_mask, drivers, stats, processes, controller)
        msg["selected_source"] = selected
        stalled = int(core["stalled_joint"]) - 1
        msg["stalled_joint"] = self.cfg.joint_names[stalled] if 0 <= stalled < len(self.cfg.joint_names) else None
        msg["config_generation"] = self.config_generation
        rec_status = self.recorder.status()
        msg["recording"] = {k: rec_status[k] for k in ("state", "detail", "path", "bytes", "dropped_ticks")}
        msg["joint_goto"] = self.joint_goto_progress(controller)
        return msg

    def joint_goto_progress(self, controller: str) -> dict[str, Any]:
        """The running ``joint_goto``: its target and what is left of the way (target minus
        the joints of the last tick), so that a client can show progress."""
        if controller != "joint_goto" or self.goto_target is None or self.last_rec is None:
            return {"active": False, "target": None, "error": None, "tolerance": None}
        q = self.last_rec[0]["joint_positions"]
        return {
            "active": True,
            "target": [float(x) for x in self.goto_target],
            "error": [float(t - x) for t, x in zip(self.goto_target, q)],
            "tolerance": float(self.cfg.pipeline.controller.goto_tolerance),
        }

    def info(self) -> dict[str, Any]:
        """``info``: what a client needs to draw and command this machine: the key root, the
        joints and the DH chain of the running configuration, the sources, the commands."""
        kin = self.cfg.kinematics
        return {
            "t_ns": time.monotonic_ns(),
            "machine": self.cfg.machine,
            "boom": self.cfg.boom,
            "key_root": self.cfg.key_root,
            "joints": list(self.cfg.joint_names),
            "kinematics": kin.model_dump(mode="json"),
            "sources": sorted(self.cfg.sources),
            "commands": sorted(self._commands),
            "camera_jpeg": self.camera_jpeg_enabled,
            "config_generation": self.config_generation,
        }

    # -- commands -----------------------------------------------------------------------
    def command_table(self) -> CommandTable:
        c = self.cfg.commands
        table = CommandTable(rate_per_s=c.rate_per_s, burst=c.burst, observer=self._record_command)
        table.add("status", NoPayload, self.cmd_status, "health plus the config path, key root and publish counts")
        table.add("config/reload", ReloadPayload, self.cmd_reload, "validate a config file and hand it to the core")
        table.add(
            "positioning/goto", GotoPayload, self.cmd_goto, "drive the joints to a target, or the tool to an OOI (P-V)"
        )
        table.add("positioning/abort", NoPayload, self.cmd_abort, "stop at once: any positioning, valves zero")
        table.add("mode", ModePayload, self.cmd_mode, "select the idle or hold controller")
        cal = self.calibration
        table.add("calibration/start", CalibrationStartPayload, cal.cmd_start, "start recording a calibration motion")
        table.add("calibration/stop", CalibrationStopPayload, cal.cmd_stop, "stop recording and solve")
        table.add("calibration/status", NoPayload, cal.cmd_status, "the calibration's state and result")
        table.add("calibration/apply", NoPayload, cal.cmd_apply, "write the result and make it the running config")
        table.add("recording/start", RecordingStartPayload, self.cmd_recording_start, "start an MCAP recording")
        table.add("recording/stop", NoPayload, self.cmd_recording_stop, "stop the recording (the file is finished)")
        table.add("recording/status", NoPayload, self.cmd_recording_status, "the recorder's state, file and counts")
        return table

    def _record_command(self, name: str, payload: Any, ok: bool, reply: dict[str, Any]) -> None:
        if name != "recording/status":  # polled; the status is in every health message anyway
            self.recorder.on_command(name, payload, ok, reply)

    def cmd_recording_start(self, args: RecordingStartPayload) -> dict[str, Any]:
        try:
            return self.recorder.start(args.path)
        except RecordingPathError as exc:
            raise CommandError(str(exc)) from None

    def cmd_recording_stop(self, args: NoPayload) -> dict[str, Any]:
        return self.recorder.stop()

    def cmd_recording_status(self, args: NoPayload) -> dict[str, Any]:
        return self.recorder.status()

    async def _record_while_starting(self) -> None:
        """While the drivers start (seconds, on a real network) the ring is drained into the
        recorder alone, so that it does not lap before the main loop runs."""
        while True:
            self.recorder.on_telemetry(self.telemetry.pop_all())
            await asyncio.sleep(0.005)

    def _subscribe_truth(self) -> None:
        """In simulation the recorder also takes ``sim/truth/**`` (for ``report --reference
        truth``).  Only the recorder: nothing the gateway estimates ever reads it."""
        if self.cfg.sim is None or not self.cfg.recording.truth or self.bus.session is None:
            return
        root = f"{self.cfg.key_root}/sim/truth/"
        recorder = self.recorder

        def on_truth(sample: Any) -> None:
            try:
                key = str(sample.key_expr)
                msg = json.loads(sample.payload.to_bytes())
                recorder.on_message("/sim/truth/" + key[len(root) :], msg)
            except Exception:
                pass

        self._truth_sub = self.bus.session.declare_subscriber(f"{root}**", on_truth)

    def cmd_status(self, args: NoPayload) -> dict[str, Any]:
        with self.bus.lock:
            h = self.health()
        h["config_path"] = self.config_path
        h["key_root"] = self.cfg.key_root
        h["published"] = dict(self.bus.published)
        return h

    def reload_dirs(self) -> list[str]:
        """The directories cmd/config/reload may read from (resolved): the running config's own
        and ``commands.reload_dirs``."""
        dirs = [os.path.realpath(d) for d in self.cfg.commands.reload_dirs]
        if self.config_path:
            dirs.insert(0, os.path.dirname(os.path.realpath(self.config_path)))
        return dirs

    def cmd_reload(self, args: ReloadPayload) -> dict[str, Any]:
        # Runs on a Zenoh thread under the command lock, not the state lock: the io loop goes
        # on while the file is read and validated.
        path = args.path or self.config_path
        if not path:
            raise CommandError('no config path: the gateway was started on the bundled default; pass {"path": ...}')
        if not os.path.isabs(path) and self.config_path:
            path = os.path.join(os.path.dirname(self.config_path), path)
        real = read_config_file_checked(path, self.reload_dirs(), self.cfg.commands.max_config_bytes)
        try:
            new = load_config_text(real[1], real[0])
        except ConfigError as exc:
            raise CommandError(f"config refused, the running one is kept: {exc}") from None
        answer = self.hand_config_to_core(new)
        self.config_path = real[0]
        return {**answer, "path": real[0]}

    def hand_config_to_core(self, new: GatewayConfig) -> dict[str, Any]:
        """Make ``new`` the running config: checked for restart-only changes, handed to the
        core through the config blob with the next generation (config/reload and
        calibration/apply both come here).  The checks and the validating pipeline are
        built outside the state lock; only the hand-over takes it."""
        changed = restart_only_changes(self.cfg, new)
        if changed:
            raise CommandError(
                f"config refused, the running one is kept: these keys need a restart: {', '.join(changed)}"
            )
        blob = json.dumps(new.model_dump(mode="json")).encode()
        if len(blob) > CONFIG_BLOB_BYTES:
            raise CommandError(f"config too large to hand to the core ({len(blob)} bytes > {CONFIG_BLOB_BYTES})")
        validator = Pipeline(pipeline_params(new))
        gates = self._make_gates(new)
        with self.bus.lock:
            return self._hand_over(new, blob, validator, gates)

    def _hand_over(self, new: GatewayConfig, blob: bytes, validator: Pipeline, gates: dict[str, RateGate]) -> dict:
        self.config_generation += 1
        rec = self.config_slot.stage()
        rec["generation"] = self.config_generation
        rec["length"] = len(blob)
        rec["data"][: len(blob)] = np.frombuffer(blob, np.uint8)
        self.config_slot.publish()
        self.cfg = new
        self.gates = gates
        self._validator = validator
        self.calibration.update_config(new)
        self.recorder.on_config(new, self.config_generation, "reload")
        self.positioning.update_config(new)
        return {"generation": self.config_generation}

    def _request(self, controller: str, target: np.ndarray | None = None) -> dict[str, Any]:
        try:
            self._validator.request_controller(controller, target)
        except ControlRequestError as exc:
            raise CommandError(str(exc)) from None
        mode = mode_name(int(self.last_rec[0]["mode"])) if self.last_rec is not None else "HALT"
        if controller != "idle" and mode == "HALT":
            raise CommandError(f"refused: the gateway is in HALT ({', '.join(self.health()['halt_reasons'])})")
        self.request_counter += 1
        rec = self.request_slot.stage()
        rec["request"] = self.request_counter
        rec["controller"] = CONTROLLERS.index(controller)
        if target is not None:
            rec["target"] = target
        self.request_slot.publish()
        return {"controller": controller, "request": self.request_counter}

    def cmd_goto(self, args: GotoPayload) -> dict[str, Any]:
        if args.ooi is None:
            assert args.joints is not None  # the payload holds exactly one of them
            target = np.asarray(args.joints, dtype=float)
            with self.bus.lock:
                answer = self._request("joint_goto", target)
                self.positioning.abort("controller changed: a joint goto")
            self.goto_target = target
            return answer
        with self.bus.lock:
            mode = mode_name(int(self.last_rec[0]["mode"])) if self.last_rec is not None else "HALT"
            if mode == "HALT":
                raise CommandError(f"refused: the gateway is in HALT ({', '.join(self.health()['halt_reasons'])})")
            return self.positioning.start(args, self.target_slot.read(self._target)[0])

    def cmd_abort(self, args: NoPayload) -> dict[str, Any]:
        with self.bus.lock:
            aborted = self.positioning.abort("operator abort")
            answer = self._request("idle")
            self.publish_positioning(force=True)
        return {**answer, "positioning_aborted": aborted}

    def cmd_mode(self, args: ModePayload) -> dict[str, Any]:
        with self.bus.lock:
            answer = self._request(args.controller)
            self.positioning.abort(f"controller changed to {args.controller}")
        return answer

    def step_positioning(self) -> None:
        """One turn of the P-V sequence on the latest telemetry and marker view."""
        if self.last_rec is None or not self.positioning.active:
            return
        cmd = self.positioning.step(self.last_rec[0], self.target_slot.read(self._target)[0])
        if cmd is None or cmd.kind == "none":
            return
        try:
            if cmd.kind == "goto":
                self._request("joint_goto", cmd.q_target)
            elif cmd.kind == "hold":
                self._request("hold")
            else:
                self._request("idle")
        except CommandError as exc:
            # refused by the core's checks (HALT, limits): stop, and say why
            self.positioning.abort(f"controller refused: {exc}")
            self._request("idle")

    def publish_positioning(self, force: bool = False) -> None:
        t = int(self.last_rec[0]["t_ns"]) if self.last_rec is not None else time.monotonic_ns()
        msg = self.positioning.message(t)
        if msg is None:
            return
        if force or self.positioning.phase_changed or (self.positioning.active and self.gates["positioning"].due(t)):
            self.positioning.phase_changed = False
            self.bus.put("positioning", msg)
            self.recorder.on_message("/positioning", msg, t)

    # -- main loop ----------------------------------------------------------------------
    async def run(self) -> None:
        if self.cfg.recording.enabled:
            # From the oldest record the ring still holds: a recording enabled by the config
            # then starts with the core's first tick (replay needs the pipeline's start).
            self.telemetry.read_index = max(0, self.telemetry.written - self.telemetry.capacity)
            self.recorder.start()
            # the core waits for io's pid before its first tick (core_process.wait_for_io); the
            # heartbeat stays 0 until the main loop runs, so the supervisor's start-up grace holds
            self.status_slot.write(
                heartbeat=0,
                t_ns=time.monotonic_ns(),
                pid=os.getpid(),
                ready=False,
                output_path_ok=False,
                valves_safe=bool(self.valves.outputs_safe),
            )
            early = asyncio.create_task(self._record_while_starting(), name="io-early-recording")
            try:
                await self.host.start_all()
            finally:
                await cancel_and_wait(early)
        else:
            self.telemetry.start_at_head()
            await self.host.start_all()
        self.bus.open()
        table = self.command_table()
        self._commands = tuple(table.commands)
        self.bus.serve(table)
        self._subscribe_truth()
        prio = self.cfg.processes.io_sched_fifo_priority
        if prio is not None:
            # Start-up is over (imports, drivers, the Zenoh session with its threads): now
            # every thread of this process, and the ones it starts later, run at SCHED_FIFO
            # below the core, so that the host's load does not delay encoder samples and
            # valve writes by tens of milliseconds.
            from gateway.runtime.realtime import fifo_all_threads

            for msg in fifo_all_threads(prio):
                log.warning("io process: %s", msg)
        next_health = time.monotonic()
        info_period = 1.0 / self.cfg.rate_hz("info")
        next_info = time.monotonic()
        ready = False
        # a driver start that waits on its device (a connect or bring-up timeout, seconds on a
        # real network) would otherwise pause this loop's heartbeat: io taken for hung, restarted
        retrying = asyncio.create_task(self.host.keep_retrying(self.stop_event), name="io-driver-retries")
        try:
            while not self.stop_event.is_set():
                now_ns = time.monotonic_ns()
                sup = self.supervisor_slot.read()[0]
                if sup["core_dead"] and not self.valves.outputs_safe:
                    await self._valves_safe()
                if sup["shutdown"] or self.parent.orphaned():
                    break
                self.heartbeat += 1
                ready = ready or self.host.all_up()
                self.status_slot.write(
                    heartbeat=self.heartbeat,
                    t_ns=now_ns,
                    pid=os.getpid(),
                    ready=ready,
                    output_path_ok=bool(self.valves.output_path_ok),
                    valves_safe=bool(self.valves.outputs_safe),
                )
                with self.bus.lock:
                    self.drain_telemetry()
                    self.publish_target()
                    self.publish_jpeg()
                    self.step_positioning()
                    self.publish_positioning()
                    self.host.write_health(now_ns)
                    self.calibration.poll(now_ns)
                    if time.monotonic() >= next_health:
                        health_gate_period = 1.0 / self.cfg.rate_hz("health")  # live: a reload changes it
                        next_health += health_gate_period
                        if next_health < time.monotonic():
                            next_health = time.monotonic() + health_gate_period
                        health = self.health()
                        self.bus.put("health", health)
                        self.recorder.on_message("/health", health, health["t_ns"])
                    if time.monotonic() >= next_info:
                        next_info = time.monotonic() + info_period
                        self.bus.put("info", self.info())
                await asyncio.sleep(0.005)
        finally:
            await cancel_and_wait(retrying)
            await self.shutdown()

    async def _valves_safe(self) -> None:
        try:
            await self.valves.safe_state()
        except Exception as exc:
            log.error("valves did not reach their safe state: %s", exc)

    async def shutdown(self) -> None:
        # Valves first: outputs to their safe state before anything else stops.
        await self._valves_safe()
        await self.host.stop(["valves"])
        self.status_slot.write(
            heartbeat=self.heartbeat + 1,
            t_ns=time.monotonic_ns(),
            pid=os.getpid(),
            ready=False,
            output_path_ok=False,
            valves_safe=True,
        )
        await self.host.stop([n for n in self.host.drivers if n != "valves"])
        self.calibration.close()
        if self._truth_sub is not None:
            try:
                self._truth_sub.undeclare()
            except Exception:
                pass
        self.bus.close()
        self.recorder.close()
        if self.sim is not None:
            self.sim.close()


def io_main(config_json: str, config_path: str | None, segment_name: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the supervisor gone (SIGKILL): SIGTERM, and io puts the valves in their safe state and exits
    die_with_parent(signal.SIGTERM)
    cfg = parse_config(json.loads(config_json), config_path or "<io>")
    logging.basicConfig(level=cfg.log_level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    # canopen narrates every PDO mapping and NMT command at INFO; the driver says what matters
    logging.getLogger("canopen").setLevel(max(logging.getLevelName(cfg.log_level), logging.WARNING))
    service = IoService(cfg, config_path, segment_name)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, service.stop_event.set)
        await service.run()

    asyncio.run(main())
    service.segment.close()
