"""Simulated plant: the ground truth of a HIAB033-like hydraulic crane (docs/architecture.md "Simulation").

The plant is pure computation: the simulator process calls :meth:`Plant.step` with its own
fixed ``dt`` (1-5 ms) and reads the true joint values and poses; nothing here reads a clock
or does I/O.  What the gateway believes (its nominal DH chain, docs/methods.md §1) and what the
plant is differ in the ways that matter on a real long-reach crane:

* **Kinematic errors** - the true DH chain is the nominal one with per-joint errors in
  alpha, a, theta, d (true - nominal; a few mm, tenths of a degree).
* **Gravity bending** - quasi-static droop of the booms (see :class:`BendingParams`).
* **Hydraulic joints** - valve command in [-1, 1] -> saturation -> deadband -> speed target
  ``max_speed * u'`` -> first-order lag of the joint speed -> position; joint limits are end
  stops (see :class:`HydraulicJointParams`).
* **Backlash** - the link follows the actuator with a dead zone (play operator).

Encoders.  On real cranes the encoders sit at the joints, so they measure the **link**
angle: :attr:`Plant.q_link` is what an encoder device should publish (it adds its own
quantisation and noise); :attr:`Plant.q_actuator` is the actuator (cylinder / slewing
motor) side, before the play.

Scripted motion.  When no controller drives the valves (``enabled=False``) the joints follow
a :class:`ScriptedMotion` through an internal position servo on the *actuator* position (a
stroke sensor, as crane OEM controllers have) and the same first-order hydraulic lag, so
speeds stay bounded by ``max_speed`` and a far-away start is approached, not teleported to.

Gravity is along ``-z`` of the base frame (the base is assumed level).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.kinematics import DHChain, DHJoint, JointType
from core.se3 import make_transform, pose_from_transform, so3_exp
from sim_drivers.plant_config import (
    BendingConfig,
    HydraulicJointConfig,
    PlantConfig,
    ScriptConfig,
    check_fields,
    parse_plant_config,
)

G = 9.81  # m/s^2

_DH_KEYS = ("alpha", "a", "theta", "d")


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------
@dataclass
class HydraulicJointParams:
    """One valve-driven joint actuator.

    max_speed:        joint speed at 100 % valve opening [rad/s, or m/s for a prismatic joint].
    deadband:         fraction of the command below which the valve passes no flow; above it
                      the command is rescaled, ``u' = sign(u)(|u| - deadband)/(1 - deadband)``,
                      so 100 % still gives ``max_speed`` and the curve is continuous.
    time_constant_s:  first-order lag of the joint speed towards the commanded speed [s].
    backlash:         total width of the dead zone between actuator and link [rad or m].
    speed_noise:      relative standard deviation of a per-step multiplicative ripple on the
                      speed target (valve-flow variation), drawn from the plant's seeded
                      generator; 0 disables it.
    """

    max_speed: float
    deadband: float = 0.05
    time_constant_s: float = 0.15
    backlash: float = 0.0
    speed_noise: float = 0.0

    def __post_init__(self) -> None:
        check_fields(HydraulicJointConfig, self)


@dataclass
class BendingParams:
    """Quasi-static gravity bending of the booms.

    The boom and payload weight is lumped into ``W = g (boom_mass_kg/2 + payload_kg)`` acting
    at the TCP (the boom as a uniform beam whose centroid is half-way to the tip).  For the
    lift and tilt axes, the gravity moment about the axis is ``M = z_axis · (r × (0, 0, -W))``
    [N·m], with ``r`` from a point of the axis to the TCP, computed from the true chain's frames
    at ``q_link``; it is proportional to the horizontal lever of the tip about that axis.  The
    joint then yields by an extra rotation ``delta = compliance · M`` about the axis (which is,
    by construction of M, downward).  The first-order droop of the tip is therefore
    ``compliance · W · lever²``: centimetres at full reach, sub-millimetre near the mast.

    compliance_lift:  rotational compliance of the lift joint and main boom [rad/(N·m)].
    compliance_tilt:  rotational compliance of the tilt joint and outer boom [rad/(N·m)].
    boom_mass_kg:     mass of the booms (lift + outer + wrist) [kg].
    payload_kg:       mass held at the TCP [kg].
    lift_joint:       index of the joint whose axis carries ``compliance_lift`` (must be revolute).
    tilt_joint:       index of the joint for ``compliance_tilt`` (must be revolute), or None.
    """

    compliance_lift: float
    compliance_tilt: float
    boom_mass_kg: float
    payload_kg: float
    lift_joint: int = 1
    tilt_joint: int | None = 2

    def __post_init__(self) -> None:
        check_fields(BendingConfig, self)


class ScriptedMotion:
    """Smooth bounded joint trajectory, a pure function of time.

    ``q_j(t) = centre_j + sum_k amplitude_jk sin(2π t / period_s_jk + phase_jk)``.
    ``amplitude``, ``period_s`` and ``phase`` are (n,) for one sinusoid per joint or (n, k)
    for a sum of k; ``period_s`` may be ``inf`` (a constant term ``amplitude·sin(phase)``).
    """

    def __init__(self, centre, amplitude, period_s, phase=None) -> None:
        self.centre = np.asarray(centre, dtype=float).reshape(-1)
        n = self.centre.size
        amp = np.asarray(amplitude, dtype=float)
        self.amplitude = (amp.reshape(n, 1) if amp.ndim <= 1 else amp).copy()
        if self.amplitude.shape[0] != n:
            raise ValueError(f"script amplitude has {self.amplitude.shape[0]} rows, expected {n} (one per joint)")
        shape = self.amplitude.shape
        try:
            per = np.asarray(period_s, dtype=float)
            self.period_s = np.broadcast_to(per.reshape(n, -1) if per.ndim >= 1 else per, shape).copy()
            ph = np.zeros(shape) if phase is None else np.asarray(phase, dtype=float)
            self.phase = np.broadcast_to(ph.reshape(n, -1) if ph.ndim >= 1 else ph, shape).copy()
        except ValueError as exc:
            raise ValueError(f"script period_s/phase do not match amplitude shape {shape}: {exc}") from None
        for name, arr in (("centre", self.centre), ("amplitude", self.amplitude), ("phase", self.phase)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"script {name} must be finite, got {arr.tolist()}")
        if np.any(np.isnan(self.period_s)) or np.any(self.period_s <= 0):
            raise ValueError(f"script period_s must be > 0 (inf allowed), got {self.period_s.tolist()}")
        self._omega = 2.0 * np.pi / self.period_s

    @property
    def n_joints(self) -> int:
        return self.centre.size

    def position(self, t_s: float) -> np.ndarray:
        return self.centre + (self.amplitude * np.sin(self._omega * t_s + self.phase)).sum(axis=1)

    def velocity(self, t_s: float) -> np.ndarray:
        return (self.amplitude * self._omega * np.cos(self._omega * t_s + self.phase)).sum(axis=1)

    def acceleration(self, t_s: float) -> np.ndarray:
        return -(self.amplitude * self._omega**2 * np.sin(self._omega * t_s + self.phase)).sum(axis=1)

    def evaluate(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(position, velocity, acceleration)`` at ``t_s`` in one pass."""
        arg = self._omega * t_s + self.phase
        a_sin = self.amplitude * np.sin(arg)
        return (
            self.centre + a_sin.sum(axis=1),
            (self.amplitude * self._omega * np.cos(arg)).sum(axis=1),
            -(a_sin * self._omega**2).sum(axis=1),
        )

    def peak_speed(self) -> np.ndarray:
        """Upper bound of |velocity| per joint."""
        return (np.abs(self.amplitude) * self._omega).sum(axis=1)

    def to_dict(self) -> dict:
        squeeze = self.amplitude.shape[1] == 1
        f = (lambda a: a[:, 0].tolist()) if squeeze else (lambda a: a.tolist())
        return {
            "centre": self.centre.tolist(),
            "amplitude": f(self.amplitude),
            "period_s": f(self.period_s),
            "phase": f(self.phase),
        }


