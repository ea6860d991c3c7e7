"""cyclictest runner: histogram parser on real captured output, percentiles, a real run."""

from __future__ import annotations

import math
import subprocess

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.tools import cyclictest as ct
from gateway.tools.cyclictest import (
    CyclictestResult,
    build_cyclictest_command,
    parse_cyclictest_histogram,
    percentiles_from_histogram,
)

# --------------------------------------------------------------------------- fixtures
# Real output of rt-tests 2.4 (Debian bookworm package rt-tests 2.4-1), captured with
#   cyclictest -q -m -t1 -p80 -i1000 -D2 -h400
# on a (noisy, virtualised) CI machine.  The 400 histogram lines are stored as their
# non-zero buckets and expanded by _expand() in cyclictest's own printf format
# ("%06d" index, " ", "%06lu" count); the expansion was checked byte-identical to the
# captured stdout.  The summary lines are verbatim.
CAPTURE_1THREAD_NONZERO = {
    3: 1,
    4: 1,
    5: 1,
    13: 2,
    16: 2,
    17: 1,
    18: 2,
    19: 3,
    20: 3,
    21: 5,
    22: 3,
    23: 3,
    24: 3,
    25: 13,
    26: 9,
    27: 12,
    28: 25,
    29: 31,
    30: 37,
    31: 54,
    32: 46,
    33: 60,
    34: 61,
    35: 73,
    36: 56,
    37: 67,
    38: 63,
    39: 51,
    40: 47,
    41: 64,
    42: 57,
    43: 39,
    44: 47,
    45: 32,
    46: 27,
    47: 38,
    48: 39,
    49: 24,
    50: 37,
    51: 25,
    52: 27,
    53: 33,
    54: 29,
    55: 27,
    56: 24,
    57: 21,
    58: 24,
    59: 15,
    60: 17,
    61: 24,
    62: 19,
    63: 21,
    64: 14,
    65: 11,
    66: 15,
    67: 12,
    68: 9,
    69: 15,
    70: 10,
    71: 7,
    72: 9,
    73: 11,
    74: 10,
    75: 10,
    76: 5,
    77: 8,
    78: 8,
    79: 4,
    80: 7,
    81: 5,
    82: 5,
    83: 3,
    84: 9,
    85: 6,
    86: 3,
    87: 3,
    88: 2,
    89: 6,
    90: 5,
    91: 1,
    92: 2,
    93: 3,
    94: 3,
    95: 1,
    96: 2,
    97: 5,
    99: 4,
    100: 1,
    101: 1,
    102: 1,
    103: 5,
    104: 2,
    105: 4,
    106: 3,
    107: 1,
    108: 6,
    109: 1,
    110: 2,
    111: 6,
    112: 2,
    113: 3,
    115: 3,
    117: 3,
    118: 3,
    121: 3,
    122: 2,
    124: 2,
    125: 3,
    126: 1,
    127: 3,
    128: 2,
    129: 1,
    130: 2,
    131: 4,
    132: 3,
    133: 2,
    134: 1,
    135: 1,
    136: 1,
    139: 1,
    140: 1,
    141: 3,
    143: 1,
    144: 3,
    145: 1,
    147: 3,
    148: 1,
    149: 1,
    150: 1,
    151: 1,
    153: 1,
    154: 1,
    157: 1,
    158: 2,
    160: 1,
    161: 1,
    163: 3,
    164: 1,
    166: 1,
    170: 1,
    172: 1,
    180: 2,
    182: 1,
    183: 1,
    185: 3,
    192: 1,
    193: 1,
    194: 1,
    200: 1,
    201: 1,
    209: 1,
    210: 1,
    211: 1,
    213: 1,
    218: 1,
    219: 1,
    221: 1,
    222: 1,
    231: 2,
    234: 1,
    235: 1,
    242: 2,
    247: 1,
    248: 1,
    249: 1,
    250: 1,
    251: 1,
    253: 1,
    254: 2,
    255: 1,
    256: 1,
    259: 1,
    268: 1,
    270: 1,
    276: 1,
    280: 1,
    281: 1,
    284: 1,
    287: 1,
    289: 1,
    290: 1,
    297: 1,
    299: 1,
    302: 1,
    303: 1,
    305: 2,
    306: 1,
    307: 1,
    308: 1,
    309: 1,
    311: 1,
    313: 1,
    319: 1,
    320: 1,
    321: 1,
    324: 1,
    325: 1,
    328: 1,
    329: 1,
    330: 1,
    331: 1,
    336: 2,
    338: 1,
    349: 1,
    353: 1,
    358: 1,
    359: 1,
    361: 1,
    362: 1,
    367: 1,
    370: 1,
    382: 1,
    389: 2,
    398: 1,
}
CAPTURE_1THREAD_TAIL = """\
# Total: 000001869
# Min Latencies: 00003
# Avg Latencies: 00103
# Max Latencies: 01902
# Histogram Overflows: 00116
# Histogram Overflow at cycle number:
# Thread 0: 00002 00032 00045 00070 00078 00095 00101 00118 00135 00141 00160 00176 \
00183 00201 00240 00259 00275 00281 00325 00378 00412 00450 00462 00479 00492 00496 00515 \
00531 00553 00567 00570 00574 00579 00616 00619 00670 00671 00686 00703 00713 00720 00730 \
00738 00749 00762 00798 00853 00858 00869 00871 00900 00915 00921 00938 00940 00955 00972 \
01006 01027 01035 01038 01072 01087 01096 01108 01115 01141 01143 01156 01169 01252 01289 \
01321 01322 01358 01383 01402 01420 01452 01457 01469 01497 01498 01507 01529 01535 01539 \
01541 01557 01573 01586 01609 01623 01624 01634 01639 01652 01658 01666 01674 01720 01721 \
01724 01737 01767 01771 01773 01785 01813 01815 01818 01823 01858 01886 01905 01924

"""

