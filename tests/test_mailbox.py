"""Shared-memory mailboxes (gateway/ipc/mailbox.py): seqlock slots, SPSC rings, segments.

The concurrency tests run the writer in another process started with the ``spawn``
method, as the gateway does (docs/architecture.md "Processes"), so reader and writer really run at
the same time.  No test asserts on timing; durations only bound how long a run lasts.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import secrets
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gateway.ipc.mailbox import (
    ALIGN,
    LocalRecord,
    Ring,
    SegmentLayout,
    SharedSegment,
    Slot,
    TornReadError,
    unlink_segment,
)

REPO = Path(__file__).resolve().parent.parent
CTX = mp.get_context("spawn")
PREFIX = "hdlr-mbtest-"
JOIN_S = 30.0  # generous bound on a child's life; a healthy one ends in about a second

# --------------------------------------------------------------------------- record types
N_POS = 24
NESTED = np.dtype([("a", "i8"), ("b", "f8", (4,))])
COUNTER = np.dtype(
    [
        ("t_ns", "i8"),
        ("positions", "f8", (N_POS,)),
        ("nested", NESTED),
        ("flags", "u4", (3,)),
        ("count", "u8"),
    ]
)
EVERY_TYPE = np.dtype(
    [
        ("i1", "i1"),
        ("u1", "u1"),
        ("i2", "i2"),
        ("u2", "u2"),
        ("i4", "i4"),
        ("u4", "u4"),
        ("i8", "i8"),
        ("u8", "u8"),
        ("f4", "f4"),
        ("f8", "f8"),
        ("c16", "c16"),
        ("b", "?"),
        ("s", "S16"),
        ("vec", "f8", (3,)),
        ("mat", "f8", (4, 4)),
        ("ints", "i4", (2, 3)),
        ("bools", "?", (5,)),
        ("nested", NESTED),
        ("nested_arr", NESTED, (2,)),
    ]
)


def every_type_value(seed: int) -> np.ndarray:
    """A record with a distinct, non-zero value in every byte-relevant field."""
    rng = np.random.default_rng(seed)
    r = np.zeros(1, EVERY_TYPE)
    r["i1"], r["u1"], r["i2"], r["u2"] = -7 - seed, 200 + seed % 50, -30000 + seed, 60000 + seed
    r["i4"], r["u4"] = -(2**31) + 5 + seed, 2**32 - 3 - seed
    r["i8"], r["u8"] = -(2**62) + seed, 2**64 - 1 - seed
    r["f4"], r["f8"], r["c16"] = 1.5 + seed, np.pi * (seed + 1), complex(-2.25, 3.5 + seed)
    r["b"] = True
    r["s"] = f"sixteen-bytes{seed:03d}".encode()[:16]
    r["vec"] = rng.normal(size=3)
    r["mat"] = rng.normal(size=(4, 4))
    r["ints"] = rng.integers(-1000, 1000, size=(2, 3))
    r["bools"] = [True, False, True, True, False]
    r["nested"]["a"] = 123456789 + seed
    r["nested"]["b"] = rng.normal(size=4)
    r["nested_arr"]["a"] = [[11 + seed, 22 + seed]]
    r["nested_arr"]["b"] = rng.normal(size=(1, 2, 4))
    return r


def counter_record(k: int) -> np.ndarray:
    r = np.zeros(1, COUNTER)
    r["t_ns"] = k
    r["positions"] = float(k)
    r["nested"]["a"] = k
    r["nested"]["b"] = float(k)
    r["flags"] = k & 0xFFFFFFFF
    r["count"] = k
    return r


def counter_of(rec) -> int:
    """The counter of a COUNTER record; AssertionError if any field disagrees (a torn read)."""
    k = int(rec["count"])
    assert int(rec["t_ns"]) == k, f"torn record: t_ns {int(rec['t_ns'])} vs count {k}"
    pos = np.asarray(rec["positions"])
    assert np.all(pos == float(k)), f"torn record: positions {np.unique(pos)} vs count {k}"
    assert int(rec["nested"]["a"]) == k, f"torn record: nested.a vs count {k}"
    assert np.all(np.asarray(rec["nested"]["b"]) == float(k)), f"torn record: nested.b vs count {k}"
    assert np.all(np.asarray(rec["flags"]) == (k & 0xFFFFFFFF)), f"torn record: flags vs count {k}"
    return k


# --------------------------------------------------------------------------- fixtures
def _shm_path(name: str) -> str:
    return f"/dev/shm/{name.lstrip('/')}"


@pytest.fixture
def shm_name():
    """Factory of unique segment names; every name handed out is unlinked at teardown."""
    names: list[str] = []

    def make() -> str:
        name = f"{PREFIX}{os.getpid()}-{secrets.token_hex(6)}"
        names.append(name)
        return name

    try:
        yield make
    finally:
        for name in names:
            # Created in this process (and registered with its resource tracker) in almost
            # every test; unregistering keeps the tracker from warning about a leak.
            unlink_segment(name, registered_here=True)


@pytest.fixture
def children():
    """Start spawn-context children; at teardown join each, killing any still alive."""
    procs: list[mp.process.BaseProcess] = []

    def start(target, *args) -> mp.process.BaseProcess:
        p = CTX.Process(target=target, args=args, daemon=True)
        p.start()
        procs.append(p)
        return p

    try:
        yield start
    finally:
        for p in procs:
            p.join(JOIN_S if p.exitcode is None else 0)
            if p.is_alive():
                p.kill()
                p.join(5)


def _join(p: mp.process.BaseProcess) -> None:
    p.join(JOIN_S)
    assert not p.is_alive(), "child process did not finish"
    assert p.exitcode == 0, f"child process failed with exit code {p.exitcode}"


def _slot_layout(dtype=COUNTER) -> SegmentLayout:
    layout = SegmentLayout()
    layout.add_slot("s", dtype)
    return layout


def _ring_layout(capacity: int, dtype=COUNTER) -> SegmentLayout:
    layout = SegmentLayout()
    layout.add_ring("r", dtype, capacity)
    return layout


# --------------------------------------------------------------------------- children
# Module-level so that spawn children can import them.


def _slot_writer(name: str, started, stop) -> None:
    """Writes COUNTER records 1, 2, 3, ... as fast as it can, cycling through every write
    path of Slot, until ``stop`` is set (checked every few hundred writes)."""
    seg = SharedSegment(_slot_layout(), name=name)
    slot = seg.slot("s")
    local = slot.local()
    rec = np.zeros(1, COUNTER)
    positions = np.zeros(N_POS)
    nested_b = np.zeros(4)
    flags = np.zeros(3, np.uint32)
    k = 0
    started.set()
    while True:
        for _ in range(256):
            k += 1
            path = k & 3
            if path == 0:  # write(**fields), fields set one after another
                positions.fill(k)
                nested_b.fill(k)
                flags.fill(k & 0xFFFFFFFF)
                slot.write(t_ns=k, positions=positions, nested=(k, nested_b), flags=flags, count=k)
            elif path == 1:  # write_record
                rec["t_ns"] = k
                rec["positions"] = k
                rec["nested"]["a"] = k
                rec["nested"]["b"] = k
                rec["flags"] = k & 0xFFFFFFFF
                rec["count"] = k
                slot.write_record(rec)
            elif path == 2:  # begin / field stores / commit
                r = slot.begin()
                r["t_ns"] = k
                r["positions"] = k
                r["nested"]["a"] = k
                r["nested"]["b"] = k
                r["flags"] = k & 0xFFFFFFFF
                r["count"] = k
                slot.commit()
            else:  # write_local from a LocalRecord
                local["t_ns"][0] = k
                local["positions"][:] = k
                sub = local.sub("nested")
                sub["a"][0] = k
                sub["b"][:] = k
                local["flags"][:] = k & 0xFFFFFFFF
                local["count"][0] = k
                slot.write_local(local)
        if stop.is_set():
            break
    seg.close()


def _ring_producer(name: str, capacity: int, n_records: int) -> None:
    """Pushes COUNTER records 0 .. n_records-1, cycling through every push path of Ring."""
    seg = SharedSegment(_ring_layout(capacity), name=name)
    ring = seg.ring("r")
    local = LocalRecord(COUNTER)
    rec = np.zeros(1, COUNTER)
    for k in range(n_records):
        path = k % 3
        if path == 0:
            rec["t_ns"] = k
            rec["positions"] = k
            rec["nested"]["a"] = k
            rec["nested"]["b"] = k
            rec["flags"] = k
            rec["count"] = k
            ring.push(rec[0])
        elif path == 1:
            r = ring.push_begin()
            r["t_ns"] = k
            r["positions"] = k
            r["nested"]["a"] = k
            r["nested"]["b"] = k
            r["flags"] = k
            r["count"] = k
            ring.push_commit()
        else:
            local["t_ns"][0] = k
            local["positions"][:] = k
            sub = local.sub("nested")
            sub["a"][0] = k
            sub["b"][:] = k
            local["flags"][:] = k
            local["count"][0] = k
            ring.push_local(local)
    seg.close()


def _attach_and_exit(name: str, value: int) -> None:
    seg = SharedSegment(_slot_layout(), name=name)
    slot = seg.slot("s")
    assert counter_of(slot.read()[0]) == value
    slot.write_record(counter_record(value + 1))
    seg.close()  # closes its mapping only; the process then ends and must leave the segment


# --------------------------------------------------------------------------- layout
def test_layout_offsets_are_aligned_and_disjoint():
    layout = SegmentLayout()
    layout.add_slot("a", np.dtype("u1"))
    layout.add_ring("b", COUNTER, 5)
    layout.add_slot("c", EVERY_TYPE)
    entries = sorted(layout.entries.values(), key=lambda e: e.offset)
    end = 0
    for e in entries:
        assert e.offset % ALIGN == 0
        assert e.offset >= end
        end = e.offset + e.size
    assert layout.size >= end
    with pytest.raises(ValueError, match="twice"):
        layout.add_slot("a", COUNTER)


def test_neighbouring_mailboxes_do_not_overwrite_each_other(shm_name):
    layout = SegmentLayout()
    layout.add_slot("a", np.dtype([("x", "u1")]))
    layout.add_ring("b", COUNTER, 3)
    layout.add_slot("c", EVERY_TYPE)
    layout.add_slot("d", np.dtype([("x", "u8")]))
    with SharedSegment(layout, name=shm_name(), create=True) as seg:
        seg.slot("a").write(x=0xFF)
        seg.slot("d").write(x=2**64 - 1)
        value = every_type_value(3)
        seg.slot("c").write_record(value)
        ring = seg.ring("b")
        for k in range(5):  # laps the ring: every slot of it is written
            ring.push(counter_record(k)[0])
        out = np.zeros(1, EVERY_TYPE)
        assert seg.slot("c").try_read(out)
        assert out.tobytes() == value.tobytes()
        assert int(seg.slot("a").read()["x"][0]) == 0xFF
        assert int(seg.slot("d").read()["x"][0]) == 2**64 - 1
        got = seg.ring("b").pop_all()
        assert [counter_of(r) for r in got] == [2, 3, 4]


def test_segment_rejects_wrong_mailbox_kind_and_unknown_name(shm_name):
    layout = SegmentLayout()
    layout.add_slot("s", COUNTER)
    layout.add_ring("r", COUNTER, 4)
    with SharedSegment(layout, name=shm_name(), create=True) as seg:
        with pytest.raises(TypeError, match="is a ring"):
            seg.slot("r")
        with pytest.raises(TypeError, match="is a slot"):
            seg.ring("s")
        with pytest.raises(KeyError, match="nope"):
            seg.slot("nope")


# --------------------------------------------------------------------------- slot: round trip
@pytest.fixture
def every_slot(shm_name):
    with SharedSegment(_slot_layout(EVERY_TYPE), name=shm_name(), create=True) as seg:
        yield seg.slot("s")


WRITERS = ("write", "write_record", "begin_commit", "write_local")
READERS = ("read", "try_read", "read_local")


def _write(slot: Slot, how: str, value: np.ndarray) -> None:
    if how == "write":
        slot.write(**{name: value[name][0] for name in EVERY_TYPE.names})
    elif how == "write_record":
        slot.write_record(value)
    elif how == "begin_commit":
        rec = slot.begin()
        for name in EVERY_TYPE.names:
            rec[name] = value[name][0]
        slot.commit()
    else:
        local = slot.local()
        for name in EVERY_TYPE.names:
            if name in ("nested", "nested_arr"):
                continue
            local[name][...] = value[name][0]
        sub = local.sub("nested")
        sub["a"][...] = value["nested"]["a"][0]
        sub["b"][...] = value["nested"]["b"][0]
        local.array["nested_arr"] = value["nested_arr"]
        slot.write_local(local)


def _read(slot: Slot, how: str) -> np.ndarray:
    if how == "read":
        return slot.read()
    if how == "try_read":
        out = np.zeros(1, EVERY_TYPE)
        assert slot.try_read(out)
        return out
    local = slot.local()
    assert slot.read_local(local)
    return local.array


@pytest.mark.parametrize("writer", WRITERS)
@pytest.mark.parametrize("reader", READERS)
def test_slot_round_trip_of_every_field_type(every_slot, writer, reader):
    for seed in (1, 2):  # a second write replaces the first completely
        value = every_type_value(seed)
        _write(every_slot, writer, value)
        got = _read(every_slot, reader)
        assert got.dtype == EVERY_TYPE and got.shape == (1,)
        assert got.tobytes() == value.tobytes()
        for name in EVERY_TYPE.names:
            np.testing.assert_array_equal(got[name], value[name], err_msg=name)


def test_slot_sequence_is_even_and_counts_writes(every_slot):
    assert every_slot.sequence == 0
    for k, how in enumerate(WRITERS, start=1):
        _write(every_slot, how, every_type_value(k))
        assert every_slot.sequence == 2 * k


def test_failed_write_leaves_the_slot_readable(every_slot):
    value = every_type_value(1)
    every_slot.write_record(value)
    with pytest.raises((ValueError, TypeError)):
        every_slot.write_record(np.zeros(2, EVERY_TYPE))  # wrong shape: nothing written
    with pytest.raises((ValueError, TypeError)):
        every_slot.write(vec=[1.0, 2.0])  # wrong length for a (3,) field
    assert every_slot.sequence % 2 == 0
    assert every_slot.read(timeout_s=0.02).tobytes() == value.tobytes()


def test_local_record_views_alias_its_array():
    local = LocalRecord(COUNTER)
    local["t_ns"][0] = 5
    local["positions"][:] = np.arange(N_POS)
    local.sub("nested")["a"][0] = 9
    local.sub("nested")["b"][:] = [1, 2, 3, 4]
    assert local["t_ns"].shape == (1,) and local["positions"].shape == (N_POS,)
    assert int(local.array["t_ns"][0]) == 5
    np.testing.assert_array_equal(local.array["positions"][0], np.arange(N_POS))
    assert int(local.array["nested"]["a"][0]) == 9
    np.testing.assert_array_equal(local.array["nested"]["b"][0], [1, 2, 3, 4])
    assert len(local.bytes) == COUNTER.itemsize
    assert bytes(local.bytes) == local.array.tobytes()


def test_read_local_and_write_local_equal_read_and_write(shm_name):
    layout = SegmentLayout()
    layout.add_slot("x", EVERY_TYPE)
    layout.add_slot("y", EVERY_TYPE)
    with SharedSegment(layout, name=shm_name(), create=True) as seg:
        x, y = seg.slot("x"), seg.slot("y")
        value = every_type_value(7)
        x.write_record(value)
        local = x.local()
        assert x.read_local(local)
        y.write_local(local)
        assert y.read().tobytes() == x.read().tobytes() == value.tobytes()
        assert x.sequence == y.sequence == 2


# --------------------------------------------------------------------------- slot: mid-write
def test_slot_mid_write_is_never_returned(every_slot):
    before = every_type_value(1)
    every_slot.write_record(before)
    rec = every_slot.begin()  # a writer stuck mid-write: sequence odd
    rec["i8"] = 42
    assert every_slot.sequence % 2 == 1

    sentinel = every_type_value(99)
    out = sentinel.copy()
    assert every_slot.try_read(out) is False
    assert out.tobytes() == sentinel.tobytes()

    local = every_slot.local()
    local.array[:] = sentinel
    assert every_slot.read_local(local) is False
    assert local.array.tobytes() == sentinel.tobytes()

    with pytest.raises(TornReadError, match="stuck"):
        every_slot.read(timeout_s=0.02)
    out = sentinel.copy()
    with pytest.raises(TornReadError):
        every_slot.read(out, timeout_s=0.0)
    assert out.tobytes() == sentinel.tobytes()

    every_slot.commit()  # the writer finishes: the new record is whole and readable
    got = every_slot.read(timeout_s=0.02)
    expected = before.copy()
    expected["i8"] = 42
    assert got.tobytes() == expected.tobytes()


class _ScriptedSeq:
    """Stands in for a slot's sequence word: returns the scripted values, then the last."""

    def __init__(self, values):
        self.values = list(values)

    def __getitem__(self, i):
        return self.values.pop(0) if len(self.values) > 1 else self.values[0]


