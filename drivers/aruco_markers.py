"""ArUco marker poses of the tool and the objects of interest (OOI) in the camera frame.

Vision-aided positioning (thesis P-V, docs/methods.md §7) drives the tool to a visually detected
OOI: one ArUco marker sits on the tool tip, in the eye-in-hand camera's view, and one or more
on the OOI; the pose error between tool and OOI is measured directly in the camera frame
``cam`` (docs/architecture.md), so the kinematic model's errors do not enter it.  This module is that
measurement:

- :class:`MarkerDetector` — OpenCV's ``cv2.aruco.ArucoDetector`` for the corners, their
  pixel-convention bias removed (below) — or, with ``refinement="edge"``, refitted to the
  marker's outline by :func:`fit_marker_edges` (sub-millimetre at 2 m on the simulated
  camera, where OpenCV's best refinement is millimetres off: tests/bench/bench_markers.py)
  — then ``cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)`` (both solutions of the planar
  square), each refined by ``solvePnPRefineLM``; an observation is flagged ``ambiguous``
  when the two solutions reproject almost equally well (the classic planar flip:
  orientation uncertain, position nearly the same) and carries both.
- :class:`core.markers.MarkerPoseAverager` (pure, re-exported here) — a per-id sliding
  window over frames (positions: mean, rotations: Markley's quaternion average,
  ``scipy.spatial.transform.Rotation.mean``), restarted when an id is lost or its pose
  jumps; of an ambiguous observation it takes the pose consistent with the window.
- :class:`core.markers.TargetEstimator` (pure, re-exported here) — tool and OOI poses,
  ``T_tool_ooi``, the tool→OOI position error in the camera and in the tool frame,
  validity and age, and the Zenoh ``target`` message.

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
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from core.markers import MarkerPoseAverager, MarkerTrack, TargetEstimator, TargetState, _finite_matrix  # noqa: F401 (re-exported)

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


def fit_marker_edges(
    gray: np.ndarray, corners: np.ndarray, cells_per_side: int, *, iterations: int = 2, min_contrast: float = 10.0
) -> np.ndarray | None:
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
    patch = gray[lo[1] : hi[1], lo[0] : hi[0]].astype(np.float64)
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
        intensity = map_coordinates(patch, [Q[..., 1].ravel(), Q[..., 0].ravel()], order=1, mode="nearest")
        intensity = intensity.reshape(Q.shape[:2])
        lines = []
        for edge in np.split(np.arange(P.shape[0]), np.cumsum([t.size for t in along])[:-1]):
            profiles = intensity[edge]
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

    def __init__(
        self,
        K,
        dist=None,
        *,
        dictionary: str = "DICT_4X4_50",
        refinement: str = "apriltag",
        marker_sizes: Mapping[int, float] | None = None,
        default_size_m: float | None = 0.1,
        corner_bias: CornerBias | None = None,
        refine_lm: bool = True,
        ambiguity_margin_px: float = 0.3,
        apriltag_min_contrast: int = 30,
    ) -> None:
        self.K = _finite_matrix(K, "K (camera matrix)", (3, 3))
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or np.any(self.K[2] != (0.0, 0.0, 1.0)):
            raise ValueError(
                f"K must be a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                f"got {self.K.tolist()}"
            )
        if dist is None:
            self.dist = np.zeros(5)
        else:
            d = np.asarray(dist, dtype=float).reshape(-1)
            if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
                raise ValueError(
                    f"dist must hold 4, 5, 8, 12 or 14 finite coefficients in OpenCV's order "
                    f"(k1 k2 p1 p2 [k3 ...]), got {d.tolist()}"
                )
            self.dist = d
        if (
            not isinstance(dictionary, str)
            or not dictionary.startswith("DICT_")
            or not isinstance(getattr(cv2.aruco, dictionary, None), int)
        ):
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
            raise ValueError(
                f"apriltag_min_contrast must be a grey-level difference 0..255, got {apriltag_min_contrast!r}"
            )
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
        n, rvecs, tvecs, _errors = cv2.solvePnPGeneric(
            object_points, image_points, self.K, self.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if n == 0:
            return None
        # Ambiguity is judged on IPPE's own two solutions: LM started from the worse one can
        # slide into the better one and would hide the flip.
        solutions = sorted(
            (
                (
                    self._rms_error(object_points, corners, r, t),
                    np.asarray(r, dtype=float).reshape(3, 1),
                    np.asarray(t, dtype=float).reshape(3, 1),
                )
                for r, t in zip(rvecs, tvecs)
            ),
            key=lambda s: s[0],
        )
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
                rvec_alt, tvec_alt = cv2.solvePnPRefineLM(
                    object_points, image_points, self.K, self.dist, rvec_alt, tvec_alt
                )
            T_alternative = _transform_from_rt(rvec_alt, tvec_alt)
        return MarkerObservation(
            id=int(marker_id),
            corners=corners,
            T_cam_marker=_transform_from_rt(rvec, tvec),
            reprojection_error_px=float(best_error),
            ambiguous=bool(ambiguous),
            size_m=float(size_m),
            alternative_error_px=float(alternative_error),
            T_cam_marker_alternative=T_alternative,
        )

    def _rms_error(self, object_points, corners, rvec, tvec) -> float:
        projected, _ = cv2.projectPoints(object_points, rvec, tvec, self.K, self.dist)
        return float(np.sqrt(np.mean(np.sum((projected.reshape(4, 2) - corners) ** 2, axis=1))))

    @staticmethod
    def _check_image(gray) -> None:
        if not isinstance(gray, np.ndarray):
            raise ValueError(f"image must be a numpy array, got {type(gray).__name__}")
        if gray.ndim != 2:
            raise ValueError(
                f"image must be grey (H, W), got shape {gray.shape}; convert colour images with "
                f"cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)"
            )
        if gray.dtype != np.uint8:
            raise ValueError(f"image must be uint8 grey levels, got dtype {gray.dtype}")
        if gray.shape[0] < 8 or gray.shape[1] < 8:
            raise ValueError(f"image of {gray.shape[1]}x{gray.shape[0]} pixels is too small to hold a marker")
