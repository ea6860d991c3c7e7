"""``hdlr-gateway sim scenario faults --out DIR``: the fault table (issue 17).

Runs the real gateway (``hdlr-gateway run`` as a subprocess, its embedded simulation with
the protocol-true devices on 127.0.0.1), keeps the boom moving with ``joint_goto`` commands
over Zenoh, injects each fault, and measures from the outside:

* the **mode** from the core's own status slot in the gateway's shared memory (read at
  about 1 kHz: it is there even while the io process, which publishes over Zenoh, is dead);
* **valves zero at the simulated controller** from the simulator's own state -- the
  ``valves`` slot of the simulation segment that the controller writes and the plant
  reads (zero when disabled, all zero, or older than the plant's valve timeout);
* the **recovery** time after the fault is cleared (or after the kill): back to FUSED;
* the **restarts** of the gateway's processes (the supervisor slot).

Each fault row says what mode it expects and by when (the bound is computed from the
configuration: the detecting timeout + 2 loop periods + the valve write path where the
core can see the fault; ``valves.command_timeout_ms`` / the controller's watchdog where it
cannot; plus the observer's own sampling gap at the moment it saw the change, about 1 ms)
and passes when the mode, the valves and the recovery all meet it and nothing crashed.
Writes ``faults.md`` and ``faults.csv`` into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gateway.ipc.records import SIM_FAULT_FLAGS
from gateway.scenarios import scenario_parser

# the light eye-in-hand source of the fault runs and of the integration tests (tests/harness.py)
MOCK_CAMERA = {
    "type": "sim_camera",
    "rate_hz": 40,
    "position_noise_m": 0.003,
    "orientation_noise_deg": 0.3,
    "latency_ms": 25,
    "seed": 1,
}
# two far joint targets the mover alternates between: the valves are open during each fault
TARGETS = ([0.6, 0.45, -0.6, 0.4, 0.6, 0.5], [-0.6, 0.2, -1.0, -0.4, 0.3, -0.5])


# -- the gateway under test ----------------------------------------------------------------
def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    rng = random.Random()
    for _ in range(1000):
        port = rng.randrange(20000, 32000)
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port on 127.0.0.1")


SIM_FIFO_PRIORITY = 40


def scenario_config(base: dict[str, Any], camera: str, tag: str) -> dict[str, Any]:
    """The config on free loopback ports with its own names, so that it runs beside anything."""
    data = json.loads(json.dumps(base))
    if camera == "mock":
        data["sources"]["slam"]["driver"] = dict(MOCK_CAMERA)
    data["machine"] = f"faults{tag}"
    # a loaded test machine: imports of a fresh child may take tens of seconds
    data.setdefault("processes", {})["startup_grace_ms"] = 90_000.0
    data["zenoh"]["listen"] = [f"tcp/127.0.0.1:{_free_port()}"]
    data["zenoh"]["connect"] = []
    data["zenoh"]["multicast_scouting"] = False
    sim = data["sim"]
    sim["shm_name"] = f"faults-{os.getpid()}-{tag}"
    # the simulated devices as hardware, which the host's load does not delay (below io's)
    sim.setdefault("sched_fifo_priority", SIM_FIFO_PRIORITY)
    marker = data["sources"]["marker"]["driver"]
    if marker.get("type") == "natnet":
        cmd_port, data_port = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_DGRAM)
        sim.setdefault("natnet", {}).update({"command_port": cmd_port, "data_port": data_port})
        marker.update({"command_port": cmd_port, "data_port": data_port})
    enc = data["encoders"]["driver"]
    if enc.get("type") == "canopen_encoders" and sim.get("can"):
        port = _free_port()
        enc["bus"]["port"] = port
        sim["can"]["port"] = port
    if data["valves"]["driver"].get("type") == "modbus_valves":
        data["valves"]["driver"]["port"] = _free_port()
    return data


class Gateway:
    """``hdlr-gateway run`` as a subprocess, with its locks in ``out``."""

    def __init__(self, config_path: Path, log_path: Path, lock_dir: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "ab")
        env = {
            **os.environ,
            "HDLR_GATEWAY_LOCK_DIR": str(lock_dir),
            "HDLR_GATEWAY_SHM_PREFIX": "faultgw",  # not hdlr-*: other test runs sweep those
            "PYTHONUNBUFFERED": "1",
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gateway.cli", "run", "--config", str(config_path)],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
        )

    def children(self) -> list[int]:
        out = []
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat") as f:
                        if int(f.read().rsplit(")", 1)[1].split()[1]) == self.proc.pid:
                            out.append(int(entry))
                except (OSError, ValueError, IndexError):
                    pass
        return out

    def stop(self, timeout: float = 30.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill_all()
        self._log.close()
        return self.proc.returncode

    def kill_all(self) -> None:
        for pid in self.children():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# -- watching it ----------------------------------------------------------------------------
class Watch:
    """Samples the core's mode, the supervisor's process table and the simulated controller's
    valves at about 1 kHz into a time series (monotonic seconds)."""

    def __init__(self, cfg: Any, gw_segment: str, sim_name: str) -> None:
        from gateway.ipc.mailbox import SharedSegment
        from gateway.ipc.records import layout_for

        self.cfg = cfg
        self.n = len(cfg.kinematics.joints)
        self.gw = SharedSegment(layout_for(cfg), gw_segment)
        self.sim_name = sim_name
        self.sim: Any = None
        self.lock = threading.Lock()
        # (t, mode, valves zero at the controller, sim up, restarts, sim fault bits,
        #  joints sample time [s], all joints valid, {source: sample time [s]})
        self.samples: list[tuple] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-watch", daemon=True)
        self._thread.start()

    def _sim_valves(self, now_ns: int) -> tuple[bool, bool, int]:
        """(valves zero at the controller, the simulator is there, its fault flags as bits)."""
        from gateway.ipc.mailbox import SharedSegment
        from gateway.ipc.records import sim_layout
        from gateway.runtime.sim_process import VALVE_TIMEOUT_NS

        if self.sim is None:
            try:
                self.sim = SharedSegment(sim_layout(self.n), self.sim_name)
            except (FileNotFoundError, ValueError):
                return True, False, 0  # no simulator: no controller, no plant, nothing moves
        if not os.path.exists(f"/dev/shm/{self.sim_name}"):
            self.sim.close()
            self.sim = None
            return True, False, 0
        try:
            rec = self.sim.slot("valves").read(timeout_s=0.01)[0]
            flags = self.sim.slot("faults").read(timeout_s=0.01)[0]
        except Exception:
            return True, True, 0
        bits = sum(1 << i for i, name in enumerate(SIM_FAULT_FLAGS) if bool(flags[name]))
        stale = now_ns - int(rec["t_ns"]) > VALVE_TIMEOUT_NS
        zero = stale or not bool(rec["enabled"]) or float(np.max(np.abs(rec["valves"]))) < 1e-6
        return zero, True, bits

    def _run(self) -> None:
        # the mode of every tick: the core writes it with each command
        command = self.gw.slot("command")
        sup = self.gw.slot("supervisor")
        joints = self.gw.slot("joints")
        sources = {n: self.gw.slot(n) for n in self.cfg.sources}
        out_c, out_s, out_j = np.zeros(1, command.dtype), np.zeros(1, sup.dtype), np.zeros(1, joints.dtype)
        out_src = {n: np.zeros(1, slot.dtype) for n, slot in sources.items()}
        while not self._stop.is_set():
            now = time.monotonic()
            mode = int(out_c[0]["mode"]) if command.try_read(out_c) else -1
            sup.try_read(out_s)
            joints.try_read(out_j)
            src_t = {}
            for n, slot in sources.items():
                slot.try_read(out_src[n])
                src_t[n] = (int(out_src[n][0]["t_ns"]) * 1e-9, bool(out_src[n][0]["valid"]))
            zero, sim_up, bits = self._sim_valves(time.monotonic_ns())
            restarts = tuple(int(x) for x in out_s[0]["restarts"])
            jt = int(out_j[0]["t_ns"]) * 1e-9
            jvalid = bool(np.all(out_j[0]["valid"]))
            with self.lock:
                self.samples.append((now, mode, zero, sim_up, restarts, bits, jt, jvalid, src_t))
            time.sleep(0.001)

    def since(self, t0: float) -> list[tuple]:
        with self.lock:
            return [s for s in self.samples if s[0] >= t0]

    def last(self) -> tuple:
        """The latest sample (waits for the first)."""
        while True:
            with self.lock:
                if self.samples:
                    return self.samples[-1]
            time.sleep(0.01)

    def mode(self) -> str:
        from gateway.ipc.records import MODES

        with self.lock:
            code = self.samples[-1][1] if self.samples else -1
        return MODES[code] if 0 <= code < len(MODES) else "?"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        if self.sim is not None:
            self.sim.close()
        self.gw.close()


class Client:
    """A Zenoh client: commands to the gateway, faults to the simulator."""

    def __init__(self, endpoint: str, root: str) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/shared_memory/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        self.root = root
        self.session = zenoh.open(conf)

    def query(self, key: str, payload: dict | None = None, timeout: float = 3.0) -> tuple[bool, dict]:
        kwargs: dict[str, Any] = {"timeout": timeout}
        if payload is not None:
            kwargs["payload"] = json.dumps(payload)
        try:
            for reply in self.session.get(f"{self.root}/{key}", **kwargs):
                if reply.ok is not None:
                    return True, json.loads(reply.ok.payload.to_string())
                return False, json.loads(reply.err.payload.to_string())
        except Exception as exc:
            return False, {"error": f"{type(exc).__name__}: {exc}"}
        return False, {"error": "no reply"}

    def fault(self, **flags: bool) -> None:
        for _ in range(20):  # the simulator may be restarting
            ok, _ = self.query("sim/fault", flags, timeout=1.0)
            if ok:
                return
            time.sleep(0.25)
        raise RuntimeError(f"sim/fault {flags} got no reply")

    def close(self) -> None:
        self.session.close()


class Mover:
    """Keeps the boom moving: a new goto whenever the controller is idle and not in HALT."""

    def __init__(self, client: Client, watch: Watch) -> None:
        self.client, self.watch = client, watch
        self.k = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-mover", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        cmd = self.watch.gw.slot("command")
        out = np.zeros(1, cmd.dtype)
        while not self._stop.is_set():
            if self.watch.mode() not in ("HALT", "?") and cmd.try_read(out):
                arrived = bool(out[0]["enabled"]) and float(np.max(np.abs(out[0]["valves"]))) < 1e-6
                if not bool(out[0]["enabled"]) or arrived:
                    self.k += 1
                    self.client.query("cmd/positioning/goto", {"joints": TARGETS[self.k % 2]}, timeout=1.0)
            time.sleep(0.1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(3.0)


# -- the faults -----------------------------------------------------------------------------
@dataclass
class Fault:
    name: str
    expect: str  # the mode expected while the fault lasts
    inject: Callable[[Run], None]
    clear: Callable[[Run], None] | None = None  # None: the fault ends by itself (a kill)
    bound_ms: Callable[[Any], float] = lambda cfg: 1000.0  # time to the expected mode
    valves_bound_ms: Callable[[Any], float] | None = None  # time to valves zero (HALT rows)
    hold_s: float = 3.0  # how long the fault lasts
    note: str = ""
    core_sees: bool = True
    # what estimate the fault takes away, as the core sees it: "joints", a source name, or None
    gone: str | None = None


@dataclass
class Row:
    fault: str
    expect: str
    mode_ms: float | None = None
    mode_bound_ms: float = 0.0
    valves_ms: float | None = None
    valves_bound_ms: float | None = None
    recovery_s: float | None = None
    restarts: str = ""
    why: list[str] = field(default_factory=list)  # what the gateway did wrong
    # What took longer than its bound: a figure of the machine the table ran on as much as
    # of the gateway -- the scenario fails a row on it, the test suite reports it (shared CI)
    late: list[str] = field(default_factory=list)
    note: str = ""
    after_gone_ms: float | None = None  # the mode change after the last usable estimate was gone
    after_gone_bound_ms: float | None = None

    @property
    def passed(self) -> bool:
        return not self.why and not self.late

    def judge_valves(self) -> None:
        """Valves never zero is wrong; zero later than the bound is late."""
        if self.valves_ms is None:
            self.why.append("valves never zero at the controller")
        elif self.valves_bound_ms is not None and self.valves_ms > self.valves_bound_ms:
            self.late.append(f"valves zero after {self.valves_ms:.0f} ms > {self.valves_bound_ms:.0f} ms")


def _period_ms(cfg: Any) -> float:
    return 1000.0 / cfg.loop.rate_hz


def _valve_path_ms(cfg: Any) -> float:
    """From a zero command in the core to zero outputs at the controller: the io valve write
    cycle, one request, the controller's apply period."""
    drv = cfg.valves.driver
    return (
        1000.0 / cfg.valves.rate_hz
        + float(drv.get("request_timeout_ms", 50))
        + 1000.0 / float(cfg.sim.valve_controller.apply_rate_hz)
    )


