"""The driver contract (docs/architecture.md "Drivers"; the shape of ros2_control and python-can).

A driver is one class in one module, chosen by the ``type:`` string of its config block.
It has a lifecycle (``start`` / ``stop``), reports ``health()``, and meets the real-time
loop only through mailboxes that the gateway hands it: a *source* gets a sample writer, a
*sink* gets a command reader.  Drivers never own the clock or the loop, and no exception
leaves a driver: faults become health states the pipeline acts on.
"""

from __future__ import annotations

import abc
import asyncio
import enum
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

from pydantic import BaseModel, ConfigDict


class HealthState(enum.IntEnum):
    """Ordered by severity, so the worst of several states is ``max``."""

    OK = 0
    STARTING = 1
    DEGRADED = 2
    FAULT = 3
    STOPPED = 4


@dataclass
class Health:
    state: HealthState
    detail: str = ""
    last_sample_ns: int | None = None
    errors: int = 0
    counters: dict[str, int] = field(default_factory=dict)

    def age_ms(self, now_ns: int) -> float | None:
        if self.last_sample_ns is None:
            return None
        return (now_ns - self.last_sample_ns) / 1e6


class StrictModel(BaseModel):
    """Base of every config model of the project: an unknown key is an error, never ignored
    (a misspelt key would otherwise silently keep its default)."""

    model_config = ConfigDict(extra="forbid")


class DriverConfig(StrictModel):
    """Base of every driver's own config model."""

    type: str


class SampleWriter(Protocol):
    """What a source writes into: a latest-value mailbox slot."""

    def write(self, t_ns: int, valid: bool, **fields: Any) -> None: ...


class CommandReader(Protocol):
    """What a sink reads from: the core's latest valve command."""

    def read(self) -> Any: ...


class SimulationLink(Protocol):
    """What the simulated drivers read and write in the simulation (the gateway's
    ``SimLink`` over the simulator's shared memory; duck-typed, so drivers import nothing
    from ``gateway``)."""

    def truth(self) -> Any: ...  # the plant's latest truth record, or None before the first
    def faults(self) -> Any: ...  # the sim/fault flags in force
    def write_valves(self, t_ns: int, valves: Any, enabled: bool) -> None: ...


@dataclass
class DriverContext:
    """Everything the gateway hands a driver; drivers import nothing from ``gateway``.

    Every field a driver may need is named here; a driver that needs one the gateway did
    not wire fails at construction, by name, rather than running on a default."""

    name: str
    #: Sources: the mailbox writer of their samples.
    output: SampleWriter | None = None
    #: Sinks: the reader of the core's latest command.
    commands: CommandReader | None = None
    clock_ns: Callable[[], int] = time.monotonic_ns
    logger: logging.Logger = field(default_factory=lambda: logging.getLogger("hdlr.driver"))
    #: Joint names of the boom, in chain order (encoder and valve channels map onto them).
    joint_names: tuple[str, ...] = ()
    #: Per joint, in chain order: True where the joint variable is a length (m), not an angle.
    prismatic: tuple[bool, ...] = ()
    #: Valve sinks: a core command older than this drives zero (``valves.command_timeout_ms``).
    command_timeout_ms: float | None = None
    #: Valve sinks: True once the supervisor has seen the core process die.
    core_lost: Callable[[], bool] | None = None
    #: Simulated drivers: the running simulation.
    sim: SimulationLink | None = None
    #: The eye-in-hand camera: the writer of the ``target`` mailbox, ``target(message, count)``.
    target: Callable[[dict[str, Any], int], None] | None = None
    #: The eye-in-hand camera: where the encoders and extrinsics put the camera in the vo
    #: frame at a time (``T_vo_cam``), or None without a fresh prediction.
    predict_camera_pose: Callable[[int], Any] | None = None

    def require(self, *names: str) -> None:
        """ValueError naming every one of ``names`` the gateway left unset."""
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            raise ValueError(f"driver {self.name!r}: the gateway did not wire {', '.join(missing)}")


@dataclass
class Backoff:
    """Exponential backoff between reconnection (or reconfiguration) attempts.

    ``failed()`` doubles the delay, from ``min_s`` up to ``max_s``, and returns it;
    ``succeeded()`` starts again from ``min_s``; ``current_s`` is 0 until the first failure.
    """

    min_s: float
    max_s: float
    current_s: float = 0.0

    def failed(self) -> float:
        self.current_s = min(max(self.current_s * 2.0, self.min_s), self.max_s)
        return self.current_s

    def give_up_for_long(self) -> float:
        """A failure that retrying soon cannot mend (a wrong device): wait the longest."""
        self.current_s = self.max_s
        return self.current_s

    def succeeded(self) -> None:
        self.current_s = 0.0


