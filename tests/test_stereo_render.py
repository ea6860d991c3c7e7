"""The synthetic stereo camera: scene, renderer, StereoCamera and EuRoC sequence writer."""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np
import pytest
import yaml

from core.se3 import make_transform, pose_from_transform, so3_exp, transform_from_pose
from drivers.euroc_sequence import EurocSequence, read_euroc_calibration, read_sensor_yaml
from drivers.stereo_types import StereoCalibration
from sim_drivers.sim_stereo_camera import SimStereoCamera, truth_pose_source
from sim_drivers.stereo_render import MARKER_BLACK, MARKER_WHITE, RenderEffects, StereoRenderer, render_marker_view
from sim_drivers.stereo_scene import MarkerSpec, Scene, marker_corners_local
from sim_drivers.stereo_sequence import crane_motion, preset, register_stereo_sequence, write_sequence

SMALL = StereoCalibration.ideal(320, 180, 170.0, 0.12)


@pytest.fixture(scope="module")
def motion():
    return crane_motion()


@pytest.fixture(scope="module")
def small_scene(motion):
    params = motion.params
    return Scene.facing_camera(
        motion(0.0),
        wall_size_m=(8.0, 6.0),
        texel_m=0.008,
        seed=3,
        T_tcp_cam=params.T_tcp_cam,
        T_tcp_tool=params.T_tcp_tool,
    )


def _detector() -> cv2.aruco.ArucoDetector:
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), p)


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ K.T
    return x[:, :2] / x[:, 2:3]


def _corner_errors(img: np.ndarray, K: np.ndarray, expected: dict[int, np.ndarray]) -> dict[int, float]:
    corners, ids, _ = _detector().detectMarkers(img)
    found = {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
    return {i: float(np.abs(found[i] - _project(K, X)).max()) for i, X in expected.items() if i in found}


# --------------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_other_seed_differs(motion):
    effects = RenderEffects(noise_sigma=2.0, gain_step=0.1)
    T = motion(0.7)
    imgs = []
    for seed in (5, 5, 6):
        scene = Scene.facing_camera(motion(0.0), wall_size_m=(6.0, 4.0), texel_m=0.02, seed=seed)
        imgs.append(StereoRenderer(scene, SMALL, seed=seed, effects=effects).render(T, 0.7))
    assert imgs[0][0].tobytes() == imgs[1][0].tobytes() and imgs[0][1].tobytes() == imgs[1][1].tobytes()
    assert np.mean(imgs[0][0] != imgs[2][0]) > 0.5
    assert not np.array_equal(imgs[0][0], imgs[0][1])
    K = SMALL.K_left
    T_marker = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1.0]))
    views = [
        render_marker_view(K, T_marker, 2, 0.1, 320, 180, background=bg, noise_sigma=3.0, seed=seed)
        for bg, seed in (("texture", 1), ("texture", 1), ("texture", 2), ("plain", 1))
    ]
    assert np.array_equal(views[0], views[1])
    assert np.mean(views[0] != views[2]) > 0.5
    assert abs(float(np.median(views[3][:20, :20])) - 128.0) <= 3


# --------------------------------------------------------------------------- geometry
def test_disparity_matches_depth(small_scene, motion):
    renderer = StereoRenderer(small_scene, SMALL)
    T = motion(1.3)
    left, right = renderer.render(T, 1.3)
    depth = renderer.render_depth(T)
    fx, b = SMALL.K_left[0, 0], SMALL.baseline_m
    errors = []
    half = 8
    for v in range(30, 150, 12):
        for u in range(60, 290, 12):
            if not np.isfinite(depth[v, u]):
                continue
            expected = fx * b / depth[v, u]
            patch = left[v - half : v + half + 1, u - half : u + half + 1]
            lo = int(u - expected) - 4
            strip = right[v - half : v + half + 1, lo - half : lo + half + 9]
            if patch.std() < 8 or strip.shape[1] < patch.shape[1] + 2:
                continue
            score = cv2.matchTemplate(strip, patch, cv2.TM_CCOEFF_NORMED)[0]
            k = int(np.argmax(score))
            if not 0 < k < score.size - 1 or score[k] < 0.9:
                continue
            offset = 0.5 * (score[k - 1] - score[k + 1]) / (score[k - 1] - 2 * score[k] + score[k + 1])
            errors.append(u - (lo + k + offset) - expected)
    errors = np.abs(np.array(errors))
    assert errors.size > 80
    assert np.median(errors) < 0.15
    assert np.percentile(errors, 90) < 0.5


