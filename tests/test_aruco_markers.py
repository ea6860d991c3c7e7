"""ArUco marker poses (drivers/aruco_markers.py): accuracy per corner refinement on exact
renders, the corner-bias correction, frame averaging, the tool→OOI target offset and the
``target`` message, bad inputs."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.aruco_markers import (
    MEASURED_CORNER_BIAS,
    CornerBias,
    MarkerDetector,
    MarkerObservation,
    MarkerPoseAverager,
    TargetEstimator,
    fit_marker_edges,
    marker_object_points,
)
from sim_drivers.stereo_render import render_marker_view

WIDTH, HEIGHT = 1280, 720
K = np.array([[900.0, 0.0, (WIDTH - 1) / 2.0], [0.0, 900.0, (HEIGHT - 1) / 2.0], [0.0, 0.0, 1.0]])
SIZE_M = 0.1
METHODS = ("none", "subpix", "contour", "apriltag", "edge")
PLAIN_GREY = 128  # render_marker_view's "plain" background


def render(T_cam_marker, marker_id=7, size_m=SIZE_M, noise_sigma=0.0, seed=0):
    """The simulated camera's exact view of one marker (sim_drivers.stereo_render)."""
    return render_marker_view(K, T_cam_marker, marker_id, size_m, WIDTH, HEIGHT, noise_sigma=noise_sigma, seed=seed)


def render_several(markers):
    """Several non-overlapping markers ``[(T_cam_marker, id, size_m)]`` in one plain view:
    each rendered alone on the plain grey and pasted where it differs from that grey."""
    image = np.full((HEIGHT, WIDTH), PLAIN_GREY, np.uint8)
    for T, marker_id, size_m in markers:
        view = render(T, marker_id, size_m)
        image = np.where(view != PLAIN_GREY, view, image)
    return image


def pose(euler_xyz_deg, position):
    """A marker facing the camera (Rx(π)), then tilted by ``euler_xyz_deg``."""
    T = np.eye(4)
    tilt = Rotation.from_euler("xyz", euler_xyz_deg, degrees=True)
    T[:3, :3] = (Rotation.from_euler("x", math.pi) * tilt).as_matrix()
    T[:3, 3] = position
    return T


def rotation_error_rad(T_estimated, T_true):
    return (Rotation.from_matrix(T_estimated[:3, :3]).inv() * Rotation.from_matrix(T_true[:3, :3])).magnitude()


def true_corners(T, size_m=SIZE_M):
    p = marker_object_points(size_m) @ T[:3, :3].T + T[:3, 3]
    return p[:, :2] / p[:, 2:] @ K[:2, :2].T + K[:2, 2]


ORIENTATIONS = ((0, 0, 15), (25, -10, 70), (-20, 30, -120), (35, 15, 160))
POSES = [pose(o, (0.12 * z * ((i % 2) * 2 - 1), -0.06 * z, z)) for z in (1.0, 2.0) for i, o in enumerate(ORIENTATIONS)]
RENDERS = [render(T) for T in POSES]


# ---------------------------------------------------------------------------- accuracy
# Position error bounds relative to distance, per refinement, on exact renders (measured
# worst cases on these 8 poses: none 0.98 %, subpix 0.43 %, contour 0.24 %, apriltag 0.22 %,
# edge 0.004 %; rotation: none 2.4 deg, the others 0.6 deg, edge 0.01 deg).
RELATIVE_POSITION_BOUND = {"none": 0.016, "subpix": 0.005, "contour": 0.004, "apriltag": 0.004, "edge": 0.0005}
ROTATION_BOUND_DEG = {"none": 3.0, "subpix": 1.0, "contour": 1.0, "apriltag": 1.0, "edge": 0.2}
# Corner bias left after the correction, and how close OpenCV's own corners come to the
# measured bias (none is the crudest: its corners come from the polygon approximation,
# 0.33 px RMS scatter; edge starts from none's corners).
RESIDUAL_BIAS_BOUND_PX = {"none": 0.12, "subpix": 0.05, "contour": 0.05, "apriltag": 0.05, "edge": 0.01}
RAW_BIAS_TOLERANCE_PX = {"none": 0.12, "subpix": 0.05, "contour": 0.05, "apriltag": 0.05, "edge": 0.12}


