"""Real-time requests: granted and refused paths.

Every call that could really change the scheduling policy, memory locking or CPU affinity
runs in a child interpreter (subprocess.run waits for it, or kills it on timeout), so the
pytest process itself never becomes SCHED_FIFO.  In-process tests only exercise refusals
with the system call replaced by a fake.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from gateway.runtime import realtime
from gateway.runtime.realtime import RealtimeReport, apply_realtime

REPO = Path(__file__).resolve().parents[1]

PRELUDE = textwrap.dedent(
    f"""
    import dataclasses, json, os, resource, sys
    sys.path.insert(0, {str(REPO)!r})
    from gateway.runtime.realtime import apply_realtime, drop_realtime

    def vmlck_kb():
        for line in open("/proc/self/status"):
            if line.startswith("VmLck:"):
                return int(line.split()[1])
        return None

    def state():
        return {{
            "policy": os.sched_getscheduler(0),
            "prio": os.sched_getparam(0).sched_priority,
            "vmlck_kb": vmlck_kb(),
            "affinity": sorted(os.sched_getaffinity(0)),
        }}

    def emit(**kw):
        print("RESULT " + json.dumps(kw))
    """
)


def run_child(body: str, timeout: float = 8.0) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", PRELUDE + textwrap.dedent(body)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, proc.stdout + proc.stderr
    return json.loads(lines[-1][len("RESULT ") :])


def _fifo_permitted(priority: int) -> bool:
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return realtime._has_capability(realtime.CAP_SYS_NICE) or (soft == resource.RLIM_INFINITY or soft >= priority)


@pytest.fixture(autouse=True)
def pytest_process_stays_sched_other():
    before = os.sched_getscheduler(0)
    yield
    assert os.sched_getscheduler(0) == before == os.SCHED_OTHER


# --------------------------------------------------------------------------- granted
def test_granted_in_child_and_dropped_again():
    if not _fifo_permitted(10):
        pytest.skip("this user may not use SCHED_FIFO (no CAP_SYS_NICE, RLIMIT_RTPRIO < 10)")
    out = run_child(
        """
        cpu = sorted(os.sched_getaffinity(0))[0]
        r = apply_realtime(10, True, [cpu])
        during = state()
        ok = drop_realtime()
        emit(report=dataclasses.asdict(r), during=during, after=state(), dropped=ok, cpu=cpu)
        """
    )
    r, during, after = out["report"], out["during"], out["after"]
    assert r["messages"] == [], r["messages"]
    assert r["sched_fifo"] is True and r["priority"] == 10
    assert during["policy"] == os.SCHED_FIFO and during["prio"] == 10
    assert r["memory_locked"] is True and during["vmlck_kb"] > 0
    assert r["cpu_affinity"] == [out["cpu"]] == during["affinity"]
    assert out["dropped"] is True
    assert after["policy"] == os.SCHED_OTHER and after["prio"] == 0
    assert after["vmlck_kb"] == 0


def test_priority_none_does_not_ask():
    out = run_child(
        """
        r = apply_realtime(None, False)
        emit(report=dataclasses.asdict(r), after=state())
        """
    )
    assert out["report"] == {
        "sched_fifo": False,
        "priority": None,
        "memory_locked": False,
        "cpu_affinity": None,
        "messages": [],
    }
    assert out["after"]["policy"] == os.SCHED_OTHER


# --------------------------------------------------------------------------- refused
def test_kernel_refuses_impossible_priority_and_cpu():
    out = run_child(
        """
        r = apply_realtime(1000, False, [100000])
        emit(report=dataclasses.asdict(r), after=state())
        """
    )
    r = out["report"]
    assert r["sched_fifo"] is False and r["priority"] is None and r["cpu_affinity"] is None
    assert out["after"]["policy"] == os.SCHED_OTHER
    assert len(r["messages"]) == 2, r["messages"]
    cpu_msg, prio_msg = r["messages"]
    assert cpu_msg.startswith("CPU affinity 100000 refused (")
    assert "running on CPUs" in cpu_msg
    assert prio_msg.startswith("SCHED_FIFO priority 1000 refused (Invalid argument)")
    assert "running with SCHED_OTHER" in prio_msg
    assert "valid SCHED_FIFO priorities are 1..99" in prio_msg


def test_kernel_refuses_unprivileged_user():
    """A real refusal: RLIMIT_RTPRIO=0, small RLIMIT_MEMLOCK, no capabilities."""
    out = run_child(
        """
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 * 1024, 64 * 1024))
        if os.geteuid() == 0:
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)  # nobody: all capabilities are dropped
        caps = [l for l in open("/proc/self/status") if l.startswith("CapEff:")][0]
        r = apply_realtime(80, True)
        emit(report=dataclasses.asdict(r), after=state(), capeff=caps.split()[1])
        """
    )
    if int(out["capeff"], 16) >> realtime.CAP_SYS_NICE & 1:
        pytest.skip("child kept CAP_SYS_NICE; cannot provoke a refusal here")
    r = out["report"]
    assert r["sched_fifo"] is False and r["priority"] is None
    assert r["memory_locked"] is False
    assert out["after"]["policy"] == os.SCHED_OTHER and out["after"]["vmlck_kb"] == 0
    assert len(r["messages"]) == 2, r["messages"]
    mem_msg, prio_msg = r["messages"]
    assert prio_msg.startswith(
        "SCHED_FIFO priority 80 refused (Operation not permitted): running with "
        "SCHED_OTHER; grant LimitRTPRIO=80 in the unit or CAP_SYS_NICE"
    )
    assert "RLIMIT_RTPRIO is 0" in prio_msg
    assert mem_msg.startswith("mlockall skipped: RLIMIT_MEMLOCK is 64 KiB")
    assert "LimitMEMLOCK=infinity" in mem_msg


def test_refusal_via_patched_sched_setscheduler(monkeypatch):
    calls = []

    def refuse(pid, policy, param):
        calls.append((pid, policy, param.sched_priority))
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_has_capability", lambda bit: False)
    r = apply_realtime(80, False)
    assert calls == [(0, os.SCHED_FIFO, 80)]
    assert isinstance(r, RealtimeReport)
    assert (r.sched_fifo, r.priority, r.memory_locked, r.cpu_affinity) == (
        False,
        None,
        False,
        None,
    )
    assert len(r.messages) == 1
    assert r.messages[0].startswith(
        "SCHED_FIFO priority 80 refused (Operation not permitted): running with "
        "SCHED_OTHER; grant LimitRTPRIO=80 in the unit or CAP_SYS_NICE (RLIMIT_RTPRIO is "
    )
    assert r.summary() == "SCHED_OTHER, memory not locked, CPUs not pinned"


def test_refusal_despite_capability_points_at_cgroup(monkeypatch):
    def refuse(pid, policy, param):
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_has_capability", lambda bit: True)
    r = apply_realtime(50, False)
    assert len(r.messages) == 1 and "cpu.rt_runtime_us" in r.messages[0]


def test_mlockall_failure_reported(monkeypatch):
    locked = []
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: locked.append(flags) or errno.ENOMEM)
    monkeypatch.setattr(realtime, "_has_capability", lambda bit: True)
    r = apply_realtime(None, True)
    assert locked == [realtime.MCL_CURRENT | realtime.MCL_FUTURE]
    assert r.memory_locked is False
    assert len(r.messages) == 1
    assert r.messages[0].startswith(
        "mlockall(MCL_CURRENT|MCL_FUTURE) refused (Cannot allocate memory): memory may be "
        "paged out (latency spikes); set LimitMEMLOCK=infinity in the unit or grant "
        "CAP_IPC_LOCK (RLIMIT_MEMLOCK is "
    )


def test_finite_memlock_without_capability_skips_mlockall(monkeypatch):
    monkeypatch.setattr(realtime, "_has_capability", lambda bit: False)
    monkeypatch.setattr(realtime.resource, "getrlimit", lambda which: (8 << 20, 8 << 20))

    def must_not_lock(flags):
        raise AssertionError("mlockall must not be called under a finite limit")

    monkeypatch.setattr(realtime, "_mlockall", must_not_lock)
    r = apply_realtime(None, True)
    assert r.memory_locked is False
    assert len(r.messages) == 1 and "RLIMIT_MEMLOCK is 8 MiB" in r.messages[0]


def test_never_raises_on_odd_priority(monkeypatch):
    def overflow(pid, policy, param):
        raise OverflowError("signed integer is greater than maximum")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", overflow)
    r = apply_realtime(2**40, False)
    assert r.sched_fifo is False and len(r.messages) == 1
    assert "valid SCHED_FIFO priorities are" in r.messages[0]


def test_summary_granted():
    r = RealtimeReport(True, 80, True, [2, 3], [])
    assert r.summary() == "SCHED_FIFO 80, memory locked, CPUs 2,3"


def test_nice_all_threads_sets_every_thread_and_later_ones_inherit_it():
    code = textwrap.dedent(
        """
        import json, os, threading, time
        from gateway.runtime.realtime import nice_all_threads
        stop = threading.Event()
        before = threading.Thread(target=stop.wait, daemon=True)
        before.start()
        msgs = nice_all_threads(7)
        after = threading.Thread(target=stop.wait, daemon=True)
        after.start()
        time.sleep(0.05)
        nices = {t: int(open(f"/proc/self/task/{t}/stat").read().rsplit(")", 1)[1].split()[16])
                 for t in os.listdir("/proc/self/task")}
        print(json.dumps({"msgs": msgs, "nices": sorted(set(nices.values())), "n": len(nices)}))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["msgs"] == [] and r["nices"] == [7] and r["n"] >= 3, r


def test_nice_refused_is_said_not_raised(monkeypatch):
    def refuse(*_a):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(realtime.os, "setpriority", refuse)
    msgs = realtime.nice_all_threads(-5)
    assert len(msgs) == 1 and "niceness -5 refused" in msgs[0] and "CAP_SYS_NICE" in msgs[0]