def test_slot_read_retries_when_sequence_changed_during_copy(every_slot):
    value = every_type_value(4)
    every_slot.write_record(value)
    every_slot._seq = _ScriptedSeq([2, 4, 4])  # changed during the first copy, stable after
    out = np.zeros(1, EVERY_TYPE)
    assert every_slot.try_read(out)
    assert out.tobytes() == value.tobytes()
    every_slot._seq = _ScriptedSeq([2, 4, 4])
    local = every_slot.local()
    assert every_slot.read_local(local)
    assert local.array.tobytes() == value.tobytes()


def test_slot_read_fails_when_sequence_changes_on_every_copy(every_slot):
    every_slot.write_record(every_type_value(4))

    class Moving:
        n = 0

        def __getitem__(self, i):
            self.n += 2
            return self.n

    every_slot._seq = Moving()
    sentinel = every_type_value(8)
    out = sentinel.copy()
    assert every_slot.try_read(out, retries=10) is False
    assert out.tobytes() == sentinel.tobytes()
    local = every_slot.local()
    local.array[:] = sentinel
    assert every_slot.read_local(local, retries=10) is False
    assert local.array.tobytes() == sentinel.tobytes()


# --------------------------------------------------------------------------- slot: cross-process
def test_counter_check_detects_a_torn_record():
    torn = counter_record(5)
    torn["positions"][0, 3] = 4.0
    with pytest.raises(AssertionError, match="torn"):
        counter_of(torn[0])
    assert counter_of(counter_record(5)[0]) == 5