@pytest.mark.parametrize("method", METHODS)
def test_pose_matches_truth_at_1_and_2_m_for_each_refinement(method):
    detector = MarkerDetector(K, refinement=method, default_size_m=SIZE_M)
    for T, image in zip(POSES, RENDERS):
        observations = detector.detect(image)
        assert [o.id for o in observations] == [7]
        o = observations[0]
        z = T[2, 3]
        error = np.linalg.norm(o.T_cam_marker[:3, 3] - T[:3, 3])
        assert error < RELATIVE_POSITION_BOUND[method] * z, (method, z, error)
        if not o.ambiguous:  # an ambiguous pose may be the planar flip: orientation uncertain by design
            angle = np.degrees(rotation_error_rad(o.T_cam_marker, T))
            assert angle < ROTATION_BOUND_DEG[method], (method, z, angle)
        assert o.reprojection_error_px < 0.5
        assert o.corners.shape == (4, 2) and o.size_m == SIZE_M


def _fit_corner_bias(detector, poses, renders, refined):
    """Least-squares (shift x, shift y, edge offset) of corners minus truth: the detector's
    final corners (``refined``) or OpenCV's own."""
    A, y = [], []
    for T, image in zip(poses, renders):
        [(_, raw)] = detector.detect_corners(image)
        corners = detector.refine_corners(image, raw) if refined else raw
        truth = true_corners(T)
        # the corner displacement per unit edge offset: what CornerBias(edge_offset_px=1) does
        per_edge = CornerBias(edge_offset_px=-1.0).remove(truth) - truth
        for i in range(4):
            A += [[1.0, 0.0, per_edge[i, 0]], [0.0, 1.0, per_edge[i, 1]]]
            y += list(corners[i] - truth[i])
    return np.linalg.lstsq(np.array(A), np.array(y), rcond=None)[0]


@pytest.mark.parametrize("method", METHODS)
def test_corrected_corners_have_no_systematic_bias(method):
    detector = MarkerDetector(K, refinement=method)
    shift_x, shift_y, edge = _fit_corner_bias(detector, POSES, RENDERS, refined=True)
    raw_shift_x, raw_shift_y, raw_edge = _fit_corner_bias(detector, POSES, RENDERS, refined=False)
    bound = RESIDUAL_BIAS_BOUND_PX[method]
    assert abs(shift_x) < bound and abs(shift_y) < bound and abs(edge) < bound, (method, shift_x, shift_y, edge)
    expected = MEASURED_CORNER_BIAS[method]
    # OpenCV's own corners show the bias the module corrects (it was measured on other poses)
    tolerance = RAW_BIAS_TOLERANCE_PX[method]
    assert abs(raw_shift_x - expected.shift_x_px) < tolerance and abs(raw_shift_y - expected.shift_y_px) < tolerance
    assert abs(raw_edge - expected.edge_offset_px) < tolerance
    assert abs(raw_edge) + abs(raw_shift_x) > 0.1  # there was a bias to correct


@pytest.mark.parametrize("method", ["none", "subpix", "contour"])
def test_bias_correction_reduces_depth_error(method):
    corrected = MarkerDetector(K, refinement=method)
    raw = MarkerDetector(K, refinement=method, corner_bias=CornerBias())
    before = [abs(raw.detect(im)[0].T_cam_marker[2, 3] - T[2, 3]) for T, im in zip(POSES, RENDERS)]
    after = [abs(corrected.detect(im)[0].T_cam_marker[2, 3] - T[2, 3]) for T, im in zip(POSES, RENDERS)]
    # edges found inside the marker make it look smaller, hence farther: raw depth is too large
    assert all(raw.detect(im)[0].T_cam_marker[2, 3] > T[2, 3] for T, im in zip(POSES[4:], RENDERS[4:]))
    assert np.mean(after) < 0.5 * np.mean(before), (method, np.mean(before), np.mean(after))


