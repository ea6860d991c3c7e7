"""ZED: the factory .conf becomes an OpenCV calibration whose rectification aligns the rows
of a synthetic pair rendered from the true rig; the UVC driver splits, checks and re-opens
(with an injected fake capture — no camera needed)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from drivers.stereo_calibration_file import load_zed_conf, save_stereo_calibration
from drivers.stereo_types import StereoCalibration, StereoCalibrationError
from drivers.zed_camera import ZedCamera, ZedCameraError, ZedWrongImageError

# The right camera's true pose in the left one (what the .conf encodes): 120 mm to the right,
# a little up and back, rotated by a deliberately large Rodrigues vector so that any
# convention error shows as several pixels of row misalignment.
TRUE_RVEC = np.array([0.012, -0.015, 0.008])  # (RX, CV, RZ)
TRUE_CENTRE_MM = np.array([120.0, 1.5, -2.0])  # (Baseline, TY, TZ)

MODES = {
    "VGA": (336.0, 188.0, 350.0),
    "HD": (640.0, 360.0, 700.0),
    "FHD": (960.0, 540.0, 1050.0),
    "2K": (1104.0, 621.0, 1400.0),
}


def factory_conf_text(rvec=TRUE_RVEC, centre_mm=TRUE_CENTRE_MM, per_mode_translation=False) -> str:
    """A calibration file in the layout calib.stereolabs.com serves."""
    lines = []
    for side, dx in (("LEFT", 0.0), ("RIGHT", 3.0)):
        for mode, (cx, cy, f) in MODES.items():
            lines += [
                f"[{side}_CAM_{mode}]",
                f"cx={cx + dx}",
                f"cy={cy - dx}",
                f"fx={f + dx}",
                f"fy={f + 2 * dx}",
                f"k1={-0.17 - dx / 100}",
                f"k2={0.027 + dx / 1000}",
                f"p1={0.0011 + dx / 1e4}",
                f"p2={-0.0002}",
                f"k3={0.0009 * (1 + dx)}",
                "",
            ]
    lines += ["[STEREO]", f"Baseline={centre_mm[0]}"]
    if per_mode_translation:
        lines += [f"TY_{mode}={centre_mm[1]}" for mode in MODES] + [f"TZ_{mode}={centre_mm[2]}" for mode in MODES]
    else:
        lines += [f"TY={centre_mm[1]}", f"TZ={centre_mm[2]}"]
    for name, value in (("CV", rvec[1]), ("RX", rvec[0]), ("RZ", rvec[2])):
        lines += [f"{name}_{mode}={value}" for mode in MODES]
    lines += ["", "[MISC]", "Sensor_ID=1", "", "[IMU]", "R_X=0", ""]
    return "\n".join(lines)


@pytest.fixture
def conf_path(tmp_path):
    path = tmp_path / "SN12345.conf"
    path.write_text(factory_conf_text())
    return path


def render_plane_pair(calib: StereoCalibration, R_left_right, centre_left_m, depth_m=2.0, seed=3):
    """Images of a textured plane z = depth_m (left frame) through the true rig, distortion
    included: every pixel's ray (undistorted with the camera's own K, D) hits the plane."""
    rng = np.random.default_rng(seed)
    px_per_m = 500.0
    texture = cv2.GaussianBlur(rng.integers(0, 256, (1400, 2000), dtype=np.uint8), (0, 0), 2.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    u, v = np.meshgrid(np.arange(calib.width, dtype=np.float64), np.arange(calib.height, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)

    def view(K, D, R_left_cam, centre):
        rays = cv2.undistortPoints(pixels, K, D).reshape(-1, 2)
        directions = np.column_stack([rays, np.ones(len(rays))]) @ R_left_cam.T
        scale = (depth_m - centre[2]) / directions[:, 2]
        hits = centre + directions * scale[:, None]
        map_x = (hits[:, 0] * px_per_m + texture.shape[1] / 2).reshape(u.shape).astype(np.float32)
        map_y = (hits[:, 1] * px_per_m + texture.shape[0] / 2).reshape(u.shape).astype(np.float32)
        return cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR)

    left = view(calib.K_left, calib.D_left, np.eye(3), np.zeros(3))
    right = view(calib.K_right, calib.D_right, R_left_right, np.asarray(centre_left_m))
    return left, right


def row_offsets(left, right):
    """Vertical and horizontal offsets (px) of tracked corners from left to right."""
    mask = np.zeros_like(left)
    mask[20:-20, 60:-20] = 255
    corners = cv2.goodFeaturesToTrack(left, 300, 0.01, 8, mask=mask)
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(left, right, corners, None, winSize=(21, 21), maxLevel=4)
    good = status.ravel() == 1
    delta = (tracked - corners).reshape(-1, 2)[good]
    assert good.sum() > 100
    return delta[:, 1], delta[:, 0]


def test_conf_intrinsics_in_opencv_order(conf_path):
    calib = load_zed_conf(conf_path, "1280x720")
    assert (calib.width, calib.height) == (1280, 720)
    np.testing.assert_allclose(calib.K_left, [[700.0, 0, 640.0], [0, 700.0, 360.0], [0, 0, 1]])
    np.testing.assert_allclose(calib.K_right, [[703.0, 0, 643.0], [0, 706.0, 357.0], [0, 0, 1]])
    np.testing.assert_allclose(calib.D_left, [-0.17, 0.027, 0.0011, -0.0002, 0.0009])  # k1 k2 p1 p2 k3
    np.testing.assert_allclose(calib.D_right, [-0.2, 0.030, 0.0014, -0.0002, 0.0036])


def test_conf_extrinsics_put_the_right_camera_on_the_right(conf_path):
    calib = load_zed_conf(conf_path, "VGA")
    R_left_right = cv2.Rodrigues(TRUE_RVEC)[0]
    np.testing.assert_allclose(calib.R, R_left_right.T, atol=1e-12)
    # The right camera centre in the left frame is -Rᵀ T: the .conf's (Baseline, TY, TZ) in metres.
    np.testing.assert_allclose(-calib.R.T @ calib.T, TRUE_CENTRE_MM / 1000, atol=1e-12)
    assert calib.T[0] == pytest.approx(-0.12, abs=0.003)
    assert calib.baseline_m == pytest.approx(np.linalg.norm(TRUE_CENTRE_MM) / 1000)
    rectifier = calib.rectifier()
    assert rectifier.baseline_m == pytest.approx(calib.baseline_m, rel=1e-6)


@pytest.mark.parametrize(
    "resolution,size",
    [("672x376", (672, 376)), ("HD720", (1280, 720)), ("1920x1080", (1920, 1080)), ("2K", (2208, 1242))],
)
def test_each_mode_reads_its_own_sections(conf_path, resolution, size):
    calib = load_zed_conf(conf_path, resolution)
    mode = {672: "VGA", 1280: "HD", 1920: "FHD", 2208: "2K"}[size[0]]
    assert (calib.width, calib.height) == size
    assert calib.K_left[0, 0] == MODES[mode][2]
    assert calib.K_left[0, 2] == MODES[mode][0]


def test_rectified_synthetic_pair_has_aligned_rows(conf_path):
    calib = load_zed_conf(conf_path, "672x376")
    R_left_right = cv2.Rodrigues(TRUE_RVEC)[0]
    left, right = render_plane_pair(calib, R_left_right, TRUE_CENTRE_MM / 1000)

    raw_dy, _ = row_offsets(left, right)
    assert np.median(np.abs(raw_dy)) > 1.0  # the unrectified pair is visibly misaligned

    rectifier = calib.rectifier()
    left_rect, right_rect = rectifier.rectify(left, right)
    dy, dx = row_offsets(left_rect, right_rect)
    assert np.median(np.abs(dy)) < 0.15
    # Disparity x_left - x_right is positive and equals f·B/Z (the plane is nearly fronto-parallel).
    expected_disparity = rectifier.K_rect[0, 0] * rectifier.baseline_m / 2.0
    assert np.median(-dx) == pytest.approx(expected_disparity, rel=0.03)


def test_transposed_rotation_would_misalign_rows(conf_path):
    """The check above can fail: the other reading of the Rodrigues vector leaves pixels of error."""
    calib = load_zed_conf(conf_path, "672x376")
    R_left_right = cv2.Rodrigues(TRUE_RVEC)[0]
    left, right = render_plane_pair(calib, R_left_right, TRUE_CENTRE_MM / 1000)
    wrong = StereoCalibration(
        calib.width,
        calib.height,
        calib.K_left,
        calib.D_left,
        calib.K_right,
        calib.D_right,
        calib.R.T,
        -calib.R.T @ (TRUE_CENTRE_MM / 1000),
    )
    dy, _ = row_offsets(*wrong.rectifier().rectify(left, right))
    assert np.median(np.abs(dy)) > 1.0


def test_per_mode_translation_keys(tmp_path):
    path = tmp_path / "SN1.conf"
    path.write_text(factory_conf_text(centre_mm=np.array([63.0, 0.4, -0.7]), per_mode_translation=True))
    calib = load_zed_conf(path, "HD")
    np.testing.assert_allclose(-calib.R.T @ calib.T, [0.063, 0.0004, -0.0007], atol=1e-12)


def test_conf_errors_name_file_section_and_key(tmp_path, conf_path):
    with pytest.raises(StereoCalibrationError, match="not a ZED resolution"):
        load_zed_conf(conf_path, "640x480")
    text = factory_conf_text()
    bad = tmp_path / "SN2.conf"
    bad.write_text(text.replace("[RIGHT_CAM_HD]", "[RIGHT_CAM_XX]"))
    with pytest.raises(StereoCalibrationError, match=r"SN2\.conf: missing section \[RIGHT_CAM_HD\]"):
        load_zed_conf(bad, "HD")
    bad.write_text(text.replace("RX_VGA=", "RX_VGAX="))
    with pytest.raises(StereoCalibrationError, match=r"missing key 'RX_VGA' in \[STEREO\]"):
        load_zed_conf(bad, "VGA")
    bad.write_text(text.replace("fx=350.0", "fx=abc", 1))
    with pytest.raises(StereoCalibrationError, match=r"\[LEFT_CAM_VGA\] fx = 'abc' is not a number"):
        load_zed_conf(bad, "VGA")
    bad.write_text(text.replace("Baseline=120.0", "Baseline=nan"))
    with pytest.raises(StereoCalibrationError, match=r"Baseline = 'nan' is not finite"):
        load_zed_conf(bad, "VGA")
    bad.write_text(text.replace("Baseline=120.0", "Baseline=-120.0"))
    with pytest.raises(StereoCalibrationError, match="Baseline must be positive"):
        load_zed_conf(bad, "VGA")
    bad.write_text("this is not an ini file\n")
    with pytest.raises(StereoCalibrationError, match="not a ZED calibration file"):
        load_zed_conf(bad, "VGA")
    with pytest.raises(StereoCalibrationError, match="cannot read"):
        load_zed_conf(tmp_path / "missing.conf", "VGA")


# -- the UVC driver, with a fake capture ------------------------------------------------------


class FakeCapture:
    """Stands in for cv2.VideoCapture: reports a frame size and plays a script of grabs."""

    def __init__(self, size=(1344, 376), frames=None, opened=True, fail_grab_at=()):
        self.size = list(size)
        self.frames = frames if frames is not None else []
        self.opened = opened
        self.fail_grab_at = set(fail_grab_at)
        self.grabs = 0
        self.settings = {}
        self.released = False

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        self.settings[prop] = value
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: self.size[0], cv2.CAP_PROP_FRAME_HEIGHT: self.size[1]}.get(prop, 0.0)

    def grab(self):
        self.grabs += 1
        return self.grabs not in self.fail_grab_at and self.grabs <= len(self.frames)

    def retrieve(self):
        return True, self.frames[self.grabs - 1]

    def release(self):
        self.released = True


def side_by_side_frames(count, width=672, height=376, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (height, 2 * width, 3), dtype=np.uint8) for _ in range(count)]


class Factory:
    """Hands out a queue of captures (None: the device cannot be opened) and logs the calls."""

    def __init__(self, *captures):
        self.captures = list(captures)
        self.calls = []

    def __call__(self, device, api):
        self.calls.append((device, api))
        capture = self.captures.pop(0) if self.captures else None
        return capture if capture is not None else FakeCapture(opened=False)


def make_camera(conf_path, factory, **kwargs):
    return ZedCamera(
        "/dev/video7",
        "672x376",
        30,
        calibration_file=conf_path,
        capture_factory=factory,
        reopen_interval_s=0.0,
        **kwargs,
    )


def test_frames_are_split_grey_and_stamped(conf_path):
    frames = side_by_side_frames(3)
    capture = FakeCapture(frames=frames)
    factory = Factory(capture)
    camera = make_camera(conf_path, factory, latency_ns=1_000_000)
    before = time.monotonic_ns()
    camera.open()
    got = [camera.read() for _ in range(3)]
    after = time.monotonic_ns()
    camera.close()

    assert factory.calls == [("/dev/video7", cv2.CAP_V4L2)]
    assert capture.settings == {
        cv2.CAP_PROP_FRAME_WIDTH: 1344,
        cv2.CAP_PROP_FRAME_HEIGHT: 376,
        cv2.CAP_PROP_FPS: 30,
        cv2.CAP_PROP_BUFFERSIZE: 1,
    }
    assert capture.released
    for i, (frame, source) in enumerate(zip(got, frames)):
        grey = cv2.cvtColor(source, cv2.COLOR_BGR2GRAY)
        assert frame.index == i and not frame.rectified
        assert frame.left.shape == frame.right.shape == (376, 672) and frame.left.dtype == np.uint8
        np.testing.assert_array_equal(frame.left, grey[:, :672])
        np.testing.assert_array_equal(frame.right, grey[:, 672:])
    stamps = [f.t_ns for f in got]
    assert stamps == sorted(stamps)
    assert before - 1_000_000 <= stamps[0] and stamps[-1] <= after - 1_000_000
    assert camera.calibration.width == 672


def test_yuyv_and_grey_images_are_accepted(conf_path):
    yuyv = np.zeros((376, 1344, 2), np.uint8)
    yuyv[:, :672, 0] = 10
    yuyv[:, 672:, 0] = 200
    camera = make_camera(conf_path, Factory())
    left, right = camera.split(yuyv)
    assert left.max() == 10 and right.min() == 200
    left, right = camera.split(yuyv[:, :, 0])
    assert left.max() == 10 and right.min() == 200


def test_non_zed_device_is_refused_at_open(conf_path):
    capture = FakeCapture(size=(640, 480))
    camera = make_camera(conf_path, Factory(capture))
    with pytest.raises(
        ZedWrongImageError,
        match=r"/dev/video7 delivers 640x480 images, but a ZED in VGA gives"
        r" 1344x376.*is this device a ZED",
    ):
        camera.open()
    assert capture.released


def test_wrong_image_size_while_running_is_an_error(conf_path):
    capture = FakeCapture(frames=[np.zeros((480, 1280, 3), np.uint8)])
    camera = make_camera(conf_path, Factory(capture))
    camera.open()
    with pytest.raises(ZedWrongImageError, match="delivers 1280x480 images"):
        camera.read()


def test_missing_device_is_a_clear_error(conf_path):
    camera = make_camera(conf_path, Factory(None))
    with pytest.raises(ZedCameraError, match="cannot open the ZED at /dev/video7"):
        camera.open()
    with pytest.raises(RuntimeError, match="open"):
        camera.read()


def test_lost_device_is_reopened(conf_path):
    first = FakeCapture(frames=side_by_side_frames(1), fail_grab_at=())
    second = FakeCapture(frames=side_by_side_frames(2, seed=1))
    factory = Factory(first, None, second)
    camera = make_camera(conf_path, factory)
    camera.open()
    assert camera.read().index == 0
    assert camera.read() is None  # grab fails: released, re-open fails (device not back yet)
    assert first.released
    assert camera.read() is None  # re-open succeeds, no frame in this call
    frame = camera.read()
    assert frame is not None and frame.index == 1
    assert camera.reopens == 1 and len(factory.calls) == 3


def test_device_gone_for_good_raises_after_bounded_reopens(conf_path):
    factory = Factory(FakeCapture(frames=[]))
    camera = make_camera(conf_path, factory, max_reopen_failures=3)
    camera.open()
    assert camera.read() is None
    assert camera.read() is None
    with pytest.raises(ZedCameraError, match="is lost: 3 re-opens failed in a row"):
        camera.read()


def test_mode_and_calibration_are_checked(conf_path, tmp_path):
    with pytest.raises(ValueError, match="not a ZED mode"):
        ZedCamera(resolution="640x480", calibration_file=conf_path)
    with pytest.raises(ValueError, match=r"HD \(1280x720\) at \(15, 30, 60\) fps, not 100"):
        ZedCamera(resolution="HD", fps=100, calibration_file=conf_path)
    yaml_path = tmp_path / "stereo.yaml"
    save_stereo_calibration(yaml_path, StereoCalibration.ideal(1280, 720, 700.0, 0.12))
    with pytest.raises(StereoCalibrationError, match="calibrated for 1280x720, but the camera runs at 672x376"):
        ZedCamera(calibration_file=yaml_path)
    camera = ZedCamera(resolution="HD", fps=60, calibration_file=yaml_path, capture_factory=Factory())
    assert camera.calibration.K_left[0, 0] == 700.0
