"""Shared-memory mailboxes between the gateway's processes (docs/architecture.md "Processes").

One ``SharedSegment`` (a ``multiprocessing.shared_memory`` block) holds every mailbox of
one gateway, at offsets fixed by a ``SegmentLayout`` that every process computes from the
same config.  Two kinds of mailbox:

* ``Slot`` -- one latest value, guarded by a seqlock: the single writer makes the sequence
  odd, writes the record, makes it even; a reader copies the record and retries if the
  sequence was odd or changed meanwhile.  A write never blocks; a torn read is never used.
* ``Ring`` -- single-producer, single-consumer records (core -> io telemetry).  Each slot
  carries its own sequence ``2*index+2`` so the reader detects a slot that was lapped.

Memory ordering: on x86 (TSO) the interpreter's plain stores and loads keep the order the
seqlock needs.  Weakly ordered CPUs (ARM) rely on the many full barriers the CPython
interpreter executes between the steps; a native fence would be stricter.
"""

from __future__ import annotations

import os
import secrets
import time
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from typing import Any

import numpy as np

ALIGN = 64  # cache line: keeps one writer's slot from sharing a line with another's
SEQ = np.dtype(np.uint64)


class TornReadError(RuntimeError):
    """A slot kept changing under the reader for too many retries (a writer is stuck mid-write)."""


def _aligned(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


@dataclass(frozen=True)
class _Entry:
    kind: str  # "slot" or "ring"
    dtype: np.dtype
    capacity: int
    offset: int
    size: int


class SegmentLayout:
    """Names, record types and offsets of the mailboxes in one segment."""

    def __init__(self) -> None:
        self.entries: dict[str, _Entry] = {}
        self.size = 0

    def add_slot(self, name: str, dtype: np.dtype) -> None:
        size = _aligned(SEQ.itemsize) + _aligned(dtype.itemsize)
        self._add(name, _Entry("slot", np.dtype(dtype), 1, self.size, size))

    def add_ring(self, name: str, dtype: np.dtype, capacity: int) -> None:
        stride = _aligned(SEQ.itemsize + dtype.itemsize)
        size = ALIGN + capacity * stride
        self._add(name, _Entry("ring", np.dtype(dtype), capacity, self.size, size))

    def _add(self, name: str, entry: _Entry) -> None:
        if name in self.entries:
            raise ValueError(f"mailbox {name!r} defined twice")
        self.entries[name] = entry
        self.size += _aligned(entry.size)


class LocalRecord:
    """A process-private copy of one record with numpy views on its fields.

    The real-time loop reads and writes mailboxes through these: one ``memcpy`` per
    mailbox per tick, and field access through preallocated views, because per-field
    access on a structured numpy record costs a microsecond or more each.
    """

    def __init__(self, dtype: np.dtype) -> None:
        self.dtype = np.dtype(dtype)
        self.array = np.zeros(1, self.dtype)
        self.bytes = memoryview(self.array.view(np.uint8).reshape(-1))  # type: ignore[arg-type]  # numpy is a buffer
        self.fields: dict[str, np.ndarray] = {}
        for name in self.dtype.names or ():
            self.fields[name] = self._view(self.array, name)

    @staticmethod
    def _view(array: np.ndarray, name: str) -> np.ndarray:
        view = array[name][0] if array.dtype[name].shape else array[name]
        return view  # an ndarray view: shape (k, ...) for array fields, (1,) for scalars

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]

    def sub(self, name: str) -> dict[str, np.ndarray]:
        """Views on the fields of a nested record field."""
        nested = self.array[name]
        return {k: (nested[k][0] if nested.dtype[k].shape else nested[k]) for k in nested.dtype.names or ()}