@dataclass
class PlantParams:
    """Everything that defines a plant.  Per-joint sequences are in chain order."""

    nominal: DHChain
    dh_errors: Sequence[Mapping[str, float]]
    actuators: Sequence[HydraulicJointParams]
    bending: BendingParams
    q_initial: np.ndarray
    T_tcp_cam: np.ndarray
    T_tcp_rb: np.ndarray
    T_tcp_tool: np.ndarray
    script: ScriptedMotion


def apply_dh_errors(nominal: DHChain, dh_errors: Sequence[Mapping[str, float]]) -> DHChain:
    """The true chain: nominal joints with ``alpha, a, theta, d`` increased by the errors."""
    joints = []
    for j, err in zip(nominal.joints, dh_errors, strict=True):
        joints.append(dataclasses.replace(j, **{k: getattr(j, k) + float(err.get(k, 0.0)) for k in _DH_KEYS}))
    return nominal.with_joints(joints)


# --------------------------------------------------------------------------------------
# The plant
# --------------------------------------------------------------------------------------
class Plant:
    """Ground truth of the simulated crane; advance with :meth:`step`.

    State (read-only by convention): ``t_s`` [s], ``q_actuator``, ``q_link`` (what the joint
    encoders measure), ``qd`` (actuator speed; equals the link speed outside the backlash
    dead zone), ``qd_link`` (link speed over the last step), ``nan_commands`` (number of NaN
    valve-command entries seen and treated as 0).
    """

    # internal servo used for the scripted motion: critically damped, natural frequency
    # SERVO_OMEGA [rad/s], on top of speed + lag-compensating acceleration feed-forward
    SERVO_OMEGA = 10.0

    def __init__(self, params: PlantParams, seed: int = 0) -> None:
        self.params = params
        nominal = params.nominal
        n = nominal.n_joints
        self.n_joints = n
        for name in ("dh_errors", "actuators"):
            if len(getattr(params, name)) != n:
                raise ValueError(f"{name}: {len(getattr(params, name))} entries for a {n}-joint chain")
        if params.script.n_joints != n:
            raise ValueError(f"script: {params.script.n_joints} joints for a {n}-joint chain")
        self.true_chain = apply_dh_errors(nominal, params.dh_errors)
        joints = self.true_chain.joints
        self.lower = np.array([j.lower for j in joints], dtype=float)
        self.upper = np.array([j.upper for j in joints], dtype=float)
        acts = params.actuators
        self._vmax = np.array([a.max_speed for a in acts], dtype=float)
        self._db = np.array([a.deadband for a in acts], dtype=float)
        self._tau = np.array([a.time_constant_s for a in acts], dtype=float)
        self._half_play = 0.5 * np.array([a.backlash for a in acts], dtype=float)
        self._noise = np.array([a.speed_noise for a in acts], dtype=float)
        self._any_noise = bool(np.any(self._noise > 0))
        self._kp = self._tau * self.SERVO_OMEGA**2
        self._kd = 2.0 * self.SERVO_OMEGA * self._tau - 1.0
        self._lag_dt: float | None = None
        self._lag_decay: Any = None

        b = params.bending
        self._bend = []  # (joint index, compliance, slot in bending_deflection()), chain order
        for slot, (idx, c) in enumerate(((b.lift_joint, b.compliance_lift), (b.tilt_joint, b.compliance_tilt))):
            if idx is None:
                continue
            if not 0 <= idx < n:
                raise ValueError(f"bending: joint index {idx} outside the {n}-joint chain")
            if joints[idx].type != JointType.REVOLUTE:
                raise ValueError(f"bending: joint {idx} ({joints[idx].name!r}) is not revolute")
            if c != 0.0:
                self._bend.append((idx, float(c), slot))
        self._bend.sort()
        self._weight = G * (0.5 * b.boom_mass_kg + b.payload_kg)

        q0 = np.asarray(params.q_initial, dtype=float).reshape(-1)
        if q0.size != n:
            raise ValueError(f"q_initial: {q0.size} values for a {n}-joint chain")
        bad = np.flatnonzero((q0 < self.lower) | (q0 > self.upper))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"q_initial[{i}] = {q0[i]} outside joint {joints[i].name!r} limits [{self.lower[i]}, {self.upper[i]}]"
            )
        self.rng = np.random.default_rng(seed)
        self.t_s = 0.0
        self.q_actuator = q0.copy()
        self.q_link = q0.copy()
        self.qd = np.zeros(n)
        self.qd_link = np.zeros(n)
        self.nan_commands = 0
        self._T_tcp: np.ndarray | None = None
        self._deflection = np.zeros(2)
        self._T_last_tcp = self.true_chain.T_last_tcp  # frames() stops before it

    def reset(self, q: np.ndarray | None = None, t_s: float = 0.0) -> None:
        """Place actuator and link at ``q`` (default ``q_initial``) at rest, at time ``t_s``
        (a teleport: for tests and simulator restarts, not part of the dynamics)."""
        q = np.asarray(self.params.q_initial if q is None else q, dtype=float).reshape(-1)
        if q.size != self.n_joints or not np.all(np.isfinite(q)):
            raise ValueError(f"reset: expected {self.n_joints} finite joint values, got {q.tolist()}")
        self.q_actuator = np.minimum(np.maximum(q, self.lower), self.upper)
        self.q_link = self.q_actuator.copy()
        self.qd = np.zeros(self.n_joints)
        self.qd_link = np.zeros(self.n_joints)
        self.t_s = float(t_s)
        self._T_tcp = None

    # ----------------------------------------------------------------------------- step
    def step(self, dt_s: float, valve_command: np.ndarray | None, enabled: bool) -> None:
        """Advance by ``dt_s``.

        ``enabled`` True: the controller drives the valves; ``valve_command`` (n,) in [-1, 1]
        (NaN entries are treated as 0 and counted in ``nan_commands``; ``None`` means all
        valves closed).  ``enabled`` False: the joints follow ``params.script`` and any
        ``valve_command`` is ignored.
        """
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be a positive finite number of seconds, got {dt_s}")
        t_next = self.t_s + dt_s
        if enabled:
            if valve_command is None:
                v_target = np.zeros(self.n_joints)
            else:
                u = np.asarray(valve_command, dtype=float)
                if u.shape != (self.n_joints,):
                    raise ValueError(f"valve_command has shape {u.shape}, expected ({self.n_joints},)")
                nan = np.isnan(u)
                if nan.any():
                    self.nan_commands += int(nan.sum())
                    u = np.where(nan, 0.0, u)
                u = np.minimum(np.maximum(u, -1.0), 1.0)
                mag = np.abs(u)
                u = np.where(mag < self._db, 0.0, np.sign(u) * (mag - self._db) / (1.0 - self._db))
                v_target = self._vmax * u
        else:
            qs, vs, acc = self.params.script.evaluate(t_next)
            v_target = vs + self._tau * acc + self._kp * (qs - self.q_actuator) + self._kd * (vs - self.qd)
        if self._any_noise:
            v_target = v_target * (1.0 + self._noise * self.rng.standard_normal(self.n_joints))
        v_target = np.minimum(np.maximum(v_target, -self._vmax), self._vmax)

        # exact discretisation of the first-order lag, trapezoidal position update
        if dt_s != self._lag_dt:
            self._lag_dt, self._lag_decay = dt_s, np.exp(-dt_s / self._tau)
        qd_new = v_target + (self.qd - v_target) * self._lag_decay
        q_act = self.q_actuator + 0.5 * (self.qd + qd_new) * dt_s
        # end stops
        hi = q_act >= self.upper
        lo = q_act <= self.lower
        if hi.any() or lo.any():
            q_act = np.clip(q_act, self.lower, self.upper)
            qd_new = np.where(hi & (qd_new > 0.0), 0.0, qd_new)
            qd_new = np.where(lo & (qd_new < 0.0), 0.0, qd_new)
        # backlash (play operator), then the link's own end stops
        q_link = np.minimum(np.maximum(self.q_link, q_act - self._half_play), q_act + self._half_play)
        q_link = np.minimum(np.maximum(q_link, self.lower), self.upper)

        self.qd_link = (q_link - self.q_link) / dt_s
        self.q_actuator, self.q_link, self.qd, self.t_s = q_act, q_link, qd_new, t_next
        self._T_tcp = None

    # ---------------------------------------------------------------------------- poses
    def _update_pose(self) -> np.ndarray:
        F = self.true_chain.frames(self.q_link)
        T = F[-1] @ self._T_last_tcp
        if not self._bend:
            self._deflection = np.zeros(2)
            self._T_tcp = T
            return T
        p_tip = T[:3, 3]
        # bent TCP = B_1 · B_2 · T_rigid (joint order), each B a rotation about its joint axis
        # in the rigid pose; the moment is taken in the rigid pose too (deflections are small)
        deflection = np.zeros(2)
        out = T
        for k in range(len(self._bend) - 1, -1, -1):
            idx, c, slot = self._bend[k]
            z = F[idx, :3, 2]
            o = F[idx, :3, 3]
            r = p_tip - o
            moment = self._weight * (z[1] * r[0] - z[0] * r[1])  # z · (r × (0, 0, -W)) [N·m]
            deflection[slot] = c * moment
            out = _axis_rotation(z, o, deflection[slot]) @ out
        self._deflection = deflection
        self._T_tcp = out
        return out

    def T_base_tcp(self) -> np.ndarray:
        """True TCP pose: true DH chain at ``q_link`` plus the gravity bending."""
        T = self._T_tcp if self._T_tcp is not None else self._update_pose()
        return T.copy()

    def T_base_cam(self) -> np.ndarray:
        return self.T_base_tcp() @ self.params.T_tcp_cam

    def T_base_rb(self) -> np.ndarray:
        return self.T_base_tcp() @ self.params.T_tcp_rb

    def T_base_tool(self) -> np.ndarray:
        return self.T_base_tcp() @ self.params.T_tcp_tool

    def rigid_T_base_tcp(self) -> np.ndarray:
        """True DH chain at ``q_link`` without bending (for tests and docs)."""
        return self.true_chain.forward(self.q_link)

    def nominal_T_base_tcp(self) -> np.ndarray:
        """What the nominal model gives at the same ``q_link`` (no DH errors, no bending)."""
        return self.params.nominal.forward(self.q_link)

    def bending_deflection(self) -> np.ndarray:
        """Current extra rotation [rad] at (lift, tilt) axes; sign is the joint's own sense."""
        if self._T_tcp is None:
            self._update_pose()
        return self._deflection.copy()