@pytest.mark.parametrize("reader", READERS)
def test_slot_reader_never_sees_a_torn_record_from_another_process(shm_name, children, reader):
    name = shm_name()
    with SharedSegment(_slot_layout(), name=name, create=True) as seg:
        slot = seg.slot("s")
        started, stop = CTX.Event(), CTX.Event()
        child = children(_slot_writer, name, started, stop)
        assert started.wait(JOIN_S), "writer process did not start"

        out = np.zeros(1, COUNTER)
        local = slot.local()
        last, reads, misses, distinct = 0, 0, 0, set()
        deadline = time.monotonic() + 0.7
        try:
            while time.monotonic() < deadline or reads < 1000:
                if reader == "read":
                    rec = slot.read(out, timeout_s=5.0)[0]
                elif reader == "try_read":
                    if not slot.try_read(out):
                        misses += 1
                        continue
                    rec = out[0]
                else:
                    if not slot.read_local(local):
                        misses += 1
                        continue
                    rec = local.array[0]
                k = counter_of(rec)
                assert k >= last, f"counter went backwards: {last} then {k}"
                last = k
                reads += 1
                if len(distinct) < 100:
                    distinct.add(k)
                if reads > 5_000_000:
                    break
        finally:
            stop.set()
        _join(child)
        # The writer really ran during the reads: the reader saw it change many times.
        assert len(distinct) >= 20, f"saw only {len(distinct)} distinct records in {reads} reads"
        assert slot.sequence % 2 == 0
        final = counter_of(slot.read()[0])
        assert final >= last