def _missed_answers_ms(cfg: Any) -> float:
    """The unanswered requests the valve link tolerates in a row before it counts as lost."""
    drv = cfg.valves.driver
    return float(drv.get("missed_answers_allowed", 3)) * float(drv.get("request_timeout_ms", 50))


def _watchdog_ms(cfg: Any) -> float:
    """Where no zero command can reach the controller (io dead or stopped, writes rejected,
    the controller deaf): its own comms watchdog zeroes its outputs.  The bound is the
    issue's, ``valves.command_timeout_ms`` + the watchdog (+ its apply period): the last
    command written may be that old when the writes end.  (Until 2026-12-20 the table
    left the command timeout out, and the rows were late by 2-31 ms against 102 ms.)"""
    vc = cfg.sim.valve_controller
    return float(cfg.valves.command_timeout_ms) + float(vc.watchdog_timeout_ms) + 1000.0 / float(vc.apply_rate_hz)


def _source_bound(name: str) -> Callable[[Any], float]:
    def bound(cfg: Any) -> float:
        s = cfg.sources[name]
        # the samples go stale after timeout_ms, the hysteresis holds for hold_ms, 2 loop periods
        return s.timeout_ms + s.hold_ms + 2 * _period_ms(cfg) + 50.0  # + the source's own frame period

    return bound


