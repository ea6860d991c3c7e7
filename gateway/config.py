"""Configuration schema and loader.

The YAML is validated by pydantic models that reject unknown keys.  Driver blocks are
validated by the ``Config`` model of the driver their ``type:`` names, so a typo inside a
driver block is caught at load time too.  Every error names the file, the key path, the
value found and what was expected.
"""

from __future__ import annotations

import importlib.resources
import json
import math
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import AfterValidator, BaseModel, Field, ValidationError, field_validator, model_validator

from core.kinematics import DHChain, DHJoint, JointType
from core.se3 import transform_from_pose
from drivers.base import DriverConfig, StrictModel
from sim_drivers.can_config import SimCanConfig
from sim_drivers.modbus_valve_server import ModbusValveDeviceConfig
from sim_drivers.natnet_server import NatNetServerConfig

SourceName = Literal["slam", "marker"]  # the visual sources the pipeline knows


class ConfigError(ValueError):
    """A configuration file is wrong; the message lists every problem found."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = problems
        super().__init__(f"{path}: invalid configuration:\n" + "\n".join(f"  - {p}" for p in problems))


FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class PoseConfig(StrictModel):
    """A rigid transform: position [m] and unit quaternion [w, x, y, z]."""

    position: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 0.0)
    quaternion: tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat] = (1.0, 0.0, 0.0, 0.0)

    @field_validator("quaternion")
    @classmethod
    def _unit(cls, q: tuple[float, ...]) -> tuple[float, ...]:
        norm = math.sqrt(sum(c * c for c in q))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"quaternion [w, x, y, z] must have unit norm (got norm {norm:.6f})")
        return tuple(c / norm for c in q)

    def matrix(self) -> np.ndarray:
        return transform_from_pose(np.array(self.position), np.array(self.quaternion))


class JointConfig(StrictModel):
    name: str
    type: JointType = JointType.REVOLUTE
    alpha: FiniteFloat = 0.0
    a: FiniteFloat = 0.0
    theta: FiniteFloat = 0.0
    d: FiniteFloat = 0.0
    offset: FiniteFloat = 0.0
    lower: FiniteFloat = -math.pi
    upper: FiniteFloat = math.pi

    @model_validator(mode="after")
    def _limits(self) -> JointConfig:
        if self.lower >= self.upper:
            raise ValueError(f"joint {self.name!r}: lower limit {self.lower} must be below upper {self.upper}")
        return self


class KinematicsConfig(StrictModel):
    joints: list[JointConfig] = Field(min_length=1, max_length=8)
    T_base_root: PoseConfig = PoseConfig()
    T_last_tcp: PoseConfig = PoseConfig()

    @field_validator("joints")
    @classmethod
    def _unique(cls, joints: list[JointConfig]) -> list[JointConfig]:
        names = [j.name for j in joints]
        if len(set(names)) != len(names):
            raise ValueError(f"joint names must be unique, got {names}")
        return joints

    def chain(self) -> DHChain:
        return DHChain(
            [DHJoint(**j.model_dump()) for j in self.joints],
            T_base_root=self.T_base_root.matrix(),
            T_last_tcp=self.T_last_tcp.matrix(),
        )


class LoopConfig(StrictModel):
    rate_hz: Literal[500, 1000] = 1000
    sched_fifo_priority: int | None = Field(default=80, ge=1, le=99)
    lock_memory: bool = True
    cpu_affinity: list[Annotated[int, Field(ge=0)]] | None = None
    telemetry_ring: int = Field(default=4096, ge=64, le=1 << 20)


class ProcessesConfig(StrictModel):
    restart_children: bool = True
    max_restarts: int = Field(default=5, ge=0)
    # A child that *dies* is seen at once through its process sentinel; this is for one that
    # hangs, and is lenient so that a loaded io process is not mistaken for a hung one.
    heartbeat_timeout_ms: float = Field(default=500.0, gt=0)
    # The camera process renders/captures, tracks and detects markers: on a loaded machine its
    # heartbeat may pause for longer, and the pipeline already guards the eye-in-hand source
    # by its own freshness (sources.slam.timeout_ms), so killing it early buys nothing.
    camera_heartbeat_timeout_ms: float = Field(default=3000.0, gt=0)
    camera_process: bool = True
    # The io process carries the encoder samples to the core and the commands to the valves:
    # on a loaded machine an ordinary process waits tens of milliseconds for a CPU, which
    # the core took for a dead encoder bus (spurious HALTs).  It asks for SCHED_FIFO at this
    # priority, below the core's (null: do not ask; without the privilege it runs on as is
    # and says so once).
    io_sched_fifo_priority: int | None = Field(default=50, ge=1, le=99)
    # The supervisor sees a child die through its sentinel and raises the HALT flag for the
    # core; as an ordinary process on a busy host it woke 20-50 ms late for that.  Its main
    # thread runs SCHED_FIFO at this priority (it sleeps in wait() all but microseconds), with
    # SCHED_RESET_ON_FORK so that the children it spawns start as ordinary processes.
    supervisor_sched_fifo_priority: int | None = Field(default=60, ge=1, le=99)
    # How long a freshly spawned child may take to its first heartbeat (imports take seconds;
    # tens of them on a host shared by several simulated machines).
    startup_grace_ms: float = Field(default=15000.0, gt=0, le=600_000)


PUBLISHED_KEYS = (
    "joints",
    "tcp/kinematic",
    "tcp/slam",
    "tcp/marker",
    "tcp/fused",
    "fusion",
    "health",
    "target",
    "info",
)
DEFAULT_RATES_HZ = {
    "joints": 50.0,
    "tcp/kinematic": 50.0,
    "tcp/slam": 50.0,
    "tcp/marker": 50.0,
    "tcp/fused": 50.0,
    "fusion": 10.0,
    "health": 2.0,
    "target": 10.0,
    "info": 1.0,  # what a client needs to draw the machine (kinematics, joints, commands)
    "positioning": 5.0,
}


class ZenohConfig(StrictModel):
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    multicast_scouting: bool = False
    # Further Zenoh settings by their path in Zenoh's own config (e.g. "access_control",
    # "transport/auth/usrpwd"), for access control and authentication on site.
    settings: dict[str, Any] = {}
    rates_hz: dict[str, Annotated[float, Field(gt=0, le=1000)]] = {}

    @field_validator("settings")
    @classmethod
    def _zenoh_accepts(cls, settings: dict[str, Any]) -> dict[str, Any]:
        import json

        import zenoh

        conf = zenoh.Config()
        for path, value in settings.items():
            try:
                conf.insert_json5(path, json.dumps(value))
            except Exception as exc:
                raise ValueError(f"Zenoh rejects setting {path!r} = {value!r}: {exc}") from None
        return settings

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, endpoints: list[str]) -> list[str]:
        for e in endpoints:
            proto, sep, rest = e.partition("/")
            if not sep or proto not in {"tcp", "udp", "tls", "quic", "unixsock-stream", "ws"} or not rest:
                raise ValueError(f"endpoint {e!r} is not a Zenoh locator like 'tcp/127.0.0.1:7447'")
        return endpoints

    @field_validator("rates_hz")
    @classmethod
    def _published(cls, rates: dict[str, float]) -> dict[str, float]:
        unknown = sorted(set(rates) - set(PUBLISHED_KEYS))
        if unknown:
            raise ValueError(f"unknown keys {unknown}; expected some of {list(PUBLISHED_KEYS)}")
        return rates


def _as_json(block: dict[str, Any]) -> dict[str, Any]:
    """A driver block as the child processes will see it (they get the config as JSON): YAML
    integer keys become strings here already, so a reload of the same file compares equal."""
    try:
        return json.loads(json.dumps(block))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"driver block must hold only plain values: {exc}") from None


DriverBlock = Annotated[dict[str, Any], AfterValidator(_as_json)]


class ExtrinsicsConfig(StrictModel):
    """How a visual source's sensor is tied to the manipulator (docs/architecture.md frames).

    ``T_base_world`` maps the sensor's world frame (``vo`` or ``mocap``) into ``base``;
    ``T_tcp_sensor`` is the sensor mount (``cam`` or ``rb``) on the TCP.  Either inline or
    from a calibration YAML (``file``, relative to the config file) written by calibration.
    """

    file: str | None = None
    T_base_world: PoseConfig = PoseConfig()
    T_tcp_sensor: PoseConfig = PoseConfig()
    epsilon_calib: FiniteFloat = Field(default=0.01, ge=0)


class SourceConfig(StrictModel):
    driver: DriverBlock
    timeout_ms: float = Field(default=100.0, gt=0)
    max_deviation_m: float = Field(default=0.5, gt=0)
    max_quality: float | None = Field(default=None, gt=0)
    # Hysteresis against a flickering source (docs/methods.md §2): a source that drops out
    # (stale, invalid, quality) stays in for at most hold_ms, its last pose carried along
    # by the encoders' motion since; one that was lost must then be available for
    # recover_ms without a break before it counts again.  0 turns either off.
    hold_ms: float = Field(default=250.0, ge=0, le=2000)
    recover_ms: float = Field(default=200.0, ge=0, le=10000)
    extrinsics: ExtrinsicsConfig = ExtrinsicsConfig()


class EncodersConfig(StrictModel):
    driver: DriverBlock
    timeout_ms: float = Field(default=50.0, gt=0)


class ValvesConfig(StrictModel):
    driver: DriverBlock
    rate_hz: float = Field(default=100.0, gt=0, le=1000)
    command_timeout_ms: float = Field(default=50.0, gt=0)


class ControllerConfig(StrictModel):
    kp: FiniteFloat = Field(default=2.0, gt=0)
    max_command: FiniteFloat = Field(default=0.6, gt=0, le=1.0)
    # one number, or one per joint (valves differ in their dead zone)
    deadband_compensation: FiniteFloat | list[FiniteFloat] = 0.05
    goto_tolerance: FiniteFloat = Field(default=0.002, gt=0)
    # "p": step to the target under P-control; "pt1": a trajectory within max_speed/max_accel,
    # tracked by P-III eq. 21 (P + first-order lag, feed-forward, rate limit); docs/methods.md §7.2
    law: Literal["p", "pt1"] = "p"
    time_constant_s: FiniteFloat = Field(default=0.02, ge=0, le=5.0)
    feedforward: FiniteFloat | list[FiniteFloat] = 0.0
    rate_limit_per_s: FiniteFloat = Field(default=10.0, gt=0)
    max_speed: FiniteFloat | list[FiniteFloat] = 0.2
    max_accel: FiniteFloat | list[FiniteFloat] = 0.3
    # "commanded but not moving" (a frozen encoder whose PDOs go on, a blocked joint): HALT
    stall_min_command: FiniteFloat = Field(default=0.3, gt=0, le=1.0)
    stall_timeout_ms: FiniteFloat | None = Field(default=500.0, gt=0, le=60000)
    stall_min_motion: FiniteFloat = Field(default=0.002, gt=0)

    @field_validator("deadband_compensation")
    @classmethod
    def _fraction(cls, v: float | list[float]) -> float | list[float]:
        values = v if isinstance(v, list) else [v]
        if not values or any(not 0 <= x < 1.0 for x in values):
            raise ValueError("must be a valve fraction in [0, 1), or a per-joint list of them")
        return v

    @field_validator("feedforward", "max_speed", "max_accel")
    @classmethod
    def _non_negative(cls, v: float | list[float], info: Any) -> float | list[float]:
        values = v if isinstance(v, list) else [v]
        if (
            not values
            or any(x < 0 for x in values)
            or (info.field_name != "feedforward" and any(x <= 0 for x in values))
        ):
            raise ValueError("must be a number or a per-joint list, every value > 0 (feedforward >= 0)")
        return v


class PrefilterConfig(StrictModel):
    """Geometric moving average on a source's samples before fusion (P-II eq. 5, P-IV eq. 12)."""

    alpha: FiniteFloat = Field(gt=0, le=1.0)
    position: bool = False
    orientation: bool = True