def test_relief_is_geometry_not_paint(small_scene, motion):
    flat = Scene(
        small_scene.T_base_wall, wall_size_m=small_scene.wall_size_m, texel_m=small_scene.texel_m, relief_m=0.0
    )
    T = motion(1.3)
    bumpy_depth = StereoRenderer(small_scene, SMALL).render_depth(T)
    flat_depth = StereoRenderer(flat, SMALL).render_depth(T)
    seen = np.isfinite(bumpy_depth) & np.isfinite(flat_depth)
    assert seen.mean() > 0.9
    dz = bumpy_depth[seen] - flat_depth[seen]
    assert 0.02 < float(np.ptp(dz)) < 0.08 + 0.02  # ~8 cm of relief, seen at an angle
    assert float(np.abs(dz).max()) > 0.01


def test_depth_of_flat_wall_is_the_plane(motion):
    scene = Scene.facing_camera(motion(0.0), wall_size_m=(8.0, 6.0), texel_m=0.02, relief_m=0.0)
    renderer = StereoRenderer(scene, SMALL)
    T = motion(0.9)
    depth = renderer.render_depth(T)
    # the wall's base-plane point through pixel (u, v): intersect the ray analytically
    Tw = scene.T_base_wall
    Kinv = np.linalg.inv(SMALL.K_left)
    for u, v in ((10, 20), (160, 90), (300, 170)):
        d = T[:3, :3] @ Kinv @ np.array([u, v, 1.0])
        lam = Tw[:3, 2] @ (Tw[:3, 3] - T[:3, 3]) / (Tw[:3, 2] @ d)
        assert depth[v, u] == pytest.approx(lam, rel=1e-5)


# --------------------------------------------------------------------------- markers
def test_marker_view_corners_subpixel():
    K = np.array([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(11)
    errors = []
    for i in range(5):
        R = so3_exp(np.array([math.pi, 0.0, 0.0]) + rng.normal(0.0, 0.3, 3))
        T = make_transform(R, np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.0, 2.0)]))
        img = render_marker_view(K, T, 7, 0.10, 1280, 720, background="texture" if i % 2 else "plain")
        err = _corner_errors(img, K, {7: marker_corners_local(0.10) @ T[:3, :3].T + T[:3, 3]})
        assert 7 in err, f"marker not detected in view {i}"
        errors.append(err[7])
    assert np.mean(errors) < 0.3
    assert max(errors) < 0.45