def _halt_bound(detect: Callable[[Any], float]) -> Callable[[Any], float]:
    return lambda cfg: detect(cfg) + 2 * _period_ms(cfg)


def _valves_after(detect: Callable[[Any], float]) -> Callable[[Any], float]:
    return lambda cfg: detect(cfg) + 2 * _period_ms(cfg) + _valve_path_ms(cfg)


def _enc(cfg: Any, key: str, default: float) -> float:
    return float(cfg.encoders.driver.get(key, default))


def _kill(name: str, sig: int = signal.SIGKILL) -> Callable[[Run], None]:
    def inject(run: Run) -> None:
        run.kill_child(name, sig)

    return inject


def _flag(flag: str) -> tuple[Callable[[Run], None], Callable[[Run], None]]:
    def inject(run: Run) -> None:
        run.client.fault(**{flag: True})
        run.fault_bit = 1 << SIM_FAULT_FLAGS.index(flag)

    return (inject, lambda run: run.client.fault(**{flag: False}))


def _sigstop_io(run: Run) -> None:
    pid = run.pid_of("io")
    os.kill(pid, signal.SIGSTOP)
    time.sleep(2.0)
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:
        pass  # killed as hung meanwhile


def faults() -> list[Fault]:
    enc_timeout = lambda cfg: cfg.encoders.timeout_ms  # noqa: E731
    hb_timeout = lambda cfg: _enc(cfg, "heartbeat_timeout_ms", 300) + _enc(cfg, "monitor_period_ms", 5)  # noqa: E731
    silence = lambda cfg: min(cfg.encoders.timeout_ms, _enc(cfg, "heartbeat_timeout_ms", 300))  # noqa: E731
    out: list[Fault] = []
    for name, flag, expect in (
        ("marker stopped", "stop_marker", "SLAM_ONLY"),
        ("marker tracking-invalid", "invalid_marker", "SLAM_ONLY"),
        ("marker malformed flood", "malformed_marker", "SLAM_ONLY"),
        ("camera stopped", "stop_camera", "MARKER_ONLY"),
        ("camera covered", "invalid_camera", "MARKER_ONLY"),
    ):
        inj, clr = _flag(flag)
        src = "marker" if expect == "SLAM_ONLY" else "slam"
        out.append(Fault(name, expect, inj, clr, _source_bound(src), gone=src))
    out += [
        Fault(
            "one encoder node's heartbeat lost",
            "HALT",
            *_flag("encoder_heartbeat_lost"),
            bound_ms=_halt_bound(hb_timeout),
            valves_bound_ms=_valves_after(hb_timeout),
            gone="joints",
        ),
        Fault(
            "all encoders stopped",
            "HALT",
            *_flag("stop_encoders"),
            bound_ms=_halt_bound(enc_timeout),
            valves_bound_ms=_valves_after(enc_timeout),
            gone="joints",
        ),
        Fault(
            "an encoder frozen while PDOs continue",
            "HALT",
            *_flag("freeze_encoder"),
            # seen through plausibility: the visual sources leave the frozen kinematic TCP
            bound_ms=lambda cfg: 3000.0,
            valves_bound_ms=lambda cfg: 3000.0 + _valve_path_ms(cfg),
            note=(
                "caught by plausibility (max_deviation_m) once the boom has moved away from the frozen pose, "
                "or by the stall check if the frozen joint is being driven"
            ),
        ),
        Fault("CAN garbage frames", "FUSED", *_flag("can_garbage"), bound_ms=lambda cfg: 0.0),
        Fault(
            "socketcand hub killed",
            "HALT",
            *_flag("can_hub_down"),
            bound_ms=_halt_bound(silence),
            valves_bound_ms=_valves_after(silence),
            gone="joints",
        ),
        Fault(
            "Modbus writes rejected",
            "HALT",
            *_flag("reject_valves"),
            bound_ms=lambda cfg: _valve_path_ms(cfg) + 2 * _period_ms(cfg),
            valves_bound_ms=_watchdog_ms,
        ),
        Fault(
            "Modbus server gone",
            "HALT",
            *_flag("modbus_gone"),
            bound_ms=lambda cfg: _valve_path_ms(cfg) + 2 * _period_ms(cfg) + 100.0,
            valves_bound_ms=lambda cfg: 100.0,  # the controller is gone: the plant's input times out
        ),
        Fault(
            "controller comms watchdog tripped",
            "HALT",
            *_flag("valve_watchdog"),
            bound_ms=lambda cfg: _valve_path_ms(cfg) + _missed_answers_ms(cfg) + 2 * _period_ms(cfg) + 100.0,
            valves_bound_ms=_watchdog_ms,
        ),
        Fault("SIGKILL camera", "MARKER_ONLY", _kill("camera"), bound_ms=_source_bound("slam"), gone="slam"),
        Fault(
            "SIGKILL io",
            "HALT",
            _kill("io"),
            bound_ms=lambda cfg: 20.0 + 2 * _period_ms(cfg),  # the supervisor's poll
            valves_bound_ms=_watchdog_ms,
            core_sees=False,
        ),
        Fault(
            "SIGKILL sim",
            "HALT",
            _kill("sim"),
            bound_ms=lambda cfg: 20.0 + 2 * _period_ms(cfg),
            # the simulator is the controller: its outputs end with it, and the observer sees
            # that when the supervisor, polling, unlinks the dead simulator's segment
            valves_bound_ms=lambda cfg: 20.0 + 2 * _period_ms(cfg),
            note="the simulated controller and plant die with it: nothing moves",
        ),
        Fault(
            "SIGSTOP io for 2 s",
            "HALT",
            _sigstop_io,
            bound_ms=lambda cfg: cfg.processes.heartbeat_timeout_ms + 20.0 + 2 * _period_ms(cfg),
            valves_bound_ms=_watchdog_ms,
            core_sees=False,
            note="io is killed as hung after processes.heartbeat_timeout_ms and restarted",
        ),
    ]
    return out


