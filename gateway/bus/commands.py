"""The gateway's commands: ``<root>/cmd/<name>`` queryables (docs/architecture.md "The Zenoh
contract").

Each command is a name, a pydantic payload schema and a handler. The schema is the only
way in: a payload is parsed here, bounded in size and depth, and validated strictly
(unknown keys refused, ``"0.1"`` is not a number, ``"false"`` not a boolean, NaN and
infinities refused) before any handler sees it, so a handler works on typed values and
a refusal names the field that was wrong. The session layer (``gateway.bus.session``)
only moves bytes; the handlers live with what they command (the io service, the
calibration service) and are gathered into one ``CommandTable`` by the io process.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

# A command payload is a few hundred bytes; anything near this is a mistake or an attack,
# refused before it is parsed.
MAX_PAYLOAD_BYTES = 64 * 1024
# JSON nesting deeper than any schema here needs: refused before the parser recurses.
MAX_PAYLOAD_DEPTH = 16
MAX_JOINTS = 32


class CommandError(Exception):
    """A command was refused; the message is sent back to the client."""


class Payload(BaseModel):
    """Base of every command payload: strict, closed and finite."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class NoPayload(Payload):
    """The command takes no arguments (an empty payload or ``{}``)."""


class ReloadPayload(Payload):
    path: str | None = Field(default=None, min_length=1, max_length=4096)


class GotoPayload(Payload):
    """Either ``{"joints": [...]}`` (joint_goto) or ``{"ooi": NAME, ...}`` (vision-aided
    positioning, P-V); the OOI's options are refused with a joint target."""

    joints: list[float] | None = Field(default=None, min_length=1, max_length=MAX_JOINTS)
    ooi: str | None = Field(default=None, min_length=1, max_length=64)
    tolerance_m: float = Field(default=0.003, gt=0, le=0.5)
    max_iterations: int = Field(default=3, ge=1, le=20)
    calibration: Literal["trajectory", "line", "reuse", "none"] = "trajectory"
    standoff_m: float = Field(default=0.05, ge=0, le=2.0)

    @model_validator(mode="after")
    def _one_goal(self) -> GotoPayload:
        if (self.joints is None) == (self.ooi is None):
            raise ValueError('give either "joints" (a joint target) or "ooi" (an object of interest), not both')
        if self.joints is not None:
            extra = sorted(self.model_fields_set & {"tolerance_m", "max_iterations", "calibration", "standoff_m"})
            if extra:
                raise ValueError(f"{', '.join(extra)}: only with an ooi goal, not with joints")
        return self


class ModePayload(Payload):
    controller: Literal["idle", "hold"]


class CalibrationStartPayload(Payload):
    source: Literal["slam", "marker"]
    # a day at most: a recording longer than that is a forgotten one
    max_duration_s: float | None = Field(default=None, gt=0, le=86400)


class CalibrationStopPayload(Payload):
    method: str | None = Field(default=None, max_length=64)
    estimate_delay: bool | None = None

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str | None) -> str | None:
        from core.calibration.dispatch import METHODS

        if method is not None and method not in METHODS:
            raise ValueError(f"must be one of {', '.join(METHODS)}")
        return method


class RecordingStartPayload(Payload):
    # absolute, or relative to recording.directory; must stay inside it and end in .mcap
    path: str | None = Field(default=None, min_length=1, max_length=4096)


Handler = Callable[[Any], dict[str, Any]]
# told of every command handled: (name, payload as parsed JSON or the raw text, ok, reply)
Observer = Callable[[str, Any, bool, dict[str, Any]], None]


@dataclass(frozen=True)
class Command:
    name: str
    payload: type[Payload]
    handler: Handler
    summary: str


