"""Stereo image sequences in the EuRoC MAV layout: record them and play them back.

The layout (ASL dataset format, as the EuRoC MAV sequences ship it)::

    <root>/mav0/cam0/data/<t_ns>.png      left images, 8-bit grey
    <root>/mav0/cam0/data.csv             "#timestamp [ns],filename" then one row per image
    <root>/mav0/cam0/sensor.yaml          intrinsics, distortion, T_BS (camera in body frame)
    <root>/mav0/cam1/...                  the same for the right camera

``sensor.yaml`` holds ``sensor_type``, ``comment``, ``T_BS: {cols, rows, data}``,
``rate_hz``, ``resolution: [w, h]``, ``camera_model: pinhole``, ``intrinsics: [fu, fv,
cu, cv]``, ``distortion_model: radial-tangential`` and ``distortion_coefficients: [k1, k2,
p1, p2]``.  The stereo extrinsics are not stored directly: they follow from the two
``T_BS`` (``T_cam1_cam0 = inv(T_BS1) · T_BS0``, i.e. OpenCV's ``R``, ``T``).

:class:`EurocWriter` records :class:`StereoFrame` s (the VO tools replay them);
:class:`EurocSequence` is a :class:`~drivers.stereo_types.StereoCamera` over such a folder, ours or a real EuRoC
sequence.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import yaml

from core.se3 import rigid_transform_problem
from drivers.base import DriverContext
from drivers.stereo_types import CameraConfig, StereoCalibration, StereoCalibrationError, StereoCamera, StereoFrame

CAMERAS = ("cam0", "cam1")
DATA_CSV_HEADER = "#timestamp [ns],filename"


class EurocSequenceError(ValueError):
    """A EuRoC folder is unusable; the message names the file and what was wrong."""


# -- sensor.yaml ---------------------------------------------------------------------------


def _transform_from_R_T(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(T, dtype=float).reshape(3)
    return M


def _invert_transform(M: np.ndarray) -> np.ndarray:
    R = M[:3, :3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ M[:3, 3]
    return inv


def _distortion_for_file(D: np.ndarray) -> list[float]:
    # EuRoC's radial-tangential model has four coefficients; k3 and the rational terms are
    # kept only when non-zero, so that a ZED/OAK-D calibration survives a recording.
    D = np.asarray(D, dtype=float).reshape(-1)
    if D.size > 4 and np.any(D[4:] != 0.0):
        return [float(v) for v in D]
    return [float(v) for v in D[:4]]


def _format_list(values) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def _yaml_scalar(text: str) -> str:
    # EuRoC writes the comment bare; quote it only when YAML would misread it (a ':' or '#').
    dumped = yaml.safe_dump(str(text), width=1_000_000).rstrip()
    return dumped[:-4].rstrip() if dumped.endswith("\n...") else dumped


def sensor_yaml_text(
    comment: str, T_BS: np.ndarray, rate_hz: float, width: int, height: int, K: np.ndarray, D: np.ndarray
) -> str:
    """A camera's ``sensor.yaml`` exactly in EuRoC's form (``%YAML:1.0`` header included)."""
    rows = [", ".join(repr(float(v)) for v in T_BS[i]) for i in range(4)]
    data = ",\n         ".join(rows)
    rate = int(rate_hz) if float(rate_hz).is_integer() else float(rate_hz)
    return (
        "%YAML:1.0\n"
        "# General sensor definitions.\n"
        "sensor_type: camera\n"
        f"comment: {_yaml_scalar(comment)}\n"
        "\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        "T_BS:\n"
        "  cols: 4\n"
        "  rows: 4\n"
        f"  data: [{data}]\n"
        "\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {rate}\n"
        f"resolution: [{int(width)}, {int(height)}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: {_format_list([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])} #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\n"
        f"distortion_coefficients: {_format_list(_distortion_for_file(D))}\n"
    )


def _load_yaml_document(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as exc:
        raise EurocSequenceError(f"{path}: cannot read ({exc.strerror})") from exc
    # OpenCV's FileStorage writes "%YAML:1.0", which is not a valid YAML directive for PyYAML.
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines = lines[1:]
        if lines and lines[0].strip() == "---":
            lines = lines[1:]
    try:
        doc = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as exc:
        raise EurocSequenceError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(doc, dict):
        raise EurocSequenceError(f"{path}: expected a mapping of sensor keys, got {type(doc).__name__}")
    return doc


def _numbers(path: Path, doc: dict, key: str, count: int | tuple[int, ...]) -> np.ndarray:
    if key not in doc:
        raise EurocSequenceError(f"{path}: missing key '{key}'")
    counts = (count,) if isinstance(count, int) else count
    try:
        values = np.asarray(doc[key], dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise EurocSequenceError(f"{path}: '{key}' must be a list of numbers, got {doc[key]!r}") from exc
    if values.size not in counts or not np.all(np.isfinite(values)):
        raise EurocSequenceError(
            f"{path}: '{key}' must hold {' or '.join(map(str, counts))} finite numbers, got {doc[key]!r}"
        )
    return values


def read_sensor_yaml(path: str | os.PathLike) -> dict:
    """One camera's ``sensor.yaml`` → ``{T_BS (4x4), K (3x3), D, width, height, rate_hz}``."""
    path = Path(path)
    doc = _load_yaml_document(path)
    model = doc.get("camera_model", "pinhole")
    if model != "pinhole":
        raise EurocSequenceError(f"{path}: camera_model '{model}' is not supported (expected pinhole)")
    dist_model = doc.get("distortion_model", "radial-tangential")
    if dist_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise EurocSequenceError(
            f"{path}: distortion_model '{dist_model}' is not supported (expected radial-tangential)"
        )
    T_BS_block = doc.get("T_BS")
    if not isinstance(T_BS_block, dict):
        raise EurocSequenceError(f"{path}: missing key 'T_BS' (a mapping with cols, rows, data)")
    if T_BS_block.get("rows") != 4 or T_BS_block.get("cols") != 4:
        raise EurocSequenceError(
            f"{path}: 'T_BS' must be 4 rows x 4 cols, got rows={T_BS_block.get('rows')} cols={T_BS_block.get('cols')}"
        )
    T_BS = _numbers(path, T_BS_block, "data", 16).reshape(4, 4)
    problem = rigid_transform_problem(T_BS)
    if problem is not None:
        raise EurocSequenceError(f"{path}: 'T_BS' is not a rigid transform ({problem})")
    fu, fv, cu, cv = _numbers(path, doc, "intrinsics", 4)
    D = _numbers(path, doc, "distortion_coefficients", (4, 5, 8))
    width, height = _numbers(path, doc, "resolution", 2)
    if width <= 0 or height <= 0 or not float(width).is_integer() or not float(height).is_integer():
        raise EurocSequenceError(
            f"{path}: 'resolution' must be two positive integers [w, h], got {doc['resolution']!r}"
        )
    rate_hz = float(_numbers(path, doc, "rate_hz", 1)[0]) if "rate_hz" in doc else 0.0
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return {"T_BS": T_BS, "K": K, "D": D, "width": int(width), "height": int(height), "rate_hz": rate_hz}


