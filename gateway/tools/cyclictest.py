"""Measure the machine's scheduling latency with rt-tests' ``cyclictest``.

The gateway uses it as a commissioning check (is this kernel/BIOS/IRQ setup good enough for
a 1 kHz SCHED_FIFO loop?).  ``cyclictest`` is run as::

    cyclictest -q -m -t1 -p<prio> -i<interval_us> -l<loops> -h<histmax_us> [-a<cpu>]

* ``-q``           quiet: no live status lines, only the final report
* ``-m``           mlockall, as the core loop does
* ``-t1``          one measurement thread (the core loop is one thread)
* ``-p<prio>``     SCHED_FIFO priority; left out when ``priority is None`` (SCHED_OTHER)
* ``-i<us>``       wake-up interval (1000 µs for the 1 kHz loop)
* ``-l<loops>``    number of wake-ups = seconds * 1e6 / interval (exact, unlike ``-D``,
                   which takes whole seconds)
* ``-h<us>``       print a latency histogram with one line per µs up to ``histmax_us`` and
                   count the rest as overflows

With ``-h`` cyclictest prints (rt-tests 2.x)::

    # /dev/cpu_dma_latency set to 0us
    # Histogram
    000000 000000
    000001 000012          <- latency in µs, count (tab-separated columns per thread)
    ...
    # Total: 000001869     <- samples inside the histogram (overflows not included)
    # Min Latencies: 00003
    # Avg Latencies: 00103
    # Max Latencies: 01902
    # Histogram Overflows: 00116
    # Histogram Overflow at cycle number:
    # Thread 0: 00002 00032 ...

Bucket ``i`` holds latencies in [i, i+1) µs.  ``-H`` (histofall) adds one summary column
(and one more value on the Total/Max/Overflows lines); the parser accepts both.  The apt
package is ``rt-tests``.
"""

from __future__ import annotations

import logging
import math
import shutil
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction

__all__ = [
    "CyclictestResult",
    "build_cyclictest_command",
    "cyclictest_available",
    "parse_cyclictest_histogram",
    "percentiles_from_histogram",
    "run_cyclictest",
    "run_cyclictest_with_reason",
]

log = logging.getLogger(__name__)

DEFAULT_HISTOGRAM_MAX_US = 10_000


@dataclass
class CyclictestResult:
    """Latency of timer wake-ups, µs.

    ``samples`` counts every wake-up, overflows included.  A percentile that falls among
    the overflows (beyond ``histogram_max_us``) is reported as ``max_us``, an upper bound:
    ``overflows`` says whether that happened.
    """

    samples: int
    p50_us: float
    p99_us: float
    p999_us: float
    max_us: float
    min_us: float
    avg_us: float
    overflows: int = 0
    histogram_max_us: int | None = None
    command: list[str] = field(default_factory=list)


def percentiles_from_histogram(
    counts_by_us: Sequence[int] | Mapping[int, int],
    overflow: int,
    percentiles: Iterable[float],
    overflow_value: float = math.inf,
) -> list[float]:
    """Nearest-rank percentiles of integer-µs latencies given as a histogram.

    ``counts_by_us[i]`` is the number of samples of ``i`` µs (a sequence indexed by µs, or
    a mapping µs -> count); ``overflow`` samples lie beyond the last bucket.  The p-th
    percentile is the smallest value with at least ``ceil(p/100 * N)`` samples at or
    below it (N includes the overflows; rank at least 1).  A rank among the overflows
    yields ``overflow_value``.  Raises ``ValueError`` for an empty histogram or p outside
    [0, 100].
    """
    if isinstance(counts_by_us, Mapping):
        buckets = sorted((int(k), int(v)) for k, v in counts_by_us.items())
    else:
        buckets = [(i, int(c)) for i, c in enumerate(counts_by_us)]
    if overflow < 0 or any(c < 0 for _, c in buckets):
        raise ValueError("histogram counts must be non-negative")
    in_hist = sum(c for _, c in buckets)
    total = in_hist + int(overflow)
    if total == 0:
        raise ValueError("empty histogram: no samples")
    ranks: list[int] = []
    for p in percentiles:
        frac = Fraction(str(p))  # exact: 99.9 is 999/10, not 99.90000000000000568
        if not 0 <= frac <= 100:
            raise ValueError(f"percentile {p} outside [0, 100]")
        ranks.append(max(1, math.ceil(frac * total / 100)))
    out: list[float] = []
    for rank in ranks:
        if rank > in_hist:
            out.append(overflow_value)
            continue
        cumulative = 0
        for value, count in buckets:
            cumulative += count
            if cumulative >= rank:
                out.append(float(value))
                break
    return out