def _clip_left_of(poly: list[np.ndarray], a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
    """Sutherland-Hodgman: the part of ``poly`` left of the directed line a -> b."""

    def side(p):
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

    out = []
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        sp, sq = side(p), side(q)
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            out.append(p + (q - p) * (sp / (sp - sq)))
    return out


def _area(poly: list[np.ndarray]) -> float:
    if len(poly) < 3:
        return 0.0
    P = np.array(poly)
    return 0.5 * abs(float(P[:, 0] @ np.roll(P[:, 1], -1) - P[:, 1] @ np.roll(P[:, 0], -1)))


def test_marker_view_pixels_hold_the_exact_covered_area():
    """Every pixel on the black square's outline holds the area of the pixel square
    ``[u ± 1/2] × [v ± 1/2]`` covered by the projected square (polygon clipping), to the
    supersampling step: the corner geometry is exact and unbiased."""
    K = np.array([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(4)
    s = 8
    for _ in range(3):
        R = so3_exp(np.array([math.pi, 0.0, 0.0]) + rng.normal(0.0, 0.3, 3))
        T = make_transform(R, np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.0, 2.0)]))
        img = render_marker_view(K, T, 7, 0.10, 1280, 720, supersample=s).astype(float)
        uv = _project(K, marker_corners_local(0.10) @ T[:3, :3].T + T[:3, 3])
        quad = [uv[i] for i in range(4)]
        e1, e2 = quad[1] - quad[0], quad[2] - quad[1]
        if e1[0] * e2[1] - e1[1] * e2[0] < 0:
            quad = quad[::-1]  # counter-clockwise, for the clipping's "left"
        errors = []
        vs, us = np.mgrid[
            int(uv[:, 1].min()) - 1 : int(uv[:, 1].max()) + 2, int(uv[:, 0].min()) - 1 : int(uv[:, 0].max()) + 2
        ]
        centres = np.column_stack([us.ravel(), vs.ravel()]).astype(float)
        near = np.zeros(len(centres), bool)  # within a half-diagonal of an edge's line
        for i in range(4):
            a, d = quad[i], quad[(i + 1) % 4] - quad[i]
            near |= np.abs(d[0] * (centres[:, 1] - a[1]) - d[1] * (centres[:, 0] - a[0])) / np.hypot(*d) < 0.71
        for u, v in centres[near].astype(int):
            poly = [
                np.array(p, float)
                for p in ((u - 0.5, v - 0.5), (u + 0.5, v - 0.5), (u + 0.5, v + 0.5), (u - 0.5, v + 0.5))
            ]
            for i in range(4):
                poly = _clip_left_of(poly, quad[i], quad[(i + 1) % 4])
            covered = _area(poly)
            if 0.0 < covered < 1.0:
                errors.append((MARKER_WHITE - img[v, u]) / (MARKER_WHITE - MARKER_BLACK) - covered)
        errors = np.array(errors)
        assert errors.size > 100
        assert np.abs(errors).max() <= 1.0 / s + 0.01
        assert abs(errors.mean()) < 0.01


def test_marker_edge_coverage_is_exact():
    """A frontal marker's left edge at u = 100.3 (pixel-centre convention): the edge pixel's
    grey level gives the covered fraction of the pixel area, to the supersampling step."""
    K = np.array([[800.0, 0.0, 99.5], [0.0, 800.0, 99.5], [0.0, 0.0, 1.0]])
    size, z = 0.10, 1.0
    edge_u = 100.3
    x_left = (edge_u - K[0, 2]) * z / K[0, 0]
    T = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([x_left + size / 2, 0.0, z]))
    s = 8
    img = render_marker_view(K, T, 3, size, 200, 200, supersample=s, background=float(MARKER_WHITE))
    v = int(round(K[1, 2] + (0.5 - 0.5 / 6) * size * K[1, 1] / z))  # through the bottom border cell
    val = float(img[v, 100])
    black_fraction = (MARKER_WHITE - val) / (MARKER_WHITE - MARKER_BLACK)
    estimated_edge = 100 + 0.5 - black_fraction
    assert abs(estimated_edge - edge_u) <= 0.5 / s + 0.01
    assert img[v, 98] == pytest.approx(MARKER_WHITE, abs=1) and img[v, 102] == pytest.approx(MARKER_BLACK, abs=1)


def test_scene_markers_where_projection_says(motion):
    params = motion.params
    scene = Scene.facing_camera(
        motion(0.0), wall_size_m=(6.0, 4.0), texel_m=0.003, T_tcp_cam=params.T_tcp_cam, T_tcp_tool=params.T_tcp_tool
    )
    calib = StereoCalibration.ideal(1280, 720, 900.0, 0.12)
    renderer = StereoRenderer(scene, calib)
    T = motion(0.5)
    left, right = renderer.render(T, 0.5)
    T_cam_base = np.linalg.inv(T)
    expected = {
        m.marker_id: scene.marker_corners_base(m.marker_id) @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
        for m in scene.markers
    }
    expected[scene.tool_marker.marker_id] = scene.tool_marker.corners()
    K = calib.K_left

    def hidden_by_tool(X_cam: np.ndarray, shift_m: float = 0.0) -> bool:
        plate = scene.tool_marker.plate_corners() - [shift_m, 0.0, 0.0]
        quad = _project(K, plate).astype(np.float32)
        return any(
            cv2.pointPolygonTest(quad, tuple(map(float, uv)), False) >= 0
            for uv in _project(K, X_cam - [shift_m, 0.0, 0.0])
        )

    # the tool marker's plate occludes what lies behind it (marker 1 here)
    visible = {i for i, X in expected.items() if i == 0 or not hidden_by_tool(X)}
    assert 1 not in visible
    err = _corner_errors(left, K, expected)
    assert set(err) == visible
    assert max(err.values()) < 0.5
    # the right camera sees them shifted by the baseline
    b = calib.baseline_m
    expected_r = {i: X - [b, 0.0, 0.0] for i, X in expected.items()}

    def in_image(X_cam: np.ndarray) -> bool:
        uv = _project(K, X_cam)
        return bool(np.all((uv >= 5) & (uv <= [calib.width - 6, calib.height - 6])))

    visible_r = {i for i, X in expected.items() if (i == 0 or not hidden_by_tool(X, b)) and in_image(expected_r[i])}
    err_r = _corner_errors(right, K, expected_r)
    assert set(err_r) == visible_r and len(visible_r) >= 4 and max(err_r.values()) < 0.5
    # the tool marker is fixed in the camera frame; in base it follows the camera
    corners_base = scene.marker_corners_base(0, T_base_cam=T)
    assert np.allclose(corners_base, scene.tool_marker.corners() @ T[:3, :3].T + T[:3, 3])
    with pytest.raises(ValueError, match="tool marker"):
        scene.marker_corners_base(0)


