"""Ask the kernel for real-time treatment of the core-loop process, and say what it gave.

``apply_realtime`` requests SCHED_FIFO at a priority, ``mlockall(MCL_CURRENT|MCL_FUTURE)``
and optionally a CPU affinity.  A refusal never raises: the loop carries on with what it
got, and :class:`RealtimeReport` says, once per refusal and in words a field engineer can
act on, what was refused and how to grant it (the systemd unit's ``LimitRTPRIO=`` and
``LimitMEMLOCK=``, or the capabilities ``CAP_SYS_NICE`` / ``CAP_IPC_LOCK``).

Call it from the core process's main thread before it starts any other thread: on Linux
the scheduling policy belongs to the calling thread, and threads created later inherit it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno as errno_mod
import os
import platform
import resource
from dataclasses import dataclass, field

__all__ = ["RealtimeReport", "apply_realtime", "drop_realtime"]

CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23

if platform.machine().lower().startswith(("ppc", "powerpc", "sparc", "alpha")):
    MCL_CURRENT, MCL_FUTURE = 0x2000, 0x4000
else:  # x86, x86-64, arm, aarch64, riscv, ... (asm-generic)
    MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RealtimeReport:
    sched_fifo: bool
    priority: int | None
    memory_locked: bool
    cpu_affinity: list[int] | None
    messages: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line for the log / health detail."""
        sched = f"SCHED_FIFO {self.priority}" if self.sched_fifo else "SCHED_OTHER"
        mem = "memory locked" if self.memory_locked else "memory not locked"
        cpus = f"CPUs {','.join(map(str, self.cpu_affinity))}" if self.cpu_affinity is not None else "CPUs not pinned"
        return f"{sched}, {mem}, {cpus}"


# --------------------------------------------------------------------------- helpers
_libc: ctypes.CDLL | None = None


def _get_libc() -> ctypes.CDLL:
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c")
        try:
            _libc = ctypes.CDLL(name, use_errno=True)
        except OSError:
            _libc = ctypes.CDLL(None, use_errno=True)
    return _libc


def _mlockall(flags: int) -> int:
    """``mlockall(flags)``; 0 on success, else the errno."""
    libc = _get_libc()
    ctypes.set_errno(0)
    if libc.mlockall(ctypes.c_int(flags)) == 0:
        return 0
    return ctypes.get_errno() or errno_mod.EPERM


def _munlockall() -> int:
    libc = _get_libc()
    ctypes.set_errno(0)
    if libc.munlockall() == 0:
        return 0
    return ctypes.get_errno() or errno_mod.EPERM


def _has_capability(bit: int) -> bool:
    """Whether the effective capability set holds ``bit`` (from /proc/self/status)."""
    try:
        # Binary: no codec import, which could fail after privileges were dropped.
        with open("/proc/self/status", "rb") as fh:
            for line in fh:
                if line.startswith(b"CapEff:"):
                    return bool(int(line.split()[1], 16) >> bit & 1)
    except Exception:  # noqa: BLE001 - a probe, never fatal
        pass
    return os.geteuid() == 0


def _fmt_limit(value: int, unit_bytes: bool = False) -> str:
    if value == resource.RLIM_INFINITY:
        return "unlimited"
    if unit_bytes:
        if value >= 1 << 20 and value % (1 << 20) == 0:
            return f"{value >> 20} MiB"
        if value >= 1 << 10 and value % (1 << 10) == 0:
            return f"{value >> 10} KiB"
        return f"{value} bytes"
    return str(value)


def _strerror(exc: OSError) -> str:
    if exc.errno is not None:
        return os.strerror(exc.errno)
    return str(exc) or type(exc).__name__


def _current_fifo_priority() -> int | None:
    try:
        policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        if policy == os.SCHED_FIFO:
            return int(os.sched_getparam(0).sched_priority)
    except OSError:
        pass
    return None


# --------------------------------------------------------------------------- steps
def _apply_affinity(cpus: list[int], messages: list[str]) -> list[int] | None:
    wanted = sorted({int(c) for c in cpus})
    try:
        os.sched_setaffinity(0, wanted)
    except (OSError, ValueError, OverflowError) as exc:
        reason = _strerror(exc) if isinstance(exc, OSError) else str(exc)
        try:
            allowed = ",".join(map(str, sorted(os.sched_getaffinity(0))))
        except OSError:
            allowed = "?"
        messages.append(
            f"CPU affinity {','.join(map(str, wanted))} refused ({reason}): running on "
            f"CPUs {allowed}; the configured CPUs must exist and be allowed to the service "
            "(check CPUAffinity=/AllowedCPUs= and isolcpus)"
        )
        return None
    return sorted(os.sched_getaffinity(0))


