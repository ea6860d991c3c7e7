"""In-process mock drivers fed by the simulated plant.

They implement the real driver contract (``drivers.base``) and write into the same
mailboxes the real drivers use, but read the plant's truth from the simulation's shared
memory instead of a device.  The gateway hands them the simulation link ``ctx.sim``
(``drivers.base.SimulationLink``: ``truth()``, ``faults()``, ``write_valves()``), so this
module imports nothing from ``gateway``.  The protocol-true simulated devices (CANopen,
NatNet, Modbus, the rendered camera) stand in for real devices where those are tested;
these light ones serve the tests and the extra machines of a simulated site.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
from pydantic import Field

from drivers.base import Driver, DriverConfig, HealthState, JointSource, PoseSource, ValveSink, cancel_and_wait


class _PeriodicSource(Driver):
    """A source that samples the plant's truth at a fixed rate."""

    config: Any  # each subclass's own Config, all with rate_hz

    def __init__(self, config: DriverConfig, ctx) -> None:
        super().__init__(config, ctx)
        self._task: asyncio.Task | None = None
        self._rng = np.random.default_rng(getattr(config, "seed", 0))
        self.samples = 0

    async def start(self) -> None:
        if self.ctx.sim is None:
            raise RuntimeError(
                f"{self.name}: simulated driver {self.config.type!r} needs the simulation "
                "(sim: section in the config, or `hdlr-gateway sim` running)"
            )
        self.set_health(HealthState.STARTING, "waiting for the simulation")
        self._task = asyncio.create_task(self._run(), name=f"driver-{self.name}")

    async def stop(self) -> None:
        await cancel_and_wait(self._task)
        self._task = None
        self.set_health(HealthState.STOPPED, "stopped")

    async def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        while True:
            try:
                self._sample_once()
            except Exception as exc:  # a fault becomes a health state, never an escape
                self._health.errors += 1
                self.set_health(HealthState.FAULT, f"{type(exc).__name__}: {exc}")
            deadline += period
            delay = deadline - loop.time()
            if delay < -period:  # fell behind: skip ahead rather than burst
                deadline = loop.time()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    def _sample_once(self) -> None:
        truth = self.sim.truth()
        if truth is None:
            self.set_health(HealthState.FAULT, "simulation not running (no truth published)")
            return
        faults = self.sim.faults()
        self._emit(truth, faults)

    def _emit(self, truth: Any, faults: Any) -> None:
        raise NotImplementedError  # each source below defines what it measures


class SimEncodersConfig(DriverConfig):
    rate_hz: float = Field(default=250.0, gt=0, le=1000)
    counts_per_rev: int = Field(default=1 << 16, ge=16)
    linear_resolution_m: float = Field(default=1e-4, gt=0)
    seed: int = 0


class SimEncoders(_PeriodicSource, JointSource):
    """Absolute joint encoders: the plant's link positions, quantised to counts."""

    Config = SimEncodersConfig
    config: SimEncodersConfig

    def _emit(self, truth: Any, faults: Any) -> None:
        now = self.ctx.clock_ns()
        if faults["stop_encoders"]:
            self.set_health(
                HealthState.FAULT, "no encoder samples (injected fault)", last_sample_ns=self._health.last_sample_ns
            )
            return
        q = np.asarray(truth["q_link"], dtype=float)
        res = 2 * math.pi / self.config.counts_per_rev
        prismatic = np.asarray(self.ctx.prismatic, bool) if self.ctx.prismatic else np.zeros(len(q), bool)
        step = np.where(prismatic, self.config.linear_resolution_m, res)
        measured = np.round(q / step) * step
        self.samples += 1
        self.output.write(now, np.ones(len(q), bool), positions=measured, velocities=truth["qd"], count=self.samples)
        self.set_health(HealthState.OK, f"{len(q)} joints", last_sample_ns=now)


class SimPoseConfig(DriverConfig):
    rate_hz: float = Field(default=100.0, gt=0, le=1000)
    position_noise_m: float = Field(default=0.001, ge=0)
    orientation_noise_deg: float = Field(default=0.1, ge=0)
    latency_ms: float = Field(default=5.0, ge=0)
    dropout_probability: float = Field(default=0.0, ge=0, le=1)
    seed: int = 0


