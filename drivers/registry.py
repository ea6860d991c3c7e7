"""Plug-in registries: a config's ``type:`` string -> the class that implements it.

Three registries, one shape (python-can's interface map): the drivers (``encoders``,
``valves`` and ``sources.<name>.driver`` blocks), the stereo cameras and the VO backends of
the ``stereo_vo`` driver (its ``camera`` and ``backend`` blocks).  Built-ins are named by
``module:Class`` strings and imported on first use, so a config that names no camera never
imports OpenCV; third parties add their own through the entry-point groups
``hdlr_gateway.drivers``, ``hdlr_gateway.cameras`` and ``hdlr_gateway.vo_backends``
without touching the gateway.  Each registry checks that what it loads is of the base
class its role needs, and says what was found when it is not.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any, Generic, TypeVar, cast

from pydantic import BaseModel, ValidationError

from drivers.base import Driver
from drivers.stereo_types import StereoCamera, VoBackend


class UnknownPluginError(LookupError):
    """A ``type:`` names nothing this registry knows, or something of the wrong kind."""


UnknownDriverError = UnknownPluginError  # the name drivers and tests have used


PluginT = TypeVar("PluginT")


class PluginRegistry(Generic[PluginT]):
    """``type`` string -> class, from built-ins and one entry-point group.

    ``base`` is the class every plug-in must derive from; ``what`` names the kind in
    messages ("driver type", "camera type", ...)."""

    def __init__(self, what: str, group: str, builtins: dict[str, str], base: type) -> None:
        # base is the abstract PluginT itself, which mypy will not take as a type[PluginT]
        self.what = what
        self.group = group
        self.builtins = dict(builtins)
        self.base = base

    def names(self) -> list[str]:
        names = set(self.builtins)
        names.update(ep.name for ep in entry_points(group=self.group))
        return sorted(names)

    def load(self, type_name: str) -> type[PluginT]:
        target = self.builtins.get(type_name)
        if target is not None:
            module_name, _, class_name = target.partition(":")
            cls: Any = getattr(importlib.import_module(module_name), class_name)
        else:
            for ep in entry_points(group=self.group):
                if ep.name == type_name:
                    cls = ep.load()
                    break
            else:
                raise UnknownPluginError(f"unknown {self.what} {type_name!r}; known types: {', '.join(self.names())}")
        if not (isinstance(cls, type) and issubclass(cls, self.base)):
            raise UnknownPluginError(
                f"{self.what} {type_name!r} resolves to {cls!r}, which is not a {self.base.__name__}"
            )
        return cast(type[PluginT], cls)


DRIVERS: PluginRegistry[Driver] = PluginRegistry(
    "driver type",
    "hdlr_gateway.drivers",
    {
        "sim_encoders": "sim_drivers.mock:SimEncoders",
        "sim_marker": "sim_drivers.mock:SimMarker",
        "sim_camera": "sim_drivers.mock:SimCamera",
        "sim_valves": "sim_drivers.mock:SimValves",
        "natnet": "drivers.natnet:NatNetMarker",
        "canopen_encoders": "drivers.canopen_encoders:CanopenEncoders",
        "modbus_valves": "drivers.modbus_valves:ModbusValves",
        "ads_valves": "drivers.ads_valves:AdsValves",
        "stereo_vo": "drivers.stereo_vo:StereoVo",
    },
    Driver,
)


def available_types() -> list[str]:
    return DRIVERS.names()


def driver_class(type_name: str) -> type[Driver]:
    return DRIVERS.load(type_name)


CAMERAS: PluginRegistry[StereoCamera] = PluginRegistry(
    "camera type",
    "hdlr_gateway.cameras",
    {
        "zed": "drivers.zed_camera:ZedCamera",
        "oakd": "drivers.oakd_camera:OakdCamera",
        "euroc": "drivers.euroc_sequence:EurocSequence",
        "sim": "sim_drivers.sim_stereo_vo:SimulatedStereoCamera",
    },
    StereoCamera,
)

VO_BACKENDS: PluginRegistry[VoBackend] = PluginRegistry(
    "VO backend",
    "hdlr_gateway.vo_backends",
    {"opencv": "drivers.vo_opencv:OpenCvStereoVO", "orbslam3": "drivers.vo_orbslam3:Orbslam3VO"},
    VoBackend,
)


def validate_plugin_block(registry: PluginRegistry[Any], block: Any, where: str) -> tuple[BaseModel | None, list[str]]:
    """The ``Config`` of the plug-in that ``block['type']`` names, validated, or the problems
    (each naming ``where`` and the key)."""
    if not isinstance(block, dict) or not isinstance(block.get("type"), str):
        return None, [
            f"{where}: expected a block with a 'type' key naming the {registry.what} "
            f"(one of {', '.join(registry.names())}), got {block!r}"[:300]
        ]
    try:
        cls = registry.load(block["type"])
    except UnknownPluginError as exc:
        return None, [f"{where}.type = {block['type']!r}: {exc}"]
    try:
        return cls.Config.model_validate(block), []
    except ValidationError as exc:
        problems = []
        for e in exc.errors():
            key = ".".join(str(p) for p in e["loc"])
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "extra_forbidden":
                problems.append(f"{where}.{key}: unknown key; expected one of: {', '.join(cls.Config.model_fields)}")
            elif e["type"] == "missing":
                problems.append(f"{where}.{key}: required key is missing")
            else:
                problems.append(f"{where}.{key} = {e.get('input')!r}: {msg}"[:300])
        return None, problems
