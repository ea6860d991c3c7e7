"""Simulated CiA 406 absolute encoders on the CAN hub.

Each node is a canopen ``LocalNode`` on a local port of the hub (``sim_drivers.can_hub``):
canopen serves SDO (object dictionary from an EDS or ``drivers.cia406.cia406_dictionary``)
and produces the heartbeat (0x1017); NMT commands (start / stop / pre-operational / reset
node / reset communication, with boot-up) are handled here.  canopen's LocalNode does not
send PDOs, so TPDO transmission is this module's: on SYNC (transmission type 1..240: every
n-th SYNC, 0: on SYNC when changed) from the node's receive thread, and by event timer
(type 254/255 with 0x1800 sub 5) from ``PdoScheduler``'s thread, only in OPERATIONAL.  The
TPDO content follows the mapping the master wrote (0x1A00), checked as CiA 301 asks
(mappable objects, at most 64 bits).

The position is the true joint value from a callable, quantised to counts and wrapped into
the measuring range (``drivers.cia406.joint_to_counts``/``raw_position``); the speed value
(0x6030) is the encoder's own difference of counts over ``speed_gate_ms``.

Faults per node (``set_fault``): ``stop_heartbeat``, ``freeze`` (position and speed held),
``stop_pdo``, ``bus_off`` (the hub drops the node's frames; on recovery it sends EMCY
0x8140 "recovered from bus off" and an error reset), ``garbage`` (malformed frames on its
own COB-IDs next to each PDO: short and empty PDOs, empty heartbeats, an invalid NMT
state, a short EMCY), and the one-shot ``reboot`` (boot-up, configuration lost).
"""

from __future__ import annotations

import collections
import logging
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import canopen
from canopen.objectdictionary import SIGNED_TYPES, import_od
from canopen.sdo import SdoAbortedError

from drivers import cia406 as od406
from sim_drivers.can_config import SimNodeConfig
from sim_drivers.can_hub import CanHub, HubPort

log = logging.getLogger("hdlr.sim.cia406")

FAULTS = ("stop_heartbeat", "freeze", "stop_pdo", "bus_off", "garbage", "reboot")
ABORT_NOT_IN_OD, ABORT_NOT_MAPPABLE, ABORT_PDO_TOO_LONG = 0x06020000, 0x06040041, 0x06040042
ABORT_STATE = 0x08000022

TruthFn = Callable[[], Sequence[float] | None]


@dataclass
class _Tpdo:
    cob_id: int = 0
    enabled: bool = False
    trans_type: int = od406.TRANS_EVENT
    event_timer_ms: int = 0
    entries: list[tuple[int, int, int]] = field(default_factory=list)  # (index, sub, bits)


