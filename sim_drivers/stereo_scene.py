"""The scene the simulated eye-in-hand stereo camera looks at (docs/architecture.md "Simulation").

The thesis's eye-in-hand source is a ZED stereo camera on the boom tip running ORB-SLAM2
Stereo in front of a textured rock wall, with ArUco markers on the tool and on objects of
interest (thesis ch. 3: P-I, Fig. 3.1; P-V, docs/methods.md §7).  This module builds that scene, seeded and
deterministic:

* a **rock wall**: a large plane (default 12 m × 8 m) with a multi-octave albedo texture
  (fractal value noise from decimetres down to two texels, dark cracks and light/dark
  speckle, so FAST/ORB find corners at every pyramid scale and nothing repeats), a smooth
  relief height map (a few centimetres, along the wall normal) and Lambertian shading of
  that relief baked into the albedo (Lambertian light is view-independent, so baking is
  exact for a fixed light);
* **OOI markers**: ArUco markers (OpenCV ``DICT_4X4_50`` by default) on the wall, each a
  flat plate (black square + white margin) drawn over the wall;
* a **tool marker** on the tool tip (``T_tcp_tool``) facing the camera.  Camera and tool
  are both rigid on the TCP, so its pose in the camera frame is constant:
  ``T_cam_marker = T_tcp_cam⁻¹ · T_tcp_tool · Rx(π)`` (the flip turns the marker's face,
  its +z, back towards the camera, whose optical axis runs along the TCP z).

Frames.  ``wall``: origin at the wall centre, x and y in the plane (y up in the texture
image), z the normal pointing towards the camera side.  ``marker``: OpenCV's ArUco marker
frame, origin at the marker centre, x right and y up in the marker image, z out of the
printed face; its corners (OpenCV's order, top-left, top-right, bottom-right, bottom-left of
the marker image) are ``(-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0), (-L/2, -L/2, 0)``
with ``L`` the side of the black square.

Texture pixel convention: texel ``(col, row)`` integer is the texel centre, at wall
coordinates ``x = (col - (W-1)/2)·texel_m``, ``y = -(row - (H-1)/2)·texel_m``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from core.se3 import check_rigid_transform, make_transform, so3_exp

DEFAULT_DICTIONARY = cv2.aruco.DICT_4X4_50

# Rotation by π about x: turns a frame whose +z points away from the camera so that +z
# (a marker's face) points back at it, keeping x.
_R_FLIP_X = np.diag([1.0, -1.0, -1.0])


def _positive(v, name: str) -> float:
    if (
        isinstance(v, bool)
        or not isinstance(v, (int, float, np.integer, np.floating))
        or not math.isfinite(v)
        or v <= 0
    ):
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    return float(v)


def marker_corners_local(size_m: float) -> np.ndarray:
    """(4, 3) corners in the marker frame, OpenCV ArUco order (TL, TR, BR, BL)."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def marker_cells(marker_id: int, dictionary: int = DEFAULT_DICTIONARY) -> np.ndarray:
    """The marker's cell pattern incl. its black border, (n+2, n+2) uint8, 0 black / 255 white;
    row 0 is the top of the marker image."""
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    n_bits = int(d.markerSize)
    n_markers = int(d.bytesList.shape[0])
    if isinstance(marker_id, bool) or not isinstance(marker_id, (int, np.integer)) or not 0 <= marker_id < n_markers:
        raise ValueError(f"marker_id must be an integer in [0, {n_markers}) for this dictionary, got {marker_id!r}")
    # one pixel per cell: generateImageMarker draws the border as one cell when the side is n+2
    return cv2.aruco.generateImageMarker(d, int(marker_id), n_bits + 2, borderBits=1)


