"""Marker poses over time, and the tool-to-OOI offset (thesis P-V, docs/methods.md §7).

Pure computation on marker poses in the camera frame (``T_cam_marker``), whatever
detected them (``drivers/aruco_markers.py`` on the machine): a per-marker average over
frames (:class:`MarkerPoseAverager`) and the tool / OOI state with the offset that
vision-aided positioning drives to zero (:class:`TargetEstimator`, whose ``to_message`` is
the Zenoh ``target`` message).  Observations are duck-typed: anything with ``id`` and
``T_cam_marker`` (and optionally ``ambiguous`` / ``T_cam_marker_alternative``, the other
solution of a planar marker's pose), or a mapping ``id -> T_cam_marker``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import ItemsView, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from core.se3 import check_rigid_transform, quat_from_matrix, transform_inverse


def _finite_matrix(value: npt.ArrayLike, name: str, shape: tuple[int, ...]) -> npt.NDArray[np.float64]:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a {shape} array of numbers, got {value!r}") from exc
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


def _check_transform(T: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    return check_rigid_transform(_finite_matrix(T, name, (4, 4)), name)


def _poses_by_id(poses: Iterable[Any] | Mapping[int, npt.ArrayLike], what: str) -> dict[int, npt.NDArray[np.float64]]:
    """``{id: T_cam_marker}`` from a list of observations or a mapping id -> 4x4."""
    items: ItemsView[int, npt.ArrayLike] | list[tuple[Any, Any]]
    if isinstance(poses, Mapping):
        items = poses.items()
    else:
        items = []
        for o in poses:
            if not (hasattr(o, "id") and hasattr(o, "T_cam_marker")):
                raise ValueError(
                    f"{what} takes marker observations (with .id and .T_cam_marker) or a mapping "
                    f"id -> T_cam_marker, got {o!r}"
                )
            items.append((o.id, o.T_cam_marker))
    return {int(i): _check_transform(T, f"T_cam_marker of marker {i}") for i, T in items}


def _mean_pose(Ts: Sequence[npt.NDArray[np.float64]]) -> npt.NDArray[np.float64]:
    out = np.eye(4)
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    # Rotation.mean is Markley's quaternion average (sign-invariant, the chordal L2 mean).
    out[:3, :3] = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts])).mean().as_matrix()
    return out


class MarkerPoseAverager:
    """Per-marker average of the last ``window`` frames' poses.

    A marker's window restarts when the marker is missing from a frame (id loss) or when its
    new pose is more than ``jump_position_m`` / ``jump_angle_rad`` from the current average (a
    real move, or a flip of an ambiguous pose, must not be smeared into the old one).  An
    ambiguous observation contributes whichever of its two IPPE poses is nearer the current
    average in rotation (temporal disambiguation of the planar flip; counted in
    ``flips_resolved``), so that a flip neither restarts the window nor enters it.
    """

    def __init__(
        self, window: int = 10, *, jump_position_m: float = 0.05, jump_angle_rad: float = math.radians(10.0)
    ) -> None:
        if not isinstance(window, (int, np.integer)) or isinstance(window, bool) or window < 1:
            raise ValueError(f"window must be an integer number of frames >= 1, got {window!r}")
        for name, value in (("jump_position_m", jump_position_m), ("jump_angle_rad", jump_angle_rad)):
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive, finite threshold, got {value!r}")
        self.window = int(window)
        self.jump_position_m = float(jump_position_m)
        self.jump_angle_rad = float(jump_angle_rad)
        self._history: dict[int, deque[npt.NDArray[np.float64]]] = {}
        self._average: dict[int, npt.NDArray[np.float64]] = {}
        self.resets = 0  # windows restarted by a jump (not by id loss)
        self.flips_resolved = 0

    def update(self, poses: Iterable[Any] | Mapping[int, npt.ArrayLike]) -> dict[int, npt.NDArray[np.float64]]:
        """Add one frame's poses; returns the averaged ``T_cam_marker`` of each marker in it."""
        if not isinstance(poses, Mapping):
            poses = list(poses)
        frame = _poses_by_id(poses, "MarkerPoseAverager.update")
        alternatives = (
            {}
            if isinstance(poses, Mapping)
            else {
                o.id: o.T_cam_marker_alternative
                for o in poses
                if getattr(o, "ambiguous", False) and getattr(o, "T_cam_marker_alternative", None) is not None
            }
        )
        for lost in set(self._history) - set(frame):
            del self._history[lost]
            del self._average[lost]
        for marker_id, T in frame.items():
            alternative = alternatives.get(marker_id)
            if alternative is not None and marker_id in self._average:
                average = self._average[marker_id]
                alternative = _check_transform(alternative, f"T_cam_marker_alternative of marker {marker_id}")
                if _rotation_angle(average, alternative) < _rotation_angle(average, T):
                    T = alternative
                    self.flips_resolved += 1
            history = self._history.get(marker_id)
            if history is not None and self._jumped(self._average[marker_id], T):
                history = None
                self.resets += 1
            if history is None:
                history = self._history[marker_id] = deque(maxlen=self.window)
            history.append(T)
            self._average[marker_id] = _mean_pose(history)
        return {i: self._average[i].copy() for i in sorted(frame)}

    def count(self, marker_id: int) -> int:
        """Frames in ``marker_id``'s current window (0 when not tracked)."""
        history = self._history.get(int(marker_id))
        return 0 if history is None else len(history)

    def reset(self) -> None:
        self._history.clear()
        self._average.clear()

    def _jumped(self, average: npt.NDArray[np.float64], T: npt.NDArray[np.float64]) -> bool:
        return (
            float(np.linalg.norm(T[:3, 3] - average[:3, 3])) > self.jump_position_m
            or _rotation_angle(average, T) > self.jump_angle_rad
        )


