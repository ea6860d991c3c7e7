"""OpenCV stereo VO: tracks a synthetic textured wall with small ATE, survives exposure and
gain mismatch, a sharp slew and 0.5 m per frame at 2.5 m, relocalises after a blackout,
rejects bad arguments; ``hdlr-gateway vo`` writes a TUM trajectory (rectified and
unrectified sequences), each tracking session to its own file.

The synthetic pairs here (a random multi-scale texture on a plane, warped exactly by the
plane-induced homography of each camera) are also used by test_vo_orbslam3.py.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.calibration.alignment import fit_rigid
from drivers.stereo_types import StereoCalibration, StereoFrame, TrackingState
from drivers.vo_opencv import OpenCvStereoVO

WIDTH, HEIGHT, FX, BASELINE = 320, 240, 250.0, 0.12
K_IDEAL = np.array([[FX, 0.0, (WIDTH - 1) / 2], [0.0, FX, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
WALL_Z, TEXEL_M = 2.0, 0.0025


def wall_texture(seed: int = 0, h: int = 1400, w: int = 2000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w), np.float32)
    for sigma, amp in ((16, 1.0), (6, 0.6), (2.5, 0.45), (1.0, 0.3)):
        acc += amp * sigma * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma)
    acc = (acc - acc.mean()) / acc.std()
    return np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)


def render(texture: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, wall_z: float = WALL_Z) -> np.ndarray:
    """The wall z = wall_z (texture centred on the world z axis) seen by a camera at T_world_cam."""
    h, w = texture.shape
    A = np.array([[TEXEL_M, 0, -TEXEL_M * w / 2], [0, TEXEL_M, -TEXEL_M * h / 2], [0, 0, wall_z]])
    A[:, 2] -= T_world_cam[:3, 3]
    H = K @ T_world_cam[:3, :3].T @ A
    return cv2.warpPerspective(texture, H, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)


def trajectory(n: int) -> list[np.ndarray]:
    """A closed loop of ~0.9 m with a few degrees of rotation (camera at T_world_cam)."""
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.array([0.05 * np.sin(a), 0.08 * np.sin(a), 0.03 * np.cos(a)]))[0]
        T[:3, 3] = [0.3 * np.sin(a), 0.15 * np.sin(2 * a), 0.2 * (1 - np.cos(a))]
        poses.append(T)
    return poses


def synthetic_sequence(
    n: int = 60,
    seed: int = 0,
    T_left_right: np.ndarray | None = None,
    K_left: np.ndarray = K_IDEAL,
    K_right: np.ndarray = K_IDEAL,
):
    """[(left, right, T_world_left)]; the right camera at T_left_right (default: rectified rig)."""
    texture = wall_texture(seed)
    if T_left_right is None:
        T_left_right = np.eye(4)
        T_left_right[0, 3] = BASELINE
    return [(render(texture, K_left, T), render(texture, K_right, T @ T_left_right), T) for T in trajectory(n)]


def ate_m(estimated: np.ndarray, truth: np.ndarray) -> float:
    """RMS position error after the best rigid alignment (Umeyama without scale)."""
    R, t = fit_rigid(estimated, truth)
    return float(np.sqrt(np.mean(np.sum((estimated @ R.T + t - truth) ** 2, axis=1))))


@pytest.fixture(scope="module")
def sequence():
    return synthetic_sequence(60)


def run(vo, frames):
    return [vo.track(left, right, i / 30.0) for i, (left, right, _T) in enumerate(frames)]


def test_tracks_the_wall_with_small_ate(sequence):
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT)
    results = run(vo, sequence)
    assert all(r.state == TrackingState.OK for r in results), [r.detail for r in results if r.state != 1]
    np.testing.assert_allclose(results[0].T_vo_cam, np.eye(4), atol=1e-12)
    est = np.array([r.T_vo_cam[:3, 3] for r in results])
    truth = np.array([T[:3, 3] for _l, _r, T in sequence])
    assert ate_m(est, truth) < 0.02
    # without any alignment: the vo frame is the first camera
    T_vo_world = np.linalg.inv(sequence[0][2])
    truth_in_vo = np.array([(T_vo_world @ T)[:3, 3] for _l, _r, T in sequence])
    assert np.abs(est - truth_in_vo).max() < 0.04
    R_err = results[-1].T_vo_cam[:3, :3].T @ (T_vo_world @ sequence[-1][2])[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 1.0
    assert len(vo.keyframes) >= 3
    assert all(r.quality >= vo.min_inliers for r in results)


def test_exposure_changes_and_gain_mismatch_do_not_break_tracking(sequence):
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT)
    est = []
    for i, (left, right, _T) in enumerate(sequence):
        gain = 1.6 if (i // 10) % 2 else 0.7  # exposure steps every 10 frames
        left = np.clip(left.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        right = np.clip(right.astype(np.float32) * gain * 0.6 + 20, 0, 255).astype(np.uint8)  # right camera darker
        r = vo.track(left, right, i / 30.0)
        assert r.state == TrackingState.OK, (i, r.detail)
        est.append(r.T_vo_cam[:3, 3])
    assert ate_m(np.array(est), np.array([T[:3, 3] for _l, _r, T in sequence])) < 0.03


def test_blackout_is_lost_then_relocalised_in_the_same_frame(sequence):
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT, recently_lost_frames=2, reanchor_after_frames=50)
    black = np.zeros((HEIGHT, WIDTH), np.uint8)
    states, poses = [], {}
    order = list(range(0, 20)) + [None] * 5 + list(range(8, 20))  # back near where it was seen before
    for k, i in enumerate(order):
        left, right = (black, black) if i is None else sequence[i][:2]
        r = vo.track(left, right, k / 30.0)
        states.append(r.state)
        if i is not None and r.T_vo_cam is not None:
            poses[k] = (r.T_vo_cam, sequence[i][2])
    assert states[20] == TrackingState.RECENTLY_LOST
    assert TrackingState.LOST in states[20:25]
    assert states[25] == TrackingState.OK and vo.n_relocalisations == 1 and vo.n_reanchors == 0
    assert all(s == TrackingState.OK for s in states[25:])
    T_vo_world = np.linalg.inv(sequence[0][2])
    for k in range(25, len(order)):  # relocalised in the original vo frame, no jump
        T_est, T_true = poses[k]
        assert np.linalg.norm(T_est[:3, 3] - (T_vo_world @ T_true)[:3, 3]) < 0.03


def test_long_loss_in_unseen_place_reanchors_on_the_last_good_pose(sequence):
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT, recently_lost_frames=2, reanchor_after_frames=4)
    for i in range(10):
        last = vo.track(*sequence[i][:2], i / 30.0)
    other_wall = synthetic_sequence(3, seed=7)  # a texture never seen: no relocalisation possible
    black = np.zeros((HEIGHT, WIDTH), np.uint8)
    results = [vo.track(black, black, (10 + k) / 30.0) for k in range(3)]
    results.append(vo.track(*other_wall[0][:2], 14 / 30.0))
    assert [r.state for r in results[:3]] == [
        TrackingState.RECENTLY_LOST,
        TrackingState.RECENTLY_LOST,
        TrackingState.LOST,
    ]
    assert results[3].state == TrackingState.OK and "re-anchored" in results[3].detail
    np.testing.assert_allclose(results[3].T_vo_cam, last.T_vo_cam, atol=1e-12)
    assert vo.n_reanchors == 1


def test_blank_images_do_not_initialise():
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT)
    grey = np.full((HEIGHT, WIDTH), 90, np.uint8)
    r = vo.track(grey, grey, 0.0)
    assert r.state == TrackingState.NOT_INITIALIZED and r.T_vo_cam is None and "stereo points" in r.detail


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(K=np.eye(2)), "K must be a finite 3x3"),
        (dict(K=np.full((3, 3), np.nan)), "K must be a finite 3x3"),
        (dict(K=np.diag([-1.0, 1.0, 1.0])), "pinhole"),
        (dict(baseline_m=0.0), "baseline_m"),
        (dict(baseline_m=float("nan")), "baseline_m"),
        (dict(width=10), "image size"),
        (dict(n_features=20), "min_inliers"),
        (dict(keyframe_inlier_ratio=1.5), "keyframe_inlier_ratio"),
    ],
)
def test_bad_construction_arguments_raise(kwargs, message):
    args = dict(K=K_IDEAL, baseline_m=BASELINE, width=WIDTH, height=HEIGHT)
    args.update(kwargs)
    K, b, w, h = args.pop("K"), args.pop("baseline_m"), args.pop("width"), args.pop("height")
    with pytest.raises(ValueError, match=message):
        OpenCvStereoVO(K, b, w, h, **args)


def test_bad_frames_raise(sequence):
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT)
    left, right, _ = sequence[0]
    with pytest.raises(ValueError, match="left must be a rectified grey uint8 image of shape"):
        vo.track(left[:100], right, 0.0)
    with pytest.raises(ValueError, match="right must be"):
        vo.track(left, right.astype(np.float32), 0.0)
    with pytest.raises(ValueError, match="t_s"):
        vo.track(left, right, float("nan"))


# -- hdlr-gateway vo ------------------------------------------------------------------------


def write_euroc(path, frames, calibration: StereoCalibration, rate_hz: float = 30.0) -> None:
    from drivers.euroc_sequence import EurocWriter

    with EurocWriter(path, calibration, rate_hz) as writer:
        for i, (left, right, _T) in enumerate(frames):
            writer.write(StereoFrame(t_ns=1_000_000_000 + i * 33_333_333, left=left, right=right, index=i))


def read_positions(path) -> tuple[np.ndarray, np.ndarray]:
    from gateway.cli.fuse import read_tum

    tum = read_tum(path)
    return tum.t_ns, tum.position


def test_cli_tracks_a_rectified_euroc_sequence(tmp_path, sequence):
    from gateway.cli.vo import main

    write_euroc(tmp_path / "seq", sequence[:40], StereoCalibration.ideal(WIDTH, HEIGHT, FX, BASELINE))
    out = tmp_path / "traj.tum"
    assert main(["--sequence", str(tmp_path / "seq"), "--backend", "opencv", "--out", str(out)]) == 0
    t_ns, position = read_positions(out)
    assert len(t_ns) == 40 and t_ns[0] == 1_000_000_000
    assert ate_m(position, np.array([T[:3, 3] for _l, _r, T in sequence[:40]])) < 0.02
    assert out.read_text().splitlines()[1].split()[1:] == ["0.000000000"] * 3 + ["0.000000000"] * 3 + ["1.000000000"]


def test_cli_rectifies_and_reports_the_original_left_camera(tmp_path):
    from gateway.cli.vo import main

    # A real-looking rig: the right camera yawed 1.5 degrees and with its own intrinsics.
    R = cv2.Rodrigues(np.array([0.0, np.radians(1.5), np.radians(0.5)]))[0]
    T = R @ np.array([-BASELINE, 0.0, 0.0])
    K_right = K_IDEAL.copy()
    K_right[0, 2] += 6.0
    K_right[1, 1] *= 1.01
    calib = StereoCalibration(WIDTH, HEIGHT, K_IDEAL, np.zeros(5), K_right, np.zeros(5), R, T)
    T_right_left = np.eye(4)
    T_right_left[:3, :3], T_right_left[:3, 3] = R, T
    frames = synthetic_sequence(40, T_left_right=np.linalg.inv(T_right_left), K_right=K_right)
    write_euroc(tmp_path / "seq", frames, calib)
    out = tmp_path / "traj.tum"
    assert main(["--sequence", str(tmp_path / "seq"), "--out", str(out)]) == 0
    from gateway.cli.fuse import read_tum

    tum = read_tum(out)
    assert len(tum.t_ns) >= 38
    T_start_world = np.linalg.inv(frames[0][2])
    truth = np.array([(T_start_world @ Tw)[:3, 3] for _l, _r, Tw in frames])
    index = ((tum.t_ns - 1_000_000_000) // 33_333_333).astype(int)
    # poses of the original left camera in its start frame: no alignment needed
    assert np.abs(tum.position - truth[index]).max() < 0.05


def test_cli_errors_exit_2(tmp_path, capsys):
    from gateway.cli.vo import main

    assert main(["--sequence", str(tmp_path / "missing"), "--out", str(tmp_path / "t.tum")]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "seq").mkdir()
    bad = tmp_path / "bad.yaml"
    bad.write_text("width: 10\n")
    assert main(["--sequence", str(tmp_path / "seq"), "--calib", str(bad), "--out", str(tmp_path / "t.tum")]) == 2
    assert "--calib" in capsys.readouterr().err
    assert main(["--sequence", str(tmp_path / "seq"), "--out", str(tmp_path / "t.tum")]) == 2
    assert "no EuRoC sequence" in capsys.readouterr().err
    write_euroc(tmp_path / "ok", synthetic_sequence(2), StereoCalibration.ideal(WIDTH, HEIGHT, FX, BASELINE))
    assert main(["--sequence", str(tmp_path / "ok"), "--backend", "orbslam3", "--out", str(tmp_path / "t.tum")]) == 2
    assert "--vocabulary" in capsys.readouterr().err


def _with_tool(frames, box=(120, 80, 200, 160)):
    """Paste a high-contrast checker, fixed in the image (a tool rigid with the camera)."""
    x0, y0, x1, y1 = box
    checker = (np.indices((y1 - y0, x1 - x0)) // 10).sum(axis=0) % 2 * 200 + 25
    out = []
    for left, right, T in frames:
        left, right = left.copy(), right.copy()
        left[y0:y1, x0:x1] = checker
        right[y0:y1, x0 - 40 : x1 - 40] = checker  # 40 px disparity: the tool is close
        out.append((left, right, T))
    mask_left = np.zeros((HEIGHT, WIDTH), bool)
    mask_left[y0 - 4 : y1 + 4, x0 - 4 : x1 + 4] = True
    mask_right = np.roll(mask_left, -40, axis=1)
    return out, (mask_left, mask_right)


def test_static_mask_keeps_features_off_the_tool(sequence):
    frames, masks = _with_tool(sequence[:40])
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT, static_mask=masks)
    est = []
    for i, (left, right, _T) in enumerate(frames):
        r = vo.track(left, right, i / 30.0)
        assert r.state == TrackingState.OK, (i, r.detail)
        px = np.rint(vo._points_px).astype(int)
        assert not masks[0][px[:, 1], px[:, 0]].any()  # no map point is tracked on the tool
        est.append(r.T_vo_cam[:3, 3])
    assert ate_m(np.array(est), np.array([T[:3, 3] for _l, _r, T in frames])) < 0.02


def test_static_mask_is_checked():
    with pytest.raises(ValueError, match=r"static_mask \(left\) must be a boolean or integer \(240, 320\)"):
        OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT, static_mask=np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match="or a \\(left, right\\) pair, got 3 items"):
        OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT, static_mask=[np.zeros((HEIGHT, WIDTH), bool)] * 3)


def test_cli_takes_the_calibration_from_calib_yaml(tmp_path, sequence):
    from drivers.stereo_calibration_file import save_stereo_calibration
    from gateway.cli.fuse import read_tum
    from gateway.cli.vo import main

    write_euroc(tmp_path / "seq", sequence[:15], StereoCalibration.ideal(WIDTH, HEIGHT, FX, BASELINE))
    # The sensor.yaml files say fx=250; the --calib file (what the camera really has) wins.
    for cam in ("cam0", "cam1"):
        yaml_path = tmp_path / "seq" / "mav0" / cam / "sensor.yaml"
        yaml_path.write_text(yaml_path.read_text().replace("[250.0, 250.0,", "[300.0, 300.0,"))
    calib_file = tmp_path / "rig.yaml"
    save_stereo_calibration(calib_file, StereoCalibration.ideal(WIDTH, HEIGHT, FX, BASELINE))
    out = tmp_path / "traj.tum"
    assert main(["--sequence", str(tmp_path / "seq"), "--calib", str(calib_file), "--out", str(out)]) == 0
    T_vo_world = np.linalg.inv(sequence[0][2])
    truth_in_vo = np.array([(T_vo_world @ T)[:3, 3] for _l, _r, T in sequence[:15]])
    assert np.abs(read_tum(out).position - truth_in_vo).max() < 0.02
    wrong = tmp_path / "wrong.tum"  # the same sequence with the focal length of its sensor.yaml
    assert main(["--sequence", str(tmp_path / "seq"), "--out", str(wrong)]) == 0
    assert np.abs(read_tum(wrong).position - truth_in_vo).max() > 0.04


# -- hard motion -----------------------------------------------------------------------------


def _pose(rotvec, position) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, float))[0]
    T[:3, 3] = position
    return T


def _track_all(vo, frames):
    results = [vo.track(left, right, i / 30.0) for i, (left, right, _T) in enumerate(frames)]
    assert all(r.state == TrackingState.OK for r in results), [(i, r.detail) for i, r in enumerate(results)]
    T_vo_world = np.linalg.inv(frames[0][2])
    truth = [T_vo_world @ T for _l, _r, T in frames]
    position_error = max(np.linalg.norm(r.T_vo_cam[:3, 3] - T[:3, 3]) for r, T in zip(results, truth))
    R_err = [r.T_vo_cam[:3, :3].T @ T[:3, :3] for r, T in zip(results, truth)]
    angle_error = max(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) for R in R_err)
    return results, position_error, angle_error


def test_a_sharp_slew_is_tracked():
    """The boom slewing: the camera yaws 7 degrees per frame (30 px at the image centre) for
    five frames, stops, and swings back as sharply: constant velocity is wrong at each start
    and stop."""
    texture = wall_texture(0)
    yaw = np.radians([0, 0, 7, 14, 21, 28, 35, 35, 35, 28, 21, 14, 7, 0, 0])
    poses = [_pose([0.0, a, 0.0], [0.02 * i, 0.0, 0.0]) for i, a in enumerate(yaw)]
    right = _pose([0, 0, 0], [BASELINE, 0, 0])
    frames = [(render(texture, K_IDEAL, T), render(texture, K_IDEAL, T @ right), T) for T in poses]
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT)
    _results, position_error, angle_error = _track_all(vo, frames)
    assert position_error < 0.03 and angle_error < 1.0, (position_error, angle_error)


def test_half_a_metre_per_frame_at_2_5_m_is_tracked():
    """0.5 m between frames in front of a wall 2.5 m away (50 px of image motion), reversing
    at the ends (where the constant-velocity prediction is 1 m off)."""
    texture = wall_texture(1)
    xs = [-1.0, -0.5, 0.0, 0.5, 1.0, 0.5, 0.0, -0.5, -1.0]
    poses = [_pose([0.0, 0.0, 0.0], [x, 0.1 * (i % 2), 0.0]) for i, x in enumerate(xs)]
    right = _pose([0, 0, 0], [BASELINE, 0, 0])
    frames = [(render(texture, K_IDEAL, T, 2.5), render(texture, K_IDEAL, T @ right, 2.5), T) for T in poses]
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT)
    _results, position_error, angle_error = _track_all(vo, frames)
    assert position_error < 0.03 and angle_error < 1.0, (position_error, angle_error)


@pytest.mark.parametrize("told", [True, False])
def test_the_motion_prior_replaces_constant_velocity_once(told):
    vo = OpenCvStereoVO(K_IDEAL, BASELINE, WIDTH, HEIGHT)
    with pytest.raises(ValueError, match="T_prev_cur must be a finite 4x4"):
        vo.set_motion_prior(np.eye(3))
    texture = wall_texture(2)
    # a jump the last motion cannot predict, told by the prior (as the encoders would)
    poses = [_pose([0, 0, 0], [0.0, 0, 0]), _pose([0, 0, 0], [0.02, 0, 0]), _pose([0, 0.12, 0], [-0.6, 0.2, 0])]
    right = _pose([0, 0, 0], [BASELINE, 0, 0])
    frames = [(render(texture, K_IDEAL, T, 2.5), render(texture, K_IDEAL, T @ right, 2.5), T) for T in poses]
    vo.track(*frames[0][:2], 0.0)
    vo.track(*frames[1][:2], 0.1)
    if told:
        vo.set_motion_prior(np.linalg.inv(poses[1]) @ poses[2])
    r = vo.track(*frames[2][:2], 0.2)
    assert r.state == TrackingState.OK and vo._motion_prior is None
    assert np.linalg.norm(r.T_vo_cam[:3, 3] - poses[2][:3, 3]) < 0.02
    # told, the prediction held; untold, constant velocity missed and tracking began again without it
    assert vo.n_prior_misses == (0 if told else 1)


def test_cli_writes_each_tracking_session_to_its_own_file(tmp_path, sequence, capsys):
    """Tracked, then 35 black frames (lost for good: a new session after 30), then a wall never
    seen before: the second session's origin is a guess, so it is not appended to the first."""
    from gateway.cli.vo import main

    black = np.zeros((HEIGHT, WIDTH), np.uint8)
    other = synthetic_sequence(8, seed=7)
    frames = list(sequence[:12]) + [(black, black, None)] * 35 + other
    write_euroc(tmp_path / "seq", frames, StereoCalibration.ideal(WIDTH, HEIGHT, FX, BASELINE))
    out = tmp_path / "traj.tum"
    (tmp_path / "traj.session3.tum").write_text("# a stale file of an earlier run\n")
    assert main(["--sequence", str(tmp_path / "seq"), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    first, second = read_positions(out), read_positions(tmp_path / "traj.session2.tum")
    assert len(first[0]) == 12 and len(second[0]) == 8
    assert second[0][0] == 1_000_000_000 + 47 * 33_333_333  # the first frame of the other wall
    assert not (tmp_path / "traj.session3.tum").exists()
    assert "session 2 begins at frame 47" in err and "traj.session2.tum" in err and "in 2 sessions" in err
    assert ate_m(first[1], np.array([T[:3, 3] for _l, _r, T in sequence[:12]])) < 0.02
