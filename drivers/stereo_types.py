"""What the eye-in-hand stereo pipeline passes around: calibration, frames, VO results.

Every frame source (ZED, OAK-D, an EuRoC image sequence, the simulated camera) yields
:class:`StereoFrame` and is a :class:`StereoCamera` plug-in; every VO backend is a
:class:`VoBackend` plug-in.  Images are
``uint8`` grey (H, W) arrays.  A source delivers *rectified* pairs when
``StereoFrame.rectified`` is true; otherwise the consumer rectifies with
``StereoCalibration.rectifier()``.
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from core.se3 import rotation_problem
from drivers.base import DriverContext, StrictModel


class StereoCalibrationError(ValueError):
    """A stereo calibration (file or values) is unusable; the message names what and where."""


@dataclass(frozen=True)
class StereoCalibration:
    """Intrinsics of both cameras and the right camera's pose in the left one.

    ``R``, ``T`` follow OpenCV ``stereoCalibrate``: ``p_right = R · p_left + T`` (T in metres,
    shape (3,)); distortion in OpenCV's order ``k1 k2 p1 p2 k3``.
    ``T_body_left`` is the left camera in the rig's body frame (EuRoC ``T_BS``), identity
    when unknown.
    """

    width: int
    height: int
    K_left: np.ndarray
    D_left: np.ndarray
    K_right: np.ndarray
    D_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    T_body_left: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        for name, shape in (("K_left", (3, 3)), ("K_right", (3, 3)), ("R", (3, 3))):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise StereoCalibrationError(f"{name} must be a finite {shape} matrix, got {a.tolist()}")
            object.__setattr__(self, name, a)
        for name in ("D_left", "D_right"):
            a = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if a.size not in (4, 5, 8) or not np.all(np.isfinite(a)):
                raise StereoCalibrationError(
                    f"{name} must hold 4, 5 or 8 finite coefficients (k1 k2 p1 p2 [k3 ...]), got {a.tolist()}"
                )
            object.__setattr__(self, name, a)
        T = np.asarray(self.T, dtype=float).reshape(-1)
        if T.size != 3 or not np.all(np.isfinite(T)) or np.linalg.norm(T) <= 0:
            raise StereoCalibrationError(
                f"T (stereo baseline) must be 3 finite numbers, not all zero; got {T.tolist()}"
            )
        object.__setattr__(self, "T", T)
        R = self.R
        problem = rotation_problem(R)
        if problem is not None:
            raise StereoCalibrationError(f"R must be a rotation matrix ({problem}), got {R.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise StereoCalibrationError(f"image size must be positive, got {self.width}x{self.height}")
        Tb = np.asarray(self.T_body_left, dtype=float)
        if Tb.shape != (4, 4) or not np.all(np.isfinite(Tb)):
            raise StereoCalibrationError(f"T_body_left must be a finite 4x4 transform, got {Tb.tolist()}")
        object.__setattr__(self, "T_body_left", Tb)

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    @classmethod
    def ideal(
        cls, width: int, height: int, fx: float, baseline_m: float, cx: float | None = None, cy: float | None = None
    ) -> StereoCalibration:
        """A distortion-free, already rectified rig (the simulated camera's)."""
        cx = (width - 1) / 2.0 if cx is None else cx
        cy = (height - 1) / 2.0 if cy is None else cy
        K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
        return cls(width, height, K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3), np.array([-baseline_m, 0.0, 0.0]))

    def rectifier(self, alpha: float = 0.0) -> StereoRectifier:
        return StereoRectifier(self, alpha)


class StereoRectifier:
    """``cv2.stereoRectify`` + ``initUndistortRectifyMap`` once; ``rectify`` per frame.

    After rectification both images share ``K_rect`` (the left ``P1``'s 3x3 part), and the
    right camera sits at ``(baseline_m, 0, 0)`` in the rectified left frame.  ``R_left``
    rotates the original left camera frame into the rectified one (poses of the rectified
    camera map back through it).
    """

    def __init__(self, calib: StereoCalibration, alpha: float = 0.0) -> None:
        import cv2

        size = (int(calib.width), int(calib.height))
        R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
            calib.K_left,
            calib.D_left,
            calib.K_right,
            calib.D_right,
            size,
            calib.R,
            calib.T.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=alpha,
        )
        self.calib = calib
        self.R_left = R1
        self.K_rect = P1[:3, :3].copy()
        self.baseline_m = float(-P2[0, 3] / P2[0, 0])
        self._maps_left = cv2.initUndistortRectifyMap(calib.K_left, calib.D_left, R1, P1, size, cv2.CV_16SC2)
        self._maps_right = cv2.initUndistortRectifyMap(calib.K_right, calib.D_right, R2, P2, size, cv2.CV_16SC2)

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        return (
            cv2.remap(left, *self._maps_left, cv2.INTER_LINEAR),
            cv2.remap(right, *self._maps_right, cv2.INTER_LINEAR),
        )