# --------------------------------------------------------------------------- texture
def test_texture_has_corners_across_the_motion(motion):
    params = motion.params
    scene = Scene.facing_camera(motion(0.0), texel_m=0.0036, T_tcp_cam=params.T_tcp_cam, T_tcp_tool=params.T_tcp_tool)
    renderer = StereoRenderer(scene, StereoCalibration.ideal(672, 376, 350.0, 0.12))
    fast = cv2.FastFeatureDetector_create(threshold=20)
    orb = cv2.ORB_create(nfeatures=3000)
    for t in (0.0, 2.5, 5.0, 7.5, 9.9):
        left, right = renderer.render(motion(t), t)
        for img in (left, right):
            assert len(fast.detect(img)) >= 500
            assert len(orb.detect(img)) >= 500


# --------------------------------------------------------------------------- effects
def _mean(img):
    return float(img.astype(float).mean())


def test_gain_mismatch_exposure_vignetting_and_noise(small_scene, motion):
    T = motion(2.0)
    clean_l, clean_r = StereoRenderer(small_scene, SMALL).render(T, 2.0)
    mism_l, mism_r = StereoRenderer(small_scene, SMALL, effects=RenderEffects(right_gain=0.8)).render(T, 2.0)
    assert np.array_equal(mism_l, clean_l)
    assert _mean(mism_r) / _mean(clean_r) == pytest.approx(0.8, abs=0.01)

    ramp = StereoRenderer(small_scene, SMALL, effects=RenderEffects(gain_ramp_amplitude=0.2, gain_ramp_period_s=4.0))
    at_peak, _ = ramp.render(T, 1.0)  # sin(2π·1/4) = 1
    assert _mean(at_peak) / _mean(clean_l) == pytest.approx(1.2, abs=0.015)

    steps = RenderEffects(gain_step=0.3, gain_step_interval_s=1.0)
    gains = [steps.gain(t, 0) for t in (0.1, 0.9, 1.1, 2.5)]
    assert gains[0] == gains[1] and gains[1] != gains[2] and all(0.7 <= g <= 1.3 for g in gains)

    vig, _ = StereoRenderer(small_scene, SMALL, effects=RenderEffects(vignetting=0.4)).render(T, 2.0)
    ratio = vig.astype(float) / np.maximum(clean_l.astype(float), 1.0)
    assert np.median(ratio[80:100, 150:170]) == pytest.approx(1.0, abs=0.01)
    assert np.median(ratio[:8, :8]) == pytest.approx(0.6, abs=0.03)

    noisy, _ = StereoRenderer(small_scene, SMALL, effects=RenderEffects(noise_sigma=4.0)).render(T, 2.0)
    diff = noisy.astype(float) - clean_l.astype(float)
    assert abs(diff.mean()) < 0.1 and diff.std() == pytest.approx(4.0, rel=0.08)


