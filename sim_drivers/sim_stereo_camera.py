"""The simulated eye-in-hand stereo camera as a StereoCamera (docs/architecture.md "Simulation";
the thesis's ZED on the boom tip, thesis ch. 3 on P-I, Fig. 3.1).

:class:`SimStereoCamera` paces itself to ``rate_hz`` on the monotonic clock, asks its pose
source for the true camera pose and renders the pair with a
:class:`~sim_drivers.stereo_render.StereoRenderer`.  In the gateway's camera process the
pose source is the simulation's truth slot read through a SimLink; :func:`truth_pose_source`
adapts any object with a ``truth()`` method returning that record (duck-typed: this module
never imports the gateway).

The tool marker: camera and tool are both rigid on the TCP, so the marker's pose in the
camera frame is constant; the renderer takes it from the scene
(``Scene.tool_marker.T_ref_marker``, built from ``T_tcp_cam`` and ``T_tcp_tool``), not from
the truth's ``tool`` pose each frame.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from core.se3 import transform_from_pose
from drivers.stereo_types import StereoFrame
from sim_drivers.stereo_render import StereoRenderer

PoseSource = Callable[[], "tuple[int, np.ndarray] | None"]


class SimStereoCamera:
    """A StereoCamera: ``read()`` waits for the next frame slot (absolute deadlines every
    ``1/rate_hz``; a read that comes more than a period late restarts the schedule rather
    than bursting), renders the current true pose and returns a rectified
    :class:`StereoFrame` stamped with the pose's ``t_ns``.  ``read()`` returns None while
    the pose source has no pose (simulator not running yet)."""

    def __init__(
        self,
        renderer: StereoRenderer,
        pose_source: PoseSource,
        rate_hz: float,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not isinstance(renderer, StereoRenderer):
            raise TypeError(f"renderer must be a StereoRenderer, got {type(renderer).__name__}")
        if not callable(pose_source):
            raise TypeError("pose_source must be a callable returning (t_ns, T_base_cam) or None")
        if (
            isinstance(rate_hz, bool)
            or not isinstance(rate_hz, (int, float))
            or not math.isfinite(rate_hz)
            or not 0 < rate_hz <= 1000
        ):
            raise ValueError(f"rate_hz must be in (0, 1000], got {rate_hz!r}")
        self.renderer = renderer
        self.calibration = renderer.calibration
        self.rate_hz = float(rate_hz)
        self.period_ns = int(round(1e9 / self.rate_hz))
        self._pose_source = pose_source
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._next_ns: int | None = None
        self._index = 0
        self._open = False
        self._last_t_ns: int | None = None

    def open(self) -> None:
        self._open = True
        self._next_ns = self._clock_ns()
        self.renderer.reset_motion()

    def read(self) -> StereoFrame | None:
        if not self._open:
            raise RuntimeError("SimStereoCamera.read() before open() (or after close())")
        now = self._clock_ns()
        assert self._next_ns is not None
        if now < self._next_ns:
            self._sleep((self._next_ns - now) * 1e-9)
            self._next_ns += self.period_ns
        elif now - self._next_ns > self.period_ns:
            self._next_ns = now + self.period_ns
        else:
            self._next_ns += self.period_ns
        pose = self._pose_source()
        if pose is None:
            return None
        t_ns, T_base_cam = pose
        t_ns = int(t_ns)
        if self._last_t_ns is not None and t_ns <= self._last_t_ns:
            return None  # the simulation has not advanced: no new exposure
        left, right = self.renderer.render(np.asarray(T_base_cam, dtype=float), t_ns * 1e-9)
        self._last_t_ns = t_ns
        frame = StereoFrame(t_ns=t_ns, left=left, right=right, index=self._index, rectified=True)
        self._index += 1
        return frame

    def close(self) -> None:
        self._open = False


def _field(record: Any, name: str) -> Any:
    try:
        return record[name]
    except (KeyError, ValueError, IndexError, TypeError):
        raise ValueError(f"sim truth record has no field {name!r}") from None


def truth_pose_source(sim_link: Any) -> PoseSource:
    """``sim_link.truth()`` (a record with ``t_ns`` and ``camera.position`` /
    ``camera.quaternion`` (w-x-y-z) in base, or None) as a pose source.  A record with
    ``t_ns == 0`` (slot not yet written) gives None; a non-finite pose raises."""
    if not callable(getattr(sim_link, "truth", None)):
        raise TypeError(f"sim_link must have a truth() method, got {type(sim_link).__name__}")

    def pose() -> tuple[int, np.ndarray] | None:
        rec = sim_link.truth()
        if rec is None:
            return None
        t_ns = int(_field(rec, "t_ns"))
        if t_ns == 0:
            return None
        cam = _field(rec, "camera")
        p = np.asarray(_field(cam, "position"), dtype=float).reshape(-1)
        q = np.asarray(_field(cam, "quaternion"), dtype=float).reshape(-1)
        if p.size != 3 or q.size != 4 or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValueError(
                f"sim truth camera pose must be 3 + 4 finite numbers, got position {p.tolist()} quaternion {q.tolist()}"
            )
        return t_ns, transform_from_pose(p, q)

    return pose