def test_bias_correction_removes_apriltag_lateral_offset():
    def bearing_error_px(detector):
        """Where the detected centre lies in the image minus where it should (depth-free)."""
        errors = []
        for T, image in zip(POSES, RENDERS):
            p = detector.detect(image)[0].T_cam_marker[:3, 3]
            errors.append((p[:2] / p[2] - T[:2, 3] / T[2, 3]) * K[0, 0])
        return np.array(errors)

    before = bearing_error_px(MarkerDetector(K, refinement="apriltag", corner_bias=CornerBias()))
    after = bearing_error_px(MarkerDetector(K, refinement="apriltag"))
    # the raw apriltag corners sit +0.42 px right and down: the whole marker appears there
    assert np.allclose(before, 0.42, atol=0.1), before
    assert np.abs(after).max() < 0.1, after


def test_edge_fit_is_exact_under_blur_and_declines_what_it_cannot_fit():
    T = POSES[5]
    blurred = cv2.GaussianBlur(render(T).astype(np.float32), (0, 0), 1.0)
    blurred = np.clip(np.round(blurred), 0, 255).astype(np.uint8)
    detector = MarkerDetector(K, refinement="edge")
    [(_, raw)] = detector.detect_corners(blurred)
    fitted = fit_marker_edges(blurred, detector.corner_bias.remove(raw), 6)
    # a symmetric blur keeps the area under the edge profile: still exact, where the
    # detector's own corners are a third of a pixel off
    assert np.abs(fitted - true_corners(T)).max() < 0.03
    assert np.abs(raw - true_corners(T)).max() > 0.3
    tiny = np.array([[100.0, 100.0], [108.0, 100.0], [108.0, 108.0], [100.0, 108.0]])
    assert fit_marker_edges(blurred, tiny, 6) is None
    flat = np.full((HEIGHT, WIDTH), 128, np.uint8)
    assert fit_marker_edges(flat, true_corners(T), 6) is None
    # refine_corners keeps the bias-corrected corners when the fit declines
    assert np.allclose(detector.refine_corners(flat, true_corners(T)), detector.corner_bias.remove(true_corners(T)))


def test_distortion_is_taken_into_account():
    dist = np.array([-0.12, 0.03, 0.0, 0.0, 0.0])
    T = POSES[1]
    corners = true_corners(T)
    normalised = (corners - K[:2, 2]) / np.diag(K)[:2]
    distorted, _ = cv2.projectPoints(np.c_[normalised, np.ones(4)], np.zeros(3), np.zeros(3), K, dist)
    detector = MarkerDetector(K, dist, refinement="none", corner_bias=CornerBias())
    o = detector.estimate_pose(7, distorted.reshape(4, 2), SIZE_M)
    assert np.allclose(o.T_cam_marker, T, atol=1e-6)
    no_distortion = MarkerDetector(K, refinement="none", corner_bias=CornerBias()).estimate_pose(
        7, distorted.reshape(4, 2), SIZE_M
    )
    assert np.linalg.norm(no_distortion.T_cam_marker[:3, 3] - T[:3, 3]) > 1e-3


# ------------------------------------------------------------------- detection details
def test_frontal_far_marker_is_ambiguous_and_tilted_near_one_is_not():
    detector = MarkerDetector(K)
    far = detector.detect(render(pose((0, 0, 20), (0.05, -0.03, 3.0))))
    near = detector.detect(render(pose((40, 0, 20), (0.05, -0.03, 1.0))))
    assert far[0].ambiguous and far[0].alternative_error_px - far[0].reprojection_error_px < 0.3
    assert not near[0].ambiguous and near[0].alternative_error_px > 1.0