class GateConfig(StrictModel):
    """χ² gate on each source's innovation (``so3`` mode only)."""

    enabled: bool = True
    probability: FiniteFloat = Field(default=0.99999, gt=0.5, lt=1.0)
    max_consecutive: int = Field(default=5, ge=1)
    floor_m: FiniteFloat = Field(default=0.001, ge=0)
    floor_deg: FiniteFloat = Field(default=0.1, ge=0)


class FusionConfig(StrictModel):
    """Redundant TCP fusion (P-IV); defaults are the paper's Table 1 (Ts is the loop period)."""

    orientation: Literal["so3", "paper"] = "so3"
    N_min: int = Field(default=200, ge=2)
    N_max: int = Field(default=4000, ge=2, le=100_000)
    k_N: FiniteFloat = Field(default=30e4, ge=0)
    k_epsilon: FiniteFloat = Field(default=1.0, ge=0)
    t1: FiniteFloat = 0.0
    t2: FiniteFloat = 0.5
    smoothing: bool = True
    epsilon_calib_orientation_deg: FiniteFloat = Field(default=2.0, ge=0)
    prefilter: dict[SourceName, PrefilterConfig] = {}
    gate: GateConfig = GateConfig()
    noise_min_samples: int = Field(default=30, ge=5)

    @model_validator(mode="after")
    def _ranges(self) -> FusionConfig:
        if self.N_min > self.N_max:
            raise ValueError(f"N_min ({self.N_min}) must not exceed N_max ({self.N_max})")
        if self.t2 <= self.t1:
            raise ValueError(f"t2 ({self.t2} s) must be after t1 ({self.t1} s)")
        return self


