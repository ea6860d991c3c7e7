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


Handler = Callable[[Any], dict[str, Any]]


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


def _field_errors(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "payload"
        if err["type"] == "extra_forbidden":
            parts.append(f"{where}: unknown key")
        else:
            parts.append(f"{where}: {err['msg']}")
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


class CommandTable:
    """The commands a gateway answers, by name (``status``, ``positioning/goto``, ...)."""

    def __init__(self) -> None:
        self.commands: dict[str, Command] = {}

    def add(self, name: str, payload: type[Payload], handler: Handler, summary: str) -> None:
        if name in self.commands:
            raise ValueError(f"command {name!r} declared twice")
        self.commands[name] = Command(name, payload, handler, summary)

    def handle(self, name: str, raw: bytes | str | None) -> dict[str, Any]:
        """The handler's answer for ``raw``; ``CommandError`` when refused."""
        command = self.commands.get(name)
        if command is None:
            raise CommandError(f"unknown command {name!r} (known: {', '.join(sorted(self.commands))})")
        payload = parse_payload(command.payload, raw)
        answer = command.handler(payload)
        return _finite(answer)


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
