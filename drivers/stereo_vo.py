"""The eye-in-hand source: a stereo camera, visual odometry and marker detection.

``type: stereo_vo`` composes three parts, each its own module:

* a camera plug-in (``camera: {type: ...}``, :class:`drivers.stereo_types.StereoCamera`) --
  ``zed`` (``drivers/zed_camera.py``, UVC), ``oakd`` (``drivers/oakd_camera.py``, depthai),
  ``euroc`` (``drivers/euroc_sequence.py``, a recorded image sequence), ``sim`` (the
  rendered camera of ``sim_drivers/sim_stereo_vo.py``), or a third party's through the
  ``hdlr_gateway.cameras`` entry-point group;
* a VO backend plug-in (``backend: {type: ...}``, :class:`drivers.stereo_types.VoBackend`)
  -- ``opencv`` (``drivers/vo_opencv.py``, the default, permissive licence) or ``orbslam3``
  (``drivers/vo_orbslam3.py``, GPL-3.0, in a watched worker process), or a third party's
  through ``hdlr_gateway.vo_backends``;
* optionally the ArUco marker pipeline (``drivers/aruco_markers.py``) for the tool and the
  objects of interest, written to the ``target`` mailbox.

It runs in the camera process (docs/architecture.md "Processes" 3).  Capture and tracking block for
tens of milliseconds per frame, so they run in one worker thread of that process; the
asyncio loop there only writes heartbeats and health.  Each tracked frame writes the SLAM
mailbox: ``T_vo_cam`` (the left camera in the ``vo`` frame) stamped with the frame's
acquisition time, ``valid`` false whenever tracking is not OK -- so lost tracking makes the
source unavailable to the pipeline at once.

The ``vo`` frame is the frame ``sources.slam.extrinsics.T_base_world`` names.  Each VO
session (the start, and every backend restart or reset) has its own origin; the driver
anchors it in the vo frame at its first tracked pose: where the joint encoders and the
extrinsics predict the camera to be (the coarse alignment from the known pose of
docs/methods.md §6.1; good to the kinematic model's few centimetres, within the pipeline's
plausibility bound), else at the last good pose (odometry continues, with the drift of
the gap).  The simulated camera anchors its first session at the true start pose.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, PrivateAttr, model_validator

from core.se3 import pose_from_transform
from drivers.base import DriverConfig, HealthState, PoseSource, StrictModel
from drivers.stereo_types import (
    CameraConfig,
    StereoCamera,
    StereoFrame,
    TrackingState,
    VoBackend,
    VoBackendConfig,
    VoSetup,
)

_STATE_TEXT = {
    TrackingState.NOT_INITIALIZED: "initialising",
    TrackingState.OK: "tracking",
    TrackingState.RECENTLY_LOST: "tracking recently lost",
    TrackingState.LOST: "tracking lost",
}


class MarkersConfig(StrictModel):
    """ArUco markers seen by the eye-in-hand camera (P-V): one on the tool, some on OOIs."""

    dictionary: str = "DICT_4X4_50"
    refinement: Literal["apriltag", "edge", "subpix", "contour", "none"] = "apriltag"
    size_m: float = Field(default=0.10, gt=0)  # side of the black square
    sizes_m: dict[int, float] = Field(default_factory=dict)  # per-id sizes where they differ
    tool_id: int = Field(default=0, ge=0)
    ooi_ids: list[int] = Field(default_factory=lambda: [1, 2, 3])
    average_frames: int = Field(default=10, ge=1, le=100)
    every_n_frames: int = Field(default=1, ge=1)  # detect on every n-th frame only
    max_age_ms: float = Field(default=200.0, gt=0)  # a marker unseen this long is not valid

    @model_validator(mode="after")
    def _ids(self) -> MarkersConfig:
        if self.tool_id in self.ooi_ids:
            raise ValueError(f"tool_id {self.tool_id} is also listed in ooi_ids {self.ooi_ids}")
        if len(set(self.ooi_ids)) != len(self.ooi_ids):
            raise ValueError(f"ooi_ids has duplicates: {self.ooi_ids}")
        bad = [k for k, v in self.sizes_m.items() if not v > 0]
        if bad:
            raise ValueError(f"sizes_m must be positive, not for ids {bad}")
        return self


class PreviewConfig(StrictModel):
    """The camera preview for the cabin UI (``camera/left/jpeg``): the left rectified image
    with the detected markers drawn, as a JPEG, at a low rate (encoding costs a few ms)."""

    enabled: bool = True
    rate_hz: float = Field(default=2.0, gt=0, le=15)
    quality: int = Field(default=70, ge=10, le=95)
    scale: float = Field(default=0.5, gt=0, le=1.0)  # of the image's width and height


class StereoVoConfig(DriverConfig):
    """``type: stereo_vo``: a camera plug-in, a VO backend plug-in, and the markers.

    ``camera`` and ``backend`` are blocks with a ``type:`` naming the plug-in
    (``drivers.registry.CAMERAS`` / ``VO_BACKENDS``), each validated by that plug-in's own
    ``Config``, so a third-party camera brings its own keys."""

    camera: dict[str, Any]
    backend: dict[str, Any] = Field(default_factory=lambda: {"type": "opencv"})
    # Image regions rigid with the camera (the tool, the boom tip) in pixels of the rectified
    # images: polygons [[u, v], ...]; features there would vote for "no motion".
    static_mask: dict[Literal["left", "right"], list[list[tuple[float, float]]]] | None = None
    frame_timeout_ms: float = Field(default=2000.0, gt=0)  # no frame (or no VO answer) for this long: FAULT
    markers: MarkersConfig | None = None
    preview: PreviewConfig = Field(default_factory=PreviewConfig)
    _camera_config: Any = PrivateAttr(default=None)
    _backend_config: Any = PrivateAttr(default=None)

    @model_validator(mode="before")
    @classmethod
    def _blocks(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key in ("camera", "backend"):
                if isinstance(data.get(key), str):
                    raise ValueError(
                        f"{key}: expected a block like {{type: {data[key]}, ...}} holding that {key}'s own "
                        f"options (device, resolution, vocabulary, ...), got the bare name {data[key]!r}"
                    )
        return data

    @model_validator(mode="after")
    def _plugins(self) -> StereoVoConfig:
        from drivers.registry import CAMERAS, VO_BACKENDS, validate_plugin_block

        self._camera_config, camera_problems = validate_plugin_block(CAMERAS, self.camera, "camera")
        self._backend_config, backend_problems = validate_plugin_block(VO_BACKENDS, self.backend, "backend")
        if camera_problems or backend_problems:
            raise ValueError("; ".join(camera_problems + backend_problems))
        return self

    @property
    def camera_config(self) -> CameraConfig:
        return self._camera_config

    @property
    def backend_config(self) -> VoBackendConfig:
        return self._backend_config


def render_preview(
    image: np.ndarray,
    detections: list[tuple[int, np.ndarray]],
    markers: MarkersConfig | None,
    scale: float,
    quality: int,
) -> tuple[bytes, tuple[int, int]]:
    """``image`` (grey or BGR) scaled by ``scale``, the markers' outlines and ids drawn on it,
    as JPEG bytes, and the JPEG's (width, height)."""
    import cv2

    colour = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    if scale != 1.0:
        colour = cv2.resize(colour, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    tool = markers.tool_id if markers is not None else None
    oois = set(markers.ooi_ids) if markers is not None else set()
    for marker_id, corners in detections:
        bgr = (80, 220, 80) if marker_id == tool else (0, 160, 255) if marker_id in oois else (160, 160, 160)
        pts = np.round(np.asarray(corners, dtype=float) * scale).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(colour, [pts], True, bgr, 2, cv2.LINE_AA)
        cv2.circle(colour, tuple(int(v) for v in pts[0, 0]), 3, bgr, -1)  # the first corner: the orientation
        org = tuple(int(v) for v in pts[:, 0].min(axis=0) - (0, 4))
        cv2.putText(colour, str(marker_id), org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, bgr, 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), (int(colour.shape[1]), int(colour.shape[0]))


class StereoVo(PoseSource):
    role: ClassVar[str] = "source"
    Config: ClassVar[type[DriverConfig]] = StereoVoConfig
    config: StereoVoConfig

    def __init__(self, config: DriverConfig, ctx) -> None:
        super().__init__(config, ctx)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._source: StereoCamera | None = None
        self._vo: VoBackend | None = None
        self.frames = 0
        self.tracked = 0
        self.lost = 0
        self.samples = 0
        self.target_count = 0
        self.anchors = 0
        self._backend_sessions: int | None = None
        self.anchor = np.eye(4)  # T_vo_session: this VO session's origin in the vo frame
        self.last_good: np.ndarray | None = None
        self._needs_anchor = True
        self._last_frame_mono = 0.0
        self.previews = 0
        self._next_preview = 0.0
        self._detections: list[tuple[int, np.ndarray]] = []  # (id, corners (4, 2)) of the last detection
        self._predicted_prev: np.ndarray | None = None  # the kinematic camera pose at the previous frame

    @property
    def camera(self) -> StereoCamera:
        """The open camera (between start() and stop())."""
        if self._source is None:
            raise RuntimeError(f"{self.name}: the camera is not open")
        return self._source

    @property
    def vo(self) -> VoBackend:
        """The running VO backend (between start() and stop())."""
        if self._vo is None:
            raise RuntimeError(f"{self.name}: the VO backend is not running")
        return self._vo

    # -- the parts: plug-ins named by the config ---------------------------------------------
    def make_source(self) -> StereoCamera:
        from drivers.registry import CAMERAS

        camera = self.config.camera_config
        return CAMERAS.load(camera.type).from_config(camera, self.ctx)

    def make_backend(self, setup: VoSetup) -> VoBackend:
        from drivers.registry import VO_BACKENDS

        backend = self.config.backend_config
        return VO_BACKENDS.load(backend.type).from_config(backend, setup)

    def anchor_pose(self, frame: StereoFrame, first: bool) -> np.ndarray | None:
        """Where the camera is in the vo frame at ``frame``, to anchor a new VO session there.
        The first session: where the camera itself knows it is (the simulation's truth), else
        like every later one: the kinematic prediction ``T_base_world⁻¹ · T_base_tcp(q) ·
        T_tcp_sensor`` from the joint encoders and the extrinsics (``ctx.predict_camera_pose``)
        -- the coarse alignment from the known pose of docs/methods.md §6.1, within the
        kinematic model's few centimetres.  None: no prediction (then the last good pose, or
        at the very start the identity)."""
        if first and self._source is not None:
            known = self._source.known_pose(frame)
            if known is not None:
                return known
        predict = self.ctx.predict_camera_pose
        return predict(int(frame.t_ns)) if predict is not None and self.live_clock() else None

    def live_clock(self) -> bool:
        """Whether frame stamps are on this machine's monotonic clock (a recording's are not)."""
        return self._source is None or type(self._source).live_clock

    def static_mask(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Left/right masks of the regions rigid with the camera: the config's ``static_mask``
        polygons, else what the camera knows of itself (the simulated tool plate)."""
        polygons = self.config.static_mask
        if not polygons:
            return self._source.rigid_regions() if self._source is not None else None
        import cv2

        masks = []
        for side in ("left", "right"):
            m = np.zeros((height, width), np.uint8)
            for poly in polygons.get(side, polygons.get("left", [])):
                cv2.fillPoly(m, [np.round(np.asarray(poly, float)).astype(np.int32)], 1)
            masks.append(m)
        return masks[0], masks[1]

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        source = self.make_source()
        # Opening a camera and loading a vocabulary take seconds: off the event loop, which
        # keeps writing the process's heartbeat meanwhile.
        await asyncio.to_thread(self._open_parts, source)  # raises a clear error if the camera is wrong
        self._stop.clear()
        self.set_health(HealthState.STARTING, "waiting for the first frame")
        self._last_frame_mono = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"driver-{self.name}", daemon=True)
        self._thread.start()

    def _open_parts(self, source: StereoCamera) -> None:
        source.open()
        self._source = source  # its calibration and rigid regions are needed below
        try:
            calib = source.calibration
            self._rectifier = calib.rectifier()
            K = self._rectifier.K_rect
            # poses of the rectified left camera map back to the physical one through R_left
            self._T_rect_cam = np.eye(4)
            self._T_rect_cam[:3, :3] = self._rectifier.R_left
            width, height = int(calib.width), int(calib.height)
            setup = VoSetup(
                K,
                self._rectifier.baseline_m,
                width,
                height,
                float(source.fps),
                self.static_mask(width, height),
                self.config.frame_timeout_ms / 1e3,
            )
            self._vo = self.make_backend(setup)
            self._markers = self._make_markers(K) if self.config.markers is not None else None
        except BaseException:
            if self._vo is not None:
                self._vo.close()
                self._vo = None
            source.close()
            self._source = None
            raise

    async def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None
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
        h.counters.update(
            frames=self.frames, tracked=self.tracked, lost=self.lost, anchors=self.anchors, previews=self.previews
        )
        restarts = self._vo.restarts if self._vo is not None else None  # a worker's restarts
        if restarts is not None:
            h.counters["vo_restarts"] = int(restarts)
        if self._thread is not None and self._thread.is_alive() and h.state in (HealthState.OK, HealthState.DEGRADED):
            silent = time.monotonic() - self._last_frame_mono
            if silent * 1e3 > self.config.frame_timeout_ms:
                h.state, h.detail = HealthState.FAULT, f"no frame for {silent:.1f} s"
        return h

    # -- the worker thread ----------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.camera.read()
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
        self._give_motion_prior(frame)
        result = self.vo.track(left, right, t_ns / 1e9)
        T_vo_rect = result.T_vo_cam
        ok = result.state == TrackingState.OK and T_vo_rect is not None
        if ok and T_vo_rect is not None:
            T_session_cam = self._T_rect_cam.T @ T_vo_rect @ self._T_rect_cam
            sessions = self.vo.sessions
            if sessions is not None and sessions != self._backend_sessions:
                # the backend began a new session and re-anchored it on its last good pose,
                # which is off by whatever moved during the gap: anchor it from the encoders
                if self._backend_sessions is not None:
                    self._needs_anchor = True
                self._backend_sessions = sessions
            if self._needs_anchor:
                first = self.last_good is None
                known = self.anchor_pose(frame, first)
                if known is not None:
                    self.anchor = known @ np.linalg.inv(T_session_cam)
                elif not first:
                    self.anchor = self.last_good @ np.linalg.inv(T_session_cam)
                self.anchors += 1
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
        self.output.write(
            t_ns,
            ok,
            position=p,
            quaternion=q,
            quality=float(result.quality),
            latency_ns=max(0, now - t_ns),
            count=self.samples,
        )
        detail = _STATE_TEXT[result.state] + (f": {result.detail}" if result.detail else "")
        self.set_health(HealthState.OK if ok else HealthState.DEGRADED, detail, last_sample_ns=now)
        markers = self.config.markers
        if self._markers is not None and markers is not None and self.frames % markers.every_n_frames == 0:
            self._update_markers(left, t_ns)
        self._maybe_preview(left, t_ns)

    # -- preview -----------------------------------------------------------------------------
    def _maybe_preview(self, left: np.ndarray, t_ns: int) -> None:
        """At most ``preview.rate_hz``: the left image with the markers last detected drawn
        (tool green, OOIs orange, others grey), JPEG-encoded into the preview slot."""
        p = self.config.preview
        writer = self.ctx.preview
        now = time.monotonic()
        if not p.enabled or writer is None or now < self._next_preview:
            return
        self._next_preview = now + 1.0 / p.rate_hz
        jpeg, (w, h) = render_preview(left, self._detections, self.config.markers, p.scale, p.quality)
        if writer(jpeg, w, h, t_ns):
            self.previews += 1

    def _give_motion_prior(self, frame: StereoFrame) -> None:
        """The kinematic TCP delta since the previous frame (encoders and extrinsics), in the
        rectified left camera frame, as the backend's motion prior; nothing without encoders."""
        predict = self.ctx.predict_camera_pose
        if predict is None or not self.live_clock() or type(self.vo).set_motion_prior is VoBackend.set_motion_prior:
            return  # no encoders, a recording, or a backend that takes no hint: nothing to ask them
        T_vo_cam = predict(int(frame.t_ns))
        previous, self._predicted_prev = self._predicted_prev, T_vo_cam
        if T_vo_cam is None or previous is None:
            return
        T_prev_cur = np.linalg.inv(previous) @ np.asarray(T_vo_cam, dtype=float)
        self.vo.set_motion_prior(self._T_rect_cam @ T_prev_cur @ self._T_rect_cam.T)

    # -- markers -----------------------------------------------------------------------------
    def _make_markers(self, K: np.ndarray) -> Any:
        from drivers.aruco_markers import MarkerDetector, MarkerPoseAverager, TargetEstimator

        m = self.config.markers
        assert m is not None  # only called with markers configured
        # the images are rectified: the rectified K, no distortion
        detector = MarkerDetector(
            K,
            np.zeros(5),
            dictionary=m.dictionary,
            refinement=m.refinement,
            marker_sizes={int(k): float(v) for k, v in m.sizes_m.items()},
            default_size_m=m.size_m,
        )
        averager = MarkerPoseAverager(window=m.average_frames)
        estimator = TargetEstimator(m.tool_id, list(m.ooi_ids), max_age_ns=int(m.max_age_ms * 1e6))
        return detector, averager, estimator

    def _update_markers(self, left: np.ndarray, t_ns: int) -> None:
        assert self._markers is not None  # only called with markers configured
        detector, averager, estimator = self._markers
        # Markers are detected on the rectified image, so their poses are in the rectified left
        # frame; ``target`` carries them in the physical camera frame ``cam``, the frame of VO's
        # poses and of the extrinsics T_tcp_sensor (P-V's kinematic baseline turns a camera
        # vector into base through those).  T_cam_marker = T_rect_cam⁻¹ · T_rect_marker.
        T_cam_rect = self._T_rect_cam.T
        observations = detector.detect(left)
        self._detections = [(o.id, o.corners) for o in observations]
        averaged = averager.update(observations)
        estimator.update(t_ns, {i: T_cam_rect @ T for i, T in averaged.items()})
        writer = self.ctx.target
        if writer is None:
            return
        msg = estimator.to_message(t_ns)
        self.target_count += 1
        writer(msg, self.target_count)