def test_several_markers_with_their_own_sizes_and_unknown_ids_ignored():
    # in-plane rotations keep the edges off the pixel rows and columns, where one frame's
    # corners can be 0.5 px off (edge phase) and a 48-pixel marker 1 % off in depth
    T_small, T_big, T_other = (
        pose((10, 0, 25), (-0.3, 0.0, 1.5)),
        pose((0, 15, -30), (0.3, 0.0, 1.5)),
        pose((0, 0, 40), (0.0, 0.25, 1.5)),
    )
    image = render_several([(T_small, 3, 0.08), (T_big, 11, 0.15), (T_other, 20, 0.1)])
    detector = MarkerDetector(K, marker_sizes={3: 0.08, 11: 0.15}, default_size_m=None)
    observations = detector.detect(image)
    assert [o.id for o in observations] == [3, 11]
    assert np.linalg.norm(observations[0].T_cam_marker[:3, 3] - T_small[:3, 3]) < 0.006
    assert np.linalg.norm(observations[1].T_cam_marker[:3, 3] - T_big[:3, 3]) < 0.006
    with_default = MarkerDetector(K, marker_sizes={3: 0.08, 11: 0.15}, default_size_m=0.1).detect(image)
    assert [o.id for o in with_default] == [3, 11, 20]


def test_image_without_markers_gives_empty_list():
    rng = np.random.default_rng(0)
    assert MarkerDetector(K).detect(np.clip(rng.normal(128.0, 2.0, (HEIGHT, WIDTH)), 0, 255).astype(np.uint8)) == []
    assert MarkerDetector(K).detect(np.zeros((HEIGHT, WIDTH), np.uint8)) == []


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(K=np.eye(4)), r"K \(camera matrix\) must have shape \(3, 3\)"),
        (dict(K=np.where(np.eye(3) > 0, np.nan, 0.0)), r"K \(camera matrix\) must be finite"),
        (dict(K=np.diag([-900.0, 900.0, 1.0])), r"fx, fy > 0"),
        (dict(dist=[0.1, np.nan, 0, 0, 0]), r"dist must hold .* finite"),
        (dict(dist=[0.1, 0.2]), r"dist must hold 4, 5"),
        (dict(dictionary="DICT_9X9_50"), r"unknown ArUco dictionary 'DICT_9X9_50'.*DICT_4X4_50"),
        (dict(dictionary="getPredefinedDictionary"), r"unknown ArUco dictionary"),
        (dict(refinement="subpixel"), r"unknown corner refinement 'subpixel'.*apriltag"),
        (dict(default_size_m=float("nan")), r"default_size_m must be a positive, finite"),
        (dict(marker_sizes={4: -0.1}), r"marker_sizes\[4\] must be a positive"),
        (dict(marker_sizes=None, default_size_m=None), r"give marker_sizes or default_size_m"),
        (dict(corner_bias=(0.5, 0.5)), r"corner_bias must be a CornerBias"),
    ],
)
def test_bad_detector_configuration_is_refused(kwargs, match):
    args = dict(K=K)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        MarkerDetector(args.pop("K"), args.pop("dist", None), **args)


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((HEIGHT, WIDTH, 3), np.uint8), r"must be grey \(H, W\), got shape \(720, 1280, 3\).*cvtColor"),
        (np.zeros((HEIGHT, WIDTH), np.float32), r"must be uint8 grey levels, got dtype float32"),
        (np.full((HEIGHT, WIDTH), np.nan), r"must be uint8"),
        ([[0, 1], [2, 3]], r"must be a numpy array, got list"),
        (np.zeros((4, 4), np.uint8), r"too small"),
    ],
)
def test_bad_image_is_refused(image, match):
    with pytest.raises(ValueError, match=match):
        MarkerDetector(K).detect(image)


