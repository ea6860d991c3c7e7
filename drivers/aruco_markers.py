"""ArUco marker poses of the tool and the objects of interest (OOI) in the camera frame.

Vision-aided positioning (thesis P-V, METHODS.md §7) drives the tool to a visually detected
OOI: one ArUco marker sits on the tool tip, in the eye-in-hand camera's view, and one or more
on the OOI; the pose error between tool and OOI is measured directly in the camera frame
``cam`` (DESIGN.md), so the kinematic model's errors do not enter it.  This module is that
measurement:

- :class:`MarkerDetector` — OpenCV's ``cv2.aruco.ArucoDetector`` for the corners, their
  pixel-convention bias removed (below) — or, with ``refinement="edge"``, refitted to the
  marker's outline by :func:`fit_marker_edges` (sub-millimetre at 2 m on the simulated
  camera, where OpenCV's best refinement is millimetres off: tests/bench/bench_markers.py)
  — then ``cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)`` (both solutions of the planar
  square), each refined by ``solvePnPRefineLM``; an observation is flagged ``ambiguous``
  when the two solutions reproject almost equally well (the classic planar flip:
  orientation uncertain, position nearly the same) and carries both.
- :class:`MarkerPoseAverager` — a per-id sliding window over frames (positions: mean,
  rotations: Markley's quaternion average, ``scipy.spatial.transform.Rotation.mean``),
  restarted when an id is lost or its pose jumps; of an ambiguous observation it takes
  the pose consistent with the window.
- :class:`TargetEstimator` — tool and OOI poses, ``T_tool_ooi``, the tool→OOI position error
  in the camera and in the tool frame, validity and age, and the Zenoh ``target`` message.

Marker frame (OpenCV's): origin at the marker centre, x to the right of the printed marker,
y up, z out of the printed face towards the viewer.  ``T_cam_marker`` maps marker
coordinates into the camera optical frame.  Corners are returned in the detector's order
(top-left, top-right, bottom-right, bottom-left of the printed marker), which is also the
object-point order ``SOLVEPNP_IPPE_SQUARE`` requires.

Pixel convention and corner bias
--------------------------------
``K`` follows OpenCV: integer pixel coordinates ``(u, v)`` are pixel *centres*, so the image
spans ``[-0.5, W - 0.5]``.  Measured on exact renders (supersampled 8x8 area-averaged,
1280x720, fx = 900 px, 10 cm DICT_4X4_50 marker, 0.6-4 m, random tilts up to 35 deg and any
in-plane rotation, 20-30 renders per band; repeated on ``sim_drivers.stereo_render``'s
renders, which agree within 0.03 px), each refinement's corner error (detected minus
true projection) fits ``shift + edge offset`` — every corner moved by a constant ``(sx, sy)``
and every edge moved along its outward normal by ``e`` — as:

=========  ==============  ==========  ======================  ======================
method     sx, sy (px)     e (px)      RMS before -> after     what it is
=========  ==============  ==========  ======================  ======================
none       0.00, 0.00      -0.40       0.52 -> 0.33            polygon on the dark
                                                               boundary pixels' centres
subpix     0.00, 0.00      -0.10       0.15 -> 0.11            cornerSubPix, slight pull
                                                               inwards
contour    0.00, 0.00      -0.47       0.49 -> 0.08            lines fitted through the
                                                               dark contour pixels, half
                                                               a pixel inside the edge
apriltag   +0.42, +0.42    0.00        0.44 -> 0.07            quad fit nearly in the
                                                               pixel-corner convention
                                                               (centres at +0.5), not K's
edge       (none's, then   0.00        0.52 -> 0.002           area-integral edge fit,
           the fit)                                            :func:`fit_marker_edges`
=========  ==============  ==========  ======================  ======================

(the shifts of none/subpix/contour measured below 0.015 px and the edge offset of
apriltag -0.014 px, both set to zero; the figures held within 0.02 px from 0.6 m to 4 m,
except subpix's edge offset, -0.07 at 0.75 m to -0.20 at 3.5 m).  Why it matters: an edge
offset ``e`` changes the apparent side of an ``s_px``-pixel marker by ``2e``, so the depth
comes out wrong by ``Z · 2e / s_px`` — a relative error that grows linearly with distance
(``s_px ∝ 1/Z``): -0.47 px on a 45 px marker at 2 m is 4 cm of depth for ``contour``.  A
constant shift moves the marker sideways by ``Z · s / f`` (1 mm at 2 m for ``apriltag``).
:data:`MEASURED_CORNER_BIAS` holds these values; they are a property of the detector on
sharp images, so a camera whose images are much blurrier can pass its own
:class:`CornerBias` (``CornerBias()`` turns the correction off).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from core.se3 import quat_from_matrix, transform_inverse

__all__ = [
    "CornerBias",
    "MEASURED_CORNER_BIAS",
    "REFINEMENTS",
    "MarkerObservation",
    "MarkerDetector",
    "MarkerPoseAverager",
    "MarkerTrack",
    "TargetState",
    "TargetEstimator",
    "marker_object_points",
    "fit_marker_edges",
]

#: The ``refinement=`` names and the OpenCV corner refinement each runs in the detector;
#: ``edge`` takes OpenCV's unrefined corners to :func:`fit_marker_edges`.
REFINEMENTS = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "edge": cv2.aruco.CORNER_REFINE_NONE,
}


@dataclass(frozen=True)
class CornerBias:
    """A detector's systematic corner error, in pixels: every corner displaced by
    ``(shift_x_px, shift_y_px)`` and every edge by ``edge_offset_px`` along its outward normal
    (negative: the edges are found inside the marker).  :meth:`remove` undoes both."""

    shift_x_px: float = 0.0
    shift_y_px: float = 0.0
    edge_offset_px: float = 0.0

    def __post_init__(self) -> None:
        for name in ("shift_x_px", "shift_y_px", "edge_offset_px"):
            value = getattr(self, name)
            if not math.isfinite(value) or abs(value) > 5.0:
                raise ValueError(f"CornerBias.{name} must be a finite number of pixels within ±5, got {value!r}")

    def remove(self, corners: np.ndarray) -> np.ndarray:
        """Corners (4, 2) of one quadrilateral with the bias taken out."""
        corners = np.asarray(corners, dtype=float)
        out = corners - (self.shift_x_px, self.shift_y_px)
        if self.edge_offset_px == 0.0:
            return out
        # Moving both edges through a corner outward by e moves the corner to the intersection
        # of the moved lines: N · delta = (e, e), N's rows the two edges' outward unit normals.
        centre = out.mean(axis=0)
        shifted = out.copy()
        for i in range(4):
            normals = []
            for a, b in ((out[i - 1], out[i]), (out[i], out[(i + 1) % 4])):
                d = b - a
                n = np.array([d[1], -d[0]]) / max(np.hypot(d[0], d[1]), 1e-12)
                if n @ ((a + b) / 2.0 - centre) < 0.0:
                    n = -n
                normals.append(n)
            N = np.array(normals)
            if abs(np.linalg.det(N)) < 1e-6:  # degenerate quad (collinear edges): leave the corner
                continue
            shifted[i] = out[i] - np.linalg.solve(N, np.full(2, self.edge_offset_px))
        return shifted


#: Corner bias of each refinement, measured on exact renders (see the module docstring).
MEASURED_CORNER_BIAS = {
    "none": CornerBias(edge_offset_px=-0.40),
    "subpix": CornerBias(edge_offset_px=-0.10),
    "contour": CornerBias(edge_offset_px=-0.47),
    "apriltag": CornerBias(shift_x_px=0.42, shift_y_px=0.42),
    "edge": CornerBias(edge_offset_px=-0.40),  # that of "none", whose corners start the fit
}


def marker_object_points(size_m: float) -> np.ndarray:
    """The corners (4, 3) of a square marker of side ``size_m`` in the marker frame, in the
    detector's corner order, which is the order ``SOLVEPNP_IPPE_SQUARE`` requires."""
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def fit_marker_edges(gray: np.ndarray, corners: np.ndarray, cells_per_side: int, *,
                     iterations: int = 2, min_contrast: float = 10.0) -> np.ndarray | None:
    """Corners (4, 2) of the marker's black square refitted to its four outer edges.

    Written here because OpenCV's refinements leave 0.1-0.5 px of edge-phase-dependent
    corner error on a 45-pixel marker (measured, module docstring): a tenth of a pixel is
    already ~1 cm of depth at 2 m.  Each edge is located at ~2 points per pixel of its
    length from a profile across it: with a linear sensor and any symmetric blur, the area
    under the dark fraction ``(bright - I)/(bright - dark)`` of a profile running from
    inside (``s = -h``) to outside (``s = +h``) equals ``s_edge + h`` exactly, whatever the
    edge's phase on the pixel grid (the integral of the box-filtered step is the step's) —
    unlike the 50 % crossing, which is off by up to 0.09 px.  A total-least-squares line
    through the edge points of each side, intersected with its neighbours, gives the
    corners; two passes, the second along the first pass's lines.  ``h`` stays within 40 %
    of a cell so that the profile ends on the black border and on the white margin.
    Returns None when the marker is too small (fewer than 8 profiles fit along an edge,
    about 10 px of side) or too faint (``bright - dark < min_contrast`` grey levels).  Assumes a linear
    (not gamma-encoded) grey response.
    """
    corners = np.asarray(corners, dtype=float)
    lo = np.floor(corners.min(axis=0)).astype(int) - 5
    hi = np.ceil(corners.max(axis=0)).astype(int) + 6
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, (gray.shape[1], gray.shape[0]))
    if np.any(hi - lo < 8):
        return None
    patch = gray[lo[1]:hi[1], lo[0]:hi[0]].astype(np.float64)
    c = corners - lo
    for _ in range(iterations):
        centre = c.mean(axis=0)
        side_px = np.mean(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1))
        h = float(np.clip(0.4 * side_px / cells_per_side, 1.0, 3.0))
        s = np.linspace(-h, h, int(round(2 * h / 0.25)) + 1)
        # The profiles of all four edges, bilinearly interpolated in one call.
        starts, directions, normals, along = [], [], [], []
        for k in range(4):
            a, b = c[k], c[(k + 1) % 4]
            length = float(np.linalg.norm(b - a))
            d = (b - a) / length
            n = np.array([d[1], -d[0]])
            if n @ ((a + b) / 2.0 - centre) < 0.0:
                n = -n
            t = np.arange(h + 1.0, length - h - 1.0, 0.5)  # clear of the corners, where profiles cross two edges
            if t.size < 8:
                return None
            starts.append(a)
            directions.append(d)
            normals.append(n)
            along.append(t)
        P = np.concatenate([a + t[:, None] * d for a, d, t in zip(starts, directions, along)])
        N = np.concatenate([np.broadcast_to(n, (t.size, 2)) for n, t in zip(normals, along)])
        Q = P[:, None, :] + s[None, :, None] * N[:, None, :]
        I = map_coordinates(patch, [Q[..., 1].ravel(), Q[..., 0].ravel()], order=1, mode="nearest")
        I = I.reshape(Q.shape[:2])
        lines = []
        for edge in np.split(np.arange(P.shape[0]), np.cumsum([t.size for t in along])[:-1]):
            profiles = I[edge]
            dark, bright = np.median(profiles[:, 0]), np.median(profiles[:, -1])
            if bright - dark < min_contrast:
                return None
            # not clipped to [0, 1]: clipping the noise on the plateaus would bias the area
            dark_fraction = (bright - profiles) / (bright - dark)
            edge_points = P[edge] + (np.trapezoid(dark_fraction, s, axis=1) - h)[:, None] * N[edge]
            mean = edge_points.mean(axis=0)
            # total least squares: the line's normal is the covariance's minor eigenvector
            normal = np.linalg.eigh(np.cov((edge_points - mean).T))[1][:, 0]
            lines.append((normal, float(normal @ mean)))
        fitted = np.empty_like(c)
        for i in range(4):
            (n1, d1), (n2, d2) = lines[i - 1], lines[i]
            N = np.array([n1, n2])
            if abs(np.linalg.det(N)) < 1e-3:
                return None
            fitted[i] = np.linalg.solve(N, np.array([d1, d2]))
        if np.abs(fitted - c).max() > 3.0:  # the fit wandered off the outline: keep the detector's
            return None
        c = fitted
    return c + lo