# special rows that end the gateway: run on a gateway of their own
TERMINAL = ("SIGKILL core", "SIGKILL supervisor")


class Run:
    """One gateway under test, watched and driven."""

    def __init__(self, base: dict[str, Any], camera: str, out: Path, tag: str) -> None:
        from gateway.config import parse_config
        from gateway.runtime.lifeline import LOCK_DIR_ENV, InstanceLock

        self.data = scenario_config(base, camera, tag)
        self.cfg = parse_config(self.data, "<faults>")
        self.out = out
        self.path = out / f"gateway-{tag}.yaml"
        self.path.write_text(yaml.safe_dump(self.data))
        self.lock_dir = out / "locks"
        os.environ[LOCK_DIR_ENV] = str(self.lock_dir)
        self.gw = Gateway(self.path, out / f"gateway-{tag}.log", self.lock_dir)
        self.root = self.cfg.key_root
        lock_path = Path(InstanceLock(f"root-{self.root}", "").path)
        deadline = time.monotonic() + 60
        segment = None
        while time.monotonic() < deadline and segment is None:
            try:
                segs = json.loads(lock_path.read_text() or "{}").get("segments", [])
                if segs and os.path.exists(f"/dev/shm/{segs[0]}"):
                    segment = segs[0]
            except (OSError, ValueError):
                pass
            if self.gw.proc.poll() is not None:
                raise RuntimeError(f"the gateway exited at start: see {self.gw.log_path}")
            time.sleep(0.1)
        if segment is None:
            raise RuntimeError("the gateway's segment did not appear in 60 s")
        self.segment = segment
        self.watch = Watch(self.cfg, segment, sim_segment_name(self.cfg))
        self.client = self._connect(self.cfg.zenoh.listen[0], 90.0)
        self.mover: Mover | None = None
        self.fault_bit = 0

    def _connect(self, endpoint: str, timeout: float) -> Client:
        """A client once the io process listens (it opens Zenoh after its drivers started)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return Client(endpoint, self.root)
            except Exception:
                if time.monotonic() > deadline or self.gw.proc.poll() is not None:
                    self.watch.close()
                    self.gw.kill_all()
                    raise
                time.sleep(0.5)

    def wait_mode(self, mode: str, timeout: float) -> float | None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.watch.mode() == mode:
                return time.monotonic() - t0
            time.sleep(0.01)
        return None

    def start_moving(self) -> None:
        self.mover = Mover(self.client, self.watch)

    def pid_of(self, name: str) -> int:
        from gateway.ipc.records import PROCESS_NAMES

        rec = self.watch.gw.slot("supervisor").read()[0]
        return int(rec["pids"][PROCESS_NAMES.index(name)])

    def kill_child(self, name: str, sig: int) -> None:
        os.kill(self.pid_of(name), sig)

    def close(self) -> None:
        if self.mover is not None:
            self.mover.close()
        self.client.close()
        self.watch.close()
        self.gw.stop()


def _first(samples: list, t0: float, pred: Callable[[tuple], bool]) -> float | None:
    for s in samples:
        if pred(s):
            return (s[0] - t0) * 1e3
    return None


def _observer_gap_ms(samples: list, t0: float, at_ms: float | None) -> float:
    """The observer's own sampling gap where it first saw ``at_ms``: what it saw then may have
    happened that much earlier, so a bound is judged with it added (as for "after gone")."""
    if at_ms is None:
        return 0.0
    t = t0 + at_ms / 1e3
    before = [s[0] for s in samples if s[0] < t]
    return (t - before[-1]) * 1e3 if before else 0.0


def sim_segment_name(cfg: Any) -> str:
    """The embedded simulator's segment (the fault table runs only on a simulated gateway)."""
    if cfg.sim is None:
        raise ValueError("the fault table needs a config with a sim: section")
    return str(cfg.sim.shm_name)