def _depth(raw: str) -> int:
    """The bracket nesting depth of a JSON text, counted outside strings."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in raw:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def _constant(name: str) -> float:
    # NaN / Infinity are not JSON, but refusing them here could not say where they were: they
    # are parsed as floats and refused by the schema (allow_inf_nan=False), naming the field
    return float(name)


def _not_json(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def _field_errors(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "payload"
        if err["type"] == "extra_forbidden":
            parts.append(f"{where}: unknown key")
        elif err["type"] == "missing":
            parts.append(f"{where}: {err['msg']}")
        else:
            got = repr(err.get("input"))
            got = got if len(got) <= 60 else got[:57] + "..."
            parts.append(f"{where}: {err['msg']}, got {got}")
    return "; ".join(parts)


def parse_payload(model: type[Payload], raw: bytes | str | None) -> Payload:
    """``raw`` as ``model``, or a ``CommandError`` that says what was wrong with it."""
    if raw is None:
        raw = b""
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise CommandError(f"payload too large: {len(raw)} bytes (at most {MAX_PAYLOAD_BYTES})")
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CommandError(f"payload is not UTF-8: byte {exc.start} is invalid") from None
    if not raw.strip():
        data: Any = {}
    else:
        if _depth(raw) > MAX_PAYLOAD_DEPTH:
            raise CommandError(f"payload nests deeper than {MAX_PAYLOAD_DEPTH} levels")
        try:
            data = json.loads(raw, parse_constant=_constant)
        except (json.JSONDecodeError, ValueError) as exc:
            raise CommandError(f"payload is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CommandError(f"payload must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise CommandError(f"invalid payload: {_field_errors(exc)}") from None


class SimFaultPayload(Payload):
    """``sim/fault``: each flag a JSON boolean (``"false"`` is refused, not read as true)."""

    stop_encoders: bool | None = None
    stop_marker: bool | None = None
    stop_camera: bool | None = None
    invalid_marker: bool | None = None
    invalid_camera: bool | None = None
    reject_valves: bool | None = None
    freeze_encoder: bool | None = None
    encoder_heartbeat_lost: bool | None = None
    can_garbage: bool | None = None
    can_hub_down: bool | None = None
    modbus_gone: bool | None = None
    valve_watchdog: bool | None = None
    malformed_marker: bool | None = None


# Never rate-limited: stopping the machine must always get through.
UNLIMITED = frozenset({"positioning/abort"})


class TokenBucket:
    """``rate_per_s`` commands a second on average, ``burst`` at once."""

    def __init__(self, rate_per_s: float, burst: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate_per_s, float(burst), clock
        self.tokens, self.t = float(burst), clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class CommandTable:
    """The commands a gateway answers, by name (``status``, ``positioning/goto``, ...).

    Commands are answered one at a time (Zenoh may call from several threads): the command
    lock serialises them, and it is never taken by the io loop -- a handler that reads a
    file or spawns a process delays other commands, never the loop.  Each command has its
    own rate limit (``rate_per_s``, ``burst``), except ``positioning/abort``.
    """

    def __init__(
        self,
        rate_per_s: float = 20.0,
        burst: int = 20,
        clock: Callable[[], float] = time.monotonic,
        observer: Observer | None = None,
    ) -> None:
        self.commands: dict[str, Command] = {}
        self.observer = observer
        self.rate_per_s, self.burst, self.clock = rate_per_s, burst, clock
        self._buckets: dict[str, TokenBucket] = {}
        self.lock = threading.Lock()
        self.refused_rate = 0

    def add(self, name: str, payload: type[Payload], handler: Handler, summary: str) -> None:
        if name in self.commands:
            raise ValueError(f"command {name!r} declared twice")
        self.commands[name] = Command(name, payload, handler, summary)
        self._buckets[name] = TokenBucket(self.rate_per_s, self.burst, self.clock)

    def handle(self, name: str, raw: bytes | str | None) -> dict[str, Any]:
        """The handler's answer for ``raw``; ``CommandError`` when refused."""
        try:
            answer = self._handle(name, raw)
        except CommandError as exc:
            self._observe(name, raw, False, {"ok": False, "error": str(exc)})
            raise
        self._observe(name, raw, True, {"ok": True, **answer})
        return answer

    def _handle(self, name: str, raw: bytes | str | None) -> dict[str, Any]:
        command = self.commands.get(name)
        if command is None:
            raise CommandError(f"unknown command {name!r} (known: {', '.join(sorted(self.commands))})")
        if name not in UNLIMITED:
            with self.lock:
                allowed = self._buckets[name].take()
            if not allowed:
                self.refused_rate += 1
                raise CommandError(
                    f"rate limited: at most {self.rate_per_s:g} {name} commands per second (burst {self.burst})"
                )
        payload = parse_payload(command.payload, raw)
        with self.lock:
            answer = command.handler(payload)
        return _finite(answer)

    def _observe(self, name: str, raw: bytes | str | None, ok: bool, reply: dict[str, Any]) -> None:
        if self.observer is None:
            return
        text = raw.decode("utf-8", "replace") if isinstance(raw, bytes) else (raw or "")
        payload: Any = None
        # the payload as the recorder keeps it: parsed only where parse_payload would have
        # (bounded size and depth), else the text itself, cut short
        if text.strip() and len(text) <= MAX_PAYLOAD_BYTES and _depth(text) <= MAX_PAYLOAD_DEPTH:
            try:
                payload = json.loads(text, parse_constant=_not_json)
            except ValueError:  # NaN / Infinity: kept as the text the client sent
                payload = text[:1024]
        elif text.strip():
            payload = text[:1024]
        if isinstance(payload, (int, float, list, bool)):
            payload = text[:1024]
        try:
            self.observer(name, payload, ok, reply)
        except Exception:  # the observer (the recorder) never changes a command's answer
            pass


def _finite(answer: dict[str, Any]) -> dict[str, Any]:
    """NaN has no JSON spelling; an answer carrying one says null instead of breaking clients."""

    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [fix(x) for x in v]
        return v

    return fix(answer)
