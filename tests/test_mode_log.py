"""gateway/runtime/mode_log.py: mode and HALT-reason changes in the log, rate-limited."""

from __future__ import annotations

import logging

import numpy as np

from core.pipeline import HALT_ENCODERS, HALT_NO_VISUAL, HALT_OUTPUT_PATH
from gateway.ipc.records import MODE_CODE
from gateway.runtime.mode_log import ModeLog

REC = np.dtype([("t_ns", "i8"), ("mode", "u1"), ("halt_mask", "u1")])
MS = 1_000_000


def recs(*ticks: tuple[int, str, int]) -> np.ndarray:
    return np.array([(t * MS, MODE_CODE[m], h) for t, m, h in ticks], dtype=REC)


def lines(caplog) -> list[tuple[int, str]]:
    return [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "test.mode"]


def test_each_change_is_logged_once_with_its_halt_reasons(caplog):
    caplog.set_level(logging.INFO, logger="test.mode")
    ml = ModeLog(logging.getLogger("test.mode"))
    ml.on_telemetry(recs((0, "MARKER_ONLY", 0), (1, "MARKER_ONLY", 0), (2, "FUSED", 0)))
    ml.on_telemetry(recs((3, "FUSED", 0), (4, "HALT", HALT_ENCODERS)))
    # the reasons change while the mode stays HALT: a line of its own
    ml.on_telemetry(recs((5, "HALT", HALT_ENCODERS | HALT_OUTPUT_PATH), (6, "HALT", HALT_ENCODERS | HALT_OUTPUT_PATH)))
    ml.on_telemetry(recs())
    ml.on_telemetry(recs((7, "FUSED", 0)))
    assert lines(caplog) == [
        (logging.INFO, "mode start -> MARKER_ONLY"),
        (logging.INFO, "mode MARKER_ONLY -> FUSED"),
        (logging.WARNING, "mode FUSED -> HALT (joint encoders invalid or stale)"),
        (
            logging.WARNING,
            "mode HALT (joint encoders invalid or stale) -> HALT (joint encoders invalid or stale, "
            "valve output path down)",
        ),
        (logging.INFO, "mode HALT (joint encoders invalid or stale, valve output path down) -> FUSED"),
    ]


def test_a_flapping_mode_is_rate_limited_and_the_rest_counted(caplog):
    caplog.set_level(logging.INFO, logger="test.mode")
    ml = ModeLog(logging.getLogger("test.mode"), burst=3, window_s=1.0)
    flapping = [(t, "HALT" if t % 2 else "FUSED", HALT_NO_VISUAL if t % 2 else 0) for t in range(100)]
    ml.on_telemetry(recs(*flapping))  # 100 changes (the first from "start") within 0.1 s
    assert len(lines(caplog)) == 3
    ml.on_telemetry(recs((1200, "HALT", HALT_NO_VISUAL)))  # after the window, no change (t 99 was HALT)
    assert lines(caplog)[-1] == (logging.WARNING, "97 more mode changes in 1 s were left out of the log")
    ml.on_telemetry(recs((1300, "FUSED", 0)))  # a new window logs again, from the true last mode
    assert lines(caplog)[-1] == (logging.INFO, "mode HALT (no visual TCP source available) -> FUSED")
    assert len(lines(caplog)) == 5
