"""ORB-SLAM3 stereo visual odometry (``pyorbslam3``, GPL-3.0, optional extra) in a watched worker.

The thesis's eye-in-hand estimate is ORB-SLAM2 Stereo on the boom-tip ZED camera (P-I, P-II,
P-IV; docs/methods.md §2 treats a lost VO as an unavailable source).  ORB-SLAM3 is its
successor.  The upstream library may call ``exit()`` (a vocabulary or settings it cannot
read) or crash (segfaults in its mapping threads), so it never runs in the caller's
process: a ``spawn`` worker owns the ``pyorbslam3.Slam``, frames go to it through a pipe,
and a watchdog waits at most ``frame_timeout_s`` for each answer.  When the worker dies or
hangs, :meth:`Orbslam3VO.track` returns ``LOST`` with a detail naming why, the worker is
restarted with exponential backoff, and once the new instance tracks, its poses are
re-anchored on the last good pose so ``T_vo_cam`` stays in the same ``vo`` frame.  The
camera's motion while no worker tracked is not observed: drift (the motion during the
gap) follows every restart.  The same re-anchoring is applied when ORB-SLAM3 itself starts
a new map after ``LOST`` (its new map's world is the first frame of that map).

Settings are written as an ORB-SLAM2-style stereo settings YAML (rectified pinhole, no
distortion, ``Camera.bf``, ``ORBextractor.nFeatures`` 2000 as in P-I) into a
temporary directory removed on :meth:`close`.
"""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import os
import shutil
import signal
import tempfile
import time
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from drivers.orb_vocabulary import check_vocabulary_file
from drivers.stereo_types import TrackingState, VoBackend, VoBackendConfig, VoResult, VoSetup

__all__ = ["Orbslam3VO", "Orbslam3Error", "orbslam3_settings", "write_settings"]

_RESTART_BACKOFF_S = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)
_LOG_TAIL_CHARS = 400


class Orbslam3Error(RuntimeError):
    """The ORB-SLAM3 worker could not be started; the message names why."""


