"""Adapters that hand mailboxes to drivers without drivers importing the gateway."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from gateway.ipc.mailbox import SharedSegment, Slot
from gateway.ipc.records import CAMERA_JPEG_BYTES, MAX_OOI_MARKERS, sim_layout


class SlotWriter:
    """``drivers.base.SampleWriter`` over a latest-value slot."""

    def __init__(self, slot: Slot) -> None:
        self.slot = slot

    def write(self, t_ns: int, valid: Any, **fields: Any) -> None:
        """``valid``: a bool, or one per element for per-joint records."""
        # Slot.write assembles the record privately and publishes it only if every field
        # was assigned: a failed assignment raises and publishes nothing.
        self.slot.write(t_ns=t_ns, valid=valid, **fields)


class SlotReader:
    """``drivers.base.CommandReader`` over a latest-value slot."""

    def __init__(self, slot: Slot) -> None:
        self.slot = slot
        self._out = np.zeros(1, slot.dtype)

    def read(self) -> Any:
        return self.slot.read(self._out)[0]


class SimLink:
    """The io/camera side of the simulation's shared memory.

    Attaches lazily and re-attaches after the simulator restarts, so a gateway can be
    started before ``hdlr-gateway sim`` and survive its restart.
    """

    def __init__(self, shm_name: str, n_joints: int, stale_after_ms: float = 200.0) -> None:
        self.shm_name = shm_name
        self.layout = sim_layout(n_joints)
        self.stale_after_ns = int(stale_after_ms * 1e6)
        self.segment: SharedSegment | None = None
        self._truth = np.zeros(1, self.layout.entries["truth"].dtype)
        self._faults = np.zeros(1, self.layout.entries["faults"].dtype)
        self._status = np.zeros(1, self.layout.entries["status"].dtype)
        self._next_attach = 0.0

    def _attach(self) -> bool:
        if self.segment is not None:
            return True
        now = time.monotonic()
        if now < self._next_attach:
            return False
        self._next_attach = now + 0.5
        try:
            self.segment = SharedSegment(self.layout, self.shm_name)
        except (FileNotFoundError, ValueError):
            self.segment = None
        return self.segment is not None

    def _alive(self) -> bool:
        if not self._attach():
            return False
        assert self.segment is not None
        st = self.segment.slot("status").read(self._status)[0]
        if time.monotonic_ns() - int(st["t_ns"]) > self.stale_after_ns:
            # The simulator stopped or restarted with a new segment: attach again later.
            self.segment.close()
            self.segment = None
            return False
        return True

    def truth(self) -> Any:
        if not self._alive():
            return None
        assert self.segment is not None
        return self.segment.slot("truth").read(self._truth)[0]

    def faults(self) -> Any:
        if self.segment is None:
            return np.zeros(1, self._faults.dtype)[0]
        return self.segment.slot("faults").read(self._faults)[0]

    def write_valves(self, t_ns: int, valves: np.ndarray, enabled: bool) -> None:
        if self.segment is None:
            return
        self.segment.slot("valves").write(t_ns=t_ns, valves=valves, enabled=enabled)

    def close(self) -> None:
        if self.segment is not None:
            self.segment.close()
            self.segment = None


class TargetWriter:
    """Writes a ``target`` message (``drivers.aruco_markers.TargetEstimator.to_message``)
    into the fixed-layout TARGET slot, so the io process can publish it."""

    def __init__(self, slot: Slot) -> None:
        self.slot = slot

    @staticmethod
    def _marker(dst: Any, src: dict[str, Any] | None) -> None:
        dst["id"] = int(src["id"]) if src else -1
        if not src or src.get("position") is None:  # a marker never seen: no pose
            dst["seen"] = dst["valid"] = False
            dst["position"], dst["quaternion"], dst["age_ms"] = 0.0, (1.0, 0.0, 0.0, 0.0), float("nan")
            return
        dst["seen"] = True
        dst["valid"] = bool(src["valid"])
        age = src.get("age_ms")
        dst["age_ms"] = float("nan") if age is None else float(age)
        dst["position"] = src["position"]
        dst["quaternion"] = src["quaternion"]

    def __call__(self, msg: dict[str, Any], count: int) -> None:
        oois = list(msg.get("ooi", []))[:MAX_OOI_MARKERS]
        offset = msg.get("offset") or {}
        rec = self.slot.stage()  # published only once every field is filled in
        rec["t_ns"] = int(msg["t_ns"])
        rec["valid"] = bool(msg.get("valid", False))
        rec["count"] = count
        self._marker(rec["tool"], msg.get("tool"))
        rec["n_ooi"] = len(oois)
        for i in range(MAX_OOI_MARKERS):
            self._marker(rec["ooi"][i], oois[i] if i < len(oois) else None)
        known = offset.get("position") is not None
        rec["offset"] = offset["position"] if known else (0.0, 0.0, 0.0)
        rec["distance_m"] = float(offset["distance_m"]) if known else float("nan")
        self.slot.publish()


class JpegWriter:
    """Writes the camera preview (a JPEG of the left image, ``camera/left/jpeg``) into the
    ``camera_jpeg`` slot for the io process to publish; an image larger than the slot is
    dropped, and said so by the return value."""

    def __init__(self, slot: Slot) -> None:
        self.slot = slot
        self.count = 0

    def __call__(self, jpeg: bytes, width: int, height: int, t_ns: int) -> bool:
        if len(jpeg) > CAMERA_JPEG_BYTES:
            return False
        self.count += 1
        rec = self.slot.begin()
        try:
            rec["count"] = self.count
            rec["t_ns"] = int(t_ns)
            rec["width"], rec["height"] = int(width), int(height)
            rec["length"] = len(jpeg)
            rec["data"][: len(jpeg)] = np.frombuffer(jpeg, np.uint8)
        finally:
            self.slot.commit()
        return True


class KinematicCameraPrediction:
    """Where the joint encoders put the eye-in-hand camera: ``T_world_cam =
    T_base_world⁻¹ · T_base_tcp(q) · T_tcp_sensor`` from the latest joints mailbox and the
    running extrinsics (re-read when a config reload or an applied calibration changes
    them).  The stereo_vo driver anchors each new VO session there (``predicted_pose``)."""

    def __init__(self, cfg: Any, segment: SharedSegment, source: str = "slam", max_age_ms: float = 200.0) -> None:
        self.chain = cfg.kinematics.chain()
        self.source = source
        self.joints = segment.slot("joints")
        self.config_slot = segment.slot("config_blob")
        self._joints = np.zeros(1, self.joints.dtype)
        self._blob = np.zeros(1, self.config_slot.dtype)
        self.max_age_ns = int(max_age_ms * 1e6)
        self.generation = 0
        self._set_extrinsics(cfg)

    def _set_extrinsics(self, cfg: Any) -> None:
        ext = cfg.sources[self.source].extrinsics
        self.T_world_base = np.linalg.inv(ext.T_base_world.matrix())
        self.T_tcp_sensor = ext.T_tcp_sensor.matrix()

    def _refresh(self) -> None:
        blob = self.config_slot.read(self._blob)[0]
        generation = int(blob["generation"])
        if generation == self.generation or generation == 0:
            return
        import json

        from gateway.config import ConfigError, parse_config

        try:
            cfg = parse_config(json.loads(bytes(blob["data"][: int(blob["length"])]).decode()), "<config reload>")
            self._set_extrinsics(cfg)
        except (ConfigError, ValueError, KeyError):
            pass  # the core refuses such a blob too; keep the extrinsics we have
        self.generation = generation

    def __call__(self, t_ns: int) -> np.ndarray | None:
        self._refresh()
        rec = self.joints.read(self._joints)[0]
        if not bool(np.all(rec["valid"])) or abs(int(rec["t_ns"]) - int(t_ns)) > self.max_age_ns:
            return None
        return self.T_world_base @ self.chain.forward(rec["positions"]) @ self.T_tcp_sensor