def test_corner_bias_refuses_nonsense():
    with pytest.raises(ValueError, match=r"CornerBias.edge_offset_px must be a finite"):
        CornerBias(edge_offset_px=float("nan"))


# ---------------------------------------------------------------------------- averaging
def _noisy_poses(T, n, rng, position_sigma=0.002, angle_sigma=0.01):
    out = []
    for _ in range(n):
        N = T.copy()
        N[:3, 3] += rng.normal(0, position_sigma, 3)
        N[:3, :3] = (Rotation.from_rotvec(rng.normal(0, angle_sigma, 3)) * Rotation.from_matrix(T[:3, :3])).as_matrix()
        out.append(N)
    return out


def test_averaging_over_ten_frames_reduces_noise():
    rng = np.random.default_rng(3)
    T = POSES[2]
    single, averaged = [], []
    for _trial in range(40):
        averager = MarkerPoseAverager(window=10)
        for N in _noisy_poses(T, 10, rng):
            result = averager.update({7: N})
        single.append(np.linalg.norm(N[:3, 3] - T[:3, 3]))
        averaged.append(np.linalg.norm(result[7][:3, 3] - T[:3, 3]))
        assert rotation_error_rad(result[7], T) < 0.015
    # √10 ≈ 3.2 in theory
    assert np.mean(averaged) < np.mean(single) / 2.5


def test_averaging_noisy_renders_reduces_pose_spread():
    T = pose((20, -10, 30), (0.1, -0.05, 1.5))
    detector = MarkerDetector(K)
    averager = MarkerPoseAverager(window=10)
    singles, averages = [], []
    for frame in range(20):
        [o] = detector.detect(render(T, noise_sigma=4.0, seed=frame))
        singles.append(o.T_cam_marker[:3, 3])
        averages.append(averager.update([o])[7][:3, 3])
    assert averager.count(7) == 10
    assert np.std(np.array(averages[10:]), axis=0).sum() < 0.6 * np.std(np.array(singles), axis=0).sum()


def test_averaging_is_sign_invariant_and_restarts_on_loss_and_jump():
    averager = MarkerPoseAverager(window=4, jump_position_m=0.05, jump_angle_rad=math.radians(10))
    T = POSES[0]
    for _ in range(3):
        averager.update({7: T, 8: POSES[1]})
    assert averager.count(7) == 3 and averager.count(8) == 3
    averager.update({7: T})  # marker 8 lost: its window is gone
    assert averager.count(8) == 0 and averager.count(7) == 4
    averager.update({7: T, 8: POSES[1]})
    assert averager.count(8) == 1 and averager.count(7) == 4  # window full: oldest dropped
    moved = T.copy()
    moved[0, 3] += 0.08
    result = averager.update({7: moved})
    assert averager.count(7) == 1 and averager.resets == 1
    assert np.allclose(result[7], moved)
    turned = moved.copy()
    turned[:3, :3] = Rotation.from_euler("z", 15, degrees=True).as_matrix() @ moved[:3, :3]
    averager.update({7: turned})
    assert averager.count(7) == 1 and averager.resets == 2
    # small rotations either side average back to the middle whatever the quaternion sign
    small = MarkerPoseAverager(window=2)
    a, b = np.eye(4), np.eye(4)
    a[:3, :3] = Rotation.from_euler("x", 179, degrees=True).as_matrix()
    b[:3, :3] = Rotation.from_euler("x", -177, degrees=True).as_matrix()
    small.update({1: a})
    mean = small.update({1: b})[1]
    assert abs(Rotation.from_matrix(mean[:3, :3]).magnitude() - math.radians(179)) < 1e-6


def _observation(T, *, ambiguous=False, alternative=None, marker_id=7):
    return MarkerObservation(
        id=marker_id,
        corners=np.zeros((4, 2)),
        T_cam_marker=T,
        reprojection_error_px=0.1,
        ambiguous=ambiguous,
        size_m=SIZE_M,
        alternative_error_px=0.2,
        T_cam_marker_alternative=alternative,
    )