class Slot:
    """Latest-value mailbox with a seqlock.  Exactly one process may write it."""

    def __init__(self, buf: memoryview, entry: _Entry) -> None:
        base = entry.offset
        self._seq = np.ndarray((1,), SEQ, buf, base)
        self.dtype = entry.dtype
        self._rec = np.ndarray((1,), entry.dtype, buf, base + _aligned(SEQ.itemsize))
        self.record = self._rec[0]  # the writer fills fields here between begin/commit
        self._scratch = np.zeros(1, entry.dtype)
        self._staged = np.zeros(1, entry.dtype)  # write()/write_record() assemble a record here
        self._staged_bytes = memoryview(self._staged.view(np.uint8).reshape(-1))  # type: ignore[arg-type]
        start = base + _aligned(SEQ.itemsize)
        self._shared_bytes = buf[start : start + entry.dtype.itemsize]
        self._scratch_bytes = memoryview(self._scratch.view(np.uint8).reshape(-1))  # type: ignore[arg-type]

    def local(self) -> LocalRecord:
        return LocalRecord(self.dtype)

    def read_local(self, local: LocalRecord, retries: int = 64) -> bool:
        """Bounded, allocation-free read into ``local``; False keeps its previous content."""
        seq = self._seq
        for _ in range(retries):
            s1 = int(seq[0])
            if s1 & 1:
                continue
            self._scratch_bytes[:] = self._shared_bytes
            if int(seq[0]) == s1:
                local.bytes[:] = self._scratch_bytes
                return True
        return False

    def write_local(self, local: LocalRecord) -> None:
        self._enter_write()
        self._shared_bytes[:] = local.bytes
        self._seq[0] += 1

    # -- writer side --------------------------------------------------------------
    def _enter_write(self) -> None:
        # Odd: a write is in progress.  A writer killed mid-write (a child process that
        # crashed) leaves the sequence odd; its successor goes on from there, so the slot
        # heals with the first new write instead of staying "mid-write" forever.
        seq = int(self._seq[0])
        self._seq[0] = seq + 2 if seq & 1 else seq + 1

    def begin(self) -> np.void:
        self._enter_write()
        return self.record

    def commit(self) -> None:
        self._seq[0] += 1  # even again: the record is whole

    def write(self, **fields: Any) -> None:
        """Publish the current record with ``fields`` changed, or nothing at all.

        The record is assembled in a private copy first: a field that cannot be assigned
        (a wrong shape, a value out of range) raises before the shared record is touched,
        so a reader never sees a fresh timestamp over stale fields.  Publishing is one
        byte copy between the odd and the even sequence, which cannot fail half-way.
        """
        rec = self.stage()
        for key, value in fields.items():
            rec[key] = value
        self.publish()

    def stage(self) -> np.void:
        """A private copy of the current record to fill in; ``publish()`` makes it the record.

        Unlike ``begin``/``commit`` nothing is visible until ``publish``: an exception while
        filling it publishes nothing (and leaves no odd sequence behind).
        """
        self._staged[0] = self._rec[0]  # the single writer: reading its own record needs no lock
        return self._staged[0]

    def publish(self) -> None:
        self._publish_staged()

    def write_record(self, record: np.ndarray) -> None:
        """Publish ``record`` whole (checked by assigning it to a private copy first)."""
        self._staged[0] = record
        self._publish_staged()

    def _publish_staged(self) -> None:
        self._enter_write()
        self._shared_bytes[:] = self._staged_bytes
        self._seq[0] += 1

    # -- reader side --------------------------------------------------------------
    @property
    def sequence(self) -> int:
        return int(self._seq[0])

    def read(self, out: np.ndarray | None = None, timeout_s: float = 0.5) -> np.ndarray:
        """Copy the record into ``out`` (shape (1,)) and return it (for readers that may wait).

        A writer preempted mid-write (a real-time process took its CPU) is given the CPU by
        yielding; only a writer stuck for ``timeout_s`` raises ``TornReadError``.
        """
        if out is None:
            out = np.zeros(1, self.dtype)
        if self.try_read(out):
            return out
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            os.sched_yield()
            if self.try_read(out):
                return out
            time.sleep(0.0001)
        raise TornReadError(f"mailbox slot of {self.dtype} stayed mid-write for {timeout_s} s: its writer is stuck")

    def try_read(self, out: np.ndarray, retries: int = 64) -> bool:
        """Bounded read for the real-time loop: False (``out`` untouched) if no whole copy was
        had, e.g. because the writer was preempted mid-write; the caller keeps its last value."""
        seq = self._seq
        scratch = self._scratch
        for _ in range(retries):
            s1 = int(seq[0])
            if s1 & 1:
                continue
            scratch[0] = self._rec[0]
            if int(seq[0]) == s1:
                out[0] = scratch[0]
                return True
        return False


class Ring:
    """SPSC ring of records; the reader is told how many it missed."""

    def __init__(self, buf: memoryview, entry: _Entry) -> None:
        self.capacity = entry.capacity
        self.dtype = entry.dtype
        self._head = np.ndarray((1,), SEQ, buf, entry.offset)  # records ever written
        stride = _aligned(SEQ.itemsize + entry.dtype.itemsize)
        slot_dtype = np.dtype(
            {"names": ["seq", "rec"], "formats": [SEQ, entry.dtype], "offsets": [0, SEQ.itemsize], "itemsize": stride}
        )
        self._slots = np.ndarray((entry.capacity,), slot_dtype, buf, entry.offset + ALIGN)
        self._seqs = self._slots["seq"]
        self._recs = self._slots["rec"]
        first = entry.offset + ALIGN + SEQ.itemsize
        size = entry.dtype.itemsize
        self._rec_bytes = [buf[first + i * stride : first + i * stride + size] for i in range(entry.capacity)]
        self.read_index = 0
        self.dropped = 0

    @property
    def written(self) -> int:
        return int(self._head[0])

    def push_begin(self) -> np.void:
        idx = int(self._head[0])
        slot = idx % self.capacity
        self._seqs[slot] = 2 * idx + 1
        self._pending = (idx, slot)
        return self._recs[slot]

    def push_commit(self) -> None:
        idx, slot = self._pending
        self._seqs[slot] = 2 * idx + 2
        self._head[0] = idx + 1

    def push_local(self, local: LocalRecord) -> None:
        idx = int(self._head[0])
        slot = idx % self.capacity
        self._seqs[slot] = 2 * idx + 1
        self._rec_bytes[slot][:] = local.bytes
        self._seqs[slot] = 2 * idx + 2
        self._head[0] = idx + 1

    def push(self, record: np.ndarray | np.void) -> None:
        self.push_begin()
        # Assign through the array: the np.void that push_begin returns has no ``[...]``.
        self._recs[self._pending[1]] = record
        self.push_commit()

    def start_at_head(self) -> None:
        """A reader that attaches late begins with new records only."""
        self.read_index = self.written

    def pop_all(self, max_records: int | None = None) -> np.ndarray:
        """Every whole record since the last call, oldest first (at most ``capacity``)."""
        head = self.written
        if head - self.read_index > self.capacity:
            self.dropped += head - self.read_index - self.capacity
            self.read_index = head - self.capacity
        n = head - self.read_index
        if max_records is not None:
            n = min(n, max_records)
        if n <= 0:
            return np.zeros(0, self.dtype)
        idx = np.arange(self.read_index, self.read_index + n)
        slots = idx % self.capacity
        out = self._recs[slots].copy()
        seqs = self._seqs[slots]
        good = seqs == 2 * idx + 2  # lapped or in-progress slots are dropped, not used
        if not good.all():
            self.dropped += int((~good).sum())
            out = out[good]
        self.read_index += n
        return out