def _after_gone(row: Row, fault: Fault, history: list, t0: float, cfg: Any) -> None:
    """The target of the issue: the mode changes <= 2 loop periods after the last usable
    estimate is gone, as the core sees it (its sample times in the gateway's mailboxes).
    The observer samples at about 1 kHz; its own gap at that moment is added to the bound."""
    if row.mode_ms is None:
        return
    t_mode = t0 + row.mode_ms / 1e3
    before = [s for s in history if s[0] < t_mode]
    if not before:
        return
    gap_ms = _observer_gap_ms(history, t0, row.mode_ms)
    last = before[-1]
    if fault.gone == "joints":
        # the first invalid joints sample after the last valid one (the history reaches 2 s
        # back: an invalid sample of an earlier moment is not this fault's)
        valid_at = [i for i, s in enumerate(before) if s[7]]
        invalid = [s for s in before[valid_at[-1] + 1 if valid_at else 0 :] if not s[7]]
        gone = invalid[0][0] if invalid else last[6] + cfg.encoders.timeout_ms / 1e3
    else:
        s_cfg = cfg.sources[fault.gone]
        # (observed at, sample time, valid): staleness counts from a sample's acquisition time,
        # as the core's does, but an invalid sample is gone for the core only when it arrives
        # -- its acquisition time is earlier by the source's latency (tens of ms for the
        # camera's VO, a few for NatNet)
        seen = [(s[0], *s[8][fault.gone]) for s in before if fault.gone in s[8]]
        last_valid = max((t for _, t, ok in seen if ok), default=0.0)
        first_invalid = min((at for at, t, ok in seen if not ok and t > last_valid), default=math.inf)
        # gone: stale timeout_ms after the last valid sample, or the first invalid one; then held
        gone = min(last_valid + s_cfg.timeout_ms / 1e3, first_invalid) + s_cfg.hold_ms / 1e3
    row.after_gone_ms = (t_mode - gone) * 1e3
    row.after_gone_bound_ms = 2 * _period_ms(cfg) + gap_ms
    if row.after_gone_ms > row.after_gone_bound_ms:
        row.late.append(
            f"{fault.expect} {row.after_gone_ms:.1f} ms after the estimate was gone > {row.after_gone_bound_ms:.1f} ms"
        )


