"""The project's stereo calibration file (YAML), and the loader that accepts it or a ZED ``.conf``.

The YAML file holds one :class:`StereoCalibration`, OpenCV conventions throughout::

    # hdlr-gateway stereo calibration
    width: 672                     # pixels per eye
    height: 376
    K_left: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    D_left: [k1, k2, p1, p2, k3]   # OpenCV order; 4, 5 or 8 coefficients
    K_right: [[...], [...], [...]]
    D_right: [k1, k2, p1, p2, k3]
    R: [[...], [...], [...]]       # p_right = R · p_left + T
    T: [tx, ty, tz]                # metres; about [-baseline, 0, 0] for a side-by-side rig
    T_body_left: [[...] x 4]       # optional: the left camera in the rig's body frame (4x4)

Unknown keys are refused, so that a misspelt key is not silently ignored.

The factory calibration ``SN<serial>.conf`` (downloaded from calib.stereolabs.com, found in
``/usr/local/zed/settings/``) is an INI file::

    [LEFT_CAM_VGA]            # also _HD, _FHD, _2K; the same for RIGHT_CAM_<mode>
    fx=... fy=... cx=... cy=... k1=... k2=... p1=... p2=... k3=...
    [STEREO]
    Baseline=119.9            # mm, the right camera's x in the left camera's frame
    TY=... TZ=...             # mm (older files: TY_<mode>, TZ_<mode>)
    CV_VGA=... RX_VGA=... RZ_VGA=...   # Rodrigues vector (rx, cv, rz) per mode, radians

We read ``(Baseline, TY, TZ)`` and ``Rodrigues(RX, CV, RZ)`` together as the right camera's
pose in the left camera frame (``T_left_right``; the SDK calls it the left-to-right
"stereo transform"), and turn it into OpenCV's ``p_right = R p_left + T``:
``R = R_left_rightᵀ``, ``T = -R_left_rightᵀ · t_left_right`` (≈ ``[-baseline, 0, 0]``).
Stereolabs' own OpenCV sample passes ``(Baseline, TY, TZ)`` to ``stereoRectify`` unchanged,
which puts the right camera on the left; we do not copy that.
"""

from __future__ import annotations

import configparser
import os
import re
from pathlib import Path

import numpy as np
import yaml

from drivers.stereo_types import StereoCalibration, StereoCalibrationError

REQUIRED_KEYS = ("width", "height", "K_left", "D_left", "K_right", "D_right", "R", "T")
OPTIONAL_KEYS = ("T_body_left",)

#  ZED resolution modes: name → (width, height) of one eye.
ZED_RESOLUTIONS = {"VGA": (672, 376), "HD": (1280, 720), "FHD": (1920, 1080), "2K": (2208, 1242)}
_RESOLUTION_ALIASES = {"HD720": "HD", "HD1080": "FHD", "HD2K": "2K"}


def parse_resolution(resolution: str) -> tuple[str | None, int, int]:
    """``"672x376"``, ``"VGA"``, ``"HD720"`` … → (ZED mode name or None, width, height)."""
    text = str(resolution).strip().upper()
    text = _RESOLUTION_ALIASES.get(text, text)
    if text in ZED_RESOLUTIONS:
        return (text, *ZED_RESOLUTIONS[text])
    match = re.fullmatch(r"(\d+)\s*[X×]\s*(\d+)", text)
    if not match or int(match.group(1)) <= 0 or int(match.group(2)) <= 0:
        raise ValueError(f"resolution {resolution!r} is neither 'WIDTHxHEIGHT' nor one of {sorted(ZED_RESOLUTIONS)}")
    width, height = int(match.group(1)), int(match.group(2))
    mode = next((name for name, size in ZED_RESOLUTIONS.items() if size == (width, height)), None)
    return mode, width, height