class PipelineConfig(StrictModel):
    preferred_source: Literal["marker", "slam"] = "marker"
    controller: ControllerConfig = ControllerConfig()
    fusion: FusionConfig = FusionConfig()


class SimConfig(StrictModel):
    """The embedded simulation: the plant and its devices, started by ``run``."""

    embedded: bool = True
    # null (the default): the simulator is an ordinary process.  It stands for other
    # machines; at a real-time priority its ~half a core (the plant at 500 Hz, the CAN,
    # Modbus and NatNet devices) came before every ordinary process of the host, and on a
    # 2-core machine a second gateway's start took longer than its grace.  A priority
    # (below io's) keeps the host's load from delaying the simulated devices' frames: the
    # fault scenario asks for one, its bounds are the gateway's, not the host's.
    sched_fifo_priority: int | None = Field(default=None, ge=1, le=99)
    # Without a real-time priority, a larger share of the CPU than an ordinary process's
    # (CFS weight 3x at -5): the rendered camera's VO next to it no longer delays its
    # encoder frames past their timeout, yet nothing waits for it.  null: inherit.
    nice: int | None = Field(default=-5, ge=-20, le=19)
    # The simulated CAN bus runs in a process of its own (gateway/runtime/sim_can_process.py)
    # at this niceness: encoders are hardware that never waits for a CPU, and at -5 that
    # process still waited 30-35 ms for one now and then on a busy 2-core machine -- past
    # the encoders' 30 ms PDO timeout.  It needs a fifth of a core, so it takes little from
    # the others.  null: the simulation's `nice`.
    can_nice: int | None = Field(default=-10, ge=-20, le=19)
    shm_name: str = Field(default="hdlr-sim", pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    rate_hz: float = Field(default=500.0, gt=0, le=2000)
    truth_rate_hz: float = Field(default=50.0, gt=0, le=1000)
    seed: int = 0
    plant: dict[str, Any] = {}
    T_base_vo: PoseConfig = PoseConfig()
    T_base_mocap: PoseConfig = PoseConfig()
    # The simulated OptiTrack Motive (sim_drivers/natnet_server.py), started when the
    # marker source's driver is `natnet`; that driver's address and ports must match it.
    natnet: NatNetServerConfig = NatNetServerConfig()
    # The simulated CAN bus and CiA 406 encoder nodes, started when the encoders' driver is
    # `canopen_encoders` (sim_drivers/can_devices.py); the driver's bus host/port match it.
    can: SimCanConfig | None = None
    # The simulated Modbus valve controller, started when the valves' driver is
    # `modbus_valves`; its register map is the driver's own block.
    valve_controller: ModbusValveDeviceConfig = ModbusValveDeviceConfig()


class CalibrationConfig(StrictModel):
    """Live calibration over Zenoh (``cmd/calibration/*``, docs/methods.md §6)."""

    # Where ``cmd/calibration/apply`` writes the extrinsics YAML (the systemd unit's
    # StateDirectory: the only writable place under ProtectSystem=strict).
    output_dir: str = "/var/lib/hdlr-gateway/calibration"
    max_duration_s: FiniteFloat = Field(default=300.0, gt=0, le=3600)  # a recording stops by itself
    robot_rate_hz: FiniteFloat = Field(default=100.0, gt=0, le=1000)  # kinematic TCP subsampling
    min_poses: int = Field(default=50, ge=10)  # per trajectory, for stop
    method: Literal["robust", "hmm", "cpd", "lsq", "icp"] = "robust"  # stop's default method


class CommandsConfig(StrictModel):
    """Limits on the ``cmd/`` queryables (restart-only: a reload cannot widen them)."""

    # cmd/config/reload reads only from the running config's own directory and these
    # (symbolic links resolved first), regular files only, at most max_config_bytes.
    reload_dirs: list[str] = []
    max_config_bytes: int = Field(default=256 * 1024, ge=1024, le=16 * 1024 * 1024)
    rate_per_s: FiniteFloat = Field(default=20.0, gt=0, le=1000)  # per command (abort: unlimited)
    burst: int = Field(default=20, ge=1, le=1000)


class RecordingConfig(StrictModel):
    """MCAP recording in the io process (gateway/recording; README "Recording")."""

    enabled: bool = False  # record from start-up; cmd/recording/start|stop at any time
    directory: str = "/var/lib/hdlr-gateway/recordings"  # cmd/recording/start paths must lie inside
    rotate_mb: FiniteFloat = Field(default=1024.0, gt=0)  # a new file after this many MB ...
    rotate_s: FiniteFloat = Field(default=3600.0, gt=0)  # ... or this many seconds
    # shell patterns of the topics to record (without the leading slash): "*" is every channel;
    # replay needs telemetry, inputs/* and config
    channels: list[str] = Field(default_factory=lambda: ["*"], min_length=1)
    compression: Literal["zstd", "lz4"] = "zstd"
    chunk_kb: int = Field(default=1024, ge=16, le=65536)  # a chunk is finished at this size ...
    flush_s: FiniteFloat = Field(default=1.0, gt=0, le=60)  # ... or after this long: what a crash can lose
    fsync: bool = False  # fsync each finished chunk (survives a power loss too)
    truth: bool = True  # in simulation, also record sim/truth/** (for `report --reference truth`)


class OoiConfig(StrictModel):
    """An object of interest: a board of markers; the OOI is their middle (P-V's board of three)."""

    marker_ids: list[Annotated[int, Field(ge=0)]] = Field(min_length=1, max_length=8)
    description: str = ""

    @field_validator("marker_ids")
    @classmethod
    def _unique(cls, ids: list[int]) -> list[int]:
        if len(set(ids)) != len(ids):
            raise ValueError(f"marker ids repeat: {ids}")
        return ids


class PositioningConfig(StrictModel):
    """Vision-aided positioning (``cmd/positioning/goto`` with an ``ooi``; docs/methods.md §7)."""

    oois: dict[Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")], OoiConfig] = {}
    tool_point_tcp: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 0.0)  # the tool tip in tcp [m]
    tool_tip_in_marker: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 0.0)  # the tip in the tool marker
    look_frames: int = Field(default=10, ge=1, le=200)
    settle_s: FiniteFloat = Field(default=0.8, gt=0, le=30)
    still_s: FiniteFloat = Field(default=0.5, ge=0, le=30)
    still_band: FiniteFloat = Field(default=0.0008, gt=0)
    arrive_tolerance: FiniteFloat = Field(default=0.004, gt=0)
    move_timeout_s: FiniteFloat = Field(default=60.0, gt=0)
    target_timeout_s: FiniteFloat = Field(default=2.0, gt=0, le=60)
    timeout_s: FiniteFloat = Field(default=600.0, gt=0)
    calibration_amplitude_m: FiniteFloat = Field(default=0.08, gt=0, le=1.0)
    limit_margin: FiniteFloat = Field(default=0.01, ge=0)


