"""The simulated CAN bus in a process of its own, a child of the simulation process.

Why a process: the simulation process steps the plant at 1 kHz in Python, and that loop
holds the process's GIL about 40 % of the time.  When the machine is busy, the OS takes
the plant thread off the CPU while it holds the GIL, and every other thread of the process
waits with it.  With the hub and the PDO scheduler as threads of that process, the
encoders' 4 ms TPDOs left in bursts with gaps of 30-110 ms (measured on the hub's own
clock: the scheduler's submissions waited that long for the hub's loop; the frames then
reached the gateway in under 9 ms).  The gateway rightly took those gaps for stale
encoders and HALTed about once a second.  Real encoders are hardware of their own; here
they get an interpreter of their own.  The plant, the simulated Motive and the Modbus
controller stay in the simulation process.

The child attaches to the simulation's segment and reads the true joint values from the
``truth`` slot, as the nodes did before.  The ``sim/fault`` flags that act on the bus come
over the pipe from the plant loop, which reads the flags every step anyway
(``CanDeviceProcess.set_faults``): a CAN fault takes effect within about one plant period,
as before, and the child sleeps in ``recv`` between them.  ``can_hub_down`` stops the hub
and its nodes; clearing it starts them again, with their faults applied afresh.  The
child gets the simulation's ``nice`` and ``sched_fifo_priority``, asks the kernel for
SIGTERM when the simulation process dies (``die_with_parent``), and stops when the parent
says so or closes its end of the pipe.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

log = logging.getLogger("hdlr.sim.can")

SPAWN = mp.get_context("spawn")
CAN_FAULT_FLAGS = ("stop_encoders", "freeze_encoder", "encoder_heartbeat_lost", "can_garbage", "can_hub_down")


@dataclass(frozen=True)
class CanProcessArgs:
    can: dict[str, Any]  # the sim.can section (SimCanConfig.model_dump())
    joint_names: tuple[str, ...]
    segment_name: str
    nice: int | None = None
    sched_fifo_priority: int | None = None


class CanDeviceProcess:
    """The simulation's handle on its CAN child: ``start`` (returns the hub's port or raises
    with the child's reason), ``alive``, ``stop``."""

    def __init__(self, args: CanProcessArgs) -> None:
        self.args = args
        self.port: int | None = None
        self._process: Any = None
        self._conn: Connection | None = None

    def start(self, timeout_s: float = 20.0) -> CanDeviceProcess:
        parent_end, child_end = SPAWN.Pipe()
        self._process = SPAWN.Process(target=can_main, args=(self.args, child_end), name="hdlr-sim-can", daemon=True)
        self._process.start()
        child_end.close()
        self._conn = parent_end
        try:
            if not parent_end.poll(timeout_s):
                raise RuntimeError(f"the simulated CAN process did not start within {timeout_s:g} s")
            kind, value = parent_end.recv()
        except (EOFError, OSError) as exc:
            self.stop()
            raise RuntimeError(f"the simulated CAN process died while starting (exit code {self.exitcode})") from exc
        except RuntimeError:
            self.stop()
            raise
        if kind != "started":
            self.stop()
            raise RuntimeError(str(value))
        self.port = int(value)
        return self

    @property
    def exitcode(self) -> int | None:
        return None if self._process is None else self._process.exitcode

    def set_faults(self, state: dict[str, bool]) -> None:
        """The CAN flags of ``sim/fault`` (``CAN_FAULT_FLAGS``), all of them, as they are now."""
        if self._conn is not None:
            try:
                self._conn.send(("faults", {name: bool(state.get(name, False)) for name in CAN_FAULT_FLAGS}))
            except (OSError, ValueError):
                pass  # the child died: _watch_can starts another, and it is sent the flags again

    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._conn is not None:
            try:
                self._conn.send(("stop", None))
            except (OSError, ValueError):
                pass  # the child is gone already
        if self._process is not None:
            self._process.join(timeout_s)
            if self._process.is_alive():
                log.warning("the simulated CAN process did not stop within %g s: killed", timeout_s)
                self._process.kill()
                self._process.join(2.0)
            self._process.close()
            self._process = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None