# --------------------------------------------------------------------------- ring
@pytest.fixture
def ring_seg(shm_name):
    def make(capacity: int) -> SharedSegment:
        seg = SharedSegment(_ring_layout(capacity), name=shm_name(), create=True)
        made.append(seg)
        return seg

    made: list[SharedSegment] = []
    try:
        yield make
    finally:
        for seg in made:
            seg.close()
            seg.unlink()


def _push(ring: Ring, ks) -> None:
    for k in ks:
        ring.push(counter_record(k)[0])


def _ks(records) -> list[int]:
    return [counter_of(r) for r in records]


def test_ring_preserves_order_and_returns_only_new_records(ring_seg):
    seg = ring_seg(8)
    w, r = seg.ring("r"), seg.ring("r")
    empty = r.pop_all()
    assert empty.shape == (0,) and empty.dtype == COUNTER
    _push(w, range(5))
    assert _ks(r.pop_all()) == [0, 1, 2, 3, 4]
    assert len(r.pop_all()) == 0
    _push(w, range(5, 8))
    assert _ks(r.pop_all()) == [5, 6, 7]
    _push(w, range(8, 12))  # wraps around the end of the buffer
    assert _ks(r.pop_all()) == [8, 9, 10, 11]
    assert r.dropped == 0 and w.written == 12


