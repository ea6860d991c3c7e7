"""The simulation process: the plant and its devices (``hdlr-gateway sim``).

It owns the simulation's shared-memory segment (truth for the mock drivers, the valve
input, fault flags), steps the plant at a fixed rate in its own time, publishes the ground
truth on ``<root>/sim/truth/**`` and answers fault injection on ``<root>/sim/fault``.
The gateway never subscribes to ``sim/**``; its mock drivers see only what a device would.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from typing import Any

import numpy as np
import zenoh

from core.se3 import pose_from_transform, transform_inverse
from gateway.config import GatewayConfig, ZenohConfig, parse_config
from gateway.mailbox import SharedSegment, unlink_segment
from gateway.records import SIM_FAULT_FLAGS, sim_layout
from gateway.zenoh_bus import zenoh_config
from sim_drivers.plant import Plant, default_hiab033_params, plant_params_from_dict

log = logging.getLogger("hdlr.sim")
VALVE_TIMEOUT_NS = 100_000_000  # the simulated valve controller's own comms watchdog


def build_plant(cfg: GatewayConfig) -> Plant:
    assert cfg.sim is not None
    chain = cfg.kinematics.chain()
    params = plant_params_from_dict(cfg.sim.plant, chain) if cfg.sim.plant else default_hiab033_params(nominal=chain)
    return Plant(params, seed=cfg.sim.seed)


def _pose_fields(field: Any, T: np.ndarray) -> None:
    p, q = pose_from_transform(T)
    field["position"] = p
    field["quaternion"] = q


def _pose_msg(T: np.ndarray, t_ns: int, source: str) -> dict[str, Any]:
    p, q = pose_from_transform(T)
    return {"t_ns": t_ns, "frame": "base", "position": [float(x) for x in p],
            "quaternion": [float(x) for x in q], "valid": True, "source": source}


class Simulation:
    def __init__(self, cfg: GatewayConfig) -> None:
        assert cfg.sim is not None, "the config has no sim: section"
        self.cfg = cfg
        self.sim = cfg.sim
        self.plant = build_plant(cfg)
        n = len(cfg.kinematics.joints)
        unlink_segment(self.sim.shm_name)  # one left by a simulator that was killed
        self.segment = SharedSegment(sim_layout(n), self.sim.shm_name, create=True)
        self.truth = self.segment.slot("truth")
        self.valves = self.segment.slot("valves")
        self.faults = self.segment.slot("faults")
        self.status = self.segment.slot("status")
        self.T_vo_base = transform_inverse(self.sim.T_base_vo.matrix())
        self.T_mocap_base = transform_inverse(self.sim.T_base_mocap.matrix())
        self.stop_requested = False
        self.session: zenoh.Session | None = None
        self.root = cfg.key_root
        self._fault_lock = threading.Lock()
        self.steps = 0

    # -- zenoh --------------------------------------------------------------------------
    def open_zenoh(self, z: ZenohConfig) -> None:
        self.session = zenoh.open(zenoh_config(z))
        self._pubs = {k: self.session.declare_publisher(f"{self.root}/sim/truth/{k}",
                                                        encoding=zenoh.Encoding.APPLICATION_JSON)
                      for k in ("tcp", "camera", "marker", "tool", "joints")}
        self._fault_q = self.session.declare_queryable(f"{self.root}/sim/fault", self._on_fault)

    def _on_fault(self, query: zenoh.Query) -> None:
        try:
            raw = query.payload.to_string() if query.payload is not None else "{}"
            args = json.loads(raw or "{}")
            if not isinstance(args, dict):
                raise ValueError("payload must be a JSON object of fault flags")
            unknown = set(args) - set(SIM_FAULT_FLAGS)
            if unknown:
                raise ValueError(f"unknown fault flags {sorted(unknown)}; known: {list(SIM_FAULT_FLAGS)}")
            result = self.set_faults(**{k: bool(v) for k, v in args.items()})
            query.reply(query.key_expr, json.dumps({"ok": True, "faults": result}))
        except (ValueError, json.JSONDecodeError) as exc:
            query.reply_err(json.dumps({"ok": False, "error": str(exc)}))

    def set_faults(self, **flags: bool) -> dict[str, bool]:
        with self._fault_lock:
            current = self.faults.read()[0]
            rec = self.faults.begin()
            for name in SIM_FAULT_FLAGS:
                rec[name] = flags.get(name, bool(current[name]))
            self.faults.commit()
            return {name: bool(rec[name]) for name in SIM_FAULT_FLAGS}

    # -- stepping -----------------------------------------------------------------------
    def step(self, dt_s: float, now_ns: int) -> None:
        cmd = self.valves.read()[0]
        fresh = 0 <= now_ns - int(cmd["t_ns"]) <= VALVE_TIMEOUT_NS
        enabled = bool(cmd["enabled"]) and fresh
        self.plant.step(dt_s, np.asarray(cmd["valves"]) if enabled else None, enabled)
        self.steps += 1
        T_tcp = self.plant.T_base_tcp()
        T_cam, T_rb, T_tool = self.plant.T_base_cam(), self.plant.T_base_rb(), self.plant.T_base_tool()
        rec = self.truth.begin()
        rec["t_ns"] = now_ns
        rec["t_sim_s"] = self.plant.t_s
        rec["q_link"] = self.plant.q_link
        rec["qd"] = self.plant.qd
        _pose_fields(rec["tcp"], T_tcp)
        _pose_fields(rec["camera"], T_cam)
        _pose_fields(rec["marker"], T_rb)
        _pose_fields(rec["tool"], T_tool)
        _pose_fields(rec["camera_in_vo"], self.T_vo_base @ T_cam)
        _pose_fields(rec["rb_in_mocap"], self.T_mocap_base @ T_rb)
        rec["valves_enabled"] = enabled
        self.truth.commit()
        self.status.write(heartbeat=self.steps, t_ns=now_ns, pid=os.getpid(), ready=True)

    def publish_truth(self, now_ns: int) -> None:
        if self.session is None:
            return
        p = self.plant
        self._pubs["tcp"].put(json.dumps(_pose_msg(p.T_base_tcp(), now_ns, "truth")))
        self._pubs["camera"].put(json.dumps(_pose_msg(p.T_base_cam(), now_ns, "truth")))
        self._pubs["marker"].put(json.dumps(_pose_msg(p.T_base_rb(), now_ns, "truth")))
        self._pubs["tool"].put(json.dumps(_pose_msg(p.T_base_tool(), now_ns, "truth")))
        self._pubs["joints"].put(json.dumps({"t_ns": now_ns, "names": list(self.cfg.joint_names),
                                             "positions": [float(x) for x in p.q_link],
                                             "valid": [True] * len(p.q_link),
                                             "valves_enabled": bool(self.truth.record["valves_enabled"]),
                                             "valves": [float(x) for x in self.valves.record["valves"]]}))

    def run(self, duration_s: float | None = None) -> None:
        period_ns = int(1e9 / self.sim.rate_hz)
        truth_every = max(1, int(round(self.sim.rate_hz / self.sim.truth_rate_hz)))
        start = time.monotonic_ns()
        deadline = start
        while not self.stop_requested:
            now = time.monotonic_ns()
            if duration_s is not None and now - start >= duration_s * 1e9:
                break
            self.step(period_ns * 1e-9, now)
            if self.steps % truth_every == 0:
                self.publish_truth(now)
            deadline += period_ns
            remaining = deadline - time.monotonic_ns()
            if remaining > 0:
                time.sleep(remaining * 1e-9)
            elif remaining < -10 * period_ns:
                deadline = time.monotonic_ns()  # fell far behind: the plant keeps its own dt
        # A last state, so that observers see the valves as the plant had them at the end.
        now = time.monotonic_ns()
        self.step(period_ns * 1e-9, now)
        self.publish_truth(now)

    def close(self) -> None:
        if self.session is not None:
            time.sleep(0.05)  # let the last truth messages leave before the session closes
            try:
                self._fault_q.undeclare()
                for pub in self._pubs.values():
                    pub.undeclare()
            except Exception:
                pass
            self.session.close()
            self.session = None
        self.segment.close()
        self.segment.unlink()


def sim_zenoh_config(cfg: GatewayConfig) -> ZenohConfig:
    """The simulator joins the gateway's Zenoh network by connecting to its listeners."""
    z = cfg.zenoh
    connect = list(z.connect) or list(z.listen)
    return ZenohConfig(mode="peer", connect=connect, multicast_scouting=z.multicast_scouting)


def sim_main(config_json: str, duration_s: float | None = None, with_zenoh: bool = True) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cfg = parse_config(json.loads(config_json), "<sim>")
    simulation = Simulation(cfg)
    signal.signal(signal.SIGTERM, lambda *_: setattr(simulation, "stop_requested", True))
    try:
        if with_zenoh:
            simulation.open_zenoh(sim_zenoh_config(cfg))
        simulation.run(duration_s)
    finally:
        simulation.close()