def measure(run: Run, fault: Fault, recover_timeout_s: float) -> Row:
    from gateway.ipc.records import MODES, PROCESS_NAMES

    cfg = run.cfg
    row = Row(fault.name, fault.expect, mode_bound_ms=fault.bound_ms(cfg), note=fault.note)
    row.valves_bound_ms = fault.valves_bound_ms(cfg) if fault.valves_bound_ms else None
    if run.wait_mode("FUSED", 60) is None:
        row.why.append(f"not FUSED before the fault (mode {run.watch.mode()})")
        return row
    # the valves must be driving when the fault hits
    t_wait = time.monotonic()
    while time.monotonic() - t_wait < 10 and run.watch.last()[2]:
        time.sleep(0.02)
    driving = not run.watch.last()[2]
    restarts0 = run.watch.last()[4]
    t0 = time.monotonic()
    run.fault_bit = 0
    fault.inject(run)
    if run.fault_bit:
        # a simulator fault starts when its flag is set in the simulation segment (the query's
        # own latency is not the gateway's); the devices apply it within one plant step
        t_flag = _first(run.watch.since(t0), t0, lambda s: bool(s[5] & run.fault_bit))
        if t_flag is not None:
            t0 += t_flag / 1e3
    t_inject_done = time.monotonic()
    time.sleep(max(0.0, fault.hold_s - (t_inject_done - t0)))
    window = run.watch.since(t0)
    expect_code = MODES.index(fault.expect)
    row.mode_ms = _first(window, t0, lambda s: s[1] == expect_code)
    if fault.expect != "FUSED":
        row.mode_bound_ms += _observer_gap_ms(window, t0, row.mode_ms)
    if fault.expect == "FUSED":
        modes = {MODES[s[1]] for s in window if s[1] >= 0}
        row.mode_ms = 0.0 if modes == {"FUSED"} else None
        if modes != {"FUSED"}:
            row.why.append(f"mode left FUSED: {sorted(modes)}")
    elif row.mode_ms is None:
        row.why.append(f"never {fault.expect} within {fault.hold_s} s")
    elif row.mode_ms > row.mode_bound_ms and fault.gone is None:
        row.late.append(f"{fault.expect} after {row.mode_ms:.0f} ms > {row.mode_bound_ms:.0f} ms")
    if fault.gone is not None and row.mode_ms is not None:
        _after_gone(row, fault, run.watch.since(t0 - 2.0), t0, cfg)
    if fault.expect in ("SLAM_ONLY", "MARKER_ONLY") and row.mode_ms is not None:
        after = [s for s in window if (s[0] - t0) * 1e3 >= row.mode_ms]
        if any(s[1] == MODES.index("HALT") for s in after):
            row.why.append(f"HALT during {fault.expect}")
    if fault.expect == "HALT":
        if not driving:
            row.why.append("the valves were not driving when the fault hit")
        row.valves_ms = _first(window, t0, lambda s: s[2])
        if row.valves_bound_ms is not None:
            row.valves_bound_ms += _observer_gap_ms(window, t0, row.valves_ms)
        row.judge_valves()
    t1 = time.monotonic()
    if fault.clear is not None:
        fault.clear(run)
    back = run.wait_mode("FUSED", recover_timeout_s)
    row.recovery_s = None if back is None else time.monotonic() - t1
    if back is None:
        row.why.append(f"not back to FUSED within {recover_timeout_s:.0f} s")
    restarts1 = run.watch.last()[4]
    row.restarts = ", ".join(
        f"{name} {b - a}" for name, a, b in zip(PROCESS_NAMES, restarts0, restarts1, strict=False) if b != a
    )
    if run.gw.proc.poll() is not None:
        row.why.append(f"the gateway exited ({run.gw.proc.returncode})")
    return row