def read_euroc_calibration(mav0: str | os.PathLike) -> StereoCalibration:
    """The stereo calibration held by ``mav0/cam0/sensor.yaml`` and ``mav0/cam1/sensor.yaml``."""
    mav0 = Path(mav0)
    left = read_sensor_yaml(mav0 / "cam0" / "sensor.yaml")
    right = read_sensor_yaml(mav0 / "cam1" / "sensor.yaml")
    if (left["width"], left["height"]) != (right["width"], right["height"]):
        raise EurocSequenceError(
            f"{mav0}: cam0 resolution {left['width']}x{left['height']} differs from cam1"
            f" {right['width']}x{right['height']}"
        )
    T_cam1_cam0 = _invert_transform(right["T_BS"]) @ left["T_BS"]
    try:
        return StereoCalibration(
            left["width"],
            left["height"],
            left["K"],
            left["D"],
            right["K"],
            right["D"],
            T_cam1_cam0[:3, :3],
            T_cam1_cam0[:3, 3],
            T_body_left=left["T_BS"],
        )
    except StereoCalibrationError as exc:
        raise EurocSequenceError(f"{mav0}: cam0/cam1 sensor.yaml give an unusable stereo calibration: {exc}") from exc


def is_rectified_rig(calib: StereoCalibration, tol: float = 1e-9) -> bool:
    """True when the calibration describes an already rectified pair (identical K, no
    distortion, no rotation, baseline along x): then the images need no rectification."""
    return (
        np.allclose(calib.K_left, calib.K_right, atol=tol)
        and not np.any(np.abs(calib.D_left) > tol)
        and not np.any(np.abs(calib.D_right) > tol)
        and np.allclose(calib.R, np.eye(3), atol=tol)
        and abs(calib.T[1]) <= tol
        and abs(calib.T[2]) <= tol
        and calib.T[0] < 0
    )