def test_averager_takes_the_alternative_of_an_ambiguous_flip():
    T = POSES[4]
    flipped = T.copy()
    flipped[:3, :3] = Rotation.from_euler("x", 30, degrees=True).as_matrix() @ T[:3, :3]
    averager = MarkerPoseAverager(window=10)
    for _ in range(3):
        averager.update([_observation(T)])
    result = averager.update([_observation(flipped, ambiguous=True, alternative=T)])
    assert averager.count(7) == 4 and averager.flips_resolved == 1 and averager.resets == 0
    assert rotation_error_rad(result[7], T) < 1e-9
    # the same flip without the ambiguity flag is a real jump: the window restarts on it
    averager.update([_observation(flipped, alternative=T)])
    assert averager.count(7) == 1 and averager.resets == 1


def test_ambiguous_detection_carries_the_other_ippe_pose():
    T = pose((4, 0, 20), (0.05, -0.03, 3.0))
    [o] = MarkerDetector(K).detect(render(T))
    assert o.ambiguous and o.T_cam_marker_alternative is not None
    angles = sorted([rotation_error_rad(o.T_cam_marker, T), rotation_error_rad(o.T_cam_marker_alternative, T)])
    assert angles[1] - angles[0] > math.radians(2)  # two distinct orientations, one of them the true one
    assert np.linalg.norm(o.T_cam_marker_alternative[:3, 3] - T[:3, 3]) < 0.02


def test_averager_refuses_bad_input():
    with pytest.raises(ValueError, match=r"window must be an integer number of frames >= 1"):
        MarkerPoseAverager(window=0)
    with pytest.raises(ValueError, match=r"T_cam_marker of marker 7 must be finite"):
        MarkerPoseAverager().update({7: np.full((4, 4), np.nan)})
    with pytest.raises(ValueError, match=r"T_cam_marker of marker 7 must be a rigid transform"):
        MarkerPoseAverager().update({7: np.diag([2.0, 1.0, 1.0, 1.0])})
    with pytest.raises(ValueError, match=r"takes marker observations \(with .id and .T_cam_marker\)"):
        MarkerPoseAverager().update([np.eye(4)])


# ------------------------------------------------------------------------------ target
def _transform(euler_deg, p):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    T[:3, 3] = p
    return T


def test_target_offset_in_camera_and_tool_frames():
    T_cam_tool = _transform((170, 10, -30), (0.05, 0.20, 1.2))
    T_cam_ooi = _transform((180, -5, 40), (-0.10, 0.05, 1.6))
    estimator = TargetEstimator(tool_id=1, ooi_ids=[5], max_age_ns=100_000_000)
    state = estimator.update(1_000_000_000, {1: T_cam_tool, 5: T_cam_ooi, 9: np.eye(4)})
    assert state.valid
    assert np.allclose(state.T_tool_ooi, np.linalg.inv(T_cam_tool) @ T_cam_ooi)
    assert np.allclose(state.offset_cam, [-0.15, -0.15, 0.4])
    assert np.allclose(T_cam_tool[:3, :3] @ state.offset_tool, state.offset_cam)
    assert state.distance_m == pytest.approx(math.sqrt(0.15**2 + 0.15**2 + 0.4**2))
    message = estimator.to_message(1_050_000_000)
    assert json.loads(json.dumps(message)) == message
    assert message["frame"] == "cam" and message["valid"] and message["t_ns"] == 1_050_000_000
    assert message["tool"]["id"] == 1 and message["tool"]["valid"] and message["tool"]["age_ms"] == pytest.approx(50.0)
    w, x, y, z = message["ooi"][0]["quaternion"]
    assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), T_cam_ooi[:3, :3])
    assert message["ooi"][0]["position"] == pytest.approx([-0.10, 0.05, 1.6])
    assert message["offset"]["position"] == pytest.approx([-0.15, -0.15, 0.4])
    assert message["offset"]["distance_m"] == pytest.approx(state.distance_m)
    # the tool marker goes stale: the message keeps its last pose, marked invalid
    estimator.update(1_080_000_000, {5: T_cam_ooi})
    stale = estimator.to_message(1_150_000_000)
    assert not stale["valid"] and not stale["tool"]["valid"] and stale["ooi"][0]["valid"]
    assert stale["tool"]["age_ms"] == pytest.approx(150.0)
    assert stale["offset"]["position"] == pytest.approx([-0.15, -0.15, 0.4])


