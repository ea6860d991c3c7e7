"""CANopen joint encoders (CiA 406) over python-can + canopen: the ``canopen_encoders`` driver.

One node per joint on one bus: ``socketcan`` on the machine, ``socketcand`` against the
simulator (``sim_drivers.can_devices``), or any python-can interface by name.

Start-up, per node (SDO, node in PRE-OPERATIONAL): check the device type (profile 406) and
the resolution objects against the config (0x6001 / 0x6002 / 0x6005) -- a mismatch is a
wrong device and ``start`` raises; write the heartbeat producer time 0x1017; map TPDO n
(0x1A00+n-1) to the position value 0x6004 and, where the dictionary has it, the speed
value 0x6030 sub 1; set its transmission type (254 with event timer 0x1800 sub 5, or
every n-th SYNC) and COB-ID; NMT start; wait for the OPERATIONAL heartbeat.  An optional
SYNC producer runs in a thread of the driver.

Samples: every received position PDO is decoded (``drivers.cia406``), timestamped on
receipt (``ctx.clock_ns``) less its age by the frame's bus timestamp (``timestamps: bus``,
the default: the kernel's receive time on socketcan, the daemon's on socketcand, both wall
clock of this host; a PDO older than the PDO timeout on arrival -- a backlog in a socket
buffer, or this process waiting for a CPU -- is counted as late, used with its bus time
while it is the newest sample (the core's freshness test then sees its true age) and
dropped when a newer sample was used already; a timestamp more than 5 s off is taken for
another clock and the receipt time is used) and written at once into the joints mailbox -- **one write per
received PDO**, the whole record: the latest position of every joint, ``valid`` per joint,
and ``t_ns`` = the receipt time of the *oldest* valid joint in it (so the core's freshness
test holds for every joint it uses).  Velocities come from 0x6030 where mapped, else NaN.
python-can's receive thread runs the callbacks; one lock serialises them with the monitor
task, which is the mailbox's other writer (validity changes without a PDO, e.g. timeouts).

A joint is invalid while its node is not configured, not OPERATIONAL by its heartbeat, its
heartbeat is older than ``heartbeat_timeout_ms``, its last PDO is older than
``pdo_timeout_ms``, (optionally) an EMCY is active, or the bus is down.  The bus is down
on a bus-off error frame, a receive or send error, or when no frame at all has been heard
for ``bus_silence_ms`` (a socketcand connection that closed, a cable pulled); then the
driver closes the bus and opens it again with exponential backoff
(``reconnect_min_s`` .. ``reconnect_max_s``) and configures the nodes again.  A node that
reboots (boot-up) or leaves OPERATIONAL is configured again, and so is one that stays
OPERATIONAL but sends no TPDO for max(1 s, 10 PDO timeouts) (its mapping was lost or
changed by someone else).  Malformed frames (short PDO, bad heartbeat, short EMCY) are
counted and ignored.  Nothing raises out of the driver after ``start``; everything is in
``health()`` (state, a detail of at most 118 characters, counters) and, per node, in
``status()``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import can
import canopen
import numpy as np
from canopen.objectdictionary import ObjectDictionary, ODVariable, import_od
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers import cia406 as od406
from drivers.base import Backoff, DriverConfig, DriverContext, Health, HealthState, JointSource, cancel_and_wait
from drivers.canopen_bus import BusListener, SyncProducer, open_bus
from drivers.canopen_encoders_config import CanopenEncodersConfig, NodeConfig, TpdoConfig
from drivers.canopen_setup import WrongDeviceError, check_device, map_tpdo

__all__ = ["CanopenEncoders", "CanopenEncodersConfig", "WrongDeviceError"]

MAX_BUS_AGE_NS = 5_000_000_000  # a bus timestamp further off than this is another clock, not a backlog


@dataclass
class _Channel:
    """One joint's encoder node: its configuration and live state (guarded by the driver lock)."""

    index: int
    cfg: NodeConfig
    tpdo: TpdoConfig
    od: ObjectDictionary
    cob_id: int
    mapped: list[ODVariable]
    frame: struct.Struct
    pdo_timeout_ns: int
    unwrap: od406.Unwrapper
    configured: bool = False
    configured_ns: int = 0
    job: concurrent.futures.Future | None = None
    next_config_ns: int = 0
    backoff: Backoff = field(default_factory=lambda: Backoff(0.0, 0.0))  # replaced in _make_channel
    problem: str = ""  # why the node is not configured
    wrong_device: str = ""
    nmt_state: int | None = None
    last_hb_ns: int = 0
    last_pdo_ns: int = 0
    last_bad_ns: int = 0
    last_late_ns: int = 0
    emcy_active: int = 0
    emcy_last: str = ""
    position: float = math.nan
    velocity: float = math.nan
    valid: bool = False
    counters: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(
            (
                "pdos",
                "bad_frames",
                "late_frames",
                "bad_timestamps",
                "emcy",
                "nmt_changes",
                "heartbeat_losses",
                "pdo_timeouts",
                "configs",
                "config_failures",
                "restarts",
            ),
            0,
        )
    )

    @property
    def label(self) -> str:
        return f"{self.cfg.joint}#{self.cfg.node_id}"

    @property
    def has_speed(self) -> bool:
        return len(self.mapped) > 1