@dataclass(frozen=True)
class MarkerSpec:
    """A marker plate: ``size_m`` is the side of the black square (OpenCV's markerLength),
    ``margin`` the white quiet zone on each side as a fraction of it; ``T_ref_marker`` its
    pose in the reference frame (``base`` for OOI markers, ``cam`` for the tool marker)."""

    marker_id: int
    size_m: float
    T_ref_marker: np.ndarray
    margin: float = 0.25

    def __post_init__(self) -> None:
        _positive(self.size_m, f"marker {self.marker_id} size_m")
        if not (isinstance(self.margin, (int, float)) and math.isfinite(self.margin) and 0.0 <= self.margin <= 2.0):
            raise ValueError(
                f"marker {self.marker_id} margin must be in [0, 2] (fraction of size_m), got {self.margin!r}"
            )
        object.__setattr__(
            self, "T_ref_marker", check_rigid_transform(self.T_ref_marker, f"marker {self.marker_id} pose")
        )

    def corners(self) -> np.ndarray:
        """(4, 3) black-square corners in the reference frame (TL, TR, BR, BL)."""
        c = marker_corners_local(self.size_m)
        return c @ self.T_ref_marker[:3, :3].T + self.T_ref_marker[:3, 3]

    def plate_corners(self) -> np.ndarray:
        """(4, 3) corners of the plate (square + margin) in the reference frame."""
        c = marker_corners_local(self.size_m * (1.0 + 2.0 * self.margin))
        return c @ self.T_ref_marker[:3, :3].T + self.T_ref_marker[:3, 3]


def tool_marker_pose_in_cam(T_tcp_cam: np.ndarray, T_tcp_tool: np.ndarray) -> np.ndarray:
    """``T_cam_marker`` of a marker on the tool tip whose face looks back at the camera."""
    T_tcp_cam = check_rigid_transform(T_tcp_cam, "T_tcp_cam")
    T_tcp_tool = check_rigid_transform(T_tcp_tool, "T_tcp_tool")
    flip = make_transform(_R_FLIP_X, np.zeros(3))
    return np.linalg.inv(T_tcp_cam) @ T_tcp_tool @ flip


def wall_facing(T_base_cam0: np.ndarray, distance_m: float) -> np.ndarray:
    """``T_base_wall`` of a wall square-on to a camera pose, ``distance_m`` ahead on its optical
    axis, wall x along the camera's x and wall y up the image (wall z back at the camera)."""
    T0 = check_rigid_transform(T_base_cam0, "T_base_cam0")
    d = _positive(distance_m, "distance_m")
    R0 = T0[:3, :3]
    R_wall = np.column_stack([R0[:, 0], -R0[:, 1], -R0[:, 2]])
    return make_transform(R_wall, T0[:3, 3] + d * R0[:, 2])


def board_markers(
    x_m: float, y_m: float, marker_ids: Sequence[int], marker_size_m: float, radius_m: float
) -> list[tuple[int, float, float, float, float]]:
    """An OOI board (P-V): its markers evenly round the point (x, y) of the wall, the first
    straight above it, as ``(id, size_m, x_m, y_m, angle_rad)`` entries of the wall's OOI markers.
    The OOI is the middle of the markers: the point itself."""
    n = len(marker_ids)
    out = []
    for k, marker_id in enumerate(marker_ids):
        a = math.pi / 2 + 2 * math.pi * k / n
        out.append(
            (int(marker_id), float(marker_size_m), x_m + radius_m * math.cos(a), y_m + radius_m * math.sin(a), 0.0)
        )
    return out


# Default OOI markers: (id, size [m], x, y [m] in the wall frame, in-plane rotation [rad])
DEFAULT_OOI = (
    (1, 0.15, -0.9, 0.45, 0.0),
    (2, 0.12, 0.7, -0.35, 0.4),
    (3, 0.15, 0.25, 0.8, -0.3),
    (4, 0.10, -0.4, -0.7, 0.0),
)


def _value_noise(shape: tuple[int, int], cell_px: float, rng: np.random.Generator, interpolation: int) -> np.ndarray:
    """Zero-mean random values on a grid of ``cell_px`` spacing, interpolated to ``shape``."""
    h, w = shape
    gh, gw = max(2, int(math.ceil(h / cell_px)) + 1), max(2, int(math.ceil(w / cell_px)) + 1)
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=interpolation)