def test_ring_every_push_path(ring_seg):
    seg = ring_seg(4)
    w, r = seg.ring("r"), seg.ring("r")
    w.push(counter_record(0)[0])
    w.push(counter_record(1))  # a (1,) array works too
    rec = w.push_begin()
    rec["count"] = rec["t_ns"] = 2
    rec["positions"] = rec["nested"]["b"] = 2.0
    rec["nested"]["a"] = rec["flags"] = 2
    w.push_commit()
    local = LocalRecord(COUNTER)
    local.array[:] = counter_record(3)
    w.push_local(local)
    assert _ks(r.pop_all()) == [0, 1, 2, 3]


def test_ring_record_in_progress_is_not_returned(ring_seg):
    seg = ring_seg(4)
    w, r = seg.ring("r"), seg.ring("r")
    _push(w, [0])
    rec = w.push_begin()
    rec["count"] = 1
    assert _ks(r.pop_all()) == [0]
    rec["t_ns"] = 1
    rec["positions"] = rec["nested"]["b"] = 1.0
    rec["nested"]["a"] = rec["flags"] = 1
    w.push_commit()
    assert _ks(r.pop_all()) == [1]
    assert r.dropped == 0


@pytest.mark.parametrize("capacity,written", [(8, 8), (8, 9), (8, 21), (5, 1000)])
def test_ring_lapped_reader_counts_dropped_exactly(ring_seg, capacity, written):
    seg = ring_seg(capacity)
    w, r = seg.ring("r"), seg.ring("r")
    _push(w, range(written))
    got = _ks(r.pop_all())
    assert got == list(range(max(0, written - capacity), written))
    assert r.dropped == max(0, written - capacity)
    assert len(got) + r.dropped == written
    _push(w, range(written, written + 3))
    assert _ks(r.pop_all()) == [written, written + 1, written + 2]
    assert r.dropped == max(0, written - capacity)