def _apply_mlock(messages: list[str]) -> bool:
    soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    limit = _fmt_limit(soft, unit_bytes=True)
    if soft != resource.RLIM_INFINITY and not _has_capability(CAP_IPC_LOCK):
        # MCL_FUTURE under a finite limit makes every allocation past the limit fail
        # (MemoryError far from here), which is worse than paging: do not lock.
        messages.append(
            f"mlockall skipped: RLIMIT_MEMLOCK is {limit} and the process lacks "
            "CAP_IPC_LOCK; locking current and future memory under a finite limit would "
            "make later allocations fail. Memory may be paged out (latency spikes); "
            "set LimitMEMLOCK=infinity in the unit"
        )
        return False
    try:
        err = _mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        messages.append(f"mlockall unavailable ({exc}): memory may be paged out (latency spikes)")
        return False
    if err:
        messages.append(
            f"mlockall(MCL_CURRENT|MCL_FUTURE) refused ({os.strerror(err)}): memory may "
            "be paged out (latency spikes); set LimitMEMLOCK=infinity in the unit or grant "
            f"CAP_IPC_LOCK (RLIMIT_MEMLOCK is {limit})"
        )
        return False
    return True


def _apply_fifo(priority: int, messages: list[str]) -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        text = (
            f"SCHED_FIFO priority {priority} refused ({_strerror(exc)}): running with "
            f"SCHED_OTHER; grant LimitRTPRIO={priority} in the unit or CAP_SYS_NICE "
            f"(RLIMIT_RTPRIO is {_fmt_limit(soft)})"
        )
        if _has_capability(CAP_SYS_NICE):
            text += (
                "; the process already has CAP_SYS_NICE, so the kernel's real-time group "
                "scheduling (cpu.rt_runtime_us of this cgroup is 0) or the container "
                "forbids it"
            )
        messages.append(text)
        return False
    except (OSError, OverflowError, ValueError, TypeError) as exc:
        reason = _strerror(exc) if isinstance(exc, OSError) else str(exc)
        try:
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            valid = f"; valid SCHED_FIFO priorities are {lo}..{hi}, fix the configured priority"
        except OSError:
            valid = ""
        messages.append(f"SCHED_FIFO priority {priority} refused ({reason}): running with SCHED_OTHER" + valid)
        return False
    return True


# --------------------------------------------------------------------------- API
def apply_realtime(
    priority: int | None,
    lock_memory: bool,
    cpu_affinity: list[int] | None = None,
) -> RealtimeReport:
    """Request SCHED_FIFO ``priority`` (``None``: do not ask), ``mlockall`` and affinity.

    Never raises for a refusal.  The report gives what the process actually has afterwards:
    ``sched_fifo``/``priority`` read back from the kernel (with ``priority=None`` they
    describe the inherited policy), ``cpu_affinity`` the pinned CPUs or ``None`` when not
    requested or refused.
    """
    messages: list[str] = []

    affinity: list[int] | None = None
    if cpu_affinity is not None:
        affinity = _apply_affinity(list(cpu_affinity), messages)

    locked = _apply_mlock(messages) if lock_memory else False

    if priority is not None:
        _apply_fifo(priority, messages)
    current = _current_fifo_priority()

    return RealtimeReport(
        sched_fifo=current is not None,
        priority=current,
        memory_locked=locked,
        cpu_affinity=affinity,
        messages=messages,
    )


def drop_realtime(unlock_memory: bool = True) -> bool:
    """Return the calling thread to SCHED_OTHER (and ``munlockall``); ``True`` if clean.

    Lowering one's own policy needs no privilege.  Never raises.
    """
    ok = True
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        ok = False
    if unlock_memory:
        try:
            ok = _munlockall() == 0 and ok
        except (OSError, AttributeError):
            ok = False
    return ok


def _own_thread_ids() -> list[int]:
    """This process's threads as they are now (0, the calling thread, where /proc is not there)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def nice_all_threads(nice: int) -> list[str]:
    """The CFS niceness ``nice`` for every thread of this process as it is now, and so for
    the calling thread's later children (Linux keeps a niceness per thread).  Never raises;
    returns what the kernel refused, in words."""
    for tid in _own_thread_ids():
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except ProcessLookupError:
            continue
        except (OSError, ValueError) as exc:
            return [
                f"niceness {nice} refused ({exc}): running at the inherited niceness; grant CAP_SYS_NICE or LimitNICE"
            ]
    return []


def fifo_all_threads(priority: int) -> list[str]:
    """SCHED_FIFO ``priority`` for every thread of this process as it is now (the asyncio
    loop, Zenoh's and python-can's threads), plus the calling thread's later children.

    Called once start-up is over: importing and building drivers at a real-time priority
    would starve every ordinary process (the core's own start-up among them) for seconds.
    Never raises; returns what the kernel refused, in words (said once by the caller).
    """
    messages: list[str] = []
    refused = 0
    for tid in _own_thread_ids():
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            continue  # a thread that ended meanwhile
        except (OSError, ValueError) as exc:
            refused += 1
            if refused == 1:
                messages.append(
                    f"SCHED_FIFO priority {priority} refused ({exc}): running with SCHED_OTHER; "
                    f"grant LimitRTPRIO={priority} in the unit or CAP_SYS_NICE"
                )
    return messages