def _check_intrinsics(K, baseline_m: float, width: int, height: int) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or K[1, 0] or K[2, 0] or K[2, 1]:
        raise ValueError(f"K must be a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
    if not np.isfinite(baseline_m) or baseline_m <= 0:
        raise ValueError(f"baseline_m must be a positive finite number of metres, got {baseline_m}")
    if int(width) != width or int(height) != height or width < 32 or height < 32:
        raise ValueError(f"image size must be integers of at least 32x32 pixels, got {width}x{height}")
    return K


def orbslam3_settings(
    K, baseline_m: float, width: int, height: int, fps: float = 30.0, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The settings for a rectified stereo pair (keys of ORB-SLAM2/3's classic settings format)."""
    K = _check_intrinsics(K, baseline_m, width, height)
    settings: dict[str, Any] = {
        "Camera.type": "PinHole",
        "Camera.fx": float(K[0, 0]),
        "Camera.fy": float(K[1, 1]),
        "Camera.cx": float(K[0, 2]),
        "Camera.cy": float(K[1, 2]),
        "Camera.k1": 0.0,
        "Camera.k2": 0.0,
        "Camera.p1": 0.0,
        "Camera.p2": 0.0,
        "Camera.width": int(width),
        "Camera.height": int(height),
        "Camera.fps": float(fps),
        "Camera.bf": float(K[0, 0] * baseline_m),
        "Camera.RGB": 1,
        # Close points (depth < ThDepth baselines) are triangulated from one stereo frame;
        # 40 baselines is ORB-SLAM's default for the ZED/EuRoC rigs.
        "ThDepth": 40.0,
        "ORBextractor.nFeatures": 2000,
        "ORBextractor.scaleFactor": 1.2,
        "ORBextractor.nLevels": 8,
        "ORBextractor.iniThFAST": 20,
        "ORBextractor.minThFAST": 7,
        "Viewer.KeyFrameSize": 0.05,
        "Viewer.KeyFrameLineWidth": 1.0,
        "Viewer.GraphLineWidth": 0.9,
        "Viewer.PointSize": 2.0,
        "Viewer.CameraSize": 0.08,
        "Viewer.CameraLineWidth": 3.0,
        "Viewer.ViewpointX": 0.0,
        "Viewer.ViewpointY": -0.7,
        "Viewer.ViewpointZ": -1.8,
        "Viewer.ViewpointF": 500.0,
    }
    for key, value in (overrides or {}).items():
        if not isinstance(value, (int, float, str)) or isinstance(value, bool):
            raise ValueError(f"settings override {key!r} must be a number or a string, got {value!r}")
        if isinstance(value, float) and not np.isfinite(value):
            raise ValueError(f"settings override {key!r} must be finite, got {value}")
        settings[str(key)] = value
    return settings


def write_settings(path: str | Path, settings: Mapping[str, Any]) -> None:
    """OpenCV ``FileStorage`` YAML (the ``%YAML:1.0`` header is what ORB-SLAM's reader needs)."""
    lines = ["%YAML:1.0"]
    for key, value in settings.items():
        if isinstance(value, str):
            lines.append(f'{key}: "{value}"')
        elif isinstance(value, int):
            lines.append(f"{key}: {value}")
        else:
            lines.append(f"{key}: {float(value)!r}")
    Path(path).write_text("\n".join(lines) + "\n")


def _worker_main(conn, vocabulary_path: str, settings_path: str, log_path: str) -> None:
    """The worker: owns one ``pyorbslam3.Slam``; answers ``track`` / ``reset`` / ``stop``."""
    # ORB-SLAM3 prints to stdout/stderr from C++; keep it in a log the parent can quote.
    log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    import pyorbslam3 as pos

    try:
        slam = pos.Slam(vocabulary_path, settings_path, pos.Sensor.STEREO)
    except Exception as exc:  # noqa: BLE001 - any failure is reported to the parent verbatim
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid()))
    try:
        while True:
            message = conn.recv()
            if message[0] == "track":
                _, t_s, left, right = message
                t0 = time.perf_counter()
                r = slam.track_stereo(left, right, t_s)
                elapsed = time.perf_counter() - t0
                pose = np.asarray(r.pose_wc, dtype=float) if r.pose_valid else None
                conn.send(("result", int(r.state), pose, int(r.num_tracked_points), bool(slam.map_changed()), elapsed))
            elif message[0] == "reset":
                slam.reset()
                conn.send(("done",))
            elif message[0] == "stop":
                break
    except (EOFError, BrokenPipeError):
        pass  # the parent went away
    finally:
        slam.shutdown()


# ORB-SLAM3 Tracking::eTrackingState values (pyorbslam3.TrackingState)
_OS3_NOT_READY, _OS3_NO_IMAGES, _OS3_NOT_INITIALIZED, _OS3_OK, _OS3_RECENTLY_LOST, _OS3_LOST, _OS3_OK_KLT = range(-1, 6)
_OS3_TO_STATE = {
    _OS3_NOT_READY: TrackingState.NOT_INITIALIZED,
    _OS3_NO_IMAGES: TrackingState.NOT_INITIALIZED,
    _OS3_NOT_INITIALIZED: TrackingState.NOT_INITIALIZED,
    _OS3_OK: TrackingState.OK,
    _OS3_OK_KLT: TrackingState.OK,
    _OS3_RECENTLY_LOST: TrackingState.RECENTLY_LOST,
    _OS3_LOST: TrackingState.LOST,
}


_OS3_NAMES = {
    _OS3_NOT_READY: "SYSTEM_NOT_READY",
    _OS3_NO_IMAGES: "NO_IMAGES_YET",
    _OS3_NOT_INITIALIZED: "NOT_INITIALIZED",
    _OS3_OK: "OK",
    _OS3_RECENTLY_LOST: "RECENTLY_LOST",
    _OS3_LOST: "LOST",
    _OS3_OK_KLT: "OK_KLT",
}


def _finalize(process, tmpdir: str) -> None:
    if process is not None and process.is_alive():
        process.kill()
        process.join(2.0)
    shutil.rmtree(tmpdir, ignore_errors=True)


class Orbslam3VoConfig(VoBackendConfig):
    """``backend: {type: orbslam3, vocabulary: FILE}``: ORB-SLAM3 (GPL-3.0 extra)."""

    vocabulary: str  # DBoW2 text vocabulary (hdlr-gateway vo train-vocabulary)
    features: int | None = Field(default=None, ge=100, le=10000)  # ORBextractor.nFeatures (None: 2000)


class Orbslam3VO(VoBackend):
    """:class:`~drivers.stereo_types.VoBackend` by ORB-SLAM3 Stereo in a watched worker process.

        ``K`` is the rectified left camera's matrix, ``baseline_m`` the rectified baseline;
        images given to :meth:`track` must be rectified grey ``uint8`` of ``width`` x ``height``.
        ``settings`` overrides entries of :func:`orbslam3_settings` (e.g. ``{"ThDepth": 60.0}``).
    ``static_mask`` (one (H, W) array or a (left, right) pair, nonzero = rigid with the
    camera: tool, boom) is blurred out of the images before ORB-SLAM3 sees them.
        The constructor blocks until the worker has loaded the vocabulary (``start_timeout_s``).
    """

    Config = Orbslam3VoConfig

    @classmethod
    def from_config(cls, config: Orbslam3VoConfig, setup: VoSetup) -> Orbslam3VO:
        settings = {"ORBextractor.nFeatures": config.features} if config.features else None
        return cls(
            setup.K,
            setup.baseline_m,
            setup.width,
            setup.height,
            config.vocabulary,
            settings=settings,
            fps=setup.fps,
            frame_timeout_s=setup.frame_timeout_s,
            static_mask=setup.static_mask,
        )

    def __init__(
        self,
        K,
        baseline_m: float,
        width: int,
        height: int,
        vocabulary_path: str | os.PathLike,
        *,
        settings: Mapping[str, Any] | None = None,
        fps: float = 30.0,
        frame_timeout_s: float = 2.0,
        start_timeout_s: float = 300.0,
        static_mask=None,
    ) -> None:
        self.K = _check_intrinsics(K, baseline_m, width, height)
        self.baseline_m, self.width, self.height = float(baseline_m), int(width), int(height)
        if not (np.isfinite(frame_timeout_s) and frame_timeout_s > 0):
            raise ValueError(f"frame_timeout_s must be positive, got {frame_timeout_s}")
        if not (np.isfinite(start_timeout_s) and start_timeout_s > 0):
            raise ValueError(f"start_timeout_s must be positive, got {start_timeout_s}")
        if importlib.util.find_spec("pyorbslam3") is None:  # else the worker dies with only an ImportError in its log
            raise Orbslam3Error(
                "the orbslam3 backend needs pyorbslam3 (GPL-3.0-only): "
                "pip install 'hdlr-gateway[orbslam3]', or use backend: opencv"
            )
        from drivers.vo_opencv import static_masks

        self._static = static_masks(static_mask, self.width, self.height)
        self.vocabulary_path = Path(vocabulary_path)
        if not self.vocabulary_path.is_file():
            raise FileNotFoundError(f"ORB vocabulary not found: {self.vocabulary_path}")
        # ORB-SLAM3 exits, crashes or loops forever on a malformed vocabulary: check it here.
        check_vocabulary_file(self.vocabulary_path)
        self.frame_timeout_s, self.start_timeout_s = float(frame_timeout_s), float(start_timeout_s)
        settings_values = orbslam3_settings(self.K, baseline_m, width, height, fps, settings)  # may raise: no dir yet
        self._tmpdir = tempfile.mkdtemp(prefix="hdlr-orbslam3-")
        self.settings_path = Path(self._tmpdir) / "stereo.yaml"
        self.log_path = Path(self._tmpdir) / "orbslam3.log"
        write_settings(self.settings_path, settings_values)
        self._ctx = mp.get_context("spawn")
        self._process: Any = None  # the spawned worker, once started
        self._conn: Any = None  # its end of the pipe
        self._ready = False
        self._finalizer = weakref.finalize(self, _finalize, None, self._tmpdir)
        self.restarts: int = 0
        self.sessions: int = 0  # ORB-SLAM3 maps started (each with its own origin)
        self._failures = 0  # consecutive, for the backoff
        self._next_start_s = 0.0
        self._anchor = np.eye(4)  # T_vo_world of the current ORB-SLAM3 map
        self._last_good: np.ndarray | None = None
        self._need_anchor = True  # the next pose starts a new ORB-SLAM3 map
        self._last_os3_state = _OS3_NO_IMAGES
        self.last_track_s = float("nan")  # the worker's own time in track_stereo for the last frame
        self._spawn()
        if not self.wait_until_ready(self.start_timeout_s):
            reason = self._failure_reason or f"no answer within start_timeout_s={self.start_timeout_s:g} s"
            self.close()
            raise Orbslam3Error(f"ORB-SLAM3 worker did not start with vocabulary {self.vocabulary_path}: {reason}")

    # -- worker life cycle ------------------------------------------------------------------

    @property
    def worker_pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    def _spawn(self) -> None:
        parent_conn, child_conn = self._ctx.Pipe(duplex=True)
        self._process = self._ctx.Process(
            target=_worker_main,
            name="orbslam3-worker",
            daemon=True,
            args=(child_conn, str(self.vocabulary_path), str(self.settings_path), str(self.log_path)),
        )
        self._process.start()
        child_conn.close()
        self._conn = parent_conn
        self._ready = False
        self._failure_reason = ""
        self._finalizer.detach()
        self._finalizer = weakref.finalize(self, _finalize, self._process, self._tmpdir)

    def _log_tail(self) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip()
        except OSError:
            return ""
        return text[-_LOG_TAIL_CHARS:].replace("\n", " | ")

    def _exit_words(self) -> str:
        self._process.join(0.5)
        code = self._process.exitcode
        if code is None:
            return "still running"
        if code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exited with code {code}"

    def wait_until_ready(self, timeout_s: float) -> bool:
        """Wait for a (re)started worker to have loaded ORB-SLAM3; True when it has."""
        if self._ready:
            return True
        if self._process is None:
            now = time.monotonic()
            if now < self._next_start_s:
                if timeout_s < self._next_start_s - now:
                    return False
                time.sleep(self._next_start_s - now)
                timeout_s -= self._next_start_s - now
            self._spawn()
        try:
            if not self._conn.poll(max(0.0, timeout_s)):
                return False
            message = self._conn.recv()
        except (EOFError, OSError):
            tail = self._log_tail()
            self._failure_reason = f"worker {self._exit_words()} while loading" + (f" (log: {tail})" if tail else "")
            self._drop_worker()
            return False
        if message[0] == "error":
            self._failure_reason = message[1]
            self._drop_worker()
            return False
        self._ready = True
        return True

    def _drop_worker(self) -> None:
        """Kill the worker (if alive) and schedule the next start after the backoff."""
        if self._process is not None:
            if self._process.is_alive():
                self._process.kill()
            self._process.join(2.0)
        if self._conn is not None:
            self._conn.close()
        self._process, self._conn, self._ready = None, None, False
        self._next_start_s = time.monotonic() + _RESTART_BACKOFF_S[min(self._failures, len(_RESTART_BACKOFF_S) - 1)]
        self._failures += 1

    def _fail(self, reason: str) -> VoResult:
        pid = self.worker_pid
        self._drop_worker()
        self.restarts += 1
        self._need_anchor = True
        self._last_os3_state = _OS3_NO_IMAGES
        return VoResult(
            None,
            TrackingState.LOST,
            0.0,
            f"ORB-SLAM3 worker pid {pid} {reason}; restarting it (poses re-anchored on the last good one)",
        )

    # -- VoBackend ---------------------------------------------------------------------------

    def _check_image(self, name: str, image) -> np.ndarray:
        a = np.asarray(image)
        if a.dtype != np.uint8 or a.shape != (self.height, self.width):
            raise ValueError(
                f"{name} must be a rectified grey uint8 image of shape ({self.height}, {self.width}), "
                f"got shape {a.shape} dtype {a.dtype}"
            )
        return np.ascontiguousarray(a)

    @staticmethod
    def _blank(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Masked pixels replaced by a heavy blur of the image: no corners there (ORB-SLAM3
        takes no mask), and only a soft step at the mask's border."""
        import cv2

        out = image.copy()
        out[mask] = cv2.blur(image, (41, 41))[mask]
        return out

    def track(self, left, right, t_s: float) -> VoResult:
        left, right = self._check_image("left", left), self._check_image("right", right)
        if not np.isfinite(t_s):
            raise ValueError(f"t_s must be a finite time in seconds, got {t_s}")
        if self._static is not None:
            left, right = self._blank(left, self._static[0]), self._blank(right, self._static[1])
        if not self._ready and not self.wait_until_ready(0.0):
            why = self._failure_reason
            if self._process is not None and not why:
                return VoResult(
                    None,
                    TrackingState.LOST,
                    0.0,
                    f"ORB-SLAM3 worker pid {self.worker_pid} restarting (loading the vocabulary)",
                )
            if why:
                self._failure_reason = ""
                self.restarts += 1
            wait = max(0.0, self._next_start_s - time.monotonic())
            return VoResult(
                None,
                TrackingState.LOST,
                0.0,
                f"ORB-SLAM3 worker not running{': ' + why if why else ''}; next start in {wait:.1f} s",
            )
        try:
            self._conn.send(("track", float(t_s), left, right))
            if not self._conn.poll(self.frame_timeout_s):
                return self._fail(f"did not answer within frame_timeout_s={self.frame_timeout_s:g} s (killed)")
            message = self._conn.recv()
        except (EOFError, OSError):
            words = self._exit_words()
            tail = self._log_tail()[-200:]
            return self._fail(words + (f" (log: ...{tail})" if tail and "code" in words else ""))
        _, os3_state, pose_wc, n_points, map_changed, self.last_track_s = message
        self._failures = 0
        state = _OS3_TO_STATE.get(os3_state, TrackingState.LOST)
        detail = f"ORB-SLAM3 {_OS3_NAMES.get(os3_state, os3_state)} ({n_points} map points)"
        if map_changed:
            detail += ", map changed (loop closure or merge)"
        previous, self._last_os3_state = self._last_os3_state, os3_state
        if pose_wc is None or state in (TrackingState.NOT_INITIALIZED, TrackingState.LOST):
            if state != TrackingState.RECENTLY_LOST and previous in (_OS3_OK, _OS3_OK_KLT, _OS3_RECENTLY_LOST):
                self._need_anchor = True  # ORB-SLAM3 will start a new map with its own world
            return VoResult(None, state if state != TrackingState.OK else TrackingState.LOST, float(n_points), detail)
        if previous in (_OS3_LOST, _OS3_NOT_INITIALIZED, _OS3_NO_IMAGES, _OS3_NOT_READY):
            self._need_anchor = True
        if self._need_anchor:
            start = self._last_good if self._last_good is not None else np.eye(4)
            self._anchor = start @ np.linalg.inv(pose_wc)
            self._need_anchor = False
            self.sessions += 1
        T_vo_cam = self._anchor @ pose_wc
        if state == TrackingState.OK:
            self._last_good = T_vo_cam
        return VoResult(T_vo_cam, state, float(n_points), detail)

    def reset(self) -> None:
        """Forget the map and the ``vo`` frame: the next tracked frame is the identity again."""
        self._last_good = None
        self._need_anchor = True
        self._anchor = np.eye(4)
        self._last_os3_state = _OS3_NO_IMAGES
        if self._ready:
            try:
                self._conn.send(("reset",))
                if self._conn.poll(self.frame_timeout_s):
                    self._conn.recv()
                    return
            except (EOFError, OSError):
                pass
            self._drop_worker()

    def close(self) -> None:
        if self._conn is not None and self._process is not None and self._process.is_alive():
            try:
                self._conn.send(("stop",))
            except OSError:
                pass
            self._process.join(5.0)
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(2.0)
        if self._conn is not None:
            self._conn.close()
        self._process, self._conn, self._ready = None, None, False
        self._finalizer()

    def __enter__(self) -> Orbslam3VO:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
