"""CiA 406 counts <-> joint values, the built-in dictionary and the test EDS (drivers/cia406.py)."""

from __future__ import annotations

import math
from pathlib import Path

import canopen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from drivers import cia406 as od406
from drivers.cia406 import (
    EncoderScaling,
    Unwrapper,
    counts_to_joint,
    joint_to_counts,
    raw_position,
    relative_counts,
    speed_to_joint_velocity,
)

EDS = Path(__file__).parent / "data" / "cia406_multiturn.eds"
TWO_PI = 2 * math.pi


def rotary(**kw) -> EncoderScaling:
    return EncoderScaling(**({"counts_per_rev": 4096} | kw))


# -- wrap rules ---------------------------------------------------------------------------


def test_signed_wrap_puts_the_discontinuity_opposite_the_zero():
    s = rotary()  # single-turn, R = 4096
    assert relative_counts(4095, s) == -1
    assert relative_counts(2047, s) == 2047
    assert relative_counts(2048, s) == -2048
    assert counts_to_joint(relative_counts(4095, s), s) == pytest.approx(-TWO_PI / 4096)


def test_signed_wrap_is_around_zero_counts():
    s = rotary(zero_counts=1000)
    assert relative_counts(1000, s) == 0
    assert relative_counts(999, s) == -1
    assert relative_counts((1000 + 2048) % 4096, s) == -2048
    assert relative_counts((1000 + 2047) % 4096, s) == 2047


def test_wrap_none_keeps_raw_counts_minus_zero():
    s = rotary(revolutions=4096, wrap="none", zero_counts=1 << 23)
    assert s.range == 1 << 24
    assert relative_counts(0, s) == -(1 << 23)
    assert relative_counts((1 << 24) - 1, s) == (1 << 23) - 1
    assert counts_to_joint(relative_counts((1 << 23) + 4096, s), s) == pytest.approx(TWO_PI)


def test_multi_turn_edges_of_the_measuring_range():
    s = rotary(revolutions=4096)  # R = 2**24, signed
    half = 1 << 23
    assert counts_to_joint(relative_counts(half - 1, s), s) == pytest.approx(TWO_PI * (half - 1) / 4096)
    assert counts_to_joint(relative_counts(half, s), s) == pytest.approx(-TWO_PI * half / 4096)
    assert raw_position(-1, s) == (1 << 24) - 1
    assert raw_position(half, s) == half


def test_continuous_unwrap_counts_turns_across_the_wrap():
    s = rotary(wrap="continuous")
    u = Unwrapper(s)
    raws = [4000, 4090, 10, 100, 4000, 50, 4000]  # forward over the wrap, then back
    rel = [u(r) for r in raws]
    assert rel == [-96, -6, 10, 100, -96, 50, -96]
    u.reset()
    u2 = Unwrapper(s)
    steps = list(range(0, 3 * 4096, 300))  # three forward turns in steps of 300 counts
    out = [u2(c % 4096) for c in steps]
    assert out == steps
    assert counts_to_joint(out[-1], s) == pytest.approx(TWO_PI * steps[-1] / 4096)


# -- scaling ------------------------------------------------------------------------------


def test_direction_offset_and_gear_ratio():
    s = rotary(counts_per_rev=1000, revolutions=100, direction=-1, offset=0.5, gear_ratio=4.0)
    # 4 encoder turns per joint turn: 1000 counts are a quarter of a joint turn
    assert counts_to_joint(1000, s) == pytest.approx(0.5 - TWO_PI / 4)
    assert counts_to_joint(0, s) == pytest.approx(0.5)
    assert joint_to_counts(0.5 - TWO_PI / 4, s) == 1000


def test_linear_encoder_for_a_prismatic_joint():
    s = EncoderScaling(counts_per_metre=1e5, offset=0.2)
    assert s.range == 1 << 32
    assert counts_to_joint(12345, s) == pytest.approx(0.2 + 0.12345)
    assert counts_to_joint(relative_counts((1 << 32) - 100, s), s) == pytest.approx(0.2 - 0.001)
    assert joint_to_counts(0.2 - 0.001, s) == -100