@dataclass(frozen=True)
class MarkerObservation:
    """One marker in one image.

    ``corners`` (4, 2): bias-corrected, in ``K``'s pixel-centre convention (raw, distorted
    image).  ``reprojection_error_px``: RMS over the 4 corners of the chosen pose;
    ``alternative_error_px`` that of IPPE's other solution, ``T_cam_marker_alternative`` that
    solution (None when IPPE gave one); ``ambiguous``: the two errors differ by less than
    the detector's ``ambiguity_margin_px``.
    """

    id: int
    corners: np.ndarray
    T_cam_marker: np.ndarray
    reprojection_error_px: float
    ambiguous: bool
    size_m: float
    alternative_error_px: float
    T_cam_marker_alternative: np.ndarray | None = None


def _transform_from_rt(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


def _finite_matrix(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a {shape} array of numbers, got {value!r}") from exc
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


def _positive_size(value, name: str) -> float:
    try:
        size = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a marker side length in metres, got {value!r}") from exc
    if not math.isfinite(size) or size <= 0.0:
        raise ValueError(f"{name} must be a positive, finite side length in metres, got {value!r}")
    return size


class MarkerDetector:
    """Detects ArUco markers in grey images and estimates each one's ``T_cam_marker``.

    ``K`` (3, 3) and ``dist`` (OpenCV order k1 k2 p1 p2 [k3 ...], or None for none) are the
    camera's intrinsics.  ``marker_sizes`` maps an id to its printed side (black square) in
    metres; other ids get ``default_size_m``, or are ignored when it is None (a marker whose
    size is unknown has no metric pose).  ``refinement``: OpenCV's corner refinement
    (``none``, ``subpix``, ``contour``, ``apriltag``) or ``edge`` (OpenCV's unrefined corners
    refitted by :func:`fit_marker_edges`: the most accurate on the simulated camera, not yet
    checked on real images, hence not the default).  ``corner_bias`` overrides the
    refinement's measured bias (:data:`MEASURED_CORNER_BIAS`).  ``refine_lm``: polish IPPE's
    pose with Levenberg-Marquardt on the reprojection error.  ``ambiguity_margin_px``: flag a pose
    ambiguous when IPPE's other solution reprojects within this of the chosen one (detector
    corner noise is 0.1-0.3 px, so a smaller difference cannot tell the two apart).
    ``apriltag_min_contrast``: the least black/white difference (grey levels) the AprilTag
    quad search accepts; keep it above ~7x the sensor noise.
    """

    def __init__(self, K, dist=None, *, dictionary: str = "DICT_4X4_50", refinement: str = "apriltag",
                 marker_sizes: Mapping[int, float] | None = None, default_size_m: float | None = 0.1,
                 corner_bias: CornerBias | None = None, refine_lm: bool = True,
                 ambiguity_margin_px: float = 0.3, apriltag_min_contrast: int = 30) -> None:
        self.K = _finite_matrix(K, "K (camera matrix)", (3, 3))
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or np.any(self.K[2] != (0.0, 0.0, 1.0)):
            raise ValueError(f"K must be a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                             f"got {self.K.tolist()}")
        if dist is None:
            self.dist = np.zeros(5)
        else:
            d = np.asarray(dist, dtype=float).reshape(-1)
            if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
                raise ValueError(f"dist must hold 4, 5, 8, 12 or 14 finite coefficients in OpenCV's order "
                                 f"(k1 k2 p1 p2 [k3 ...]), got {d.tolist()}")
            self.dist = d
        if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") \
                or not isinstance(getattr(cv2.aruco, dictionary, None), int):
            known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
            raise ValueError(f"unknown ArUco dictionary {dictionary!r}; OpenCV knows {', '.join(known)}")
        if refinement not in REFINEMENTS:
            raise ValueError(f"unknown corner refinement {refinement!r}; choose one of {', '.join(REFINEMENTS)}")
        self.dictionary = dictionary
        self.refinement = refinement
        self.marker_sizes = {int(k): _positive_size(v, f"marker_sizes[{k}]") for k, v in (marker_sizes or {}).items()}
        self.default_size_m = None if default_size_m is None else _positive_size(default_size_m, "default_size_m")
        if self.default_size_m is None and not self.marker_sizes:
            raise ValueError("give marker_sizes or default_size_m: without a side length no marker has a metric pose")
        if corner_bias is not None and not isinstance(corner_bias, CornerBias):
            raise ValueError(f"corner_bias must be a CornerBias or None, got {corner_bias!r}")
        self.corner_bias = MEASURED_CORNER_BIAS[refinement] if corner_bias is None else corner_bias
        self.refine_lm = bool(refine_lm)
        if not math.isfinite(ambiguity_margin_px) or ambiguity_margin_px < 0:
            raise ValueError(f"ambiguity_margin_px must be a finite number >= 0, got {ambiguity_margin_px!r}")
        self.ambiguity_margin_px = float(ambiguity_margin_px)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = REFINEMENTS[refinement]
        if not isinstance(apriltag_min_contrast, (int, np.integer)) or not 0 <= apriltag_min_contrast <= 255:
            raise ValueError(f"apriltag_min_contrast must be a grey-level difference 0..255, "
                             f"got {apriltag_min_contrast!r}")
        # OpenCV's default (5 grey levels) lets sensor noise of sigma 2-4 form thousands of
        # candidate clusters in the AprilTag quad search: 300-400 ms per 1280x720 frame instead
        # of 10-13 ms (measured), with the same corners on the marker.
        params.aprilTagMinWhiteBlackDiff = int(apriltag_min_contrast)
        aruco_dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary, params)
        self._cells_per_side = aruco_dictionary.markerSize + 2 * params.markerBorderBits

    def size_of(self, marker_id: int) -> float | None:
        return self.marker_sizes.get(int(marker_id), self.default_size_m)

    def detect_corners(self, gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """``(id, corners (4, 2))`` of every marker found, corners as the detector gives them
        (before the bias correction)."""
        self._check_image(gray)
        corners, ids, _rejected = self._detector.detectMarkers(gray)
        if ids is None:
            return []
        return [(int(i), np.asarray(c, dtype=float).reshape(4, 2)) for i, c in zip(ids.reshape(-1), corners)]

    def detect(self, gray: np.ndarray) -> list[MarkerObservation]:
        """Every marker of known size in ``gray`` (uint8, (H, W)), sorted by id."""
        observations = []
        for marker_id, raw in self.detect_corners(gray):
            size = self.size_of(marker_id)
            if size is None:
                continue
            observation = self.estimate_pose(marker_id, self.refine_corners(gray, raw), size)
            if observation is not None:
                observations.append(observation)
        observations.sort(key=lambda o: o.id)
        return observations

    def refine_corners(self, gray: np.ndarray, raw: np.ndarray) -> np.ndarray:
        """The detector's corners in K's convention: bias removed, and for ``edge`` refitted
        to the marker's outline (the corrected corners stand when the marker is too small or
        too faint for the fit)."""
        corners = self.corner_bias.remove(raw)
        if self.refinement == "edge":
            fitted = fit_marker_edges(gray, corners, self._cells_per_side)
            if fitted is not None:
                return fitted
        return corners

    def estimate_pose(self, marker_id: int, corners: np.ndarray, size_m: float) -> MarkerObservation | None:
        """Pose of one marker from its (bias-corrected) corners; None when PnP finds no pose."""
        corners = _finite_matrix(corners, "corners", (4, 2))
        object_points = marker_object_points(size_m)
        image_points = corners.reshape(4, 1, 2)
        n, rvecs, tvecs, _errors = cv2.solvePnPGeneric(object_points, image_points, self.K, self.dist,
                                                       flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if n == 0:
            return None
        # Ambiguity is judged on IPPE's own two solutions: LM started from the worse one can
        # slide into the better one and would hide the flip.
        solutions = sorted(
            ((self._rms_error(object_points, corners, r, t), np.asarray(r, dtype=float).reshape(3, 1),
              np.asarray(t, dtype=float).reshape(3, 1)) for r, t in zip(rvecs, tvecs)),
            key=lambda s: s[0])
        best_error, rvec, tvec = solutions[0]
        alternative_error = solutions[1][0] if len(solutions) > 1 else math.inf
        ambiguous = alternative_error - best_error < self.ambiguity_margin_px
        if self.refine_lm:
            rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, self.K, self.dist, rvec, tvec)
            best_error = self._rms_error(object_points, corners, rvec, tvec)
        if tvec[2, 0] <= 0.0 or not np.all(np.isfinite(tvec)):
            return None
        T_alternative = None
        if len(solutions) > 1 and solutions[1][2][2, 0] > 0.0:
            _, rvec_alt, tvec_alt = solutions[1]
            if self.refine_lm:
                rvec_alt, tvec_alt = cv2.solvePnPRefineLM(object_points, image_points, self.K, self.dist,
                                                          rvec_alt, tvec_alt)
            T_alternative = _transform_from_rt(rvec_alt, tvec_alt)
        return MarkerObservation(
            id=int(marker_id), corners=corners, T_cam_marker=_transform_from_rt(rvec, tvec),
            reprojection_error_px=float(best_error), ambiguous=bool(ambiguous), size_m=float(size_m),
            alternative_error_px=float(alternative_error), T_cam_marker_alternative=T_alternative)

    def _rms_error(self, object_points, corners, rvec, tvec) -> float:
        projected, _ = cv2.projectPoints(object_points, rvec, tvec, self.K, self.dist)
        return float(np.sqrt(np.mean(np.sum((projected.reshape(4, 2) - corners) ** 2, axis=1))))

    @staticmethod
    def _check_image(gray) -> None:
        if not isinstance(gray, np.ndarray):
            raise ValueError(f"image must be a numpy array, got {type(gray).__name__}")
        if gray.ndim != 2:
            raise ValueError(f"image must be grey (H, W), got shape {gray.shape}; convert colour images with "
                             f"cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)")
        if gray.dtype != np.uint8:
            raise ValueError(f"image must be uint8 grey levels, got dtype {gray.dtype}")
        if gray.shape[0] < 8 or gray.shape[1] < 8:
            raise ValueError(f"image of {gray.shape[1]}x{gray.shape[0]} pixels is too small to hold a marker")


def _check_transform(T, name: str) -> np.ndarray:
    T = _finite_matrix(T, name, (4, 4))
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) <= 0 or np.any(T[3] != (0, 0, 0, 1)):
        raise ValueError(f"{name} must be a rigid transform (rotation + translation), got {T.tolist()}")
    return T


def _poses_by_id(poses, what: str) -> dict[int, np.ndarray]:
    """``{id: T_cam_marker}`` from a list of observations or a mapping id -> 4x4."""
    if isinstance(poses, Mapping):
        items = poses.items()
    else:
        items = []
        for o in poses:
            if not isinstance(o, MarkerObservation):
                raise ValueError(f"{what} takes MarkerObservation items or a mapping id -> T_cam_marker, got {o!r}")
            items.append((o.id, o.T_cam_marker))
    return {int(i): _check_transform(T, f"T_cam_marker of marker {i}") for i, T in items}


def _mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    # Rotation.mean is Markley's quaternion average (sign-invariant, the chordal L2 mean).
    out[:3, :3] = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts])).mean().as_matrix()
    return out