def test_ring_lapped_after_partial_reads(ring_seg):
    seg = ring_seg(8)
    w, r = seg.ring("r"), seg.ring("r")
    _push(w, range(5))
    assert _ks(r.pop_all()) == list(range(5))
    _push(w, range(5, 25))  # 20 new records, 8 kept
    assert _ks(r.pop_all()) == list(range(17, 25))
    assert r.dropped == 12


def test_ring_writer_lapping_a_slot_during_the_read_drops_it(ring_seg):
    seg = ring_seg(4)
    w, r = seg.ring("r"), seg.ring("r")
    _push(w, range(4))
    rec = w.push_begin()  # record 4 goes into slot 0, over record 0, not committed yet
    rec["count"] = 4
    got = _ks(r.pop_all())
    assert got == [1, 2, 3]  # record 0 is half overwritten: dropped, not returned
    assert r.dropped == 1
    rec["t_ns"] = 4
    rec["positions"] = rec["nested"]["b"] = 4.0
    rec["nested"]["a"] = rec["flags"] = 4
    w.push_commit()
    assert _ks(r.pop_all()) == [4]
    assert r.dropped == 1


def test_ring_max_records(ring_seg):
    seg = ring_seg(8)
    w, r = seg.ring("r"), seg.ring("r")
    _push(w, range(6))
    assert _ks(r.pop_all(max_records=2)) == [0, 1]
    assert _ks(r.pop_all(max_records=3)) == [2, 3, 4]
    assert _ks(r.pop_all(max_records=10)) == [5]
    assert len(r.pop_all(max_records=10)) == 0