def _axis_rotation(z: np.ndarray, o: np.ndarray, angle: float) -> np.ndarray:
    """4x4 rotation by ``angle`` about the unit axis ``z`` through the point ``o`` (Rodrigues,
    on Python floats: this runs every step)."""
    c, s = math.cos(angle), math.sin(angle)
    x, y, w = z.tolist()
    ox, oy, oz = o.tolist()
    v = 1.0 - c
    r00, r01, r02 = c + v * x * x, v * x * y - s * w, v * x * w + s * y
    r10, r11, r12 = v * x * y + s * w, c + v * y * y, v * y * w - s * x
    r20, r21, r22 = v * x * w - s * y, v * y * w + s * x, c + v * w * w
    return np.array(
        (
            r00,
            r01,
            r02,
            ox - (r00 * ox + r01 * oy + r02 * oz),
            r10,
            r11,
            r12,
            oy - (r10 * ox + r11 * oy + r12 * oz),
            r20,
            r21,
            r22,
            oz - (r20 * ox + r21 * oy + r22 * oz),
            0.0,
            0.0,
            0.0,
            1.0,
        )
    ).reshape(4, 4)


# --------------------------------------------------------------------------------------
# HIAB033-like defaults
# --------------------------------------------------------------------------------------
def hiab033_nominal_chain() -> DHChain:
    """The nominal HIAB033 + 3-DOF wrist chain of docs/methods.md §1 with our chosen values
    (a1 0.2, d1 1.0, a2 2.5, a3 0.3, d3 2.0, d4 0.2, d6 0.15 m; tilt offset +π/2)."""
    R, hp = JointType.REVOLUTE, math.pi / 2
    return DHChain(
        [
            DHJoint("rotation", R, alpha=hp, a=0.2, d=1.0, lower=-2.8, upper=2.8),
            DHJoint("lift", R, alpha=0.0, a=2.5, lower=-0.35, upper=1.3),
            DHJoint("tilt", R, alpha=hp, a=0.3, d=2.0, offset=hp, lower=-2.4, upper=0.6),
            DHJoint("wrist1", R, alpha=hp, d=0.2, lower=-math.pi, upper=math.pi),
            DHJoint("wrist2", R, alpha=-hp, lower=-2.0, upper=2.0),
            DHJoint("wrist3", R, alpha=0.0, d=0.15, lower=-math.pi, upper=math.pi),
        ]
    )