def test_cylinder_driven_joint_by_the_law_of_cosines():
    geo = {"a": 1.0, "b": 1.0, "length_at_zero": math.sqrt(2.0)}  # 90 degrees at zero stroke
    s = EncoderScaling(counts_per_metre=1e4, cylinder=geo, offset=-1.0)
    assert counts_to_joint(0, s) == pytest.approx(math.pi / 2 - 1.0)
    stroke = 1.0 - math.sqrt(2.0)  # retracted to L = 1: an equilateral triangle, 60 degrees
    assert counts_to_joint(round(stroke * 1e4), s) == pytest.approx(math.pi / 3 - 1.0, abs=1e-4)
    with pytest.raises(ValueError, match="impossible"):
        counts_to_joint(round(1.0 * 1e4), s)  # L = 2.41 m > a + b


def test_speed_value_to_joint_velocity():
    s = rotary(counts_per_rev=1000, gear_ratio=2.0, direction=-1, speed_scale=10.0)
    # 100 LSB * 10 counts/s = 1000 counts/s = 1 encoder rev/s = 0.5 joint rev/s, reversed
    assert speed_to_joint_velocity(100, 0, s) == pytest.approx(-math.pi)
    lin = EncoderScaling(counts_per_metre=1e5)
    assert speed_to_joint_velocity(-2500, 0, lin) == pytest.approx(-0.025)


def test_cylinder_speed_matches_the_derivative_of_the_angle():
    s = EncoderScaling(counts_per_metre=1e6, cylinder={"a": 0.6, "b": 1.2, "length_at_zero": 0.7})
    c, dc = 400_000, 1000  # 0.4 m stroke, 1 mm
    numeric = (counts_to_joint(c + dc, s) - counts_to_joint(c - dc, s)) / (2 * dc / 1e6)  # rad per m of stroke
    assert speed_to_joint_velocity(1000, c, s) == pytest.approx(numeric * 1e-3, rel=1e-4)  # 1 mm/s


def test_scaling_rejects_what_cannot_be_an_encoder():
    with pytest.raises(ValidationError, match="exactly one of"):
        EncoderScaling()
    with pytest.raises(ValidationError, match="exactly one of"):
        EncoderScaling(counts_per_rev=4096, counts_per_metre=1e5)
    with pytest.raises(ValidationError, match="linear encoder"):
        EncoderScaling(counts_per_rev=4096, cylinder={"a": 1, "b": 1, "length_at_zero": 1})
    with pytest.raises(ValidationError, match="32-bit"):
        EncoderScaling(counts_per_rev=1 << 20, revolutions=1 << 13)
    with pytest.raises(ValidationError, match="outside the measuring range"):
        EncoderScaling(counts_per_rev=4096, zero_counts=4096)
    with pytest.raises(ValidationError, match="non-zero"):
        EncoderScaling(counts_per_rev=4096, gear_ratio=0)
    with pytest.raises(ValidationError, match="Extra inputs"):
        EncoderScaling(counts_per_rev=4096, cpr=1)


# -- round trips --------------------------------------------------------------------------


rotary_scalings = st.builds(
    lambda cpr, revs, gear, d, off, zf, wrap: EncoderScaling(
        counts_per_rev=cpr,
        revolutions=revs,
        gear_ratio=gear,
        direction=d,
        offset=off,
        zero_counts=int(zf * cpr * revs) % (cpr * revs),
        wrap=wrap,
    ),
    st.sampled_from([360, 1024, 4096, 8192, 1 << 14, 1 << 16]),
    st.sampled_from([1, 16, 4096]),
    st.floats(0.1, 50.0),
    st.sampled_from([1, -1]),
    st.floats(-3.0, 3.0),
    st.floats(0.0, 1.0),
    st.sampled_from(["signed", "continuous"]),
)


@settings(max_examples=300, deadline=None)
@given(rotary_scalings, st.floats(-0.49, 0.49))
def test_rotary_round_trip_within_half_a_count(s: EncoderScaling, frac: float):
    # any joint value within +/- 49 % of the encoder's range around its zero
    q = s.offset + s.direction * frac * s.range / s.counts_per_unit
    c = joint_to_counts(q, s)
    raw = raw_position(c, s)
    assert 0 <= raw < s.range
    back = counts_to_joint(Unwrapper(s)(raw), s)
    assert abs(back - q) <= 0.5 / s.counts_per_unit + 1e-9


