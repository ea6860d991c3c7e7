"""A plain-text progress bar for long offline work (calibration, replay, reports)."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, TextIO

import numpy as np


class ProgressBar:
    """A plain-text progress bar on a terminal stream (carriage return, no dependency).

    Methods report progress as ``progress(fraction)`` or ``progress(done, total)``; both are
    accepted, and a trailing message, if any, is shown after the bar.
    """

    WIDTH = 30

    def __init__(self, label: str, stream: TextIO | None = None, min_interval_s: float = 0.1) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.min_interval_s = min_interval_s
        self._last = -math.inf
        self._shown = False
        self._start = time.monotonic()

    def __call__(self, *args: Any, **kwargs: Any) -> None:
        numbers = [a for a in args if isinstance(a, (int, float, np.integer, np.floating)) and not isinstance(a, bool)]
        words = [str(a) for a in args if isinstance(a, str)]
        if len(numbers) >= 2 and numbers[1]:
            fraction = float(numbers[0]) / float(numbers[1])
        elif numbers:
            fraction = float(numbers[0])
        else:
            fraction = float(kwargs.get("fraction", 0.0))
        fraction = min(max(fraction if math.isfinite(fraction) else 0.0, 0.0), 1.0)
        now = time.monotonic()
        if fraction < 1.0 and now - self._last < self.min_interval_s:
            return
        self._last = now
        filled = int(round(fraction * self.WIDTH))
        bar = "#" * filled + "-" * (self.WIDTH - filled)
        text = f"\r{self.label} [{bar}] {100 * fraction:5.1f}% {now - self._start:6.1f} s"
        # padded: a shorter message must overwrite the longer one before it
        text += " " + (" ".join(words)[:40]).ljust(40)
        self.stream.write(text)
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown:
            self(1.0)
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False