def _attach_untracked(name: str) -> shared_memory.SharedMemory:
    # Python < 3.13 registers even an *attached* segment with the resource tracker, which
    # then unlinks it when the attaching process exits (or, with spawn's shared tracker,
    # drops the creator's registration).  Only the creator owns a segment, so attach
    # without registering (3.13's track=False).
    register = resource_tracker.register
    resource_tracker.register = lambda *args, **kwargs: None  # type: ignore[assignment]
    try:
        return shared_memory.SharedMemory(name=name, create=False)
    finally:
        resource_tracker.register = register  # type: ignore[assignment]


class SharedSegment:
    """The mailboxes of one layout in one shared-memory segment."""

    def __init__(self, layout: SegmentLayout, name: str | None = None, create: bool = False) -> None:
        self.layout = layout
        self.owner = create
        if create:
            # HDLR_GATEWAY_SHM_PREFIX: test runs that must not be mistaken for another's
            # leftovers (a test that sweeps /dev/shm/hdlr-* would remove them) use their own.
            prefix = os.environ.get("HDLR_GATEWAY_SHM_PREFIX", "hdlr")
            name = name or f"{prefix}-{os.getpid()}-{secrets.token_hex(4)}"
            self.shm = shared_memory.SharedMemory(name=name, create=True, size=max(layout.size, 1))
            self.buf[: layout.size] = bytes(layout.size)
        else:
            if name is None:
                raise ValueError("attaching to a segment needs its name")
            self.shm = _attach_untracked(name)
            if self.shm.size < layout.size:
                size = self.shm.size
                self.shm.close()
                raise ValueError(
                    f"shared memory segment {name!r} has {size} bytes, the layout needs {layout.size}: "
                    "it was created by a gateway with another configuration"
                )
        self.name = self.shm.name
        self._views: dict[str, Slot | Ring] = {}

    @property
    def buf(self) -> memoryview:
        """The segment's bytes (an error once it is closed)."""
        if self.shm.buf is None:
            raise ValueError(f"shared memory segment {self.name!r} is closed")
        return self.shm.buf

    def slot(self, name: str) -> Slot:
        view = self._views.get(name)
        if view is None:
            entry = self._entry(name, "slot")
            view = self._views[name] = Slot(self.buf, entry)
        assert isinstance(view, Slot)
        return view

    def ring(self, name: str) -> Ring:
        """A new reader/writer view of a ring (each reader keeps its own read index)."""
        return Ring(self.buf, self._entry(name, "ring"))

    def _entry(self, name: str, kind: str) -> _Entry:
        try:
            entry = self.layout.entries[name]
        except KeyError:
            raise KeyError(f"no mailbox {name!r} in this segment; have {sorted(self.layout.entries)}") from None
        if entry.kind != kind:
            raise TypeError(f"mailbox {name!r} is a {entry.kind}, not a {kind}")
        return entry

    def close(self) -> None:
        self._views.clear()
        try:
            self.shm.close()
        except BufferError:
            # numpy views on the mapping are still alive in this process; the mapping is
            # released with them (or at exit), and SharedMemory.__del__ must not retry.
            self.shm.close = lambda: None  # type: ignore[method-assign]

    def unlink(self) -> None:
        try:
            self.shm.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> SharedSegment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        if self.owner:
            self.unlink()


def unlink_segment(name: str, registered_here: bool = False) -> bool:
    """Remove a segment left behind by a process that died; True if one was there.

    ``registered_here``: the dead creator shared this process's resource tracker (a
    spawned child), so its registration is dropped too and no "leaked" warning follows.
    """
    path = f"/dev/shm/{name.lstrip('/')}"
    try:
        os.unlink(path)
        removed = True
    except FileNotFoundError:
        removed = False
    if registered_here and removed:
        try:
            resource_tracker.unregister(f"/{name.lstrip('/')}", "shared_memory")
        except Exception:
            pass
    return removed