async def cancel_and_wait(task: asyncio.Task | None) -> None:
    """Cancel a driver's task and wait until it has ended; nothing it raises escapes."""
    if task is None:
        return
    task.cancel()
    try:
        await task
    except (asyncio.CancelledError, Exception):
        pass


class Driver(abc.ABC):
    """One device.  Subclasses derive from :class:`JointSource`, :class:`PoseSource` or
    :class:`ValveSink` (the role the config loader checks) and set ``Config``.

    Lifecycle contract:

    * ``start()`` opens, configures and activates the device, and raises a clear error if
      the device is wrong or absent.  When it raises it must leave nothing running (no task,
      thread, socket or child process of its own); the driver host then calls ``stop()``
      all the same and retries ``start()`` later with backoff.
    * ``stop()`` puts outputs in their safe state first, then releases the device.  It must
      be safe to call at any time: before ``start()``, after a failed ``start()``, twice.
    * ``health()`` reports; it never changes what it reports.  No exception leaves a driver
      at run time: a fault becomes a health state.
    """

    role: ClassVar[str] = "source"  # "source" (writes ctx.output) or "sink" (reads ctx.commands)
    Config: ClassVar[type[DriverConfig]] = DriverConfig

    def __init__(self, config: DriverConfig, ctx: DriverContext) -> None:
        self.config = config
        self.ctx = ctx
        self._health = Health(HealthState.STARTING, "not started")

    @property
    def name(self) -> str:
        return self.ctx.name

    @abc.abstractmethod
    async def start(self) -> None:
        """Open, configure, activate (see the class's lifecycle contract)."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Outputs to their safe state first, then release the device (idempotent)."""

    def health(self) -> Health:
        return self._health

    def set_health(self, state: HealthState, detail: str = "", **kw: Any) -> None:
        self._health.state = state
        self._health.detail = detail
        for key, value in kw.items():
            setattr(self._health, key, value)


class JointSource(Driver):
    """A source of joint readings (``encoders.driver``): writes ``positions``, ``velocities``
    and per-joint ``valid`` into the joints mailbox."""


class PoseSource(Driver):
    """A source of a visual sensor's pose (``sources.<name>.driver``): writes
    ``T_world_sensor`` as ``position``/``quaternion`` with ``quality`` and ``latency_ns``."""


class ValveSink(Driver):
    """A sink that drives valves from the core's command mailbox (``valves.driver``).

    The io process relies on three things of every valve sink:

    * ``output_path_ok`` -- the device takes our writes (connection up, writes accepted);
      False is a HALT reason for the pipeline;
    * ``outputs_safe`` -- the device's outputs are known to be zero and disabled;
    * ``async safe_state()`` -- zero and disable now (core lost, shutdown), before anything
      else.  ``stop()`` must also leave the outputs safe.

    And it must write zero, disabled outputs whenever the command is older than
    ``ctx.command_timeout_ms``, not enabled, or ``ctx.core_lost()`` is true -- "on any doubt
    the outputs go to zero".  Both must be wired: a sink is not built without them.
    """

    role: ClassVar[str] = "sink"

    def __init__(self, config: DriverConfig, ctx: DriverContext) -> None:
        super().__init__(config, ctx)
        ctx.require("commands", "command_timeout_ms", "core_lost")
        self.output_path_ok = False
        self.outputs_safe = True

    def command_timeout_ns(self) -> int:
        assert self.ctx.command_timeout_ms is not None  # required in __init__
        return int(self.ctx.command_timeout_ms * 1e6)

    def must_be_safe(self, command: Any, now_ns: int) -> str | None:
        """Why the outputs must be zero now (None: drive the command)."""
        if not (0 <= now_ns - int(command["t_ns"]) <= self.command_timeout_ns()):
            return "core command stale"
        assert self.ctx.core_lost is not None  # required in __init__
        if self.ctx.core_lost():
            return "core process lost"
        if not bool(command["enabled"]):
            return "disabled"
        return None

    @abc.abstractmethod
    async def safe_state(self) -> None:
        """Zero and disable the outputs now."""