def test_target_with_several_ooi_markers_aims_at_their_middle_and_waits_for_all():
    estimator = TargetEstimator(tool_id=0, ooi_ids=[2, 3, 4])
    T_cam_tool = _transform((180, 0, 0), (0.0, 0.0, 1.0))
    ooi = {
        2: _transform((180, 0, 0), (0.3, 0.0, 2.0)),
        3: _transform((180, 0, 0), (-0.3, 0.0, 2.0)),
        4: _transform((180, 0, 0), (0.0, 0.3, 2.0)),
    }
    partial = estimator.update(10, {0: T_cam_tool, 2: ooi[2], 3: ooi[3]})
    assert not partial.valid and partial.offset_cam is None
    message = estimator.to_message(10)
    assert message["offset"]["position"] is None and message["ooi"][2]["position"] is None
    assert json.loads(json.dumps(message)) == message
    full = estimator.update(20, {0: T_cam_tool, **ooi})
    assert full.valid
    assert np.allclose(full.offset_cam, [0.0, 0.1, 1.0])
    assert np.allclose(full.offset_tool, [0.0, -0.1, -1.0])  # tool frame: Rx(π) from the camera


def test_target_from_a_rendered_image():
    T_cam_tool = pose((10, 5, 0), (-0.2, 0.15, 1.0))
    T_cam_ooi = pose((-15, 20, 30), (0.25, -0.05, 1.8))
    image = render_several([(T_cam_tool, 1, 0.06), (T_cam_ooi, 5, 0.12)])
    detector = MarkerDetector(K, marker_sizes={1: 0.06, 5: 0.12}, default_size_m=None)
    state = TargetEstimator(tool_id=1, ooi_ids=[5]).update(0, detector.detect(image))
    assert state.valid
    assert np.linalg.norm(state.offset_cam - (T_cam_ooi[:3, 3] - T_cam_tool[:3, 3])) < 0.005


def test_target_refuses_bad_configuration_and_time():
    with pytest.raises(ValueError, match=r"tool marker id 1 is also listed among the OOI ids"):
        TargetEstimator(1, [1, 2])
    with pytest.raises(ValueError, match=r"at least one OOI"):
        TargetEstimator(1, [])
    with pytest.raises(ValueError, match=r"must not repeat"):
        TargetEstimator(1, [2, 2])
    estimator = TargetEstimator(1, [2])
    estimator.update(100, {1: np.eye(4)})
    with pytest.raises(ValueError, match=r"before marker 1 was seen at 100 ns"):
        estimator.to_message(50)
    with pytest.raises(ValueError, match=r"marker 1: frame time 50 ns is older"):
        estimator.update(50, {1: np.eye(4)})
    with pytest.raises(ValueError, match=r"T_cam_marker of marker 2 must be finite"):
        estimator.update(200, {2: np.where(np.eye(4) > 0, np.nan, 0.0)})


def test_observation_is_what_update_takes():
    o = MarkerObservation(
        id=2,
        corners=np.zeros((4, 2)),
        T_cam_marker=_transform((0, 0, 0), (0, 0, 1)),
        reprojection_error_px=0.1,
        ambiguous=False,
        size_m=0.1,
        alternative_error_px=1.0,
    )
    state = TargetEstimator(1, [2]).update(5, [o])
    assert state.ooi[0].valid and not state.tool.valid and state.tool.age_ns is None
