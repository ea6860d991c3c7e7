"""Renders the simulated eye-in-hand stereo pair from the true camera pose (docs/architecture.md
"Simulation"; the thesis's ZED + ORB-SLAM2 Stereo source, thesis ch. 3 on P-I, Fig. 3.1).

Output: rectified, distortion-free pinhole pairs (``StereoCalibration.ideal``), ``uint8``
grey, the right camera at ``+baseline`` along the left camera's x.

Pixel convention (OpenCV's): pixel ``(u, v)`` with integer ``u, v`` is the **centre** of the
pixel in column u, row v; a point ``X`` of the camera frame lands at ``(u, v, 1) ∝ K·X``.
Every pixel samples the scene along the ray through its centre; marker plates are
supersampled ``S × S`` per pixel at ``u - 1/2 + (k + 1/2)/S`` (a box filter over the pixel's
area) so that their edges, hence ArUco corners, come out sub-pixel exact.

How (aimed at ≤ 10 ms per 672×376 pair on one core: tests/bench/bench_stereo_render.py):

* **Wall** - a plane, so pixel -> texture is a homography, evaluated vectorised; both
  cameras share the ray directions (same K and orientation), only their centres differ.
* **Relief** by parallax mapping: the texture coordinate is moved along the ray to where
  it meets the height field, two fixed-point steps ``h <- relief(x + (h - c_z)·r)`` on a
  half-resolution grid, interpolated; the relief is smooth (slopes ≪ 1) so this converges
  and self-occlusion is neglected.  Depth
  (:meth:`StereoRenderer.render_depth`) and disparity follow the same relief.
* **Anti-aliasing**: a mip pyramid of the albedo (``cv2.pyrDown``: level-k texel ``i`` sits on
  level-0 texel ``2^k·i``); the level is ``log2`` of the pixel footprint in texels
  (analytic Jacobian of the homography on a coarse grid), blended linearly between two
  integer levels per frame (trilinear filtering), sampled with ``cv2.remap``.
* **Markers** - OOI plates are drawn over the wall (they stand proud of it), far to near;
  the tool marker, fixed in the camera frame, last (it occludes the wall).
* **Effects** (:class:`RenderEffects`, all off by default, all seeded and a pure function of
  ``(seed, t_s)`` except motion blur, which uses the previous :meth:`StereoRenderer.render`
  call's pose): Gaussian noise, motion blur (average of sub-renders over the exposure along
  the constant body twist between the last two poses), exposure gain ramps and steps,
  left/right gain mismatch, vignetting.  The noise is drawn with ``cv2.randn`` after
  ``cv2.setRNGSeed`` (4× faster than numpy's generator at 672×376), so rendering with noise
  reseeds OpenCV's thread-local RNG.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from core.se3 import check_rigid_transform, se3_exp, se3_log
from drivers.stereo_types import StereoCalibration
from sim_drivers.stereo_scene import DEFAULT_DICTIONARY, MarkerSpec, Scene, marker_cells

MARKER_BLACK = 20.0  # albedo of the printed black, in grey levels at gain 1
MARKER_WHITE = 230.0
_LEVEL_GRID = 8  # mip level evaluated every 8 px and interpolated (it varies slowly)
_MAX_MARKER_SAMPLES = 4_000_000


@dataclass(frozen=True)
class RenderEffects:
    """Image degradations.  ``noise_sigma`` grey levels; ``exposure_time_s`` > 0 turns on
    motion blur (up to ``max_blur_samples`` sub-renders); the exposure gain is
    ``(1 + gain_ramp_amplitude·sin(2π t / gain_ramp_period_s)) · step_k`` with ``step_k``
    drawn uniformly in ``[1 - gain_step, 1 + gain_step]`` for each interval
    ``k = floor(t / gain_step_interval_s)``; the right image is multiplied by
    ``right_gain``; ``vignetting`` is the relative darkening at the image corners."""

    noise_sigma: float = 0.0
    exposure_time_s: float = 0.0
    max_blur_samples: int = 8
    gain_ramp_amplitude: float = 0.0
    gain_ramp_period_s: float = 8.0
    gain_step: float = 0.0
    gain_step_interval_s: float = 2.0
    right_gain: float = 1.0
    vignetting: float = 0.0

    def __post_init__(self) -> None:
        def check(name: str, ok) -> None:
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float, np.integer, np.floating))
                or not math.isfinite(v)
                or not ok(v)
            ):
                raise ValueError(f"RenderEffects.{name}: out of range, got {v!r}")

        check("noise_sigma", lambda v: v >= 0)
        check("exposure_time_s", lambda v: 0 <= v <= 1.0)
        check("max_blur_samples", lambda v: v >= 1 and int(v) == v)
        check("gain_ramp_amplitude", lambda v: 0 <= v < 1)
        check("gain_ramp_period_s", lambda v: v > 0)
        check("gain_step", lambda v: 0 <= v < 1)
        check("gain_step_interval_s", lambda v: v > 0)
        check("right_gain", lambda v: v > 0)
        check("vignetting", lambda v: 0 <= v < 1)

    def gain(self, t_s: float, seed: int) -> float:
        g = 1.0 + self.gain_ramp_amplitude * math.sin(2.0 * math.pi * t_s / self.gain_ramp_period_s)
        if self.gain_step > 0:
            k = math.floor(t_s / self.gain_step_interval_s)
            g *= 1.0 + self.gain_step * np.random.default_rng([seed, 0x6A1, k & 0x7FFFFFFF]).uniform(-1.0, 1.0)
        return g


def _marker_sources(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell grey levels of the black square, and a 1×1 white plate (its alpha)."""
    return np.where(cells > 127, MARKER_WHITE, MARKER_BLACK).astype(np.uint8), np.full((1, 1), 255, np.uint8)