@dataclass
class StereoFrame:
    t_ns: int  # acquisition (exposure middle) on the monotonic clock, or the sequence's stamp
    left: np.ndarray  # uint8 (H, W)
    right: np.ndarray  # uint8 (H, W)
    index: int = 0
    rectified: bool = False
    imu: np.ndarray | None = None  # (k, 7) [t_s, gx, gy, gz, ax, ay, az] since the previous frame, if any


class CameraConfig(StrictModel):
    """Base of each camera plug-in's config block (``camera: {type: ..., ...}``)."""

    type: str


class StereoCamera(abc.ABC):
    """A stereo camera or recording: the ``camera`` plug-in of the ``stereo_vo`` driver
    (registry ``drivers.registry.CAMERAS``, entry-point group ``hdlr_gateway.cameras``).

    ``from_config`` builds it from its validated ``Config`` block and the driver's context;
    ``open`` raises a clear error if the device is wrong and, when it raises, leaves nothing
    open; ``read`` returns the next frame (None: no frame yet), raising when the device is
    lost; ``close`` releases everything and may be called more than once.  After ``open``,
    ``calibration`` and ``fps`` describe the stream."""

    Config: ClassVar[type[CameraConfig]] = CameraConfig
    #: Frame stamps are this machine's monotonic clock (a live device); a recording's are not.
    live_clock: ClassVar[bool] = True
    calibration: StereoCalibration
    fps: float

    @classmethod
    @abc.abstractmethod
    def from_config(cls, config: Any, ctx: DriverContext) -> StereoCamera: ...

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def read(self) -> StereoFrame | None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def known_pose(self, frame: StereoFrame) -> np.ndarray | None:
        """``T_vo_cam`` of ``frame`` where the camera knows it without odometry (the
        simulation knows its truth); None on a real camera."""
        return None

    def rigid_regions(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Left/right masks (1: masked) of image regions rigid with the camera that it knows
        of itself (the simulated tool plate); None: none known."""
        return None


class TrackingState(enum.IntEnum):
    NOT_INITIALIZED = 0
    OK = 1
    RECENTLY_LOST = 2
    LOST = 3


@dataclass
class VoResult:
    """``T_vo_cam``: the left (rectified) camera in the VO start frame ``vo`` (docs/architecture.md)."""

    T_vo_cam: np.ndarray | None
    state: TrackingState
    quality: float = 0.0  # backend-specific: inliers / tracked map points
    detail: str = ""


class VoBackendConfig(StrictModel):
    """Base of each VO backend's config block (``backend: {type: ..., ...}``)."""

    type: str


@dataclass(frozen=True)
class VoSetup:
    """What a VO backend is built for: the rectified left camera ``K`` and the baseline,
    the image size, the camera's frame rate, the masks of regions rigid with the camera, and
    how long a frame may take before the backend counts as hung."""

    K: np.ndarray
    baseline_m: float
    width: int
    height: int
    fps: float
    static_mask: tuple[np.ndarray, np.ndarray] | None = None
    frame_timeout_s: float = 2.0


class VoBackend(abc.ABC):
    """A VO backend: the ``backend`` plug-in of the ``stereo_vo`` driver (registry
    ``drivers.registry.VO_BACKENDS``, entry-point group ``hdlr_gateway.vo_backends``).

    ``track`` takes a rectified pair and returns the left camera's pose in the session's
    frame.  Backends that start new sessions by themselves (a worker restarted, a new map
    after loss), re-anchored internally on their last good pose, count them in
    ``sessions`` so that the driver anchors each one anew; backends with a worker process
    count its restarts in ``restarts``.  ``None``: the backend has no such notion."""

    Config: ClassVar[type[VoBackendConfig]] = VoBackendConfig
    sessions: int | None = None
    restarts: int | None = None

    @classmethod
    @abc.abstractmethod
    def from_config(cls, config: Any, setup: VoSetup) -> VoBackend: ...

    @abc.abstractmethod
    def track(self, left: np.ndarray, right: np.ndarray, t_s: float) -> VoResult: ...

    @abc.abstractmethod
    def reset(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def set_motion_prior(self, T_prev_cur: np.ndarray) -> None:
        """Optional hint before the next :meth:`track`: the left (rectified) camera's motion
        since the previous frame as another sensor sees it (the driver's kinematic TCP delta
        from the joint encoders).  A backend may seed its matching with it; the default
        ignores it."""
        return None


def iterate(source: StereoCamera) -> Iterator[StereoFrame]:
    """Frames until the source ends (a recording) — for offline tools."""
    while True:
        frame = source.read()
        if frame is None:
            return
        yield frame