class GatewayConfig(StrictModel):
    machine: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    boom: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    loop: LoopConfig = LoopConfig()
    processes: ProcessesConfig = ProcessesConfig()
    zenoh: ZenohConfig = ZenohConfig()
    kinematics: KinematicsConfig
    encoders: EncodersConfig
    sources: dict[SourceName, SourceConfig]
    valves: ValvesConfig
    pipeline: PipelineConfig = PipelineConfig()
    sim: SimConfig | None = None
    calibration: CalibrationConfig = CalibrationConfig()
    commands: CommandsConfig = CommandsConfig()
    recording: RecordingConfig = RecordingConfig()
    positioning: PositioningConfig = PositioningConfig()
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @property
    def key_root(self) -> str:
        return f"hdlr/{self.machine}/{self.boom}"

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.kinematics.joints)

    def rate_hz(self, key: str) -> float:
        return self.zenoh.rates_hz.get(key, DEFAULT_RATES_HZ[key])

    @field_validator("sources")
    @classmethod
    def _at_least_one(cls, sources: dict) -> dict:
        if not sources:
            raise ValueError("at least one visual source (slam or marker) is required")
        return sources

    def driver_blocks(self) -> dict[str, dict[str, Any]]:
        """Driver name -> its raw config block."""
        blocks = {"encoders": self.encoders.driver, "valves": self.valves.driver}
        for name, src in self.sources.items():
            blocks[name] = src.driver
        return blocks


