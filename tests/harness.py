"""Start a real gateway (its own processes, loopback Zenoh) and watch it like a client would."""

from __future__ import annotations

import collections
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
import zenoh

from gateway.runtime.lifeline import children_of  # the lifecycle tests import it from here

REPO = Path(__file__).resolve().parent.parent
DEFAULT_YAML = REPO / "config" / "default.yaml"


def _free_ports(n: int, kind: int) -> list[int]:
    """``n`` distinct ports of socket type ``kind`` free on 127.0.0.1 now, chosen below the
    kernel's ephemeral range: a simulated device binds them a moment later, and meanwhile
    any socket bound to port 0 (a client's source port) could take an ephemeral one."""
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    rng = random.Random()
    ports: list[int] = []
    for _ in range(1000):
        port = rng.randrange(10000, max(low, 10001))
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        if port not in ports:
            ports.append(port)
        if len(ports) == n:
            return ports
    raise AssertionError(f"no {n} free ports of type {kind} found on 127.0.0.1 below the ephemeral range")


def free_port() -> int:
    """A free TCP port for a server the test starts (Zenoh listener, CAN hub, Modbus)."""
    return _free_ports(1, socket.SOCK_STREAM)[0]


def free_udp_ports(n: int) -> list[int]:
    """Free UDP ports (the simulated Motive's command and data ports)."""
    return _free_ports(n, socket.SOCK_DGRAM)


# The in-process mock of the eye-in-hand source: rendering and tracking at camera rate
# would double the CPU load of every integration test on a 2-core CI machine; the tests of
# the camera path ask for it with ``camera="rendered"``.  The fault table's runs use the same one.
from gateway.scenarios.faults import MOCK_CAMERA  # noqa: E402