_DEFAULT_DH_ERRORS = (  # true - nominal: rad, m (0.06-0.46°, 1-8 mm)
    {"alpha": 0.0020, "a": 0.004, "theta": -0.0030, "d": 0.006},
    {"alpha": 0.0015, "a": 0.008, "theta": 0.0050, "d": -0.003},
    {"alpha": -0.0040, "a": -0.003, "theta": -0.0060, "d": 0.005},
    {"alpha": 0.0030, "a": 0.002, "theta": 0.0040, "d": -0.002},
    {"alpha": -0.0020, "a": -0.001, "theta": 0.0030, "d": 0.002},
    {"alpha": 0.0010, "a": 0.001, "theta": -0.0050, "d": 0.003},
)
_DEFAULT_ACTUATORS = (  # max_speed, deadband, time_constant_s, backlash
    (0.25, 0.06, 0.20, 0.003),
    (0.20, 0.05, 0.20, 0.0),
    (0.25, 0.05, 0.15, 0.001),
    (0.50, 0.08, 0.10, 0.002),
    (0.50, 0.08, 0.10, 0.002),
    (0.50, 0.08, 0.10, 0.002),
)
_DEFAULT_Q0 = (0.0, 0.3, -0.8, 0.0, 0.5, 0.0)
_DEFAULT_SCRIPT_AMPLITUDE = (0.6, 0.25, 0.4, 0.5, 0.4, 0.6)  # rad
_DEFAULT_SCRIPT_PERIOD_S = (40.0, 25.0, 30.0, 20.0, 18.0, 15.0)