def terminal_rows(base: dict[str, Any], camera: str, out: Path) -> list[Row]:
    """SIGKILL of the core (the gateway exits 3 with the valves zero) and of the supervisor
    (every child exits, nothing is left in /dev/shm, the next start is clean)."""
    rows = []
    # -- core
    run = Run(base, camera, out, "core")
    row = Row("SIGKILL core", "exit 3, valves zero", note="by design the gateway exits and systemd restarts it")
    row.valves_bound_ms = run.cfg.valves.command_timeout_ms + _valve_path_ms(run.cfg)
    try:
        run.start_moving()
        if run.wait_mode("FUSED", 60) is None:
            row.why.append("not FUSED before the fault")
        time.sleep(1.0)
        t0 = time.monotonic()
        run.kill_child("core", signal.SIGKILL)
        code = run.gw.proc.wait(30)
        window = run.watch.since(t0)
        row.valves_ms = _first(window, t0, lambda s: s[2])
        row.mode_ms = (time.monotonic() - t0) * 1e3
        row.mode_bound_ms = 10_000.0
        if code != 3:
            row.why.append(f"exit status {code}, expected 3")
        row.judge_valves()
        row.restarts = "gateway (exit 3)"
    finally:
        run.close()
    rows.append(row)
    # -- supervisor
    run = Run(base, camera, out, "sup")
    row = Row("SIGKILL supervisor", "children exit, /dev/shm clean, next start clean")
    row.valves_bound_ms = _watchdog_ms(run.cfg)
    try:
        run.start_moving()
        if run.wait_mode("FUSED", 60) is None:
            row.why.append("not FUSED before the fault")
        time.sleep(1.0)
        children = run.gw.children()
        t0 = time.monotonic()
        os.kill(run.gw.proc.pid, signal.SIGKILL)
        run.gw.proc.wait(10)
        deadline = time.monotonic() + 10
        while any(pid_alive(p) for p in children) and time.monotonic() < deadline:
            time.sleep(0.01)
        left = [p for p in children if pid_alive(p)]
        row.mode_ms = (time.monotonic() - t0) * 1e3  # all children gone
        row.mode_bound_ms = 5000.0
        window = run.watch.since(t0)
        row.valves_ms = _first(window, t0, lambda s: s[2])
        if left:
            row.why.append(f"orphans after 10 s: {left}")
        row.judge_valves()
        time.sleep(1.0)
        leftover = [p for p in (run.segment, sim_segment_name(run.cfg)) if os.path.exists(f"/dev/shm/{p}")]
        zenoh_files = [p for p in os.listdir("/dev/shm") if p.endswith(".zenoh")]
        if leftover:
            row.why.append(f"left in /dev/shm: {leftover}")
        row.restarts = f"children gone in {row.mode_ms:.0f} ms; /dev/shm: {'clean' if not leftover else leftover}"
        if zenoh_files:
            row.note = f"{len(zenoh_files)} *.zenoh file(s) in /dev/shm (not this gateway's: its shm transport is off)"
    finally:
        run.close()
    # the next start on the same config: clean and FUSED
    run2 = Run(base, camera, out, "sup2")
    try:
        t1 = time.monotonic()
        back = run2.wait_mode("FUSED", 90)
        row.recovery_s = None if back is None else time.monotonic() - t1
        if back is None:
            row.why.append(f"the next start did not reach FUSED (mode {run2.watch.mode()})")
        log = run2.gw.log_path.read_text(errors="replace")
        if "already running" in log:
            row.why.append("the next start said already running")
    finally:
        run2.close()
    rows.append(row)
    return rows


def baseline_row(run: Run, seconds: float) -> Row:
    """No fault: after warm-up the mode must not change while the boom moves."""
    from gateway.ipc.records import MODES

    row = Row(f"no fault ({seconds:.0f} s)", "FUSED throughout", mode_bound_ms=0.0)
    if run.wait_mode("FUSED", 60) is None:
        row.why.append("never FUSED")
    t0 = time.monotonic()
    time.sleep(seconds)
    window = run.watch.since(t0)
    changes = sum(1 for a, b in zip(window, window[1:], strict=False) if a[1] != b[1])
    modes = sorted({MODES[s[1]] for s in window if s[1] >= 0})
    moving = sum(1 for s in window if not s[2]) / max(1, len(window))
    row.note = f"modes {modes}; valves open {100 * moving:.0f} % of the time"
    if changes:
        row.why.append(f"{changes} mode changes: {modes}")
    row.mode_ms = 0.0
    return row


def hold_row(run: Run, seconds: float) -> Row:
    """The marker stopped for a long while: SLAM_ONLY holds without HALT as the boom moves."""
    from gateway.ipc.records import MODES

    row = Row(f"marker stopped for {seconds:.0f} s", "SLAM_ONLY throughout, no HALT")
    row.mode_bound_ms = _source_bound("marker")(run.cfg)
    if run.wait_mode("FUSED", 60) is None:
        row.why.append("never FUSED")
    t0 = time.monotonic()
    run.client.fault(stop_marker=True)
    time.sleep(seconds)
    window = run.watch.since(t0)
    run.client.fault(stop_marker=False)
    row.mode_ms = _first(window, t0, lambda s: s[1] == MODES.index("SLAM_ONLY"))
    after = [s for s in window if row.mode_ms is not None and (s[0] - t0) * 1e3 >= row.mode_ms]
    halts = sum(1 for a, b in zip(after, after[1:], strict=False) if b[1] == 0 and a[1] != 0)
    moving = sum(1 for s in after if not s[2]) / max(1, len(after))
    row.note = f"valves open {100 * moving:.0f} % of the time"
    if row.mode_ms is None:
        row.why.append("never SLAM_ONLY")
    if halts:
        row.why.append(f"{halts} HALT episodes")
    t1 = time.monotonic()
    back = run.wait_mode("FUSED", 60)
    row.recovery_s = None if back is None else time.monotonic() - t1
    return row


