"""systemd integration: sd_notify datagrams, the heartbeat-driven watchdog, the unit file."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import uuid
from pathlib import Path

import pytest

from gateway.runtime.systemd_notify import SystemdNotifier, WatchdogFeeder, watchdog_interval_s

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "hdlr-gateway.service"


# --------------------------------------------------------------------------- helpers
@pytest.fixture
def path_socket(monkeypatch):
    # A short directory: AF_UNIX paths are limited to 107 bytes.
    d = tempfile.mkdtemp(prefix="sdn-")
    path = os.path.join(d, "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    yield srv, path
    srv.close()
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def abstract_socket(monkeypatch):
    name = f"hdlr-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name)
    srv.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    yield srv, name
    srv.close()


def _no_more(srv: socket.socket) -> bool:
    srv.settimeout(0.05)
    try:
        srv.recv(4096)
    except TimeoutError:
        return True
    return False


# --------------------------------------------------------------------------- notifier
def test_path_socket_messages_arrive_exactly(path_socket):
    srv, _ = path_socket
    n = SystemdNotifier()
    assert n.enabled
    assert n.ready("core loop running at 1000 Hz")
    assert srv.recv(4096) == b"READY=1\nSTATUS=core loop running at 1000 Hz\n"
    assert n.status("degraded: camera lost")
    assert srv.recv(4096) == b"STATUS=degraded: camera lost\n"
    assert n.watchdog()
    assert srv.recv(4096) == b"WATCHDOG=1\n"
    assert n.stopping()
    assert srv.recv(4096) == b"STOPPING=1\n"
    assert n.notify(STATUS="fault", ERRNO=5)
    assert srv.recv(4096) == b"STATUS=fault\nERRNO=5\n"
    assert n.extend_timeout(2.5)
    assert srv.recv(4096) == b"EXTEND_TIMEOUT_USEC=2500000\n"
    assert n.sent == 6 and _no_more(srv)
    n.close()


def test_abstract_socket(abstract_socket):
    srv, name = abstract_socket
    n = SystemdNotifier()
    assert n.enabled and n.address_text == "@" + name
    assert n.ready()
    assert srv.recv(4096) == b"READY=1\n"
    assert n.watchdog()
    assert srv.recv(4096) == b"WATCHDOG=1\n"


def test_values_cannot_inject_lines(path_socket):
    srv, _ = path_socket
    n = SystemdNotifier()
    assert n.notify(status="a\nREADY=1", stopping=True)
    assert srv.recv(4096) == b"STATUS=a READY=1\nSTOPPING=1\n"


def test_no_socket_disabled_and_silent(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = SystemdNotifier()
    assert not n.enabled
    assert n.notify(READY=1) is False
    assert n.ready("x") is False and n.watchdog() is False and n.stopping() is False
    assert "NOTIFY_SOCKET" in n.last_error


@pytest.mark.parametrize("value", ["", "relative/path", "@", "vsock:2:1234"])
def test_unusable_addresses_disabled(monkeypatch, value):
    monkeypatch.setenv("NOTIFY_SOCKET", value)
    n = SystemdNotifier()
    assert not n.enabled
    assert n.watchdog() is False


def test_dead_socket_never_raises(monkeypatch, tmp_path):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "gone.sock"))
    n = SystemdNotifier()
    assert n.enabled
    assert n.ready("x") is False
    assert n.last_error and "FileNotFoundError" in n.last_error
    assert n.watchdog() is False  # and again, after the socket was reset


def test_receiver_going_away_then_coming_back(path_socket):
    srv, path = path_socket
    n = SystemdNotifier()
    assert n.watchdog()
    srv.close()
    os.unlink(path)
    assert n.watchdog() is False
    srv2 = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv2.bind(path)
    srv2.settimeout(2.0)
    try:
        assert n.watchdog()
        assert srv2.recv(4096) == b"WATCHDOG=1\n"
    finally:
        srv2.close()


def test_explicit_address_overrides_env(monkeypatch, abstract_socket):
    srv, name = abstract_socket
    monkeypatch.setenv("NOTIFY_SOCKET", "/nonexistent/elsewhere")
    n = SystemdNotifier("@" + name)
    assert n.status("hi")
    assert srv.recv(4096) == b"STATUS=hi\n"


# --------------------------------------------------------------------------- interval
def test_watchdog_interval(monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert watchdog_interval_s() == 2.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval_s() == 2.0


def test_watchdog_pid_mismatch(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert watchdog_interval_s() is None


@pytest.mark.parametrize("usec,pid", [("0", None), ("-5", None), ("abc", None), ("100", "x")])
def test_watchdog_interval_invalid(usec, pid):
    env = {"WATCHDOG_USEC": usec}
    if pid is not None:
        env["WATCHDOG_PID"] = pid
    assert watchdog_interval_s(env) is None


# --------------------------------------------------------------------------- feeder
class FakeNotifier:
    enabled = True
    last_error = None

    def __init__(self) -> None:
        self.pings: list[int] = []
        self.ok = True

    def watchdog(self) -> bool:
        self.pings.append(1)
        return self.ok


class Beat:
    def __init__(self) -> None:
        self.value = 0

    def __call__(self) -> int:
        return self.value


def test_feeder_pings_only_when_heartbeat_advanced_and_rate_limited():
    notifier, beat = FakeNotifier(), Beat()
    f = WatchdogFeeder(notifier, beat, interval_s=2.0)  # ping period 1.0 s
    assert f.enabled and f.ping_period_s == 1.0
    assert f.poll(0.0) is False  # first read: baseline only
    assert f.poll(0.5) is False  # no advance
    beat.value = 500
    assert f.poll(0.6) is True  # advanced, never pinged before
    beat.value = 900
    assert f.poll(1.0) is False  # advanced, but only 0.4 s since the ping
    assert f.poll(1.59) is False
    assert f.poll(1.6) is True  # 1.0 s after the ping, advanced since it
    # the loop stalls: the timer alone must never ping
    for t in (2.6, 3.0, 5.0, 10.0):
        assert f.poll(t) is False
    assert f.stalled_for_s(10.0) == pytest.approx(10.0 - 1.0)
    beat.value = 901  # the loop resumes
    assert f.poll(10.1) is True
    assert len(notifier.pings) == 3 and f.pings == 3


def test_feeder_counts_a_reset_counter_as_alive():
    notifier, beat = FakeNotifier(), Beat()
    beat.value = 10_000
    f = WatchdogFeeder(notifier, beat, interval_s=2.0)
    f.poll(0.0)
    beat.value = 3  # core process restarted with a fresh counter
    assert f.poll(1.0) is True


def test_feeder_send_failure_is_retried_and_never_raises():
    notifier, beat = FakeNotifier(), Beat()
    f = WatchdogFeeder(notifier, beat, interval_s=2.0)
    f.poll(0.0)
    beat.value = 1
    notifier.ok = False
    assert f.poll(1.0) is False
    notifier.ok = True
    assert f.poll(1.1) is True  # not rate-limited by the failed attempt

    def broken() -> int:
        raise RuntimeError("shared memory gone")

    g = WatchdogFeeder(notifier, broken, interval_s=2.0)
    assert g.poll(0.0) is False and "shared memory gone" in g.last_error


def test_feeder_disabled_without_interval_or_socket(monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    beat = Beat()
    f = WatchdogFeeder(FakeNotifier(), beat)
    assert not f.enabled
    beat.value = 5
    assert f.poll(0.0) is False and f.poll(100.0) is False
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    g = WatchdogFeeder(SystemdNotifier(), beat, interval_s=2.0)
    assert not g.enabled and g.poll(0.0) is False


def test_feeder_end_to_end_on_real_socket(path_socket, monkeypatch):
    srv, _ = path_socket
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    beat = Beat()
    f = WatchdogFeeder(SystemdNotifier(), beat)
    assert f.interval_s == 2.0
    f.poll(0.0)
    beat.value = 1
    assert f.poll(0.1)
    assert srv.recv(4096) == b"WATCHDOG=1\n"
    assert not f.poll(0.2) and _no_more(srv)


# --------------------------------------------------------------------------- unit file
def _unit_entries(text: str) -> dict[tuple[str, str], list[str]]:
    entries: dict[tuple[str, str], list[str]] = {}
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not an assignment: {raw!r}"
        entries.setdefault((section, key.strip()), []).append(value.strip())
    return entries


def test_shipped_unit_contents():
    e = _unit_entries(UNIT.read_text())
    s = lambda key: e.get(("Service", key), [None])[-1]  # noqa: E731
    assert s("Type") == "notify"
    assert s("NotifyAccess") == "main"
    assert s("ExecStart") == "/usr/local/bin/hdlr-gateway run --config /etc/hdlr-gateway/config.yaml"
    assert ("Service", "ExecReload") not in e  # reload is the Zenoh command
    assert s("Restart") == "on-failure"
    assert s("WatchdogSec") == "2s"
    assert s("KillMode") == "mixed"
    assert s("LimitRTPRIO") == "90"
    assert s("LimitMEMLOCK") == "infinity"
    assert s("NoNewPrivileges") == "yes"
    assert s("ProtectSystem") == "strict"
    assert s("ProtectHome") == "yes"
    assert s("PrivateTmp") == "yes"
    assert s("CapabilityBoundingSet") == ""
    assert s("AmbientCapabilities") == ""
    assert s("RestrictRealtime") == "no"  # SCHED_FIFO must remain possible
    assert s("PrivateDevices") in (None, "no")  # would hide CAN/serial adapters, cameras
    assert ("Service", "ProtectClock") not in e  # implies a device allow-list
    assert ("Service", "CPUSchedulingPolicy") not in e  # only the core loop is FIFO
    assert set(s("RestrictAddressFamilies").split()) == {
        "AF_UNIX",
        "AF_INET",
        "AF_INET6",
        "AF_CAN",
        "AF_NETLINK",
    }
    assert s("StateDirectory") == "hdlr-gateway"
    assert s("User") == "hdlr"
    assert e[("Install", "WantedBy")] == ["multi-user.target"]


def _verify_copy(tmp_path: Path, text: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "hdlr-gateway"
    exe_path = str(exe) if exe.is_file() and os.access(exe, os.X_OK) else "/bin/true"
    lines = []
    for line in text.splitlines():
        if line.startswith("ExecStart="):
            line = line.replace("/usr/local/bin/hdlr-gateway", exe_path, 1)
        elif line.startswith(("User=", "Group=")):
            continue  # the hdlr account does not exist on a build machine
        lines.append(line)
    copy = tmp_path / "hdlr-gateway.service"
    copy.write_text("\n".join(lines) + "\n")
    return subprocess.run(
        ["systemd-analyze", "verify", str(copy)],
        capture_output=True,
        text=True,
        timeout=30,
        env={**os.environ, "SYSTEMD_LOG_COLOR": "0", "SYSTEMD_PAGER": ""},
    )


_BAD_WORDS = ("Unknown key", "Failed", "Unknown section", "ignoring", "not executable", "Invalid", "Unknown lvalue")


@pytest.mark.timeout(40)
def test_systemd_analyze_verify(tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed on this machine")
    proc = _verify_copy(tmp_path, UNIT.read_text())
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    bad = [ln for ln in out.splitlines() if any(w in ln for w in _BAD_WORDS)]
    assert not bad, out


@pytest.mark.timeout(40)
def test_systemd_analyze_verify_detects_mistakes(tmp_path):
    """Control: the check above would notice a misspelt directive."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed on this machine")
    text = UNIT.read_text().replace("WatchdogSec=2s", "WatchdogSecs=2s")
    proc = _verify_copy(tmp_path, text)
    out = proc.stdout + proc.stderr
    assert "Unknown key" in out and "WatchdogSecs" in out