def _rotation_angle(Ta: npt.NDArray[np.float64], Tb: npt.NDArray[np.float64]) -> float:
    cos_angle = (np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, cos_angle)))


@dataclass(frozen=True)
class MarkerTrack:
    """The latest pose of one configured marker: None when never seen; ``valid`` when seen
    within the estimator's ``max_age_ns``; ``age_ns`` since it was last seen."""

    id: int
    T_cam_marker: npt.NDArray[np.float64] | None
    valid: bool
    age_ns: int | None


@dataclass(frozen=True)
class TargetState:
    """Tool and OOI in the camera frame and the tool→OOI offset.

    ``T_cam_ooi``: the OOI's pose — its one marker, or with several markers their mean pose
    (the thesis positions the tool in the middle of three markers, P-V).  ``T_tool_ooi`` maps
    OOI coordinates into the tool frame; ``offset_cam`` = p_ooi - p_tool in ``cam`` and
    ``offset_tool`` the same vector in the tool frame (``T_tool_ooi``'s translation).  Those
    are None until tool and every OOI marker have been seen; ``valid`` when all of them are
    valid now.
    """

    t_ns: int
    tool: MarkerTrack
    ooi: tuple[MarkerTrack, ...]
    T_cam_ooi: npt.NDArray[np.float64] | None
    T_tool_ooi: npt.NDArray[np.float64] | None
    offset_cam: npt.NDArray[np.float64] | None
    offset_tool: npt.NDArray[np.float64] | None
    distance_m: float | None
    valid: bool


def _pose_fields(T: npt.NDArray[np.float64] | None) -> tuple[list[float] | None, list[float] | None]:
    if T is None:
        return None, None
    return [float(x) for x in T[:3, 3]], [float(x) for x in quat_from_matrix(T[:3, :3])]


