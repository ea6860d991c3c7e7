"""The P-V positioning sequence as a pure state object (docs/methods.md §7.4).

``PositioningSequence.step(inputs) -> SequenceCommand`` is called with the latest joints,
kinematic TCP, marker view, HALT flag and the core's controller, and answers what the
controller should do (nothing new, a joint target, hold, or stop).  It never reads a
clock; the time is ``inputs.t_ns``.  Phases:

    calibrating → looking → moving → settling → looking → … → done | failed | aborted

* **calibrating** (``calibration`` "trajectory" or "line"): stop-and-look at the waypoints
  of a calibration path around the start pose — asymmetric in three dimensions for
  trajectory matching, a circle in the camera's image plane for the line-equation method
  (offsets laid out in the camera axes by the kinematic model; the fit does not depend
  on that being exact).  At each waypoint the OOI is averaged over ``look_frames`` frames
  and paired with the kinematic tool point; then :mod:`core.positioning.local_calibration`
  gives ``R_base_cam``.  "reuse" takes a given calibration, "none" the kinematic one.
* **looking**: ``look_frames`` new marker frames are averaged.  The goal is the OOI point
  plus ``standoff_m`` along the board's normal (its z), the tool tip is the tool marker's
  pose applied to ``tool_tip_in_marker``; both in the camera frame, so the error
  ``e_cam = goal − tip`` contains no kinematic error at all.  Done when ``‖e‖ ≤ tolerance``.
* **moving**: the visual control input ``R_base_cam · e_cam`` is added to the *kinematic*
  tool point (look-then-move: relative to where the model thinks the tool is, so the
  model's absolute error cancels); IK with the tool axis held; the joint target goes to
  the core.  Arrived when every joint is within ``arrive_tolerance`` of it and still.
* **settling**: ``settle_s`` for the boom's sway and the hydraulics' lag, then look again.

Aborts (valves to zero, ``stop``): HALT, the core's controller changed by someone else,
a joint at a limit, the target lost for longer than ``target_timeout_s`` while looking,
and the operator's :meth:`abort`.  At a calibration waypoint, the target lost for that long
leaves the waypoint out (``skipped_waypoints``) and the path goes on.  Fails (also ``stop``): an unreachable goal, a
degenerate calibration, a move that does not arrive, ``max_iterations`` visual control
inputs without reaching the tolerance, ``timeout_s``.  Nothing resumes by itself.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from core.ik import IKResult, solve_ik
from core.kinematics import DHChain
from core.positioning.local_calibration import (
    DegenerateCalibration,
    LocalCalibration,
    kinematic_calibration,
    line_equation_calibration,
    trajectory_matching_calibration,
)

__all__ = [
    "SequenceParams",
    "SequenceInputs",
    "SequenceCommand",
    "PositioningSequence",
    "CALIBRATING",
    "LOOKING",
    "MOVING",
    "SETTLING",
    "DONE",
    "FAILED",
    "ABORTED",
    "METHODS",
]

Array = npt.NDArray[np.float64]

CALIBRATING, LOOKING, MOVING, SETTLING = "calibrating", "looking", "moving", "settling"
DONE, FAILED, ABORTED = "done", "failed", "aborted"
TERMINAL = (DONE, FAILED, ABORTED)
METHODS = ("trajectory", "line", "reuse", "none")

# Waypoint offsets of the calibration paths, in units of the amplitude, in camera axes (x, y
# in the image plane, z the optical axis).  The asymmetric one: no two displacements
# parallel, and a depth component so the full rotation is observable (docs/methods.md §7.3).
ASYMMETRIC_PATH = (
    (0.0, 0.0, 0.0),
    (1.0, 0.0, 0.0),
    (1.0, 0.6, 0.4),
    (-0.4, 1.0, 0.0),
    (-0.7, -0.5, -0.4),
    (0.3, -0.8, 0.2),
)
CIRCLE_POINTS = 8
# IK accuracy of a move: far below any positioning tolerance, and reachable next to a limit
IK_TOLERANCE_M = 1e-5


@dataclass(frozen=True)
class SequenceParams:
    chain: DHChain
    T_tcp_cam: Array  # the camera on the TCP (extrinsics): path layout and "none"
    point_tcp: Array = field(default_factory=lambda: np.zeros(3))  # the tool tip in the TCP frame
    tool_tip_in_marker: Array = field(default_factory=lambda: np.zeros(3))  # the tip in the tool marker's frame
    axis_tcp: Array = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # the tool axis, held
    tolerance_m: float = 0.003
    max_iterations: int = 3
    calibration: str = "trajectory"
    standoff_m: float = 0.05
    look_frames: int = 10
    settle_s: float = 0.5
    still_s: float = 0.5  # joints still this long counts as arrived
    still_band: float = 0.0008  # rad (m): "still" = every joint within this band (two encoder steps)
    arrive_tolerance: float = 0.004  # rad (m) from the joint target
    move_timeout_s: float = 30.0
    ack_timeout_s: float = 1.0  # the core shows joint_goto within this
    target_timeout_s: float = 1.0
    timeout_s: float = 300.0
    calibration_amplitude_m: float = 0.06
    limit_margin: float = 0.01  # rad (m): IK stays this far inside the limits; at a limit = abort

    def __post_init__(self) -> None:
        if not (0 < self.tolerance_m <= 0.5):
            raise ValueError(f"tolerance_m must be in (0, 0.5] m, got {self.tolerance_m!r}")
        if not (1 <= self.max_iterations <= 20):
            raise ValueError(f"max_iterations must be 1 to 20, got {self.max_iterations!r}")
        if self.calibration not in METHODS:
            raise ValueError(f"calibration must be one of {', '.join(METHODS)}, got {self.calibration!r}")
        for name in ("settle_s", "target_timeout_s", "timeout_s", "move_timeout_s", "calibration_amplitude_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.standoff_m) and 0 <= self.standoff_m <= 2.0):
            raise ValueError(f"standoff_m must be in [0, 2] m, got {self.standoff_m!r}")
        if self.look_frames < 1:
            raise ValueError(f"look_frames must be >= 1, got {self.look_frames!r}")


@dataclass
class SequenceInputs:
    """One tick's view.  ``q``/``T_base_tcp`` None when the encoders are invalid;
    ``target_t_ns`` the marker frame's time (a new frame when it changes); poses in cam."""

    t_ns: int
    q: Array | None
    T_base_tcp: Array | None
    controller: str
    halt: bool = False
    halt_reason: str = ""
    target_valid: bool = False
    target_t_ns: int = 0
    T_cam_tool: Array | None = None
    T_cam_ooi: Array | None = None


