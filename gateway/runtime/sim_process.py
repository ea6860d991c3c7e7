"""The simulation process: the plant and its devices (``hdlr-gateway sim``).

It owns the simulation's shared-memory segment (truth for the mock drivers, the valve
input, fault flags), steps the plant at a fixed rate in its own time, publishes the ground
truth on ``<root>/sim/truth/**`` and answers fault injection on ``<root>/sim/fault``.
The gateway never subscribes to ``sim/**``; its mock drivers see only what a device would.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from typing import Any

import numpy as np
import zenoh

from core.se3 import pose_from_transform, transform_inverse
from gateway.bus.commands import CommandError, SimFaultPayload, parse_payload
from gateway.bus.session import zenoh_config
from gateway.config import GatewayConfig, ZenohConfig, parse_config
from gateway.ipc.mailbox import SharedSegment, Slot, unlink_segment
from gateway.ipc.records import SIM_FAULT_FLAGS, sim_layout
from gateway.runtime.sim_can_process import CAN_FAULT_FLAGS, CanDeviceProcess, CanProcessArgs
from sim_drivers.modbus_valve_server import ModbusValveDevice
from sim_drivers.natnet_server import NatNetServer
from sim_drivers.plant import Plant, default_hiab033_params, plant_params_from_dict

log = logging.getLogger("hdlr.sim")
VALVE_TIMEOUT_NS = 100_000_000  # the simulated valve controller's own comms watchdog
ORPHAN_LINGER_NS = 500_000_000  # how long the simulated devices outlive a dead supervisor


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
    return {
        "t_ns": t_ns,
        "frame": "base",
        "position": [float(x) for x in p],
        "quaternion": [float(x) for x in q],
        "valid": True,
        "source": source,
    }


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
        self.natnet: NatNetServer | None = None
        self.can: CanDeviceProcess | None = None
        self.valve_device: ModbusValveDevice | None = None
        self._device_faults: dict[str, bool] = {}
        self._can_faults: dict[str, bool] = {}

    # -- devices that speak real protocols ------------------------------------------------
    def uses_natnet(self) -> bool:
        marker = self.cfg.sources.get("marker")
        return marker is not None and marker.driver.get("type") == "natnet"

    def start_devices(self) -> None:
        """Each simulated device the config's drivers talk to; one that cannot start is
        logged and leaves the others running."""
        self._start_natnet()
        self._start_can()
        self._start_valve_controller()

    def _start_natnet(self) -> None:
        """The simulated Motive (a thread of this process) when the marker source is NatNet."""
        if not self.uses_natnet() or self.natnet is not None:
            return
        # The server thread reads through Slot views of its own (a Slot's scratch buffer is
        # not shared between threads); the plant loop stays the only writer.
        entries = self.segment.layout.entries
        truth = Slot(self.segment.buf, entries["truth"])
        faults = Slot(self.segment.buf, entries["faults"])
        truth_out, faults_out = np.zeros(1, truth.dtype), np.zeros(1, faults.dtype)

        def pose():
            if not truth.try_read(truth_out) or truth_out[0]["t_ns"] == 0:
                return None
            rb = truth_out[0]["rb_in_mocap"]
            return int(truth_out[0]["t_ns"]), rb["position"].copy(), rb["quaternion"].copy()

        def injected():
            if not faults.try_read(faults_out):
                return {}
            f = faults_out[0]
            return {
                "stop": bool(f["stop_marker"]),
                "invalid": bool(f["invalid_marker"]),
                "malformed": bool(f["malformed_marker"]),
            }

        n = self.sim.natnet
        try:
            self.natnet = NatNetServer(n, pose, injected).start()
        except OSError as exc:
            # The plant and the other devices carry on; the marker driver reports FAULT
            # ("no SERVERINFO from Motive at ...") and this says why.
            log.error("%s (sim.natnet.command_port / data_port; another gateway or Motive on them?)", exc)
            return
        log.info(
            "simulated Motive: NatNet %s on %s command %d data %d, rigid body %r (id %d) at %g Hz",
            n.natnet_version,
            n.address,
            n.command_port,
            n.data_port,
            n.rigid_body_name,
            n.rigid_body_id,
            n.rate_hz,
        )

    def _start_can(self) -> None:
        """The CAN hub and CiA 406 encoder nodes, in a child process of their own
        (``gateway/runtime/sim_can_process.py`` says why), when the encoders speak CANopen."""
        if self.cfg.encoders.driver.get("type") != "canopen_encoders" or self.can is not None:
            return
        if self.sim.can is None:
            log.error("encoders use canopen_encoders but the config has no sim.can section: no simulated bus")
            return
        args = CanProcessArgs(
            can=self.sim.can.model_dump(mode="json"),
            joint_names=tuple(self.cfg.joint_names),
            segment_name=self.segment.name,
            nice=self.sim.can_nice if self.sim.can_nice is not None else self.sim.nice,
            sched_fifo_priority=self.sim.sched_fifo_priority,
        )
        try:
            self.can = CanDeviceProcess(args).start()
            if any(self._can_faults.values()):
                self.can.set_faults(self._can_faults)  # a restarted bus keeps the faults set meanwhile
        except RuntimeError as exc:
            log.error("simulated CAN bus not started: %s (sim.can.port taken?)", exc)
            self.can = None
            return
        log.info(
            "simulated CAN: socketcand hub on 127.0.0.1:%s, %d CiA 406 nodes (process of its own)",
            self.can.port,
            len(self.sim.can.nodes),
        )

    def _watch_can(self) -> None:
        """A CAN process that died is started again (its bus was down meanwhile, as with the
        ``can_hub_down`` fault: the gateway's driver reconnects)."""
        if self.can is not None and not self.can.alive():
            log.error("the simulated CAN process died (exit code %s): starting it again", self.can.exitcode)
            self.can.stop()
            self.can = None
            self._start_can()

    def _start_valve_controller(self) -> None:
        """The Modbus TCP valve controller when the valves speak Modbus; it feeds the plant."""
        if self.cfg.valves.driver.get("type") != "modbus_valves" or self.valve_device is not None:
            return
        # The device thread is the only writer of the plant's valve input slot.
        valves = Slot(self.segment.buf, self.segment.layout.entries["valves"])

        def apply(t_ns: int, fractions: np.ndarray, enabled: bool) -> None:
            valves.write(t_ns=t_ns, valves=fractions, enabled=enabled)

        try:
            device = ModbusValveDevice.from_config(self.cfg.valves.driver, self.sim.valve_controller, apply)
            device.start()
        except (OSError, RuntimeError, ValueError) as exc:
            log.error("simulated Modbus valve controller not started: %s (port taken?)", exc)
            return
        self.valve_device = device

    def apply_device_faults(self) -> None:
        """Map the sim/fault flags onto the protocol devices (called from the plant loop); those
        of the CAN bus go to its process when they change."""
        faults = self.faults.read()[0]
        can_state = {name: bool(faults[name]) for name in CAN_FAULT_FLAGS}
        if can_state != self._can_faults and self.can is not None:
            self.can.set_faults(can_state)
        self._can_faults = can_state
        state = {name: bool(faults[name]) for name in DEVICE_FAULTS}
        if state == self._device_faults:
            return
        previous, self._device_faults = self._device_faults, state

        def changed(name: str) -> bool:
            return state[name] != previous.get(name, False)

        if changed("modbus_gone"):
            if state["modbus_gone"] and self.valve_device is not None:
                self.valve_device.stop()
                self.valve_device = None
            elif not state["modbus_gone"]:
                self._start_valve_controller()
                previous = {
                    k: (v if k not in ("reject_valves", "valve_watchdog") else False) for k, v in previous.items()
                }
        if self.valve_device is not None:
            if state["reject_valves"] != previous.get("reject_valves", False):
                self.valve_device.set_fault("reject_writes", state["reject_valves"])
            if state["valve_watchdog"] != previous.get("valve_watchdog", False):
                self.valve_device.set_fault("stop_answering", state["valve_watchdog"])
        # malformed_marker is read by the simulated Motive itself, every frame

    def stop_devices(self) -> None:
        if self.natnet is not None:
            self.natnet.close()
            self.natnet = None
        if self.can is not None:
            self.can.stop()
            self.can = None
        if self.valve_device is not None:
            self.valve_device.stop()
            self.valve_device = None

    # -- zenoh --------------------------------------------------------------------------
    def open_zenoh(self, z: ZenohConfig) -> None:
        self.session = zenoh.open(zenoh_config(z))
        self._pubs = {
            k: self.session.declare_publisher(f"{self.root}/sim/truth/{k}", encoding=zenoh.Encoding.APPLICATION_JSON)
            for k in ("tcp", "camera", "marker", "tool", "joints")
        }
        self._ooi_truth = self._ooi_boards()
        for name in self._ooi_truth:
            self._pubs[f"ooi/{name}"] = self.session.declare_publisher(
                f"{self.root}/sim/truth/ooi/{name}", encoding=zenoh.Encoding.APPLICATION_JSON
            )
        self._fault_q = self.session.declare_queryable(f"{self.root}/sim/fault", self._on_fault)

    def _ooi_boards(self) -> dict[str, np.ndarray]:
        """``T_base_board`` of each OOI board of the simulated camera's scene (position: the
        board's point on the wall, z: the wall's outward normal), built the way the camera
        builds its scene: the wall square-on to the VO start frame (sim.T_base_vo)."""
        slam = self.cfg.sources.get("slam")
        camera = (slam.driver.get("camera") or {}) if slam is not None else {}
        if camera.get("type") != "sim" or not camera.get("ooi_boards"):
            return {}
        from sim_drivers.sim_stereo_vo import SimulatedCameraConfig
        from sim_drivers.stereo_scene import wall_facing

        c = SimulatedCameraConfig.model_validate(camera)
        T_base_wall = wall_facing(np.linalg.inv(self.T_vo_base), c.wall_distance_m)
        out = {}
        for b in c.ooi_boards:
            T = np.eye(4)
            T[:3, 3] = [b.x_m, b.y_m, 0.0]
            out[b.name] = T_base_wall @ T
        return out

    def _on_fault(self, query: zenoh.Query) -> None:
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            # the same strict schema as the gateway's commands: "false" is not a boolean
            args = parse_payload(SimFaultPayload, raw).model_dump(exclude_none=True)
            result = self.set_faults(**args)
            query.reply(query.key_expr, json.dumps({"ok": True, "faults": result}))
        except CommandError as exc:
            query.reply_err(json.dumps({"ok": False, "error": str(exc)}))
        except Exception as exc:  # never let a fault query take the simulator down
            query.reply_err(json.dumps({"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}))

    def set_faults(self, **flags: bool) -> dict[str, bool]:
        with self._fault_lock:
            current = self.faults.read()[0]
            rec = self.faults.stage()
            for name in SIM_FAULT_FLAGS:
                rec[name] = flags.get(name, bool(current[name]))
            self.faults.publish()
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
        rec = self.truth.stage()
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
        self.truth.publish()
        self.status.write(heartbeat=self.steps, t_ns=now_ns, pid=os.getpid(), ready=True)

    def publish_truth(self, now_ns: int) -> None:
        if self.session is None:
            return
        p = self.plant
        self._pubs["tcp"].put(json.dumps(_pose_msg(p.T_base_tcp(), now_ns, "truth")))
        self._pubs["camera"].put(json.dumps(_pose_msg(p.T_base_cam(), now_ns, "truth")))
        self._pubs["marker"].put(json.dumps(_pose_msg(p.T_base_rb(), now_ns, "truth")))
        self._pubs["tool"].put(json.dumps(_pose_msg(p.T_base_tool(), now_ns, "truth")))
        for name, T_board in self._ooi_truth.items():
            self._pubs[f"ooi/{name}"].put(json.dumps(_pose_msg(T_board, now_ns, "truth")))
        self._pubs["joints"].put(
            json.dumps(
                {
                    "t_ns": now_ns,
                    "names": list(self.cfg.joint_names),
                    "positions": [float(x) for x in p.q_link],
                    "valid": [True] * len(p.q_link),
                    "valves_enabled": bool(self.truth.record["valves_enabled"]),
                    "valves": [float(x) for x in self.valves.record["valves"]],
                }
            )
        )

    def run(self, duration_s: float | None = None) -> None:
        period_ns = int(1e9 / self.sim.rate_hz)
        truth_every = max(1, int(round(self.sim.rate_hz / self.sim.truth_rate_hz)))
        self.start_devices()
        if self.sim.nice is not None:
            from gateway.runtime.realtime import nice_all_threads

            for msg in nice_all_threads(self.sim.nice):
                log.warning("sim process: %s", msg)
        if self.sim.sched_fifo_priority is not None:
            # after start-up (see fifo_all_threads): the device threads and the plant loop
            from gateway.runtime.realtime import fifo_all_threads

            for msg in fifo_all_threads(self.sim.sched_fifo_priority):
                log.warning("sim process: %s", msg)
        start = time.monotonic_ns()
        deadline = start
        from gateway.runtime.lifeline import ParentWatch

        parent = ParentWatch() if mp.parent_process() is not None else None
        linger_until: int | None = None
        while True:
            now = time.monotonic_ns()
            if linger_until is None:
                # the kernel's death signal (stop_requested) or, had it not come, the poll
                orphaned = parent is not None and (self.stop_requested or self.steps % 256 == 0) and parent.orphaned()
                if orphaned:
                    # The supervisor died: on a rig the valve controller and the plant outlive
                    # the computer that drove them, so the simulated ones serve a while longer
                    # -- io's last write (valves zero, on its own death signal) lands, or the
                    # controller's comms watchdog acts -- instead of freezing with the gateway.
                    linger_until = now + ORPHAN_LINGER_NS
                elif self.stop_requested:
                    break
            elif now >= linger_until:
                break
            if duration_s is not None and now - start >= duration_s * 1e9:
                break
            self.step(period_ns * 1e-9, now)
            if self.steps % truth_every == 0:
                self.publish_truth(now)
            self.apply_device_faults()  # every step: a fault takes effect within one plant period
            if self.steps % 256 == 0:
                self._watch_can()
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
        self.stop_devices()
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


DEVICE_FAULTS = ("reject_valves", "modbus_gone", "valve_watchdog")  # and CAN_FAULT_FLAGS, for the CAN process


SIM_CLIENT_SETTINGS = frozenset(
    {
        "transport/auth/usrpwd/user",
        "transport/auth/usrpwd/password",
        "transport/link/tls/root_ca_certificate",
        "transport/link/tls/enable_mtls",
        "transport/link/tls/connect_certificate",
        "transport/link/tls/connect_private_key",
        "transport/shared_memory/enabled",
    }
)


def sim_zenoh_config(cfg: GatewayConfig) -> ZenohConfig:
    """The simulator joins the gateway's Zenoh network by connecting to its listeners (or to
    what the gateway connects to: a site's router), under the gateway's own Zenoh user where
    the site authenticates users (``transport/auth/usrpwd`` user and password, nothing else:
    the simulator serves no access control of its own)."""
    z = cfg.zenoh
    connect = list(z.connect) or list(z.listen)
    # With config/secure the simulator authenticates as the gateway's own session: its user
    # and password, and for TLS the CA (and with mTLS the gateway's client certificate).
    settings = {k: v for k, v in z.settings.items() if k in SIM_CLIENT_SETTINGS}
    # the same credentials given as one block (config/site): its user and password only,
    # never the router's dictionary file
    usrpwd = z.settings.get("transport/auth/usrpwd")
    if isinstance(usrpwd, dict) and usrpwd.get("user"):
        settings["transport/auth/usrpwd"] = {"user": usrpwd["user"], "password": usrpwd.get("password")}
    return ZenohConfig(mode="peer", connect=connect, multicast_scouting=z.multicast_scouting, settings=settings)


def sim_main(config_json: str, duration_s: float | None = None, with_zenoh: bool = True) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from gateway.runtime.lifeline import die_with_parent

    die_with_parent(signal.SIGTERM)  # a child of the supervisor goes with it (no-op standalone)
    cfg = parse_config(json.loads(config_json), "<sim>")
    simulation = Simulation(cfg)
    signal.signal(signal.SIGTERM, lambda *_: setattr(simulation, "stop_requested", True))
    try:
        if with_zenoh:
            simulation.open_zenoh(sim_zenoh_config(cfg))
        simulation.run(duration_s)
    finally:
        simulation.close()