# -- data.csv ------------------------------------------------------------------------------


def read_data_csv(path: Path) -> list[tuple[int, str]]:
    """``(t_ns, filename)`` rows of a camera's ``data.csv``; stamps must strictly increase."""
    try:
        handle = path.open(newline="")
    except OSError as exc:
        raise EurocSequenceError(f"{path}: cannot read ({exc.strerror})") from exc
    rows: list[tuple[int, str]] = []
    with handle:
        for line_no, fields in enumerate(csv.reader(handle), start=1):
            if not fields or not "".join(fields).strip() or fields[0].lstrip().startswith("#"):
                continue
            if len(fields) < 2:
                raise EurocSequenceError(f"{path}:{line_no}: expected 'timestamp,filename', got {','.join(fields)!r}")
            try:
                t_ns = int(fields[0].strip())
            except ValueError as exc:
                raise EurocSequenceError(
                    f"{path}:{line_no}: timestamp {fields[0].strip()!r} is not an integer number of nanoseconds"
                ) from exc
            if rows and t_ns <= rows[-1][0]:
                raise EurocSequenceError(f"{path}:{line_no}: timestamps not increasing ({t_ns} after {rows[-1][0]})")
            rows.append((t_ns, fields[1].strip()))
    return rows


def _mav0_folder(path: Path) -> Path:
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" and path.is_dir():
        return path
    raise EurocSequenceError(f"{path}: no EuRoC sequence here (expected a 'mav0' folder with cam0/ and cam1/)")


# -- writer --------------------------------------------------------------------------------