class TargetEstimator:
    """Keeps the latest tool and OOI marker poses (camera frame) and derives the offset.

    ``update(t_ns, poses)`` takes one frame's poses (observations, or averaged
    ``{id: T_cam_marker}`` from :class:`MarkerPoseAverager`) stamped with the frame's
    acquisition time; ``state(t_ns)`` / ``to_message(t_ns)`` judge validity at ``t_ns``: a
    marker is valid while its last sighting is at most ``max_age_ns`` old.
    """

    def __init__(self, tool_id: int, ooi_ids: Sequence[int], *, max_age_ns: int = 200_000_000) -> None:
        ooi_ids = [int(i) for i in ooi_ids]
        if not ooi_ids:
            raise ValueError("ooi_ids must name at least one OOI marker id")
        if len(set(ooi_ids)) != len(ooi_ids):
            raise ValueError(f"ooi_ids must not repeat an id, got {ooi_ids}")
        if int(tool_id) in ooi_ids:
            raise ValueError(f"the tool marker id {tool_id} is also listed among the OOI ids {ooi_ids}")
        if int(max_age_ns) <= 0:
            raise ValueError(f"max_age_ns must be a positive number of nanoseconds, got {max_age_ns!r}")
        self.tool_id = int(tool_id)
        self.ooi_ids = tuple(ooi_ids)
        self.max_age_ns = int(max_age_ns)
        self._last: dict[int, tuple[int, npt.NDArray[np.float64]]] = {}

    def update(self, t_ns: int, poses: Iterable[Any] | Mapping[int, npt.ArrayLike]) -> TargetState:
        t_ns = int(t_ns)
        for marker_id, T in _poses_by_id(poses, "TargetEstimator.update").items():
            if marker_id == self.tool_id or marker_id in self.ooi_ids:
                previous = self._last.get(marker_id)
                if previous is not None and t_ns < previous[0]:
                    raise ValueError(
                        f"marker {marker_id}: frame time {t_ns} ns is older than its last sighting at {previous[0]} ns"
                    )
                self._last[marker_id] = (t_ns, T)
        return self.state(t_ns)

    def state(self, t_ns: int) -> TargetState:
        t_ns = int(t_ns)
        tool = self._track(self.tool_id, t_ns)
        ooi = tuple(self._track(i, t_ns) for i in self.ooi_ids)
        T_cam_ooi = T_tool_ooi = offset_cam = offset_tool = distance = None
        ooi_poses = [o.T_cam_marker for o in ooi if o.T_cam_marker is not None]  # all of them, inside the if
        if tool.T_cam_marker is not None and all(o.T_cam_marker is not None for o in ooi):
            T_cam_ooi = _mean_pose(ooi_poses) if len(ooi) > 1 else ooi_poses[0].copy()
            T_tool_ooi = transform_inverse(tool.T_cam_marker) @ T_cam_ooi
            offset_cam = T_cam_ooi[:3, 3] - tool.T_cam_marker[:3, 3]
            offset_tool = T_tool_ooi[:3, 3].copy()
            distance = float(np.linalg.norm(offset_cam))
        valid = tool.valid and all(o.valid for o in ooi)
        return TargetState(t_ns, tool, ooi, T_cam_ooi, T_tool_ooi, offset_cam, offset_tool, distance, valid)

    def to_message(self, t_ns: int) -> dict[str, Any]:
        """The Zenoh ``target`` message (docs/architecture.md): plain JSON types, positions in m in ``cam``,
        quaternions [w, x, y, z]; fields of a marker never seen are null."""
        s = self.state(t_ns)

        def marker(track: MarkerTrack) -> dict[str, Any]:
            position, quaternion = _pose_fields(track.T_cam_marker)
            return {
                "id": track.id,
                "position": position,
                "quaternion": quaternion,
                "valid": track.valid,
                "age_ms": None if track.age_ns is None else track.age_ns / 1e6,
            }

        position, quaternion = _pose_fields(s.T_cam_ooi)
        return {
            "t_ns": s.t_ns,
            "frame": "cam",
            "tool": marker(s.tool),
            "ooi": [marker(o) for o in s.ooi],
            "offset": {
                "position": None if s.offset_cam is None else [float(x) for x in s.offset_cam],
                "position_tool": None if s.offset_tool is None else [float(x) for x in s.offset_tool],
                "distance_m": s.distance_m,
                "ooi_position": position,
                "ooi_quaternion": quaternion,
            },
            "valid": s.valid,
        }

    def _track(self, marker_id: int, t_ns: int) -> MarkerTrack:
        last = self._last.get(marker_id)
        if last is None:
            return MarkerTrack(marker_id, None, False, None)
        seen_ns, T = last
        age = t_ns - seen_ns
        if age < 0:
            raise ValueError(f"state asked at {t_ns} ns, before marker {marker_id} was seen at {seen_ns} ns")
        return MarkerTrack(marker_id, T.copy(), age <= self.max_age_ns, age)