# Real output of   cyclictest -q -m -t2 -p80 -i1000 -l300 -H300   (two threads, -H adds
# a third "all threads" column and a third value on Total/Max/Overflows).  Thread 0 got
# 172 in-range samples + 102 overflows; thread 1 all 300 in range.
CAPTURE_2THREAD_H_NONZERO = {
    5: (2, 9, 11),
    6: (2, 21, 23),
    7: (1, 34, 35),
    8: (1, 29, 30),
    9: (0, 33, 33),
    10: (1, 31, 32),
    11: (0, 26, 26),
    12: (0, 21, 21),
    13: (1, 20, 21),
    14: (0, 18, 18),
    15: (1, 17, 18),
    16: (0, 29, 29),
    17: (0, 9, 9),
    18: (0, 1, 1),
    21: (2, 1, 3),
    22: (1, 0, 1),
    30: (1, 0, 1),
    33: (2, 0, 2),
    34: (1, 0, 1),
    35: (5, 0, 5),
    36: (1, 0, 1),
    37: (3, 0, 3),
    38: (4, 0, 4),
    39: (1, 0, 1),
    40: (2, 0, 2),
    41: (3, 1, 4),
    42: (1, 0, 1),
    43: (1, 0, 1),
    44: (4, 0, 4),
    45: (5, 0, 5),
    46: (3, 0, 3),
    47: (3, 0, 3),
    48: (2, 0, 2),
    49: (2, 0, 2),
    50: (2, 0, 2),
    51: (1, 0, 1),
    52: (1, 0, 1),
    54: (3, 0, 3),
    55: (3, 0, 3),
    56: (2, 0, 2),
    57: (3, 0, 3),
    58: (1, 0, 1),
    59: (1, 0, 1),
    60: (2, 0, 2),
    61: (2, 0, 2),
    62: (2, 0, 2),
    63: (3, 0, 3),
    64: (1, 0, 1),
    65: (3, 0, 3),
    66: (1, 0, 1),
    67: (2, 0, 2),
    70: (2, 0, 2),
    71: (1, 0, 1),
    74: (3, 0, 3),
    75: (1, 0, 1),
    79: (2, 0, 2),
    81: (1, 0, 1),
    82: (1, 0, 1),
    84: (1, 0, 1),
    85: (1, 0, 1),
    86: (1, 0, 1),
    87: (1, 0, 1),
    88: (1, 0, 1),
    89: (1, 0, 1),
    92: (1, 0, 1),
    96: (1, 0, 1),
    98: (1, 0, 1),
    101: (2, 0, 2),
    102: (3, 0, 3),
    103: (1, 0, 1),
    104: (1, 0, 1),
    105: (2, 0, 2),
    109: (1, 0, 1),
    110: (1, 0, 1),
    113: (1, 0, 1),
    114: (1, 0, 1),
    115: (1, 0, 1),
    116: (1, 0, 1),
    118: (1, 0, 1),
    119: (2, 0, 2),
    123: (1, 0, 1),
    125: (1, 0, 1),
    126: (1, 0, 1),
    127: (1, 0, 1),
    129: (2, 0, 2),
    131: (1, 0, 1),
    138: (1, 0, 1),
    139: (2, 0, 2),
    142: (1, 0, 1),
    149: (1, 0, 1),
    151: (3, 0, 3),
    158: (1, 0, 1),
    167: (1, 0, 1),
    168: (1, 0, 1),
    172: (1, 0, 1),
    176: (1, 0, 1),
    180: (1, 0, 1),
    189: (1, 0, 1),
    205: (1, 0, 1),
    217: (1, 0, 1),
    239: (1, 0, 1),
    240: (2, 0, 2),
    245: (1, 0, 1),
    247: (1, 0, 1),
    250: (1, 0, 1),
    255: (1, 0, 1),
    256: (3, 0, 3),
    271: (1, 0, 1),
    278: (1, 0, 1),
    284: (1, 0, 1),
    289: (1, 0, 1),
    290: (1, 0, 1),
    292: (2, 0, 2),
    295: (1, 0, 1),
    296: (2, 0, 2),
    298: (1, 0, 1),
}
CAPTURE_2THREAD_H_TAIL = """\
# Total: 000000172 000000300 000000472
# Min Latencies: 00005 00005
# Avg Latencies: 00401 00010
# Max Latencies: 04627 00041 04627
# Histogram Overflows: 00102 00000 00102
# Histogram Overflow at cycle number:
# Thread 0: 00000 00001 00003 00004 00006 00007 00008 00013 00014 00015 00016 00017 \
00020 00023 00025 00029 00031 00032 00035 00037 00048 00064 00065 00070 00072 00077 \
00085 00088 00091 00094 00096 00097 00099 00101 00105 00106 00107 00109 00111 00112 \
00114 00115 00117 00118 00119 00121 00122 00123 00125 00126 00130 00134 00137 00139 \
00144 00145 00148 00162 00164 00168 00170 00176 00177 00178 00182 00183 00186 00193 \
00196 00197 00200 00202 00207 00213 00215 00217 00218 00219 00222 00225 00229 00234 \
00239 00241 00244 00246 00249 00250 00252 00254 00255 00256 00257 00258 00259 00261 \
00262 00264 00265 00268 00270 00272
# Thread 1:

"""