class MarkerPoseAverager:
    """Per-marker average of the last ``window`` frames' poses.

    A marker's window restarts when the marker is missing from a frame (id loss) or when its
    new pose is more than ``jump_position_m`` / ``jump_angle_rad`` from the current average (a
    real move, or a flip of an ambiguous pose, must not be smeared into the old one).  An
    ambiguous observation contributes whichever of its two IPPE poses is nearer the current
    average in rotation (temporal disambiguation of the planar flip; counted in
    ``flips_resolved``), so that a flip neither restarts the window nor enters it.
    """

    def __init__(self, window: int = 10, *, jump_position_m: float = 0.05,
                 jump_angle_rad: float = math.radians(10.0)) -> None:
        if not isinstance(window, (int, np.integer)) or isinstance(window, bool) or window < 1:
            raise ValueError(f"window must be an integer number of frames >= 1, got {window!r}")
        for name, value in (("jump_position_m", jump_position_m), ("jump_angle_rad", jump_angle_rad)):
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive, finite threshold, got {value!r}")
        self.window = int(window)
        self.jump_position_m = float(jump_position_m)
        self.jump_angle_rad = float(jump_angle_rad)
        self._history: dict[int, deque] = {}
        self._average: dict[int, np.ndarray] = {}
        self.resets = 0  # windows restarted by a jump (not by id loss)
        self.flips_resolved = 0

    def update(self, poses: Iterable[MarkerObservation] | Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Add one frame's poses; returns the averaged ``T_cam_marker`` of each marker in it."""
        if not isinstance(poses, Mapping):
            poses = list(poses)
        frame = _poses_by_id(poses, "MarkerPoseAverager.update")
        alternatives = {} if isinstance(poses, Mapping) else {
            o.id: o.T_cam_marker_alternative for o in poses if o.ambiguous and o.T_cam_marker_alternative is not None}
        for lost in set(self._history) - set(frame):
            del self._history[lost]
            del self._average[lost]
        for marker_id, T in frame.items():
            alternative = alternatives.get(marker_id)
            if alternative is not None and marker_id in self._average:
                average = self._average[marker_id]
                alternative = _check_transform(alternative, f"T_cam_marker_alternative of marker {marker_id}")
                if _rotation_angle(average, alternative) < _rotation_angle(average, T):
                    T = alternative
                    self.flips_resolved += 1
            history = self._history.get(marker_id)
            if history is not None and self._jumped(self._average[marker_id], T):
                history = None
                self.resets += 1
            if history is None:
                history = self._history[marker_id] = deque(maxlen=self.window)
            history.append(T)
            self._average[marker_id] = _mean_pose(history)
        return {i: self._average[i].copy() for i in sorted(frame)}

    def count(self, marker_id: int) -> int:
        """Frames in ``marker_id``'s current window (0 when not tracked)."""
        history = self._history.get(int(marker_id))
        return 0 if history is None else len(history)

    def reset(self) -> None:
        self._history.clear()
        self._average.clear()

    def _jumped(self, average: np.ndarray, T: np.ndarray) -> bool:
        return (np.linalg.norm(T[:3, 3] - average[:3, 3]) > self.jump_position_m
                or _rotation_angle(average, T) > self.jump_angle_rad)


def _rotation_angle(Ta: np.ndarray, Tb: np.ndarray) -> float:
    cos_angle = (np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, cos_angle)))


