"""Files of the calibration workflow (docs/methods.md §6, P-III): pose trajectories, joint
readings and the extrinsics YAML that ``sources.<name>.extrinsics.file`` loads.

* TUM trajectories, one pose a line: ``timestamp tx ty tz qx qy qz qw`` (the TUM RGB-D
  benchmark's order, scalar last; inside the code quaternions are w-x-y-z).  ``#`` starts a
  comment.
* Joint readings as CSV: a header ``t,<joint>,<joint>,...`` then one row per reading.
* The extrinsics YAML: ``T_tcp_sensor`` and ``T_base_world`` as 4x4 nested lists (what
  :func:`gateway.config.extrinsics_from_calibration` reads), the same as position +
  quaternion, the time offset, residual statistics, ``epsilon_calib`` (P-IV §3.4), the
  method, the kind, the date, sha256 digests of the inputs, uncertainty, deflection and
  warnings.

Every reader raises :class:`CalibrationFileError` naming the file, the line and what was
wrong; writers go through a temporary file in the same directory and a rename, so a
failure never leaves a half-written file behind.
"""

from __future__ import annotations

import datetime
import hashlib
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from core.calibration.trajectory import CalibrationInputError, CalibrationResult, PoseTrajectory
from core.se3 import pose_from_transform, transform_from_pose

KINDS = ("eye-in-hand", "eye-to-hand")


class CalibrationFileError(ValueError):
    """A calibration input or output file is unreadable or malformed; the message names it."""


# -- atomic writes ----------------------------------------------------------------------