class _CanFaults:
    """The ``sim/fault`` flags that act on the CAN bus, applied to the running devices."""

    def __init__(self, joint_names: tuple[str, ...]) -> None:
        self.joint_names = joint_names
        self.applied: dict[str, bool] = {}

    def apply(self, devices: Any, state: dict[str, bool]) -> None:
        first = self.joint_names[0]
        if state["stop_encoders"] != self.applied.get("stop_encoders", False):
            for joint in self.joint_names:
                devices.set_fault(joint, "stop_pdo", state["stop_encoders"])
        for flag, node_fault in (
            ("freeze_encoder", "freeze"),
            ("encoder_heartbeat_lost", "stop_heartbeat"),
            ("can_garbage", "garbage"),
        ):
            if state[flag] != self.applied.get(flag, False):
                devices.set_fault(first, node_fault, state[flag])
        self.applied = dict(state)

    def forget(self) -> None:
        """A fresh bus: its faults are applied again."""
        self.applied = {}


def can_main(args: CanProcessArgs, conn: Connection) -> None:
    from gateway.ipc.mailbox import SharedSegment, Slot
    from gateway.ipc.records import sim_layout
    from gateway.runtime.lifeline import die_with_parent
    from sim_drivers.can_devices import CanEncoderDevices

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the terminal's ^C is the supervisor's to act on

    def on_term(*_: object) -> None:
        # at once, out of any wait: the bus goes with the simulation (the finally stops it),
        # as it did when it was threads of the simulation process.  Once: a second SIGTERM
        # came during the stop (seen after the simulation's SIGKILL) and cut the cleanup short.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)
    die_with_parent(signal.SIGTERM)
    # WARNING and above, as the simulation process says them (canopen's INFO chatter about
    # every node's NMT state is not the journal's business)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    segment = SharedSegment(sim_layout(len(args.joint_names)), args.segment_name, create=False)
    truth = Slot(segment.buf, segment.layout.entries["truth"])
    truth_out = np.zeros(1, truth.dtype)

    def q_link() -> Any:  # the true joint values, None before the plant's first step
        if not truth.try_read(truth_out) or truth_out[0]["t_ns"] == 0:
            return None
        return truth_out[0]["q_link"].copy()

    devices: CanEncoderDevices | None = None
    applied = _CanFaults(args.joint_names)
    state = dict.fromkeys(CAN_FAULT_FLAGS, False)
    try:
        try:
            devices = CanEncoderDevices(args.can, args.joint_names, q_link).start()
        except (OSError, RuntimeError, ValueError) as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            return
        _set_priority(args)
        conn.send(("started", devices.port))
        again = dict(args.can, port=devices.port)  # a restarted hub listens where the first did (port 0)
        while True:
            if devices is None and not state["can_hub_down"]:
                try:
                    devices = CanEncoderDevices(again, args.joint_names, q_link).start()
                    applied.forget()
                except (OSError, RuntimeError) as exc:
                    log.error("simulated CAN bus not restarted: %s (trying again)", exc)
            if devices is not None:
                if state["can_hub_down"]:
                    devices.stop()
                    devices = None
                else:
                    applied.apply(devices, state)
            if not conn.poll(0.5 if devices is not None or state["can_hub_down"] else 0.2):
                continue
            try:
                kind, value = conn.recv()
            except EOFError:
                break  # the simulation closed its end: it is going
            if kind == "stop":
                break
            if kind == "faults":
                state = dict(value)
    finally:
        try:
            if devices is not None:
                devices.stop()
        finally:
            segment.close()
            conn.close()


def _set_priority(args: CanProcessArgs) -> None:
    from gateway.runtime.realtime import fifo_all_threads, nice_all_threads

    if args.nice is not None:
        for msg in nice_all_threads(args.nice):
            log.warning("sim CAN process: %s", msg)
    if args.sched_fifo_priority is not None:
        for msg in fifo_all_threads(args.sched_fifo_priority):
            log.warning("sim CAN process: %s", msg)