def _expand(nonzero: dict, histmax: int, ncols: int, tail: str) -> str:
    head = "# /dev/cpu_dma_latency set to 0us\n# Histogram\n"
    lines = []
    for i in range(histmax):
        v = nonzero.get(i, 0 if ncols == 1 else (0,) * ncols)
        cols = (v,) if ncols == 1 else v
        lines.append(f"{i:06d} " + "\t".join(f"{c:06d}" for c in cols) + "\n")
    return head + "".join(lines) + tail


CAPTURE_1THREAD = _expand(CAPTURE_1THREAD_NONZERO, 400, 1, CAPTURE_1THREAD_TAIL)
CAPTURE_2THREAD_H = _expand(CAPTURE_2THREAD_H_NONZERO, 300, 3, CAPTURE_2THREAD_H_TAIL)


# --------------------------------------------------------------------------- parser
def test_fixture_is_consistent_with_its_summary():
    assert sum(CAPTURE_1THREAD_NONZERO.values()) == 1869  # "# Total: 000001869"
    assert sum(v[0] for v in CAPTURE_2THREAD_H_NONZERO.values()) == 172
    assert sum(v[1] for v in CAPTURE_2THREAD_H_NONZERO.values()) == 300
    assert all(v[0] + v[1] == v[2] for v in CAPTURE_2THREAD_H_NONZERO.values())


