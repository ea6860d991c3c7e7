"""The simulation's CANopen side in one object: the socketcand hub and the encoder nodes.

For the simulation process (``gateway/runtime/sim_process.py``), which steps the plant in a plain
loop: ``CanEncoderDevices.start()`` returns at once and everything runs in threads of its
own (the hub's asyncio loop, one receive thread per node, the PDO scheduler, canopen's
heartbeat timers).  The nodes read the true joint values from ``truth_fn`` (e.g.
``lambda: link.truth()["q_link"]`` over the simulation's shared memory, or ``None`` while
there is none; they then hold their last value).

Config (the ``sim.can`` section, ``sim_drivers.can_config.SimCanConfig``)::

    can:
      port: 29536            # socketcand TCP port on 127.0.0.1 (0: any free port)
      channel: can0          # the bus name a client opens
      nodes:                 # one per encoder; scaling keys as in drivers.cia406.EncoderScaling
        - {joint: rotation, node_id: 1, counts_per_rev: 16384, revolutions: 4096}
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

from sim_drivers.can_config import SimCanConfig, SimNodeConfig
from sim_drivers.can_hub import TCP, CanHub
from sim_drivers.cia406_node import FAULTS, Cia406Node, PdoScheduler, TruthFn

log = logging.getLogger("hdlr.sim.can")

GATEWAY_FAULTS = ("bus_off", "drop_connection", "wire_garbage")


class CanEncoderDevices:
    """The hub and one CiA 406 node per configured joint; ``start``/``stop``/``set_fault``."""

    def __init__(
        self, config_block: SimCanConfig | dict[str, Any], joint_names: tuple[str, ...] | list[str], truth_fn: TruthFn
    ) -> None:
        self.config = (
            config_block if isinstance(config_block, SimCanConfig) else SimCanConfig.model_validate(config_block)
        )
        self.joint_names = tuple(joint_names)
        unknown = [n.joint for n in self.config.nodes if n.joint not in self.joint_names]
        if unknown:
            raise ValueError(
                f"sim.can.nodes: joint(s) {unknown} not in the kinematics (joints: {', '.join(self.joint_names)})"
            )
        self.truth_fn = truth_fn
        self._truth_lock = threading.Lock()
        self.truth_errors = 0
        self._truth_logged = 0.0
        self.hub: CanHub | None = None
        self.nodes: dict[int, Cia406Node] = {}
        self.scheduler: PdoScheduler | None = None

    def _truth(self) -> Sequence[float] | None:
        """``truth_fn`` for the nodes: one caller at a time (the scheduler and, in SYNC mode, every
        node's receive thread call it; a seqlock reader with one scratch buffer is not re-entrant),
        and a broken truth source makes the encoders hold their value instead of raising."""
        with self._truth_lock:
            try:
                q = self.truth_fn()
                if q is not None and len(q) < len(self.joint_names):
                    raise ValueError(f"truth has {len(q)} joint values, the kinematics {len(self.joint_names)}")
                return q
            except Exception as exc:
                self.truth_errors += 1
                if time.monotonic() - self._truth_logged > 5.0:
                    self._truth_logged = time.monotonic()
                    log.warning("CAN encoders: no truth (%s: %s); the nodes hold their values", type(exc).__name__, exc)
                return None

    @property
    def port(self) -> int | None:
        """The TCP port the hub listens on (useful with ``port: 0``)."""
        return self.hub.port if self.hub is not None else None

    def start(self) -> CanEncoderDevices:
        cfg = self.config
        self.hub = CanHub(cfg.host, cfg.port, cfg.channel).start()
        try:
            for n in cfg.nodes:
                accept = {0x000, 0x080, 0x600 + n.node_id}  # NMT, SYNC, its SDO server
                port = self.hub.attach_local(f"node{n.node_id}", accept)
                node = Cia406Node(n, self.hub, port, self.joint_names.index(n.joint), self._truth, cfg.seed)
                self.nodes[n.node_id] = node
                node.start()
            self.scheduler = PdoScheduler(list(self.nodes.values()), self.hub, self._truth)
            self.scheduler.start()
        except Exception:
            self.stop()
            raise
        log.info("CAN encoders: %d nodes on socketcand 127.0.0.1:%s %s", len(self.nodes), self.hub.port, cfg.channel)
        return self

    def stop(self) -> None:
        if self.scheduler is not None:
            self.scheduler.stop()
            self.scheduler = None
        for node in self.nodes.values():
            try:
                node.stop()
            except Exception as exc:
                log.warning("node %d did not stop cleanly: %s", node.id, exc)
        self.nodes.clear()
        if self.hub is not None:
            self.hub.stop()
            self.hub = None

    def _node(self, node_or_joint: int | str) -> Cia406Node:
        for node in self.nodes.values():
            if node_or_joint in (node.id, node.cfg.joint):
                return node
        raise KeyError(
            f"no simulated encoder node {node_or_joint!r}; nodes: "
            + ", ".join(f"{n.id} ({n.cfg.joint})" for n in self.nodes.values())
        )

    def set_fault(self, node_or_joint: int | str, fault: str, on: bool = True) -> None:
        """Inject or clear a fault of one node (by node id or joint name); see ``FAULTS``."""
        self._node(node_or_joint).set_fault(fault, on)

    def set_gateway_fault(self, fault: str, on: bool = True) -> None:
        """Faults of the gateway's side of the bus: ``bus_off`` (its controller off the bus),
        ``drop_connection`` (one-shot: the socketcand connections close), ``wire_garbage``
        (one-shot: text a socketcand client must skip)."""
        if self.hub is None:
            raise RuntimeError("the CAN devices are not running")
        if fault == "bus_off":
            self.hub.set_bus_off(TCP, on)
        elif fault == "drop_connection":
            if on:
                self.hub.drop_connections()
        elif fault == "wire_garbage":
            if on:
                self.hub.inject_wire_garbage(10)
        else:
            raise ValueError(f"unknown gateway-side CAN fault {fault!r}; known: {', '.join(GATEWAY_FAULTS)}")

    def status(self) -> dict[str, Any]:
        hub = self.hub
        return {
            "port": self.port,
            "clients": hub.n_clients if hub else 0,
            "hub": dict(hub.stats) if hub else {},
            "truth_errors": self.truth_errors,
            "nodes": {
                n.id: {
                    "joint": n.cfg.joint,
                    "state": n.node.nmt.state,
                    "pdos": n.pdos_sent,
                    "faults": sorted(n.faults),
                    "heartbeat_ms": n.heartbeat_ms,
                    "tpdo": {
                        "cob_id": n.tpdo.cob_id,
                        "enabled": n.tpdo.enabled,
                        "trans_type": n.tpdo.trans_type,
                        "event_timer_ms": n.tpdo.event_timer_ms,
                        "mapping": [f"{i:04X}:{s}" for i, s, _ in n.tpdo.entries],
                    },
                }
                for n in self.nodes.values()
            },
        }

    def __enter__(self) -> CanEncoderDevices:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["CanEncoderDevices", "SimCanConfig", "SimNodeConfig", "FAULTS", "GATEWAY_FAULTS"]