class Cia406Node:
    def __init__(
        self, cfg: SimNodeConfig, hub: CanHub, port: HubPort, joint_index: int, truth_fn: TruthFn, seed: int = 0
    ) -> None:
        self.cfg = cfg
        self.id = cfg.node_id
        self.hub, self.port = hub, port
        self.joint_index = joint_index
        self.truth_fn = truth_fn
        self.od = import_od(cfg.eds, cfg.node_id) if cfg.eds else od406.cia406_dictionary(cfg.node_id, cfg, cfg.speed)
        hb = od406.od_variable(self.od, od406.PRODUCER_HEARTBEAT)
        if hb is None:
            raise ValueError(f"node {self.id}: the dictionary has no producer heartbeat time 0x1017")
        if cfg.heartbeat_ms:
            hb.default = hb.value = cfg.heartbeat_ms
        self._pos_var = od406.od_variable(self.od, od406.POSITION)
        if self._pos_var is None:
            raise ValueError(f"node {self.id}: the dictionary has no position value 0x6004")
        self.network = canopen.Network(port)
        self.network.NOTIFIER_CYCLE = 0.1
        self.node = canopen.LocalNode(cfg.node_id, self.od)
        self.network.add_node(self.node)
        self.network.unsubscribe(0, self.node.nmt.on_command)
        self.network.subscribe(0, self._on_nmt)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.lock = threading.RLock()
        self.faults: set[str] = set()
        self.tpdo = _Tpdo()
        rng = random.Random(seed * 1000 + cfg.node_id)
        self._phase_ns = int((cfg.phase_ms if cfg.phase_ms is not None else rng.uniform(0, 1)) * 1e6)
        self._next_due: int | None = None
        self._sync_cob = 0x80
        self._sync_count = 0
        self._history: collections.deque[tuple[int, float]] = collections.deque(maxlen=256)
        self._last = (0, 0, 0)  # (raw position, speed LSB, relative counts)
        self._last_sent: bytes | None = None
        self._garbage_k = 0
        self.pdos_sent = 0

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        self.network.connect()
        self._reboot(full=True)

    def stop(self) -> None:
        self.node.nmt.stop_heartbeat()
        try:
            self.network.disconnect()
        except Exception as exc:  # the receive thread's own error, re-raised by canopen's check()
            log.debug("node %d: %s on disconnect", self.id, exc)

    def _reboot(self, full: bool) -> None:
        """Power-on / reset node (full) or reset communication: boot-up, then PRE-OPERATIONAL."""
        with self.lock:
            nmt = self.node.nmt
            nmt.stop_heartbeat()
            if full:
                self.node.data_store.clear()
            else:
                for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
                    del self.node.data_store[index]
            self._sync_count = 0
            self._next_due = None
            self.tpdo = self._read_tpdo()
            if self._on_sync in self.network.subscribers.get(self._sync_cob, []):
                self.network.unsubscribe(self._sync_cob, self._on_sync)
            self._sync_cob = self._value(od406.COB_ID_SYNC, 0) & 0x7FF
            self.network.subscribe(self._sync_cob, self._on_sync)
            nmt.send_command(od406.NMT_RESET_NODE)  # state INITIALISING: sends the boot-up message
            nmt.send_command(od406.NMT_ENTER_PREOP)  # and starts the heartbeat at 0x1017
            if "stop_heartbeat" in self.faults:
                nmt.stop_heartbeat()

    # -- object dictionary --------------------------------------------------------------
    def _value(self, index: int, sub: int, pending: tuple[int, int, bytes] | None = None) -> int:
        var = od406.od_variable(self.od, index, sub)
        if var is None:
            raise KeyError(f"0x{index:04X}:{sub}")
        if pending is not None and pending[:2] == (index, sub):
            return int(var.decode_raw(pending[2]))
        return int(var.decode_raw(self.node.get_data(index, sub)))

    def _read_tpdo(self, pending: tuple[int, int, bytes] | None = None) -> _Tpdo:
        if od406.od_variable(self.od, od406.TPDO_COMM, 1) is None:
            return _Tpdo()
        cob = self._value(od406.TPDO_COMM, 1, pending)
        t = _Tpdo(
            cob_id=cob & 0x7FF,
            enabled=not cob & od406.PDO_DISABLED,
            trans_type=self._value(od406.TPDO_COMM, 2, pending),
        )
        if od406.od_variable(self.od, od406.TPDO_COMM, 5) is not None:
            t.event_timer_ms = self._value(od406.TPDO_COMM, 5, pending)
        for k in range(1, self._value(od406.TPDO_MAP, 0, pending) + 1):
            entry = self._value(od406.TPDO_MAP, k, pending)
            if entry:
                t.entries.append((entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF))
        return t

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        if index == od406.POSITION:
            return self._signed(self._last[0], od)
        if index == od406.SPEED and subindex == 1:
            return self._last[1]
        return None

    @staticmethod
    def _signed(raw: int, var) -> int:
        if var.data_type in SIGNED_TYPES and raw >= 1 << (len(var) - 1):
            return raw - (1 << len(var))
        return raw

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        """Checks as CiA 301 asks, then the new TPDO configuration (called before canopen stores ``data``)."""
        with self.lock:
            if index == od406.PRODUCER_HEARTBEAT and "stop_heartbeat" in self.faults:
                # canopen's NMT callback (registered first) restarted the heartbeat for this
                # write; the fault holds it off.
                self.node.nmt.stop_heartbeat()
            if index == od406.TPDO_MAP:
                value = od.decode_raw(data)
                if subindex == 0:
                    bits = 0
                    for k in range(1, value + 1):
                        bits += self._value(od406.TPDO_MAP, k) & 0xFF
                    if bits > 64:
                        raise SdoAbortedError(ABORT_PDO_TOO_LONG)
                else:
                    if self._value(od406.TPDO_MAP, 0) != 0:
                        raise SdoAbortedError(ABORT_STATE)  # disable the mapping (sub 0 = 0) first
                    if value:
                        var = od406.od_variable(self.od, value >> 16, (value >> 8) & 0xFF)
                        if var is None:
                            raise SdoAbortedError(ABORT_NOT_IN_OD)
                        if not var.pdo_mappable or len(var) != value & 0xFF:
                            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
            if index in (od406.TPDO_COMM, od406.TPDO_MAP):
                self.tpdo = self._read_tpdo((index, subindex, bytes(data)))
                self._next_due = None

    # -- NMT ----------------------------------------------------------------------------
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 2 or data[1] not in (0, self.id):
            return
        cmd = data[0]
        if cmd == od406.NMT_RESET_NODE:
            self._reboot(full=True)
        elif cmd == od406.NMT_RESET_COMM:
            self._reboot(full=False)
        elif cmd in (od406.NMT_START, od406.NMT_STOP, od406.NMT_ENTER_PREOP):
            with self.lock:
                self.node.nmt.send_command(cmd)
                self._next_due = None

    @property
    def heartbeat_ms(self) -> int:
        return self._value(od406.PRODUCER_HEARTBEAT, 0)

    @property
    def operational(self) -> bool:
        return self.node.nmt._state == od406.NMT_OPERATIONAL

    # -- sampling and PDOs --------------------------------------------------------------
    def _sample(self, now_ns: int, truth: Sequence[float] | None) -> tuple[int, int, int]:
        if "freeze" in self.faults:
            return self._last
        if truth is None:
            return self._last
        exact = od406.joint_to_counts_exact(float(truth[self.joint_index]), self.cfg)
        c = int(round(exact))
        # Speed over about the gate time, from the encoder's internal (interpolated) position,
        # which is finer than a count: the newest earlier sample at least a gate old, else the
        # oldest one there is.
        gate_ns = int(self.cfg.speed_gate_ms * 1e6)
        hist = self._history
        while len(hist) > 1 and now_ns - hist[1][0] >= gate_ns:
            hist.popleft()
        if hist and now_ns - hist[0][0] > 20 * gate_ns:
            hist.clear()  # after a long pause: no speed from stale samples
        speed = 0
        if hist and now_ns > hist[0][0]:
            t0, x0 = hist[0]
            speed = round((exact - x0) / ((now_ns - t0) * 1e-9) / self.cfg.speed_scale)
            speed = max(-32768, min(32767, speed))
        hist.append((now_ns, exact))
        self._last = (od406.raw_position(c, self.cfg), speed, c)
        return self._last

    def _pdo_data(self, sample: tuple[int, int, int]) -> bytes:
        out = bytearray()
        for index, sub, bits in self.tpdo.entries:
            var = od406.od_variable(self.od, index, sub)
            if var is None:
                continue
            if index == od406.POSITION:
                out += var.encode_raw(self._signed(sample[0], var))
            elif index == od406.SPEED and sub == 1:
                out += var.encode_raw(sample[1])
            else:
                out += bytes(self.node.get_data(index, sub))[: bits // 8]
        return bytes(out)

    def _frames(self, now_ns: int, truth: Sequence[float] | None, only_if_changed: bool = False) -> list:
        """The TPDO (and injected garbage) to send now; the node lock is held."""
        if "stop_pdo" in self.faults or not self.tpdo.enabled:
            return []
        data = self._pdo_data(self._sample(now_ns, truth))
        if only_if_changed and data == self._last_sent:
            return []
        self._last_sent = data
        self.pdos_sent += 1
        frames = [(self.port, (self.tpdo.cob_id, False, data))]
        if "garbage" in self.faults:
            frames.append((self.port, self._garbage()))
        return frames

    def _garbage(self) -> tuple[int, bool, bytes]:
        k = self._garbage_k = self._garbage_k + 1
        cob = self.tpdo.cob_id
        choices = [
            (cob, False, b"\x01\x02"),
            (cob, False, b""),
            (0x700 + self.id, False, b""),
            (0x700 + self.id, False, b"\x42"),
            (0x80 + self.id, False, b"\x00\x81\x11"),
        ]
        return choices[k % len(choices)]

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            t = self.tpdo
            if not (self.operational and t.enabled and t.trans_type <= 240):
                return
            self._sync_count += 1
            if t.trans_type and self._sync_count % t.trans_type:
                return
            truth = self.truth_fn()
            frames = self._frames(time.monotonic_ns(), truth, only_if_changed=t.trans_type == 0)
        if frames:
            self.hub.submit(frames)

    def next_due_ns(self, now_ns: int) -> int | None:
        """When the event timer next fires (None: no timer-driven TPDO now)."""
        with self.lock:
            t = self.tpdo
            if not (self.operational and t.enabled and t.trans_type >= 254 and t.event_timer_ms > 0):
                self._next_due = None
                return None
            if self._next_due is None:
                self._next_due = now_ns + self._phase_ns % (t.event_timer_ms * 1_000_000)
            return self._next_due

    def timer_frames(self, now_ns: int, truth: Sequence[float] | None) -> list:
        with self.lock:
            period = self.tpdo.event_timer_ms * 1_000_000
            if self._next_due is None or period <= 0:
                return []
            self._next_due += period
            if self._next_due < now_ns - period:
                self._next_due = now_ns + period  # fell far behind: skip, do not burst
            return self._frames(now_ns, truth)

    # -- faults -------------------------------------------------------------------------
    def set_fault(self, fault: str, on: bool) -> None:
        if fault not in FAULTS:
            raise ValueError(f"unknown encoder fault {fault!r}; known: {', '.join(FAULTS)}")
        if fault == "reboot":
            if on:
                self._reboot(full=True)
            return
        with self.lock:
            was = fault in self.faults
            (self.faults.add if on else self.faults.discard)(fault)
        if was == on:
            return
        if fault == "stop_heartbeat":
            if on:
                self.node.nmt.stop_heartbeat()
            else:
                self.node.nmt.start_heartbeat(self._value(od406.PRODUCER_HEARTBEAT, 0))
        elif fault == "bus_off":
            self.hub.set_bus_off(self.port.name, on)
            if not on:  # back on the bus: say so, then clear the error
                emcy = 0x80 + self.id
                self.hub.submit(
                    [
                        (self.port, (emcy, False, od406.EMCY_STRUCT.pack(0x8140, 0x11, b""))),
                        (self.port, (emcy, False, od406.EMCY_STRUCT.pack(0x0000, 0x00, b""))),
                    ]
                )


class PdoScheduler:
    """Event-timer TPDOs of all nodes from one thread, to absolute deadlines."""

    def __init__(
        self, nodes: list[Cia406Node], hub: CanHub, truth_fn: TruthFn, idle_s: float = 0.005, window_s: float = 0.0003
    ) -> None:
        self.nodes, self.hub, self.truth_fn, self.idle_s = nodes, hub, truth_fn, idle_s
        # A thread wakes some 0.1-0.5 ms after it asked to: nodes due within this window are
        # sent together, so that six unsynchronised 1 kHz timers do not need 6000 wake-ups/s.
        self.window_ns = int(window_s * 1e9)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="cia406-pdo-scheduler", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                wake = self._once()
            except Exception as exc:  # a broken truth source must not end the bus
                self.errors += 1
                log.warning("PDO scheduler: %s: %s", type(exc).__name__, exc)
                wake = time.monotonic_ns() + int(self.idle_s * 1e9)
            delay = (wake - time.monotonic_ns()) * 1e-9
            if delay > 0:
                self._stop.wait(delay)

    def _once(self) -> int:
        now = time.monotonic_ns()
        wake = now + int(self.idle_s * 1e9)
        due = []
        for node in self.nodes:
            d = node.next_due_ns(now)
            if d is None:
                continue
            if d <= now + self.window_ns:
                due.append(node)
            else:
                wake = min(wake, d)
        if due:
            truth = self.truth_fn()
            t_sample = time.monotonic_ns()  # when the value was taken (this thread may wait for the GIL)
            frames: list = []
            for node in due:
                frames += node.timer_frames(t_sample, truth)
                d = node.next_due_ns(now)
                if d is not None:
                    wake = min(wake, d)
            if frames:
                self.hub.submit(frames)
        return wake