def test_parse_real_single_thread_capture():
    r = parse_cyclictest_histogram(CAPTURE_1THREAD)
    assert isinstance(r, CyclictestResult)
    assert r.samples == 1869 + 116  # overflows are counted as samples
    assert r.overflows == 116
    assert r.histogram_max_us == 400
    assert r.min_us == 3
    assert r.max_us == 1902
    assert r.avg_us == 103
    # nearest rank 993 of 1985 (computed by expanding the buckets and sorting)
    assert r.p50_us == 46
    # ranks 1966 and 1984 lie among the 116 overflows (> 399 µs): reported as max
    assert r.p99_us == 1902
    assert r.p999_us == 1902


def test_parse_real_two_thread_histofall_capture():
    r = parse_cyclictest_histogram(CAPTURE_2THREAD_H)
    # the third (-H "all threads") column is not counted twice
    assert r.samples == 172 + 300 + 102
    assert r.overflows == 102
    assert r.min_us == 5
    assert r.max_us == 4627
    assert r.avg_us == pytest.approx((401 * 274 + 10 * 300) / 574)
    assert r.p50_us == 16  # rank 287 of 574
    assert r.p99_us == 4627 and r.p999_us == 4627


def test_parse_tolerates_surrounding_noise_and_missing_summary():
    text = (
        "WARN: stat /dev/cpu_dma_latency failed: No such file or directory\n"
        "# Histogram\n000000 000000\n000001 000003\n000002 000001\n000003 000000\n"
    )
    r = parse_cyclictest_histogram(text)
    assert r.samples == 4 and r.overflows == 0
    assert (r.min_us, r.p50_us, r.p99_us, r.max_us) == (1, 1, 2, 2)
    assert r.avg_us == pytest.approx(5 / 4)


@pytest.mark.parametrize(
    "text",
    ["", "# /dev/cpu_dma_latency set to 0us\n", "# Histogram\n000000 000000\n# Total: 0\n"],
)
def test_parse_rejects_output_without_samples(text):
    with pytest.raises(ValueError):
        parse_cyclictest_histogram(text)


# --------------------------------------------------------------------------- percentiles
def test_percentiles_hand_computed():
    # 1 µs x2, 2 µs x3, 3 µs x5: sorted 1 1 2 2 2 3 3 3 3 3
    counts = [0, 2, 3, 5]
    assert percentiles_from_histogram(counts, 0, [50, 99, 99.9]) == [2, 3, 3]
    assert percentiles_from_histogram(counts, 0, [0, 10, 20, 21, 50, 51, 100]) == [
        1,
        1,
        1,
        2,
        2,
        3,
        3,
    ]
    # mapping form gives the same
    assert percentiles_from_histogram({1: 2, 2: 3, 3: 5}, 0, [20, 21]) == [1, 2]


def test_percentiles_with_overflow():
    counts = [0, 2, 3, 5]  # 10 in range + 10 overflow = 20 samples
    assert percentiles_from_histogram(counts, 10, [25, 50, 51]) == [2, 3, math.inf]
    assert percentiles_from_histogram(counts, 10, [51], overflow_value=777) == [777]
    assert percentiles_from_histogram([0], 5, [50]) == [math.inf]


def test_percentile_999_is_exact_not_float_rounded():
    # 999 samples at 10 µs, 1 at 20 µs: p99.9 of 1000 is rank exactly 999 -> 10 µs
    # (naive 99.9 * 1000 / 100 = 999.0000000000001 would round up to rank 1000 -> 20)
    counts = [0] * 21
    counts[10], counts[20] = 999, 1
    assert percentiles_from_histogram(counts, 0, [99.9, 100]) == [10, 20]


def test_percentiles_reject_bad_input():
    with pytest.raises(ValueError):
        percentiles_from_histogram([0, 0], 0, [50])
    with pytest.raises(ValueError):
        percentiles_from_histogram([1], 0, [101])
    with pytest.raises(ValueError):
        percentiles_from_histogram([1, -1], 0, [50])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(0, 20), min_size=1, max_size=40),
    st.integers(0, 20),
    st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=5),
)
def test_percentiles_match_sorted_samples(counts, overflow, ps):
    total = sum(counts) + overflow
    if total == 0:
        return
    samples = sorted(v for v, c in enumerate(counts) for _ in range(c))
    samples += [math.inf] * overflow
    got = percentiles_from_histogram(counts, overflow, ps)
    from fractions import Fraction

    for p, g in zip(ps, got):
        rank = max(1, math.ceil(Fraction(str(p)) * total / 100))
        assert g == samples[rank - 1]