def make_config(
    tmp_path: Path, mutate: Callable[[dict], None] | None = None, name: str = "gw.yaml", camera: str = "mock"
) -> tuple[Path, dict]:
    """default.yaml on a free loopback port, with its own simulation segment name, and the
    simulated devices (Motive/NatNet, the CAN bus, the Modbus valve controller) on free
    ports that the drivers are pointed at; the eye-in-hand source is the mock unless
    ``camera="rendered"`` (default.yaml's synthetic stereo camera and VO)."""
    data = yaml.safe_load(DEFAULT_YAML.read_text())
    if camera == "mock":
        data["sources"]["slam"]["driver"] = dict(MOCK_CAMERA)
        # default.yaml's eye-in-hand freshness (350 ms, held 500 ms) is the rendered camera's
        # under load; the mock has none of its latency: a real camera's, as config/hiab033.yaml
        data["sources"]["slam"]["timeout_ms"] = 200
        data["sources"]["slam"].pop("hold_ms", None)
    elif camera != "rendered":
        raise ValueError(f"camera must be 'mock' or 'rendered', got {camera!r}")
    # distinct: the zenoh listener, the CAN hub and the Modbus controller (drawn apart, two
    # could land on one port, which check-config refuses)
    port, can_port, modbus_port = _free_ports(3, socket.SOCK_STREAM)
    data["zenoh"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    data["zenoh"]["multicast_scouting"] = False
    data["sim"]["shm_name"] = f"hdlr-test-{os.getpid()}-{port}"
    marker = data["sources"].get("marker", {}).get("driver", {})
    if marker.get("type") == "natnet":
        command_port, data_port = free_udp_ports(2)
        data["sim"].setdefault("natnet", {}).update({"command_port": command_port, "data_port": data_port})
        marker.update({"server_address": "127.0.0.1", "command_port": command_port, "data_port": data_port})
    encoders = data["encoders"]["driver"]
    if encoders.get("type") == "canopen_encoders" and data["sim"].get("can"):
        encoders["bus"]["port"] = can_port
        data["sim"]["can"]["port"] = can_port
    valves = data["valves"]["driver"]
    if valves.get("type") == "modbus_valves":
        valves["port"] = modbus_port
    data["machine"] = "test"
    if mutate:
        mutate(data)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path, data


def shm_entries(prefix: str = "hdlr") -> set[str]:
    return {p for p in os.listdir("/dev/shm") if p.startswith(prefix)}


def wait_for_port(endpoint: str, timeout: float) -> None:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise AssertionError(f"nothing listens on {endpoint} after {timeout} s{_gateways_said()}") from None
            time.sleep(0.1)


def _gateways_said() -> str:
    """What the gateways this test run started last wrote (a failed wait says why)."""
    parts = []
    for gw in GatewayProcess.started:
        state = "running" if gw.proc.poll() is None else f"exited {gw.proc.returncode}"
        parts.append(f"\n--- {gw.log_path} ({state}):\n{gw.log()[-2000:]}")
    return "".join(parts)


class Probe:
    """A separate Zenoh client session on loopback collecting everything under a root."""

    def __init__(self, endpoint: str, root: str, wait_s: float = 60.0) -> None:
        wait_for_port(endpoint, wait_s)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        self.root = root
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.messages: dict[str, list[tuple[float, dict]]] = collections.defaultdict(list)
        self._sub = self.session.declare_subscriber(f"{root}/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)[len(self.root) + 1 :]
        try:
            msg = json.loads(sample.payload.to_string())
        except ValueError:
            msg = {"_raw": sample.payload.to_bytes()}
        with self.lock:
            self.messages[key].append((time.monotonic(), msg))

    def latest(self, key: str) -> dict | None:
        with self.lock:
            items = self.messages.get(key)
            return items[-1][1] if items else None

    def count(self, key: str) -> int:
        with self.lock:
            return len(self.messages.get(key, ()))

    def since(self, key: str, t: float) -> list[dict]:
        with self.lock:
            return [m for (rt, m) in self.messages.get(key, ()) if rt >= t]

    def clear(self) -> None:
        with self.lock:
            self.messages.clear()

    def wait_for(self, predicate: Callable[[], Any], timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def query(self, key: str, payload: dict | None = None, timeout: float = 5.0) -> tuple[bool, dict]:
        kwargs = {"timeout": timeout}
        if payload is not None:
            kwargs["payload"] = json.dumps(payload)
        for reply in self.session.get(f"{self.root}/{key}", **kwargs):
            if reply.ok is not None:
                return True, json.loads(reply.ok.payload.to_string())
            return False, json.loads(reply.err.payload.to_string())
        raise AssertionError(f"no reply to {key}")

    def close(self) -> None:
        try:
            self._sub.undeclare()
        finally:
            self.session.close()


class GatewayProcess:
    """``hdlr-gateway run`` as a subprocess (the real console entry point)."""

    started: list[GatewayProcess] = []  # the last two, newest last, for the diagnostics of a failed wait

    def __init__(
        self, config: Path, duration: float | None = None, env: dict | None = None, log_dir: Path | None = None
    ) -> None:
        args = [sys.executable, "-m", "gateway.cli", "run", "--config", str(config)]
        if duration is not None:
            args += ["--duration", str(duration)]
        log_dir = log_dir or config.parent
        self.log_path = log_dir / f"{config.stem}.log"
        self._log = open(self.log_path, "wb")
        # The instance locks (one gateway per key root) of a test live beside its config:
        # tests of other runs that share the key root "hdlr/test/..." do not see each other.
        lock_env = {"HDLR_GATEWAY_LOCK_DIR": str(config.parent / "locks")}
        self.proc = subprocess.Popen(
            args, stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO, env={**os.environ, **lock_env, **(env or {})}
        )
        GatewayProcess.started = [*GatewayProcess.started[-1:], self]

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill_all()
            raise AssertionError(
                f"gateway did not stop within {timeout} s after signal {sig}:\n{self.log()[-3000:]}"
            ) from None

    def kill_all(self) -> None:
        for pid in descendants_of(self.proc.pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.stop()
            except AssertionError:
                pass
        self._log.close()


def descendants_of(pid: int) -> list[int]:
    """Children, their children, ... (the simulation's CAN process is a grandchild)."""
    out, todo = [], [pid]
    while todo:
        kids = children_of(todo.pop())
        out += kids
        todo += kids
    return out


def pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except OSError:
        return False


STARTUP_S = 60.0  # five Python processes importing numpy/scipy/zenoh on a loaded 2-core CI machine
# FUSED needs both sources through the fusion's initialisation phase (N_max = 4000 ticks, 4 s at
# 1 kHz) after they first appear; until then the mode is the preferred single source.
UP = {"MARKER_ONLY", "FUSED"}


def endpoint_of(data: dict) -> str:
    return data["zenoh"]["listen"][0]


def root_of(data: dict) -> str:
    return f"hdlr/{data['machine']}/{data['boom']}"


def wait_mode(probe: Probe, modes: set[str], timeout: float) -> dict:
    def check():
        h = probe.latest("health")
        return h if h and h["mode"] in modes else None

    return probe.wait_for(check, timeout, f"health.mode in {modes} (last: {probe.latest('health')})")


def goto_until_driving(probe: Probe, joints: list[float], timeout: float = 20.0) -> None:
    """Command a joint goto and wait until the simulated valve controller's outputs are enabled.

    A HALT drops any motion command (the operator commands again), and on a loaded machine a
    source can drop out for a moment between the command and the first tick: while the
    controller shows idle again, the goto is sent again.  A failure names the modes, HALT
    reasons and valve-driver health seen meanwhile."""
    t0 = time.monotonic()
    deadline = t0 + timeout
    sent = 0
    while time.monotonic() < deadline:
        ok, reply = probe.query("cmd/positioning/goto", {"joints": joints})
        assert ok, reply
        sent += 1
        t_sent = time.monotonic()
        while time.monotonic() < deadline:
            if (probe.latest("sim/truth/joints") or {}).get("valves_enabled"):
                return
            if time.monotonic() - t_sent > 0.5 and (probe.latest("health") or {}).get("controller") == "idle":
                break  # the goto was dropped (by a HALT): command again
            time.sleep(0.02)
    seen = sorted({(h["mode"], tuple(h["halt_reasons"]), h["controller"]) for h in probe.since("health", t0)}, key=str)
    valves = sorted(
        {f"{d.get('state')}: {d.get('detail')}" for h in probe.since("health", t0) if (d := h["drivers"].get("valves"))}
    )
    raise AssertionError(
        f"the valves were not enabled within {timeout} s of a goto (sent {sent} times); "
        f"health (mode, halt reasons, controller) meanwhile: {seen}; valve driver: {valves[-5:]}"
    )
