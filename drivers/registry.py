"""Driver registry: the config's ``type:`` string -> driver class.

Built-in drivers are named by ``module:Class`` strings and imported on first use (as
python-can's interface map does), so a config that names no camera never imports OpenCV.
Third parties extend the map through the ``hdlr_gateway.drivers`` entry-point group.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from drivers.base import Driver

ENTRY_POINT_GROUP = "hdlr_gateway.drivers"

BUILTIN_DRIVERS: dict[str, str] = {
    "sim_encoders": "sim_drivers.mock:SimEncoders",
    "sim_marker": "sim_drivers.mock:SimMarker",
    "sim_camera": "sim_drivers.mock:SimCamera",
    "sim_valves": "sim_drivers.mock:SimValves",
    "natnet": "drivers.natnet:NatNetMarker",
    "canopen_encoders": "drivers.canopen_encoders:CanopenEncoders",
    "modbus_valves": "drivers.modbus_valves:ModbusValves",
    "ads_valves": "drivers.ads_valves:AdsValves",
    "stereo_vo": "drivers.stereo_vo:StereoVo",
    "sim_stereo_vo": "sim_drivers.sim_stereo_vo:SimStereoVo",
}


class UnknownDriverError(LookupError):
    pass


def available_types() -> list[str]:
    names = set(BUILTIN_DRIVERS)
    names.update(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))
    return sorted(names)


def driver_class(type_name: str) -> type[Driver]:
    target = BUILTIN_DRIVERS.get(type_name)
    if target is None:
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            if ep.name == type_name:
                cls = ep.load()
                break
        else:
            raise UnknownDriverError(f"unknown driver type {type_name!r}; known types: {', '.join(available_types())}")
    else:
        module_name, _, class_name = target.partition(":")
        cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise UnknownDriverError(f"driver type {type_name!r} resolves to {cls!r}, which is not a Driver")
    return cls
