"""The eye-in-hand source: a stereo camera, visual odometry and marker detection.

``type: stereo_vo`` composes three parts, each its own module:

* a frame source -- ``drivers/zed_camera.py`` (UVC), ``drivers/oakd_camera.py``
  (depthai), ``drivers/euroc_sequence.py`` (a recorded image sequence), or the simulated
  camera of ``sim_drivers/sim_stereo_vo.py``;
* a VO backend behind ``drivers.stereo_types.VisualOdometry`` -- ``opencv``
  (``drivers/vo_opencv.py``, the default, permissive licence) or ``orbslam3``
  (``drivers/vo_orbslam3.py``, GPL-3.0, in a watched worker process);
* optionally the ArUco marker pipeline (``drivers/aruco_markers.py``) for the tool and the
  objects of interest, written to the ``target`` mailbox.

It runs in the camera process (DESIGN.md "Processes" 3).  Capture and tracking block for
tens of milliseconds per frame, so they run in one worker thread of that process; the
asyncio loop there only writes heartbeats and health.  Each tracked frame writes the SLAM
mailbox: ``T_vo_cam`` (the left camera in the ``vo`` frame) stamped with the frame's
acquisition time, ``valid`` false whenever tracking is not OK -- so lost tracking makes the
source unavailable to the pipeline at once.

The ``vo`` frame is the camera at VO start.  A source may know that start pose in a fixed
frame (the simulated camera knows the configured ``sim.T_base_vo`` frame, as the thesis
knows the initial pose for its coarse alignment, METHODS.md §6.1): then the first tracked
pose is anchored there.  Otherwise the anchor is the identity and ``T_base_vo`` comes from
calibrating that VO session (``cmd/calibration/*``).  After a backend reset the new
session is re-anchored to the last good pose (odometry continues, with the drift of the
gap), and the health detail says so.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from core.se3 import pose_from_transform
from drivers.base import Driver, DriverConfig, HealthState
from drivers.stereo_types import FrameSource, StereoFrame, TrackingState, VisualOdometry

_STATE_TEXT = {TrackingState.NOT_INITIALIZED: "initialising", TrackingState.OK: "tracking",
               TrackingState.RECENTLY_LOST: "tracking recently lost", TrackingState.LOST: "tracking lost"}


class MarkersConfig(BaseModel):
    """ArUco markers seen by the eye-in-hand camera (P-V): one on the tool, some on OOIs."""

    model_config = ConfigDict(extra="forbid")
    dictionary: str = "DICT_4X4_50"
    refinement: Literal["apriltag", "subpix", "contour", "none"] = "apriltag"
    size_m: float = Field(default=0.10, gt=0)            # side of the black square
    sizes_m: dict[int, float] = Field(default_factory=dict)  # per-id sizes where they differ
    tool_id: int = Field(default=0, ge=0)
    ooi_ids: list[int] = Field(default_factory=lambda: [1, 2, 3])
    average_frames: int = Field(default=10, ge=1, le=100)
    every_n_frames: int = Field(default=1, ge=1)         # detect on every n-th frame only

    @model_validator(mode="after")
    def _ids(self) -> "MarkersConfig":
        if self.tool_id in self.ooi_ids:
            raise ValueError(f"tool_id {self.tool_id} is also listed in ooi_ids {self.ooi_ids}")
        if len(set(self.ooi_ids)) != len(self.ooi_ids):
            raise ValueError(f"ooi_ids has duplicates: {self.ooi_ids}")
        bad = [k for k, v in self.sizes_m.items() if not v > 0]
        if bad:
            raise ValueError(f"sizes_m must be positive, not for ids {bad}")
        return self


class StereoVoConfig(DriverConfig):
    camera: Literal["zed", "oakd", "euroc"] = "zed"
    device: str = "/dev/video0"                 # zed: the UVC device
    resolution: str = "672x376"                 # per eye
    fps: float = Field(default=30.0, gt=0, le=120)
    calibration_file: str | None = None         # zed: SN<serial>.conf or the project's stereo YAML
    mxid: str | None = None                     # oakd: the device's id (None: the first found)
    imu: bool = True                            # oakd: stream the IMU where present
    sequence: str | None = None                 # euroc: the sequence folder (mav0/ inside)
    backend: Literal["opencv", "orbslam3"] = "opencv"
    vocabulary: str | None = None               # orbslam3: DBoW2 text vocabulary (vo train-vocabulary)
    features: int = Field(default=1000, ge=100, le=10000)
    frame_timeout_ms: float = Field(default=2000.0, gt=0)  # no frame (or no VO answer) for this long: FAULT
    markers: MarkersConfig | None = None

    @model_validator(mode="after")
    def _needs(self) -> "StereoVoConfig":
        if self.backend == "orbslam3" and not self.vocabulary:
            raise ValueError("backend orbslam3 needs `vocabulary:` (a DBoW2 text file; "
                             "make one with `hdlr-gateway vo train-vocabulary`)")
        if self.camera == "euroc" and not self.sequence:
            raise ValueError("camera euroc needs `sequence:` (a folder in EuRoC layout)")
        if self.camera == "zed" and not self.calibration_file:
            raise ValueError("camera zed needs `calibration_file:` (the factory SN<serial>.conf "
                             "or a stereo calibration YAML)")
        return self


class StereoVo(Driver):
    role: ClassVar[str] = "source"
    Config: ClassVar[type[DriverConfig]] = StereoVoConfig

    def __init__(self, config: DriverConfig, ctx) -> None:
        super().__init__(config, ctx)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._source: FrameSource | None = None
        self._vo: VisualOdometry | None = None
        self.frames = 0
        self.tracked = 0
        self.lost = 0
        self.samples = 0
        self.target_count = 0
        self.anchor = np.eye(4)       # T_vo_session: this VO session's origin in the vo frame
        self.last_good: np.ndarray | None = None
        self._needs_anchor = True
        self._last_frame_mono = 0.0

    # -- the parts (subclasses replace the source) ----------------------------------------
    def make_source(self) -> FrameSource:
        c = self.config
        if c.camera == "zed":
            from drivers.zed_camera import ZedCamera

            return ZedCamera(device=c.device, resolution=c.resolution, fps=c.fps, calibration_file=c.calibration_file)
        if c.camera == "oakd":
            from drivers.oakd_camera import OakdCamera

            return OakdCamera(mxid=c.mxid, resolution=c.resolution, fps=c.fps, imu=c.imu)
        from drivers.euroc_sequence import EurocSequence

        return EurocSequence(c.sequence)

    def initial_pose(self, frame: StereoFrame) -> np.ndarray | None:
        """The camera's pose in the vo frame at the first tracked frame, where the source knows it."""
        return None

    def live_clock(self) -> bool:
        """Whether frame stamps are on this machine's monotonic clock (a recording's are not)."""
        return self.config.camera != "euroc"

    def make_backend(self, K: np.ndarray, baseline_m: float, width: int, height: int) -> VisualOdometry:
        c = self.config
        if c.backend == "orbslam3":
            from drivers.vo_orbslam3 import Orbslam3VO

            return Orbslam3VO(K, baseline_m, width, height, c.vocabulary, frame_timeout_s=c.frame_timeout_ms / 1e3)
        from drivers.vo_opencv import OpenCvStereoVO

        return OpenCvStereoVO(K, baseline_m, width, height, n_features=c.features)

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        source = self.make_source()
        await asyncio.to_thread(source.open)  # raises a clear error if the camera is wrong
        try:
            calib = source.calibration
            self._rectifier = calib.rectifier()
            K = self._rectifier.K_rect
            # poses of the rectified left camera map back to the physical one through R_left
            self._T_rect_cam = np.eye(4)
            self._T_rect_cam[:3, :3] = self._rectifier.R_left
            self._vo = self.make_backend(K, self._rectifier.baseline_m, int(calib.width), int(calib.height))
            self._markers = self._make_markers(K) if self.config.markers is not None else None
        except BaseException:
            source.close()
            raise
        self._source = source
        self._stop.clear()
        self.set_health(HealthState.STARTING, "waiting for the first frame")
        self._last_frame_mono = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"driver-{self.name}", daemon=True)
        self._thread.start()

    async def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
        for part in (self._vo, self._source):
            if part is not None:
                try:
                    part.close()
                except Exception as exc:
                    self.ctx.logger.warning("%s: closing %s: %s", self.name, type(part).__name__, exc)
        self._vo = self._source = None
        self.set_health(HealthState.STOPPED, "stopped")

    def health(self):
        h = self._health
        h.counters.update(frames=self.frames, tracked=self.tracked, lost=self.lost)
        if self._thread is not None and self._thread.is_alive() and h.state in (HealthState.OK, HealthState.DEGRADED):
            silent = time.monotonic() - self._last_frame_mono
            if silent * 1e3 > self.config.frame_timeout_ms:
                h.state, h.detail = HealthState.FAULT, f"no frame for {silent:.1f} s"
        return h

    # -- the worker thread ----------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self._source.read()
            except Exception as exc:  # the camera went away: a health state, then try again
                self._health.errors += 1
                self.set_health(HealthState.FAULT, f"camera: {type(exc).__name__}: {exc}")
                self._stop.wait(0.5)
                continue
            if frame is None:
                if not self.live_clock():
                    self.set_health(HealthState.DEGRADED, f"sequence ended after {self.frames} frames")
                    return
                continue
            try:
                self._process(frame)
            except Exception as exc:
                self._health.errors += 1
                self.set_health(HealthState.FAULT, f"frame {frame.index}: {type(exc).__name__}: {exc}")

    def _process(self, frame: StereoFrame) -> None:
        self.frames += 1
        self._last_frame_mono = time.monotonic()
        now = self.ctx.clock_ns()
        t_ns = int(frame.t_ns) if self.live_clock() else now
        left, right = (frame.left, frame.right) if frame.rectified else self._rectifier.rectify(frame.left, frame.right)
        result = self._vo.track(left, right, t_ns / 1e9)
        ok = result.state == TrackingState.OK and result.T_vo_cam is not None
        if ok:
            T_session_cam = self._T_rect_cam.T @ result.T_vo_cam @ self._T_rect_cam
            if self._needs_anchor:
                known = self.initial_pose(frame)
                if known is not None and self.last_good is None:
                    self.anchor = known @ np.linalg.inv(T_session_cam)
                elif self.last_good is not None:
                    self.anchor = self.last_good @ np.linalg.inv(T_session_cam)
                self._needs_anchor = False
            T_vo_cam = self.anchor @ T_session_cam
            self.last_good = T_vo_cam
            self.tracked += 1
            p, q = pose_from_transform(T_vo_cam)
        else:
            if result.state == TrackingState.NOT_INITIALIZED and self.last_good is not None:
                self._needs_anchor = True  # the backend started a new session: re-anchor it
            self.lost += int(result.state in (TrackingState.LOST, TrackingState.RECENTLY_LOST))
            T = self.last_good if self.last_good is not None else np.eye(4)
            p, q = pose_from_transform(T)
        self.samples += 1
        self.ctx.output.write(t_ns, ok, position=p, quaternion=q, quality=float(result.quality),
                              latency_ns=max(0, now - t_ns), count=self.samples)
        detail = _STATE_TEXT[result.state] + (f": {result.detail}" if result.detail else "")
        self.set_health(HealthState.OK if ok else HealthState.DEGRADED, detail, last_sample_ns=now)
        if self._markers is not None and self.frames % self.config.markers.every_n_frames == 0:
            self._update_markers(left, t_ns)

    # -- markers -----------------------------------------------------------------------------
    def _make_markers(self, K: np.ndarray) -> Any:
        from drivers.aruco_markers import MarkerDetector, TargetEstimator

        m = self.config.markers
        detector = MarkerDetector(K, np.zeros(5), dictionary=m.dictionary, refinement=m.refinement,
                                  marker_sizes={int(k): float(v) for k, v in m.sizes_m.items()},
                                  default_size_m=m.size_m)
        estimator = TargetEstimator(m.tool_id, list(m.ooi_ids), window=m.average_frames)
        return detector, estimator

    def _update_markers(self, left: np.ndarray, t_ns: int) -> None:
        detector, estimator = self._markers
        estimator.update(detector.detect(left), t_ns)
        writer = self.ctx.extras.get("target")
        if writer is None:
            return
        msg = estimator.to_message(t_ns)
        self.target_count += 1
        writer(msg, self.target_count)