class CanopenEncoders(JointSource):
    """CiA 406 encoders on CANopen, one node per joint (see the module docstring)."""

    role: ClassVar[str] = "source"
    Config = CanopenEncodersConfig
    config: CanopenEncodersConfig

    def __init__(self, config: DriverConfig, ctx: DriverContext) -> None:
        super().__init__(config, ctx)
        self._lock = threading.Lock()
        self._channels: list[_Channel] = []
        self._network: canopen.Network | None = None
        self._sync: SyncProducer | None = None
        self._syncs_sent = 0  # by SYNC producers of earlier connections
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None
        self._listener = BusListener(self._on_frame, self._bus_fault)
        self._hb_timeout_ns = int(self.config.heartbeat_timeout_ms * 1e6) if self.config.heartbeat_ms else 0
        self._running = False
        self._stopping = False
        # bus state
        self._bus_up = False
        self._bus_reason = "not connected"
        self._connected_ns = 0
        self._last_rx_ns = 0
        self._heard_node = False
        self._reconnect_at_ns = 0
        self._reconnect_backoff = Backoff(self.config.reconnect_min_s, self.config.reconnect_max_s)
        self._connect_job: concurrent.futures.Future | None = None
        self.counters = dict.fromkeys(
            ("writes", "reconnects", "connect_failures", "bus_off", "bus_errors", "restarted", "internal_errors"), 0
        )
        self._last_error = ""
        # mailbox record, preallocated
        self._n = 0
        self._positions = np.zeros(0)
        self._velocities = np.zeros(0)
        self._valid = np.zeros(0, bool)

    # == lifecycle ========================================================================
    async def start(self) -> None:
        cfg = self.config
        self._stopping = False
        self._channels = self._build_channels()
        self._loop = asyncio.get_running_loop()
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=len(self._channels) + 1, thread_name_prefix=f"{self.name}-canopen"
        )
        self.set_health(HealthState.STARTING, "opening the bus")
        self._running = True
        try:
            await asyncio.wait_for(self._initial_bringup(), cfg.start_timeout_s)
        except TimeoutError:
            pass  # nodes still configuring: the monitor carries on
        wrong = [f"{ch.label}: {ch.wrong_device}" for ch in self._channels if ch.wrong_device]
        if wrong:
            await self._shutdown()
            raise WrongDeviceError("; ".join(wrong))
        with self._lock:
            self._publish_locked(self.ctx.clock_ns())
        self._task = asyncio.create_task(self._monitor(), name=f"driver-{self.name}")

    async def _initial_bringup(self) -> None:
        assert self._loop is not None and self._executor is not None
        if not await self._loop.run_in_executor(self._executor, self._connect):
            return
        jobs = [self._submit_config(ch) for ch in self._channels]
        await asyncio.gather(*(asyncio.wrap_future(j) for j in jobs if j is not None), return_exceptions=True)

    async def stop(self) -> None:
        await cancel_and_wait(self._task)
        self._task = None
        await self._shutdown()
        self.set_health(HealthState.STOPPED, "stopped")

    async def _shutdown(self) -> None:
        self._stopping = True
        loop = asyncio.get_running_loop()
        if self._executor is not None:
            pending = [
                f for f in [self._connect_job, *(ch.job for ch in self._channels)] if f is not None and not f.done()
            ]
            await loop.run_in_executor(self._executor, self._close_network)  # ends SDO waits early
            if pending:  # each is bounded by the SDO timeout
                await asyncio.wait([asyncio.wrap_future(f) for f in pending], timeout=5.0)
            executor, self._executor = self._executor, None
            executor.shutdown(wait=True)  # idle workers: returns at once
        with self._lock:
            self._bus_up = False
            self._bus_reason = "stopped"
            for ch in self._channels:
                ch.configured = False
            if self.ctx.output is not None and self._n:
                self._publish_locked(self.ctx.clock_ns())
        self._running = False

    def _build_channels(self) -> list[_Channel]:
        cfg = self.config
        names = tuple(self.ctx.joint_names) or tuple(n.joint for n in cfg.nodes)
        by_joint = {n.joint: n for n in cfg.nodes}
        unknown = [n.joint for n in cfg.nodes if n.joint not in names]
        if unknown:
            raise ValueError(
                f"{self.name}: encoder node(s) for joint(s) {unknown} that the kinematics "
                f"does not have (joints: {', '.join(names)})"
            )
        missing = [j for j in names if j not in by_joint]
        if missing:
            raise ValueError(f"{self.name}: joint(s) {missing} have no encoder node in nodes")
        self._n = len(names)
        self._positions = np.full(self._n, math.nan)
        self._velocities = np.full(self._n, math.nan)
        self._valid = np.zeros(self._n, bool)
        return [self._channel(i, by_joint[j]) for i, j in enumerate(names)]

    def _channel(self, index: int, n: NodeConfig) -> _Channel:
        cfg = self.config
        where = f"{self.name}: node {n.node_id} ({n.joint})"
        if n.eds:
            try:
                od = import_od(n.eds, n.node_id)
            except FileNotFoundError:
                raise ValueError(f"{where}: EDS/DCF file {n.eds!r} not found") from None
            except Exception as exc:
                raise ValueError(f"{where}: cannot read EDS/DCF {n.eds!r}: {type(exc).__name__}: {exc}") from None
        else:
            od = od406.cia406_dictionary(n.node_id, n)
        t = n.tpdo or cfg.tpdo
        if (
            od406.od_variable(od, od406.TPDO_COMM + t.number - 1, 1) is None
            or od406.od_variable(od, od406.TPDO_MAP + t.number - 1, 0) is None
        ):
            raise ValueError(
                f"{where}: the dictionary has no TPDO{t.number} (0x{od406.TPDO_COMM + t.number - 1:04X}"
                f" / 0x{od406.TPDO_MAP + t.number - 1:04X})"
            )
        pos = od406.od_variable(od, od406.POSITION)
        if pos is None or not pos.pdo_mappable:
            raise ValueError(f"{where}: the dictionary has no PDO-mappable position value 0x6004")
        mapped = [pos]
        speed = od406.od_variable(od, od406.SPEED, 1)
        speed_ok = speed is not None and speed.pdo_mappable and speed.data_type in ODVariable.STRUCT_TYPES
        if t.speed == "on" and not speed_ok:
            raise ValueError(f"{where}: tpdo.speed is 'on' but the dictionary has no mappable speed value 0x6030 sub 1")
        if t.speed != "off" and speed_ok and speed is not None:
            mapped.append(speed)
        if any(v.data_type not in ODVariable.STRUCT_TYPES for v in mapped):
            raise ValueError(f"{where}: a mapped value has a data type that is not a number")
        fmt = "<" + "".join(ODVariable.STRUCT_TYPES[int(v.data_type or 0)].format.lstrip("<") for v in mapped)
        if t.mode == "event_timer" and od406.od_variable(od, od406.TPDO_COMM + t.number - 1, 5) is None:
            raise ValueError(
                f"{where}: event_timer mode but the dictionary has no event timer "
                f"0x{od406.TPDO_COMM + t.number - 1:04X} sub 5"
            )
        cob = t.cob_id if t.cob_id is not None else (0x180 + 0x100 * (t.number - 1) + n.node_id)
        if t.cob_id is None and t.number > 4:
            raise ValueError(f"{where}: TPDO{t.number} has no predefined COB-ID; set tpdo.cob_id")
        if cfg.pdo_timeout_ms is not None:
            timeout_ms = cfg.pdo_timeout_ms
        else:
            period = t.event_timer_ms if t.mode == "event_timer" else cfg.sync.period_ms * t.sync_every
            timeout_ms = max(10.0, 5 * period)
        return _Channel(
            index=index,
            cfg=n,
            tpdo=t,
            od=od,
            cob_id=cob,
            mapped=mapped,
            frame=struct.Struct(fmt),
            pdo_timeout_ns=int(timeout_ms * 1e6),
            unwrap=od406.Unwrapper(n),
            backoff=Backoff(self.config.reconnect_min_s, self.config.reconnect_max_s),
        )

    # == bus (executor threads) ============================================================
    def _connect(self) -> bool:
        """Open the bus and attach the nodes; False (and the reason in health) if it cannot."""
        self._close_network()
        b = self.config.bus
        try:
            bus = open_bus(b)
        except Exception as exc:
            with self._lock:
                self.counters["connect_failures"] += 1
                self._bus_down_locked(f"cannot open {b.interface} {b.channel}: {type(exc).__name__}: {exc}")
            return False
        net = canopen.Network(bus)
        net.NOTIFIER_CYCLE = 0.1
        net.NOTIFIER_SHUTDOWN_TIMEOUT = 2.0
        net.listeners.append(self._listener)  # type: ignore[arg-type]  # a can.Listener, as canopen's own
        for ch in self._channels:
            node = canopen.RemoteNode(ch.cfg.node_id, ch.od)
            node.sdo.RESPONSE_TIMEOUT = self.config.sdo_timeout_ms / 1000
            net.add_node(node)
            # Heartbeat and EMCY are parsed here (counted, checked), not by canopen.
            net.unsubscribe(0x700 + ch.cfg.node_id, node.nmt.on_heartbeat)
            net.unsubscribe(0x80 + ch.cfg.node_id, node.emcy.on_emcy)
            net.subscribe(0x700 + ch.cfg.node_id, self._heartbeat_cb(ch))
            net.subscribe(0x80 + ch.cfg.node_id, self._emcy_cb(ch))
            net.subscribe(ch.cob_id, self._pdo_cb(ch))
        now = self.ctx.clock_ns()
        with self._lock:
            self._network = net
            self._bus_up = True
            self._bus_reason = ""
            self._connected_ns = self._last_rx_ns = now
            self._heard_node = False
            for ch in self._channels:
                ch.configured = False
                ch.next_config_ns = 0
                ch.unwrap.reset()
        net.connect()
        if self.config.sync.producer:
            s = self.config.sync
            self._sync = SyncProducer(net, s.cob_id, s.period_ms / 1000, self._bus_fault, f"{self.name}-sync")
            self._sync.start()
        return True

    def _close_network(self) -> None:
        with self._lock:
            net, self._network = self._network, None
        if self._sync is not None:
            self._sync.halt.set()
            self._sync.join(1.0)
            self._syncs_sent += self._sync.sent
            self._sync = None
        if net is None:
            return
        try:
            net.disconnect()
        except Exception as exc:  # canopen re-raises the receive thread's error here
            with self._lock:
                self._last_error = f"{type(exc).__name__}: {exc}"[:80]

    def _configure(self, ch: _Channel) -> None:
        """SDO configuration and NMT start of one node (executor thread)."""
        net = self._network
        if net is None:
            return
        node: Any = net[ch.cfg.node_id]  # the RemoteNode added in _open_network
        cfg, t, now = self.config, ch.tpdo, self.ctx.clock_ns
        try:
            node.nmt.send_command(od406.NMT_ENTER_PREOP)
            if cfg.check_device:
                check_device(node, ch.od, ch.cfg)
            if cfg.heartbeat_ms:
                node.sdo[od406.PRODUCER_HEARTBEAT].raw = cfg.heartbeat_ms
                # This SDO answer came after every heartbeat the node sent before it took our
                # PRE-OPERATIONAL (one bus, in order): forget the state, wait for OPERATIONAL.
                with self._lock:
                    ch.nmt_state = None
            map_tpdo(
                node,
                t.number,
                ch.cob_id,
                ch.mapped,
                od406.TRANS_EVENT if t.mode == "event_timer" else t.sync_every,
                t.event_timer_ms if t.mode == "event_timer" else None,
            )
            node.nmt.send_command(od406.NMT_START)
            if cfg.heartbeat_ms:
                deadline = now() + int((2 * cfg.heartbeat_ms + cfg.sdo_timeout_ms) * 1e6)
                while now() < deadline and ch.nmt_state != od406.NMT_OPERATIONAL and not self._stopping:
                    time.sleep(0.002)
                if ch.nmt_state != od406.NMT_OPERATIONAL:
                    raise SdoCommunicationError("no OPERATIONAL heartbeat after NMT start")
        except WrongDeviceError as exc:
            self._config_failed(ch, str(exc), wrong=True)
        except SdoAbortedError as exc:
            self._config_failed(ch, f"SDO abort 0x{exc.code:08X}")
        except SdoCommunicationError as exc:
            self._config_failed(ch, f"no answer: {exc}")
        except (can.CanError, OSError, RuntimeError) as exc:
            self._config_failed(ch, f"bus: {type(exc).__name__}: {exc}")
            self._bus_fault(f"send failed: {type(exc).__name__}: {exc}")
        except Exception as exc:
            self._config_failed(ch, f"{type(exc).__name__}: {exc}")
        else:
            with self._lock:
                ch.configured = True
                ch.configured_ns = now()
                ch.problem = ch.wrong_device = ""
                ch.counters["configs"] += 1
                ch.last_hb_ns = max(ch.last_hb_ns, now())
                self._publish_locked(now())

    def _config_failed(self, ch: _Channel, why: str, wrong: bool = False) -> None:
        with self._lock:
            ch.configured = False
            ch.counters["config_failures"] += 1
            ch.problem = why[:60]
            ch.wrong_device = why if wrong else ""
            delay = ch.backoff.give_up_for_long() if wrong else ch.backoff.failed()
            ch.next_config_ns = self.ctx.clock_ns() + int(delay * 1e9)
            self._last_error = f"{ch.label}: {why}"[:80]

    def _submit_config(self, ch: _Channel) -> concurrent.futures.Future | None:
        if self._executor is None or self._stopping:
            return None
        ch.job = self._executor.submit(self._configure, ch)
        return ch.job

    # == receive path (python-can's receive thread) ========================================
    def _on_frame(self, msg: can.Message) -> None:
        now = self.ctx.clock_ns()
        if msg.is_error_frame:
            err = msg.arbitration_id
            with self._lock:
                if err & od406.CAN_ERR_RESTARTED:
                    self.counters["restarted"] += 1
                if not err & od406.CAN_ERR_BUSOFF:
                    self.counters["bus_errors"] += 1
                    return
                self.counters["bus_off"] += 1
            self._bus_fault("bus-off (CAN controller error frame)")
            return
        self._last_rx_ns = now

    def _bad_frame_locked(self, ch: _Channel, now: int) -> None:
        ch.counters["bad_frames"] += 1
        ch.last_bad_ns = now

    def _pdo_cb(self, ch: _Channel):
        frame, s = ch.frame, ch.cfg
        has_speed = ch.has_speed
        bus_ts = self.config.timestamps == "bus"

        def on_pdo(can_id: int, data: bytearray, timestamp: float) -> None:
            now = self.ctx.clock_ns()
            try:
                with self._lock:
                    if len(data) < frame.size:  # CiA 301: a shorter PDO is not processed
                        self._bad_frame_locked(ch, now)
                        return
                    if bus_ts:
                        # The frame's age by its bus timestamp: a backlog in a socket buffer must
                        # not pass for a fresh sample.
                        # (a non-finite stamp -- found by fuzzing -- is another clock too)
                        age_s = time.time() - timestamp if math.isfinite(timestamp) else math.inf
                        age_ns = int(age_s * 1e9) if abs(age_s) < MAX_BUS_AGE_NS * 1e-9 else MAX_BUS_AGE_NS
                        if -1_000_000_000 < age_ns < MAX_BUS_AGE_NS:
                            sampled = now - max(age_ns, 0)
                            if age_ns > ch.pdo_timeout_ns:
                                # Delivered late (this process waited for a CPU, or a socket
                                # buffer backed up): counted; used with its bus time if it is
                                # still the newest sample -- the core judges freshness by that
                                # time, so it is never taken for a fresh one, and the newest
                                # sample after a stall is not thrown away -- and dropped if
                                # a newer one was used already (a backlog out of order).
                                ch.counters["late_frames"] += 1
                                ch.last_late_ns = now
                                if sampled < ch.last_pdo_ns:
                                    return
                            now = max(sampled, ch.last_pdo_ns)  # never before the last one
                        else:  # not this host's wall clock: receipt time it is
                            ch.counters["bad_timestamps"] += 1
                    values = frame.unpack_from(data)
                    if now - ch.last_pdo_ns > ch.pdo_timeout_ns:
                        ch.unwrap.reset()  # after a gap the turn count may be off: start again
                    c = ch.unwrap(values[0])
                    try:
                        q = od406.counts_to_joint(c, s)
                        v = od406.speed_to_joint_velocity(values[1], c, s) if has_speed else math.nan
                    except ValueError:
                        self._bad_frame_locked(ch, now)
                        return
                    ch.position, ch.velocity, ch.last_pdo_ns = q, v, now
                    ch.backoff.succeeded()
                    ch.counters["pdos"] += 1
                    self._heard_node = True
                    self._publish_locked(now, only=ch)
            except Exception as exc:  # nothing leaves a driver
                self._internal_error(exc)

        return on_pdo

    def _heartbeat_cb(self, ch: _Channel):
        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            now = self.ctx.clock_ns()
            try:
                with self._lock:
                    state = data[0] & 0x7F if len(data) == 1 else -1
                    if state not in od406.NMT_STATE_NAMES:
                        self._bad_frame_locked(ch, now)
                        return
                    ch.last_hb_ns = now
                    self._heard_node = True
                    if state != ch.nmt_state:
                        if ch.nmt_state is not None:
                            ch.counters["nmt_changes"] += 1
                        ch.nmt_state = state
                        if ch.configured and state != od406.NMT_OPERATIONAL:
                            # rebooted (boot-up) or sent out of OPERATIONAL: configure it again
                            ch.configured = False
                            ch.next_config_ns = now
                            ch.problem = f"NMT {od406.NMT_STATE_NAMES[state]}"
                            ch.counters["restarts"] += 1
                        self._publish_locked(now)
            except Exception as exc:
                self._internal_error(exc)

        return on_heartbeat

    def _emcy_cb(self, ch: _Channel):
        def on_emcy(can_id: int, data: bytearray, timestamp: float) -> None:
            now = self.ctx.clock_ns()
            try:
                with self._lock:
                    try:
                        code, register, _ = od406.decode_emcy(data)
                    except ValueError:
                        self._bad_frame_locked(ch, now)
                        return
                    ch.counters["emcy"] += 1
                    ch.emcy_active = 0 if code & 0xFF00 == 0 else code
                    ch.emcy_last = f"0x{code:04X} {od406.emcy_text(code)} (reg 0x{register:02X})"
                    self._heard_node = True
                    if self.config.emcy_invalidates:
                        self._publish_locked(now)
            except Exception as exc:
                self._internal_error(exc)

        return on_emcy

    def _internal_error(self, exc: Exception) -> None:
        self.counters["internal_errors"] += 1
        self._last_error = f"{type(exc).__name__}: {exc}"[:80]

    # == validity and the mailbox ===========================================================
    def _valid_locked(self, ch: _Channel, now: int) -> bool:
        if not (self._bus_up and ch.configured and ch.last_pdo_ns):
            return False
        if now - ch.last_pdo_ns > ch.pdo_timeout_ns:
            return False
        if self._hb_timeout_ns:
            if ch.nmt_state != od406.NMT_OPERATIONAL or now - ch.last_hb_ns > self._hb_timeout_ns:
                return False
        if self.config.emcy_invalidates and ch.emcy_active:
            return False
        return math.isfinite(ch.position)

    def _refresh_locked(self, ch: _Channel, now: int) -> None:
        """Validity and values of one joint into the record arrays (counting what ended it)."""
        v = self._valid_locked(ch, now)
        if ch.valid and not v:
            if now - ch.last_pdo_ns > ch.pdo_timeout_ns:
                ch.counters["pdo_timeouts"] += 1
            if self._hb_timeout_ns and now - ch.last_hb_ns > self._hb_timeout_ns:
                ch.counters["heartbeat_losses"] += 1
        ch.valid = v
        i = ch.index
        self._valid[i] = v
        self._positions[i] = ch.position
        self._velocities[i] = ch.velocity

    def _publish_locked(self, now: int, only: _Channel | None = None) -> None:
        """Write the joints record (the caller holds the lock: one mailbox writer at a time).

        ``only``: a PDO of that joint arrived -- the others' validity is as the monitor last
        found it (at most ``monitor_period_ms`` old), which keeps a write per PDO cheap.
        """
        for ch in self._channels if only is None else (only,):
            self._refresh_locked(ch, now)
        oldest, latest = 0, 0
        for ch in self._channels:
            t = ch.last_pdo_ns
            if t > latest:
                latest = t
            if ch.valid and (not oldest or t < oldest):
                oldest = t
        self.counters["writes"] += 1
        if self.ctx.output is not None:
            self.output.write(
                oldest or latest or now,
                self._valid,
                positions=self._positions,
                velocities=self._velocities,
                count=self.counters["writes"],
            )

    def _bus_down_locked(self, reason: str) -> None:
        """Mark the bus down and schedule the next connection attempt (exponential backoff:
        from ``reconnect_min_s`` again after a connection on which nodes were heard)."""
        if self._bus_up and self._heard_node:
            self._reconnect_backoff.succeeded()
        delay = self._reconnect_backoff.failed()
        self._heard_node = False
        self._bus_up = False
        self._bus_reason = reason[:70]
        self._last_error = reason[:80]
        now = self.ctx.clock_ns()
        self._reconnect_at_ns = now + int(delay * 1e9)
        if self._n:
            self._publish_locked(now)

    def _bus_fault(self, reason: str) -> None:
        """Any thread: the bus is unusable; the monitor reconnects."""
        with self._lock:
            if self._bus_up:
                self._bus_down_locked(reason)

    # == the monitor task (the io process's asyncio loop) ===================================
    async def _monitor(self) -> None:
        period = self.config.monitor_period_ms / 1000
        while True:
            try:
                self._monitor_once()
            except Exception as exc:  # never let the monitor die
                self._internal_error(exc)
            await asyncio.sleep(period)

    def _monitor_once(self) -> None:
        now = self.ctx.clock_ns()
        cfg = self.config
        silence_ns = int((cfg.bus_silence_ms or cfg.heartbeat_timeout_ms) * 1e6)
        jobs_busy = any(ch.job is not None and not ch.job.done() for ch in self._channels)
        with self._lock:
            if self._bus_up and now - self._last_rx_ns > silence_ns and now - self._connected_ns > silence_ns:
                self._bus_down_locked(f"no frame for {(now - self._last_rx_ns) / 1e6:.0f} ms (connection lost?)")
            if any(self._valid_locked(ch, now) != ch.valid for ch in self._channels):
                self._publish_locked(now)
            bus_up = self._bus_up
            reconnect_due = not bus_up and now >= self._reconnect_at_ns
            for ch in self._channels:
                # OPERATIONAL but no TPDO long after configuration: the node lost its mapping
                # (reset between our SDO writes, or by another master): configure it again.
                quiet_ns = max(1_000_000_000, 10 * ch.pdo_timeout_ns) + int(ch.backoff.current_s * 1e9)
                alive = not self._hb_timeout_ns or (
                    ch.nmt_state == od406.NMT_OPERATIONAL and now - ch.last_hb_ns <= self._hb_timeout_ns
                )
                if bus_up and ch.configured and alive and now - max(ch.last_pdo_ns, ch.configured_ns) > quiet_ns:
                    ch.configured = False
                    ch.problem = "no PDO after configuration"
                    ch.counters["restarts"] += 1
                    ch.backoff.failed()
                    ch.next_config_ns = now
            to_configure = [
                ch
                for ch in self._channels
                if bus_up and not ch.configured and now >= ch.next_config_ns and (ch.job is None or ch.job.done())
            ]
        if (
            reconnect_due
            and not jobs_busy
            and (self._connect_job is None or self._connect_job.done())
            and self._executor is not None
            and not self._stopping
        ):
            with self._lock:
                self.counters["reconnects"] += 1
            self._connect_job = self._executor.submit(self._connect)
            return
        for ch in to_configure:
            self._submit_config(ch)

    # == health ============================================================================
    def health(self) -> Health:
        if not self._running:
            return self._health
        now = self.ctx.clock_ns()
        with self._lock:
            counters = dict(self.counters)
            for ch in self._channels:
                for k, v in ch.counters.items():
                    counters[k] = counters.get(k, 0) + v
            n_valid = sum(self._valid_locked(ch, now) for ch in self._channels)
            problems = [p for p in (self._channel_problem(ch, now) for ch in self._channels) if p]
            last = max((ch.last_pdo_ns for ch in self._channels), default=0) or None
            if not self._bus_up:
                wait = max(self._reconnect_at_ns - now, 0) / 1e9
                state, detail = HealthState.FAULT, f"bus down: {self._bus_reason}; retry in {wait:.1f} s"
            else:
                if n_valid == len(self._channels) and not problems:
                    state = HealthState.OK
                elif n_valid == 0:
                    state = (
                        HealthState.FAULT
                        if any(ch.configured or ch.problem for ch in self._channels)
                        else HealthState.STARTING
                    )
                else:
                    state = HealthState.DEGRADED
                detail = f"{n_valid}/{len(self._channels)} joints valid"
                if problems:
                    detail += "; " + "; ".join(problems)
            errors = sum(
                counters[k]
                for k in (
                    "bad_frames",
                    "late_frames",
                    "config_failures",
                    "connect_failures",
                    "bus_off",
                    "heartbeat_losses",
                    "pdo_timeouts",
                    "internal_errors",
                )
            )
        return Health(state, detail[:118], last_sample_ns=last, errors=errors, counters=counters)

    def _channel_problem(self, ch: _Channel, now: int) -> str:
        """One short phrase per node that is not fine (caller holds the lock)."""
        if ch.wrong_device:
            return f"{ch.label} wrong device"
        if not ch.configured:
            return f"{ch.label} {ch.problem or 'configuring'}"
        if self._hb_timeout_ns and now - ch.last_hb_ns > self._hb_timeout_ns:
            return f"{ch.label} hb lost"
        if self._hb_timeout_ns and ch.nmt_state != od406.NMT_OPERATIONAL:
            return f"{ch.label} NMT {od406.NMT_STATE_NAMES.get(ch.nmt_state or 0, '?')}"
        if not ch.last_pdo_ns or now - ch.last_pdo_ns > ch.pdo_timeout_ns:
            return f"{ch.label} no PDO"
        if ch.emcy_active:
            return f"{ch.label} EMCY 0x{ch.emcy_active:04X}"
        if ch.last_late_ns and now - ch.last_late_ns < 1_000_000_000:
            return f"{ch.label} late frames"
        if ch.last_bad_ns and now - ch.last_bad_ns < 1_000_000_000:
            return f"{ch.label} bad frames"
        return ""

    def status(self) -> dict[str, Any]:
        """Per-node detail for diagnostics and tests (not part of the health record)."""
        now = self.ctx.clock_ns()
        with self._lock:
            return {
                "bus_up": self._bus_up,
                "bus_reason": self._bus_reason,
                "last_error": self._last_error,
                "syncs_sent": self._syncs_sent + (self._sync.sent if self._sync is not None else 0),
                "counters": dict(self.counters),
                "nodes": {
                    ch.cfg.joint: {
                        "node_id": ch.cfg.node_id,
                        "valid": self._valid_locked(ch, now),
                        "configured": ch.configured,
                        "nmt": od406.NMT_STATE_NAMES.get(ch.nmt_state, None) if ch.nmt_state is not None else None,
                        "problem": self._channel_problem(ch, now),
                        "position": ch.position,
                        "velocity": ch.velocity,
                        "pdo_age_ms": (now - ch.last_pdo_ns) / 1e6 if ch.last_pdo_ns else None,
                        "heartbeat_age_ms": (now - ch.last_hb_ns) / 1e6 if ch.last_hb_ns else None,
                        "emcy_active": ch.emcy_active,
                        "emcy_last": ch.emcy_last,
                        "config_problem": ch.problem,
                        "counters": dict(ch.counters),
                    }
                    for ch in self._channels
                },
            }
