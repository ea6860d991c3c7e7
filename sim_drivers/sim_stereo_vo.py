"""``camera: {type: sim}``: the synthetic stereo camera as a camera plug-in of ``stereo_vo``.

The embedded simulation's eye-in-hand source is :class:`drivers.stereo_vo.StereoVo` -- the
same VO backends and marker pipeline as on the machine -- with this camera, which renders
the rock wall and the markers from the plant's true camera pose
(:class:`sim_drivers.sim_stereo_camera.SimStereoCamera` over the simulation's truth,
reached through ``ctx.sim``; nothing is imported from ``gateway``).

The scene is placed from the truth at open: the wall square-on to the camera's pose in
the configured VO start frame (``sim.T_base_vo``), the tool marker where ``T_tcp_tool``
puts it.  The camera knows its true pose, so the driver anchors the first VO session
there (as if the VO frame had been calibrated); later sessions (after a backend restart)
are anchored from the encoders as on the machine; everything else is the VO's own
estimate.  It also knows where the tool's plate is in the image, and offers it as a rigid
region to mask (a boom-tip camera sees the tool in the same place in every frame; features
there vote for "no motion" and ORB-SLAM3 then stalls).

Faults (``sim/fault``): ``stop_camera`` stops the frames (the driver goes FAULT after
``frame_timeout_ms``); ``invalid_camera`` covers the lens (black frames: tracking is lost,
the source becomes unavailable, and VO relocalises or restarts when the lens is clear).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Literal

import numpy as np
from pydantic import Field

from core.se3 import transform_from_pose, transform_inverse
from drivers.base import DriverContext, SimulationLink, StrictModel
from drivers.stereo_types import CameraConfig, StereoCalibration, StereoCamera, StereoFrame


class SimulatedBoardConfig(StrictModel):
    """An OOI board on the wall (P-V): ``marker_ids`` evenly round the wall point (x_m, y_m);
    its truth is published on ``sim/truth/ooi/<name>``."""

    name: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    x_m: float
    y_m: float
    marker_ids: list[int] = Field(min_length=1, max_length=8)
    marker_size_m: float = Field(default=0.04, gt=0, le=1.0)
    radius_m: float = Field(default=0.08, gt=0, le=2.0)


class SimulatedCameraConfig(CameraConfig):
    width: int = Field(default=672, ge=64, le=4096)
    height: int = Field(default=376, ge=48, le=4096)
    fx: float = Field(default=350.0, gt=0)  # the ZED at VGA
    baseline_m: float = Field(default=0.12, gt=0)
    fps: float = Field(default=30.0, gt=0, le=120)
    preset: Literal["easy", "hard"] = "easy"  # image effects of sim_drivers/stereo_sequence.py
    seed: int = 1
    wall_distance_m: float = Field(default=2.5, gt=0.3, le=20.0)
    # big enough that the default script's slewing (±34°) keeps the wall in view throughout
    wall_size_m: tuple[float, float] = (60.0, 30.0)
    texel_m: float = Field(default=0.01, gt=0)
    tool_marker: bool = True
    tool_marker_id: int = Field(default=0, ge=0)
    tool_marker_size_m: float = Field(default=0.04, gt=0)
    # OOI markers on the wall: (id, size_m, x_m, y_m, angle_rad) in the wall plane, centred
    # on the camera's start view; 25 cm squares are ~35 px at 2.5 m on the VGA ZED.
    ooi_markers: list[tuple[int, float, float, float, float]] = Field(
        default_factory=lambda: [(1, 0.25, -0.9, 0.45, 0.0), (2, 0.25, 0.8, -0.35, 0.4), (3, 0.25, 0.35, 0.75, -0.3)]
    )
    ooi_boards: list[SimulatedBoardConfig] = []

    def all_ooi_markers(self) -> list[tuple[int, float, float, float, float]]:
        """The single OOI markers and every board's markers, as wall-frame entries."""
        from sim_drivers.stereo_scene import board_markers

        out = [tuple(m) for m in self.ooi_markers]
        for b in self.ooi_boards:
            out += board_markers(b.x_m, b.y_m, b.marker_ids, b.marker_size_m, b.radius_m)
        return out  # type: ignore[return-value]