def test_ring_readers_are_independent_and_start_at_head(ring_seg):
    seg = ring_seg(8)
    w = seg.ring("r")
    early = seg.ring("r")
    _push(w, range(5))
    late = seg.ring("r")
    late.start_at_head()
    assert len(late.pop_all()) == 0
    _push(w, [5, 6])
    assert _ks(late.pop_all()) == [5, 6]
    assert _ks(early.pop_all()) == list(range(7))
    assert late.dropped == early.dropped == 0


def test_ring_producer_in_another_process(shm_name, children):
    capacity, n_records = 32, 30_000
    name = shm_name()
    with SharedSegment(_ring_layout(capacity), name=name, create=True) as seg:
        ring = seg.ring("r")
        child = children(_ring_producer, name, capacity, n_records)
        received: list[int] = []
        last = -1

        def drain() -> None:
            nonlocal last
            for rec in ring.pop_all():
                k = counter_of(rec)  # whole records only
                assert k > last, f"out of order: {last} then {k}"
                last = k
                received.append(k)

        deadline = time.monotonic() + JOIN_S
        while child.is_alive() and time.monotonic() < deadline:
            drain()
        _join(child)
        drain()
        assert ring.written == n_records
        assert last == n_records - 1, "the newest record must arrive"
        assert len(received) + ring.dropped == n_records
        assert len(set(received)) == len(received)


# --------------------------------------------------------------------------- segments
def test_attach_sees_the_creators_writes_and_vice_versa(shm_name):
    name = shm_name()
    with SharedSegment(_slot_layout(), name=name, create=True) as owner:
        owner.slot("s").write_record(counter_record(3))
        with SharedSegment(_slot_layout(), name=name) as other:
            assert not other.owner and other.name.lstrip("/") == name
            assert counter_of(other.slot("s").read()[0]) == 3
            other.slot("s").write_record(counter_record(4))
        # the attaching side's exit neither unlinks nor disturbs the creator
        assert os.path.exists(_shm_path(name))
        assert counter_of(owner.slot("s").read()[0]) == 4
    assert not os.path.exists(_shm_path(name))