def _numbers(text: str) -> list[int]:
    out = []
    for tok in text.split():
        try:
            out.append(int(tok))
        except ValueError:
            break  # e.g. "# 00045 others" after the cycle numbers
    return out


def parse_cyclictest_histogram(text: str) -> CyclictestResult:
    """Parse the output of ``cyclictest -h<N>`` (or ``-H<N>``); pure.

    Several threads are merged: counts summed, min of minimums, max of maximums, average
    weighted by each thread's samples.  Raises ``ValueError`` if no histogram or no
    samples are found.
    """
    rows: list[list[int]] = []
    bucket_index: list[int] = []
    summary: dict[str, list[int]] = {}
    seen_histogram = False
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if body.startswith("Histogram") and ":" not in body:
                seen_histogram = True
                continue
            key, sep, rest = body.partition(":")
            if sep and key in (
                "Total",
                "Min Latencies",
                "Avg Latencies",
                "Max Latencies",
                "Histogram Overflows",
            ):
                summary[key] = _numbers(rest)
            continue
        parts = line.split()
        if not parts or not parts[0].isdigit():
            continue  # e.g. a "T: 0 (...)" status line or a warning
        try:
            values = [int(p) for p in parts]
        except ValueError:
            continue
        if len(values) < 2:
            continue
        seen_histogram = True
        bucket_index.append(values[0])
        rows.append(values[1:])
    if not seen_histogram or not rows:
        raise ValueError("no cyclictest histogram found (was cyclictest run with -h?)")

    ncols = min(len(r) for r in rows)
    nthreads = ncols
    if "Min Latencies" in summary and summary["Min Latencies"]:
        nthreads = min(ncols, len(summary["Min Latencies"]))
    # With -H the extra last column is the sum of the threads: use the threads only.
    counts: dict[int, int] = {}
    per_thread_hist = [0] * nthreads
    for idx, row in zip(bucket_index, rows):
        c = sum(row[:nthreads])
        counts[idx] = counts.get(idx, 0) + c
        for j in range(nthreads):
            per_thread_hist[j] += row[j]
    histogram_max_us = max(bucket_index) + 1

    over_list = summary.get("Histogram Overflows", [])[:nthreads]
    overflows = sum(over_list) if over_list else 0
    in_hist = sum(counts.values())
    samples = in_hist + overflows
    if samples == 0:
        raise ValueError("cyclictest histogram holds no samples")

    nonzero = [k for k, v in counts.items() if v]
    mins = summary.get("Min Latencies", [])[:nthreads]
    maxs = summary.get("Max Latencies", [])[:nthreads]
    avgs = summary.get("Avg Latencies", [])[:nthreads]
    min_us = float(min(mins)) if mins else float(min(nonzero) if nonzero else histogram_max_us)
    if maxs:
        max_us = float(max(maxs))
    elif overflows:
        max_us = float(histogram_max_us)  # only known to be beyond the histogram
    else:
        max_us = float(max(nonzero))
    if avgs and len(avgs) == nthreads:
        per_thread_samples = [per_thread_hist[j] + (over_list[j] if j < len(over_list) else 0) for j in range(nthreads)]
        weight = sum(per_thread_samples)
        if weight:
            avg_us = sum(a * n for a, n in zip(avgs, per_thread_samples)) / weight
        else:
            avg_us = float(sum(avgs)) / len(avgs)
    else:  # estimate from the buckets (overflows counted at the histogram edge)
        avg_us = (sum(k * v for k, v in counts.items()) + overflows * histogram_max_us) / samples

    p50, p99, p999 = percentiles_from_histogram(counts, overflows, [50, 99, 99.9], overflow_value=max_us)
    return CyclictestResult(
        samples=samples,
        p50_us=p50,
        p99_us=p99,
        p999_us=p999,
        max_us=max_us,
        min_us=min_us,
        avg_us=float(avg_us),
        overflows=overflows,
        histogram_max_us=histogram_max_us,
    )


