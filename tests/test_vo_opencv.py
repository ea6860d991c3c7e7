"""OpenCV stereo VO: tracks a synthetic textured wall with small ATE, survives exposure and
gain mismatch, relocalises after a blackout, rejects bad arguments; ``hdlr-gateway vo``
writes a TUM trajectory (rectified and unrectified sequences).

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


def render(texture: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """The wall z = WALL_Z (texture centred on the world z axis) seen by a camera at T_world_cam."""
    h, w = texture.shape
    A = np.array([[TEXEL_M, 0, -TEXEL_M * w / 2], [0, TEXEL_M, -TEXEL_M * h / 2], [0, 0, WALL_Z]])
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