def _noisy_pose(
    rng: np.random.Generator, p: np.ndarray, q: np.ndarray, sigma_p: float, sigma_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    p = p + rng.normal(0.0, sigma_p, 3)
    half = 0.5 * np.radians(rng.normal(0.0, sigma_deg, 3))
    dq = np.array([1.0, half[0], half[1], half[2]])
    dq /= np.linalg.norm(dq)
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = dq
    qn = np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
    return p, qn / np.linalg.norm(qn)


class _SimPoseSource(_PeriodicSource, PoseSource):
    config: SimPoseConfig
    truth_field: str
    stop_flag: str
    invalid_flag: str

    def _emit(self, truth: Any, faults: Any) -> None:
        now = self.ctx.clock_ns()
        if faults[self.stop_flag]:
            self.set_health(HealthState.FAULT, "no samples (injected fault)")
            return
        if self._rng.random() < self.config.dropout_probability:
            self._health.counters["dropouts"] = self._health.counters.get("dropouts", 0) + 1
            return
        pose = truth[self.truth_field]
        p, q = _noisy_pose(
            self._rng,
            np.asarray(pose["position"]),
            np.asarray(pose["quaternion"]),
            self.config.position_noise_m,
            self.config.orientation_noise_deg,
        )
        valid = not bool(faults[self.invalid_flag])
        latency_ns = int(self.config.latency_ms * 1e6)
        self.samples += 1
        # The acquisition time is when the sensor saw the pose, i.e. before its latency.
        self.output.write(
            now - latency_ns,
            valid,
            position=p,
            quaternion=q,
            quality=self._quality(),
            latency_ns=latency_ns,
            count=self.samples,
        )
        state = HealthState.OK if valid else HealthState.DEGRADED
        self.set_health(state, "tracking" if valid else "tracking lost (injected fault)", last_sample_ns=now)

    def _quality(self) -> float:
        return 0.0


class SimMarker(_SimPoseSource):
    """Eye-to-hand marker tracker: the rigid body's pose in the mocap frame."""

    Config = SimPoseConfig
    truth_field, stop_flag, invalid_flag = "rb_in_mocap", "stop_marker", "invalid_marker"

    def _quality(self) -> float:
        # Motive's "mean error": marker residual, of the order of the position noise.
        return abs(float(self._rng.normal(self.config.position_noise_m, 0.2 * self.config.position_noise_m)))


class SimCameraConfig(SimPoseConfig):
    rate_hz: float = Field(default=40.0, gt=0, le=1000)
    position_noise_m: float = Field(default=0.003, ge=0)
    orientation_noise_deg: float = Field(default=0.3, ge=0)
    latency_ms: float = Field(default=25.0, ge=0)


class SimCamera(_SimPoseSource):
    """Eye-in-hand visual odometry: the camera's pose in the VO start frame."""

    Config = SimCameraConfig
    truth_field, stop_flag, invalid_flag = "camera_in_vo", "stop_camera", "invalid_camera"


class SimValvesConfig(DriverConfig):
    rate_hz: float = Field(default=200.0, gt=0, le=1000)


class SimValves(ValveSink):
    """Valve controller of the simulated plant: a sink of the core's commands."""

    Config = SimValvesConfig
    config: SimValvesConfig

    def __init__(self, config: DriverConfig, ctx) -> None:
        super().__init__(config, ctx)
        self._task: asyncio.Task | None = None
        self.writes = 0

    async def start(self) -> None:
        if self.ctx.sim is None:
            raise RuntimeError(f"{self.name}: sim_valves needs the simulation")
        self._task = asyncio.create_task(self._run(), name=f"driver-{self.name}")

    async def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        while True:
            try:
                self._write_once()
            except Exception as exc:
                self._health.errors += 1
                self.output_path_ok = False
                self.set_health(HealthState.FAULT, f"{type(exc).__name__}: {exc}")
            await asyncio.sleep(period)

    def _write_once(self) -> None:
        sim = self.sim
        now = self.ctx.clock_ns()
        if sim.truth() is None:
            self.output_path_ok = False
            self.set_health(HealthState.FAULT, "valve controller (simulation) not reachable")
            return
        if sim.faults()["reject_valves"]:
            self.output_path_ok = False
            self.set_health(HealthState.FAULT, "valve controller rejects writes (injected fault)")
            return
        cmd = self.commands.read()
        why = self.must_be_safe(cmd, now)
        if why is not None:
            sim.write_valves(now, np.zeros(len(cmd["valves"])), False)
            self.outputs_safe = True
            detail = f"outputs zero: {why}"
        else:
            sim.write_valves(now, np.asarray(cmd["valves"], dtype=float), True)
            self.outputs_safe = False
            detail = "driving"
        self.writes += 1
        self.output_path_ok = True
        self.set_health(HealthState.OK, detail, last_sample_ns=now)

    async def stop(self) -> None:
        await cancel_and_wait(self._task)
        self._task = None
        sim = self.ctx.sim
        if sim is not None and sim.truth() is not None:
            sim.write_valves(self.ctx.clock_ns(), np.zeros(len(self.ctx.joint_names)), False)
        self.outputs_safe = True
        self.output_path_ok = False
        self.set_health(HealthState.STOPPED, "outputs zero, disabled")

    async def safe_state(self) -> None:
        """Zero and disable now (HALT, core lost, shutdown)."""
        sim = self.ctx.sim
        if sim is not None and sim.truth() is not None:
            sim.write_valves(self.ctx.clock_ns(), np.zeros(len(self.ctx.joint_names)), False)
        self.outputs_safe = True