def _pose(rec: Any, name: str) -> np.ndarray:
    return transform_from_pose(np.asarray(rec[name]["position"], float), np.asarray(rec[name]["quaternion"], float))


class SimulatedStereoCamera(StereoCamera):
    """The rendered camera with the ``sim/fault`` flags applied; the true pose in the vo
    frame of each rendered frame is kept for :meth:`known_pose`."""

    Config = SimulatedCameraConfig

    def __init__(self, config: SimulatedCameraConfig, sim: SimulationLink) -> None:
        self.config = config
        self.sim = sim
        self.fps = float(config.fps)
        self.camera: Any = None
        self.scene: Any = None
        self.truth_in_vo: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()

    @classmethod
    def from_config(cls, config: SimulatedCameraConfig, ctx: DriverContext) -> SimulatedStereoCamera:
        if ctx.sim is None:
            raise RuntimeError(
                f"{ctx.name}: camera type 'sim' needs the simulation (a sim: section in the config, "
                "or `hdlr-gateway sim` running)"
            )
        return cls(config, ctx.sim)

    def _pose_source(self) -> tuple[int, np.ndarray] | None:
        rec = self.sim.truth()
        if rec is None or int(rec["t_ns"]) == 0:
            return None
        t_ns = int(rec["t_ns"])
        with self._lock:
            if len(self.truth_in_vo) > 64:
                self.truth_in_vo.clear()
            self.truth_in_vo[t_ns] = _pose(rec, "camera_in_vo")
        return t_ns, _pose(rec, "camera")

    def open(self) -> None:
        from sim_drivers.sim_stereo_camera import SimStereoCamera
        from sim_drivers.stereo_render import StereoRenderer
        from sim_drivers.stereo_scene import Scene
        from sim_drivers.stereo_sequence import preset

        c = self.config
        rec = self.sim.truth()
        if rec is None or int(rec["t_ns"]) == 0:
            raise RuntimeError("simulation not running (no truth published yet)")
        T_base_cam, T_base_tcp = _pose(rec, "camera"), _pose(rec, "tcp")
        T_base_vo = T_base_cam @ transform_inverse(_pose(rec, "camera_in_vo"))
        T_tcp_cam = transform_inverse(T_base_tcp) @ T_base_cam
        T_tcp_tool = transform_inverse(T_base_tcp) @ _pose(rec, "tool")
        marker_kw = (
            dict(T_tcp_cam=T_tcp_cam, T_tcp_tool=T_tcp_tool, tool_marker_size_m=c.tool_marker_size_m)
            if c.tool_marker
            else {}
        )
        scene = Scene.facing_camera(
            T_base_vo,
            distance_m=c.wall_distance_m,
            texel_m=c.texel_m,
            seed=c.seed,
            wall_size_m=tuple(c.wall_size_m),
            ooi=c.all_ooi_markers(),
            tool_marker_id=c.tool_marker_id,
            **marker_kw,
        )
        calib = StereoCalibration.ideal(c.width, c.height, c.fx, c.baseline_m)
        renderer = StereoRenderer(scene, calib, seed=c.seed, effects=preset(c.preset)["effects"])
        camera = SimStereoCamera(renderer, self._pose_source, c.fps)
        camera.open()
        self.camera, self.calibration, self.scene = camera, calib, scene

    def read(self) -> StereoFrame | None:
        faults = self.sim.faults()
        if faults["stop_camera"]:
            time.sleep(1.0 / self.fps)
            return None
        frame = self.camera.read()
        if frame is not None and faults["invalid_camera"]:
            frame.left = np.zeros_like(frame.left)
            frame.right = np.zeros_like(frame.right)
        return frame

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
            self.camera = None

    def known_pose(self, frame: StereoFrame) -> np.ndarray | None:
        with self._lock:
            return self.truth_in_vo.get(int(frame.t_ns))

    def rigid_regions(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The tool marker's plate (rigid with the camera) in both images."""
        if self.scene is None or self.scene.tool_marker is None:
            return None
        from sim_drivers.stereo_scene import marker_plate_masks

        spec = self.scene.tool_marker
        half = 0.5 * spec.size_m * (1.0 + 2.0 * spec.margin) * 1.1  # the plate and some slack
        return marker_plate_masks(spec.T_ref_marker, half, self.calibration, dilate_px=9)
