"""Stereo keyframe visual odometry with OpenCV and SciPy only (permissive licence; the default backend).

The thesis's eye-in-hand source is ORB-SLAM2 Stereo on a boom-tip ZED (P-I, P-II, P-IV;
availability per docs/methods.md §2); ORB-SLAM is GPL, so this backend gives the gateway the
same kind of estimate with OpenCV (Apache-2.0) and SciPy alone, fast enough for one core.
Per frame:

* gain normalisation: each image is mapped affinely to a fixed mean and spread, so exposure
  steps and a left/right gain mismatch leave KLT's brightness constancy intact (0.1 ms a
  frame, where CLAHE took 3 ms on a KITTI frame);
* motion prior: the pose is predicted by constant velocity, or by the kinematic TCP delta
  when the gateway gives one (:meth:`OpenCvStereoVO.set_motion_prior`); the map points are
  projected with it and those projections seed pyramidal KLT from the previous left image,
  so a fast motion (0.5 m at 2.5 m, the boom slewing) starts KLT near its answer.  When too
  few points survive, KLT is retried from the previous positions with two more pyramid
  levels, then the frame is matched by ORB descriptors against the last keyframes;
* pose: ``cv2.solvePnPRansac`` (AP3P samples) on the prediction-seeded tracks, LM on its
  inliers, then a motion-only refinement on the stereo reprojection (left u, v and right u,
  Huber loss by reweighting, analytic Jacobian) by ``scipy.optimize.least_squares``: the
  right-image term constrains depth, which the left-only PnP cannot;
* circular consistency: a point counts only if previous left -> current left (KLT),
  current left -> current right (KLT seeded by the map point's predicted disparity) and the
  map point's reprojection in both images under the refined pose agree; new stereo points
  pass a left -> right -> left check;
* keyframes when the tracked points thin out, or the camera moved a fraction of the scene
  depth or turned: new points are detected where the image has none (a grid over the
  image, each cell keeping its own strongest min-eigenvalue corners relative to the cell's
  best -- contrast-adaptive, and spread), matched into the right image on the same row and
  triangulated; ORB descriptors of the keyframe's points are stored for recovery;
* local window bundle adjustment at every second keyframe: the last ``window_keyframes``
  keyframe poses (the oldest fixed) and up to ``window_points`` points they share, on their
  stereo reprojections, by ``least_squares`` with a sparse analytic Jacobian
  (``tr_solver="lsmr"``);
* recovery: when tracking fails, the frame's ORB descriptors are matched against the last
  keyframes at once; while lost, against the stored keyframes closest to the last good pose;
  after ``reanchor_after_frames`` lost frames tracking restarts anchored on the last good
  pose and :attr:`sessions` counts a new session (the motion during the loss is not
  observed: the gateway anchors the session from the encoders, ``hdlr-gateway vo`` writes it
  as its own segment).

``static_mask`` marks image regions rigid with the camera (the tool or boom in view of an
eye-in-hand camera): no features are taken there.  ``T_vo_cam`` is the left (rectified)
camera in ``vo``, the identity at the first keyframe.  Names: ``T_a_b`` maps frame b into a.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from core.se3 import se3_exp, se3_log
from drivers.stereo_types import TrackingState, VoBackend, VoBackendConfig, VoResult, VoSetup

__all__ = ["OpenCvStereoVO", "static_masks"]

_NORM_MEAN, _NORM_STD = 128.0, 48.0


@dataclass
class _Keyframe:
    T_vo_cam: np.ndarray
    ids: np.ndarray  # (n,) landmark ids observed here
    px: np.ndarray  # (n, 2) their left-image positions
    u_right: np.ndarray  # (n,) their right-image columns, NaN: no stereo match
    described: np.ndarray  # (m,) landmark ids that have descriptors
    descriptors: np.ndarray  # (m, 32) ORB


def static_masks(static_mask, width: int, height: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``(left, right)`` boolean masks of the image regions rigid with the camera (tool, boom).

    ``static_mask`` is one (H, W) array for both images or a pair; nonzero marks pixels to
    ignore.  Such regions do not move with the scene, so features there vote for "no motion".
    """
    if static_mask is None:
        return None
    pair = static_mask if isinstance(static_mask, (tuple, list)) else (static_mask, static_mask)
    if len(pair) != 2:
        raise ValueError(f"static_mask must be one (H, W) array or a (left, right) pair, got {len(pair)} items")
    out = []
    for side, m in zip(("left", "right"), pair):
        a = np.asarray(m)
        if a.shape != (height, width) or not (a.dtype == bool or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(
                f"static_mask ({side}) must be a boolean or integer ({height}, {width}) array, "
                f"got shape {a.shape} dtype {a.dtype}"
            )
        out.append(a != 0)
    return out[0], out[1]


def _pose_to_rt(T_cam_vo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(T_cam_vo[:3, :3])[0], T_cam_vo[:3, 3].reshape(3, 1).copy()


def _rt_to_pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return T


def _invert(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack((np.stack((z, -w, y), -1), np.stack((w, z, -x), -1), np.stack((-y, x, z), -1)), -2)


def _rotations(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula on (k, 3) rotation vectors (core.se3.so3_exp checks its input, which
    costs more than the rotation here, inside the solvers' loops)."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = _skew(w)
    small = theta < 1e-9
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(t) / t)
    b = np.where(small, 0.5, (1 - np.cos(t)) / t**2)
    return np.eye(3) + a * W + b * (W @ W)


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian of (k, 3) rotation vectors: ``exp(w + d) ≈ exp(J_l(w) d) exp(w)``."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = _skew(w)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0, (t - np.sin(t)) / t**3)
    return np.eye(3) + a * W + b * (W @ W)


class OpenCvVoConfig(VoBackendConfig):
    """``backend: {type: opencv, ...}``: the project's own VO (permissive licence)."""

    features: int = Field(default=500, ge=100, le=10000)  # points kept tracked (spread over a grid)
    window_keyframes: int = Field(default=4, ge=2, le=20)  # keyframes in the local bundle adjustment


class OpenCvStereoVO(VoBackend):
    """:class:`~drivers.stereo_types.VoBackend` on rectified grey stereo pairs.

    ``K`` is the rectified left matrix, ``baseline_m`` the rectified baseline.  The
    quality of a result is the number of inliers.
    """

    Config = OpenCvVoConfig

    @classmethod
    def from_config(cls, config: OpenCvVoConfig, setup: VoSetup) -> OpenCvStereoVO:
        return cls(
            setup.K,
            setup.baseline_m,
            setup.width,
            setup.height,
            n_features=config.features,
            window_keyframes=config.window_keyframes,
            static_mask=setup.static_mask,
        )

    def __init__(
        self,
        K,
        baseline_m: float,
        width: int,
        height: int,
        *,
        n_features: int = 500,
        min_distance_px: int = 8,
        max_depth_baselines: float = 40.0,
        min_inliers: int = 25,
        keyframe_inlier_ratio: float = 0.6,
        keyframe_motion_ratio: float = 0.1,
        keyframe_rotation_deg: float = 5.0,
        ransac_reprojection_px: float = 3.0,
        klt_window_px: int = 15,
        klt_levels: int = 3,
        recently_lost_frames: int = 10,
        reanchor_after_frames: int = 30,
        max_keyframes: int = 200,
        relocalisation_candidates: int = 6,
        window_keyframes: int = 4,
        window_points: int = 300,
        adjust_every_keyframes: int = 2,
        static_mask=None,
    ) -> None:
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or K[0, 1] or K[1, 0] or K[2, 0] or K[2, 1]:
            raise ValueError(
                f"K must be a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}"
            )
        if not np.isfinite(baseline_m) or baseline_m <= 0:
            raise ValueError(f"baseline_m must be a positive finite number of metres, got {baseline_m}")
        if int(width) != width or int(height) != height or width < 32 or height < 32:
            raise ValueError(f"image size must be integers of at least 32x32 pixels, got {width}x{height}")
        if n_features < 2 * min_inliers or min_inliers < 6:
            raise ValueError(
                f"need min_inliers >= 6 and n_features >= 2 min_inliers, got n_features={n_features}, "
                f"min_inliers={min_inliers}"
            )
        for name, value in (
            ("keyframe_inlier_ratio", keyframe_inlier_ratio),
            ("keyframe_motion_ratio", keyframe_motion_ratio),
        ):
            if not 0 < value < 1:
                raise ValueError(f"{name} must be within (0, 1), got {value}")
        if (
            ransac_reprojection_px <= 0
            or klt_window_px < 5
            or klt_levels < 0
            or max_depth_baselines <= 0
            or keyframe_rotation_deg <= 0
        ):
            raise ValueError(
                "ransac_reprojection_px, max_depth_baselines and keyframe_rotation_deg must be positive, "
                "klt_window_px >= 5, klt_levels >= 0"
            )
        if (
            recently_lost_frames < 1
            or reanchor_after_frames < recently_lost_frames
            or max_keyframes < 1
            or relocalisation_candidates < 1
            or window_keyframes < 2
            or adjust_every_keyframes < 1
        ):
            raise ValueError(
                "need recently_lost_frames >= 1, reanchor_after_frames >= recently_lost_frames, "
                "max_keyframes >= 1, relocalisation_candidates >= 1, window_keyframes >= 2 and "
                "adjust_every_keyframes >= 1"
            )
        self._static = static_masks(static_mask, int(width), int(height))
        self.K = K
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.baseline_m, self.width, self.height = float(baseline_m), int(width), int(height)
        self.n_features, self.min_distance_px = int(n_features), int(min_distance_px)
        self.min_disparity_px = K[0, 0] / max_depth_baselines
        self.min_inliers = int(min_inliers)
        self.keyframe_inlier_ratio, self.keyframe_motion_ratio = keyframe_inlier_ratio, keyframe_motion_ratio
        self.keyframe_rotation_rad = np.radians(keyframe_rotation_deg)
        self.ransac_reprojection_px = float(ransac_reprojection_px)
        self.recently_lost_frames, self.reanchor_after_frames = recently_lost_frames, reanchor_after_frames
        self.max_keyframes, self.relocalisation_candidates = max_keyframes, relocalisation_candidates
        self.window_keyframes, self.window_points = int(window_keyframes), int(window_points)
        # a window adjustment costs as much as the rest of a keyframe: on every other one
        self.adjust_every_keyframes = int(adjust_every_keyframes)
        self._klt_window = (int(klt_window_px), int(klt_window_px))
        self._klt_levels = int(klt_levels)
        self._klt_criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03)
        # The detection grid: about four points per cell when the map is full.
        cell = max(16, int(np.sqrt(self.width * self.height * 4.0 / self.n_features)))
        self._grid = (max(1, round(self.width / cell)), max(1, round(self.height / cell)))
        self._cell_quota = int(np.ceil(self.n_features / (self._grid[0] * self._grid[1])))
        # (OpenCV's stubs omit the ORB factory)
        self._orb = cv2.ORB_create(  # type: ignore[attr-defined]
            nfeatures=self.n_features, edgeThreshold=19, patchSize=19, fastThreshold=10
        )
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.reset()

    # -- state -------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget map, keyframes and the ``vo`` frame: the next tracked frame is the identity."""
        self.state = TrackingState.NOT_INITIALIZED
        self.keyframes: list[_Keyframe] = []
        self._xyz = np.empty((0, 3))  # landmark positions in vo, indexed by id
        self._ids = np.empty(0, np.int64)  # the tracked landmarks ...
        self._points_px = np.empty((0, 2), np.float32)  # ... and where they are in the last left image
        self._u_right = np.empty(0)  # their right-image column in the last frame (NaN: none)
        self._prev_left = None
        self._T_vo_cam: np.ndarray | None = None
        self._velocity = np.eye(4)  # T_prev_cur of the last two tracked frames ...
        self._velocity_dt = 0.0  # ... and the time between them [s]
        self._t_s = 0.0  # stamp of the last tracked frame
        self._motion_prior: np.ndarray | None = None
        self._T_vo_keyframe = np.eye(4)
        self._keyframe_points = 0
        self._scene_depth = 1.0
        self._lost_frames = 0
        self._last_good = np.eye(4)
        self._disparity_guess = 0.0
        self.n_relocalisations = 0
        self.n_reanchors = 0
        self.sessions = 1  # tracking sessions so far: a re-anchor after a long loss starts a new one
        self.n_keyframes = 0
        self.n_window_adjustments = 0
        self.n_prior_misses = 0  # frames where the predicted motion did not hold (tracked again without it)

    @property
    def _points_vo(self) -> np.ndarray:
        return self._xyz[self._ids]

    def set_motion_prior(self, T_prev_cur: np.ndarray) -> None:
        """The camera's motion since the previous frame as another sensor sees it (the
        kinematic TCP delta from the encoders), in the rectified left camera frame; used in
        place of constant velocity to predict the next frame, once."""
        T = np.asarray(T_prev_cur, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_prev_cur must be a finite 4x4 transform, got shape {T.shape}")
        self._motion_prior = T.copy()

    def close(self) -> None:
        """Release the stored keyframes (nothing else is held: no threads, no files)."""
        self.keyframes = []

    # -- image helpers -----------------------------------------------------------------------

    def _check_image(self, name: str, image) -> np.ndarray:
        a = np.asarray(image)
        if a.dtype != np.uint8 or a.shape != (self.height, self.width):
            raise ValueError(
                f"{name} must be a rectified grey uint8 image of shape ({self.height}, {self.width}), "
                f"got shape {a.shape} dtype {a.dtype}"
            )
        return a

    @staticmethod
    def _normalise(image: np.ndarray) -> np.ndarray:
        mean, std = cv2.meanStdDev(image)
        alpha = _NORM_STD / max(float(std[0, 0]), 1.0)
        return cv2.convertScaleAbs(image, alpha=alpha, beta=_NORM_MEAN - alpha * float(mean[0, 0]))

    def _in_mask(self, mask: np.ndarray, px: np.ndarray) -> np.ndarray:
        x = np.clip(np.rint(px[:, 0]).astype(int), 0, self.width - 1)
        y = np.clip(np.rint(px[:, 1]).astype(int), 0, self.height - 1)
        return mask[y, x]

    def _inside(self, px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        return (
            (px[:, 0] >= margin)
            & (px[:, 1] >= margin)
            & (px[:, 0] <= self.width - 1 - margin)
            & (px[:, 1] <= self.height - 1 - margin)
        )

    def _klt(self, a, b, px, guess, levels: int, window=None):
        out, st, _ = cv2.calcOpticalFlowPyrLK(
            a,
            b,
            np.ascontiguousarray(px, np.float32),
            np.ascontiguousarray(guess, np.float32),
            winSize=window or self._klt_window,
            maxLevel=levels,
            criteria=self._klt_criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        return out, st[:, 0] == 1

    def _project(self, T_cam_vo: np.ndarray, points_vo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = points_vo @ T_cam_vo[:3, :3].T + T_cam_vo[:3, 3]
        z = np.maximum(q[:, 2], 1e-6)
        return np.column_stack((self.fx * q[:, 0] / z + self.cx, self.fy * q[:, 1] / z + self.cy)), q[:, 2]

    # -- detection and stereo ----------------------------------------------------------------

    def _cells(self, px: np.ndarray) -> np.ndarray:
        cx = np.clip((px[:, 0] * self._grid[0] / self.width).astype(int), 0, self._grid[0] - 1)
        cy = np.clip((px[:, 1] * self._grid[1] / self.height).astype(int), 0, self._grid[1] - 1)
        return cy * self._grid[0] + cx

    def _detect(self, image: np.ndarray, occupied_px: np.ndarray) -> np.ndarray:
        """New corners where the image has too few: per grid cell its strongest min-eigenvalue
        maxima relative to the cell's best (so a dim or low-contrast part of the image keeps its
        share), away from ``occupied_px``; at half resolution, snapped to full by cornerSubPix."""
        n_cells = self._grid[0] * self._grid[1]
        quota = np.full(n_cells, self._cell_quota) - np.bincount(self._cells(occupied_px), minlength=n_cells)
        if quota.clip(0).sum() < self._cell_quota:
            return np.empty((0, 2), np.float32)
        small = cv2.pyrDown(image)
        eig = cv2.cornerMinEigenVal(small, 3, ksize=3)
        mask = np.full(small.shape, 255, np.uint8)
        if self._static is not None:
            mask[
                cv2.resize(self._static[0].astype(np.uint8), small.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            ] = 0
        r = max(1, self.min_distance_px // 2)
        for x, y in (occupied_px * 0.5).astype(int):
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
        mask[:4], mask[-4:], mask[:, :4], mask[:, -4:] = 0, 0, 0, 0  # KLT and ORB need a border
        peak = (eig >= cv2.dilate(eig, np.ones((2 * r + 1, 2 * r + 1), np.uint8))) & (mask > 0)
        peak &= eig > max(1e-7, 1e-3 * float(eig.max()))  # flat or black: nothing to track
        ys, xs = np.nonzero(peak)
        if len(xs) == 0:
            return np.empty((0, 2), np.float32)
        px = np.column_stack((xs, ys)).astype(np.float32) * 2.0 + 0.5
        score = eig[ys, xs]
        cell = self._cells(px)
        best = np.zeros(n_cells)
        np.maximum.at(best, cell, score)
        keep = score >= 0.05 * best[cell]  # relative to the cell's own contrast
        px, score, cell = px[keep], score[keep], cell[keep]
        order = np.lexsort((-score, cell))
        px, cell = px[order], cell[order]
        first = np.searchsorted(cell, np.arange(n_cells))
        rank = np.arange(len(cell)) - first[cell]
        px = px[rank < quota[cell]]
        if len(px):
            px = cv2.cornerSubPix(
                image,
                px.reshape(-1, 1, 2),
                (3, 3),
                (-1, -1),
                (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.05),
            ).reshape(-1, 2)
        return px[self._inside(px, 8.0)]

    def _match_right(self, left, right, px: np.ndarray, disparity_guess: np.ndarray, check_back: bool):
        """Right-image columns of ``px`` on the same row (NaN where no match): KLT from the guess,
        rows within 1 px, positive disparity, and with ``check_back`` a right -> left return within 0.5 px."""
        u = np.full(len(px), np.nan)
        if len(px) == 0:
            return u
        guess = px.copy()
        guess[:, 0] -= disparity_guess.astype(np.float32)
        levels = min(2, self._klt_levels) if check_back else 1
        pr, ok = self._klt(left, right, px, guess, levels)
        disparity = px[:, 0] - pr[:, 0]
        ok &= (np.abs(pr[:, 1] - px[:, 1]) < 1.0) & (disparity > self.min_disparity_px) & self._inside(pr)
        if check_back and ok.any():
            back, ok2 = self._klt(right, left, pr, px, levels)
            ok &= ok2 & (np.linalg.norm(back - px, axis=1) < 0.5)
        if self._static is not None:
            ok &= ~self._in_mask(self._static[1], pr)
        u[ok] = pr[ok, 0]
        return u

    def _triangulate(self, px: np.ndarray, u_right: np.ndarray) -> np.ndarray:
        z = self.fx * self.baseline_m / (px[:, 0] - u_right)
        return np.column_stack(((px[:, 0] - self.cx) * z / self.fx, (px[:, 1] - self.cy) * z / self.fy, z))

    # -- optimisation ------------------------------------------------------------------------

    def _stereo_residuals_and_jacobian(self, q: np.ndarray, uv: np.ndarray, ur: np.ndarray):
        """Residuals (3 per point: left u, v, right u; 0 where no right match) and d residual / d q."""
        fx, fy, b = self.fx, self.fy, self.baseline_m
        z = np.maximum(q[:, 2], 1e-6)
        has_r = np.isfinite(ur)
        u = fx * q[:, 0] / z + self.cx
        v = fy * q[:, 1] / z + self.cy
        u_r = u - fx * b / z
        res = np.column_stack((u - uv[:, 0], v - uv[:, 1], np.where(has_r, u_r - np.nan_to_num(ur), 0.0)))
        A = np.zeros((len(q), 3, 3))
        A[:, 0, 0] = fx / z
        A[:, 0, 2] = -fx * q[:, 0] / z**2
        A[:, 1, 1] = fy / z
        A[:, 1, 2] = -fy * q[:, 1] / z**2
        A[:, 2, 0] = np.where(has_r, fx / z, 0.0)
        A[:, 2, 2] = np.where(has_r, -fx * (q[:, 0] - b) / z**2, 0.0)
        return res, A

    def _refine_motion(self, T_cam_vo: np.ndarray, P: np.ndarray, uv: np.ndarray, ur: np.ndarray) -> np.ndarray:
        """Motion-only refinement on left + right reprojections (Huber): T = exp(x) T_cam_vo."""
        q0 = P @ T_cam_vo[:3, :3].T + T_cam_vo[:3, 3]

        def pose(x):
            return cv2.Rodrigues(x[:3])[0], x[3:]

        def fun(x):
            R, t = pose(x)
            return self._stereo_residuals_and_jacobian(q0 @ R.T + t, uv, ur)[0].ravel()

        def jac(x):
            R, t = pose(x)
            q = q0 @ R.T + t
            _res, A = self._stereo_residuals_and_jacobian(q, uv, ur)
            dq = np.zeros((len(q), 3, 6))
            dq[:, :, :3] = -_skew(q - t) @ _left_jacobian(x[:3][None])[0]
            dq[:, :, 3:] = np.eye(3)
            return (A @ dq).reshape(-1, 6)

        # Huber by reweighting (weights from the residuals at the start, then once more): MINPACK's
        # Levenberg-Marquardt has a fraction of the trust-region solver's overhead on 6 unknowns.
        x = np.zeros(6)
        for _ in range(2):
            r = np.abs(fun(x))
            w = np.sqrt(np.where(r > 1.0, 1.0 / np.maximum(r, 1e-12), 1.0))  # Huber, 1 px
            sol = least_squares(
                lambda x, w=w: w * fun(x), x, jac=lambda x, w=w: w[:, None] * jac(x), method="lm", max_nfev=8
            )
            if not np.all(np.isfinite(sol.x)):
                return T_cam_vo
            x = sol.x
        R, t = pose(x)
        T = np.eye(4)
        T[:3, :3] = R @ T_cam_vo[:3, :3]
        T[:3, 3] = R @ T_cam_vo[:3, 3] + t
        return T

    def _adjust_window(self) -> None:
        """Bundle adjustment of the last ``window_keyframes`` keyframes (the oldest fixed) and
        the landmarks seen by at least two of them, on their stereo reprojections."""
        kfs = self.keyframes[-self.window_keyframes :]
        if len(kfs) < 2:
            return
        k_of = np.concatenate([np.full(len(kf.ids), k) for k, kf in enumerate(kfs)])
        ids = np.concatenate([kf.ids for kf in kfs])
        uv = np.concatenate([kf.px for kf in kfs]).astype(float)
        ur = np.concatenate([kf.u_right for kf in kfs])
        landmarks, j_of, seen = np.unique(ids, return_inverse=True, return_counts=True)
        shared = seen[j_of] >= 2
        if shared.sum() < 3 * self.min_inliers:
            return
        k_of, uv, ur = k_of[shared], uv[shared], ur[shared]
        landmarks, j_of, seen = np.unique(ids[shared], return_inverse=True, return_counts=True)
        if len(landmarks) > self.window_points:
            # the best-observed landmarks (ties: the newest); the rest keep their positions
            chosen = np.zeros(len(landmarks), bool)
            chosen[np.lexsort((-landmarks, -seen))[: self.window_points]] = True
            keep = chosen[j_of]
            k_of, uv, ur = k_of[keep], uv[keep], ur[keep]
            landmarks, j_of = np.unique(ids[shared][keep], return_inverse=True)
        n_free, n_pts = len(kfs) - 1, len(landmarks)
        T0 = np.array([_invert(kf.T_vo_cam) for kf in kfs])  # T_cam_vo of each keyframe
        P0 = self._xyz[landmarks]
        n_obs = len(k_of)
        free = k_of > 0

        def unpack(x):
            w = np.vstack((np.zeros(3), x[: 6 * n_free].reshape(n_free, 6)[:, :3]))
            t = np.vstack((np.zeros(3), x[: 6 * n_free].reshape(n_free, 6)[:, 3:]))
            return w, t, x[6 * n_free :].reshape(n_pts, 3)

        def camera_points(x):
            w, t, P = unpack(x)
            dR = _rotations(w)
            R = dR @ T0[:, :3, :3]  # exp(w_k) R0_k
            tt = np.einsum("kij,kj->ki", dR, T0[:, :3, 3]) + t
            return R, tt, w, t, np.einsum("nij,nj->ni", R[k_of], P[j_of]) + tt[k_of]

        def fun(x):
            return self._stereo_residuals_and_jacobian(camera_points(x)[4], uv, ur)[0].ravel()

        rows = np.repeat(np.arange(3 * n_obs).reshape(n_obs, 3), 6, axis=1)[free]  # residual rows per pose entry
        obs_rows = np.arange(3 * n_obs).reshape(n_obs, 3)

        def jac(x):
            R, _tt, w, t, q = camera_points(x)
            _res, A = self._stereo_residuals_and_jacobian(q, uv, ur)
            dq = np.zeros((n_obs, 3, 6))
            dq[:, :, :3] = -_skew(q - t[k_of]) @ _left_jacobian(w)[k_of]
            dq[:, :, 3:] = np.eye(3)
            J_pose = (A @ dq)[free]  # (m, 3, 6)
            J_point = A @ R[k_of]  # (n_obs, 3, 3)
            pose_cols = 6 * (k_of[free] - 1)[:, None, None] + np.arange(6)[None, None, :]
            point_cols = 6 * n_free + 3 * j_of[:, None, None] + np.arange(3)[None, None, :]
            r = np.concatenate((rows.ravel(), np.repeat(obs_rows, 3, axis=1).ravel()))
            c = np.concatenate(
                (np.broadcast_to(pose_cols, J_pose.shape).ravel(), np.broadcast_to(point_cols, J_point.shape).ravel())
            )
            return coo_matrix(
                (np.concatenate((J_pose.ravel(), J_point.ravel())), (r, c)), shape=(3 * n_obs, 6 * n_free + 3 * n_pts)
            ).tocsr()

        x0 = np.concatenate((np.zeros(6 * n_free), P0.ravel()))
        sol = least_squares(
            fun, x0, jac=jac, loss="huber", f_scale=1.0, max_nfev=5, method="trf", tr_solver="lsmr", x_scale="jac"
        )
        if not np.all(np.isfinite(sol.x)):
            return
        R, tt, _w, _t, _q = camera_points(sol.x)
        for k in range(1, len(kfs)):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R[k], tt[k]
            kfs[k].T_vo_cam = _invert(T)
        self._xyz[landmarks] = unpack(sol.x)[2]
        self.n_window_adjustments += 1

    # -- PnP and recovery --------------------------------------------------------------------

    def _pnp(self, points_vo: np.ndarray, px: np.ndarray, T_cam_vo_guess: np.ndarray | None):
        """RANSAC + LM; returns (T_cam_vo, inlier index) or None."""
        if len(px) < self.min_inliers:
            return None
        obj = np.ascontiguousarray(points_vo, dtype=np.float64)
        img = np.ascontiguousarray(px, dtype=np.float64)
        if T_cam_vo_guess is not None:
            # The tracks were seeded by the prediction, so few are outliers: the minimal AP3P
            # solver's adaptive RANSAC ends after a handful of samples (an LM per sample, as
            # SOLVEPNP_ITERATIVE from the guess does, costs ten times as much).
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj,
                img,
                self.K,
                None,
                iterationsCount=100,
                reprojectionError=self.ransac_reprojection_px,
                confidence=0.99,
                flags=cv2.SOLVEPNP_AP3P,
            )
        else:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj,
                img,
                self.K,
                None,
                iterationsCount=300,
                reprojectionError=self.ransac_reprojection_px,
                confidence=0.999,
                flags=cv2.SOLVEPNP_SQPNP,
            )
        if not ok or inliers is None or len(inliers) < self.min_inliers:
            return None
        idx = np.asarray(inliers, dtype=np.intp).ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], self.K, None, rvec, tvec)
        T = _rt_to_pose(rvec, tvec)
        if not np.all(np.isfinite(T)):
            return None
        # Re-score all correspondences with the refined pose: RANSAC's inlier set is from its best sample.
        proj, z = self._project(T, obj)
        err = np.linalg.norm(proj - img, axis=1)
        inliers = np.nonzero((err < self.ransac_reprojection_px) & (z > 0))[0]
        if len(inliers) < self.min_inliers:
            return None
        return T, inliers

    def _describe(self, image: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """ORB descriptors at ``px``: (index into px of those described, descriptors)."""
        keypoints = [cv2.KeyPoint(float(x), float(y), 19.0, -1, 0, 0, i) for i, (x, y) in enumerate(px)]
        keypoints, descriptors = self._orb.compute(image, keypoints)
        if descriptors is None:
            return np.empty(0, np.int64), None
        return np.array([kp.class_id for kp in keypoints], np.int64), descriptors

    def _relocalise(self, left: np.ndarray, candidates: list[_Keyframe]):
        """Match the frame's ORB descriptors against ``candidates``; (T_cam_vo, landmark ids, px) or None."""
        if not candidates:
            return None
        px_all = self._detect(left, np.empty((0, 2), np.float32))
        if len(px_all) < self.min_inliers:
            return None
        index, descriptors = self._describe(left, px_all)
        if descriptors is None or len(index) < self.min_inliers:
            return None
        px_all = px_all[index]
        for kf in candidates:
            pairs = self._matcher.knnMatch(descriptors, kf.descriptors, k=2)
            good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance and p[0].distance < 64]
            if len(good) < self.min_inliers:
                continue
            q = np.array([m.queryIdx for m in good])
            ids = kf.described[np.array([m.trainIdx for m in good])]
            found = self._pnp(self._xyz[ids], px_all[q], None)
            if found is not None and len(found[1]) >= max(self.min_inliers, 30):
                T_cam_vo, inl = found
                return T_cam_vo, ids[inl], px_all[q][inl]
        return None

    def _nearest_keyframes(self, T_vo_cam: np.ndarray, n: int) -> list[_Keyframe]:
        distance = [np.linalg.norm(kf.T_vo_cam[:3, 3] - T_vo_cam[:3, 3]) for kf in self.keyframes]
        return [self.keyframes[int(i)] for i in np.argsort(distance)[:n]]

    # -- VoBackend -----------------------------------------------------------------------------

    def track(self, left, right, t_s: float) -> VoResult:
        left = self._check_image("left", left)
        right = self._check_image("right", right)
        if not np.isfinite(t_s):
            raise ValueError(f"t_s must be a finite time in seconds, got {t_s}")
        left = self._normalise(left)
        prior, self._motion_prior = self._motion_prior, None
        if self.state in (TrackingState.NOT_INITIALIZED, TrackingState.RECENTLY_LOST, TrackingState.LOST):
            result = (
                self._initialise(left, right, np.eye(4), "initialised")
                if self.state == TrackingState.NOT_INITIALIZED
                else self._recover(left, right)
            )
            if result.state == TrackingState.OK:
                self._t_s, self._velocity_dt = t_s, 0.0
            return result
        if prior is None:
            prior = self._velocity
            dt = t_s - self._t_s
            if self._velocity_dt > 0 and dt > 0 and abs(dt / self._velocity_dt - 1) > 0.2:
                # frames dropped or late: constant velocity in time, not per frame
                prior = se3_exp(se3_log(self._velocity) * min(dt / self._velocity_dt, 4.0))
        assert self._T_vo_cam is not None and self._prev_left is not None  # a session runs (checked above)
        T_cam_vo_pred = _invert(self._T_vo_cam @ prior)
        tracked = self._track_points(self._prev_left, left, T_cam_vo_pred)
        _px, z = self._project(T_cam_vo_pred, self._xyz[self._ids])
        expected = int(np.sum((z > 0) & self._inside(_px)))  # the points the prediction keeps in view
        if tracked is None or len(tracked[1]) < 0.5 * expected:
            # the motion prior may be wrong (a sudden stop or start): no prediction, a deeper pyramid
            self.n_prior_misses += 1
            retried = self._track_points(self._prev_left, left, None)
            if retried is not None and (tracked is None or len(retried[1]) > len(tracked[1])):
                tracked = retried
        self._prev_left = left
        if tracked is None:
            found = self._relocalise(left, self.keyframes[-self.relocalisation_candidates :][::-1])
            if found is None:
                return self._start_loss("tracking failed (too few PnP inliers), no match on the last keyframes")
            return self._resume(left, right, found, "recovered on a recent keyframe")
        T_cam_vo, idx, px = tracked
        ids = self._ids[idx]
        right = self._normalise(right)
        P = self._xyz[ids]
        q = P @ T_cam_vo[:3, :3].T + T_cam_vo[:3, 3]
        # circular: the right match must land where the map point's disparity predicts it
        ur = self._match_right(left, right, px, self.fx * self.baseline_m / np.maximum(q[:, 2], 1e-6), False)
        T_cam_vo = self._refine_motion(T_cam_vo, P, px, ur)
        proj, z = self._project(T_cam_vo, P)
        err = np.linalg.norm(proj - px, axis=1)
        ur_pred = proj[:, 0] - self.fx * self.baseline_m / np.maximum(z, 1e-6)
        ur[np.abs(ur - ur_pred) > self.ransac_reprojection_px] = np.nan
        good = (err < self.ransac_reprojection_px) & (z > 0)
        if good.sum() < self.min_inliers:
            return self._start_loss(f"tracking failed ({int(good.sum())} points consistent after refinement)")
        self._ids, self._points_px, self._u_right = ids[good], px[good].astype(np.float32), ur[good]
        T_vo_cam = _invert(T_cam_vo)
        detail = f"{int(good.sum())} inliers"
        delta = _invert(self._T_vo_keyframe) @ T_vo_cam
        turned = np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1))
        if (
            good.sum() < self.keyframe_inlier_ratio * self._keyframe_points
            or np.linalg.norm(delta[:3, 3]) > self.keyframe_motion_ratio * self._scene_depth
            or turned > self.keyframe_rotation_rad
        ):
            T_vo_cam, added = self._add_keyframe(left, right, T_vo_cam, adjust=True)
            detail += f", keyframe {self.n_keyframes} (+{added} points)"
        self._velocity = _invert(self._T_vo_cam) @ T_vo_cam
        self._velocity_dt, self._t_s = t_s - self._t_s, t_s
        self._T_vo_cam = self._last_good = T_vo_cam
        return VoResult(T_vo_cam.copy(), TrackingState.OK, float(good.sum()), detail)

    def _track_points(self, prev_left: np.ndarray, left: np.ndarray, T_cam_vo_pred: np.ndarray | None):
        """KLT from the previous left image and PnP: (T_cam_vo, index into the tracks, px) or None.
        With a prediction, KLT starts at the map points' predicted projections; without, at
        their previous positions with two more pyramid levels."""
        if len(self._ids) < self.min_inliers:
            return None
        if T_cam_vo_pred is not None:
            guess, z = self._project(T_cam_vo_pred, self._xyz[self._ids])
            usable = (z > 0) & self._inside(guess, -self._klt_window[0])
            guess = np.where(usable[:, None], guess, self._points_px).astype(np.float32)
            # the prediction is good to a few pixels: the fine levels suffice (KLT's cost is per level)
            levels = min(2, self._klt_levels)
        else:
            guess, levels = self._points_px.copy(), self._klt_levels + 2
        px, ok = self._klt(prev_left, left, self._points_px, guess, levels)
        ok &= self._inside(px)
        if self._static is not None:  # a point behind the tool is occluded, not seen
            ok &= ~self._in_mask(self._static[0], px)
        idx = np.nonzero(ok)[0]
        found = self._pnp(self._xyz[self._ids[idx]], px[idx], T_cam_vo_pred)
        if found is None:
            return None
        T_cam_vo, inl = found
        return T_cam_vo, idx[inl], px[idx[inl]]

    def _add_keyframe(self, left, right, T_vo_cam: np.ndarray, adjust: bool) -> tuple[np.ndarray, int]:
        """Record the tracked points' observations, add new stereo points where the image has
        none, describe them for recovery, and adjust the local window; returns the (adjusted)
        pose and the number of points added."""
        px_new = self._detect(left, self._points_px)
        guess = np.full(len(px_new), self._disparity_guess)
        known = np.isfinite(self._u_right)
        if known.any() and len(px_new):
            # the disparity of the nearest tracked stereo points' grid cell, else their median
            d = self._points_px[known, 0] - self._u_right[known]
            cells = self._cells(self._points_px[known])
            n_cells = self._grid[0] * self._grid[1]
            total = np.bincount(cells, weights=d, minlength=n_cells)
            count = np.bincount(cells, minlength=n_cells)
            cell_new = self._cells(px_new)
            guess = np.where(count[cell_new] > 0, total[cell_new] / np.maximum(count[cell_new], 1), np.median(d))
        ur_new = self._match_right(left, right, px_new, guess, True)
        stereo = np.isfinite(ur_new)
        px_new, ur_new = px_new[stereo], ur_new[stereo]
        if len(px_new):
            self._disparity_guess = float(np.median(px_new[:, 0] - ur_new))
        xyz = self._triangulate(px_new, ur_new) @ T_vo_cam[:3, :3].T + T_vo_cam[:3, 3]
        new_ids = np.arange(len(self._xyz), len(self._xyz) + len(xyz))
        self._xyz = np.vstack((self._xyz, xyz))
        self._ids = np.concatenate((self._ids, new_ids))
        self._points_px = np.vstack((self._points_px, px_new)).astype(np.float32)
        self._u_right = np.concatenate((self._u_right, ur_new))
        index, descriptors = self._describe(left, self._points_px)
        kf = _Keyframe(
            T_vo_cam.copy(),
            self._ids.copy(),
            self._points_px.astype(float),
            self._u_right.copy(),
            self._ids[index] if descriptors is not None else np.empty(0, np.int64),
            descriptors if descriptors is not None else np.empty((0, 32), np.uint8),
        )
        self.keyframes.append(kf)
        self.n_keyframes += 1
        if len(self.keyframes) > self.max_keyframes:
            self.keyframes.pop(0)
        if adjust and self.n_keyframes % self.adjust_every_keyframes == 0:
            self._adjust_window()
            T_vo_cam = kf.T_vo_cam.copy()
        self._T_vo_keyframe = T_vo_cam
        self._keyframe_points = len(self._ids)
        depth = (self._xyz[self._ids] - T_vo_cam[:3, 3]) @ T_vo_cam[:3, 2]
        if np.any(depth > 0):
            self._scene_depth = float(np.median(depth[depth > 0]))
        return T_vo_cam, len(px_new)

    def _initialise(self, left, right, T_vo_cam: np.ndarray, why: str) -> VoResult:
        self._ids = np.empty(0, np.int64)
        self._points_px = np.empty((0, 2), np.float32)
        self._u_right = np.empty(0)
        n_before = len(self.keyframes)
        _T, added = self._add_keyframe(left, self._normalise(right), T_vo_cam, adjust=False)
        if added < 2 * self.min_inliers:
            del self.keyframes[n_before:]
            self.n_keyframes -= 1
            self._ids = np.empty(0, np.int64)
            self._points_px = np.empty((0, 2), np.float32)
            self._u_right = np.empty(0)
            state = TrackingState.NOT_INITIALIZED if self._T_vo_cam is None else self.state
            return VoResult(None, state, 0.0, f"only {added} stereo points (need {2 * self.min_inliers})")
        self._prev_left = left
        self._T_vo_cam = T_vo_cam
        self._last_good = T_vo_cam
        self._velocity = np.eye(4)
        self._lost_frames = 0
        self.state = TrackingState.OK
        return VoResult(T_vo_cam.copy(), TrackingState.OK, float(added), f"{why}: keyframe with {added} stereo points")

    def _start_loss(self, why: str) -> VoResult:
        self.state = TrackingState.RECENTLY_LOST
        self._lost_frames = 1
        return VoResult(None, self.state, 0.0, why)

    def _resume(self, left, right, found, why: str) -> VoResult:
        """Tracking again from a relocalisation: its inliers become the tracks, a keyframe here."""
        T_cam_vo, ids, px = found
        self._ids, self._points_px = ids, px.astype(np.float32)
        self._u_right = np.full(len(ids), np.nan)
        T_vo_cam = _invert(T_cam_vo)
        T_vo_cam, _added = self._add_keyframe(left, self._normalise(right), T_vo_cam, adjust=False)
        self._prev_left = left
        self._T_vo_cam = self._last_good = T_vo_cam
        self._velocity = np.eye(4)
        self.state = TrackingState.OK
        self._lost_frames = 0
        self.n_relocalisations += 1
        return VoResult(T_vo_cam.copy(), TrackingState.OK, float(len(ids)), f"{why} ({len(ids)} inliers)")

    def _recover(self, left, right) -> VoResult:
        n = self.relocalisation_candidates
        if self.state == TrackingState.RECENTLY_LOST:
            n = max(2, n // 2)
        found = self._relocalise(left, self._nearest_keyframes(self._last_good, n))
        if found is not None:
            return self._resume(left, right, found, "relocalised on a stored keyframe")
        self._lost_frames += 1
        if self._lost_frames >= self.reanchor_after_frames:
            result = self._initialise(
                left,
                right,
                self._last_good.copy(),
                f"new session: re-anchored on the last good pose after {self._lost_frames} lost frames "
                f"(the motion meanwhile is not observed)",
            )
            if result.state == TrackingState.OK:
                self.n_reanchors += 1
                self.sessions = 1 + self.n_reanchors
            return result
        if self._lost_frames > self.recently_lost_frames:
            self.state = TrackingState.LOST
        return VoResult(None, self.state, 0.0, f"lost for {self._lost_frames} frames, relocalisation failed")
