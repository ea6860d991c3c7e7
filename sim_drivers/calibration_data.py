"""Simulated calibration data sets (docs/methods.md §6, P-I/P-III): the plant moved offline through
a motion rich in rotation, seen by the joint encoders, the eye-in-hand camera (visual
odometry, ``T_vo_cam``) and the eye-to-hand tracker (``T_mocap_rb``).

What the data set contains, all on one time axis (seconds from the start):

* the joint readings as the encoders give them (link angles, quantised) at ``robot_rate_hz``;
* the kinematic TCP from the *nominal* chain at those readings - what the gateway computes,
  so it lacks the gravity bending the calibration may estimate;
* the true (bent) TCP at the same instants;
* each sensor's pose at ``rate_hz``, with Gaussian noise, a fraction of gross outliers and a
  time offset: the pose of true instant ``t`` is stamped ``t + δ`` (the model
  ``T_base_tcp(t) · T_tcp_sensor = T_base_world · T_world_sensor(t + δ)``);
* the same sensor poses without noise, outliers or offset (for benchmarks), and the truth.

The plant's DH errors are left out unless asked for: the calibration estimates extrinsics
(and the bending), not the chain, and with them the achievable accuracy is set by the chain
rather than by the method.  Pure computation: files are written by the gateway's CLI.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.kinematics import DHChain
from core.se3 import so3_exp, transform_inverse
from sim_drivers.plant import BendingParams, G, Plant, ScriptedMotion, plant_params_from_dict

# A 14-bit single-turn absolute encoder per joint (the bundled CiA 406 nodes' 16384 counts
# per revolution).
ENCODER_RESOLUTION_RAD = 2.0 * math.pi / 16384
PLANT_STEP_S = 0.002  # the plant's integration step (the simulator process runs at 500 Hz)
SPEED_MARGIN = 0.8  # scripted speeds stay below this fraction of each joint's max speed
# Cycles of each joint's two sinusoids over the data set: distinct, non-harmonic counts so
# that the TCP turns about several axes at once and never repeats a pose exactly.
_CYCLES_PRIMARY = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5)
_CYCLES_SECONDARY = (2.3, 3.7, 4.1, 5.3, 6.1, 7.3)
OUTLIER_POSITION_M = (0.1, 0.5)  # gross outliers: position jump range
OUTLIER_ROTATION_DEG = (5.0, 30.0)  # and rotation jump range


@dataclass(frozen=True)
class CalibrationDataOptions:
    poses: int = 3000  # sensor poses per sensor
    rate_hz: float = 30.0  # sensor rate
    robot_rate_hz: float = 100.0  # joint readings / kinematic TCP rate
    position_noise_m: float = 0.01  # per-axis standard deviation
    orientation_noise_deg: float = 0.5  # per-axis standard deviation of the rotation vector
    outliers: float = 0.03  # fraction of sensor poses replaced by gross outliers
    time_offset_s: float = 0.04  # δ: sensor stamp minus the true instant
    bending: bool = True
    dh_errors: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "poses": self.poses >= 20,
            "rate_hz": 0 < self.rate_hz <= 1000 and math.isfinite(self.rate_hz),
            "robot_rate_hz": 0 < self.robot_rate_hz <= 1000 and math.isfinite(self.robot_rate_hz),
            "position_noise_m": 0 <= self.position_noise_m < 1 and math.isfinite(self.position_noise_m),
            "orientation_noise_deg": 0 <= self.orientation_noise_deg < 45,
            "outliers": 0 <= self.outliers < 0.5,
            "time_offset_s": abs(self.time_offset_s) < 1.0 and math.isfinite(self.time_offset_s),
        }
        wanted = {
            "poses": "at least 20",
            "rate_hz": "in (0, 1000] Hz",
            "robot_rate_hz": "in (0, 1000] Hz",
            "position_noise_m": "in [0, 1) m",
            "orientation_noise_deg": "in [0, 45) deg",
            "outliers": "a fraction in [0, 0.5)",
            "time_offset_s": "below 1 s in magnitude",
        }
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"calibration data: {key} = {getattr(self, key)!r}, expected {wanted[key]}")


@dataclass
class CalibrationData:
    joint_names: tuple[str, ...]
    t_robot: np.ndarray  # (M,) s
    q_robot: np.ndarray  # (M, n) quantised encoder readings
    T_base_tcp: np.ndarray  # (M, 4, 4) nominal chain at q_robot
    T_base_tcp_true: np.ndarray  # (M, 4, 4) the true bent TCP
    t_sensor: np.ndarray  # (N,) sensor stamps (true instant + δ)
    t_sensor_true: np.ndarray  # (N,) the true instants of the sensor poses
    T_vo_cam: np.ndarray  # (N, 4, 4) measured (noise, outliers)
    T_mocap_rb: np.ndarray  # (N, 4, 4) measured
    T_vo_cam_true: np.ndarray  # (N, 4, 4) noise-free, at t_sensor_true
    T_mocap_rb_true: np.ndarray
    T_base_tcp_true_at_sensor: np.ndarray  # (N, 4, 4) the true TCP at t_sensor_true
    camera_outliers: np.ndarray  # (N,) bool
    rigid_body_outliers: np.ndarray
    truth: dict[str, Any] = field(default_factory=dict)


def rich_motion(
    chain: DHChain, centre: np.ndarray, amplitude: np.ndarray, max_speed: np.ndarray, duration_s: float
) -> ScriptedMotion:
    """Two sinusoids per joint with distinct cycle counts over ``duration_s``, amplitudes cut
    so that speeds stay below ``SPEED_MARGIN · max_speed`` and positions inside the limits."""
    n = chain.n_joints
    if n > len(_CYCLES_PRIMARY):
        raise ValueError(f"rich_motion: at most {len(_CYCLES_PRIMARY)} joints, the chain has {n}")
    lower = np.array([j.lower for j in chain.joints])
    upper = np.array([j.upper for j in chain.joints])
    centre = np.clip(np.asarray(centre, float), lower, upper)
    room = np.maximum(np.minimum(upper - centre, centre - lower) - 0.02, 0.0)
    amp = np.minimum(np.abs(np.asarray(amplitude, float)), room)
    c1 = np.asarray(_CYCLES_PRIMARY[:n])
    c2 = np.asarray(_CYCLES_SECONDARY[:n])
    omega1 = 2 * math.pi * c1 / duration_s
    omega2 = 2 * math.pi * c2 / duration_s
    split = (0.75, 0.25)
    peak = amp * (split[0] * omega1 + split[1] * omega2)
    scale = np.minimum(1.0, SPEED_MARGIN * np.asarray(max_speed, float) / np.maximum(peak, 1e-12))
    amp = amp * scale
    amplitude2 = np.stack([split[0] * amp, split[1] * amp], axis=1)
    periods = np.stack([duration_s / c1, duration_s / c2], axis=1)
    phase = np.stack([np.zeros(n), np.linspace(0.5, 2.5, n)], axis=1)
    return ScriptedMotion(centre, amplitude2, periods, phase)


def _perturb(
    T: np.ndarray, rng: np.random.Generator, position_sigma: float, rotation_sigma_rad: float, outlier_fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Noise on every pose (position in the world frame, rotation in the sensor frame) and
    gross outliers on a random ``outlier_fraction`` of them."""
    out = T.copy()
    n = len(T)
    out[:, :3, 3] += rng.normal(0.0, position_sigma, (n, 3))
    if rotation_sigma_rad > 0:
        out[:, :3, :3] = out[:, :3, :3] @ so3_exp(rng.normal(0.0, rotation_sigma_rad, (n, 3)))
    is_outlier = np.zeros(n, bool)
    k = int(round(outlier_fraction * n))
    if k:
        idx = rng.choice(n, size=k, replace=False)
        is_outlier[idx] = True
        direction = rng.normal(size=(k, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        out[idx, :3, 3] += direction * rng.uniform(*OUTLIER_POSITION_M, (k, 1))
        axis = rng.normal(size=(k, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        angle = np.radians(rng.uniform(*OUTLIER_ROTATION_DEG, (k, 1)))
        out[idx, :3, :3] = out[idx, :3, :3] @ so3_exp(axis * angle)
    return out, is_outlier


def simulate_calibration_data(
    chain: DHChain,
    plant: Mapping[str, Any],
    T_base_vo: np.ndarray,
    T_base_mocap: np.ndarray,
    options: CalibrationDataOptions = CalibrationDataOptions(),
) -> CalibrationData:
    """Run the plant offline through :func:`rich_motion` and sample the sensors.

    ``chain`` is the gateway's nominal chain, ``plant`` the ``sim.plant`` mapping (its script
    is replaced; its DH errors are used only with ``options.dh_errors``; its bending only
    with ``options.bending``), ``T_base_vo`` / ``T_base_mocap`` the sensors' world frames.
    """
    for name, T in (("T_base_vo", T_base_vo), ("T_base_mocap", T_base_mocap)):
        T = np.asarray(T, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"calibration data: {name} must be a finite 4x4 transform, got shape {T.shape}")
    params = plant_params_from_dict(dict(plant), chain)
    if not options.dh_errors:
        params = dataclasses.replace(params, dh_errors=[{} for _ in range(chain.n_joints)])
    if not options.bending:
        b = params.bending
        params = dataclasses.replace(
            params, bending=BendingParams(0.0, 0.0, b.boom_mass_kg, b.payload_kg, b.lift_joint, b.tilt_joint)
        )
    margin_s = 1.0 + abs(options.time_offset_s)  # the robot covers the sensors with a margin
    duration = options.poses / options.rate_hz + 2 * margin_s
    vmax = np.array([a.max_speed for a in params.actuators])
    script = rich_motion(
        chain,
        params.script.centre,
        params.script.amplitude[:, 0] if params.script.amplitude.ndim == 2 else params.script.amplitude,
        vmax,
        duration,
    )
    params = dataclasses.replace(params, script=script)
    sim = Plant(params, seed=options.seed)
    sim.reset(np.clip(script.position(0.0), sim.lower, sim.upper))

    t_robot = np.arange(0.0, duration, 1.0 / options.robot_rate_hz)
    t_sensor_true = margin_s + np.arange(options.poses) / options.rate_hz
    # every instant at which the state is wanted, in order; the plant steps exactly to each
    events = np.concatenate([t_robot, t_sensor_true])
    kind = np.concatenate([np.zeros(len(t_robot), int), np.ones(len(t_sensor_true), int)])
    order = np.argsort(events, kind="stable")
    n = chain.n_joints
    q_robot = np.empty((len(t_robot), n))
    T_true_robot = np.empty((len(t_robot), 4, 4))
    T_true_sensor = np.empty((len(t_sensor_true), 4, 4))
    i_robot = i_sensor = 0
    for k in order:
        target = events[k]
        while sim.t_s < target - 1e-12:
            sim.step(min(PLANT_STEP_S, target - sim.t_s), None, False)
        if kind[k] == 0:
            q_robot[i_robot] = sim.q_link
            T_true_robot[i_robot] = sim.T_base_tcp()
            i_robot += 1
        else:
            T_true_sensor[i_sensor] = sim.T_base_tcp()
            i_sensor += 1
    q_robot = np.round(q_robot / ENCODER_RESOLUTION_RAD) * ENCODER_RESOLUTION_RAD
    T_kinematic = chain.forward(q_robot)

    rng = np.random.default_rng(options.seed + 1)
    T_vo_cam_true = transform_inverse(np.asarray(T_base_vo, float)) @ T_true_sensor @ params.T_tcp_cam
    T_mocap_rb_true = transform_inverse(np.asarray(T_base_mocap, float)) @ T_true_sensor @ params.T_tcp_rb
    sigma_rot = math.radians(options.orientation_noise_deg)
    T_vo_cam, cam_out = _perturb(T_vo_cam_true, rng, options.position_noise_m, sigma_rot, options.outliers)
    T_mocap_rb, rb_out = _perturb(T_mocap_rb_true, rng, options.position_noise_m, sigma_rot, options.outliers)

    b = params.bending
    weight = G * (0.5 * b.boom_mass_kg + b.payload_kg)  # the plant's lumped weight at the TCP [N]
    truth = {
        "joint_names": list(chain.names),
        "T_tcp_cam": params.T_tcp_cam.tolist(),
        "T_base_vo": np.asarray(T_base_vo, float).tolist(),
        "T_tcp_rb": params.T_tcp_rb.tolist(),
        "T_base_mocap": np.asarray(T_base_mocap, float).tolist(),
        "time_offset_s": float(options.time_offset_s),
        "bending": {
            "enabled": bool(options.bending),
            "compliance_lift": float(b.compliance_lift),
            "compliance_tilt": float(b.compliance_tilt),
            "boom_mass_kg": float(b.boom_mass_kg),
            "payload_kg": float(b.payload_kg),
            "lift_joint": int(b.lift_joint),
            "tilt_joint": None if b.tilt_joint is None else int(b.tilt_joint),
        },
        # what core.calibration.deflection estimates: compliance times the lumped weight
        "deflection_parameters": {"lift": float(b.compliance_lift * weight), "tilt": float(b.compliance_tilt * weight)},
        "dh_errors": [dict(e) for e in params.dh_errors],
        "encoder_resolution_rad": ENCODER_RESOLUTION_RAD,
        "options": dataclasses.asdict(options),
        "camera_outlier_count": int(cam_out.sum()),
        "rigid_body_outlier_count": int(rb_out.sum()),
        "script": script.to_dict(),
    }
    return CalibrationData(
        joint_names=tuple(chain.names),
        t_robot=t_robot,
        q_robot=q_robot,
        T_base_tcp=T_kinematic,
        T_base_tcp_true=T_true_robot,
        t_sensor=t_sensor_true + options.time_offset_s,
        t_sensor_true=t_sensor_true,
        T_vo_cam=T_vo_cam,
        T_mocap_rb=T_mocap_rb,
        T_vo_cam_true=T_vo_cam_true,
        T_mocap_rb_true=T_mocap_rb_true,
        T_base_tcp_true_at_sensor=T_true_sensor,
        camera_outliers=cam_out,
        rigid_body_outliers=rb_out,
        truth=truth,
    )