def test_attach_with_a_larger_layout_names_both_sizes(shm_name):
    name = shm_name()
    small = SegmentLayout()
    small.add_slot("s", np.dtype("u8"))
    big = _ring_layout(100)
    assert big.size > small.size
    with SharedSegment(small, name=name, create=True):
        with pytest.raises(ValueError) as err:
            SharedSegment(big, name=name)
        msg = str(err.value)
        assert str(small.size) in msg and str(big.size) in msg and name in msg
        SharedSegment(small, name=name).close()  # the matching layout still attaches


def test_attach_missing_segment_raises_file_not_found(shm_name):
    with pytest.raises(FileNotFoundError):
        SharedSegment(_slot_layout(), name=shm_name())
    with pytest.raises(ValueError, match="name"):
        SharedSegment(_slot_layout())


def test_creator_exit_removes_the_segment_even_with_views_alive(shm_name):
    name = shm_name()
    with SharedSegment(_slot_layout(), name=name, create=True) as seg:
        slot = seg.slot("s")
        ring_like = slot.record  # a numpy view on the mapping outlives the context
        assert os.path.exists(_shm_path(name))
    assert not os.path.exists(_shm_path(name))
    del slot, ring_like
    with pytest.raises(FileNotFoundError):
        SharedSegment(_slot_layout(), name=name)


def test_default_name_is_unique_and_removed():
    with SharedSegment(_slot_layout(), create=True) as a, SharedSegment(_slot_layout(), create=True) as b:
        assert a.name != b.name
        paths = [_shm_path(a.name), _shm_path(b.name)]
        assert all(os.path.exists(p) for p in paths)
    assert not any(os.path.exists(p) for p in paths)


def test_spawned_child_attaching_and_exiting_keeps_the_segment(shm_name, children):
    name = shm_name()
    with SharedSegment(_slot_layout(), name=name, create=True) as seg:
        seg.slot("s").write_record(counter_record(10))
        _join(children(_attach_and_exit, name, 10))
        assert os.path.exists(_shm_path(name))
        with SharedSegment(_slot_layout(), name=name) as again:
            assert counter_of(again.slot("s").read()[0]) == 11
    assert not os.path.exists(_shm_path(name))


def test_independent_process_attaching_and_exiting_keeps_the_segment(shm_name):
    """A process with its own resource tracker (not a spawn child) attaches and exits:
    a tracked attach would have its tracker unlink the segment at exit."""
    name = shm_name()
    code = (
        "import sys; sys.path.insert(0, sys.argv[2]); "
        "from tests.test_mailbox import _attach_and_exit; _attach_and_exit(sys.argv[1], 20)"
    )
    with SharedSegment(_slot_layout(), name=name, create=True) as seg:
        seg.slot("s").write_record(counter_record(20))
        res = subprocess.run(
            [sys.executable, "-c", code, name, str(REPO)], capture_output=True, text=True, timeout=JOIN_S
        )
        assert res.returncode == 0, res.stderr
        assert "leaked" not in res.stderr, res.stderr
        assert os.path.exists(_shm_path(name))
        with SharedSegment(_slot_layout(), name=name) as again:
            assert counter_of(again.slot("s").read()[0]) == 21


def test_unlink_segment_true_then_false(shm_name):
    name = shm_name()
    seg = SharedSegment(_slot_layout(), name=name, create=True)
    seg.close()
    assert os.path.exists(_shm_path(name))
    assert unlink_segment(name, registered_here=True) is True
    assert not os.path.exists(_shm_path(name))
    assert unlink_segment(name, registered_here=True) is False
    assert unlink_segment("/" + name) is False
    seg.unlink()  # the owner's own unlink after someone else removed it is harmless
