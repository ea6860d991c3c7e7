"""Stereo keyframe visual odometry with OpenCV only (permissive licence; the default backend).

The thesis's eye-in-hand source is ORB-SLAM2 Stereo on a boom-tip ZED (P-I, P-II, P-IV;
availability per docs/methods.md §2); ORB-SLAM is GPL, so this backend gives the gateway the
same kind of estimate with OpenCV (Apache-2.0) and SciPy alone, fast enough for one core:

* gain normalisation: CLAHE on every image, so exposure steps and a left/right gain
  mismatch leave corner responses and KLT brightness constancy intact;
* keyframes: Shi-Tomasi corners on the left image, matched into the right image by
  pyramidal KLT and kept only on the same row (rectified pair) with positive disparity,
  triangulated ``Z = fx b / d`` into the ``vo`` frame; ORB descriptors of the keyframe's
  points are stored for relocalisation;
* tracking: the map points are followed frame to frame by KLT (one left per frame,
  reused as the next frame's previous one); the pose comes from ``cv2.solvePnPRansac``
  seeded by the constant-velocity prediction, then ``cv2.solvePnPRefineLM`` on the inliers;
* local refinement: at each keyframe the pose is refined (motion only) on the stereo
  reprojection of the inliers in BOTH images, with a Huber loss, by
  ``scipy.optimize.least_squares`` — the right-image term constrains depth, which the
  left-only PnP cannot;
* keyframe insertion when the inliers fall below a fraction of the keyframe's points or
  the camera moved a set fraction of the scene depth; tracked points are kept, new
  corners fill the gaps;
* relocalisation after loss: ORB descriptors of the current frame matched against the
  stored keyframes (closest to the last good pose first), PnP RANSAC; if none succeeds for
  ``reanchor_after_frames`` frames, tracking restarts anchored on the last good pose (the
  motion during the loss then shows as drift).

``static_mask`` marks image regions rigid with the camera (the tool or boom in view of an
eye-in-hand camera): no features are taken there.  ``T_vo_cam`` is the left (rectified)
camera in ``vo``, the identity at the first keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field
from scipy.optimize import least_squares

from drivers.stereo_types import TrackingState, VoBackend, VoBackendConfig, VoResult, VoSetup

__all__ = ["OpenCvStereoVO", "static_masks"]


@dataclass
class _Keyframe:
    T_vo_cam: np.ndarray
    points_vo: np.ndarray  # (n, 3) map points that have descriptors
    descriptors: np.ndarray  # (n, 32) ORB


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


class OpenCvVoConfig(VoBackendConfig):
    """``backend: {type: opencv, ...}``: the project's own VO (permissive licence)."""

    features: int = Field(default=500, ge=100, le=10000)  # corners tracked per keyframe