@dataclass(frozen=True)
class MarkerTrack:
    """The latest pose of one configured marker: None when never seen; ``valid`` when seen
    within the estimator's ``max_age_ns``; ``age_ns`` since it was last seen."""

    id: int
    T_cam_marker: np.ndarray | None
    valid: bool
    age_ns: int | None


@dataclass(frozen=True)
class TargetState:
    """Tool and OOI in the camera frame and the tool→OOI offset.

    ``T_cam_ooi``: the OOI's pose — its one marker, or with several markers their mean pose
    (the thesis positions the tool in the middle of three markers, P-V).  ``T_tool_ooi`` maps
    OOI coordinates into the tool frame; ``offset_cam`` = p_ooi - p_tool in ``cam`` and
    ``offset_tool`` the same vector in the tool frame (``T_tool_ooi``'s translation).  Those
    are None until tool and every OOI marker have been seen; ``valid`` when all of them are
    valid now.
    """

    t_ns: int
    tool: MarkerTrack
    ooi: tuple[MarkerTrack, ...]
    T_cam_ooi: np.ndarray | None
    T_tool_ooi: np.ndarray | None
    offset_cam: np.ndarray | None
    offset_tool: np.ndarray | None
    distance_m: float | None
    valid: bool


def _pose_fields(T: np.ndarray | None) -> tuple[list[float] | None, list[float] | None]:
    if T is None:
        return None, None
    return [float(x) for x in T[:3, 3]], [float(x) for x in quat_from_matrix(T[:3, :3])]