class EurocWriter:
    """Records stereo frames as a EuRoC sequence under ``out_dir`` (created if missing).

    ``calibration`` must describe the images as written: pass the rectified rig's
    calibration when writing rectified frames.  Both ``sensor.yaml`` are written at once
    and ``data.csv`` rows are flushed per frame, so an interrupted recording stays readable.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        calibration: StereoCalibration,
        rate_hz: float,
        comment: str = "hdlr-gateway stereo recording",
    ) -> None:
        if not np.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        self.out_dir = Path(out_dir)
        self.mav0 = self.out_dir / "mav0"
        self.calibration = calibration
        self.rate_hz = float(rate_hz)
        self.frames_written = 0
        self._last_t_ns: int | None = None
        T_BS0 = calibration.T_body_left
        # T_body_right = T_body_left · T_left_right, with T_right_left = [R | T].
        T_BS1 = T_BS0 @ _invert_transform(_transform_from_R_T(calibration.R, calibration.T))
        intrinsics = (
            (T_BS0, calibration.K_left, calibration.D_left),
            (T_BS1, calibration.K_right, calibration.D_right),
        )
        self._csv_files = []
        for cam, (T_BS, K, D) in zip(CAMERAS, intrinsics):
            cam_dir = self.mav0 / cam
            (cam_dir / "data").mkdir(parents=True, exist_ok=True)
            (cam_dir / "sensor.yaml").write_text(
                sensor_yaml_text(
                    f"{comment} {cam} ({'left' if cam == 'cam0' else 'right'})",
                    T_BS,
                    self.rate_hz,
                    calibration.width,
                    calibration.height,
                    K,
                    D,
                )
            )
            handle = (cam_dir / "data.csv").open("w", newline="")
            handle.write(DATA_CSV_HEADER + "\n")
            handle.flush()
            self._csv_files.append(handle)

    def write(self, frame: StereoFrame) -> None:
        import cv2

        if not self._csv_files:
            raise RuntimeError(f"EurocWriter({self.out_dir}) is closed")
        t_ns = int(frame.t_ns)
        if self._last_t_ns is not None and t_ns <= self._last_t_ns:
            raise ValueError(f"frame timestamps must increase: {t_ns} ns after {self._last_t_ns} ns")
        expected = (int(self.calibration.height), int(self.calibration.width))
        images = (frame.left, frame.right)
        for side, image in zip(("left", "right"), images):
            image = np.asarray(image)
            if image.dtype != np.uint8 or image.shape != expected:
                raise ValueError(
                    f"{side} image must be uint8 grey of shape {expected} (the calibration's"
                    f" {self.calibration.width}x{self.calibration.height}), got {image.dtype} {image.shape}"
                )
        filename = f"{t_ns}.png"
        for cam, image, handle in zip(CAMERAS, images, self._csv_files):
            target = self.mav0 / cam / "data" / filename
            if not cv2.imwrite(str(target), np.ascontiguousarray(image)):
                raise OSError(f"{target}: could not write the image")
            handle.write(f"{t_ns},{filename}\n")
            handle.flush()
        self._last_t_ns = t_ns
        self.frames_written += 1

    def close(self) -> None:
        for handle in self._csv_files:
            handle.close()
        self._csv_files = []

    def __enter__(self) -> EurocWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


# -- reader --------------------------------------------------------------------------------


class EurocSequenceConfig(CameraConfig):
    """``camera: {type: euroc, sequence: DIR}``: a recorded sequence in EuRoC layout."""

    sequence: str  # the folder (mav0/ inside, or mav0 itself)


class EurocSequence(StereoCamera):
    """A :class:`StereoCamera` playing a EuRoC folder (``path`` is the root or its ``mav0``).

    Left and right images are paired by equal timestamp; images present in one camera only
    are skipped (counted in ``unpaired``).  The calibration comes from the two
    ``sensor.yaml`` unless given.  Frames are flagged ``rectified`` when the calibration is
    an already rectified rig.  ``read`` returns ``None`` after the last pair.
    """

    def __init__(self, path: str | os.PathLike, calibration: StereoCalibration | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise EurocSequenceError(f"{self.path}: no such folder")
        self.mav0 = _mav0_folder(self.path)
        for cam in CAMERAS:
            if not (self.mav0 / cam / "data").is_dir():
                raise EurocSequenceError(f"{self.mav0 / cam / 'data'}: missing image folder")
        self.calibration = calibration if calibration is not None else read_euroc_calibration(self.mav0)
        left_rows = read_data_csv(self.mav0 / "cam0" / "data.csv")
        right_rows = dict(read_data_csv(self.mav0 / "cam1" / "data.csv"))
        self._pairs = [(t_ns, name, right_rows[t_ns]) for t_ns, name in left_rows if t_ns in right_rows]
        self.unpaired = len(left_rows) + len(right_rows) - 2 * len(self._pairs)
        if not self._pairs:
            raise EurocSequenceError(
                f"{self.mav0}: no cam0/cam1 image pairs with equal timestamps"
                f" ({len(left_rows)} left, {len(right_rows)} right images listed)"
            )
        self._rectified = is_rectified_rig(self.calibration)
        self._cursor: int | None = None
        spacing = np.diff([t for t, _, _ in self._pairs])
        self.fps = float(1e9 / np.median(spacing)) if len(spacing) else 20.0

    Config = EurocSequenceConfig
    live_clock = False

    @classmethod
    def from_config(cls, config: EurocSequenceConfig, ctx: DriverContext) -> EurocSequence:
        return cls(config.sequence)

    def __len__(self) -> int:
        return len(self._pairs)

    @property
    def timestamps_ns(self) -> list[int]:
        return [t_ns for t_ns, _, _ in self._pairs]

    def open(self) -> None:
        self._cursor = 0

    def _load(self, cam: str, name: str):
        import cv2

        image_path = self.mav0 / cam / "data" / name
        image = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise EurocSequenceError(f"{image_path}: missing or unreadable image")
        return image

    def read(self) -> StereoFrame | None:
        if self._cursor is None:
            raise RuntimeError(f"EurocSequence({self.path}): call open() before read()")
        if self._cursor >= len(self._pairs):
            return None
        t_ns, left_name, right_name = self._pairs[self._cursor]
        left = self._load("cam0", left_name)
        right = self._load("cam1", right_name)
        if left.shape != right.shape:
            raise EurocSequenceError(
                f"{self.mav0}: images at {t_ns} ns differ in size: cam0 {left.shape[1]}x"
                f"{left.shape[0]}, cam1 {right.shape[1]}x{right.shape[0]}"
            )
        expected = (int(self.calibration.height), int(self.calibration.width))
        if left.shape != expected:
            raise EurocSequenceError(
                f"{self.mav0}: images at {t_ns} ns are {left.shape[1]}x{left.shape[0]} but the"
                f" calibration is {self.calibration.width}x{self.calibration.height}"
            )
        frame = StereoFrame(t_ns=t_ns, left=left, right=right, index=self._cursor, rectified=self._rectified)
        self._cursor += 1
        return frame

    def close(self) -> None:
        self._cursor = None

    def __enter__(self) -> EurocSequence:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