# -- loading -------------------------------------------------------------------------


def _loc(loc: tuple[Any, ...]) -> str:
    out = ""
    for p in loc:
        if p == "[key]":  # pydantic's marker for "the key itself" of a dict entry
            continue
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def _model_at(model: Any, path: tuple[Any, ...]) -> type[BaseModel] | None:
    """The pydantic model found at ``path`` below ``model``, or None."""

    def unwrap(t: Any) -> Any:
        while True:
            origin = typing.get_origin(t)
            if origin is Annotated:
                t = typing.get_args(t)[0]
            elif origin in (typing.Union, types.UnionType):
                models = [a for a in typing.get_args(t) if isinstance(a, type) and issubclass(a, BaseModel)]
                return models[0] if len(models) == 1 else None
            else:
                return t

    t: Any = model
    for part in path:
        t = unwrap(t)
        origin, args = typing.get_origin(t), typing.get_args(t)
        if isinstance(t, type) and issubclass(t, BaseModel):
            field = t.model_fields.get(part) if isinstance(part, str) else None
            if field is None:
                return None
            t = field.annotation
        elif origin is list and args:
            t = args[0]
        elif origin is tuple and args and isinstance(part, int):
            t = args[0] if args[-1] is Ellipsis else args[min(part, len(args) - 1)]
        elif origin is dict and len(args) == 2:
            t = args[1]
        else:
            return None
    t = unwrap(t)
    return t if isinstance(t, type) and issubclass(t, BaseModel) else None