# --------------------------------------------------------------------------- command
def test_command_line():
    cmd = build_cyclictest_command("/usr/bin/cyclictest", 1.5, 1000, 80, 2000)
    assert cmd == [
        "/usr/bin/cyclictest",
        "-q",
        "-m",
        "-t1",
        "-p80",
        "-i1000",
        "-l1500",
        "-h2000",
    ]
    cmd = build_cyclictest_command("cyclictest", 1, 2000, None, 1000, cpu=3)
    assert "-p" not in " ".join(cmd) and "-l500" in cmd and cmd[-1] == "-a3"


def test_missing_binary_gives_reason(monkeypatch):
    monkeypatch.setattr(ct.shutil, "which", lambda name: None)
    assert ct.cyclictest_available() is None
    result, reason = ct.run_cyclictest_with_reason(1, 1000, 80)
    assert result is None and "rt-tests" in reason
    assert ct.run_cyclictest(1, 1000, 80) is None


def test_timeout_never_hangs(monkeypatch, tmp_path):
    fake = tmp_path / "cyclictest"
    fake.write_text("#!/bin/sh\nexec sleep 30\n")
    fake.chmod(0o755)
    monkeypatch.setattr(ct.shutil, "which", lambda name: str(fake))
    result, reason = ct.run_cyclictest_with_reason(0.1, 1000, None, timeout_margin_s=0.5)
    assert result is None and "did not finish" in reason


def test_failure_exit_gives_reason(monkeypatch, tmp_path):
    fake = tmp_path / "cyclictest"
    fake.write_text("#!/bin/sh\necho 'Unable to change scheduling policy!' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(ct.shutil, "which", lambda name: str(fake))
    result, reason = ct.run_cyclictest_with_reason(0.1, 1000, 80)
    assert result is None
    assert "status 1" in reason and "Unable to change scheduling policy" in reason


def test_fake_binary_output_is_parsed(monkeypatch, tmp_path):
    out = tmp_path / "out.txt"
    out.write_text(CAPTURE_1THREAD)
    fake = tmp_path / "cyclictest"
    fake.write_text(f"#!/bin/sh\ncat {out}\n")
    fake.chmod(0o755)
    monkeypatch.setattr(ct.shutil, "which", lambda name: str(fake))
    r = ct.run_cyclictest(0.1, 1000, 80)
    assert r is not None and r.samples == 1985 and r.command[0] == str(fake)


# --------------------------------------------------------------------------- real run
@pytest.mark.timeout(20)
def test_real_cyclictest_one_second():
    if ct.cyclictest_available() is None:
        pytest.skip("cyclictest not installed (apt package rt-tests)")
    result, reason = ct.run_cyclictest_with_reason(1.0, 1000, 80, histogram_max_us=5000)
    if result is None and "scheduling policy" in (reason or ""):
        # not permitted to use SCHED_FIFO here: measure at SCHED_OTHER instead
        result, reason = ct.run_cyclictest_with_reason(1.0, 1000, None, histogram_max_us=5000)
    assert result is not None, reason
    assert "-l1000" in result.command and "-h5000" in result.command
    # one wake-up per ms; a loaded (virtual) machine may lose a few
    assert 500 <= result.samples <= 1000
    assert 0 <= result.min_us <= result.p50_us <= result.p99_us <= result.p999_us
    assert result.p999_us <= result.max_us
    assert result.min_us <= result.avg_us <= result.max_us
    assert result.max_us < 1_000_000  # a second-long stall would not be "plausible"


def test_real_cyclictest_version_prints():
    exe = ct.cyclictest_available()
    if exe is None:
        pytest.skip("cyclictest not installed (apt package rt-tests)")
    proc = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=5)
    assert "--histogram" in proc.stdout + proc.stderr