# -- output ---------------------------------------------------------------------------------
COLUMNS = (
    "fault",
    "expected",
    "time to mode [ms]",
    "bound [ms]",
    "after estimate gone [ms]",
    "bound [ms] ",
    "valves zero at controller [ms]",
    "valves bound [ms]",
    "recovery [s]",
    "restarts",
    "pass",
    "notes",
)


def _fmt(v: float | None, digits: int = 0) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def row_cells(r: Row) -> list[str]:
    return [
        r.fault,
        r.expect,
        _fmt(r.mode_ms),
        _fmt(r.mode_bound_ms),
        _fmt(r.after_gone_ms, 1),
        _fmt(r.after_gone_bound_ms, 1),
        _fmt(r.valves_ms),
        _fmt(r.valves_bound_ms),
        _fmt(r.recovery_s, 1),
        r.restarts or "0",
        "PASS" if r.passed else "FAIL",
        "; ".join([*r.why, *r.late, r.note] if r.note else [*r.why, *r.late]),
    ]


def write_table(rows: list[Row], out: Path, header: str) -> tuple[Path, Path]:
    from gateway.calibration.files import write_text_atomic

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow(row_cells(r))
    csv_path = write_text_atomic(out / "faults.csv", buf.getvalue())
    lines = [header, "", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(c.replace("|", "/") for c in row_cells(r)) + " |")
    lines.append("")
    lines.append(f"{sum(r.passed for r in rows)} of {len(rows)} rows pass.")
    md_path = write_text_atomic(out / "faults.md", "\n".join(lines) + "\n")
    return md_path, csv_path


def run_faults(
    base: dict[str, Any],
    out: Path,
    camera: str = "mock",
    only: list[str] | None = None,
    recover_timeout_s: float = 60.0,
    baseline_s: float = 0.0,
    hold_s: float = 0.0,
    log: Callable[[str], None] = print,
) -> list[Row]:
    out.mkdir(parents=True, exist_ok=True)
    selected = [f for f in faults() if only is None or f.name in only]
    rows: list[Row] = []
    if selected or baseline_s or hold_s:
        run = Run(base, camera, out, "main")
        try:
            run.start_moving()
            if baseline_s:
                rows.append(baseline_row(run, baseline_s))
                log(" | ".join(row_cells(rows[-1])))
            if hold_s:
                rows.append(hold_row(run, hold_s))
                log(" | ".join(row_cells(rows[-1])))
            for fault in selected:
                rows.append(measure(run, fault, recover_timeout_s))
                log(" | ".join(row_cells(rows[-1])))
        finally:
            run.close()
    if only is None or any(name in only for name in TERMINAL):
        for r in terminal_rows(base, camera, out):
            if only is None or r.fault in only:
                rows.append(r)
                log(" | ".join(row_cells(r)))
    return rows


def fault_names() -> list[str]:
    return [f.name for f in faults()] + list(TERMINAL)


def cmd_faults(args: argparse.Namespace) -> int:
    from gateway.config import default_config_path, load_yaml

    path = Path(args.config) if args.config else default_config_path()
    base = load_yaml(path.read_text())
    only = [s.strip() for s in args.only.split(",")] if args.only else None
    unknown = [n for n in only or () if n not in fault_names()]
    if unknown:
        print(f"unknown fault(s) {unknown}; known: {', '.join(fault_names())}", file=sys.stderr)
        return 2
    out = Path(args.out)
    t0 = time.monotonic()
    rows = run_faults(base, out, args.camera, only, args.recover_timeout, args.baseline, args.hold)
    header = (
        f"Fault table: `hdlr-gateway sim scenario faults` on {path.name}, eye-in-hand source "
        f"{'the mock (sim_camera)' if args.camera == 'mock' else 'the rendered stereo camera + VO'}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {time.monotonic() - t0:.0f} s."
    )
    md, csv_path = write_table(rows, out, header)
    print(f"wrote {md} and {csv_path}: {sum(r.passed for r in rows)} of {len(rows)} rows pass")
    return 0 if all(r.passed for r in rows) else 1


def register(scenarios: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = scenario_parser(
        scenarios,
        "faults",
        "inject each fault into the running gateway's embedded simulation; write the fault table",
        __doc__,
    )
    p.add_argument("--out", required=True, help="directory for faults.md, faults.csv and the gateway logs")
    p.add_argument("--config", help="base config (default: the bundled default.yaml); ports are replaced")
    p.add_argument("--camera", choices=("mock", "rendered"), default="mock", help="the eye-in-hand source")
    p.add_argument("--only", help="comma-separated fault names (default: all)")
    p.add_argument("--recover-timeout", type=float, default=60.0, help="seconds to wait for FUSED after a fault")
    p.add_argument("--baseline", type=float, default=0.0, help="first a no-fault run of this many seconds")
    p.add_argument("--hold", type=float, default=0.0, help="and a marker-stopped run of this many seconds")
    p.set_defaults(func=cmd_faults)
    return p