def default_hiab033_params(**overrides) -> PlantParams:
    """Plausible HIAB033-like ground truth.  ``overrides`` replace :class:`PlantParams` fields
    (e.g. ``nominal=...``, ``bending=BendingParams(...)``).

    DH errors of 1-8 mm and 0.06-0.46°; bending 1e-6 rad/(N·m) at lift and tilt with 400 kg
    of booms and 100 kg payload (W = 2.9 kN; ~2.8 cm droop and 0.5° at the longest horizontal
    reach of the nominal chain, a 3 m lever from the lift axis; ~0.7 mm at a 0.5 m lever).
    Note: with the docs/methods.md §1 table and d3 = 2.0 the 2 m of d3 lie along the tilt axis
    (sideways), so the tip's horizontal reach is ~3.2 m in the boom plane; droop scales with
    lever², so rescale the compliances for another geometry.
    max speeds 0.2-0.25 rad/s (booms), 0.5 rad/s (wrist); camera 5 cm off the TCP, optical
    axis along the TCP z (the last link) with a 1° mount error; rigid body 0.1 m off the tip;
    tool-tip marker 0.25 m out along the last link.
    """
    fields = {f.name for f in dataclasses.fields(PlantParams)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"default_hiab033_params: unknown field(s) {unknown}; expected some of {sorted(fields)}")
    q0 = np.array(_DEFAULT_Q0)
    params = PlantParams(
        nominal=hiab033_nominal_chain(),
        dh_errors=[dict(e) for e in _DEFAULT_DH_ERRORS],
        actuators=[HydraulicJointParams(v, db, tau, bl) for v, db, tau, bl in _DEFAULT_ACTUATORS],
        bending=BendingParams(compliance_lift=1.0e-6, compliance_tilt=1.0e-6, boom_mass_kg=400.0, payload_kg=100.0),
        q_initial=q0,
        T_tcp_cam=make_transform(
            so3_exp(np.array([0.0, 0.0, math.pi / 2])) @ so3_exp(np.array([0.015, -0.01, 0.0])),
            np.array([0.0, 0.05, 0.02]),
        ),
        T_tcp_rb=make_transform(so3_exp(np.array([0.0, 0.0, 0.3])), np.array([0.1, 0.0, 0.0])),
        T_tcp_tool=make_transform(np.eye(3), np.array([0.0, 0.0, 0.25])),
        script=ScriptedMotion(q0, _DEFAULT_SCRIPT_AMPLITUDE, _DEFAULT_SCRIPT_PERIOD_S),
    )
    return dataclasses.replace(params, **overrides)


