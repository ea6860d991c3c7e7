"""``hdlr-gateway vo``: run a VO backend over a stereo sequence; ``vo train-vocabulary``.

``hdlr-gateway vo --sequence DIR --backend opencv|orbslam3 --out traj.tum`` plays a EuRoC
folder (``mav0/cam0``, ``mav0/cam1``; the calibration comes from its ``sensor.yaml``
unless ``--calib`` names a ZED factory ``.conf`` or the project's stereo calibration
YAML) through the eye-in-hand VO (the thesis's ORB-SLAM2 Stereo source, P-I, P-II, P-IV; here
``drivers/vo_opencv.py`` or ``drivers/vo_orbslam3.py``) and writes the tracked left-camera
poses as TUM (``t tx ty tz qx qy qz qw``, readable by ``evo``).  Frames that are not
rectified are rectified first (``StereoCalibration.rectifier()``); the poses written are
then those of the ORIGINAL left camera, in the frame of the original left camera at the
first tracked frame (``T = R_left^T · T_vo_rect · R_left``).  Untracked frames are left
out of the file (as are ORB-SLAM3's RECENTLY_LOST predictions).  A progress bar goes to stderr.

Sessions: a backend that lost track for good begins a new session (the ``opencv`` backend
after ``reanchor_after_frames`` lost frames, ORB-SLAM3 with a new map, a restarted worker).
Its origin is a guess (the backend anchors it on its last good pose; the camera's motion
during the gap is not observed), so the sessions are not written as one trajectory: the
first goes to ``--out``, session ``k`` (k >= 2) to ``<out stem>.session<k><out suffix>``
(``traj.tum`` -> ``traj.session2.tum``), each a TUM file of its own, and stderr says where
each session begins and which file holds it.  Session files of an earlier run under the
same name are removed first.

``hdlr-gateway vo train-vocabulary --images DIR --out voc.txt`` trains a site vocabulary
(DBoW2 text format, ``drivers/orb_vocabulary.py``) from every image under ``DIR``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.stereo_types import StereoFrame

__all__ = ["register", "main", "run_vo", "train_vocabulary_command"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".bmp", ".tif", ".tiff")


class _UsageError(Exception):
    """Bad arguments or inputs: printed, exit status 2."""


def _progress(done: int, total: int, ok: int, last: str, width: int = 30) -> None:
    filled = int(width * done / max(total, 1))
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames, {ok} tracked  {last[:40]:<40}")
    sys.stderr.flush()


def _make_backend(args, K: np.ndarray, baseline_m: float, width: int, height: int, fps: float):
    """The ``--backend`` plug-in (drivers.registry.VO_BACKENDS), built as the driver builds it."""
    from drivers.orb_vocabulary import VocabularyError
    from drivers.registry import VO_BACKENDS, validate_plugin_block
    from drivers.stereo_types import VoSetup

    block: dict[str, object] = {"type": args.backend}
    if args.vocabulary is not None:
        if not Path(args.vocabulary).is_file():
            raise _UsageError(f"--vocabulary {args.vocabulary}: no such file")
        block["vocabulary"] = args.vocabulary
    config, problems = validate_plugin_block(VO_BACKENDS, block, "backend")
    if config is None:
        hint = " (train one with 'vo train-vocabulary')" if args.backend == "orbslam3" else ""
        raise _UsageError("; ".join(problems).replace("backend.vocabulary", "--vocabulary") + hint)
    try:
        return VO_BACKENDS.load(args.backend).from_config(config, VoSetup(K, baseline_m, width, height, fps))
    except (VocabularyError, RuntimeError, ValueError, OSError) as exc:
        raise _UsageError(str(exc)) from None


def run_vo(args: argparse.Namespace) -> int:
    from core.se3 import quat_from_matrix
    from drivers.euroc_sequence import EurocSequence, EurocSequenceError
    from drivers.stereo_types import StereoCalibrationError, TrackingState
    from gateway.cli.fuse import write_tum

    if args.sequence is None or args.out is None:
        raise _UsageError("give --sequence DIR and --out traj.tum (or the train-vocabulary sub-command)")
    seq_dir = Path(args.sequence)
    if not seq_dir.is_dir():
        raise _UsageError(f"--sequence {seq_dir}: no such folder")
    calibration = None
    if args.calib is not None:
        from drivers.stereo_calibration_file import load_calibration_file

        try:
            calibration = load_calibration_file(args.calib, args.resolution)
        except (StereoCalibrationError, ValueError, OSError) as exc:
            raise _UsageError(f"--calib {args.calib}: {exc}") from None
    try:
        sequence = EurocSequence(seq_dir, calibration)
    except (EurocSequenceError, StereoCalibrationError) as exc:
        raise _UsageError(str(exc)) from None
    calib = sequence.calibration
    stamps = np.asarray(sequence.timestamps_ns, dtype=np.int64)
    fps = float(1e9 / np.median(np.diff(stamps))) if len(stamps) > 1 else 30.0
    total = len(sequence) if args.max_frames is None else min(len(sequence), args.max_frames)

    sequence.open()
    first = sequence.read()
    if first is None:
        raise SystemExit(f"vo: {args.sequence} has no frames")
    rectifier = None if first.rectified else calib.rectifier()
    R_left: Any
    if rectifier is None:
        K, baseline_m, R_left = calib.K_left, calib.baseline_m, np.eye(3)
    else:
        K, baseline_m, R_left = rectifier.K_rect, rectifier.baseline_m, rectifier.R_left
    T_rect_orig: np.ndarray = np.eye(4)
    T_rect_orig[:3, :3] = R_left
    T_orig_rect = T_rect_orig.T.copy()
    backend = _make_backend(args, K, baseline_m, calib.width, calib.height, fps)
    sessions: list[dict] = []  # per session: its first frame and its poses
    times = []
    n_lost = 0
    session_key = None  # the backend's session count at the last tracked frame
    reinitialised = False  # without a session count: NOT_INITIALIZED after tracking starts a new one
    untracked = 0  # frames since the last tracked one
    try:
        frame: StereoFrame | None = first
        index = 0
        while frame is not None and index < total:
            left, right = (frame.left, frame.right) if rectifier is None else rectifier.rectify(frame.left, frame.right)
            t0 = time.perf_counter()
            result = backend.track(left, right, frame.t_ns * 1e-9)
            times.append(time.perf_counter() - t0)
            if result.T_vo_cam is not None and result.state == TrackingState.OK:
                key = backend.sessions
                if not sessions or (key is not None and key != session_key) or (key is None and reinitialised):
                    sessions.append({"frame": index, "t_ns": [], "p": [], "q": [], "gap": untracked})
                    if len(sessions) > 1:
                        print(
                            f"\nhdlr-gateway vo: session {len(sessions)} begins at frame {index} "
                            f"(t = {frame.t_ns * 1e-9:.3f} s) after {untracked} untracked frames "
                            f"({result.detail}); its origin is a guess, so it is written to "
                            f"{_session_path(Path(args.out), len(sessions))}, not appended to the last session",
                            file=sys.stderr,
                        )
                session_key, reinitialised, untracked = key, False, 0
                T = T_orig_rect @ result.T_vo_cam @ T_rect_orig
                sessions[-1]["t_ns"].append(frame.t_ns)
                sessions[-1]["p"].append(T[:3, 3])
                sessions[-1]["q"].append(quat_from_matrix(T[:3, :3]))
            else:
                untracked += 1
                reinitialised |= bool(sessions) and result.state == TrackingState.NOT_INITIALIZED
                n_lost += result.state in (TrackingState.LOST, TrackingState.RECENTLY_LOST)
                if hasattr(backend, "wait_until_ready"):
                    # Offline there is no camera to keep up with: let a restarted worker load.
                    backend.wait_until_ready(60.0)
            index += 1
            if index % 5 == 0 or index == total:
                _progress(index, total, sum(len(s["t_ns"]) for s in sessions), result.state.name)
            frame = sequence.read()
    finally:
        backend.close()
        sequence.close()
        sys.stderr.write("\n")
    out = Path(args.out)
    for stale in out.parent.glob(f"{out.stem}.session*{out.suffix}"):
        if stale.stem[len(out.stem) + len(".session") :].isdigit():
            stale.unlink()
    if not sessions:
        print(f"hdlr-gateway vo: no frame of {seq_dir} was tracked; nothing written", file=sys.stderr)
        return 1
    files = []
    for k, session in enumerate(sessions, start=1):
        path = _session_path(out, k)
        write_tum(path, np.array(session["t_ns"], dtype=np.int64), np.array(session["p"]), np.array(session["q"]))
        files.append(f"{path} ({len(session['t_ns'])} poses from frame {session['frame']})")
    ms = np.array(times) * 1e3
    n_poses = sum(len(session["t_ns"]) for session in sessions)
    where = f"to {files[0]}" if len(files) == 1 else f"in {len(files)} sessions: " + ", ".join(files)
    print(
        f"hdlr-gateway vo: {args.backend} on {index} frames of {seq_dir}: {n_poses} poses {where} "
        f"({n_lost} lost), {np.median(ms):.1f} ms/frame median, {np.percentile(ms, 95):.1f} p95"
        f"{'' if rectifier is None else ', rectified here'}",
        file=sys.stderr,
    )
    return 0


def _session_path(out: Path, k: int) -> Path:
    """Session 1 in ``out`` itself, session k in ``<stem>.session<k><suffix>`` beside it."""
    return out if k == 1 else out.with_name(f"{out.stem}.session{k}{out.suffix}")


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def train_vocabulary_command(args: argparse.Namespace) -> int:
    import cv2

    from drivers.orb_vocabulary import VocabularyError, extract_orb_descriptors, save_vocabulary, train_vocabulary

    folder = Path(args.images)
    if not folder.is_dir():
        raise _UsageError(f"--images {folder}: no such folder")
    files = _image_files(folder)
    if not files:
        raise _UsageError(f"--images {folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in it or below it")
    if args.max_images is not None:
        if args.max_images < 1:
            raise _UsageError(f"--max-images must be at least 1, got {args.max_images}")
        if len(files) > args.max_images:  # evenly over the sequence, not its first part
            files = [files[int(i)] for i in np.linspace(0, len(files) - 1, args.max_images)]

    def images():
        for path in files:
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise _UsageError(f"{path}: unreadable image")
            yield image

    t0 = time.perf_counter()
    try:
        descriptors, image_index = extract_orb_descriptors(images(), args.features)
        vocabulary = train_vocabulary(descriptors, image_index, k=args.k, levels=args.levels, seed=args.seed)
    except VocabularyError as exc:
        raise _UsageError(str(exc)) from None
    save_vocabulary(vocabulary, args.out)
    print(
        f"hdlr-gateway vo train-vocabulary: {len(files)} images, {len(descriptors)} ORB descriptors -> "
        f"{vocabulary.n_words} words (k={args.k}, L={args.levels}) in {args.out}, "
        f"{time.perf_counter() - t0:.1f} s",
        file=sys.stderr,
    )
    return 0


def _guarded(func):
    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except _UsageError as exc:
            print(f"hdlr-gateway vo: {exc}", file=sys.stderr)
            return 2

    return run


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sequence", help="EuRoC-layout folder (root or its mav0)")
    p.add_argument("--calib", help="ZED factory .conf or stereo calibration YAML (default: the sequence's sensor.yaml)")
    p.add_argument("--resolution", help="camera mode of a ZED .conf, e.g. 672x376 (default VGA)")
    from drivers.registry import VO_BACKENDS

    p.add_argument("--backend", choices=VO_BACKENDS.names(), default="opencv", help="a VO backend plug-in")
    p.add_argument("--vocabulary", help="DBoW2 text vocabulary (orbslam3 backend)")
    p.add_argument("--out", help="TUM trajectory of the left camera")
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.set_defaults(func=_guarded(run_vo))
    sub = p.add_subparsers(dest="vo_command")
    t = sub.add_parser("train-vocabulary", help="train a DBoW2 ORB vocabulary from images (for ORB-SLAM3)")
    t.add_argument("--images", required=True, help="folder searched recursively for images")
    t.add_argument("--out", required=True, help="vocabulary text file to write")
    t.add_argument("--k", type=int, default=10, help="branching factor (default 10)")
    t.add_argument("--levels", type=int, default=4, help="tree depth L (default 4)")
    t.add_argument("--max-images", type=int, help="use at most this many images, evenly spread")
    t.add_argument("--features", type=int, default=1000, help="ORB features per image (default 1000)")
    t.add_argument("--seed", type=int, default=0, help="k-means++ seed (default 0)")
    t.set_defaults(func=_guarded(train_vocabulary_command))


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``vo`` (and ``vo train-vocabulary``) to the ``hdlr-gateway`` sub-commands."""
    p = subparsers.add_parser(
        "vo",
        help="visual odometry over a stereo sequence; train ORB vocabularies",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="hdlr-gateway vo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    _add_arguments(p)
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