@dataclass(frozen=True)
class SequenceCommand:
    """``kind``: "none" (carry on), "goto" (``q_target``), "hold", "stop" (valves zero)."""

    kind: str
    q_target: Array | None = None


_NONE = SequenceCommand("none")


class PositioningSequence:
    def __init__(self, params: SequenceParams, ooi: str, reuse: LocalCalibration | None = None) -> None:
        if params.calibration == "reuse" and reuse is None:
            raise ValueError("calibration 'reuse': there is no earlier local calibration to reuse")
        self.p = params
        self.ooi = ooi
        m = params.limit_margin
        self._lower = np.array([j.lower for j in params.chain.joints])
        self._upper = np.array([j.upper for j in params.chain.joints])
        # IK inside the limits by the margin, so a target never sits on an end stop
        self._ik_chain = params.chain.with_joints(
            [dataclasses.replace(j, lower=j.lower + m, upper=j.upper - m) for j in params.chain.joints]
        )
        self.phase = CALIBRATING if params.calibration in ("trajectory", "line") else LOOKING
        self.calibration: LocalCalibration | None = reuse if params.calibration == "reuse" else None
        self.iteration = 0  # visual control inputs applied
        self.looks: list[dict[str, Any]] = []
        self.reason = ""
        self.t0_ns: int | None = None
        self.t_ns = 0
        self._phase_t_ns = 0
        self._frames: list[tuple[Array, Array]] = []
        self._last_target_t_ns = 0
        self._last_valid_t_ns = 0
        self._q_target: Array | None = None
        self._acked = False
        self._goto_t_ns = 0
        self._still_since: int | None = None
        self._still_anchor: Array | None = None
        # calibration motion
        self._waypoints: list[Array] = []
        self._wp_index = 0
        self._wp_moving = False
        self._cal_kin: list[Array] = []
        self._cal_cam: list[Array] = []
        self._R_model0: Array | None = None
        self.skipped_waypoints: list[int] = []  # calibration waypoints where the OOI stayed hidden
        self._stop_sent = False

    # ------------------------------------------------------------------ outside events
    def abort(self, reason: str = "operator abort") -> None:
        if self.phase not in TERMINAL:
            self._end(ABORTED, reason)

    @property
    def finished(self) -> bool:
        return self.phase in TERMINAL

    # ------------------------------------------------------------------ one step
    def step(self, inp: SequenceInputs) -> SequenceCommand:
        t = int(inp.t_ns)
        if self.t0_ns is None:
            self.t0_ns = self._phase_t_ns = self._last_valid_t_ns = t
        self.t_ns = t
        if self.phase in TERMINAL:
            return self._terminal_command()
        cmd = self._checks(inp)
        if cmd is not None:
            return cmd
        self._track_motion(t, inp.q)
        new_frame = inp.target_valid and inp.target_t_ns != self._last_target_t_ns
        if inp.target_valid:
            self._last_valid_t_ns = t
        if new_frame:
            self._last_target_t_ns = inp.target_t_ns
        if self.phase == CALIBRATING:
            return self._calibrating(inp, new_frame)
        if self.phase == LOOKING:
            return self._looking(inp, new_frame)
        if self.phase == MOVING:
            return self._moving(inp)
        if self.phase == SETTLING:
            if self._elapsed(self._phase_t_ns) >= self.p.settle_s:
                self._enter(LOOKING)
            return _NONE
        raise AssertionError(f"unknown phase {self.phase}")  # phases are this module's constants

    def _terminal_command(self) -> SequenceCommand:
        if self._stop_sent:
            return _NONE
        self._stop_sent = True
        # done: hold the tool where it is; failed or aborted: valves to zero
        return SequenceCommand("hold" if self.phase == DONE else "stop")

    def _checks(self, inp: SequenceInputs) -> SequenceCommand | None:
        p = self.p
        if inp.halt:
            return self._stop(ABORTED, f"HALT: {inp.halt_reason or 'the gateway is in HALT'}")
        if inp.q is None or inp.T_base_tcp is None:
            return self._stop(ABORTED, "joint encoders invalid")
        if self._elapsed(self.t0_ns or 0) > p.timeout_s:
            return self._stop(FAILED, f"timeout: not done within {p.timeout_s:g} s")
        at_limit = np.flatnonzero(
            (inp.q <= self._lower + 0.25 * p.limit_margin) | (inp.q >= self._upper - 0.25 * p.limit_margin)
        )
        if at_limit.size:
            i = int(at_limit[0])
            return self._stop(ABORTED, f"joint limit: {self.p.chain.names[i]} at {float(inp.q[i]):.4f}")
        if self._q_target is not None:
            if inp.controller == "joint_goto":
                self._acked = True
            elif self._acked:
                return self._stop(ABORTED, f"controller changed to {inp.controller}")
            elif self._elapsed(self._goto_t_ns) > p.ack_timeout_s:
                return self._stop(FAILED, f"the core did not take the joint target (controller {inp.controller})")
        if self.phase in (LOOKING, CALIBRATING) and not self._wp_moving:
            lost = self._elapsed(self._last_valid_t_ns)
            if not inp.target_valid and lost > p.target_timeout_s:
                if self.phase == CALIBRATING and self._waypoints:
                    # a waypoint where the OOI cannot be seen whole (a marker out of the image,
                    # behind the tool) is left out of the fit; its degeneracy check decides
                    # whether the others suffice
                    self.skipped_waypoints.append(self._wp_index)
                    self._frames.clear()
                    self._wp_index += 1
                    return self._next_waypoint_or_fit()
                return self._stop(ABORTED, f"target lost for {lost:.2f} s (timeout {p.target_timeout_s:g} s)")
        return None

    # ------------------------------------------------------------------ phases
    def _calibrating(self, inp: SequenceInputs, new_frame: bool) -> SequenceCommand:
        assert inp.q is not None and inp.T_base_tcp is not None  # _checks aborted otherwise
        if not self._waypoints:
            self._plan_calibration(inp.q, inp.T_base_tcp)
            if self.phase in TERMINAL:
                return self._terminal_command()
            return self._goto(self._waypoints[0], waypoint=True)
        if self._wp_moving:
            arrived = self._arrived(inp)
            if arrived is None:
                return self._fail_if_slow()
            self._wp_moving = False
            self._phase_t_ns = self.t_ns
            self._frames.clear()
            self._last_valid_t_ns = self.t_ns
            return _NONE
        if self._elapsed(self._phase_t_ns) < self.p.settle_s:
            return _NONE
        if new_frame and inp.T_cam_ooi is not None and inp.T_cam_tool is not None:
            self._frames.append((inp.T_cam_tool[:3, 3].copy(), inp.T_cam_ooi.copy()))
        if len(self._frames) < self.p.look_frames:
            return _NONE
        p_ooi = np.mean([T[:3, 3] for _, T in self._frames], axis=0)
        # The OOI's apparent motion is the camera's, reversed: p_cam,i = p_ooi − R_base_cam,i·p_cam_ooi,i,
        # so Δp_cam,i = −R_base_cam,0·(R_cam0_cami·p_cam_ooi,i − const).  The camera's small rotation
        # between waypoints (R_cam0_cami) is taken from the model, where the fit needs only its change.
        R_model = self._R_model(inp.T_base_tcp)
        if self._R_model0 is None:
            self._R_model0 = R_model
        self._cal_cam.append(-(self._R_model0.T @ R_model) @ p_ooi)
        self._cal_kin.append(inp.T_base_tcp[:3, :3] @ self.p.T_tcp_cam[:3, 3] + inp.T_base_tcp[:3, 3])
        self._frames.clear()
        self._wp_index += 1
        return self._next_waypoint_or_fit()

    def _next_waypoint_or_fit(self) -> SequenceCommand:
        if self._wp_index < len(self._waypoints):
            return self._goto(self._waypoints[self._wp_index], waypoint=True)
        n_skipped = len(self.skipped_waypoints)
        skipped = f" ({n_skipped} waypoints without a view of the OOI)" if n_skipped else ""
        if self._R_model0 is None:
            return self._stop(FAILED, f"local calibration: the OOI was seen at none of the waypoints{skipped}")
        try:
            fit = trajectory_matching_calibration if self.p.calibration == "trajectory" else line_equation_calibration
            cal = fit(np.array(self._cal_kin), np.array(self._cal_cam))
            self.calibration = dataclasses.replace(cal, R_base_cam_model=self._R_model0)
        except DegenerateCalibration as exc:
            return self._stop(FAILED, f"local calibration: {exc}{skipped}")
        self._enter(LOOKING)
        return _NONE

    def _plan_calibration(self, q: Array, T_base_tcp: Array) -> None:
        a = self.p.calibration_amplitude_m
        if self.p.calibration == "trajectory":
            offsets = [np.array(o) * a for o in ASYMMETRIC_PATH]
        else:
            ang = np.arange(CIRCLE_POINTS) * 2 * math.pi / CIRCLE_POINTS
            offsets = [np.array([a * math.cos(x), a * math.sin(x), 0.0]) for x in ang]
        R_base_cam = T_base_tcp[:3, :3] @ self.p.T_tcp_cam[:3, :3]
        p0 = self._tool_point(T_base_tcp)
        q_prev = q
        for k, off in enumerate(offsets):
            res = self._ik(q_prev, p0 + R_base_cam @ off, T_base_tcp)
            if not res.reachable:
                self._stop(FAILED, f"calibration waypoint {k} {res.reason}")
                return
            self._waypoints.append(res.q)
            q_prev = res.q
        self._wp_index = 0

    def _looking(self, inp: SequenceInputs, new_frame: bool) -> SequenceCommand:
        assert inp.T_base_tcp is not None
        if new_frame and inp.T_cam_ooi is not None and inp.T_cam_tool is not None:
            self._frames.append((inp.T_cam_tool @ np.append(self.p.tool_tip_in_marker, 1.0), inp.T_cam_ooi.copy()))
        if len(self._frames) < self.p.look_frames:
            return _NONE
        tip = np.mean([f[0][:3] for f in self._frames], axis=0)
        goals = [T[:3, :3] @ np.array([0.0, 0.0, self.p.standoff_m]) + T[:3, 3] for _, T in self._frames]
        e_cam = np.mean(goals, axis=0) - tip
        self._frames.clear()
        R_model = self._R_model(inp.T_base_tcp)
        if self.calibration is None:  # "none": the model's rotation, no correction
            self.calibration = kinematic_calibration(inp.T_base_tcp[:3, :3], self.p.T_tcp_cam[:3, :3])
        # the camera's rotation now: the local correction applied to the model's rotation here
        e_base = self.calibration.correction() @ R_model @ e_cam
        norm = float(np.linalg.norm(e_cam))
        self.looks.append(
            {
                "t_s": self._elapsed(self.t0_ns or 0),
                "error_cam": [float(x) for x in e_cam],
                "error_base": [float(x) for x in e_base],
                "error_m": norm,
            }
        )
        if norm <= self.p.tolerance_m:
            return self._stop(DONE, "")
        if self.iteration >= self.p.max_iterations:
            return self._stop(
                FAILED,
                f"{norm * 1000:.1f} mm from the goal after {self.iteration} visual control inputs"
                f" (tolerance {self.p.tolerance_m * 1000:.1f} mm)",
            )
        p_goal = self._tool_point(inp.T_base_tcp) + e_base
        assert inp.q is not None
        res = self._ik(inp.q, p_goal, inp.T_base_tcp)
        self.looks[-1]["axis_held"] = bool(res.axis_error_rad <= 1e-3)
        if not res.reachable:
            return self._stop(FAILED, f"goal {res.reason}")
        self.iteration += 1
        self._enter(MOVING)
        return self._goto(res.q)

    def _moving(self, inp: SequenceInputs) -> SequenceCommand:
        if self._arrived(inp) is None:
            return self._fail_if_slow()
        self._enter(SETTLING)
        return _NONE

    # ------------------------------------------------------------------ helpers
    def _R_model(self, T_base_tcp: Array) -> Array:
        out: Array = T_base_tcp[:3, :3] @ self.p.T_tcp_cam[:3, :3]
        return out

    def _ik(self, q: Array, p_goal: Array, T_base_tcp: Array) -> IKResult:
        """IK holding the tool axis; where the crane cannot hold it (its wrist at the edge of its
        range), the position alone: the next look measures the result whatever the orientation."""
        axis = T_base_tcp[:3, :3] @ self.p.axis_tcp
        kw: dict[str, Any] = {"point_tcp": self.p.point_tcp, "axis_tcp": self.p.axis_tcp}
        res = solve_ik(self._ik_chain, q, p_goal, axis_goal=axis, position_tolerance_m=IK_TOLERANCE_M, **kw)
        if res.reachable:
            return res
        loose = solve_ik(self._ik_chain, q, p_goal, position_tolerance_m=IK_TOLERANCE_M, **kw)
        return loose if loose.reachable else res

    def _tool_point(self, T_base_tcp: Array) -> Array:
        out: Array = T_base_tcp[:3, :3] @ self.p.point_tcp + T_base_tcp[:3, 3]
        return out

    def _goto(self, q_target: Array, waypoint: bool = False) -> SequenceCommand:
        self._q_target = q_target.copy()
        self._acked = False
        self._goto_t_ns = self.t_ns
        self._still_anchor = None
        if waypoint:
            self._wp_moving = True
        return SequenceCommand("goto", q_target.copy())

    def _track_motion(self, t: int, q: Array | None) -> None:
        # "still" from a band, not a speed: a speed from successive samples is dominated by
        # the encoders' quantisation (one step in 5 ms reads as 0.08 rad/s)
        if q is None:
            return
        if self._still_anchor is None or float(np.max(np.abs(q - self._still_anchor))) > self.p.still_band:
            self._still_anchor = q.copy()
            self._still_since = t

    def _arrived(self, inp: SequenceInputs) -> bool | None:
        assert inp.q is not None and self._q_target is not None
        near = bool(np.all(np.abs(inp.q - self._q_target) <= self.p.arrive_tolerance))
        still = self._still_since is not None and self._elapsed(self._still_since) >= self.p.still_s
        return True if (near and still and self._acked) else None

    def _fail_if_slow(self) -> SequenceCommand:
        if self._elapsed(self._goto_t_ns) > self.p.move_timeout_s:
            return self._stop(FAILED, f"the joints did not reach their target within {self.p.move_timeout_s:g} s")
        return _NONE

    def _elapsed(self, since_ns: int) -> float:
        return (self.t_ns - since_ns) * 1e-9

    def _enter(self, phase: str) -> None:
        self.phase = phase
        self._phase_t_ns = self.t_ns
        self._frames.clear()
        if phase == LOOKING:
            self._last_valid_t_ns = self.t_ns

    def _end(self, phase: str, reason: str) -> None:
        self.phase = phase
        self.reason = reason
        self._phase_t_ns = self.t_ns

    def _stop(self, phase: str, reason: str) -> SequenceCommand:
        self._end(phase, reason)
        return self._terminal_command()

    # ------------------------------------------------------------------ message
    def to_message(self) -> dict[str, Any]:
        """The ``positioning`` state message (README "Zenoh keys")."""
        last = self.looks[-1] if self.looks else None
        return {
            "phase": self.phase,
            "ooi": self.ooi,
            "method": self.p.calibration,
            "iteration": self.iteration,
            "visual_control_inputs": self.iteration,
            "tolerance_m": self.p.tolerance_m,
            "looks": list(self.looks),
            "error_m": None if last is None else last["error_m"],
            "error_cam": None if last is None else last["error_cam"],
            "calibration": None if self.calibration is None else self.calibration.to_message(),
            "calibration_waypoints": len(self._cal_kin),
            "calibration_skipped": list(self.skipped_waypoints),
            "elapsed_s": 0.0 if self.t0_ns is None else self._elapsed(self.t0_ns),
            "reason": self.reason or None,
        }