def _matrix(path: Path, doc: dict, key: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        values = np.asarray(doc[key], dtype=float)
    except (TypeError, ValueError) as exc:
        raise StereoCalibrationError(f"{path}: '{key}' must be numbers of shape {shape}, got {doc[key]!r}") from exc
    if values.size != int(np.prod(shape)) or not np.all(np.isfinite(values)):
        raise StereoCalibrationError(
            f"{path}: '{key}' must be {int(np.prod(shape))} finite numbers (shape {shape}), got {doc[key]!r}"
        )
    return values.reshape(shape)


def _positive_int(path: Path, doc: dict, key: str) -> int:
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise StereoCalibrationError(f"{path}: '{key}' must be a positive integer (pixels), got {value!r}")
    return value


def load_stereo_calibration(path: str | os.PathLike) -> StereoCalibration:
    """Read the project's stereo calibration YAML (format in the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise StereoCalibrationError(f"{path}: cannot read the stereo calibration ({exc.strerror})") from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise StereoCalibrationError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(doc, dict):
        raise StereoCalibrationError(f"{path}: expected a mapping with keys {', '.join(REQUIRED_KEYS)}")
    missing = [key for key in REQUIRED_KEYS if key not in doc]
    if missing:
        raise StereoCalibrationError(f"{path}: missing key{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    unknown = sorted(set(doc) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise StereoCalibrationError(
            f"{path}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}"
            f" (expected {', '.join(REQUIRED_KEYS + OPTIONAL_KEYS)})"
        )
    D = {}
    for key in ("D_left", "D_right"):
        count = np.asarray(doc[key], dtype=object).size
        if count not in (4, 5, 8):
            raise StereoCalibrationError(
                f"{path}: '{key}' must hold 4, 5 or 8 coefficients (k1 k2 p1 p2 [k3 ...]), got {doc[key]!r}"
            )
        D[key] = _matrix(path, doc, key, (count,))
    T_body_left = _matrix(path, doc, "T_body_left", (4, 4)) if "T_body_left" in doc else np.eye(4)
    for key in ("K_left", "K_right"):
        K = _matrix(path, doc, key, (3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)) or np.any(K[1, 0] != 0):
            raise StereoCalibrationError(
                f"{path}: '{key}' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {doc[key]!r}"
            )
    try:
        return StereoCalibration(
            width=_positive_int(path, doc, "width"),
            height=_positive_int(path, doc, "height"),
            K_left=_matrix(path, doc, "K_left", (3, 3)),
            D_left=D["D_left"],
            K_right=_matrix(path, doc, "K_right", (3, 3)),
            D_right=D["D_right"],
            R=_matrix(path, doc, "R", (3, 3)),
            T=_matrix(path, doc, "T", (3,)),
            T_body_left=T_body_left,
        )
    except StereoCalibrationError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise StereoCalibrationError(f"{path}: {exc}") from exc


def save_stereo_calibration(path: str | os.PathLike, calib: StereoCalibration) -> None:
    """Write ``calib`` in the project's YAML format; floats keep full precision."""

    def rows(a: np.ndarray) -> list:
        return np.asarray(a, dtype=float).tolist()

    doc = {
        "width": int(calib.width),
        "height": int(calib.height),
        "K_left": rows(calib.K_left),
        "D_left": rows(calib.D_left),
        "K_right": rows(calib.K_right),
        "D_right": rows(calib.D_right),
        "R": rows(calib.R),
        "T": rows(calib.T),
        "T_body_left": rows(calib.T_body_left),
    }
    text = (
        "# hdlr-gateway stereo calibration: OpenCV conventions, p_right = R p_left + T (metres),\n"
        "# distortion k1 k2 p1 p2 k3; T_body_left = left camera in the rig's body frame.\n"
        + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
    )
    Path(path).write_text(text)


def _looks_like_zed_conf(path: Path) -> bool:
    if path.suffix.lower() == ".conf":
        return True
    try:
        head = path.read_text(errors="replace")[:4096]
    except OSError:
        return False
    return re.search(r"^\s*\[(LEFT_CAM_|STEREO\])", head, flags=re.IGNORECASE | re.MULTILINE) is not None


def load_calibration_file(path: str | os.PathLike, resolution: str | None = None) -> StereoCalibration:
    """A ZED factory ``SN<serial>.conf`` (at ``resolution``, VGA when None) or the project's YAML.

    For a YAML file, ``resolution`` (when given) must match the file's image size.
    """
    path = Path(path)
    if not path.is_file():
        raise StereoCalibrationError(f"{path}: no such calibration file")
    if _looks_like_zed_conf(path):
        return load_zed_conf(path, resolution if resolution is not None else "672x376")
    calib = load_stereo_calibration(path)
    if resolution is not None:
        try:
            _, width, height = parse_resolution(resolution)
        except ValueError as exc:
            raise StereoCalibrationError(f"{path}: {exc}") from exc
        if (width, height) != (calib.width, calib.height):
            raise StereoCalibrationError(
                f"{path}: calibrated for {calib.width}x{calib.height}, but the camera runs at {width}x{height}"
            )
    return calib


# -- factory calibration -------------------------------------------------------------------


def _section(parser: configparser.ConfigParser, path: Path, name: str) -> configparser.SectionProxy:
    # Section names are case-sensitive in configparser; the factory files are upper case but
    # hand-edited copies are not always.
    for section in parser.sections():
        if section.strip().upper() == name:
            return parser[section]
    raise StereoCalibrationError(f"{path}: missing section [{name}]")


def _value(path: Path, section: configparser.SectionProxy, key: str, default: float | None = None) -> float:
    raw = section.get(key.lower())
    if raw is None:
        if default is None:
            raise StereoCalibrationError(f"{path}: missing key '{key}' in [{section.name}]")
        return default
    try:
        value = float(raw)
    except ValueError as exc:
        raise StereoCalibrationError(f"{path}: [{section.name}] {key} = {raw!r} is not a number") from exc
    if not np.isfinite(value):
        raise StereoCalibrationError(f"{path}: [{section.name}] {key} = {raw!r} is not finite")
    return value


def _intrinsics(path: Path, section: configparser.SectionProxy) -> tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy = (_value(path, section, key) for key in ("fx", "fy", "cx", "cy"))
    if fx <= 0 or fy <= 0:
        raise StereoCalibrationError(f"{path}: [{section.name}] focal lengths must be positive, got fx={fx} fy={fy}")
    k1, k2 = _value(path, section, "k1"), _value(path, section, "k2")
    # Older factory files stop at k2; their p1, p2, k3 are zero by construction.
    p1, p2, k3 = (_value(path, section, key, 0.0) for key in ("p1", "p2", "k3"))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, np.array([k1, k2, p1, p2, k3])


def load_zed_conf(path: str | os.PathLike, resolution: str = "672x376") -> StereoCalibration:
    """The ZED factory calibration ``SN<serial>.conf`` at one resolution, in OpenCV form."""
    import cv2

    path = Path(path)
    try:
        mode, width, height = parse_resolution(resolution)
    except ValueError as exc:
        raise StereoCalibrationError(f"{path}: {exc}") from exc
    if mode is None:
        raise StereoCalibrationError(
            f"{path}: {width}x{height} is not a ZED resolution; the factory file covers"
            f" {', '.join(f'{m} {w}x{h}' for m, (w, h) in ZED_RESOLUTIONS.items())}"
        )
    parser = configparser.ConfigParser(interpolation=None, strict=False)
    try:
        with path.open() as handle:
            parser.read_file(handle)
    except OSError as exc:
        raise StereoCalibrationError(f"{path}: cannot read the ZED calibration ({exc.strerror})") from exc
    except configparser.Error as exc:
        raise StereoCalibrationError(f"{path}: not a ZED calibration file (INI): {exc}") from exc
    K_left, D_left = _intrinsics(path, _section(parser, path, f"LEFT_CAM_{mode}"))
    K_right, D_right = _intrinsics(path, _section(parser, path, f"RIGHT_CAM_{mode}"))
    stereo = _section(parser, path, "STEREO")
    baseline_mm = _value(path, stereo, "Baseline")
    if baseline_mm <= 0:
        raise StereoCalibrationError(f"{path}: [STEREO] Baseline must be positive (mm), got {baseline_mm}")
    ty_mm = _value(path, stereo, f"TY_{mode}", _value(path, stereo, "TY", 0.0))
    tz_mm = _value(path, stereo, f"TZ_{mode}", _value(path, stereo, "TZ", 0.0))
    rotation_vector = np.array(
        [_value(path, stereo, f"RX_{mode}"), _value(path, stereo, f"CV_{mode}"), _value(path, stereo, f"RZ_{mode}")]
    )
    R_left_right, _ = cv2.Rodrigues(rotation_vector)
    t_left_right = np.array([baseline_mm, ty_mm, tz_mm]) * 1e-3
    try:
        return StereoCalibration(
            width, height, K_left, D_left, K_right, D_right, R_left_right.T, -R_left_right.T @ t_left_right
        )
    except StereoCalibrationError as exc:
        raise StereoCalibrationError(f"{path}: {exc}") from exc