@dataclass(frozen=True)
class _MarkerPatch:
    """A rendered plate: ``img[rows, cols] = img[rows, cols]·keep + value``."""

    rows: slice
    cols: slice
    keep: np.ndarray  # 1 - coverage, float32
    value: np.ndarray  # coverage-weighted grey, float32

    def apply(self, img: np.ndarray) -> None:
        roi = img[self.rows, self.cols]
        roi *= self.keep
        roi += self.value


def _marker_patch(
    shape: tuple[int, int],
    K: np.ndarray,
    T_cam_marker: np.ndarray,
    cells: np.ndarray,
    size_m: float,
    margin: float,
    supersample: int,
) -> _MarkerPatch | None:
    """One marker plate in an image of ``shape``, box-filtered over ``S×S`` samples per
    pixel (see the module docstring for the sample positions); None when not in view.

    The samples are taken by ``cv2.warpPerspective`` with nearest-neighbour lookup (exact:
    OpenCV evaluates the homography in double and rounds) into the cell image, and averaged
    by ``cv2.resize(INTER_AREA)``, an exact box filter for an integer factor."""
    h_img, w_img = shape
    R, t = T_cam_marker[:3, :3], T_cam_marker[:3, 3]
    if float(R[:, 2] @ t) >= 0.0:  # the face looks away from the camera
        return None
    half_plate = 0.5 * size_m * (1.0 + 2.0 * margin)
    plate = np.array(
        [
            [-half_plate, half_plate, 0.0],
            [half_plate, half_plate, 0.0],
            [half_plate, -half_plate, 0.0],
            [-half_plate, -half_plate, 0.0],
        ]
    )
    pc = plate @ R.T + t
    if np.any(pc[:, 2] <= 1e-3):  # (partly) behind the camera: not rendered
        return None
    uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
    u0 = max(0, int(math.floor(uv[:, 0].min() - 0.5)))
    u1 = min(w_img - 1, int(math.ceil(uv[:, 0].max() + 0.5)))
    v0 = max(0, int(math.floor(uv[:, 1].min() - 0.5)))
    v1 = min(h_img - 1, int(math.ceil(uv[:, 1].max() + 0.5)))
    if u1 < u0 or v1 < v0:
        return None
    nu, nv = u1 - u0 + 1, v1 - v0 + 1
    s = int(max(1, min(supersample, math.floor(math.sqrt(_MAX_MARKER_SAMPLES / (nu * nv))))))
    # supersample (j, i) of the ROI -> image (u, v) -> marker plane (x, y) [m]
    A_roi = np.array([[1.0 / s, 0.0, u0 - 0.5 + 0.5 / s], [0.0, 1.0 / s, v0 - 0.5 + 0.5 / s], [0.0, 0.0, 1.0]])
    H_roi2m = np.linalg.inv(K @ np.column_stack([R[:, 0], R[:, 1], t])) @ A_roi
    n_cells = cells.shape[0]
    # marker (x, y) -> cell image: cell c covers [c - 1/2, c + 1/2] around its centre c
    A_cells = np.array(
        [[n_cells / size_m, 0.0, 0.5 * n_cells - 0.5], [0.0, -n_cells / size_m, 0.5 * n_cells - 0.5], [0.0, 0.0, 1.0]]
    )
    A_plate = np.array([[0.5 / half_plate, 0.0, 0.0], [0.0, -0.5 / half_plate, 0.0], [0.0, 0.0, 1.0]])
    grey, white_plate = _marker_sources(cells)
    size = (nu * s, nv * s)
    flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    value = cv2.warpPerspective(
        grey, A_cells @ H_roi2m, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=MARKER_WHITE
    )
    alpha = cv2.warpPerspective(
        white_plate, A_plate @ H_roi2m, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    value = cv2.bitwise_and(value, alpha)
    if s > 1:
        value = cv2.resize(value.astype(np.float32), (nu, nv), interpolation=cv2.INTER_AREA)
        alpha = cv2.resize(alpha.astype(np.float32), (nu, nv), interpolation=cv2.INTER_AREA)
    else:
        value, alpha = value.astype(np.float32), alpha.astype(np.float32)
    return _MarkerPatch(slice(v0, v1 + 1), slice(u0, u1 + 1), np.float32(1.0) - alpha * np.float32(1.0 / 255.0), value)


def _composite_marker(
    img: np.ndarray,
    K: np.ndarray,
    T_cam_marker: np.ndarray,
    cells: np.ndarray,
    size_m: float,
    margin: float,
    supersample: int,
) -> None:
    """Draw one marker plate into ``img`` (float32, in place)."""
    patch = _marker_patch(img.shape, K, T_cam_marker, cells, size_m, margin, supersample)
    if patch is not None:
        patch.apply(img)


def _check_ideal(calibration: StereoCalibration) -> tuple[np.ndarray, float]:
    c = calibration
    K = c.K_left
    if (
        np.any(c.D_left != 0)
        or np.any(c.D_right != 0)
        or np.abs(c.R - np.eye(3)).max() > 1e-12
        or np.abs(c.K_left - c.K_right).max() > 1e-12
        or abs(c.T[1]) > 1e-12
        or abs(c.T[2]) > 1e-12
        or c.T[0] >= 0
        or K[0, 1] != 0
    ):
        raise ValueError(
            "StereoRenderer renders rectified ideal pinhole pairs: the calibration must have zero "
            "distortion, R = I, K_left = K_right without skew and T = (-baseline, 0, 0) "
            "(use StereoCalibration.ideal)"
        )
    return K, c.baseline_m


@dataclass(frozen=True)
class _Rays:
    rx: np.ndarray
    ry: np.ndarray
    inv_dz: np.ndarray
    front: np.ndarray
    abc: tuple
    rx_relief: np.ndarray | None  # on the half-resolution grid, in relief texels per albedo texel
    ry_relief: np.ndarray | None


class StereoRenderer:
    """``render(T_base_cam, t_s) -> (left, right)``; see the module docstring.

    ``supersample``: marker samples per pixel side; ``brightness`` scales the whole image
    (grey level = albedo · brightness · gain); ``background``: grey level where no surface is
    hit.
    """

    def __init__(
        self,
        scene: Scene,
        calibration: StereoCalibration,
        seed: int = 0,
        effects: RenderEffects | None = None,
        *,
        supersample: int = 4,
        brightness: float = 1.0,
        background: float = 40.0,
    ) -> None:
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a stereo_scene.Scene, got {type(scene).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not isinstance(supersample, (int, np.integer)) or supersample < 1:
            raise ValueError(f"supersample must be an integer >= 1, got {supersample!r}")
        if not (math.isfinite(brightness) and brightness > 0):
            raise ValueError(f"brightness must be > 0, got {brightness!r}")
        self.scene = scene
        self.calibration = calibration
        self.K, self.baseline_m = _check_ideal(calibration)
        self.seed = int(seed)
        self.effects = effects if effects is not None else RenderEffects()
        if not isinstance(self.effects, RenderEffects):
            raise TypeError(f"effects must be RenderEffects, got {type(self.effects).__name__}")
        self.supersample = int(supersample)
        self.brightness = float(brightness)
        self.background = float(background)
        self.width, self.height = int(calibration.width), int(calibration.height)
        self._u = np.arange(self.width, dtype=np.float32)[None, :]
        self._v = np.arange(self.height, dtype=np.float32)[:, None]
        self._u_half = (2.0 * np.arange((self.width + 1) // 2) + 0.5).astype(np.float32)[None, :]
        self._v_half = (2.0 * np.arange((self.height + 1) // 2) + 0.5).astype(np.float32)[:, None]
        gu = np.arange(0, self.width + _LEVEL_GRID, _LEVEL_GRID, dtype=np.float64)
        gv = np.arange(0, self.height + _LEVEL_GRID, _LEVEL_GRID, dtype=np.float64)
        self._grid_u, self._grid_v = gu[None, :], gv[:, None]
        levels = [scene.albedo]
        while min(levels[-1].shape) >= 64 and len(levels) < 10:
            levels.append(cv2.pyrDown(levels[-1]))
        self._mips = levels
        self._relief = scene.relief
        self._has_relief = scene.relief_m > 0
        r = None
        if self.effects.vignetting > 0:
            cx, cy = self.K[0, 2], self.K[1, 2]
            rr = ((self._u - cx) ** 2 + (self._v - cy) ** 2) / (cx * cx + cy * cy)
            r = (1.0 - self.effects.vignetting * rr).astype(np.float32)
        self._vignette = r
        self._T_cam_right = np.eye(4)
        self._T_cam_right[0, 3] = self.baseline_m
        self._last_pose: tuple[np.ndarray, float] | None = None
        self._tool_patches: dict[int, _MarkerPatch | None] = {}

    # ------------------------------------------------------------------ geometry
    def _ray_ratios(self, R_base_cam: np.ndarray, u: np.ndarray, v: np.ndarray):
        """Ray ``d = R_wall_cam · K⁻¹ (u, v, 1)`` in the wall frame at the pixel positions
        ``u`` (1, W) × ``v`` (H, 1), as ``r_x = d_x/d_z``, ``r_y = d_y/d_z``, ``1/d_z``, the
        mask of rays towards the wall's face, and d's linear coefficients.  Rays that miss
        the face get ratios far outside the texture."""
        K = self.K
        R_wc = self.scene.T_base_wall[:3, :3].T @ R_base_cam
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        a = R_wc[:, 0] / fx
        b = R_wc[:, 1] / fy
        c = R_wc[:, 2] - a * cx - b * cy
        f32 = np.float32
        dz = f32(a[2]) * u + (f32(b[2]) * v + f32(c[2]))
        front = dz < f32(-1e-6)
        all_front = bool(front.all())
        inv_dz = f32(1.0) / dz if all_front else np.where(front, f32(1.0) / np.where(front, dz, f32(-1.0)), f32(0.0))
        rx = (f32(a[0]) * u + (f32(b[0]) * v + f32(c[0]))) * inv_dz
        ry = (f32(a[1]) * u + (f32(b[1]) * v + f32(c[1]))) * inv_dz
        if not all_front:
            far = f32(1e7)
            rx[~front] = far
            ry[~front] = far
        return rx, ry, inv_dz, front, (a, b, c)

    def _rays(self, R_base_cam: np.ndarray) -> _Rays:
        """The rays of every pixel, shared by both cameras (same K and orientation), and of
        the half-resolution grid the relief is solved on (see :meth:`_texture_coords`)."""
        rx, ry, inv_dz, front, abc = self._ray_ratios(R_base_cam, self._u, self._v)
        if not self._has_relief:
            return _Rays(rx, ry, inv_dz, front, abc, None, None)
        rxh, ryh, _inv, _front, _abc = self._ray_ratios(R_base_cam, self._u_half, self._v_half)
        sx, sy = self.scene.relief_scale
        return _Rays(rx, ry, inv_dz, front, abc, rxh * np.float32(1.0 / sx), ryh * np.float32(1.0 / sy))

    def _wall_centre(self, T_base_cam: np.ndarray) -> np.ndarray:
        Tw = self.scene.T_base_wall
        return Tw[:3, :3].T @ (T_base_cam[:3, 3] - Tw[:3, 3])

    def _texture_coords(self, cw: np.ndarray, rays: _Rays):
        """Level-0 texel coordinates (col, row) of each pixel's hit on the relief, and the
        relief height there (None for a flat wall).

        The hit of the ray from the centre ``cw`` at wall height ``h`` has
        ``col = C0 + r_x·q``, ``row = R0 - r_y·q`` with ``q = (h - cw_z)/texel``.  ``h`` is
        solved by two fixed-point steps on a grid of 2×2-pixel block centres and
        interpolated bilinearly to the pixels: the relief's finest bumps (5 cm) span many
        pixels, so this moves the texture by 0.02 px (99th percentile; 0.15 px at worst,
        672×376 along the sequence motion) against per-pixel steps, and saves three
        quarters of the relief lookups."""
        texel = self.scene.texel_m
        h_px, w_px = self.scene.texture_shape
        f32 = np.float32
        C0 = (w_px - 1) / 2 + cw[0] / texel
        R0 = (h_px - 1) / 2 - cw[1] / texel
        q0 = -cw[2] / texel
        if not self._has_relief:
            return f32(C0) + rays.rx * f32(q0), f32(R0) - rays.ry * f32(q0), None
        sx, sy = self.scene.relief_scale
        # the same in relief texels: relief texel j's centre is albedo (j + 1/2)·s - 1/2
        C0r, R0r = f32((C0 + 0.5) / sx - 0.5), f32((R0 + 0.5) / sy - 0.5)
        q: Any = f32(q0)  # the ray's depth in texels: a scalar, then one per pixel
        h_half: Any = None
        for _ in range(2):
            h_half = cv2.remap(
                self._relief,
                C0r + rays.rx_relief * q,
                R0r - rays.ry_relief * q,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0.0,
            )
            q = h_half * f32(1.0 / texel) + f32(q0)
        # block centre j sits at pixel 2j + 1/2: exactly cv2.resize's convention for a factor 2
        h = cv2.resize(h_half, (2 * h_half.shape[1], 2 * h_half.shape[0]), interpolation=cv2.INTER_LINEAR)[
            : self.height, : self.width
        ]
        q = h * f32(1.0 / texel) + f32(q0)
        return f32(C0) + rays.rx * q, f32(R0) - rays.ry * q, h

    def _mip_weights(self, cw: np.ndarray, abc) -> tuple[int, np.ndarray | None, np.ndarray | None]:
        """Mip level pair and trilinear weights: ``(lo, w_lo, w_hi)`` blends levels ``lo``
        and ``lo + 1`` (``w_lo`` None: level ``lo`` alone).  The level is log2 of the pixel
        footprint in level-0 texels (analytic Jacobian of the pixel -> texel homography on
        a coarse grid, interpolated).  Two levels per frame, chosen around the 5th-95th
        percentile of the level, cover a wall seen from metres away; pixels outside that
        range take the nearer level (a little aliasing or blur there, for half the
        texture lookups of a three-level blend)."""
        a, b, c = abc
        u, v = self._grid_u, self._grid_v
        dx = a[0] * u + b[0] * v + c[0]
        dy = a[1] * u + b[1] * v + c[1]
        dz = a[2] * u + b[2] * v + c[2]
        dz = np.where(dz < -1e-9, dz, -1e-9)
        s = -cw[2] / self.scene.texel_m  # col = const + s·dx/dz, row = const - s·dy/dz
        inv2 = 1.0 / (dz * dz)
        dcol_du = s * (a[0] * dz - a[2] * dx) * inv2
        dcol_dv = s * (b[0] * dz - b[2] * dx) * inv2
        drow_du = s * (a[1] * dz - a[2] * dy) * inv2
        drow_dv = s * (b[1] * dz - b[2] * dy) * inv2
        foot2 = np.maximum(dcol_du**2 + drow_du**2, dcol_dv**2 + drow_dv**2)
        level = np.clip(0.5 * np.log2(np.maximum(foot2, 1e-12)), 0.0, len(self._mips) - 1)
        p5, p95 = np.percentile(level, (5.0, 95.0))
        lo = min(int(math.floor(p5)), len(self._mips) - 2)
        if len(self._mips) == 1 or p95 <= lo + 1e-3:
            return max(lo, 0), None, None
        frac = np.clip(level - lo, 0.0, 1.0).astype(np.float32)
        size = (frac.shape[1] * _LEVEL_GRID, frac.shape[0] * _LEVEL_GRID)
        w_hi = cv2.resize(frac, size, interpolation=cv2.INTER_LINEAR)[: self.height, : self.width]
        return lo, np.ascontiguousarray(np.float32(1.0) - w_hi), np.ascontiguousarray(w_hi)

    def _sample_wall(self, col, row, weights) -> np.ndarray:
        # two 1-channel lookups: OpenCV 5.1's remap has no SIMD path for 2 channels (one
        # 2-channel lookup of level k + upsampled level k+1 measured 2.8x slower than one
        # 1-channel lookup, more than the second lookup at half the scale costs)
        lo, w_lo, w_hi = weights
        imgs = []
        for k in (lo,) if w_lo is None else (lo, lo + 1):
            if k == 0:
                mx, my = col, row
            else:
                scale = np.float32(1.0 / (1 << k))
                mx, my = col * scale, row * scale
            imgs.append(
                cv2.remap(
                    self._mips[k], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=self.background
                )
            )
        blended = imgs[0] if w_lo is None else cv2.blendLinear(imgs[0], imgs[1], w_lo, w_hi)
        return blended.astype(np.float32)

    def _draw_markers(self, img: np.ndarray, T_base_view: np.ndarray, view: int) -> None:
        """OOI plates far to near, then the tool marker.  The tool marker is fixed in the
        camera frame, so its two patches (left, right) are rendered once and reused."""
        T_view_base = np.linalg.inv(T_base_view)
        ooi = [(T_view_base @ m.T_ref_marker, m) for m in self.scene.markers]
        ooi.sort(key=lambda e: -e[0][2, 3])
        for T_cm, m in ooi:
            _composite_marker(img, self.K, T_cm, self.scene.cells[m.marker_id], m.size_m, m.margin, self.supersample)
        tool = self.scene.tool_marker
        if tool is None:
            return
        if view not in self._tool_patches:
            T_view_left = np.eye(4) if view == 0 else np.linalg.inv(self._T_cam_right)
            self._tool_patches[view] = _marker_patch(
                img.shape,
                self.K,
                T_view_left @ tool.T_ref_marker,
                self.scene.cells[tool.marker_id],
                tool.size_m,
                tool.margin,
                self.supersample,
            )
        patch = self._tool_patches[view]
        if patch is not None:
            patch.apply(img)

    def _render_pair_linear(self, T_base_cam: np.ndarray, n_views: int = 2):
        """The left and right views (``n_views`` 1: the left only), float32 grey at gain 1
        (no effects)."""
        rays = self._rays(T_base_cam[:3, :3])
        T_base_right = T_base_cam @ self._T_cam_right
        weights = None
        views = []
        for view, T_view in enumerate((T_base_cam, T_base_right)[:n_views]):
            cw = self._wall_centre(T_view)
            if cw[2] <= 0:  # behind the wall: it shows its back, drawn as background
                img = np.full((self.height, self.width), self.background, np.float32)
            else:
                col, row, _h = self._texture_coords(cw, rays)
                if weights is None:  # the right camera's footprint differs negligibly (12 cm of 2.5 m)
                    weights = self._mip_weights(cw, rays.abc)
                img = self._sample_wall(col, row, weights)
            self._draw_markers(img, T_view, view)
            views.append(img)
        return tuple(views)

    # ------------------------------------------------------------------ public
    def render_depth(self, T_base_cam: np.ndarray) -> np.ndarray:
        """Left camera z-depth [m] of the wall (relief included, markers not), float32;
        ``inf`` where the wall is not hit."""
        T = check_rigid_transform(T_base_cam, "T_base_cam")
        rays = self._rays(T[:3, :3])
        cw = self._wall_centre(T)
        if cw[2] <= 0:
            return np.full((self.height, self.width), np.inf, np.float32)
        col, row, h = self._texture_coords(cw, rays)
        hh = np.float32(0) if h is None else h
        z = (hh - np.float32(cw[2])) * rays.inv_dz  # λ along d, whose camera z is 1
        h_px, w_px = self.scene.texture_shape
        inside = rays.front & (col >= -0.5) & (col <= w_px - 0.5) & (row >= -0.5) & (row <= h_px - 0.5)
        return np.where(inside, z, np.float32(np.inf)).astype(np.float32)

    def wall_coverage(self, T_base_cam: np.ndarray) -> float:
        """Fraction of the left image that sees the wall."""
        return float(np.isfinite(self.render_depth(T_base_cam)).mean())

    def reset_motion(self) -> None:
        """Forget the previous pose (the next frame has no motion blur)."""
        self._last_pose = None

    def render(self, T_base_cam: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        T = check_rigid_transform(T_base_cam, "T_base_cam")
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        fx_ = self.effects
        last, self._last_pose = self._last_pose, (T.copy(), float(t_s))
        n_sub = 1
        if fx_.exposure_time_s > 0 and last is not None and t_s > last[1]:
            twist = se3_log(np.linalg.inv(last[0]) @ T) / (t_s - last[1])  # body twist [v, w]
            cw = self._wall_centre(T)
            dist = max(0.3, abs(cw[2]))
            blur_px = (
                fx_.exposure_time_s * self.K[0, 0] * (np.linalg.norm(twist[:3]) / dist + np.linalg.norm(twist[3:]))
            )
            n_sub = int(min(fx_.max_blur_samples, max(1, math.ceil(blur_px))))
        if n_sub == 1:
            left, right = self._render_pair_linear(T)
        else:
            left = np.zeros((self.height, self.width), np.float32)
            right = np.zeros_like(left)
            for tau in ((np.arange(n_sub) + 0.5) / n_sub - 0.5) * fx_.exposure_time_s:
                lk, rk = self._render_pair_linear(T @ se3_exp(twist * tau))
                left += lk
                right += rk
            left *= np.float32(1.0 / n_sub)
            right *= np.float32(1.0 / n_sub)
        g = np.float32(self.brightness * fx_.gain(float(t_s), self.seed))
        if self._vignette is not None:
            left *= self._vignette
            right *= self._vignette
        noise = None
        if fx_.noise_sigma > 0:
            cv2.setRNGSeed(int((self.seed * 1_000_003 + round(t_s * 1e6)) % 2_147_483_647))
            noise = (np.empty_like(left), np.empty_like(right))
            # OpenCV's stubs want arrays for mean and sigma; scalars are what its docs show
            cv2.randn(noise[0], 0.0, fx_.noise_sigma)  # type: ignore[call-overload]
            cv2.randn(noise[1], 0.0, fx_.noise_sigma)  # type: ignore[call-overload]
        return (
            _to_uint8(left, g, None if noise is None else noise[0]),
            _to_uint8(right, g * np.float32(fx_.right_gain), None if noise is None else noise[1]),
        )


def _to_uint8(img: np.ndarray, gain: float | np.floating = 1.0, noise: np.ndarray | None = None) -> np.ndarray:
    """``gain · img + noise`` rounded and saturated to uint8 (convertScaleAbs takes |x|, so
    negative values, which only noise can make, are clipped to 0 first)."""
    if noise is not None:
        img = cv2.max(cv2.scaleAdd(img, float(gain), noise), 0.0)
        gain = 1.0
    return cv2.convertScaleAbs(img, alpha=float(gain))


@lru_cache(maxsize=8)
def _marker_scene(marker_id: int, size_m: float, margin: float, seed: int, dictionary: int, texel_m: float) -> Scene:
    # wall = marker plane, base = marker frame: the camera pose is T_cam_marker⁻¹
    side = min(40.0, max(1.0, 2000 * texel_m))
    return Scene(
        np.eye(4),
        wall_size_m=(side, side * 0.75),
        texel_m=texel_m,
        relief_m=0.0,
        seed=seed,
        markers=[MarkerSpec(marker_id, size_m, np.eye(4), margin)],
        dictionary=dictionary,
    )


@lru_cache(maxsize=4)
def _marker_renderer(
    marker_id: int,
    size_m: float,
    margin: float,
    seed: int,
    dictionary: int,
    texel_m: float,
    K: tuple,
    width: int,
    height: int,
    supersample: int,
) -> StereoRenderer:
    scene = _marker_scene(marker_id, size_m, margin, seed, dictionary, texel_m)
    K_arr = np.array(K, dtype=float).reshape(3, 3)
    calib = StereoCalibration(
        width, height, K_arr, np.zeros(5), K_arr.copy(), np.zeros(5), np.eye(3), np.array([-0.1, 0.0, 0.0])
    )
    return StereoRenderer(scene, calib, seed, supersample=supersample, background=128.0)


def render_marker_view(
    K: np.ndarray,
    T_cam_marker: np.ndarray,
    marker_id: int,
    size_m: float,
    width: int,
    height: int,
    *,
    background: str | float = "plain",
    margin: float = 0.25,
    supersample: int = 8,
    dictionary: int = DEFAULT_DICTIONARY,
    noise_sigma: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """One ArUco marker seen by a pinhole camera ``K`` (no distortion), ``uint8`` (H, W).

    ``T_cam_marker`` is the marker in the camera frame (OpenCV marker frame, see
    ``stereo_scene``); ``size_m`` the black square's side.  ``background``: ``"plain"``
    (grey 128), a grey level, or ``"texture"`` (the marker lies on a rock-textured plane).
    The marker's corners project exactly to ``K · T_cam_marker · corner`` in OpenCV's
    pixel-centre convention; edges are box-filtered over ``supersample²`` samples per pixel.
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"K must be a finite 3x3 pinhole matrix with last row (0, 0, 1), got {K.tolist()}")
    T = check_rigid_transform(T_cam_marker, "T_cam_marker")
    if (
        isinstance(width, bool)
        or not isinstance(width, (int, np.integer))
        or width < 8
        or not isinstance(height, (int, np.integer))
        or height < 8
    ):
        raise ValueError(f"width and height must be integers >= 8, got {width!r} x {height!r}")
    if not (isinstance(size_m, (int, float)) and math.isfinite(size_m) and size_m > 0):
        raise ValueError(f"size_m must be > 0, got {size_m!r}")
    if (
        isinstance(noise_sigma, bool)
        or not isinstance(noise_sigma, (int, float))
        or not math.isfinite(noise_sigma)
        or noise_sigma < 0
    ):
        raise ValueError(f"noise_sigma must be a finite number >= 0 (grey levels), got {noise_sigma!r}")
    cells = marker_cells(marker_id, dictionary)
    if background == "texture":
        dist = max(0.05, float(np.linalg.norm(T[:3, 3])))
        # texel ≈ the pixel footprint, on a half-octave ladder so nearby poses share one
        # cached wall (building a wall costs ~0.1-0.5 s)
        texel = max(0.0005, 2.0 ** (round(2.0 * math.log2(dist / K[0, 0])) / 2.0))
        renderer = _marker_renderer(
            int(marker_id),
            float(size_m),
            float(margin),
            int(seed),
            int(dictionary),
            texel,
            tuple(K.ravel().tolist()),
            int(width),
            int(height),
            int(supersample),
        )
        (img,) = renderer._render_pair_linear(np.linalg.inv(T), n_views=1)
    else:
        if background == "plain":
            level = 128.0
        elif isinstance(background, (int, float)) and not isinstance(background, bool) and 0 <= background <= 255:
            level = float(background)
        else:
            raise ValueError(f"background must be 'plain', 'texture' or a grey level in [0, 255], got {background!r}")
        img = np.full((int(height), int(width)), level, np.float32)
        _composite_marker(img, K, T, cells, float(size_m), float(margin), int(supersample))
    noise = None
    if noise_sigma > 0:
        cv2.setRNGSeed(int(seed) % 2_147_483_647)
        noise = np.empty_like(img)
        cv2.randn(noise, 0.0, float(noise_sigma))  # type: ignore[call-overload]  # scalars, as OpenCV's docs show
    return _to_uint8(img, 1.0, noise)