class Scene:
    """Rock wall + OOI markers + tool marker.  All arrays are built once in ``__init__``.

    ``T_base_wall``: the wall frame in base (see the module docstring); ``wall_size_m``
    (width, height); ``texel_m`` the albedo texel size (3 mm keeps a 1280×720 view at 2 m
    sharp; tests use coarser); ``relief_m`` the relief's peak-to-peak height scale along the
    wall normal (0 gives a flat wall); ``markers`` OOI :class:`MarkerSpec` in base;
    ``tool_marker`` a :class:`MarkerSpec` in the camera frame, or None.
    """

    # relief sampled 4x coarser than the albedo: it is smooth and the renderer samples it
    # up to three times per pixel, so a small array (cache-resident) matters more than detail
    RELIEF_DOWNSAMPLE = 4

    def __init__(
        self,
        T_base_wall: np.ndarray,
        *,
        wall_size_m: tuple[float, float] = (12.0, 8.0),
        texel_m: float = 0.003,
        relief_m: float = 0.08,
        seed: int = 0,
        markers: Sequence[MarkerSpec] = (),
        tool_marker: MarkerSpec | None = None,
        dictionary: int = DEFAULT_DICTIONARY,
        light_dir_wall: Sequence[float] = (-0.5, 0.6, 0.8),
    ) -> None:
        self.T_base_wall = check_rigid_transform(T_base_wall, "T_base_wall")
        if len(wall_size_m) != 2:
            raise ValueError(f"wall_size_m must be (width, height), got {wall_size_m!r}")
        self.wall_size_m = (_positive(wall_size_m[0], "wall width"), _positive(wall_size_m[1], "wall height"))
        self.texel_m = _positive(texel_m, "texel_m")
        if not (isinstance(relief_m, (int, float)) and math.isfinite(relief_m) and 0.0 <= relief_m <= 0.5):
            raise ValueError(f"relief_m must be in [0, 0.5] m, got {relief_m!r}")
        self.relief_m = float(relief_m)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        self.dictionary = dictionary
        w_px = int(round(self.wall_size_m[0] / self.texel_m))
        h_px = int(round(self.wall_size_m[1] / self.texel_m))
        if w_px < 16 or h_px < 16 or w_px * h_px > 40_000_000:
            raise ValueError(
                f"wall texture would be {w_px}x{h_px} texels; choose wall_size_m/texel_m for 16..40e6 texels"
            )
        self.texture_shape = (h_px, w_px)
        light = np.asarray(light_dir_wall, dtype=float)
        if light.shape != (3,) or not np.all(np.isfinite(light)) or light[2] <= 0:
            raise ValueError(
                f"light_dir_wall must be 3 finite numbers with z > 0 (lit from the front), got {light_dir_wall!r}"
            )
        self._light = light / np.linalg.norm(light)

        rng = np.random.default_rng([self.seed, 0x5EED])
        relief_full = self._relief(rng)
        self.albedo = self._albedo(rng, relief_full)  # uint8 (H, W)
        ds = self.RELIEF_DOWNSAMPLE
        self.relief = cv2.resize(
            relief_full, (max(2, w_px // ds), max(2, h_px // ds)), interpolation=cv2.INTER_AREA
        ).astype(np.float32)  # metres along wall z
        # relief texel (i, j) centre ↔ albedo texel ((i + 0.5)·s - 0.5): resize's convention
        self.relief_scale = (w_px / self.relief.shape[1], h_px / self.relief.shape[0])

        ids = [m.marker_id for m in markers] + ([tool_marker.marker_id] if tool_marker is not None else [])
        if len(set(ids)) != len(ids):
            raise ValueError(f"marker ids must be unique, got {ids}")
        self.markers = tuple(markers)
        self.tool_marker = tool_marker
        self.cells = {i: marker_cells(i, dictionary) for i in ids}

    # ------------------------------------------------------------------ construction
    @classmethod
    def facing_camera(
        cls,
        T_base_cam0: np.ndarray,
        *,
        distance_m: float = 2.5,
        ooi: Sequence[tuple[int, float, float, float, float]] = DEFAULT_OOI,
        T_tcp_cam: np.ndarray | None = None,
        T_tcp_tool: np.ndarray | None = None,
        tool_marker_id: int = 0,
        tool_marker_size_m: float = 0.04,
        **kwargs,
    ) -> Scene:
        """The wall square-on to the camera's start pose, ``distance_m`` ahead on its optical
        axis, wall x along the camera's x and wall y up the image; OOI markers given as
        ``(id, size_m, x_m, y_m, angle_rad)`` in the wall plane; the tool marker when both
        ``T_tcp_cam`` and ``T_tcp_tool`` are given."""
        T_base_wall = wall_facing(T_base_cam0, distance_m)
        markers = []
        for entry in ooi:
            if len(entry) != 5:
                raise ValueError(f"OOI marker entries are (id, size_m, x_m, y_m, angle_rad), got {entry!r}")
            mid, size, x, y, ang = entry
            T_wall_marker = make_transform(so3_exp(np.array([0.0, 0.0, float(ang)])), np.array([x, y, 0.0], float))
            markers.append(MarkerSpec(int(mid), float(size), T_base_wall @ T_wall_marker))
        tool = None
        if (T_tcp_cam is None) != (T_tcp_tool is None):
            raise ValueError("give both T_tcp_cam and T_tcp_tool for a tool marker, or neither")
        if T_tcp_cam is not None and T_tcp_tool is not None:
            tool = MarkerSpec(
                tool_marker_id, tool_marker_size_m, tool_marker_pose_in_cam(T_tcp_cam, T_tcp_tool), margin=0.2
            )
        return cls(T_base_wall, markers=markers, tool_marker=tool, **kwargs)

    def _relief(self, rng: np.random.Generator) -> np.ndarray:
        h_px, w_px = self.texture_shape
        relief = np.zeros(self.texture_shape, np.float32)
        if self.relief_m == 0.0:
            return relief
        # octaves from 1.6 m to 5 cm bumps, amplitude ∝ cell size (brown-ish: smooth rock)
        for cell_m, weight in ((1.6, 1.0), (0.8, 0.6), (0.4, 0.35), (0.2, 0.2), (0.1, 0.1), (0.05, 0.05)):
            relief += weight * _value_noise((h_px, w_px), cell_m / self.texel_m, rng, cv2.INTER_CUBIC)
        relief -= relief.mean()
        peak = float(np.abs(relief).max())
        return relief * (0.5 * self.relief_m / peak) if peak > 0 else relief

    def _albedo(self, rng: np.random.Generator, relief: np.ndarray) -> np.ndarray:
        h_px, w_px = self.texture_shape
        tex: np.ndarray = np.zeros((h_px, w_px), np.float32)
        # Octaves from 0.8 m to 2 texels.  Fine octaves use linear interpolation: the kinks
        # between grid cells are blob corners FAST fires on; flat spectrum at the fine end so
        # every ORB pyramid level has detail.
        cell_px = 0.8 / self.texel_m
        weight = 1.0
        while cell_px >= 2.0:
            interp = cv2.INTER_CUBIC if cell_px > 24 else cv2.INTER_LINEAR
            tex += weight * _value_noise((h_px, w_px), cell_px, rng, interp)
            cell_px /= 2.0
            weight *= 0.92
        tex = 0.5 + 0.13 * tex / max(1e-6, float(tex.std()))
        # speckle: light and dark grains (mineral crystals) at two sizes, thresholded noise;
        # their sharp blobs are what FAST fires on at the finer pyramid levels
        for grain_m, amount in ((0.006, 0.2), (0.02, 0.16)):
            grain = _value_noise((h_px, w_px), max(2.0, grain_m / self.texel_m), rng, cv2.INTER_LINEAR)
            tex[grain > 1.6] += amount
            tex[grain < -1.6] -= amount
        # cracks: random-walk polylines, dark, 1-3 texels wide
        crack_mask = np.zeros((h_px, w_px), np.uint8)
        area_m2 = self.wall_size_m[0] * self.wall_size_m[1]
        n_cracks = int(6 * area_m2)
        step_px = 0.03 / self.texel_m
        for _ in range(n_cracks):
            n_seg = int(rng.integers(5, 30))
            heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0.0, 0.35, n_seg))
            start = rng.uniform((0, 0), (w_px, h_px))
            pts = start + np.cumsum(np.column_stack([np.cos(heading), np.sin(heading)]) * step_px, axis=0)
            cv2.polylines(
                crack_mask,
                [np.round(pts).astype(np.int32)],
                False,
                255,
                thickness=int(rng.integers(1, 4)),
                lineType=cv2.LINE_8,
            )
        tex[crack_mask > 0] *= 0.45
        # Lambertian shading of the relief (gradient -> normal), fixed light in the wall frame
        if self.relief_m > 0:
            gy, gx = np.gradient(relief, self.texel_m)
            # wall y is up but rows go down: dz/dy = -d/drow
            nx, ny, nz = -gx, gy, np.ones_like(gx)
            shade = (nx * self._light[0] + ny * self._light[1] + nz * self._light[2]) / np.sqrt(nx * nx + ny * ny + 1.0)
            tex *= 0.55 + 0.45 * np.clip(shade, 0.0, 1.0)
        return np.clip(tex * 255.0, 8, 247).astype(np.uint8)

    # ------------------------------------------------------------------ queries
    def marker(self, marker_id: int) -> MarkerSpec:
        for m in self.markers:
            if m.marker_id == marker_id:
                return m
        if self.tool_marker is not None and self.tool_marker.marker_id == marker_id:
            return self.tool_marker
        raise KeyError(
            f"no marker with id {marker_id} in the scene "
            f"(OOI {[m.marker_id for m in self.markers]}, tool "
            f"{None if self.tool_marker is None else self.tool_marker.marker_id})"
        )

    def marker_corners_base(self, marker_id: int, T_base_cam: np.ndarray | None = None) -> np.ndarray:
        """(4, 3) true corners of the black square in base, OpenCV order (TL, TR, BR, BL).
        The tool marker's pose is in the camera frame, so it needs ``T_base_cam``."""
        m = self.marker(marker_id)
        if m is self.tool_marker:
            if T_base_cam is None:
                raise ValueError(f"marker {marker_id} is the tool marker (fixed in the camera frame): give T_base_cam")
            T = check_rigid_transform(T_base_cam, "T_base_cam")
            return m.corners() @ T[:3, :3].T + T[:3, 3]
        return m.corners()

    def T_base_marker(self, marker_id: int, T_base_cam: np.ndarray | None = None) -> np.ndarray:
        m = self.marker(marker_id)
        if m is self.tool_marker:
            if T_base_cam is None:
                raise ValueError(f"marker {marker_id} is the tool marker (fixed in the camera frame): give T_base_cam")
            return check_rigid_transform(T_base_cam, "T_base_cam") @ m.T_ref_marker
        return m.T_ref_marker.copy()

    def wall_point_base(self, x_m: float, y_m: float) -> np.ndarray:
        """A point of the wall's base plane (relief not added), wall coordinates in metres."""
        return self.T_base_wall[:3, :3] @ np.array([x_m, y_m, 0.0]) + self.T_base_wall[:3, 3]


def marker_plate_masks(
    T_cam_marker: np.ndarray, half_side_m: float, calibration, dilate_px: int
) -> tuple[np.ndarray, np.ndarray]:
    """Left/right uint8 masks (1 inside) of a square plate of half side ``half_side_m``
    at ``T_cam_marker`` in the left camera of an ideal rectified rig (the right camera at
    ``(baseline, 0, 0)``), grown by ``dilate_px``: the tool marker's plate, rigid with the
    camera, is masked out of the VO this way."""
    h = float(half_side_m)
    corners = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    p_left = corners @ T_cam_marker[:3, :3].T + T_cam_marker[:3, 3]
    K = calibration.K_left
    masks = []
    for shift in (0.0, calibration.baseline_m):
        p = p_left - np.array([shift, 0.0, 0.0])
        uv = p[:, :2] / p[:, 2:3] * K[0, 0] + K[:2, 2]
        m = np.zeros((calibration.height, calibration.width), np.uint8)
        cv2.fillConvexPoly(m, np.round(uv).astype(np.int32), 1)
        masks.append(cv2.dilate(m, np.ones((dilate_px, dilate_px), np.uint8)))
    return masks[0], masks[1]
