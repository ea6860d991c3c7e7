"""One gateway per key root and segment name, children that die with their parent.

* ``die_with_parent(sig)`` -- called first thing in every spawned child: the kernel sends
  ``sig`` to the child when the thread that spawned it (the supervisor's main thread) dies,
  however it died (``PR_SET_PDEATHSIG``).  The race where the parent died before the call
  is closed by comparing the parent's pid afterwards.  ``ParentWatch`` is the portable
  second line: a check of ``os.getppid()`` that the children's loops run at a low rate.
* ``InstanceLock`` -- an ``flock`` on a file named after the key root (and one per
  simulator segment name).  A second ``run`` beside a running gateway fails at once with
  "already running" instead of attaching to its devices.  The lock file records the
  shared-memory segments its holder created; whoever takes the lock next knows that holder
  is dead (the kernel released its lock) and reclaims what it left in ``/dev/shm``.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import logging
import multiprocessing
import os
import re
import signal
import tempfile

from gateway.ipc.mailbox import unlink_segment

log = logging.getLogger("hdlr.lifeline")

PR_SET_PDEATHSIG = 1
LOCK_DIR_ENV = "HDLR_GATEWAY_LOCK_DIR"


def _prctl_pdeathsig(sig: int) -> bool:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False  # not Linux: ParentWatch alone


def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel for ``sig`` when the parent dies; True if that was granted.

    If the parent is already gone (it died between spawning us and this call), ``sig`` is
    raised here and now.
    """
    import faulthandler

    # `kill -USR1 <pid>` prints every thread's Python stack to stderr (the gateway's log)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    parent = multiprocessing.parent_process()
    if parent is None or parent.pid is None:
        return False  # started on its own (``hdlr-gateway sim``), not a child of the supervisor
    granted = _prctl_pdeathsig(sig)
    if os.getppid() != parent.pid:
        os.kill(os.getpid(), sig)
    return granted


class ParentWatch:
    """``orphaned()`` is True once the process that spawned this one is gone."""

    def __init__(self) -> None:
        parent = multiprocessing.parent_process()
        self.parent_pid = parent.pid if parent is not None and parent.pid is not None else os.getppid()

    def orphaned(self) -> bool:
        return os.getppid() != self.parent_pid


class AlreadyRunning(RuntimeError):
    pass


def lock_dir() -> str:
    return os.environ.get(LOCK_DIR_ENV) or os.path.join(tempfile.gettempdir(), "hdlr-gateway")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name.strip("/")) or "_"


class InstanceLock:
    """An exclusive, non-blocking ``flock`` held for the life of this process.

    ``what`` says in words what it guards (for the refusal); ``segments`` are the
    shared-memory names the holder creates and the next holder reclaims.
    """

    def __init__(self, name: str, what: str) -> None:
        self.path = os.path.join(lock_dir(), f"{_safe(name)}.lock")
        self.what = what
        self.fd: int | None = None
        self.reclaimed: list[str] = []

    def acquire(self, segments: list[str] | None = None) -> InstanceLock:
        os.makedirs(os.path.dirname(self.path), mode=0o700, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            owner = self._read(fd).get("pid")
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise AlreadyRunning(
                    f"already running: {self.what} is held by process {owner} (lock {self.path})"
                ) from None
            raise
        self.fd = fd
        previous = self._read(fd)
        for seg in previous.get("segments", []):
            if isinstance(seg, str) and unlink_segment(seg):
                self.reclaimed.append(seg)
                log.warning("reclaimed shared-memory segment %s left by process %s", seg, previous.get("pid"))
        self.record(segments or [])
        return self

    @staticmethod
    def _read(fd: int) -> dict:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            data = json.loads(os.read(fd, 65536).decode() or "{}")
            return data if isinstance(data, dict) else {}
        except (OSError, ValueError):
            return {}

    def record(self, segments: list[str]) -> None:
        """Write the holder's pid and the segments it owns (reclaimed by the next holder)."""
        assert self.fd is not None
        data = json.dumps({"pid": os.getpid(), "segments": list(segments)}).encode()
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, data, 0)
        os.fsync(self.fd)

    def release(self, clean: bool = True) -> None:
        """Give the lock up; ``clean``: the segments are gone, nothing is left to reclaim."""
        if self.fd is None:
            return
        if clean:
            try:
                os.ftruncate(self.fd, 0)
            except OSError:
                pass
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> InstanceLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (the sim's CAN bus is a child of the sim)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (OSError, IndexError, ValueError):
                continue
    return out