def cyclictest_available() -> str | None:
    """Path of the ``cyclictest`` executable (apt package ``rt-tests``), or ``None``."""
    return shutil.which("cyclictest")


def build_cyclictest_command(
    executable: str,
    seconds: float,
    interval_us: int,
    priority: int | None,
    histogram_max_us: int = DEFAULT_HISTOGRAM_MAX_US,
    cpu: int | None = None,
) -> list[str]:
    loops = max(1, round(seconds * 1_000_000 / interval_us))
    cmd = [executable, "-q", "-m", "-t1"]
    if priority is not None:
        cmd.append(f"-p{int(priority)}")
    cmd += [f"-i{int(interval_us)}", f"-l{loops}", f"-h{int(histogram_max_us)}"]
    if cpu is not None:
        cmd.append(f"-a{int(cpu)}")
    return cmd


def run_cyclictest_with_reason(
    seconds: float,
    interval_us: int,
    priority: int | None,
    timeout_margin_s: float = 5,
    histogram_max_us: int = DEFAULT_HISTOGRAM_MAX_US,
    cpu: int | None = None,
) -> tuple[CyclictestResult | None, str | None]:
    """Run cyclictest; ``(result, None)`` or ``(None, reason)``.  Never hangs or raises."""
    if seconds <= 0 or interval_us <= 0:
        return None, f"invalid run: seconds={seconds}, interval_us={interval_us}"
    exe = cyclictest_available()
    if exe is None:
        return None, "cyclictest not found on PATH (install the rt-tests package)"
    cmd = build_cyclictest_command(exe, seconds, interval_us, priority, histogram_max_us, cpu)
    timeout = seconds + timeout_margin_s
    try:
        proc = subprocess.run(
            cmd,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            errors="replace",
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return None, f"cyclictest did not finish within {timeout:.1f} s (killed): {' '.join(cmd)}"
    except OSError as exc:
        return None, f"cyclictest could not be started ({exc}): {' '.join(cmd)}"
    stderr = " ".join(proc.stderr.split())[-500:]
    if proc.returncode != 0:
        return None, (f"cyclictest exited with status {proc.returncode}: {stderr or 'no message'} ({' '.join(cmd)})")
    try:
        result = parse_cyclictest_histogram(proc.stdout)
    except ValueError as exc:
        return None, f"cyclictest output not understood ({exc}); stderr: {stderr or '-'}"
    result.command = cmd
    return result, None


def run_cyclictest(
    seconds: float,
    interval_us: int,
    priority: int | None,
    timeout_margin_s: float = 5,
    histogram_max_us: int = DEFAULT_HISTOGRAM_MAX_US,
    cpu: int | None = None,
) -> CyclictestResult | None:
    """Run cyclictest and parse its histogram; ``None`` (reason logged) on failure."""
    result, reason = run_cyclictest_with_reason(seconds, interval_us, priority, timeout_margin_s, histogram_max_us, cpu)
    if result is None:
        log.warning("cyclictest: %s", reason)
    return result
