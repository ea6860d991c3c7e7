"""``cmd/positioning/goto`` with an ``ooi``: the P-V sequence run by the io process.

The io process owns the sequence (:class:`core.positioning.sequence.PositioningSequence`,
pure) and feeds it every loop turn (5 ms) with the core's latest telemetry record (joints,
kinematic TCP, mode, HALT reasons, controller) and the camera's ``target`` slot (tool and
OOI marker poses in ``cam``); the sequence's commands go to the core through the same
control-request path as every other command (``joint_goto`` targets, ``hold``, ``idle``).
The real-time loop therefore stays as it is: the sequence needs decisions every few
milliseconds at most, and the joint controller (``pipeline.controller.law: pt1``) does the
1 kHz part.  The state is published on the ``positioning`` key.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from core.positioning.local_calibration import LocalCalibration
from core.positioning.sequence import PositioningSequence, SequenceCommand, SequenceInputs, SequenceParams
from core.se3 import transform_from_pose
from gateway.bus.commands import CommandError, GotoPayload
from gateway.config import GatewayConfig
from gateway.ipc.records import CONTROLLERS, MODES, halt_reason_names


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    out[:3, :3] = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts])).mean().as_matrix()
    return out


class PositioningService:
    def __init__(self, cfg: GatewayConfig) -> None:
        self.cfg = cfg
        self.sequence: PositioningSequence | None = None
        self.last_calibration: LocalCalibration | None = None
        self.phase_changed = False
        self._phase: str | None = None

    def update_config(self, cfg: GatewayConfig) -> None:
        self.cfg = cfg

    @property
    def active(self) -> bool:
        return self.sequence is not None and not self.sequence.finished

    def start(self, args: GotoPayload, target_rec: Any) -> dict[str, Any]:
        """A new sequence for ``args.ooi`` (the caller has refused HALT); CommandError names
        what is wrong and nothing moves."""
        cfg = self.cfg
        assert args.ooi is not None  # the caller dispatches on it
        oois = cfg.positioning.oois
        if args.ooi not in oois:
            known = ", ".join(sorted(oois)) or "none configured (positioning.oois)"
            raise CommandError(f"ooi: unknown OOI {args.ooi!r} (known: {known})")
        if "slam" not in cfg.sources:
            raise CommandError("ooi: positioning needs the eye-in-hand camera (sources.slam) and its markers")
        if args.calibration == "reuse" and self.last_calibration is None:
            raise CommandError("calibration: 'reuse' but no local calibration has been made yet")
        ids = {int(target_rec["ooi"][i]["id"]) for i in range(int(target_rec["n_ooi"]))}
        missing = sorted(set(oois[args.ooi].marker_ids) - ids) if int(target_rec["count"]) else []
        if missing:
            raise CommandError(
                f"ooi: OOI {args.ooi!r} names marker ids {missing} that the camera's markers.ooi_ids do not track"
            )
        p = cfg.positioning
        params = SequenceParams(
            chain=cfg.kinematics.chain(),
            T_tcp_cam=cfg.sources["slam"].extrinsics.T_tcp_sensor.matrix(),
            point_tcp=np.asarray(p.tool_point_tcp, float),
            tool_tip_in_marker=np.asarray(p.tool_tip_in_marker, float),
            tolerance_m=args.tolerance_m,
            max_iterations=args.max_iterations,
            calibration=args.calibration,
            standoff_m=args.standoff_m,
            look_frames=p.look_frames,
            settle_s=p.settle_s,
            still_s=p.still_s,
            still_band=p.still_band,
            arrive_tolerance=p.arrive_tolerance,
            move_timeout_s=p.move_timeout_s,
            target_timeout_s=p.target_timeout_s,
            timeout_s=p.timeout_s,
            calibration_amplitude_m=p.calibration_amplitude_m,
            limit_margin=p.limit_margin,
        )
        if self.active:
            assert self.sequence is not None
            self.sequence.abort("superseded by a new positioning goto")
        self.sequence = PositioningSequence(params, args.ooi, reuse=self.last_calibration)
        self._phase = None
        return {"ooi": args.ooi, "phase": self.sequence.phase, "calibration": args.calibration}

    def abort(self, reason: str) -> bool:
        if not self.active:
            return False
        assert self.sequence is not None
        self.sequence.abort(reason)
        return True

    def inputs(self, rec: Any, target_rec: Any) -> SequenceInputs:
        """The sequence's view from the core's telemetry record and the target slot."""
        assert self.sequence is not None
        mode = MODES[int(rec["mode"])]
        kin_ok = bool(rec["kinematic"]["valid"]) and bool(np.all(rec["joint_valid"]))
        inp = SequenceInputs(
            t_ns=int(rec["t_ns"]),
            q=np.array(rec["joint_positions"], float) if kin_ok else None,
            T_base_tcp=np.array(rec["kinematic"]["T"], float) if kin_ok else None,
            controller=CONTROLLERS[int(rec["controller"])],
            halt=mode == "HALT",
            halt_reason=", ".join(halt_reason_names(int(rec["halt_mask"]))),
        )
        tool = target_rec["tool"]
        if int(target_rec["count"]) == 0 or not bool(tool["seen"]):
            return inp
        ids = self.cfg.positioning.oois[self.sequence.ooi].marker_ids
        by_id = {int(target_rec["ooi"][i]["id"]): target_rec["ooi"][i] for i in range(int(target_rec["n_ooi"]))}
        markers = [by_id.get(i) for i in ids]
        if any(m is None or not bool(m["seen"]) for m in markers):
            return inp
        inp.target_t_ns = int(target_rec["t_ns"])
        inp.T_cam_tool = transform_from_pose(np.array(tool["position"]), np.array(tool["quaternion"]))
        inp.T_cam_ooi = _mean_pose(
            [transform_from_pose(np.array(m["position"]), np.array(m["quaternion"])) for m in markers if m is not None]
        )
        inp.target_valid = bool(tool["valid"]) and all(bool(m["valid"]) for m in markers if m is not None)
        return inp

    def step(self, rec: Any, target_rec: Any) -> SequenceCommand | None:
        if self.sequence is None:
            return None
        cmd = self.sequence.step(self.inputs(rec, target_rec))
        if self.sequence.finished and self.sequence.calibration is not None:
            if self.sequence.calibration.method in ("trajectory", "line"):
                self.last_calibration = self.sequence.calibration
        if self.sequence.phase != self._phase:
            self._phase = self.sequence.phase
            self.phase_changed = True
        return cmd

    def message(self, t_ns: int) -> dict[str, Any] | None:
        if self.sequence is None:
            return None
        return {"t_ns": int(t_ns), **self.sequence.to_message()}