# --------------------------------------------------------------------------------------
# Plain-dict (YAML) form
# --------------------------------------------------------------------------------------
_ACTUATOR_KEYS = tuple(f.name for f in dataclasses.fields(HydraulicJointParams))
_BENDING_KEYS = tuple(f.name for f in dataclasses.fields(BendingParams))
_POSE_KEYS = ("T_tcp_cam", "T_tcp_rb", "T_tcp_tool")
_REQUIRED_BEYOND_HIAB = ("dh_errors", "actuators", "q_initial", "script")  # no defaults for other chains


def _pose_dict(T: np.ndarray) -> dict:
    p, q = pose_from_transform(np.asarray(T, dtype=float))
    return {"position": [float(x) for x in p], "quaternion": [float(x) for x in q]}


def plant_params_to_dict(params: PlantParams) -> dict:
    """The plain-dict form read by :func:`plant_params_from_dict` (the nominal chain is not
    part of it: it comes from the gateway's ``kinematics`` section)."""
    return {
        "dh_errors": [{k: float(e.get(k, 0.0)) for k in _DH_KEYS} for e in params.dh_errors],
        "actuators": [{k: float(getattr(a, k)) for k in _ACTUATOR_KEYS} for a in params.actuators],
        "bending": {
            k: (getattr(params.bending, k) if k.endswith("_joint") else float(getattr(params.bending, k)))
            for k in _BENDING_KEYS
        },
        "q_initial": [float(x) for x in np.asarray(params.q_initial, dtype=float)],
        "T_tcp_cam": _pose_dict(params.T_tcp_cam),
        "T_tcp_rb": _pose_dict(params.T_tcp_rb),
        "T_tcp_tool": _pose_dict(params.T_tcp_tool),
        "script": params.script.to_dict(),
    }


