"""A fast, in-process world for the P-V positioning loop (docs/methods.md §7.6).

Not the embedded simulation: no processes, no protocols, no rendering.  It steps the true
plant (:class:`sim_drivers.plant.Plant`: DH errors, bending, hydraulics with deadband, lag
and backlash) under the gateway's own joint controller (:mod:`core.control`, the code the
pipeline's ``pt1`` law runs), quantises the encoders, and replaces the rendered camera and
the ArUco detector by a camera *model*: each marker's four corners are projected into an
ideal pinhole camera (the simulated ZED at VGA: 672×376, fx 350 px) from the plant's true
camera pose, Gaussian pixel noise is added, and OpenCV's ``solvePnP`` (IPPE square, as the
detector uses) gives ``T_cam_marker``; a marker is seen only when all four corners are in
the image and it faces the camera.  The OOI board is three small markers round its
point (P-V's board); the OOI pose is their mean pose, as :class:`core.markers.TargetEstimator`
computes it.  ``gateway/scenarios/positioning.py`` runs the scenario table on it; the
integration test runs the same sequence through the real gateway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from core.control import JointTrajectory, Pt1JointController, Pt1Params
from core.se3 import make_transform
from sim_drivers.plant import Plant, PlantParams
from sim_drivers.stereo_scene import tool_marker_pose_in_cam

WIDTH, HEIGHT, FX = 672, 376, 350.0
K = np.array([[FX, 0.0, (WIDTH - 1) / 2], [0.0, FX, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Board:
    """An OOI board: its point and outward normal (z) as ``T_base_board``; three markers of
    ``marker_size_m`` at ``radius_m`` round the point, 120° apart."""

    name: str
    T_base_board: np.ndarray
    marker_size_m: float = 0.03
    radius_m: float = 0.045

    def marker_poses(self) -> list[np.ndarray]:
        out = []
        for k in range(3):
            a = math.pi / 2 + k * 2 * math.pi / 3
            T = make_transform(np.eye(3), np.array([self.radius_m * math.cos(a), self.radius_m * math.sin(a), 0.0]))
            out.append(self.T_base_board @ T)
        return out


def _corners(size: float) -> np.ndarray:
    h = size / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


class CameraModel:
    """Noisy marker poses in the camera frame from the true camera pose."""

    def __init__(self, pixel_noise: float, rng: np.random.Generator) -> None:
        self.pixel_noise = pixel_noise
        self.rng = rng

    def observe(self, T_cam_marker: np.ndarray, size: float) -> np.ndarray | None:
        c = _corners(size)
        p = c @ T_cam_marker[:3, :3].T + T_cam_marker[:3, 3]
        if np.any(p[:, 2] < 0.05) or T_cam_marker[2, 2] > -0.2:  # behind, or not facing the camera
            return None
        uv = p[:, :2] / p[:, 2:3] * FX + K[:2, 2]
        if np.any(uv < 0) or np.any(uv[:, 0] > WIDTH - 1) or np.any(uv[:, 1] > HEIGHT - 1):
            return None
        uv = uv + self.rng.normal(0.0, self.pixel_noise, uv.shape)
        ok, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            c.astype(np.float64), uv.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if not ok or len(rvecs) == 0:
            return None
        # of the two planar solutions take the one nearer the truth in rotation: the detector's
        # temporal disambiguation (core.markers) does the same over frames
        best = None
        for rv, tv in zip(rvecs, tvecs):
            R = cv2.Rodrigues(rv)[0]
            ang = -float(np.trace(R.T @ T_cam_marker[:3, :3]))  # larger trace: smaller angle
            if best is None or ang < best[0]:
                best = (ang, make_transform(R, tv.ravel()))
        assert best is not None
        return best[1]


def mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    out[:3, :3] = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts])).mean().as_matrix()
    return out


class PositioningWorld:
    """The plant under the joint controller, the encoders and the camera model.

    ``step(dt)`` advances the plant by one controller tick; ``goto(q)`` starts a trajectory
    to ``q``; ``stop()`` closes the valves (and, as the embedded plant does with no
    controller, the joints are left where they are: the fast world has no scripted motion).
    """

    def __init__(
        self,
        plant_params: PlantParams,
        *,
        q0: np.ndarray,
        boards: list[Board],
        controller: Pt1Params,
        max_speed: np.ndarray,
        max_accel: np.ndarray,
        encoder_resolution: np.ndarray,
        pixel_noise: float = 0.15,
        camera_rate_hz: float = 20.0,
        seed: int = 0,
    ) -> None:
        self.plant = Plant(plant_params, seed=seed)
        self.plant.reset(q0)
        self.rng = np.random.default_rng(seed)
        self.camera = CameraModel(pixel_noise, self.rng)
        self.boards = {b.name: b for b in boards}
        self.ctl = Pt1JointController(controller, self.plant.n_joints)
        self.max_speed, self.max_accel = max_speed, max_accel
        self.res = encoder_resolution
        self.trajectory: JointTrajectory | None = None
        self.controller = "idle"
        self.t_s = 0.0
        self.frame_period = 1.0 / camera_rate_hz
        self._next_frame = 0.0
        self.frame_t_ns = 0
        self.T_cam_tool: np.ndarray | None = None
        self.T_cam_ooi: dict[str, np.ndarray | None] = {}
        self.T_cam_tool_true = tool_marker_pose_in_cam(plant_params.T_tcp_cam, plant_params.T_tcp_tool)
        self.path: list[np.ndarray] = []  # the true tool tip, one entry per camera frame

    @property
    def t_ns(self) -> int:
        return int(round(self.t_s * 1e9))

    def q_measured(self) -> np.ndarray:
        out: np.ndarray = np.round(self.plant.q_link / self.res) * self.res
        return out

    def goto(self, q: np.ndarray) -> None:
        self.trajectory = JointTrajectory(
            self.q_measured(), q, self.max_speed.tolist(), self.max_accel.tolist(), t0_s=self.t_s
        )
        self.ctl.reset()
        self.controller = "joint_goto"

    def hold(self) -> None:
        self.goto(self.q_measured())

    def stop(self) -> None:
        self.trajectory = None
        self.controller = "idle"

    def step(self, dt: float) -> None:
        if self.trajectory is not None:
            ref, vref = self.trajectory.sample(self.t_s)
            u = self.ctl.step(self.q_measured(), ref, vref, dt)
            self.plant.step(dt, u, True)
        else:
            self.plant.step(dt, np.zeros(self.plant.n_joints), True)  # valves closed: the joints stay
        self.t_s += dt
        if self.t_s >= self._next_frame:
            self._next_frame += self.frame_period
            self._frame()

    def _frame(self) -> None:
        T_base_cam = self.plant.T_base_cam()
        T_cam_base = np.linalg.inv(T_base_cam)
        self.frame_t_ns = self.t_ns
        self.T_cam_tool = self.camera.observe(self.T_cam_tool_true, 0.04)
        for name, board in self.boards.items():
            seen = [self.camera.observe(T_cam_base @ T, board.marker_size_m) for T in board.marker_poses()]
            self.T_cam_ooi[name] = (
                None if any(s is None for s in seen) else mean_pose([s for s in seen if s is not None])
            )
        self.path.append(self.plant.T_base_tool()[:3, 3].copy())

    def goal_truth(self, name: str, standoff_m: float) -> np.ndarray:
        T = self.boards[name].T_base_board
        out: np.ndarray = T[:3, 3] + standoff_m * T[:3, 2]
        return out