def test_motion_blur_reduces_high_frequencies(small_scene, motion):
    def high_freq(img):
        return float(cv2.Laplacian(img.astype(np.float32), cv2.CV_32F).var())

    dt = 1.0 / 30.0
    T0 = motion(3.0)
    T1 = T0 @ make_transform(so3_exp(np.array([0.0, 0.03, 0.0])), np.array([0.03, 0.0, 0.0]))  # fast pan
    sharp = StereoRenderer(small_scene, SMALL)
    blurred = StereoRenderer(small_scene, SMALL, effects=RenderEffects(exposure_time_s=0.02))
    for r in (sharp, blurred):
        r.render(T0, 3.0)
    s_l, _ = sharp.render(T1, 3.0 + dt)
    b_l, b_r = blurred.render(T1, 3.0 + dt)
    assert high_freq(b_l) < 0.6 * high_freq(s_l)
    assert high_freq(b_r) < 0.6 * high_freq(s_l)
    # the blur is centred on the pose: the mean image content does not move
    assert abs(_mean(b_l) - _mean(s_l)) < 2.0
    blurred.reset_motion()
    again, _ = blurred.render(T1, 3.0 + dt)
    assert np.array_equal(again, s_l)  # no previous pose: no blur


# --------------------------------------------------------------------------- bad input
def test_bad_input_is_named(small_scene):
    distorted = StereoCalibration(
        320,
        180,
        SMALL.K_left,
        np.array([0.1, 0, 0, 0, 0]),
        SMALL.K_right,
        np.zeros(5),
        np.eye(3),
        np.array([-0.12, 0.0, 0.0]),
    )
    with pytest.raises(ValueError, match="ideal"):
        StereoRenderer(small_scene, distorted)
    renderer = StereoRenderer(small_scene, SMALL)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="T_base_cam"):
        renderer.render(bad, 0.0)
    with pytest.raises(ValueError, match="T_base_cam"):
        renderer.render(np.eye(3), 0.0)
    with pytest.raises(ValueError, match="marker_id"):
        render_marker_view(SMALL.K_left, np.eye(4), 50, 0.1, 320, 180)
    with pytest.raises(ValueError, match="noise_sigma"):
        render_marker_view(SMALL.K_left, np.eye(4), 1, 0.1, 320, 180, noise_sigma=-2.0)
    with pytest.raises(ValueError, match="background"):
        render_marker_view(SMALL.K_left, np.eye(4), 1, 0.1, 320, 180, background="sky")
    with pytest.raises(ValueError, match="unique"):
        Scene(
            np.eye(4),
            wall_size_m=(1.0, 1.0),
            texel_m=0.02,
            markers=[MarkerSpec(1, 0.1, np.eye(4)), MarkerSpec(1, 0.1, np.eye(4))],
        )
    with pytest.raises(ValueError, match="noise_sigma"):
        RenderEffects(noise_sigma=-1.0)
    with pytest.raises(ValueError, match="preset"):
        preset("medium")
    with pytest.raises(KeyError, match="no marker with id 9"):
        small_scene.marker(9)


# --------------------------------------------------------------------------- StereoCamera
class _FakeClock:
    def __init__(self):
        self.now = 10_000_000_000
        self.sleeps = []

    def clock(self):
        return self.now

    def sleep(self, s):
        self.sleeps.append(s)
        self.now += int(round(s * 1e9))


def test_sim_camera_paces_renders_and_stamps(small_scene, motion):
    clock = _FakeClock()
    poses = iter([None] + [(clock.now + k * 25_000_000, motion(k * 0.025)) for k in range(1, 5)])
    renderer = StereoRenderer(small_scene, SMALL)
    cam = SimStereoCamera(renderer, lambda: next(poses), 40.0, clock_ns=clock.clock, sleep=clock.sleep)
    assert cam.calibration is SMALL
    with pytest.raises(RuntimeError, match="open"):
        cam.read()
    cam.open()
    assert cam.read() is None  # no pose yet
    frames = [cam.read() for _ in range(3)]
    assert [f.index for f in frames] == [0, 1, 2]
    assert all(f.rectified and f.left.shape == (180, 320) and f.left.dtype == np.uint8 for f in frames)
    assert frames[1].t_ns - frames[0].t_ns == 25_000_000
    assert clock.sleeps and all(s == pytest.approx(0.025) for s in clock.sleeps)
    expected_left, _ = StereoRenderer(small_scene, SMALL).render(motion(0.05), 0.05)
    assert np.array_equal(frames[1].left, expected_left)
    cam.close()