def _in_chain_order(v: list | dict, where: str, names: Sequence[str]) -> list:
    """A per-joint section as a list in chain order (a joint missing from a mapping: None)."""
    if isinstance(v, dict):
        unknown = [k for k in v if k not in names]
        if unknown:
            raise ValueError(f"{where}: unknown joint {unknown[0]!r} (joints are {list(names)})")
        return [v.get(nm) for nm in names]
    if len(v) != len(names):
        raise ValueError(
            f"{where}: expected a list of {len(names)} entries (one per joint) or a mapping by joint name, "
            f"got {len(v)} entries"
        )
    return list(v)


def _joint_values(v: list, where: str, n: int) -> np.ndarray:
    if len(v) != n:
        raise ValueError(f"{where}: expected {n} values (one per joint), got {len(v)}")
    return np.array(v, dtype=float)


def _bending(cfg: BendingConfig, default: BendingParams, nominal: DHChain) -> BendingParams:
    """The given keys over ``default``; the joints must be revolute joints of the chain."""
    vals: dict[str, Any] = {
        k: getattr(cfg if k in cfg.model_fields_set else default, k)
        for k in ("compliance_lift", "compliance_tilt", "boom_mass_kg", "payload_kg")
    }
    n, names = nominal.n_joints, nominal.names
    for k in ("lift_joint", "tilt_joint"):
        idx = getattr(cfg, k)
        if idx is not None:
            if not 0 <= idx < n:
                raise ValueError(f"bending.{k}: expected a joint index in 0..{n - 1}, got {idx!r}")
            if nominal.joints[idx].type != JointType.REVOLUTE:
                raise ValueError(f"bending.{k}: joint {idx} ({names[idx]!r}) is not revolute")
        vals[k] = idx
    return BendingParams(**vals)


def _script(cfg: ScriptConfig, n: int) -> ScriptedMotion:
    centre = _joint_values(cfg.centre, "script.centre", n)
    rows = {"amplitude": cfg.amplitude, "period_s": cfg.period_s, "phase": cfg.phase}
    for k, v in rows.items():
        if v is not None and len(v) != n:
            raise ValueError(f"script.{k}: expected a list of {n} entries (one per joint), got {len(v)} entries")
    amp = np.array(cfg.amplitude, dtype=float)
    phase = np.zeros_like(amp) if cfg.phase is None else np.array(cfg.phase, dtype=float)
    return ScriptedMotion(centre, amp, np.array(cfg.period_s, dtype=float), phase)


