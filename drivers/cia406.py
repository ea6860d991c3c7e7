"""CiA 406 (CANopen encoder profile): the built-in object dictionary and count <-> joint maps.

Shared by the CANopen encoder driver (``drivers.canopen_encoders``) and the simulated
encoder nodes (``sim_drivers.cia406_node``), so that both sides agree on what a count
means.  Everything here is pure: the conversions are functions of the counts and an
``EncoderScaling``; only ``Unwrapper`` keeps state (the turn count is its point).

The position value (0x6004) of an absolute encoder wraps at its total measuring range
``R`` (0x6002 = measuring units per revolution 0x6001 x distinguishable revolutions).
From the raw value ``c`` the driver forms counts relative to ``zero_counts``:

* ``wrap: none``       ``c' = c - zero_counts`` (no wrap handling; a multi-turn encoder
  whose range covers the joint's travel, zero placed inside it);
* ``wrap: signed``     ``c'`` wrapped into ``[-R/2, R/2)`` around ``zero_counts`` (a
  single-turn encoder on a +/-pi joint; the discontinuity sits opposite the zero);
* ``wrap: continuous`` ``c'`` unwrapped across wrap-arounds (an endless slewing ring);
  starts like ``signed``.

Then, with ``d`` = direction (+1/-1), ``g`` = gear ratio (encoder revolutions, or encoder
metres, per joint revolution or joint metre) and ``offset`` the joint value at
``zero_counts``:

* rotary:   ``q = d * 2 pi c' / (counts_per_rev * g) + offset``            [rad]
* linear:   ``q = d * c' / (counts_per_metre * g) + offset``               [m]
* cylinder: stroke ``s = c' / (counts_per_metre * g)``, cylinder length
  ``L = length_at_zero + s``, the angle between the two pivot radii at the joint
  (law of cosines) ``gamma = acos((a^2 + b^2 - L^2) / (2 a b))``,
  ``q = d * gamma + offset``                                              [rad]
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING, Literal

from pydantic import Field, model_validator

from drivers.base import StrictModel

if TYPE_CHECKING:  # canopen (and python-can with it) only where a dictionary is built
    from canopen.objectdictionary import ObjectDictionary, ODVariable

# -- object indices (CiA 301 communication profile, CiA 406 encoder profile) --------------
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
COB_ID_EMCY = 0x1014
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
TPDO_COMM = 0x1800  # + n - 1 for TPDO n
TPDO_MAP = 0x1A00
OPERATING_PARAMETERS = 0x6000
UNITS_PER_REV = 0x6001
TOTAL_RANGE = 0x6002
PRESET = 0x6003
POSITION = 0x6004
LINEAR_STEP = 0x6005  # sub 1: position step setting [nm]
SPEED = 0x6030  # sub 1: speed value channel 1, INTEGER16
OPERATING_STATUS = 0x6500
SINGLETURN_RESOLUTION = 0x6501
REVOLUTIONS = 0x6502

PROFILE_406 = 406
ENCODER_TYPE = {"single_turn": 0x01, "multi_turn": 0x02, "linear": 0x07}

PDO_DISABLED = 0x80000000
TRANS_EVENT = 254  # event-driven (manufacturer specific), with event timer
TRANS_EVENT_PROFILE = 255

# NMT states as a heartbeat reports them (CiA 301 7.2.8.3.2.1)
NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_STATE_NAMES = {
    NMT_BOOTUP: "boot-up",
    NMT_STOPPED: "stopped",
    NMT_OPERATIONAL: "operational",
    NMT_PREOPERATIONAL: "pre-operational",
}
NMT_START, NMT_STOP, NMT_ENTER_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82

# CAN error frame classes (linux/can/error.h), as socketcan and socketcand report them.
CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x004, 0x040, 0x100

EMCY_STRUCT = struct.Struct("<HB5s")
EMCY_TEXT = {  # CiA 301 Table 21 (the ones an encoder sends), CiA 406 profile codes
    0x0000: "error reset",
    0x1000: "generic error",
    0x5000: "device hardware",
    0x8100: "communication",
    0x8110: "CAN overrun",
    0x8120: "CAN error passive",
    0x8130: "life guard / heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed (length)",
    0xFF00: "device specific",
}


def emcy_text(code: int) -> str:
    if code in EMCY_TEXT:
        return EMCY_TEXT[code]
    for base in (code & 0xFF00, code & 0xF000):
        if base in EMCY_TEXT:
            return EMCY_TEXT[base]
    return "unknown"


def decode_emcy(data: bytes | bytearray) -> tuple[int, int, bytes]:
    """(error code, error register, vendor bytes) of an EMCY frame; ValueError if it is not 8 bytes."""
    if len(data) != 8:
        raise ValueError(f"EMCY frame of {len(data)} bytes, expected 8")
    return EMCY_STRUCT.unpack(bytes(data))


# -- scaling -------------------------------------------------------------------------------


class CylinderGeometry(StrictModel):
    """A hydraulic cylinder between two pivots at distances ``a`` and ``b`` from the joint axis."""

    a: float = Field(gt=0, description="joint axis to the cylinder's base pivot [m]")
    b: float = Field(gt=0, description="joint axis to the cylinder's rod pivot [m]")
    length_at_zero: float = Field(gt=0, description="pin-to-pin length at zero stroke (zero_counts) [m]")


class EncoderScaling(StrictModel):
    """How the counts of one encoder map to its joint (see the module docstring)."""

    counts_per_rev: int | None = Field(
        default=None, ge=2, le=1 << 32, description="rotary: measuring units per revolution (0x6001)"
    )
    revolutions: int = Field(
        default=1, ge=1, le=1 << 24, description="rotary: distinguishable revolutions (1 = single-turn)"
    )
    counts_per_metre: float | None = Field(default=None, gt=0, description="linear encoder resolution")
    measuring_range: int | None = Field(
        default=None,
        ge=2,
        le=1 << 32,
        description="total measuring range in counts (0x6002); default counts_per_rev * revolutions, linear 2**32",
    )
    wrap: Literal["none", "signed", "continuous"] = "signed"
    zero_counts: int = Field(default=0, ge=0, description="raw count at which the joint is at `offset`")
    direction: Literal[1, -1] = 1
    gear_ratio: float = Field(default=1.0, description="encoder revolutions (metres) per joint revolution (metre)")
    offset: float = Field(default=0.0, description="joint value at zero_counts [rad or m]")
    cylinder: CylinderGeometry | None = None
    speed_scale: float = Field(default=1.0, gt=0, description="counts/s per LSB of the speed value 0x6030")

    @model_validator(mode="after")
    def _check(self) -> EncoderScaling:
        if (self.counts_per_rev is None) == (self.counts_per_metre is None):
            raise ValueError(
                "give exactly one of counts_per_rev (rotary encoder) and counts_per_metre (linear encoder)"
            )
        if self.cylinder is not None and self.counts_per_metre is None:
            raise ValueError("cylinder geometry needs a linear encoder (counts_per_metre)")
        if self.counts_per_rev is not None and self.revolutions * self.counts_per_rev > 1 << 32:
            raise ValueError(
                f"counts_per_rev x revolutions = {self.counts_per_rev * self.revolutions} "
                "exceeds the 32-bit position value"
            )
        if not math.isfinite(self.gear_ratio) or self.gear_ratio == 0:
            raise ValueError("gear_ratio must be finite and non-zero")
        if self.zero_counts >= self.range:
            raise ValueError(f"zero_counts {self.zero_counts} outside the measuring range 0..{self.range - 1}")
        return self

    @property
    def linear(self) -> bool:
        return self.counts_per_metre is not None

    @property
    def range(self) -> int:
        """Total measuring range R: the raw position value lies in [0, R)."""
        if self.measuring_range is not None:
            return self.measuring_range
        if self.counts_per_rev is not None:
            return self.counts_per_rev * self.revolutions
        return 1 << 32

    @property
    def counts_per_unit(self) -> float:
        """Counts per encoder-side radian (rotary) or metre (linear, cylinder stroke), gear included."""
        if self.counts_per_rev is not None:
            return self.counts_per_rev * self.gear_ratio / (2 * math.pi)
        assert self.counts_per_metre is not None
        return self.counts_per_metre * self.gear_ratio


def relative_counts(raw: int, s: EncoderScaling) -> int:
    """Counts relative to ``zero_counts`` by the ``wrap`` rule (``continuous``: the first value)."""
    c = int(raw) - s.zero_counts
    if s.wrap == "none":
        return c
    R = s.range
    return (c + R // 2) % R - R // 2


def _cylinder_angle(L: float, g: CylinderGeometry) -> float:
    cos_gamma = (g.a * g.a + g.b * g.b - L * L) / (2 * g.a * g.b)
    if not -1.0 <= cos_gamma <= 1.0:
        raise ValueError(f"cylinder length {L:.4f} m impossible for pivots a={g.a} m, b={g.b} m")
    return math.acos(cos_gamma)


def counts_to_joint(c_rel: int, s: EncoderScaling) -> float:
    """Joint value [rad or m] of counts relative to ``zero_counts`` (``relative_counts``)."""
    x = c_rel / s.counts_per_unit
    if s.cylinder is not None:
        return s.direction * _cylinder_angle(s.cylinder.length_at_zero + x, s.cylinder) + s.offset
    return s.direction * x + s.offset


def joint_to_counts_exact(q: float, s: EncoderScaling) -> float:
    """Relative counts, unquantised, at joint value ``q`` (the inverse of ``counts_to_joint``)."""
    x = (q - s.offset) * s.direction
    if s.cylinder is not None:
        g = s.cylinder
        L = math.sqrt(max(g.a * g.a + g.b * g.b - 2 * g.a * g.b * math.cos(x), 0.0))
        x = L - g.length_at_zero
    return x * s.counts_per_unit


def joint_to_counts(q: float, s: EncoderScaling) -> int:
    """Relative counts (unwrapped, quantised) an ideal encoder shows at joint value ``q``."""
    return int(round(joint_to_counts_exact(q, s)))


def raw_position(c_rel: int, s: EncoderScaling) -> int:
    """The position value (0x6004) of relative counts: wrapped into the measuring range."""
    return (c_rel + s.zero_counts) % s.range


def speed_to_joint_velocity(speed_lsb: int, c_rel: int, s: EncoderScaling) -> float:
    """Joint velocity [rad/s or m/s] of a speed value (0x6030) at relative counts ``c_rel``."""
    xdot = speed_lsb * s.speed_scale / s.counts_per_unit
    if s.cylinder is not None:
        g = s.cylinder
        L = g.length_at_zero + c_rel / s.counts_per_unit
        gamma = _cylinder_angle(L, g)
        sin_gamma = math.sin(gamma)
        if sin_gamma < 1e-9:
            return math.nan
        return s.direction * L * xdot / (g.a * g.b * sin_gamma)  # from d(cos gamma) = -L dL / (a b)
    return s.direction * xdot


class Unwrapper:
    """Relative counts of successive raw values, continuous across wrap-arounds.

    For ``wrap: continuous``; each step is assumed shorter than half the range (at 1 kHz
    that is true of any crane joint).  Other wrap modes pass through ``relative_counts``.
    """

    def __init__(self, s: EncoderScaling) -> None:
        self.s = s
        self._last_raw: int | None = None
        self._c = 0

    def reset(self) -> None:
        self._last_raw = None

    def __call__(self, raw: int) -> int:
        s = self.s
        if s.wrap != "continuous":
            return relative_counts(raw, s)
        if self._last_raw is None:
            self._c = relative_counts(raw, s)
        else:
            R = s.range
            self._c += (int(raw) - self._last_raw + R // 2) % R - R // 2
        self._last_raw = int(raw)
        return self._c


# -- the built-in object dictionary --------------------------------------------------------


def _var(
    name: str, index: int, sub: int, dtype: int, access: str = "rw", default=None, mappable: bool = False
) -> ODVariable:
    from canopen.objectdictionary import ODVariable

    v = ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default, v.pdo_mappable = dtype, access, default, mappable
    return v


def _record(od: ObjectDictionary, cls: type, name: str, index: int, members: list[ODVariable]) -> None:
    rec = cls(name, index)
    for m in members:
        rec.add_member(m)
    od.add_object(rec)


def cia406_dictionary(
    node_id: int, scaling: EncoderScaling | None = None, speed: bool = True, n_tpdo: int = 2
) -> ObjectDictionary:
    """The object dictionary of a CiA 406 absolute encoder (rotary or linear).

    Used by the driver for an encoder that comes without an EDS, and by the simulator.
    ``scaling`` fills the resolution objects (0x6001/0x6002/0x6005/0x6501/0x6502).
    """
    from canopen.objectdictionary import (
        INTEGER16,
        UNSIGNED8,
        UNSIGNED16,
        UNSIGNED32,
        VISIBLE_STRING,
        ObjectDictionary,
        ODArray,
        ODRecord,
    )

    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id {node_id} outside 1..127")
    s = scaling or EncoderScaling(counts_per_rev=1 << 14, revolutions=1 << 12)
    kind = "linear" if s.linear else ("multi_turn" if s.revolutions > 1 else "single_turn")
    od = ObjectDictionary()
    od.node_id = node_id
    add = od.add_object
    add(_var("Device type", DEVICE_TYPE, 0, UNSIGNED32, "ro", (ENCODER_TYPE[kind] << 16) | PROFILE_406))
    add(_var("Error register", ERROR_REGISTER, 0, UNSIGNED8, "ro", 0, mappable=True))
    add(_var("COB-ID SYNC", COB_ID_SYNC, 0, UNSIGNED32, "rw", 0x80))
    add(_var("Manufacturer device name", 0x1008, 0, VISIBLE_STRING, "const", "hdlr CiA406 encoder"))
    add(_var("COB-ID EMCY", COB_ID_EMCY, 0, UNSIGNED32, "ro", 0x80 + node_id))
    add(_var("Producer heartbeat time", PRODUCER_HEARTBEAT, 0, UNSIGNED16, "rw", 0))
    _record(
        od,
        ODRecord,
        "Identity object",
        IDENTITY,
        [
            _var("Highest sub-index supported", IDENTITY, 0, UNSIGNED8, "const", 4),
            _var("Vendor-ID", IDENTITY, 1, UNSIGNED32, "ro", 0),
            _var("Product code", IDENTITY, 2, UNSIGNED32, "ro", 406),
            _var("Revision number", IDENTITY, 3, UNSIGNED32, "ro", 0x00010000),
            _var("Serial number", IDENTITY, 4, UNSIGNED32, "ro", node_id),
        ],
    )
    for n in range(n_tpdo):
        cob = (0x180 + 0x100 * n + node_id) | (0 if n == 0 else PDO_DISABLED)
        _record(
            od,
            ODRecord,
            f"TPDO{n + 1} communication parameter",
            TPDO_COMM + n,
            [
                _var("Highest sub-index supported", TPDO_COMM + n, 0, UNSIGNED8, "const", 6),
                _var("COB-ID used by TPDO", TPDO_COMM + n, 1, UNSIGNED32, "rw", cob),
                _var("Transmission type", TPDO_COMM + n, 2, UNSIGNED8, "rw", TRANS_EVENT),
                _var("Inhibit time", TPDO_COMM + n, 3, UNSIGNED16, "rw", 0),
                _var("Event timer", TPDO_COMM + n, 5, UNSIGNED16, "rw", 0),
                _var("SYNC start value", TPDO_COMM + n, 6, UNSIGNED8, "rw", 0),
            ],
        )
        _record(
            od,
            ODRecord,
            f"TPDO{n + 1} mapping parameter",
            TPDO_MAP + n,
            [_var("Number of mapped objects", TPDO_MAP + n, 0, UNSIGNED8, "rw", 1 if n == 0 else 0)]
            + [
                _var(
                    f"Mapped object {k}",
                    TPDO_MAP + n,
                    k,
                    UNSIGNED32,
                    "rw",
                    (POSITION << 16 | 32) if (n == 0 and k == 1) else 0,
                )
                for k in range(1, 9)
            ],
        )
    add(_var("Operating parameters", OPERATING_PARAMETERS, 0, UNSIGNED16, "rw", 0))
    if not s.linear:
        add(_var("Measuring units per revolution", UNITS_PER_REV, 0, UNSIGNED32, "rw", s.counts_per_rev))
    add(_var("Total measuring range in measuring units", TOTAL_RANGE, 0, UNSIGNED32, "rw", s.range % (1 << 32)))
    add(_var("Preset value", PRESET, 0, UNSIGNED32, "rw", 0))
    add(_var("Position value", POSITION, 0, UNSIGNED32, "ro", 0, mappable=True))
    if s.linear:
        assert s.counts_per_metre is not None
        _record(
            od,
            ODRecord,
            "Linear encoder measuring step settings",
            LINEAR_STEP,
            [
                _var("Highest sub-index supported", LINEAR_STEP, 0, UNSIGNED8, "const", 1),
                _var("Position step setting", LINEAR_STEP, 1, UNSIGNED32, "ro", round(1e9 / s.counts_per_metre)),
            ],
        )
    if speed:
        _record(
            od,
            ODArray,
            "Speed value",
            SPEED,
            [
                _var("Highest sub-index supported", SPEED, 0, UNSIGNED8, "const", 1),
                _var("Speed value channel 1", SPEED, 1, INTEGER16, "ro", 0, mappable=True),
            ],
        )
    add(_var("Operating status", OPERATING_STATUS, 0, UNSIGNED16, "ro", 0, mappable=True))
    if not s.linear:
        add(_var("Singleturn resolution", SINGLETURN_RESOLUTION, 0, UNSIGNED32, "const", s.counts_per_rev))
        add(
            _var(
                "Number of distinguishable revolutions", REVOLUTIONS, 0, UNSIGNED16, "const", min(s.revolutions, 0xFFFF)
            )
        )
    return od


def od_variable(od: ObjectDictionary, index: int, sub: int = 0) -> ODVariable | None:
    """The variable at index/sub of a dictionary (None when absent)."""
    from canopen.objectdictionary import ODVariable

    try:
        obj = od[index]
    except KeyError:
        return None
    if isinstance(obj, ODVariable):
        return obj if sub == 0 else None
    try:
        return obj[sub]
    except KeyError:
        return None


def mapping_entry(var: ODVariable) -> int:
    """The 32-bit PDO mapping entry (index << 16 | sub << 8 | bits) of a variable."""
    return (var.index << 16) | (var.subindex << 8) | len(var)