def test_truth_pose_source_reads_the_sim_record(motion):
    from gateway.ipc.records import sim_truth_dtype

    rec = np.zeros(1, sim_truth_dtype(6))[0]

    class Link:
        value = None

        def truth(self):
            return self.value

    link = Link()
    source = truth_pose_source(link)
    assert source() is None
    link.value = rec
    assert source() is None  # t_ns == 0: not written yet
    T = motion(1.0)
    p, q = pose_from_transform(T)
    rec["t_ns"] = 123
    rec["camera"]["position"] = p
    rec["camera"]["quaternion"] = q
    t_ns, T_got = source()
    assert t_ns == 123 and np.allclose(T_got, T, atol=1e-12)
    link.value = {"t_ns": 5, "camera": {"position": [0, 0, np.nan], "quaternion": [1, 0, 0, 0]}}
    with pytest.raises(ValueError, match="finite"):
        source()
    with pytest.raises(TypeError, match="truth"):
        truth_pose_source(object())


# --------------------------------------------------------------------------- sequence
def test_sequence_layout_and_ground_truth(tmp_path, motion):
    out = tmp_path / "seq"
    summary = write_sequence(out, 5, rate_hz=30.0, width=160, height=96, seed=2, texel_m=0.015)
    assert summary["wall_coverage_min"] > 0.95
    for cam in ("cam0", "cam1"):
        pngs = sorted((out / "mav0" / cam / "data").glob("*.png"))
        assert len(pngs) == 5
        rows = (out / "mav0" / cam / "data.csv").read_text().strip().splitlines()
        assert len(rows) == 6 and rows[0].startswith("#timestamp")
    calib = read_euroc_calibration(out / "mav0")
    assert calib.width == 160 and calib.baseline_m == pytest.approx(0.12)
    gt = np.loadtxt(out / "groundtruth.tum")
    assert gt.shape == (5, 8)
    assert np.allclose(gt[0, 1:], [0, 0, 0, 0, 0, 0, 1], atol=1e-9)
    seq = EurocSequence(out)
    stamps = seq.timestamps_ns
    assert np.allclose(gt[:, 0], np.array(stamps) * 1e-9, atol=1e-9)
    assert stamps[1] - stamps[0] == pytest.approx(1e9 / 30, abs=1)
    # the ground truth is the plant's camera relative to the first frame
    T_expected = np.linalg.inv(motion(0.0)) @ motion(4 / 30)
    T_file = transform_from_pose(gt[4, 1:4], gt[4, [7, 4, 5, 6]])
    assert np.allclose(T_file, T_expected, atol=1e-6)
    doc = yaml.safe_load((out / "markers.yaml").read_text())
    assert [m["id"] for m in doc["markers"]] == [1, 2, 3, 4]
    m1 = doc["markers"][0]
    T_vo_m = transform_from_pose(m1["position"], m1["quaternion_wxyz"])
    assert np.allclose(
        np.array(m1["corners"]), marker_corners_local(m1["size_m"]) @ T_vo_m[:3, :3].T + T_vo_m[:3, 3], atol=1e-6
    )
    assert len(doc["frames"]) == 5 and doc["tool_marker"]["id"] == 0
    seq.open()
    frame = seq.read()
    assert frame is not None and frame.left.shape == (96, 160)
    seq.close()


def test_cli_writes_a_sequence(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    register_stereo_sequence(parser.add_subparsers(dest="sim_command"))
    args = parser.parse_args(
        [
            "stereo-sequence",
            "--out",
            str(tmp_path / "s"),
            "--frames",
            "3",
            "--preset",
            "hard",
            "--width",
            "128",
            "--height",
            "72",
            "--seed",
            "4",
        ]
    )
    assert args.func(args) == 0
    assert len(list((tmp_path / "s" / "mav0" / "cam1" / "data").glob("*.png"))) == 3
    assert "wrote 3 stereo pairs 128x72" in capsys.readouterr().out
    sensor = read_sensor_yaml(tmp_path / "s" / "mav0" / "cam0" / "sensor.yaml")
    assert sensor["rate_hz"] == 30.0