@pytest.mark.timeout(20)
def test_syscall_filter_keeps_realtime_calls():
    """SystemCallFilter=@system-service ~@privileged still allows what realtime.py needs."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed on this machine")
    proc = subprocess.run(
        ["systemd-analyze", "syscall-filter", "--no-pager"],
        capture_output=True,
        text=True,
        timeout=15,
    )
    assert proc.returncode == 0, proc.stderr
    groups: dict[str, list[str]] = {}
    current = None
    for line in proc.stdout.splitlines():
        if line.startswith("@"):
            current = line.split()[0]
            groups[current] = []
        elif current and line.strip() and not line.strip().startswith("#"):
            groups[current].append(line.split()[0])

    def expand(group: str) -> set[str]:
        out: set[str] = set()
        for item in groups.get(group, []):
            out |= expand(item) if item.startswith("@") else {item}
        return out

    allowed = expand("@system-service") - expand("@privileged")
    for call in (
        "sched_setscheduler",
        "sched_getscheduler",
        "sched_setaffinity",
        "mlockall",
        "munlockall",
        "clock_nanosleep",
        "memfd_create",
        "clone3",
        "socket",
        "sendto",
    ):
        assert call in allowed, call


# --------------------------------------------------------------------------- W^X
_MDWE_CHILD = textwrap.dedent(
    """
    import ctypes, mmap, sys
    libc = ctypes.CDLL(None, use_errno=True)
    PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
    if libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
        print("NO-MDWE", ctypes.get_errno()); sys.exit(0)
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        print("W+X mapping was allowed: MDWE not effective"); sys.exit(3)
    except OSError:
        pass
    import importlib
    have = {}
    for name in ("numpy", "scipy.linalg", "cv2", "yaml", "pydantic", "can", "canopen",
                 "pymodbus", "zenoh"):
        try:
            have[name] = importlib.import_module(name)
        except ImportError:
            pass
    np = have.get("numpy")
    if np is not None:
        a = np.random.default_rng(0).random((64, 64))
        np.linalg.svd(a)
        if "scipy.linalg" in have:
            have["scipy.linalg"].inv(a)
        if "cv2" in have:
            cv2 = have["cv2"]
            img = (a * 255).astype(np.uint8)
            cv2.GaussianBlur(img, (5, 5), 1.0)
            cv2.ORB_create().detectAndCompute(cv2.resize(img, (320, 240)), None)
    # a ctypes callback needs a libffi closure (static trampolines keep it W^X-clean)
    CMP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int))
    arr = (ctypes.c_int * 4)(3, 1, 4, 2)
    libc.qsort(arr, 4, ctypes.sizeof(ctypes.c_int), CMP(lambda x, y: x[0] - y[0]))
    assert list(arr) == [1, 2, 3, 4]
    if "zenoh" in have:
        z = have["zenoh"]
        conf = z.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        s = z.open(conf)
        s.put("hdlr/test/mdwe", "x")
        s.close()
    print("OK", sorted(have))
    """
)


@pytest.mark.timeout(60)
def test_dependency_stack_runs_with_memory_deny_write_execute():
    """The unit sets MemoryDenyWriteExecute=yes; check the installed stack tolerates W^X.

    The kernel's PR_SET_MDWE (Linux >= 6.3) refuses W+X mappings and making memory
    executable, as the unit's seccomp filter does; run in a child, never in pytest.
    """
    proc = subprocess.run(
        [sys.executable, "-c", _MDWE_CHILD],
        capture_output=True,
        text=True,
        timeout=50,
        cwd=REPO,
    )
    out = proc.stdout + proc.stderr
    if proc.stdout.startswith("NO-MDWE"):
        pytest.skip(f"kernel has no PR_SET_MDWE (Linux < 6.3): {proc.stdout.strip()}")
    assert proc.returncode == 0 and proc.stdout.startswith("OK"), out
