"""The supervisor: the gateway's main process (what systemd starts).

It creates the shared-memory segment, spawns the core, io and camera processes (and the
embedded simulation), watches them, and orchestrates shutdown:

* a child that dies is seen at once through its process sentinel (and a hung one through
  its stale heartbeat): the core is told to HALT, health reports it, and the child is
  restarted (``processes.restart_children``, at most ``processes.max_restarts`` times);
* if the core process dies, the io process zeroes the valves and the gateway exits with
  ``EXIT_CORE_DIED`` so that systemd restarts it;
* on SIGTERM/SIGINT: valves to their safe state first (io), then drivers, then processes
  joined, then the segment unlinked.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gateway.config import GatewayConfig
from gateway.ipc.mailbox import SharedSegment, unlink_segment
from gateway.ipc.records import MODES, PROCESS_NAMES, layout_for
from gateway.runtime.camera_process import camera_main
from gateway.runtime.core_process import core_main
from gateway.runtime.io_process import io_main
from gateway.runtime.lifeline import InstanceLock
from gateway.runtime.sim_process import sim_main
from gateway.runtime.systemd_notify import SystemdNotifier, WatchdogFeeder

log = logging.getLogger("hdlr.supervisor")

EXIT_OK = 0
EXIT_CORE_DIED = 3
EXIT_START_FAILED = 4
STACK_DUMP_WAIT_S = 0.3  # for a hung child to print its threads (SIGUSR1) before it is killed
SPAWN = mp.get_context("spawn")  # fork after zenoh.open hangs (docs/architecture.md)
# What a child's death means (docs/architecture.md "What a process's death means"): the io
# process writes the valves and the simulator is the machine, so while either is down the
# core HALTs; the core's death stops the gateway (valves zeroed by io, exit 3); the camera
# is one visual source, and its loss is a source loss (its slot goes stale: MARKER_ONLY),
# never a HALT of its own.
HALTING_PROCESSES = frozenset({"io", "sim", "core"})


@dataclass
class Child:
    name: str
    target: Callable
    args: tuple
    process: Any = None  # a spawn-context Process once started
    restarts: int = 0
    started_at: float = 0.0
    last_beat: int = -1
    last_beat_at: float = 0.0

    def start(self) -> None:
        self.process = SPAWN.Process(target=self.target, args=self.args, name=f"hdlr-{self.name}", daemon=False)
        self.process.start()
        self.started_at = time.monotonic()
        self.last_beat, self.last_beat_at = -1, self.started_at


@dataclass
class Event:
    t: float
    text: str


class Gateway:
    def __init__(self, cfg: GatewayConfig, config_path: str | None = None) -> None:
        self.cfg = cfg
        self.config_path = config_path
        self.segment: SharedSegment | None = None
        self.children: dict[str, Child] = {}
        self.stop_requested = False
        self.exit_code = EXIT_OK
        self.events: list[Event] = []
        self.notifier = SystemdNotifier()
        self.feeder: WatchdogFeeder | None = None
        self.ready_sent = False
        self._last_status = 0.0
        self._halt_children: set[str] = set()
        self.locks: list[InstanceLock] = []

    # -- start --------------------------------------------------------------------------
    def start(self) -> None:
        cfg = self.cfg
        config_json = json.dumps(cfg.model_dump(mode="json"))
        # One gateway per key root and simulator segment: a second one refuses before it
        # touches a device (AlreadyRunning); a holder that died left its segments named in
        # the lock file, and they are reclaimed here.
        self.locks = [InstanceLock(f"root-{cfg.key_root}", f"key root {cfg.key_root}").acquire()]
        embedded = cfg.sim is not None and cfg.sim.embedded
        if embedded:
            assert cfg.sim is not None
            try:
                self.locks.append(
                    InstanceLock(f"shm-{cfg.sim.shm_name}", f"simulator segment {cfg.sim.shm_name}").acquire(
                        [cfg.sim.shm_name]
                    )
                )
            except Exception:
                self._release_locks()
                raise
            # a simulator killed with its supervisor (SIGKILL of the whole group) leaves it
            if unlink_segment(cfg.sim.shm_name):
                self._event(f"removed stale simulator segment {cfg.sim.shm_name}", logging.INFO)
        self.segment = SharedSegment(layout_for(cfg), create=True)
        name = self.segment.name
        self.locks[0].record([name])
        core_cpus = set(cfg.loop.cpu_affinity or ())
        if core_cpus and set(os.sched_getaffinity(0)) - core_cpus:
            # The supervisor, and the Zenoh/resource-tracker helpers it starts, stay off them too.
            os.sched_setaffinity(0, set(os.sched_getaffinity(0)) - core_cpus)
        if cfg.sim is not None and cfg.sim.embedded:
            self.children["sim"] = Child("sim", sim_main, (config_json, None, True))
        self.children["core"] = Child("core", core_main, (config_json, name))
        self.children["io"] = Child("io", io_main, (config_json, self.config_path, name))
        if cfg.processes.camera_process and "slam" in cfg.sources:
            self.children["camera"] = Child("camera", camera_main, (config_json, name))
        for child in self.children.values():
            self._start_child(child)
        self.feeder = WatchdogFeeder(self.notifier, self._core_heartbeat)
        self._write_supervisor()

    def _start_child(self, child: Child) -> None:
        child.start()
        self._keep_off_core_cpus(child)
        baseline = self._heartbeat_of(child.name)
        child.last_beat = baseline if baseline != -2 else -1

    def _keep_off_core_cpus(self, child: Child) -> None:
        """With ``loop.cpu_affinity`` the core owns those CPUs: everything else runs elsewhere."""
        core_cpus = set(self.cfg.loop.cpu_affinity or ())
        if not core_cpus or child.name == "core" or child.process is None or child.process.pid is None:
            return
        others = set(os.sched_getaffinity(0)) - core_cpus
        if others:
            try:
                os.sched_setaffinity(child.process.pid, others)
            except OSError as exc:
                self._event(f"could not keep {child.name} off the core's CPUs {sorted(core_cpus)}: {exc}")

    def _core_heartbeat(self) -> int:
        assert self.segment is not None
        return int(self.segment.slot("core_status").read()[0]["heartbeat"])

    def _write_supervisor(self, shutdown: bool = False, core_dead: bool = False) -> None:
        assert self.segment is not None
        alive = [
            bool(c.process is not None and c.process.is_alive()) if (c := self.children.get(n)) else False
            for n in PROCESS_NAMES
        ]
        restarts = [self.children[n].restarts if n in self.children else 0 for n in PROCESS_NAMES]
        pids = [
            (c.process.pid or 0) if (c := self.children.get(n)) and c.process is not None else 0 for n in PROCESS_NAMES
        ]
        self.segment.slot("supervisor").write(
            t_ns=time.monotonic_ns(),
            shutdown=shutdown,
            halt_mask=1 if self._halt_children & HALTING_PROCESSES else 0,
            core_dead=core_dead,
            restarts=restarts,
            alive=alive,
            pids=pids,
            supervisor_pid=os.getpid(),
        )

    # -- watch --------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> int:
        """Run until a signal, ``duration_s``, or the core's death; return the exit code."""
        self._install_signals()
        self._raise_priority()
        start = time.monotonic()
        try:
            while not self.stop_requested:
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    break
                self.poll(timeout_s=0.02)
        finally:
            self.shutdown()
        return self.exit_code

    def _raise_priority(self) -> None:
        """SCHED_FIFO for this thread only, never for what it spawns (see the config key)."""
        prio = self.cfg.processes.supervisor_sched_fifo_priority
        if prio is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(prio))
        except (OSError, ValueError) as exc:
            self._event(
                f"supervisor: SCHED_FIFO priority {prio} refused ({exc}): a child's death is seen when the "
                "scheduler gets to it; grant LimitRTPRIO or CAP_SYS_NICE",
                logging.WARNING,
            )

    def poll(self, timeout_s: float = 0.02) -> None:
        sentinels: dict[Any, Child] = {c.process.sentinel: c for c in self.children.values() if c.process is not None}
        ready = mp.connection.wait(list(sentinels), timeout=timeout_s)
        for sentinel in ready:
            self._child_died(sentinels[sentinel], "exited")
        self._check_heartbeats()
        self._notify()

    def _heartbeat_of(self, name: str) -> int:
        assert self.segment is not None
        slot = {"core": "core_status", "io": "io_status", "camera": "camera_status"}.get(name)
        if slot is None:
            return -2  # the simulation is watched by its sentinel only
        return int(self.segment.slot(slot).read()[0]["heartbeat"])

    def _check_heartbeats(self) -> None:
        now = time.monotonic()
        timeouts = {"camera": self.cfg.processes.camera_heartbeat_timeout_ms / 1e3}
        for child in list(self.children.values()):
            if child.process is None:
                continue
            timeout = timeouts.get(child.name, self.cfg.processes.heartbeat_timeout_ms / 1e3)
            beat = self._heartbeat_of(child.name)
            if beat == -2:
                if child.name in self._halt_children and child.process.is_alive() and now - child.started_at > 1.0:
                    self._halt_children.discard(child.name)
                    self._write_supervisor()
                continue
            if beat != child.last_beat:  # the slot still holds a dead predecessor's count until then
                child.last_beat, child.last_beat_at = beat, now
                if child.name in self._halt_children:
                    self._halt_children.discard(child.name)
                    self._write_supervisor()
                continue
            first_beat_pending = child.last_beat_at == child.started_at
            grace = self.cfg.processes.startup_grace_ms / 1e3 if first_beat_pending else timeout
            if now - child.last_beat_at > grace:
                self._child_died(
                    child,
                    f"hung (no heartbeat for {now - child.last_beat_at:.3f} s)",
                    # the core's valves-zero path must not wait; the others' stacks say why
                    dump_stacks=child.name != "core",
                )

    def _child_died(self, child: Child, how: str, dump_stacks: bool = False) -> None:
        assert child.process is not None
        if child.process.is_alive():
            if dump_stacks and child.process.pid is not None:
                # every child registered faulthandler on SIGUSR1 (lifeline.die_with_parent): where
                # each of its threads hangs goes into the log before the process is killed
                try:
                    os.kill(child.process.pid, signal.SIGUSR1)
                    child.process.join(timeout=STACK_DUMP_WAIT_S)
                except ProcessLookupError:
                    pass
            child.process.kill()
        if child.name != "core":
            # the HALT (or the camera's source loss) first: the core reads this flag within
            # SLOW_INPUT_EVERY ticks, while the join and the log below take milliseconds more
            self._halt_children.add(child.name)
            self._write_supervisor()
        child.process.join(timeout=2.0)
        code = child.process.exitcode
        self._event(f"{child.name} process {how} (exit code {code})")
        if child.name == "core":
            self._core_died()
            return
        if child.name == "sim":
            assert self.cfg.sim is not None
            unlink_segment(self.cfg.sim.shm_name, registered_here=True)
        if self.cfg.processes.restart_children and child.restarts < self.cfg.processes.max_restarts:
            child.restarts += 1
            self._start_child(child)
            self._event(f"{child.name} process restarted ({child.restarts}/{self.cfg.processes.max_restarts})")
        else:
            self._event(f"{child.name} process not restarted: the gateway stops")
            self.exit_code = EXIT_CORE_DIED
            self.stop_requested = True
        self._write_supervisor()

    def _core_died(self) -> None:
        # The valves must not keep the last command: io zeroes them on core_dead, and its
        # valve sink also zeroes any command older than valves.command_timeout_ms.
        self._halt_children.add("core")
        self._write_supervisor(core_dead=True)
        assert self.segment is not None
        deadline = time.monotonic() + 1.0
        io = self.segment.slot("io_status")
        while time.monotonic() < deadline and not bool(io.read()[0]["valves_safe"]):
            time.sleep(0.005)
        # A moment for the zero command to reach the device and for io to publish the HALT
        # health, so that the cabin sees why the gateway goes away.
        time.sleep(0.3)
        self.exit_code = EXIT_CORE_DIED
        self.stop_requested = True

    def _event(self, text: str, level: int = logging.WARNING) -> None:
        self.events.append(Event(time.monotonic(), text))
        log.log(level, text)

    # -- systemd ------------------------------------------------------------------------
    def all_ready(self) -> bool:
        assert self.segment is not None
        if self._core_heartbeat() <= 0 or not bool(self.segment.slot("io_status").read()[0]["ready"]):
            return False
        if "camera" in self.children and not bool(self.segment.slot("camera_status").read()[0]["ready"]):
            return False
        return True

    def status_text(self) -> str:
        assert self.segment is not None
        st = self.segment.slot("core_status").read()[0]
        return (
            f"mode {MODES[int(st['mode'])]}, {int(st['ticks'])} ticks at {self.cfg.loop.rate_hz} Hz, "
            f"{int(st['overruns'])} overruns, SCHED_FIFO {'on' if st['sched_fifo'] else 'off'}"
        )

    def _notify(self) -> None:
        now = time.monotonic()
        if not self.ready_sent and self.all_ready():
            self.ready_sent = True
            self.notifier.ready(self.status_text())
            self._event("all drivers up: READY", logging.INFO)
        if self.feeder is not None:
            self.feeder.poll(now)
        if self.notifier.enabled and now - self._last_status >= 1.0:
            self._last_status = now
            self.notifier.status(self.status_text())

    # -- stop ---------------------------------------------------------------------------
    def _install_signals(self) -> None:
        def on_signal(signum, frame) -> None:
            self.stop_requested = True

        try:
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, on_signal)
            # Reload is the Zenoh command cmd/config/reload; a stray SIGHUP must not kill us.
            signal.signal(signal.SIGHUP, signal.SIG_IGN)
        except ValueError:
            pass  # not the main thread (tests driving a Gateway from a thread)

    def shutdown(self) -> None:
        if self.segment is None:
            return
        self.notifier.stopping("stopping: valves to safe state")
        self._write_supervisor(shutdown=True, core_dead=self.exit_code == EXIT_CORE_DIED)
        # io stops its valves first, then the other drivers; the core writes a zero command.
        order = ["io", "camera", "core", "sim"]
        for name in order:
            child = self.children.get(name)
            if child is None or child.process is None:
                continue
            if name == "sim":
                child.process.terminate()  # the simulator is not a gateway process: told last
            child.process.join(timeout=5.0)
            if child.process.is_alive():
                self._event(f"{name} process did not stop in 5 s: terminated")
                child.process.terminate()
                child.process.join(timeout=2.0)
                if child.process.is_alive():
                    child.process.kill()
                    child.process.join(timeout=2.0)
        if self.cfg.sim is not None and self.cfg.sim.embedded:
            unlink_segment(self.cfg.sim.shm_name, registered_here=True)
        self.segment.close()
        self.segment.unlink()
        self.segment = None
        self._release_locks()
        self.notifier.close()

    def _release_locks(self) -> None:
        for lock in self.locks:
            lock.release()
        self.locks = []
