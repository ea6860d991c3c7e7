"""One tick of the gateway (docs/architecture.md "One tick of the pipeline").

``Pipeline.step(inputs, t_ns) -> outputs`` is a plain object: the core process drives it
from the real-time loop, tests drive it with simulated time.  It never reads a clock; the
time of each tick is given, and the measured period is the difference of successive times.

Steps: forward kinematics -> each visual source mapped into ``base`` through its
extrinsics -> availability per source (fresh, valid, plausible; docs/methods.md §2) -> fusion
with transition smoothing (core.fusion; P-IV) -> mode -> controller -> valve commands
(zero in HALT).

Mode (docs/methods.md §2, P-II Fig. 4): FUSED while two or more sources take part in the fusion,
SLAM_ONLY / MARKER_ONLY while one does, HALT when none is available.  Only the sources in
``preferred`` are used, in that order.  A source takes part once it has been available for
N_max ticks (P-IV's initialisation phase: 4 s at 1 kHz with Table 1) and, after a loss,
N_min ticks.  Until then -- at start-up, and whenever no source takes part yet -- the fused
pose is the best available single source (the first of ``preferred``), passed through the
transition smoothing, with the fusion weights zero, and the mode is that source's
single-source mode.  ``outputs.fused`` is therefore valid whenever a visual source is
available: it is the gateway's visual TCP estimate in every mode but HALT-for-no-source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.control import JointTrajectory, Pt1JointController, Pt1Params
from core.fusion import FusionOutput, FusionParams, FusionSource, PoseFusion, Prefilter
from core.kinematics import DHChain
from core.se3 import quat_from_matrix, transform_inverse

# Mode names and HALT reason bits are the public vocabulary of ``health``.
HALT, SLAM_ONLY, MARKER_ONLY, FUSED = "HALT", "SLAM_ONLY", "MARKER_ONLY", "FUSED"
SINGLE_SOURCE_MODE = {"slam": SLAM_ONLY, "marker": MARKER_ONLY}

HALT_NO_VISUAL = 1 << 0
HALT_ENCODERS = 1 << 1
HALT_OUTPUT_PATH = 1 << 2
HALT_SUPERVISOR = 1 << 3
HALT_STALL = 1 << 4  # a joint does not follow its valve command (latched until the next request)

IDLE, HOLD, JOINT_GOTO = "idle", "hold", "joint_goto"


@dataclass(frozen=True)
class SourceParams:
    """One visual source: its sensor pose ``T_world_sensor`` arrives in its own world frame."""

    name: str
    timeout_ns: int
    max_deviation_m: float
    T_base_world: np.ndarray
    T_tcp_sensor: np.ndarray
    max_quality: float | None = None  # e.g. the marker's mean error [m]; None = not checked
    epsilon_calib: float = 0.01  # largest residual of its extrinsic calibration [m] (P-IV §3.4)
    prefilter: Prefilter | None = None  # geometric moving average before fusion (P-IV eq. 12)
    # Hysteresis: a source that drops out for a holdable reason (stale, invalid, quality)
    # stands in for at most hold_ns with its last pose carried by the kinematic motion
    # since; a source that was lost must be available for recover_ns before it counts again.
    hold_ns: int = 0
    recover_ns: int = 0


@dataclass(frozen=True)
class ControllerParams:
    kp: float = 2.0  # valve fraction per rad (or per m) of joint error
    max_command: float = 0.6
    deadband_compensation: float | tuple[float, ...] = 0.05  # one per joint, or one for all
    goto_tolerance: float = 0.002
    # "p": the plain P-controller of docs/methods.md §7 (a step to the target);
    # "pt1": joint_goto follows a JointTrajectory under the P-III eq. 21 controller (§7.2)
    law: str = "p"
    time_constant_s: float = 0.02
    feedforward: tuple[float, ...] | float = 0.0
    rate_limit_per_s: float = 10.0
    max_speed: tuple[float, ...] | float = 0.2  # per joint, rad/s or m/s (trajectory limits)
    max_accel: tuple[float, ...] | float = 0.3  # per joint, rad/s² or m/s²
    # "Commanded but not moving": a joint whose valve has been driven at ≥ stall_min_command
    # for stall_timeout_s while its encoder moved less than stall_min_motion (rad or m) --
    # a frozen encoder whose PDOs go on, or a blocked joint -- HALTs (None: no check)
    stall_min_command: float = 0.3
    stall_timeout_s: float | None = 0.5
    stall_min_motion: float = 0.002

    def pt1(self) -> Pt1Params:
        return Pt1Params(
            kp=self.kp,
            time_constant_s=self.time_constant_s,
            feedforward=self.feedforward,
            deadband_compensation=self.deadband_compensation,
            tolerance=self.goto_tolerance,
            max_command=self.max_command,
            rate_limit_per_s=self.rate_limit_per_s,
        )


@dataclass(frozen=True)
class PipelineParams:
    chain: DHChain
    encoder_timeout_ns: int
    sources: tuple[SourceParams, ...]
    preferred: tuple[str, ...] = ("marker", "slam")
    controller: ControllerParams = ControllerParams()
    fusion: FusionParams = FusionParams()


@dataclass
class SourceSample:
    """The latest sample of one visual source, as its mailbox holds it."""

    t_ns: int = 0
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    valid: bool = False
    quality: float = 0.0


@dataclass
class PipelineInputs:
    joints_t_ns: int
    joint_positions: np.ndarray
    joint_valid: np.ndarray
    sources: dict[str, SourceSample]
    output_path_ok: bool = True
    external_halt: bool = False

    @classmethod
    def empty(cls, params: PipelineParams) -> PipelineInputs:
        n = params.chain.n_joints
        return cls(0, np.zeros(n), np.zeros(n, bool), {s.name: SourceSample() for s in params.sources})


@dataclass
class SourceEstimate:
    T_base_tcp: np.ndarray = field(default_factory=lambda: np.eye(4))
    available: bool = False
    t_ns: int = 0
    why: str = "no sample yet"
    held: bool = False  # available as a stand-in: the last pose carried by the encoders


class _Hold:
    """Per-source hysteresis state (Pipeline.step)."""

    __slots__ = ("last_good_ns", "offset", "have_offset", "lost", "ok_since_ns", "offset_t_ns")

    def __init__(self) -> None:
        self.last_good_ns = 0  # tick of the last truly available sample
        self.offset = np.eye(4)  # T_tcpkin_tcpsrc at that sample: the source's pose relative to kinematics
        self.have_offset = False
        self.offset_t_ns = -1  # the sample time the offset was taken at
        self.lost = True  # lost (never seen, or beyond its hold): needs recover_ns to count again
        self.ok_since_ns = -1


@dataclass
class PipelineOutputs:
    t_ns: int = 0
    dt_ns: int = 0
    mode: str = HALT
    halt_mask: int = HALT_ENCODERS | HALT_NO_VISUAL
    kinematic: SourceEstimate = field(default_factory=SourceEstimate)
    sources: dict[str, SourceEstimate] = field(default_factory=dict)
    fused: SourceEstimate = field(default_factory=SourceEstimate)
    fusion: FusionOutput | None = None  # weights, variances, window lengths of this tick
    selected: str | None = None  # the source behind ``fused``: a source name, "fused", or None
    controller: str = IDLE
    valves: np.ndarray = field(default_factory=lambda: np.zeros(0))
    valves_enabled: bool = False
    stall: str = ""  # which joint does not follow its valve command, and how long ("" none)
    stalled_joint: int = -1  # its index (-1 none)


class ControlRequestError(ValueError):
    pass


class Pipeline:
    def __init__(self, params: PipelineParams) -> None:
        self.params = params
        self.n = params.chain.n_joints
        unknown = set(params.preferred) - {s.name for s in params.sources} - set(SINGLE_SOURCE_MODE)
        if unknown:
            raise ValueError(f"preferred sources {sorted(unknown)} are not known sources")
        self._K_inv = np.eye(4)
        self._hold = {s.name: _Hold() for s in params.sources}
        self.outputs = PipelineOutputs(valves=np.zeros(self.n))
        self.outputs.sources = {s.name: SourceEstimate() for s in params.sources}
        by_name = {s.name: s for s in params.sources}
        fused = [by_name[n] for n in params.preferred if n in by_name]
        self.fused_names = tuple(s.name for s in fused)
        self.fusion = (
            PoseFusion(params.fusion, [FusionSource(s.name, s.epsilon_calib, s.prefilter) for s in fused])
            if fused
            else None
        )
        self._f_available = [False] * len(fused)
        self._f_t_ns = [0] * len(fused)
        # each fused source's pose in base as 7 numbers (px py pz qw qx qy qz), set per tick
        self._f_pose: list[tuple[float, ...]] = [(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)] * len(fused)
        f_index = {n: k for k, n in enumerate(self.fused_names)}
        # Per source, on Python floats (the tick composes them; numpy's per-call overhead on
        # 3-vectors and 4x4s costs more than the arithmetic): T_base_world and T_sensor_tcp as
        # 12 row-major numbers and their rotations as quaternions, a flat view of the first
        # three rows of the source's estimate (written in place every tick), and its index
        # among the fused sources (None: not fused).
        self._src = [
            (
                s,
                self.outputs.sources[s.name],
                _rows12(s.T_base_world),
                _quat(s.T_base_world),
                _rows12(transform_inverse(s.T_tcp_sensor)),
                _quat(transform_inverse(s.T_tcp_sensor)),
                self.outputs.sources[s.name].T_base_tcp.reshape(16)[:12],
                f_index.get(s.name),
            )
            for s in params.sources
        ]
        # per source, the sample mapped last: [t_ns, why it was unusable ("" if usable), its X, Y,
        # Z in base, position, quaternion] -- a held sample is not mapped again
        self._memo: dict[str, list[Any]] = {s.name: [None, "", 0.0, 0.0, 0.0, None, None] for s in params.sources}
        self._kin_T12 = self.outputs.kinematic.T_base_tcp.reshape(16)[:12]
        self._kin_p = (0.0, 0.0, 0.0)
        self._f_est = [self.outputs.sources[n] for n in self.fused_names]
        if self.fusion is not None:
            self.outputs.fusion = self.fusion.out
            self.outputs.fused.T_base_tcp = self.fusion.out.T
        self.outputs.fused.why = "no fused pose yet"
        self._controller = IDLE
        self._hold_pending = False
        self._target = np.zeros(self.n)
        self._last_t_ns: int | None = None
        c = params.controller
        if c.law not in ("p", "pt1"):
            raise ValueError(f"controller law must be 'p' or 'pt1', got {c.law!r}")
        self._pt1 = Pt1JointController(c.pt1(), self.n) if c.law == "pt1" else None
        u_db = np.asarray(c.deadband_compensation, dtype=float)
        if u_db.shape not in ((), (self.n,)):
            raise ValueError(
                f"deadband_compensation must be one number or one per joint ({self.n}), got {u_db.tolist()}"
            )
        self._u_db = np.broadcast_to(u_db, (self.n,)).copy()
        self._trajectory: JointTrajectory | None = None
        self._trajectory_pending = False
        st = c.stall_timeout_s
        if st is not None and not (st > 0 and c.stall_min_command > 0 and c.stall_min_motion > 0):
            raise ValueError("stall_timeout_s, stall_min_command and stall_min_motion must be positive")
        self._stall_timeout_ns = None if st is None else int(st * 1e9)
        self._stall_anchor = [0.0] * self.n  # where each joint was when its check last restarted
        self._stall_since = [0] * self.n

    def continue_from(self, previous: Pipeline) -> None:
        """This pipeline replaces ``previous`` (a configuration reload): the fused output goes
        on from where the old one left off, through the transition smoothing, rather than
        jumping by the change of the extrinsics or the fusion parameters."""
        if self.fusion is not None and previous.fusion is not None:
            self.fusion.continue_from(previous.fusion)

    # -- commands from outside (applied between ticks) ----------------------------------
    def request_controller(self, controller: str, target: np.ndarray | None = None) -> None:
        """Switch controller.  ``hold`` holds the joints where they are on the next tick."""
        if controller not in (IDLE, HOLD, JOINT_GOTO):
            raise ControlRequestError(f"unknown controller {controller!r}; expected idle, hold or joint_goto")
        if controller == JOINT_GOTO:
            if target is None:
                raise ControlRequestError("joint_goto needs a target with one value per joint")
            target = np.asarray(target, dtype=float)
            if target.shape != (self.n,) or not np.all(np.isfinite(target)):
                raise ControlRequestError(f"joint_goto target must be {self.n} finite values, got {target.tolist()}")
            if not self.params.chain.within_limits(target):
                raise ControlRequestError(f"joint_goto target {target.tolist()} is outside the joint limits")
            self._target[:] = target
        self._controller = controller
        self.outputs.stall = ""  # a new request ends a stall HALT; a joint still stuck trips it again
        self.outputs.stalled_joint = -1
        self._hold_pending = controller == HOLD
        # pt1: a new trajectory from wherever the joints are on the next tick
        self._trajectory_pending = controller == JOINT_GOTO
        self._trajectory = None
        if self._pt1 is not None:
            self._pt1.reset()

    # -- one tick ---------------------------------------------------------------------
    def step(self, inputs: PipelineInputs, t_ns: int) -> PipelineOutputs:
        p = self.params
        out = self.outputs
        out.dt_ns = 0 if self._last_t_ns is None else t_ns - self._last_t_ns
        self._last_t_ns = t_ns
        out.t_ns = t_ns
        halt = 0

        # Forward kinematics.
        kin = out.kinematic
        q = inputs.joint_positions
        fresh = 0 <= t_ns - inputs.joints_t_ns <= p.encoder_timeout_ns
        ql: list[float] = q.tolist()
        if fresh and bool(inputs.joint_valid.all()) and math.isfinite(sum(ql)):
            r = p.chain.forward_rows(ql)
            self._kin_T12[:] = r
            kp = self._kin_p = (r[3], r[7], r[11])
            kin.available, kin.t_ns, kin.why = True, inputs.joints_t_ns, ""
        else:
            kin.available = False
            kin.why = "stale" if not fresh else "joint invalid"
            halt |= HALT_ENCODERS
            kp = self._kin_p
        if self._stall_timeout_ns is not None and self._stalled(ql, kin.available, t_ns):
            halt |= HALT_STALL

        # Visual sources into base (T_base_tcp = T_base_world · T_world_sensor · T_sensor_tcp),
        # availability.  Written out on floats for speed: two 3x4 products and two quaternion
        # products instead of numpy calls on 4x4s.
        for s, est, bw, qbw, st, qst, T12, k_fused in self._src:
            sample = inputs.sources[s.name]
            est.t_ns = sample.t_ns
            est.available = False
            est.held = False
            if not sample.valid:
                est.why = "sensor reports invalid"
                self._drop_out(s, est, kin, t_ns)
                continue
            if not (0 <= t_ns - sample.t_ns <= s.timeout_ns):
                est.why = "stale"
                self._drop_out(s, est, kin, t_ns)
                continue
            if s.max_quality is not None and not (sample.quality <= s.max_quality):
                est.why = f"quality {sample.quality:.4g} above {s.max_quality:.4g}"
                self._drop_out(s, est, kin, t_ns)
                continue
            memo = self._memo[s.name]
            pos, quat = sample.position.tolist(), sample.quaternion.tolist()
            if sample.t_ns == memo[0] and pos == memo[5] and quat == memo[6]:
                # The sample this source mapped last (a held value: the mailbox still holds
                # it): its pose in base is in T12 and _f_pose already, or it was unusable.
                if memo[1]:
                    est.why = memo[1]
                    continue
                self._plausible(est, s, memo[2], memo[3], memo[4], kin, kp, sample.t_ns, t_ns)
                continue
            memo[0], memo[5], memo[6] = sample.t_ns, pos, quat
            px, py, pz = pos
            if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
                est.why = memo[1] = "non-finite position"
                continue
            qw, qx, qy, qz = quat
            n2 = qw * qw + qx * qx + qy * qy + qz * qz
            if not (n2 > 1e-12 and math.isfinite(n2)):
                est.why = memo[1] = "invalid quaternion"
                continue
            k = 1.0 / math.sqrt(n2)
            qw, qx, qy, qz = qw * k, qx * k, qy * k, qz * k
            # q_base_tcp = q_base_world ⊗ q_world_sensor ⊗ q_sensor_tcp
            aw, ax, ay, az = qbw
            bw_, bx, by, bz = (
                aw * qw - ax * qx - ay * qy - az * qz,
                aw * qx + ax * qw + ay * qz - az * qy,
                aw * qy - ax * qz + ay * qw + az * qx,
                aw * qz + ax * qy - ay * qx + az * qw,
            )
            cw, cx, cy, cz = qst
            ow = bw_ * cw - bx * cx - by * cy - bz * cz
            ox = bw_ * cx + bx * cw + by * cz - bz * cy
            oy = bw_ * cy - bx * cz + by * cw + bz * cx
            oz = bw_ * cz + bx * cy - by * cx + bz * cw
            if ow < 0.0:  # the canonical sign, as quat_from_matrix gives it
                ow, ox, oy, oz = -ow, -ox, -oy, -oz
            # its rotation matrix, and the position T_base_world · (R_ws · t_st + p_ws)
            xx, yy, zz = 2.0 * ox * ox, 2.0 * oy * oy, 2.0 * oz * oz
            xy, xz, yz = 2.0 * ox * oy, 2.0 * ox * oz, 2.0 * oy * oz
            wx, wy, wz = 2.0 * ow * ox, 2.0 * ow * oy, 2.0 * ow * oz
            xx2, yy2, zz2 = 2.0 * qx * qx, 2.0 * qy * qy, 2.0 * qz * qz
            xy2, xz2, yz2 = 2.0 * qx * qy, 2.0 * qx * qz, 2.0 * qy * qz
            wx2, wy2, wz2 = 2.0 * qw * qx, 2.0 * qw * qy, 2.0 * qw * qz
            tx, ty, tz = st[3], st[7], st[11]
            sx = (1.0 - yy2 - zz2) * tx + (xy2 - wz2) * ty + (xz2 + wy2) * tz + px
            sy = (xy2 + wz2) * tx + (1.0 - xx2 - zz2) * ty + (yz2 - wx2) * tz + py
            sz = (xz2 - wy2) * tx + (yz2 + wx2) * ty + (1.0 - xx2 - yy2) * tz + pz
            X = bw[0] * sx + bw[1] * sy + bw[2] * sz + bw[3]
            Y = bw[4] * sx + bw[5] * sy + bw[6] * sz + bw[7]
            Z = bw[8] * sx + bw[9] * sy + bw[10] * sz + bw[11]
            T12[:] = (
                1.0 - yy - zz, xy - wz, xz + wy, X,
                xy + wz, 1.0 - xx - zz, yz - wx, Y,
                xz - wy, yz + wx, 1.0 - xx - yy, Z,
            )  # fmt: skip
            if k_fused is not None:
                self._f_pose[k_fused] = (X, Y, Z, ow, ox, oy, oz)
            memo[1:5] = ("", X, Y, Z)
            self._plausible(est, s, X, Y, Z, kin, kp, sample.t_ns, t_ns)

        # Fusion (P-IV) and mode (docs/methods.md §2): FUSED with two or more sources taking part,
        # the single-source mode with one (or, while none takes part yet, the best available),
        # HALT when none is available.
        out.selected = None
        fused = out.fused
        if self.fusion is not None:
            avail, ts = self._f_available, self._f_t_ns
            for k, est in enumerate(self._f_est):
                avail[k] = est.available
                if est.held:
                    # a held stand-in moves with the encoders: a new value every tick
                    ts[k] = t_ns
                    self._f_pose[k] = _pose7(est.T_base_tcp)
                else:
                    ts[k] = est.t_ns
            fo = self.fusion.step(t_ns, avail, ts, self._f_pose)
            fused.available = fo.valid
            fused.t_ns = fo.t_ns
            fused.why = fo.state
            if fo.valid:
                if fo.state == "fused":
                    out.selected = "fused"
                elif fo.passthrough is not None:
                    out.selected = self.fused_names[fo.passthrough]
                else:
                    out.selected = self.fused_names[fo.contributing[0]]
        if out.selected is None:
            halt |= HALT_NO_VISUAL
        if not inputs.output_path_ok:
            halt |= HALT_OUTPUT_PATH
        if inputs.external_halt:
            halt |= HALT_SUPERVISOR
        out.halt_mask = halt
        # (the ignore: selected is None only with HALT_NO_VISUAL set, so the lookup never gets None)
        out.mode = HALT if halt else FUSED if out.selected == "fused" else SINGLE_SOURCE_MODE[out.selected]  # type: ignore[index]

        self._control(out, q, t_ns)
        return out

    # -- hysteresis (docs/methods.md §2) -----------------------------------------------
    def _lose(self, name: str) -> None:
        h = self._hold[name]
        h.lost, h.ok_since_ns = True, -1

    def _available(
        self, s: SourceParams, est: SourceEstimate, kin: SourceEstimate, sample_t_ns: int, t_ns: int
    ) -> None:
        """The source passed every check this tick; after a loss it counts once it has for recover_ns."""
        h = self._hold[s.name]
        if h.lost and s.recover_ns > 0:
            if h.ok_since_ns < 0:
                h.ok_since_ns = t_ns
            waited = t_ns - h.ok_since_ns
            if waited < s.recover_ns:
                est.why = f"recovering: available for {waited / 1e6:.0f} of {s.recover_ns / 1e6:.0f} ms"
                return
        h.lost, h.ok_since_ns = False, -1
        h.last_good_ns = t_ns
        if kin.available and sample_t_ns != h.offset_t_ns:
            # the source's pose relative to the kinematic TCP: what a stand-in carries along
            _inverse_into(kin.T_base_tcp, self._K_inv)
            np.matmul(self._K_inv, est.T_base_tcp, out=h.offset)
            h.have_offset, h.offset_t_ns = True, sample_t_ns
        elif not kin.available:
            h.have_offset = False
        est.available, est.why = True, ""

    def _drop_out(self, s: SourceParams, est: SourceEstimate, kin: SourceEstimate, t_ns: int) -> None:
        """A holdable dropout: within hold_ns of the last good tick the source stands in
        with its last pose moved by the kinematic TCP's motion since; after that it is lost."""
        h = self._hold[s.name]
        h.ok_since_ns = -1
        if h.lost:
            return
        if s.hold_ns > 0 and kin.available and h.have_offset and 0 <= t_ns - h.last_good_ns <= s.hold_ns:
            np.matmul(kin.T_base_tcp, h.offset, out=est.T_base_tcp)
            self._memo[s.name][0] = None  # est.T_base_tcp no longer holds the mapped sample
            est.why = f"held ({est.why}) for {(t_ns - h.last_good_ns) / 1e6:.0f} of {s.hold_ns / 1e6:.0f} ms"
            est.available = est.held = True
            return
        h.lost = True

    def _plausible(
        self,
        est: SourceEstimate,
        s: SourceParams,
        X: float,
        Y: float,
        Z: float,
        kin: SourceEstimate,
        kp: tuple[float, ...],
        sample_t_ns: int,
        t_ns: int,
    ) -> None:
        """The last availability check: within ``max_deviation_m`` of the kinematic TCP (a
        disagreement is never bridged by the hold), then the hysteresis of ``_available``."""
        if kin.available:
            dx, dy, dz = X - kp[0], Y - kp[1], Z - kp[2]
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dist > s.max_deviation_m:
                est.why = f"implausible: {dist:.3f} m from the kinematic TCP"
                self._lose(s.name)
                return
        self._available(s, est, kin, sample_t_ns, t_ns)

    def _stalled(self, q: list[float], valid: bool, t_ns: int) -> bool:
        """ "Commanded but not moving" on last tick's valve command; latched in ``outputs.stall``
        until the next controller request."""
        out = self.outputs
        if out.stall:
            return True
        u = out.valves.tolist()
        c = self.params.controller
        anchor, since = self._stall_anchor, self._stall_since
        timeout = self._stall_timeout_ns
        assert timeout is not None  # step() checks before calling
        # written out on floats: six joints, every tick
        for j in range(self.n):
            if not valid or not out.valves_enabled or abs(u[j]) < c.stall_min_command:
                anchor[j], since[j] = q[j], t_ns
            elif abs(q[j] - anchor[j]) > c.stall_min_motion:
                anchor[j], since[j] = q[j], t_ns
            elif t_ns - since[j] >= timeout:
                out.stall = (
                    f"{self.params.chain.names[j]} moved {abs(q[j] - anchor[j]):.4f} in "
                    f"{(t_ns - since[j]) / 1e9:.2f} s at a valve command of {u[j]:+.2f}"
                )
                out.stalled_joint = j
                return True
        return False

    def _control(self, out: PipelineOutputs, q: np.ndarray, t_ns: int) -> None:
        valves = out.valves
        if out.mode == HALT:
            # Safety: a HALT drops any motion request; the operator commands again.
            self._controller = IDLE
        if self._controller == IDLE:
            valves[:] = 0.0
            out.valves_enabled = False
            out.controller = IDLE
            return
        if self._controller == HOLD and self._hold_pending:
            self._target[:] = q
            self._hold_pending = False
        c = self.params.controller
        if self._pt1 is not None and self._controller == JOINT_GOTO:
            t_s = t_ns * 1e-9
            if self._trajectory_pending:
                self._trajectory = JointTrajectory(q, self._target, c.max_speed, c.max_accel, t0_s=t_s)
                self._trajectory_pending = False
            assert self._trajectory is not None  # built on the first goto tick above
            q_ref, qd_ref = self._trajectory.sample(t_s)
            valves[:] = self._pt1.step(q, q_ref, qd_ref, out.dt_ns * 1e-9)
            out.valves_enabled = True
            out.controller = self._controller
            return
        err = self._target - q
        u = c.kp * err
        outside = np.abs(err) > c.goto_tolerance
        u += np.where(outside, np.sign(u) * self._u_db, 0.0)
        # saturate after the deadband compensation: |valve| never exceeds max_command
        np.clip(u, -c.max_command, c.max_command, out=u)
        valves[:] = np.where(outside, u, 0.0)
        out.valves_enabled = True
        out.controller = self._controller

    @property
    def controller_target(self) -> np.ndarray:
        return self._target.copy()


def _inverse_into(T: np.ndarray, out: np.ndarray) -> None:
    """The inverse of a rigid transform, written into ``out`` (no allocation of a 4x4)."""
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -(R.T @ T[:3, 3])
    out[3, :3] = 0.0
    out[3, 3] = 1.0


def _quat(T: np.ndarray) -> tuple[float, float, float, float]:
    """The rotation of a 4x4 transform as a unit quaternion (w, x, y, z) of Python floats."""
    w, x, y, z = quat_from_matrix(np.asarray(T, dtype=float)[:3, :3]).tolist()
    return (w, x, y, z)


def _rows12(T: np.ndarray) -> tuple[float, ...]:
    """The first three rows of a 4x4 transform as 12 Python floats, row-major."""
    return tuple(np.asarray(T, dtype=float)[:3].ravel().tolist())


def _pose7(T: np.ndarray) -> tuple[float, ...]:
    """A 4x4 transform as (px, py, pz, qw, qx, qy, qz) of Python floats."""
    w, x, y, z = quat_from_matrix(T[:3, :3]).tolist()
    return (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), w, x, y, z)


def pose_of(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion w-x-y-z) of a transform, for telemetry."""
    return T[:3, 3], quat_from_matrix(T[:3, :3])