def _format_pydantic(
    err: ValidationError, prefix: tuple[Any, ...] = (), model: type[BaseModel] | None = None
) -> list[str]:
    """One line per pydantic error: key path, value, expectation.  ``model`` is the model
    validated at ``prefix``, used to list the allowed keys when a key is unknown."""
    problems = []
    for e in err.errors():
        rel = tuple(e["loc"])
        loc = prefix + rel
        value = e.get("input")
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "missing" and rel and isinstance(rel[-1], int):
            problems.append(f"{_loc(loc[:-1])}: too few items, item {rel[-1]} is missing")
        elif e["type"] == "missing":
            problems.append(f"{_loc(loc)}: required key is missing")
        elif e["type"] == "extra_forbidden":
            parent = _model_at(model, rel[:-1]) if model is not None else None
            expected = (
                f"expected one of: {', '.join(parent.model_fields)}"
                if parent is not None
                else "check the spelling against the README"
            )
            problems.append(f"{_loc(loc)}: unknown key (value {shown}); {expected}")
        else:
            problems.append(f"{_loc(loc)} = {shown}: {msg}")
    return problems


def _role_of(where: tuple[Any, ...]) -> tuple[type, str]:
    """The driver base class the block at ``where`` must resolve to, and its role in words."""
    from drivers.base import JointSource, PoseSource, ValveSink

    if where[0] == "encoders":
        return JointSource, "a joint source (JointSource)"
    if where[0] == "valves":
        return ValveSink, "a valve sink (ValveSink)"
    return PoseSource, "a pose source (PoseSource)"


def _role_problem(where: tuple[Any, ...], type_name: str, cls: type) -> str | None:
    """Why driver class ``cls`` cannot serve the block at ``where`` (an encoder driver as the
    valves, say), naming the types that can; None when it can."""
    from drivers.registry import DRIVERS, UnknownDriverError

    base, role = _role_of(where)
    if issubclass(cls, base):
        return None
    fitting = []
    for name in DRIVERS.names():
        try:
            if issubclass(DRIVERS.load(name), base):
                fitting.append(name)
        except (UnknownDriverError, ImportError):
            continue
    return (
        f"{_loc(where + ('type',))} = {type_name!r}: {cls.__name__} is not {role}, which {_loc(where)} needs; "
        f"types that are: {', '.join(fitting) or '(none installed)'}"
    )


def validate_driver_block(where: tuple[Any, ...], block: Any) -> tuple[DriverConfig | None, list[str]]:
    from drivers.registry import UnknownDriverError, available_types, driver_class

    if not isinstance(block, dict) or "type" not in block:
        return None, [f"{_loc(where)}: a driver block needs a 'type' key naming the driver"]
    if not isinstance(block["type"], str):
        return None, [
            f"{_loc(where + ('type',))} = {block['type']!r}: expected a driver type name; "
            f"known types: {', '.join(available_types())}"
        ]
    try:
        cls = driver_class(block["type"])
    except UnknownDriverError as exc:
        return None, [f"{_loc(where + ('type',))} = {block['type']!r}: {exc}"]
    role_problem = _role_problem(where, block["type"], cls)
    if role_problem is not None:
        return None, [role_problem]
    try:
        return cls.Config.model_validate(block), []
    except ValidationError as exc:
        return None, _format_pydantic(exc, where, cls.Config)


def _raw_driver_blocks(data: dict[str, Any]) -> list[tuple[tuple[str, ...], Any]]:
    """(key path, block) of every driver mapping in the unvalidated YAML data (a driver
    block that is not a mapping is reported by the schema)."""
    found: list[tuple[tuple[str, ...], Any]] = []
    for section in ("encoders", "valves"):
        if isinstance(data.get(section), dict) and isinstance(data[section].get("driver"), dict):
            found.append(((section, "driver"), data[section]["driver"]))
    sources = data.get("sources")
    if isinstance(sources, dict):
        for name, src in sources.items():
            if isinstance(src, dict) and isinstance(src.get("driver"), dict):
                found.append((("sources", str(name), "driver"), src["driver"]))
    return found


