"""Every change of the gateway's mode or of its HALT reasons, written to the log (the journal).

The first question after a machine stopped is "why did it HALT, and when?"; the health key
answers it only while someone is watching.  The io process passes each batch of telemetry
records (one per core tick) through ``ModeLog``, which finds the ticks where the mode or
the HALT mask changed and logs them: entering HALT as a WARNING with its reasons, the rest
at INFO.  A flapping mode must not flood the journal: at most ``burst`` lines per
``window_s`` of tick time, then one line saying how many were left out.
"""

from __future__ import annotations

import logging

import numpy as np

from gateway.ipc.records import MODES, halt_reason_names

HALT_CODE = MODES.index("HALT")


def _describe(mode: int, halt_mask: int) -> str:
    if mode == HALT_CODE:
        return f"HALT ({', '.join(halt_reason_names(halt_mask)) or 'no reason given'})"
    return MODES[mode]


class ModeLog:
    def __init__(self, logger: logging.Logger, burst: int = 10, window_s: float = 10.0) -> None:
        self.log = logger
        self.burst = burst
        self.window_ns = int(window_s * 1e9)
        self._last: tuple[int, int] | None = None
        self._window_start_ns: int | None = None
        self._lines_in_window = 0
        self._left_out = 0

    def on_telemetry(self, recs: np.ndarray) -> None:
        """``recs``: telemetry records in tick order (fields ``t_ns``, ``mode``, ``halt_mask``)."""
        if len(recs) == 0:
            return
        modes = recs["mode"].astype(np.int64)
        masks = recs["halt_mask"].astype(np.int64)
        key = (modes << 32) | masks
        before = np.empty_like(key)
        before[1:] = key[:-1]
        before[0] = -1 if self._last is None else (self._last[0] << 32) | self._last[1]
        for i in np.flatnonzero(key != before):
            self._changed(int(recs["t_ns"][i]), int(modes[i]), int(masks[i]))
        self._close_window_if_over(int(recs["t_ns"][-1]))

    def _close_window_if_over(self, t_ns: int) -> None:
        if self._window_start_ns is not None and t_ns - self._window_start_ns >= self.window_ns:
            if self._left_out:
                self.log.warning(
                    "%d more mode changes in %.0f s were left out of the log", self._left_out, self.window_ns / 1e9
                )
            self._window_start_ns, self._lines_in_window, self._left_out = None, 0, 0

    def _changed(self, t_ns: int, mode: int, mask: int) -> None:
        self._close_window_if_over(t_ns)
        if self._window_start_ns is None:
            self._window_start_ns = t_ns
        was = "start" if self._last is None else _describe(*self._last)
        self._last = (mode, mask)
        if self._lines_in_window >= self.burst:
            self._left_out += 1
            return
        self._lines_in_window += 1
        level = logging.WARNING if mode == HALT_CODE else logging.INFO
        self.log.log(level, "mode %s -> %s", was, _describe(mode, mask))