@settings(max_examples=200, deadline=None)
@given(st.floats(0.3, 2.8), st.floats(0.3, 1.5), st.floats(0.3, 1.5), st.sampled_from([1, -1]), st.floats(-1.0, 1.0))
def test_cylinder_round_trip(gamma: float, a: float, b: float, d: int, offset: float):
    L0 = 0.5 * abs(a - b) + 0.05  # shorter than any reachable length: the stroke stays positive
    s = EncoderScaling(
        counts_per_metre=1e6, cylinder={"a": a, "b": b, "length_at_zero": L0}, direction=d, offset=offset
    )
    q = d * gamma + offset
    raw = raw_position(joint_to_counts(q, s), s)
    back = counts_to_joint(relative_counts(raw, s), s)
    # one count (1 µm) of stroke moves the angle by at most L / (a b sin gamma) µrad
    L = math.sqrt(a * a + b * b - 2 * a * b * math.cos(gamma))
    assert abs(back - q) <= 0.5e-6 * L / (a * b * math.sin(gamma)) + 1e-9


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-1500, 1500), min_size=1, max_size=60), st.integers(0, 4095))
def test_continuous_unwrap_follows_any_walk_of_short_steps(steps: list[int], start: int):
    s = rotary(wrap="continuous")
    u = Unwrapper(s)
    true = relative_counts(start, s)
    assert u(start) == true
    for step in steps:
        true += step
        assert u(raw_position(true, s)) == true


# -- object dictionaries ------------------------------------------------------------------


def test_builtin_dictionary_describes_the_encoder():
    s = rotary(counts_per_rev=1 << 14, revolutions=1 << 12)
    od = od406.cia406_dictionary(7, s)
    assert od[0x1000].default == 0x00020196
    assert od[0x6001].default == 1 << 14
    assert od[0x6002].default == 1 << 26
    assert od[0x6004].pdo_mappable and od[0x6030][1].pdo_mappable
    assert od[0x1800][1].default == 0x187
    assert od[0x1801][1].default == 0x80000287  # TPDO2 disabled
    assert od[0x1A00][1].default == 0x60040020
    assert od406.mapping_entry(od[0x6030][1]) == 0x60300110
    lin = od406.cia406_dictionary(3, EncoderScaling(counts_per_metre=1e5), speed=False)
    assert lin[0x1000].default == 0x00070196
    assert lin[0x6005][1].default == 10_000  # nm per count
    assert 0x6030 not in lin and 0x6001 not in lin
    with pytest.raises(ValueError, match="1..127"):
        od406.cia406_dictionary(128)


def test_multiturn_eds_imports_as_a_cia406_encoder():
    od = canopen.import_od(str(EDS), 5)
    assert od[0x1000].default == 0x00020196  # multi-turn absolute rotary, profile 406
    assert od[0x6001].default == 8192 and od[0x6502].default == 4096
    assert od[0x6002].default == 8192 * 4096
    assert od[0x1800][1].default == 0x185  # $NODEID+0x180
    assert od[0x1801][1].default == 0x80000285
    assert od[0x1800][5].writable and od[0x1A00][0].writable
    assert od[0x6004].pdo_mappable and od[0x6004].data_type == canopen.objectdictionary.UNSIGNED32
    assert od[0x6030][1].pdo_mappable and od[0x6030][1].data_type == canopen.objectdictionary.INTEGER16
    assert od[0x1014].default == 0x85


def test_emcy_decoding():
    code, reg, vendor = od406.decode_emcy(od406.EMCY_STRUCT.pack(0x8140, 0x11, b"ab"))
    assert (code, reg, vendor[:2]) == (0x8140, 0x11, b"ab")
    assert od406.emcy_text(0x8140) == "recovered from bus off"
    assert od406.emcy_text(0x8111) == "communication"
    assert od406.emcy_text(0x4210) == "unknown"
    with pytest.raises(ValueError, match="3 bytes"):
        od406.decode_emcy(b"\x00\x81\x11")
