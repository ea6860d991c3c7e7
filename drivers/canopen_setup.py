"""SDO start-up of a CiA 406 encoder node: is it the device the config describes, and its TPDO.

Blocking (canopen's SDO client); the driver calls these from its worker threads.
"""

from __future__ import annotations

import canopen
from canopen.objectdictionary import ObjectDictionary, ODVariable
from canopen.pdo import PdoMap
from canopen.sdo import SdoAbortedError

from drivers import cia406 as od406
from drivers.cia406 import EncoderScaling

LINEAR_TYPES = (0x06, 0x07, 0x08)  # CiA 406 encoder types: incremental / absolute linear


class WrongDeviceError(RuntimeError):
    """The node answers but is not the encoder the config describes."""


def check_device(node: canopen.RemoteNode, od: ObjectDictionary, s: EncoderScaling) -> None:
    """Device type (profile 406, rotary or linear) and resolution objects against the config.

    Objects the dictionary lacks, or the device refuses to read, are not checked.
    """
    dt = node.sdo[od406.DEVICE_TYPE].raw
    if dt & 0xFFFF != od406.PROFILE_406:
        raise WrongDeviceError(f"device type 0x{dt:08X} is not a CiA 406 encoder")
    linear_device = (dt >> 16) & 0xFF in LINEAR_TYPES
    if linear_device != s.linear:
        raise WrongDeviceError(
            f"device type 0x{dt:08X} is a {'linear' if linear_device else 'rotary'} "
            f"encoder, the config describes a {'linear' if s.linear else 'rotary'} one"
        )

    def read(index: int, sub: int = 0) -> int | None:
        if od406.od_variable(od, index, sub) is None:
            return None
        try:
            return node.sdo[index][sub].raw if sub else node.sdo[index].raw
        except SdoAbortedError:
            return None

    if not s.linear:
        cpr = read(od406.UNITS_PER_REV)
        if cpr is not None and cpr != s.counts_per_rev:
            raise WrongDeviceError(f"0x6001 = {cpr} units/rev, config counts_per_rev = {s.counts_per_rev}")
    else:
        step = read(od406.LINEAR_STEP, 1)
        assert s.counts_per_metre is not None
        if step and abs(step * s.counts_per_metre / 1e9 - 1) > 0.005:
            raise WrongDeviceError(f"0x6005.1 step = {step} nm, config {1e9 / s.counts_per_metre:.1f} nm")
    total = read(od406.TOTAL_RANGE)
    if total is not None and (total or 1 << 32) != s.range:
        raise WrongDeviceError(f"0x6002 range = {total}, config {s.range}")


def map_tpdo(
    node: canopen.RemoteNode,
    number: int,
    cob_id: int,
    mapped: list[ODVariable],
    trans_type: int,
    event_timer_ms: int | None,
) -> PdoMap:
    """Write TPDO ``number``'s mapping and communication parameters (disable, map, enable).

    canopen subscribes its own decoder on the COB-ID; the driver decodes the frames itself,
    so that subscription is removed again.
    """
    m = node.tpdo[number]
    m.clear()
    m.cob_id = cob_id
    for var in mapped:
        m.add_variable(var.index, var.subindex)
    m.trans_type = trans_type
    m.event_timer = event_timer_ms
    m.enabled = True
    m.save()
    if m.on_message in node.network.subscribers.get(cob_id, []):
        node.network.unsubscribe(cob_id, m.on_message)
    return m