def plant_params_from_dict(d: Mapping | None, nominal: DHChain) -> PlantParams:
    """Plant parameters from a plain dict (the ``sim.plant`` YAML section); SI units.

    Keys (all optional; a missing key takes the :func:`default_hiab033_params` value, which
    exists only for 6-joint chains - other chains must give ``dh_errors``, ``actuators``,
    ``q_initial`` and ``script``)::

        dh_errors:  per joint {alpha: rad, a: m, theta: rad, d: m} (true - nominal; missing
                    entries 0), as a list in chain order or a mapping by joint name
                    (joints not named: no error)
        actuators:  per joint {max_speed: rad/s or m/s (> 0), deadband: [0, 1) (0.05),
                    time_constant_s: s (> 0, 0.15), backlash: rad or m (>= 0, 0),
                    speed_noise: relative std (>= 0, 0)}, list or mapping by joint name
                    (all joints), or a single mapping applied to every joint
        bending:    {compliance_lift: rad/(N·m), compliance_tilt: rad/(N·m), boom_mass_kg,
                    payload_kg, lift_joint: index (1), tilt_joint: index or null (2)}
                    (numbers not given: the HIAB033's on 6-joint chains, else 0)
        q_initial:  [rad or m] per joint, inside the joint limits
        T_tcp_cam, T_tcp_rb, T_tcp_tool: {position: [x, y, z] m, quaternion: [w, x, y, z]}
                    or a 4x4 matrix
        script:     {centre: per joint, amplitude: per joint (or per joint a list of k),
                    period_s: same shape (> 0, inf allowed), phase: same shape (rad, 0)}

    A key given as null counts as missing.  The schema is
    :class:`sim_drivers.plant_config.PlantConfig`; what depends on the chain (joint count,
    names, limits, revolute bending joints, defaults) is checked here after it.

    Raises ValueError whose message starts with the key path, e.g.
    ``actuators[2].max_speed: expected a number > 0.0, got -1.0``.
    """
    n, names = nominal.n_joints, list(nominal.names)
    cfg: PlantConfig = parse_plant_config(d, names)
    if n == 6:
        base: PlantParams | None = default_hiab033_params(nominal=nominal)
    else:
        missing = [k for k in _REQUIRED_BEYOND_HIAB if getattr(cfg, k) is None]
        if missing:
            raise ValueError(
                f"{missing[0]}: required for a {n}-joint chain (defaults exist only for the 6-joint HIAB033)"
            )
        base = None

    kw: dict[str, Any] = {"nominal": nominal}
    if cfg.dh_errors is not None:
        errs = _in_chain_order(cfg.dh_errors, "dh_errors", names)
        kw["dh_errors"] = [{k: 0.0 for k in _DH_KEYS} if e is None else e.model_dump() for e in errs]
    if cfg.actuators is not None:
        if isinstance(cfg.actuators, HydraulicJointConfig):
            acts = [cfg.actuators] * n
        else:
            acts = _in_chain_order(cfg.actuators, "actuators", names)
        for name, a in zip(names, acts):
            if a is None:
                raise ValueError(f"actuators: joint {name!r} missing")
        kw["actuators"] = [HydraulicJointParams(**a.model_dump()) for a in acts]
    if cfg.bending is not None:
        default = base.bending if base is not None else BendingParams(0.0, 0.0, 0.0, 0.0)
        kw["bending"] = _bending(cfg.bending, default, nominal)
    elif base is None:
        kw["bending"] = BendingParams(0.0, 0.0, 0.0, 0.0, lift_joint=0, tilt_joint=None)
    if cfg.q_initial is not None:
        q0 = _joint_values(cfg.q_initial, "q_initial", n)
        for i, j in enumerate(nominal.joints):
            if not j.lower <= q0[i] <= j.upper:
                raise ValueError(f"q_initial[{i}]: {q0[i]} outside joint {j.name!r} limits [{j.lower}, {j.upper}]")
        kw["q_initial"] = q0
    for k in _POSE_KEYS:
        T = getattr(cfg, k)
        if T is not None:
            kw[k] = T
        elif base is None:
            kw[k] = np.eye(4)
    if cfg.script is not None:
        kw["script"] = _script(cfg.script, n)
    elif base is not None and cfg.q_initial is not None:
        kw["script"] = ScriptedMotion(kw["q_initial"], base.script.amplitude, base.script.period_s, base.script.phase)

    params = dataclasses.replace(base, **kw) if base is not None else PlantParams(**kw)
    if cfg.q_initial is None:
        for i, j in enumerate(nominal.joints):
            if not j.lower <= params.q_initial[i] <= j.upper:
                raise ValueError(
                    f"q_initial: the default {params.q_initial[i]} for joint {j.name!r} is outside its "
                    f"limits [{j.lower}, {j.upper}]; give q_initial (and script) explicitly"
                )
    return params