def fsync_dir(directory: str | Path) -> None:
    """Make a rename in ``directory`` durable (the directory entry itself is data too)."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path``: a temporary file beside it, fsync, rename over ``path``,
    fsync of the directory -- after a power cut the file is the old one or the new one,
    never a torn or empty one."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(directory)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def sha256_of(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# -- TUM trajectories -------------------------------------------------------------------


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except OSError as exc:
        raise CalibrationFileError(f"{path}: cannot read the file: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise CalibrationFileError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def read_tum(path: str | Path, name: str | None = None) -> PoseTrajectory:
    """A TUM file as a :class:`PoseTrajectory` (quaternions need not be exactly unit)."""
    path = Path(path)
    stamps: list[float] = []
    rows: list[list[float]] = []
    for number, raw in enumerate(_read_lines(path), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise CalibrationFileError(
                f"{path}:{number}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', "
                f"got {len(fields)}: {raw.strip()[:80]!r}"
            )
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise CalibrationFileError(f"{path}:{number}: not a number in {raw.strip()[:80]!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise CalibrationFileError(f"{path}:{number}: NaN or infinite value in {raw.strip()[:80]!r}")
        qnorm = math.sqrt(sum(v * v for v in values[4:]))
        if abs(qnorm - 1.0) > 1e-3:
            raise CalibrationFileError(
                f"{path}:{number}: quaternion (qx qy qz qw) has norm {qnorm:.6f}, expected a unit quaternion"
            )
        if stamps and values[0] <= stamps[-1]:
            raise CalibrationFileError(
                f"{path}:{number}: time stamp {values[0]!r} does not increase (previous {stamps[-1]!r})"
            )
        stamps.append(values[0])
        rows.append(values[1:])
    if not rows:
        raise CalibrationFileError(f"{path}: no poses in the file")
    data = np.asarray(rows)
    quat_wxyz = data[:, [6, 3, 4, 5]]
    T = transform_from_pose(data[:, :3], quat_wxyz)
    try:
        return PoseTrajectory(np.asarray(stamps), T, name or path.name)
    except CalibrationInputError as exc:
        raise CalibrationFileError(f"{path}: {exc}") from None


def format_tum(t: np.ndarray, T: np.ndarray, header: Iterable[str] = ()) -> str:
    t = np.asarray(t, float)
    T = np.asarray(T, float)
    if t.ndim != 1 or T.shape != (len(t), 4, 4):
        raise ValueError(f"TUM: expected t (N,) and T (N, 4, 4), got {t.shape} and {T.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(T))):
        raise ValueError("TUM: time stamps and poses must be finite")
    p, q = pose_from_transform(T)
    lines = [f"# {h}" for h in header]
    lines.append("# timestamp tx ty tz qx qy qz qw")
    for ti, pi, qi in zip(t, p, q):
        lines.append(f"{ti:.9f} {pi[0]:.9f} {pi[1]:.9f} {pi[2]:.9f} {qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f} {qi[0]:.9f}")
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, t: np.ndarray, T: np.ndarray, header: Iterable[str] = ()) -> Path:
    return write_text_atomic(path, format_tum(t, T, header))


# -- joint readings (CSV) ---------------------------------------------------------------


def write_joints_csv(path: str | Path, t: np.ndarray, q: np.ndarray, names: Sequence[str]) -> Path:
    t = np.asarray(t, float)
    q = np.asarray(q, float)
    if t.ndim != 1 or q.ndim != 2 or q.shape != (len(t), len(names)):
        raise ValueError(f"joints CSV: expected t (N,) and q (N, {len(names)}), got {t.shape} and {q.shape}")
    lines = ["t," + ",".join(names)]
    lines += [f"{ti:.9f}," + ",".join(f"{v:.12g}" for v in row) for ti, row in zip(t, q)]
    return write_text_atomic(path, "\n".join(lines) + "\n")


def read_joints_csv(path: str | Path, n_joints: int | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(t (N,), q (N, n), joint names)``; ``n_joints`` checks the column count."""
    path = Path(path)
    lines = [(i, ln.strip()) for i, ln in enumerate(_read_lines(path), start=1)]
    lines = [(i, ln) for i, ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise CalibrationFileError(f"{path}: empty file; expected a header 't,<joint>,...' and rows")
    header_line, header = lines[0]
    names = [c.strip() for c in header.split(",")]
    if names[0] != "t" or len(names) < 2:
        raise CalibrationFileError(
            f"{path}:{header_line}: expected a header 't,<joint>,<joint>,...', got {header[:80]!r}"
        )
    names = names[1:]
    if n_joints is not None and len(names) != n_joints:
        raise CalibrationFileError(f"{path}:{header_line}: {len(names)} joint columns, the chain has {n_joints} joints")
    rows: list[list[float]] = []
    for number, line in lines[1:]:
        fields = line.split(",")
        if len(fields) != len(names) + 1:
            raise CalibrationFileError(f"{path}:{number}: expected {len(names) + 1} values, got {len(fields)}")
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise CalibrationFileError(f"{path}:{number}: not a number in {line[:80]!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise CalibrationFileError(f"{path}:{number}: NaN or infinite value in {line[:80]!r}")
        if rows and values[0] <= rows[-1][0]:
            raise CalibrationFileError(f"{path}:{number}: time stamp {values[0]!r} does not increase")
        rows.append(values)
    if not rows:
        raise CalibrationFileError(f"{path}: no joint readings after the header")
    data = np.asarray(rows)
    return data[:, 0].copy(), data[:, 1:].copy(), names


# -- the extrinsics YAML ----------------------------------------------------------------


def _pose_form(T: np.ndarray) -> dict[str, list[float]]:
    p, q = pose_from_transform(np.asarray(T, float))
    return {"position": [float(v) for v in p], "quaternion": [float(v) for v in q]}


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as plain YAML types."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    return value


def extrinsics_document(
    result: CalibrationResult,
    kind: str,
    inputs: dict[str, str | Path] | None = None,
    date: datetime.datetime | None = None,
) -> dict[str, Any]:
    """The YAML mapping of a calibration result (see the module docstring)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    digests = {}
    for label, path in (inputs or {}).items():
        digests[label] = {"file": str(path), "sha256": sha256_of(path)}
    when = (date or datetime.datetime.now(datetime.UTC)).isoformat(timespec="seconds")
    stats = result.residual_stats()
    eps = result.epsilon_calib
    return _plain(
        {
            "method": result.method,
            "kind": kind,
            "date": when,
            "T_tcp_sensor": np.asarray(result.T_tcp_sensor, float).tolist(),
            "T_base_world": np.asarray(result.T_base_world, float).tolist(),
            "tcp_sensor": _pose_form(result.T_tcp_sensor),
            "base_world": _pose_form(result.T_base_world),
            "time_offset_s": float(result.time_offset_s),
            "residuals": {k: (None if not math.isfinite(v) else v) for k, v in stats.items()},
            "epsilon_calib": None if not math.isfinite(eps) else eps,
            "outlier_poses": result.n_outliers,  # rejected by the method; epsilon_calib is over the rest
            "iterations": int(result.iterations),
            "converged": bool(result.converged),
            "inputs": digests,
            "uncertainty": dict(result.uncertainty),
            "deflection": dict(result.deflection),
            "warnings": list(result.warnings),
        }
    )


def write_extrinsics(
    path: str | Path, result: CalibrationResult, kind: str, inputs: dict[str, str | Path] | None = None
) -> Path:
    doc = extrinsics_document(result, kind, inputs)
    if doc["epsilon_calib"] is None:
        # The gateway's config requires a finite epsilon_calib; without residuals there is none.
        del doc["epsilon_calib"]
    header = (
        "# hdlr-gateway calibration result (docs/methods.md §6).  Load it with\n"
        "# sources.<name>.extrinsics.file: <this file>\n"
    )
    return write_text_atomic(path, header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def read_extrinsics(path: str | Path) -> dict[str, Any]:
    """The extrinsics YAML with ``T_tcp_sensor`` and ``T_base_world`` as 4x4 arrays, checked
    exactly as the gateway's config loader checks them."""
    from gateway.config import extrinsics_from_calibration

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise CalibrationFileError(f"{path}: cannot read the file: {exc.strerror}") from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise CalibrationFileError(f"{path}: not valid YAML: {exc}") from None
    try:
        extrinsics_from_calibration(doc)
    except ValueError as exc:
        raise CalibrationFileError(f"{path}: {exc}") from None
    doc = dict(doc)
    for key in ("T_tcp_sensor", "T_base_world"):
        doc[key] = np.asarray(doc[key], float)
    return doc