class OpenCvStereoVO(VoBackend):
    """:class:`~drivers.stereo_types.VoBackend` on rectified grey stereo pairs.

    ``K`` is the rectified left matrix, ``baseline_m`` the rectified baseline.  The
    quality of a result is the number of PnP inliers.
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
        min_distance_px: int = 12,
        max_depth_baselines: float = 60.0,
        min_inliers: int = 25,
        keyframe_inlier_ratio: float = 0.6,
        keyframe_motion_ratio: float = 0.08,
        ransac_reprojection_px: float = 2.0,
        klt_window_px: int = 21,
        klt_levels: int = 3,
        recently_lost_frames: int = 10,
        reanchor_after_frames: int = 30,
        max_keyframes: int = 200,
        relocalisation_candidates: int = 6,
        static_mask=None,
    ) -> None:
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or K[1, 0] or K[2, 0] or K[2, 1]:
            raise ValueError(
                f"K must be a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}"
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
        if ransac_reprojection_px <= 0 or klt_window_px < 5 or klt_levels < 0 or max_depth_baselines <= 0:
            raise ValueError(
                "ransac_reprojection_px and max_depth_baselines must be positive, klt_window_px >= 5, klt_levels >= 0"
            )
        if (
            recently_lost_frames < 1
            or reanchor_after_frames < recently_lost_frames
            or max_keyframes < 1
            or relocalisation_candidates < 1
        ):
            raise ValueError(
                "need recently_lost_frames >= 1, reanchor_after_frames >= recently_lost_frames, "
                "max_keyframes >= 1 and relocalisation_candidates >= 1"
            )
        self._static = static_masks(static_mask, int(width), int(height))
        self.K = K
        self.baseline_m, self.width, self.height = float(baseline_m), int(width), int(height)
        self.n_features, self.min_distance_px = int(n_features), int(min_distance_px)
        self.min_disparity_px = K[0, 0] / max_depth_baselines
        self.min_inliers = int(min_inliers)
        self.keyframe_inlier_ratio, self.keyframe_motion_ratio = keyframe_inlier_ratio, keyframe_motion_ratio
        self.ransac_reprojection_px = float(ransac_reprojection_px)
        self.recently_lost_frames, self.reanchor_after_frames = recently_lost_frames, reanchor_after_frames
        self.max_keyframes, self.relocalisation_candidates = max_keyframes, relocalisation_candidates
        self._klt_window = (int(klt_window_px), int(klt_window_px))
        self._klt_levels = int(klt_levels)
        self._klt_criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
        self._clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8))
        self._orb = cv2.ORB_create(nfeatures=self.n_features, edgeThreshold=19, patchSize=19, fastThreshold=10)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.reset()

    # -- state -------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget map, keyframes and the ``vo`` frame: the next tracked frame is the identity."""
        self.state = TrackingState.NOT_INITIALIZED
        self.keyframes: list[_Keyframe] = []
        self._points_vo = np.empty((0, 3))
        self._points_px = np.empty((0, 2), np.float32)
        self._prev_left = None
        self._T_vo_cam: np.ndarray | None = None
        self._velocity = np.eye(4)  # T_prev_cur of the last two tracked frames
        self._T_vo_keyframe = np.eye(4)
        self._keyframe_points = 0
        self._scene_depth = 1.0
        self._lost_frames = 0
        self._last_good = np.eye(4)
        self._disparity_guess = 0.0
        self.n_relocalisations = 0
        self.n_reanchors = 0

    @property
    def sessions(self) -> int:
        """Tracking sessions so far: a re-anchor after a long loss starts a new one."""
        return 1 + self.n_reanchors

    def close(self) -> None:
        """Release the stored keyframes (nothing else is held: no threads, no files)."""
        self.keyframes = []

    # -- helpers -----------------------------------------------------------------------------

    def _check_image(self, name: str, image) -> np.ndarray:
        a = np.asarray(image)
        if a.dtype != np.uint8 or a.shape != (self.height, self.width):
            raise ValueError(
                f"{name} must be a rectified grey uint8 image of shape ({self.height}, {self.width}), "
                f"got shape {a.shape} dtype {a.dtype}"
            )
        return a

    def _stereo_points(self, left: np.ndarray, right: np.ndarray, keep_px: np.ndarray):
        """New corners away from ``keep_px``, matched into ``right`` on the same row: (px, xyz_cam)."""
        n_new = self.n_features - len(keep_px)
        if n_new < self.n_features // 5:
            return np.empty((0, 2), np.float32), np.empty((0, 3))
        mask = np.full(left.shape, 255, np.uint8)
        if self._static is not None:
            mask[self._static[0]] = 0
        for x, y in keep_px.astype(int):
            cv2.circle(mask, (int(x), int(y)), self.min_distance_px, 0, -1)
        corners = cv2.goodFeaturesToTrack(left, n_new, 0.005, self.min_distance_px, mask=mask, blockSize=5)
        if corners is None:
            return np.empty((0, 2), np.float32), np.empty((0, 3))
        pl = corners.reshape(-1, 2).astype(np.float32)
        guess = pl.copy()
        guess[:, 0] -= self._disparity_guess
        pr, st, _ = cv2.calcOpticalFlowPyrLK(
            left,
            right,
            pl,
            guess.copy(),
            winSize=self._klt_window,
            maxLevel=self._klt_levels,
            criteria=self._klt_criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        back, st2, _ = cv2.calcOpticalFlowPyrLK(
            right,
            left,
            pr,
            pl.copy(),
            winSize=self._klt_window,
            maxLevel=self._klt_levels,
            criteria=self._klt_criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        disparity = pl[:, 0] - pr[:, 0]
        ok = (
            (st[:, 0] == 1)
            & (st2[:, 0] == 1)
            & (np.abs(pr[:, 1] - pl[:, 1]) < 1.0)
            & (np.linalg.norm(back - pl, axis=1) < 0.5)
            & (disparity > self.min_disparity_px)
        )
        if self._static is not None:
            ok &= ~self._in_mask(self._static[1], pr)
        pl, disparity = pl[ok], disparity[ok].astype(float)
        if len(disparity):
            self._disparity_guess = float(np.median(disparity))
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        z = fx * self.baseline_m / disparity
        xyz = np.column_stack(((pl[:, 0] - cx) * z / fx, (pl[:, 1] - cy) * z / fy, z))
        return pl, xyz

    def _in_mask(self, mask: np.ndarray, px: np.ndarray) -> np.ndarray:
        x = np.clip(np.rint(px[:, 0]).astype(int), 0, self.width - 1)
        y = np.clip(np.rint(px[:, 1]).astype(int), 0, self.height - 1)
        return mask[y, x]

    def _refine_stereo(
        self, T_cam_vo: np.ndarray, points_vo: np.ndarray, px_left: np.ndarray, left: np.ndarray, right: np.ndarray
    ) -> np.ndarray:
        """Motion-only refinement on left + right reprojections (Huber), for a keyframe's pose."""
        fx, fy, cx, cy, b = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.baseline_m
        p_cam = points_vo @ T_cam_vo[:3, :3].T + T_cam_vo[:3, 3]
        guess = px_left.copy()
        guess[:, 0] -= (fx * b / np.maximum(p_cam[:, 2], 1e-6)).astype(np.float32)
        pr, st, _ = cv2.calcOpticalFlowPyrLK(
            left,
            right,
            px_left,
            guess,
            winSize=self._klt_window,
            maxLevel=1,
            criteria=self._klt_criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        ok = (st[:, 0] == 1) & (np.abs(pr[:, 1] - px_left[:, 1]) < 1.0) & (p_cam[:, 2] > 0)
        if ok.sum() < self.min_inliers:
            return T_cam_vo
        P, uvl, ur = points_vo[ok], px_left[ok].astype(float), pr[ok, 0].astype(float)

        def residuals(x):
            R = cv2.Rodrigues(x[:3])[0]
            q = P @ R.T + x[3:]
            z = q[:, 2]
            u = fx * q[:, 0] / z + cx
            v = fy * q[:, 1] / z + cy
            return np.concatenate((u - uvl[:, 0], v - uvl[:, 1], u - fx * b / z - ur))

        x0 = np.concatenate((cv2.Rodrigues(T_cam_vo[:3, :3])[0].ravel(), T_cam_vo[:3, 3]))
        sol = least_squares(residuals, x0, loss="huber", f_scale=1.0, max_nfev=20, method="trf", x_scale="jac")
        if not sol.success or not np.all(np.isfinite(sol.x)):
            return T_cam_vo
        return _rt_to_pose(sol.x[:3], sol.x[3:])

    def _add_keyframe(self, left: np.ndarray, right: np.ndarray, T_vo_cam: np.ndarray) -> int:
        """Fill the map with new stereo points seen from ``T_vo_cam``; store descriptors."""
        px_new, xyz_new = self._stereo_points(left, right, self._points_px)
        pts_new = xyz_new @ T_vo_cam[:3, :3].T + T_vo_cam[:3, 3]
        self._points_px = np.vstack((self._points_px, px_new)).astype(np.float32)
        self._points_vo = np.vstack((self._points_vo, pts_new))
        self._T_vo_keyframe = T_vo_cam
        self._keyframe_points = len(self._points_px)
        if len(self._points_vo):
            depth = (self._points_vo - T_vo_cam[:3, 3]) @ T_vo_cam[:3, 2]
            self._scene_depth = float(np.median(depth[depth > 0])) if np.any(depth > 0) else self._scene_depth
        keypoints = [cv2.KeyPoint(float(x), float(y), 19.0, -1, 0, 0, i) for i, (x, y) in enumerate(self._points_px)]
        keypoints, descriptors = self._orb.compute(left, keypoints)
        if descriptors is not None and len(keypoints) >= self.min_inliers:
            ids = np.array([kp.class_id for kp in keypoints])
            self.keyframes.append(_Keyframe(T_vo_cam.copy(), self._points_vo[ids].copy(), descriptors))
            if len(self.keyframes) > self.max_keyframes:
                self.keyframes.pop(0)
        return len(px_new)

    def _pnp(self, points_vo: np.ndarray, px: np.ndarray, T_cam_vo_guess: np.ndarray | None):
        """RANSAC + LM; returns (T_cam_vo, inlier index) or None."""
        if len(px) < self.min_inliers:
            return None
        obj = np.ascontiguousarray(points_vo, dtype=np.float64)
        img = np.ascontiguousarray(px, dtype=np.float64)
        if T_cam_vo_guess is not None:
            rvec, tvec = _pose_to_rt(T_cam_vo_guess)
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj,
                img,
                self.K,
                None,
                rvec,
                tvec,
                useExtrinsicGuess=True,
                iterationsCount=100,
                reprojectionError=self.ransac_reprojection_px,
                confidence=0.99,
                flags=cv2.SOLVEPNP_ITERATIVE,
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
        inliers = inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], self.K, None, rvec, tvec)
        T = _rt_to_pose(rvec, tvec)
        if not np.all(np.isfinite(T)):
            return None
        # Re-score all correspondences with the refined pose: RANSAC's inlier set is from its best sample.
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        z = obj @ T[:3, :3].T[:, 2] + T[2, 3]
        inliers = np.nonzero((err < self.ransac_reprojection_px) & (z > 0))[0]
        if len(inliers) < self.min_inliers:
            return None
        return T, inliers

    def _relocalise(self, left: np.ndarray):
        """Match the frame's ORB descriptors against stored keyframes; (T_cam_vo, world pts, px) or None."""
        if not self.keyframes:
            return None
        mask = None if self._static is None else np.where(self._static[0], 0, 255).astype(np.uint8)
        corners = cv2.goodFeaturesToTrack(left, self.n_features, 0.005, self.min_distance_px, mask=mask, blockSize=5)
        if corners is None:
            return None
        keypoints = [cv2.KeyPoint(float(x), float(y), 19.0) for x, y in corners.reshape(-1, 2)]
        keypoints, descriptors = self._orb.compute(left, keypoints)
        if descriptors is None or len(keypoints) < self.min_inliers:
            return None
        px_all = np.array([kp.pt for kp in keypoints], dtype=np.float32)
        distance = [np.linalg.norm(kf.T_vo_cam[:3, 3] - self._last_good[:3, 3]) for kf in self.keyframes]
        order = np.argsort(distance)
        if self.state == TrackingState.RECENTLY_LOST:
            order = order[: max(2, self.relocalisation_candidates // 2)]
        for i in order[: self.relocalisation_candidates]:
            kf = self.keyframes[int(i)]
            pairs = self._matcher.knnMatch(descriptors, kf.descriptors, k=2)
            good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance and p[0].distance < 64]
            if len(good) < self.min_inliers:
                continue
            q = np.array([m.queryIdx for m in good])
            t = np.array([m.trainIdx for m in good])
            found = self._pnp(kf.points_vo[t], px_all[q], None)
            if found is not None and len(found[1]) >= max(self.min_inliers, 30):
                T_cam_vo, inl = found
                return T_cam_vo, kf.points_vo[t][inl], px_all[q][inl]
        return None

    # -- VoBackend ---------------------------------------------------------------------------

    def track(self, left, right, t_s: float) -> VoResult:
        left = self._check_image("left", left)
        right = self._check_image("right", right)
        if not np.isfinite(t_s):
            raise ValueError(f"t_s must be a finite time in seconds, got {t_s}")
        left = self._clahe.apply(left)
        if self.state == TrackingState.NOT_INITIALIZED:
            return self._initialise(left, right, np.eye(4), "initialised")
        if self.state in (TrackingState.RECENTLY_LOST, TrackingState.LOST):
            return self._recover(left, right)
        T_cam_vo_guess = _invert(self._T_vo_cam @ self._velocity)
        tracked, st, _ = cv2.calcOpticalFlowPyrLK(
            self._prev_left,
            left,
            self._points_px,
            None,
            winSize=self._klt_window,
            maxLevel=self._klt_levels,
            criteria=self._klt_criteria,
        )
        inside = (
            (st[:, 0] == 1)
            & (tracked[:, 0] >= 0)
            & (tracked[:, 1] >= 0)
            & (tracked[:, 0] <= self.width - 1)
            & (tracked[:, 1] <= self.height - 1)
        )
        if self._static is not None:  # a point behind the tool is occluded, not seen
            inside &= ~self._in_mask(self._static[0], tracked)
        self._prev_left = left
        found = self._pnp(self._points_vo[inside], tracked[inside], T_cam_vo_guess)
        if found is None:
            return self._start_loss(
                f"tracking failed ({int(inside.sum())} KLT tracks, < {self.min_inliers} PnP inliers)"
            )
        T_cam_vo, inl = found
        idx = np.nonzero(inside)[0][inl]
        self._points_vo, self._points_px = self._points_vo[idx], tracked[idx]
        T_vo_cam = _invert(T_cam_vo)
        moved = np.linalg.norm(T_vo_cam[:3, 3] - self._T_vo_keyframe[:3, 3])
        detail = f"{len(idx)} inliers"
        if (
            len(idx) < self.keyframe_inlier_ratio * self._keyframe_points
            or moved > self.keyframe_motion_ratio * self._scene_depth
        ):
            right = self._clahe.apply(right)
            T_cam_vo = self._refine_stereo(T_cam_vo, self._points_vo, self._points_px, left, right)
            T_vo_cam = _invert(T_cam_vo)
            added = self._add_keyframe(left, right, T_vo_cam)
            detail += f", keyframe {len(self.keyframes)} (+{added} points)"
        self._velocity = _invert(self._T_vo_cam) @ T_vo_cam
        self._T_vo_cam = T_vo_cam
        self._last_good = T_vo_cam
        return VoResult(T_vo_cam.copy(), TrackingState.OK, float(len(idx)), detail)

    def _initialise(self, left, right, T_vo_cam: np.ndarray, why: str) -> VoResult:
        self._points_vo = np.empty((0, 3))
        self._points_px = np.empty((0, 2), np.float32)
        added = self._add_keyframe(left, self._clahe.apply(right), T_vo_cam)
        if added < 2 * self.min_inliers:
            self._points_vo = np.empty((0, 3))
            self._points_px = np.empty((0, 2), np.float32)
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

    def _recover(self, left, right) -> VoResult:
        found = self._relocalise(left)
        if found is not None:
            T_cam_vo, pts, px = found
            self._points_vo, self._points_px = pts, px.astype(np.float32)
            T_vo_cam = _invert(T_cam_vo)
            self._add_keyframe(left, self._clahe.apply(right), T_vo_cam)
            self._prev_left = left
            self._T_vo_cam = self._last_good = T_vo_cam
            self._velocity = np.eye(4)
            self.state = TrackingState.OK
            self._lost_frames = 0
            self.n_relocalisations += 1
            return VoResult(
                T_vo_cam.copy(),
                TrackingState.OK,
                float(len(pts)),
                f"relocalised on a stored keyframe ({len(pts)} inliers)",
            )
        self._lost_frames += 1
        if self._lost_frames >= self.reanchor_after_frames:
            result = self._initialise(
                left,
                right,
                self._last_good.copy(),
                f"re-anchored on the last good pose after {self._lost_frames} lost frames "
                f"(the motion meanwhile is drift)",
            )
            if result.state == TrackingState.OK:
                self.n_reanchors += 1
            return result
        if self._lost_frames > self.recently_lost_frames:
            self.state = TrackingState.LOST
        return VoResult(None, self.state, 0.0, f"lost for {self._lost_frames} frames, relocalisation failed")