class TargetEstimator:
    """Keeps the latest tool and OOI marker poses (camera frame) and derives the offset.

    ``update(t_ns, poses)`` takes one frame's poses (observations, or averaged
    ``{id: T_cam_marker}`` from :class:`MarkerPoseAverager`) stamped with the frame's
    acquisition time; ``state(t_ns)`` / ``to_message(t_ns)`` judge validity at ``t_ns``: a
    marker is valid while its last sighting is at most ``max_age_ns`` old.
    """

    def __init__(self, tool_id: int, ooi_ids: Sequence[int], *, max_age_ns: int = 200_000_000) -> None:
        ooi_ids = [int(i) for i in ooi_ids]
        if not ooi_ids:
            raise ValueError("ooi_ids must name at least one OOI marker id")
        if len(set(ooi_ids)) != len(ooi_ids):
            raise ValueError(f"ooi_ids must not repeat an id, got {ooi_ids}")
        if int(tool_id) in ooi_ids:
            raise ValueError(f"the tool marker id {tool_id} is also listed among the OOI ids {ooi_ids}")
        if int(max_age_ns) <= 0:
            raise ValueError(f"max_age_ns must be a positive number of nanoseconds, got {max_age_ns!r}")
        self.tool_id = int(tool_id)
        self.ooi_ids = tuple(ooi_ids)
        self.max_age_ns = int(max_age_ns)
        self._last: dict[int, tuple[int, np.ndarray]] = {}

    def update(self, t_ns: int, poses: Iterable[MarkerObservation] | Mapping[int, np.ndarray]) -> TargetState:
        t_ns = int(t_ns)
        for marker_id, T in _poses_by_id(poses, "TargetEstimator.update").items():
            if marker_id == self.tool_id or marker_id in self.ooi_ids:
                previous = self._last.get(marker_id)
                if previous is not None and t_ns < previous[0]:
                    raise ValueError(f"marker {marker_id}: frame time {t_ns} ns is older than its last sighting "
                                     f"at {previous[0]} ns")
                self._last[marker_id] = (t_ns, T)
        return self.state(t_ns)

    def state(self, t_ns: int) -> TargetState:
        t_ns = int(t_ns)
        tool = self._track(self.tool_id, t_ns)
        ooi = tuple(self._track(i, t_ns) for i in self.ooi_ids)
        T_cam_ooi = T_tool_ooi = offset_cam = offset_tool = distance = None
        if tool.T_cam_marker is not None and all(o.T_cam_marker is not None for o in ooi):
            T_cam_ooi = _mean_pose([o.T_cam_marker for o in ooi]) if len(ooi) > 1 else ooi[0].T_cam_marker.copy()
            T_tool_ooi = transform_inverse(tool.T_cam_marker) @ T_cam_ooi
            offset_cam = T_cam_ooi[:3, 3] - tool.T_cam_marker[:3, 3]
            offset_tool = T_tool_ooi[:3, 3].copy()
            distance = float(np.linalg.norm(offset_cam))
        valid = tool.valid and all(o.valid for o in ooi)
        return TargetState(t_ns, tool, ooi, T_cam_ooi, T_tool_ooi, offset_cam, offset_tool, distance, valid)

    def to_message(self, t_ns: int) -> dict:
        """The Zenoh ``target`` message (DESIGN.md): plain JSON types, positions in m in ``cam``,
        quaternions [w, x, y, z]; fields of a marker never seen are null."""
        s = self.state(t_ns)

        def marker(track: MarkerTrack) -> dict:
            position, quaternion = _pose_fields(track.T_cam_marker)
            return {"id": track.id, "position": position, "quaternion": quaternion, "valid": track.valid,
                    "age_ms": None if track.age_ns is None else track.age_ns / 1e6}

        position, quaternion = _pose_fields(s.T_cam_ooi)
        return {
            "t_ns": s.t_ns,
            "frame": "cam",
            "tool": marker(s.tool),
            "ooi": [marker(o) for o in s.ooi],
            "offset": {
                "position": None if s.offset_cam is None else [float(x) for x in s.offset_cam],
                "position_tool": None if s.offset_tool is None else [float(x) for x in s.offset_tool],
                "distance_m": s.distance_m,
                "ooi_position": position,
                "ooi_quaternion": quaternion,
            },
            "valid": s.valid,
        }

    def _track(self, marker_id: int, t_ns: int) -> MarkerTrack:
        last = self._last.get(marker_id)
        if last is None:
            return MarkerTrack(marker_id, None, False, None)
        seen_ns, T = last
        age = t_ns - seen_ns
        if age < 0:
            raise ValueError(f"state asked at {t_ns} ns, before marker {marker_id} was seen at {seen_ns} ns")
        return MarkerTrack(marker_id, T.copy(), age <= self.max_age_ns, age)