def parse_config(data: Any, path: str = "<config>") -> GatewayConfig:
    if data is None:
        raise ConfigError(
            path,
            [
                "(top level): the file is empty; expected a mapping of keys "
                "(machine, boom, kinematics, encoders, sources, valves, ...)"
            ],
        )
    if not isinstance(data, dict):
        raise ConfigError(path, [f"(top level) = {type(data).__name__}: expected a mapping of keys"])
    # Driver blocks are checked by their driver's own model, also when the schema fails,
    # so that every problem of the file is reported at once.
    problems: list[str] = []
    for where, block in _raw_driver_blocks(data):
        problems += validate_driver_block(where, block)[1]
    try:
        cfg = GatewayConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(path, _format_pydantic(exc, (), GatewayConfig) + problems) from None
    try:
        cfg.kinematics.chain()
    except ValueError as exc:
        problems.append(f"kinematics: {exc}")
    if cfg.sim is not None and cfg.sim.embedded and cfg.sim.plant:
        from sim_drivers.plant import plant_params_from_dict

        try:
            plant_params_from_dict(cfg.sim.plant, cfg.kinematics.chain())
        except ValueError as exc:
            problems.append(f"sim.plant: {exc}")
    problems += cross_checks(cfg)
    if problems:
        raise ConfigError(path, problems)
    return cfg


def _endpoint_port(endpoint: str) -> tuple[str, int] | None:
    """(protocol, port) of a Zenoh endpoint such as ``tcp/127.0.0.1:7447``."""
    proto, _, rest = endpoint.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host_port = rest.rsplit(":", 1)
    if len(host_port) != 2 or not host_port[1].isdigit():
        return None
    return ("udp" if proto == "udp" else "tcp"), int(host_port[1])


def cross_checks(cfg: GatewayConfig) -> list[str]:
    """What each block's schema cannot see: a config that validates block by block and
    then HALTs forever at run time (issue 17).  Joint names of encoder nodes and valve
    channels, one valve channel per joint, ports that collide, and drivers pointed at
    other ports than the embedded simulator serves."""
    problems: list[str] = []
    names = cfg.joint_names
    enc, _ = validate_driver_block(("encoders", "driver"), cfg.encoders.driver)
    nodes = getattr(enc, "nodes", None)
    if nodes is not None:
        seen = [n.joint for n in nodes]
        for i, joint in enumerate(seen):
            if joint not in names:
                problems.append(
                    f"encoders.driver.nodes[{i}].joint = {joint!r}: no such joint; the joints are {', '.join(names)}"
                )
        missing = [n for n in names if n not in seen]
        if missing:
            problems.append(f"encoders.driver.nodes: no encoder node for joint(s) {', '.join(missing)}")
    valves, _ = validate_driver_block(("valves", "driver"), cfg.valves.driver)
    channels = getattr(valves, "channels", None)
    if channels is not None:
        if len(channels) != len(names):
            problems.append(
                f"valves.driver.channels: {len(channels)} channel(s) for {len(names)} joints "
                f"({', '.join(names)}); list one channel per joint, in joint order"
            )
        for i, ch in enumerate(channels):
            joint = getattr(ch, "joint", None)
            if joint is None:
                continue
            if joint not in names:
                problems.append(
                    f"valves.driver.channels[{i}].joint = {joint!r}: no such joint; the joints are {', '.join(names)}"
                )
            elif i < len(names) and joint != names[i]:
                problems.append(
                    f"valves.driver.channels[{i}].joint = {joint!r}, but joint {i} is {names[i]!r}; "
                    "channels follow the joint order of kinematics.joints"
                )
    # Ports this host listens on (the Zenoh listeners and, with the embedded simulation,
    # the simulated devices): two on one port means one of them cannot start.
    listeners: dict[tuple[str, int], list[str]] = {}
    for i, ep in enumerate(cfg.zenoh.listen):
        pp = _endpoint_port(ep)
        if pp is not None and pp[1] != 0:
            listeners.setdefault(pp, []).append(f"zenoh.listen[{i}]")
    sim = cfg.sim if cfg.sim is not None and cfg.sim.embedded else None
    marker, _ = (
        validate_driver_block(("sources", "marker", "driver"), cfg.sources["marker"].driver)
        if "marker" in cfg.sources
        else (None, [])
    )
    if sim is not None:
        if getattr(marker, "type", None) == "natnet":
            listeners.setdefault(("udp", sim.natnet.command_port), []).append("sim.natnet.command_port")
            listeners.setdefault(("udp", sim.natnet.data_port), []).append("sim.natnet.data_port")
            for key in ("command_port", "data_port"):
                mine, theirs = getattr(marker, key), getattr(sim.natnet, key)
                if mine != theirs:
                    problems.append(
                        f"sources.marker.driver.{key} = {mine}, but the embedded simulator's "
                        f"sim.natnet.{key} is {theirs}: the driver would talk to nobody"
                    )
        if getattr(enc, "type", None) == "canopen_encoders" and sim.can is not None:
            enc_any: Any = enc  # a CanopenEncodersConfig (by its type)
            enc_bus = enc_any.bus
            listeners.setdefault(("tcp", sim.can.port), []).append("sim.can.port")
            port = enc_bus.port if enc_bus.port is not None else 29536
            if enc_bus.interface == "socketcand" and port != sim.can.port:
                problems.append(
                    f"encoders.driver.bus.port = {port}, but the embedded simulator's CAN hub "
                    f"listens on sim.can.port = {sim.can.port}"
                )
        if getattr(valves, "type", None) == "modbus_valves":
            valves_any: Any = valves  # a ModbusValvesConfig (by its type)
            listeners.setdefault(("tcp", valves_any.port), []).append("valves.driver.port (the simulated controller)")
    for (proto, port), who in sorted(listeners.items()):
        if len(who) > 1:
            problems.append(f"{proto} port {port} is used by {' and '.join(who)}: only one of them can listen on it")
    return problems


