"""The ``sim.plant`` YAML section as pydantic models (the schema of ``plant_params_from_dict``).

These models check everything that does not depend on the kinematic chain: key names, types
(numbers are numbers: ``"0.1"`` and ``true`` are refused), bounds, the shape of poses and of
the script.  What needs the chain -- how many joints, their names, their limits, which joints
are revolute, and the defaults that exist only for the 6-joint HIAB033 -- is checked by
:func:`sim_drivers.plant.plant_params_from_dict` right after validation.

Per-joint sections are a list in chain order or a mapping by joint name (``actuators`` also
takes one mapping for every joint); which form was given is chosen by the input's shape, so
an error names one form only.  :func:`describe_errors` turns pydantic's errors into lines
that start with the key path as written in the YAML (``actuators[2].max_speed: ...``; a joint
given by name is shown by its index in the chain).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Any

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    Discriminator,
    Field,
    Strict,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from core.se3 import check_rigid_transform, transform_from_pose
from drivers.base import StrictModel


def _python_number(v: Any) -> Any:
    """numpy scalars as the Python numbers they hold (strict validation refuses them)."""
    return v.item() if isinstance(v, np.generic) else v


# A number, strictly: int or float (numpy scalars too), never a string or a bool.
Real = Annotated[float, BeforeValidator(_python_number), Strict(), Field(allow_inf_nan=False)]
NonNegative = Annotated[Real, Field(ge=0.0)]
Positive = Annotated[Real, Field(gt=0.0)]
PositiveOrInf = Annotated[float, BeforeValidator(_python_number), Strict(), Field(gt=0.0)]  # a period may be inf
JointIndex = Annotated[int, BeforeValidator(_python_number), Strict()]  # its range is checked against the chain


def _exactly(n: int) -> Callable[[list[float]], list[float]]:
    def check(v: list[float]) -> list[float]:
        if len(v) != n:
            raise ValueError(f"expected {n} values, got {len(v)}")
        return v

    return check


Vector3 = Annotated[list[Real], AfterValidator(_exactly(3))]
Vector4 = Annotated[list[Real], AfterValidator(_exactly(4))]

# Tags of the alternative forms of a value: they appear in pydantic's error locations and are
# left out of the key paths that describe_errors() shows.
IN_CHAIN_ORDER = "<in chain order>"
BY_JOINT_NAME = "<by joint name>"
FOR_EVERY_JOINT = "<for every joint>"
POSE, MATRIX = "<pose>", "<matrix>"
NUMBER, ROW = "<number>", "<row>"
_TAGS = frozenset({IN_CHAIN_ORDER, BY_JOINT_NAME, FOR_EVERY_JOINT, POSE, MATRIX, NUMBER, ROW})

_PER_JOINT_FORMS = "a list in chain order or a mapping by joint name"


class PlantModel(StrictModel):
    """A mapping of known keys; the errors for a non-mapping or an unknown key list the keys."""

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, cls):
            return data
        keys = list(cls.model_fields)
        if not isinstance(data, Mapping):
            raise ValueError(f"expected a mapping with keys {keys}, got {type(data).__name__} {data!r}")
        unknown = [k for k in data if k not in cls.model_fields]
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r} (expected some of {keys})")
        return dict(data)


def _per_joint_form(v: Any) -> str | None:
    if isinstance(v, Mapping):
        return BY_JOINT_NAME
    if isinstance(v, (list, tuple)):
        return IN_CHAIN_ORDER
    return None


def _per_joint_error(extra: str = "") -> dict[str, str]:
    return {"custom_error_type": "per_joint", "custom_error_message": f"expected {_PER_JOINT_FORMS}{extra}"}


# --------------------------------------------------------------------------------------
# The sections
# --------------------------------------------------------------------------------------
class DhErrorConfig(PlantModel):
    """Kinematic error of one joint, true - nominal [rad, m]; a missing entry is 0."""

    alpha: Real = 0.0
    a: Real = 0.0
    theta: Real = 0.0
    d: Real = 0.0


# Per joint in chain order or by joint name; a null entry or a joint not named: no error.
DhErrors = Annotated[
    Annotated[list[DhErrorConfig | None], Tag(IN_CHAIN_ORDER)]
    | Annotated[dict[str, DhErrorConfig | None], Tag(BY_JOINT_NAME)],
    Discriminator(_per_joint_form, **_per_joint_error()),
]


class HydraulicJointConfig(PlantModel):
    """One valve-driven joint actuator (see ``sim_drivers.plant.HydraulicJointParams``)."""

    max_speed: Positive
    deadband: Annotated[NonNegative, Field(lt=1.0)] = 0.05
    time_constant_s: Positive = 0.15
    backlash: NonNegative = 0.0
    speed_noise: NonNegative = 0.0


def _actuators_form(v: Any) -> str | None:
    """One mapping for every joint when it is empty or has an actuator key; else per joint."""
    if isinstance(v, HydraulicJointConfig) or (
        isinstance(v, Mapping) and (not v or set(v) & set(HydraulicJointConfig.model_fields))
    ):
        return FOR_EVERY_JOINT
    return _per_joint_form(v)


# Per joint in chain order or by joint name (every joint needs one), or one for every joint.
Actuators = Annotated[
    Annotated[list[HydraulicJointConfig | None], Tag(IN_CHAIN_ORDER)]
    | Annotated[dict[str, HydraulicJointConfig | None], Tag(BY_JOINT_NAME)]
    | Annotated[HydraulicJointConfig, Tag(FOR_EVERY_JOINT)],
    Discriminator(_actuators_form, **_per_joint_error(" or one mapping for every joint")),
]


class BendingConfig(PlantModel):
    """Gravity bending of the booms (see ``sim_drivers.plant.BendingParams``).

    A number not given takes the HIAB033's default on a 6-joint chain and 0 on other chains
    (``plant_params_from_dict`` reads ``model_fields_set``); the joint indices default to the
    lift (1) and tilt (2) joints, and must be revolute joints of the chain.
    """

    compliance_lift: NonNegative = 0.0
    compliance_tilt: NonNegative = 0.0
    boom_mass_kg: NonNegative = 0.0
    payload_kg: NonNegative = 0.0
    lift_joint: JointIndex = 1
    tilt_joint: JointIndex | None = 2

    @field_validator("tilt_joint")
    @classmethod
    def _not_the_lift_joint(cls, tilt: int | None, info: ValidationInfo) -> int | None:
        lift = info.data.get("lift_joint")
        if tilt is not None and tilt == lift:
            raise ValueError(f"same joint as lift_joint ({lift})")
        return tilt


class PoseConfig(PlantModel):
    """A rigid transform: position [m] and unit quaternion [w, x, y, z]."""

    position: Vector3 = [0.0, 0.0, 0.0]
    quaternion: Vector4 = [1.0, 0.0, 0.0, 0.0]

    @field_validator("quaternion")
    @classmethod
    def _unit(cls, q: list[float]) -> list[float]:
        norm = math.sqrt(sum(c * c for c in q))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"expected a unit quaternion [w, x, y, z], norm is {norm:.6f}")
        return q

    def matrix(self) -> np.ndarray:
        return transform_from_pose(np.array(self.position), np.array(self.quaternion))


def _rigid_4x4(rows: list[list[float]]) -> np.ndarray:
    T = np.array(rows, dtype=float) if len({len(r) for r in rows}) <= 1 else np.zeros(0)
    if T.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got {rows!r}")
    return check_rigid_transform(T, "the 4x4 matrix")


def _pose_form(v: Any) -> str | None:
    if isinstance(v, (Mapping, PoseConfig)):
        return POSE
    if isinstance(v, (list, tuple, np.ndarray)):
        return MATRIX
    return None


def _as_transform(v: PoseConfig | np.ndarray) -> np.ndarray:
    return v.matrix() if isinstance(v, PoseConfig) else v


# ``{position, quaternion}`` or a 4x4 rigid matrix; validates to the 4x4 numpy array.
PoseOrMatrix = Annotated[
    Annotated[PoseConfig, Tag(POSE)] | Annotated[list[list[Real]], AfterValidator(_rigid_4x4), Tag(MATRIX)],
    Discriminator(
        _pose_form,
        custom_error_type="pose_or_matrix",
        custom_error_message="expected {position: [x, y, z], quaternion: [w, x, y, z]} or a 4x4 matrix",
    ),
    AfterValidator(_as_transform),
]


def _row_form(v: Any) -> str:
    return ROW if isinstance(v, (list, tuple)) else NUMBER


def _as_row(v: float | list[float]) -> list[float]:
    return v if isinstance(v, list) else [v]


# Script rows: per joint a number (one sinusoid) or a list of k numbers (a sum of k); as lists.
Row = Annotated[
    Annotated[Real, Tag(NUMBER)] | Annotated[list[Real], Tag(ROW)], Discriminator(_row_form), AfterValidator(_as_row)
]
PeriodRow = Annotated[
    Annotated[PositiveOrInf, Tag(NUMBER)] | Annotated[list[PositiveOrInf], Tag(ROW)],
    Discriminator(_row_form),
    AfterValidator(_as_row),
]


class ScriptConfig(PlantModel):
    """``q_j(t) = centre_j + sum_k amplitude_jk sin(2π t / period_s_jk + phase_jk)`` (see
    ``sim_drivers.plant.ScriptedMotion``); ``period_s`` and ``phase`` have the shape of
    ``amplitude``, one row per joint."""

    centre: list[Real]
    amplitude: list[Row]
    period_s: list[PeriodRow]
    phase: list[Row] | None = None  # default 0

    @field_validator("amplitude", "period_s", "phase")
    @classmethod
    def _shape(cls, rows: list[list[float]] | None, info: ValidationInfo) -> list[list[float]] | None:
        if rows is None:
            return rows
        if len({len(r) for r in rows}) > 1:
            raise ValueError("rows have different lengths")
        amplitude = info.data.get("amplitude")
        # a row count that differs from the chain's is reported against the chain, after validation
        if info.field_name != "amplitude" and amplitude is not None and len(rows) == len(amplitude):
            if _shape(rows) != _shape(amplitude):
                raise ValueError(f"shape {_shape(rows)} differs from script.amplitude {_shape(amplitude)}")
        return rows


def _shape(rows: list[list[float]]) -> tuple[int, int]:
    return (len(rows), len(rows[0]) if rows else 0)


class PlantConfig(PlantModel):
    """The ``sim.plant`` section; every key is optional (see ``plant_params_from_dict``)."""

    dh_errors: DhErrors | None = None
    actuators: Actuators | None = None
    bending: BendingConfig | None = None
    q_initial: list[Real] | None = None
    T_tcp_cam: PoseOrMatrix | None = None
    T_tcp_rb: PoseOrMatrix | None = None
    T_tcp_tool: PoseOrMatrix | None = None
    script: ScriptConfig | None = None


# --------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------
def key_path(loc: Sequence[Any], joint_names: Sequence[str] = ()) -> str:
    """``('actuators', '<by joint name>', 'tilt', 'max_speed')`` -> ``actuators[2].max_speed``
    (form tags left out; a joint named in ``joint_names`` shown by its index)."""
    out, by_name = "", False
    for part in loc:
        if by_name:  # the key of a mapping by joint name
            by_name = False
            if part in joint_names:
                part = list(joint_names).index(part)
        elif part in _TAGS or part == "[key]":
            by_name = part == BY_JOINT_NAME
            continue
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _shown(v: Any) -> str:
    """A number as the float it is taken for; anything else as its repr."""
    return str(float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else repr(v)


_BOUNDS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}


def _message(e: Any) -> str:
    kind, ctx, v = e["type"], e.get("ctx") or {}, e.get("input")
    if kind == "missing":
        return "required"
    if kind in ("float_type", "float_parsing", "finite_number"):
        return f"expected a finite number, got {v!r}"
    if kind in ("int_type", "int_parsing", "int_from_float"):
        return f"expected an integer, got {v!r}"
    if kind == "list_type":
        return f"expected a list, got {v!r}"
    if kind == "dict_type":
        return f"expected a mapping, got {v!r}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        bound = next(b for b in _BOUNDS if b in ctx)
        return f"expected a number {_BOUNDS[bound]} {ctx[bound]}, got {_shown(v)}"
    if kind in ("per_joint", "pose_or_matrix"):
        return f"{e['msg']}, got {v!r}"
    return str(e["msg"]).removeprefix("Value error, ")


def describe_errors(exc: ValidationError, joint_names: Sequence[str] = (), prefix: str = "") -> str:
    """One ``key.path: problem`` per error, joined by ``; `` (the key path is relative to the
    validated mapping; ``prefix`` goes before it)."""
    lines = []
    for e in exc.errors():
        path = key_path(e["loc"], joint_names)
        path = f"{prefix}.{path}" if prefix and path else (prefix or path)
        lines.append(f"{path}: {_message(e)}" if path else _message(e))
    return "; ".join(lines)


def parse_plant_config(d: Any, joint_names: Sequence[str] = ()) -> PlantConfig:
    """``d`` (``None``: empty) validated; ValueError whose message starts with the key path."""
    try:
        return PlantConfig.model_validate({} if d is None else d)
    except ValidationError as exc:
        raise ValueError(describe_errors(exc, joint_names)) from None


def check_fields(model: type[BaseModel], params: Any) -> None:
    """Validate a parameters dataclass built in code by the model of its YAML form;
    ValueError naming ``Class.field``."""
    try:
        model.model_validate(dataclasses.asdict(params))
    except ValidationError as exc:
        raise ValueError(describe_errors(exc, prefix=type(params).__name__)) from None