class _UniqueKeyLoader(yaml.SafeLoader):
    """A YAML loader that refuses a key given twice in one mapping (the last would silently win)."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> Any:
    loader.flatten_mapping(node)
    seen: dict[Any, Any] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
        try:
            first = seen.get(key)
        except TypeError:
            continue  # an unhashable key: the constructor reports it
        if key in seen:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                f"duplicate key {key!r} (first at line {first.line + 1 if first else '?'}): "
                "the last one would silently win",
                key_node.start_mark,
            )
        seen[key] = key_node.start_mark
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)


def load_yaml(text: str) -> Any:
    """``yaml.safe_load`` that refuses duplicate keys."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 -- a SafeLoader subclass


def _load_extrinsics_files(cfg: GatewayConfig, base_dir: Path, path: str) -> None:
    problems: list[str] = []
    for name, src in cfg.sources.items():
        ext = src.extrinsics
        if ext.file is None:
            continue
        file = (base_dir / ext.file) if not Path(ext.file).is_absolute() else Path(ext.file)
        where = f"sources.{name}.extrinsics.file"
        try:
            doc = load_yaml(file.read_text())
        except OSError as exc:
            problems.append(f"{where} = {ext.file!r}: cannot read {file}: {exc.strerror}")
            continue
        except UnicodeDecodeError as exc:
            problems.append(f"{where} = {ext.file!r}: {file} is not UTF-8 text: {exc.reason}")
            continue
        except yaml.YAMLError as exc:
            problems.append(f"{where} = {ext.file!r}: {file} is not valid YAML: {exc}")
            continue
        try:
            fields = {"epsilon_calib": ext.epsilon_calib} | extrinsics_from_calibration(doc) | {"file": ext.file}
            src.extrinsics = ExtrinsicsConfig.model_validate(fields)
        except (ValidationError, ValueError, TypeError) as exc:
            msg = "; ".join(_format_pydantic(exc)) if isinstance(exc, ValidationError) else str(exc)
            problems.append(f"{where} = {ext.file!r}: {file}: {msg}")
    if problems:
        raise ConfigError(path, problems)


def extrinsics_from_calibration(doc: Any) -> dict[str, Any]:
    """Read the calibration YAML (4x4 ``T_tcp_sensor``, ``T_base_world``, ``epsilon_calib``)."""
    from core.se3 import check_rigid_transform, pose_from_transform

    if not isinstance(doc, dict):
        raise ValueError("expected a mapping with T_tcp_sensor and T_base_world")
    out: dict[str, Any] = {}
    for key in ("T_tcp_sensor", "T_base_world"):
        if key not in doc:
            raise ValueError(f"missing key {key!r}")
        try:
            T = np.asarray(doc[key], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{key} must be a finite 4x4 matrix of numbers, got {doc[key]!r}"[:200]) from None
        T = check_rigid_transform(T, key)
        p, q = pose_from_transform(T)
        out[key] = {"position": p.tolist(), "quaternion": q.tolist()}
    if "epsilon_calib" in doc:
        out["epsilon_calib"] = float(doc["epsilon_calib"])
    return out


def load_config(path: str | Path) -> GatewayConfig:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(str(path), [f"cannot read the file: {exc.strerror}"]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), [f"not UTF-8 text: {exc.reason} at byte {exc.start}"]) from None
    return load_config_text(text, path)


def load_config_text(text: str, path: str | Path) -> GatewayConfig:
    """A config from its text; ``path`` names it and anchors relative extrinsics files."""
    path = Path(path)
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError(str(path), [f"not valid YAML: {exc}"]) from None
    cfg = parse_config(data, str(path))
    _load_extrinsics_files(cfg, path.parent, str(path))
    return cfg


def default_config_path() -> Path:
    return Path(str(importlib.resources.files("gateway.config_files") / "default.yaml"))


def bundled_config_path(name: str) -> Path:
    return Path(str(importlib.resources.files("gateway.config_files") / name))
