"""Benchmark: the VO backends on a recorded or synthetic stereo sequence, ORB-SLAM3 as the baseline, in one run.

    .venv/bin/python tests/bench/bench_vo.py --sequence DIR [--vocabulary voc.txt] [--frames N]
    .venv/bin/python tests/bench/bench_vo.py --preset hard|easy [--frames 300] [--work /tmp/hdlr-bench-vo]

``--sequence`` takes any EuRoC-layout folder (``mav0/cam0``, ``mav0/cam1`` with their
``sensor.yaml``) that has ground truth as ``gt_tum.txt`` or ``groundtruth.tum`` (TUM, the
left camera) or ``mav0/state_groundtruth_estimate0/data.csv`` (EuRoC, the body; mapped onto
the left camera through its ``T_BS``).  Unrectified pairs are rectified first, and the poses
mapped back onto the original left camera, as ``hdlr-gateway vo`` does.  The ORB vocabulary
is ``--vocabulary``, else the one ``*voc*.txt`` file in DIR.  ``--preset`` renders the
synthetic rock wall (``sim_drivers/stereo_sequence.py``) into ``--work`` and trains a site
vocabulary on another rendering of that kind of wall (other seed), as a site would.

Three runs over the same frames:

* ``opencv``: the project's VO (``drivers/vo_opencv.py``) in this process, one OpenCV and
  one BLAS thread;
* ``orbslam3``: the ``orbslam3`` backend (``drivers/vo_orbslam3.py``: ORB-SLAM3 in its
  watched worker; the time includes the pipe);
* ``orbslam3-direct``: the baseline, ``pyorbslam3.Slam.track_stereo`` called in a process of
  its own with the same settings, nothing around it; the time is that call's.

Printed (markdown): frames tracked (OK and a pose) / all, sessions (a backend that lost
track and began again), ATE and RPE as evo computes them (``evo_ape tum --align``: RMS of
the position error after the SE(3) Umeyama alignment, no scale, over the tracked frames;
``evo_rpe --delta 1 --delta_unit m``: RMS of the translation and rotation of the relative
pose error between poses 1 m of ground-truth path apart, per metre), wall time per frame
(mean and p95 of each frame's track call), and the ratios opencv / orbslam3-direct with
the issue's targets (ATE <= 1.2x, time <= 0.5x).  ORB-SLAM3 runs its own threads (local
mapping, loop closing) beside tracking; its CPU time (all threads, /proc) per frame is
printed too.  Both share the machine with whatever else runs: compare within one run.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from core.calibration.alignment import fit_rigid  # noqa: E402
from core.se3 import transform_from_pose  # noqa: E402
from drivers.euroc_sequence import EurocSequence  # noqa: E402
from drivers.stereo_types import TrackingState, iterate  # noqa: E402
from gateway.cli.fuse import read_tum  # noqa: E402

# -- ground truth and metrics (evo's definitions) ------------------------------------------


def _cpu_seconds(pid: int) -> float:
    """utime + stime of a process; NaN once it is gone (a worker restarted)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def load_ground_truth(seq_dir: Path, calib) -> tuple[np.ndarray, np.ndarray]:
    """``(t_ns (n,), T_world_leftcam (n, 4, 4))`` from the first ground-truth file found."""
    for name in ("gt_tum.txt", "groundtruth.tum"):
        path = seq_dir / name
        if path.is_file():
            tum = read_tum(path)
            return tum.t_ns, np.array([transform_from_pose(p, q) for p, q in zip(tum.position, tum.quaternion)])
    for mav0 in (seq_dir / "mav0", seq_dir):
        csv = mav0 / "state_groundtruth_estimate0" / "data.csv"
        if csv.is_file():
            rows = np.loadtxt(csv, delimiter=",", comments="#", usecols=range(8))
            T_body = np.array([transform_from_pose(r[1:4], r[4:8]) for r in rows])  # EuRoC: p xyz, q wxyz
            return rows[:, 0].astype(np.int64), T_body @ calib.T_body_left
    raise SystemExit(
        f"{seq_dir}: no ground truth (gt_tum.txt, groundtruth.tum or mav0/state_groundtruth_estimate0/data.csv)"
    )


def associate(t_est: np.ndarray, t_gt: np.ndarray, max_diff_ns: int = 10_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (estimate, ground truth) of the nearest stamps within ``max_diff_ns`` (evo's 10 ms)."""
    order = np.argsort(t_gt)
    ts = t_gt[order]
    pos = np.clip(np.searchsorted(ts, t_est), 1, len(ts) - 1)
    nearer = np.where(np.abs(ts[pos - 1] - t_est) <= np.abs(ts[pos] - t_est), pos - 1, pos)
    ok = np.abs(ts[nearer] - t_est) <= max_diff_ns
    return np.nonzero(ok)[0], order[nearer[ok]]


def ate_rpe(T_est: np.ndarray, T_gt: np.ndarray, delta_m: float = 1.0) -> dict:
    """ATE (SE(3) Umeyama, no scale) and RPE over ``delta_m`` of path, as evo_ape/evo_rpe compute them."""
    R, t = fit_rigid(T_est[:, :3, 3], T_gt[:, :3, 3])
    ate = float(np.sqrt(np.mean(np.sum((T_est[:, :3, 3] @ R.T + t - T_gt[:, :3, 3]) ** 2, axis=1))))
    path = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1))))
    trans, rot = [], []
    for i in range(len(T_gt)):
        j = int(np.searchsorted(path, path[i] + delta_m))  # evo: the first pose at least delta further
        if j >= len(T_gt):
            break
        E = np.linalg.inv(np.linalg.inv(T_gt[i]) @ T_gt[j]) @ (np.linalg.inv(T_est[i]) @ T_est[j])
        trans.append(np.linalg.norm(E[:3, 3]))
        rot.append(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
    rpe_t = float(np.sqrt(np.mean(np.square(trans)))) / delta_m if trans else float("nan")
    rpe_r = float(np.sqrt(np.mean(np.square(rot)))) / delta_m if rot else float("nan")
    return {"ate": ate, "rpe_t": rpe_t, "rpe_r": rpe_r, "path": float(path[-1])}


_OS3_NOT_INITIALIZED, _OS3_LOST = 1, 4  # ORB-SLAM3 Tracking::eTrackingState


# -- the runs ------------------------------------------------------------------------------


class Sequence:
    """The frames once in memory, rectified, and how poses map back to the original left camera."""

    def __init__(self, seq_dir: Path, frames: int | None) -> None:
        with EurocSequence(seq_dir) as seq:
            raw = list(iterate(seq))[:frames]
        self.dir, self.calib = seq_dir, seq.calibration
        self.fps = seq.fps
        rectifier = None if raw[0].rectified else self.calib.rectifier()
        if rectifier is None:
            self.K, self.baseline_m, R_left = self.calib.K_left, self.calib.baseline_m, np.eye(3)
        else:
            self.K, self.baseline_m, R_left = rectifier.K_rect, rectifier.baseline_m, rectifier.R_left
        self.T_rect_orig = np.eye(4)
        self.T_rect_orig[:3, :3] = R_left
        self.frames = [
            (f.t_ns, *((f.left, f.right) if rectifier is None else rectifier.rectify(f.left, f.right))) for f in raw
        ]
        self.t_ns = np.array([t for t, _l, _r in self.frames], dtype=np.int64)

    def to_original(self, T_vo_rect: np.ndarray) -> np.ndarray:
        return self.T_rect_orig.T @ T_vo_rect @ self.T_rect_orig


def run_backend(vo, seq: Sequence, pid: int | None = None) -> dict:
    poses, times, sessions = [], [], set()
    cpu0 = _cpu_seconds(pid) if pid else 0.0
    thread0 = time.thread_time()
    for t_ns, left, right in seq.frames:
        t0 = time.perf_counter()
        r = vo.track(left, right, t_ns * 1e-9)
        times.append(time.perf_counter() - t0)
        ok = r.state == TrackingState.OK and r.T_vo_cam is not None
        poses.append(seq.to_original(r.T_vo_cam) if ok else None)
        if ok and vo.sessions is not None:
            sessions.add(vo.sessions)
    # in this process: this thread's CPU time, which other load on the machine inflates less than wall time
    cpu = (_cpu_seconds(pid) - cpu0 if pid else time.thread_time() - thread0) / len(seq.frames)
    return {"poses": poses, "times": np.array(times), "sessions": len(sessions) or 1, "cpu": cpu}


def _direct_worker(conn, vocabulary: str, settings: str, frames: list) -> None:
    """ORB-SLAM3 with nothing around it: one Slam, track_stereo per frame, timed here."""
    import pyorbslam3 as pos

    slam = pos.Slam(vocabulary, settings, pos.Sensor.STEREO)
    out, ok_states = [], (int(pos.TrackingState.OK), int(getattr(pos.TrackingState, "OK_KLT", 5)))
    for t_ns, left, right in frames:
        t0 = time.perf_counter()
        r = slam.track_stereo(left, right, t_ns * 1e-9)
        dt = time.perf_counter() - t0
        good = bool(r.pose_valid) and int(r.state) in ok_states
        out.append((np.asarray(r.pose_wc, float) if good else None, dt, int(r.state)))
    cpu = os.times()  # this process: all of ORB-SLAM3's threads
    slam.shutdown()
    conn.send((out, cpu.user + cpu.system))


def run_orbslam3_direct(seq: Sequence, vocabulary: Path, settings: Path) -> dict:
    """The frames go to the child once, before the clock starts; each track_stereo is timed there."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_direct_worker, args=(child, str(vocabulary), str(settings), seq.frames))
    proc.start()
    child.close()
    out, cpu = parent.recv()
    proc.join(30.0)
    poses, sessions, previous = [], 0, None
    for pose, _dt, state in out:
        # ORB-SLAM3 begins a new map (a new origin) when it tracks again after LOST or a reset
        sessions += pose is not None and previous in (None, _OS3_NOT_INITIALIZED, _OS3_LOST)
        previous = state
        poses.append(seq.to_original(pose) if pose is not None else None)
    times = np.array([dt for _p, dt, _s in out])
    return {"poses": poses, "times": times, "sessions": sessions, "cpu": cpu / len(out)}


def score(result: dict, seq: Sequence, t_gt: np.ndarray, T_gt: np.ndarray, delta_m: float) -> dict:
    ok = np.array([p is not None for p in result["poses"]])
    est_idx, gt_idx = associate(seq.t_ns[ok], t_gt)
    T_est = np.array([p for p in result["poses"] if p is not None])[est_idx]
    m = ate_rpe(T_est, T_gt[gt_idx], delta_m) if len(est_idx) >= 3 else {"ate": np.nan, "rpe_t": np.nan}
    times = result["times"] * 1e3
    return dict(
        m,
        tracked=int(ok.sum()),
        frames=len(ok),
        sessions=result["sessions"],
        mean_ms=float(times.mean()),
        p95_ms=float(np.percentile(times, 95)),
        cpu_ms=result["cpu"] * 1e3,
    )


# -- synthetic presets ---------------------------------------------------------------------


def _ensure_synthetic(path: Path, frames: int, preset_name: str, seed: int) -> None:
    from sim_drivers.stereo_sequence import preset, write_sequence

    if (path / "groundtruth.tum").is_file() and len(read_tum(path / "groundtruth.tum").t_ns) == frames:
        return
    p = preset(preset_name)
    t0 = time.perf_counter()
    # No tool marker: it is rigid with the camera and would need the static mask (tested elsewhere).
    write_sequence(path, frames, p["rate_hz"], p["width"], p["height"], p["effects"], seed=seed, tool_marker=False)
    print(f"rendered {frames} {preset_name} frames into {path} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


def _site_vocabulary(work: Path, images: int) -> Path:
    from drivers.orb_vocabulary import extract_orb_descriptors, save_vocabulary, train_vocabulary

    voc = work / "site_voc.txt"
    if voc.is_file():
        return voc
    train_dir = work / "train"
    _ensure_synthetic(train_dir, images, "easy", seed=11)
    with EurocSequence(train_dir) as seq:
        lefts = [f.left for f in iterate(seq)]
    desc, index = extract_orb_descriptors(lefts, n_features=1000)
    save_vocabulary(train_vocabulary(desc, index, k=10, levels=4), voc)
    return voc


def _find_vocabulary(seq_dir: Path, given: str | None) -> Path | None:
    if given:
        return Path(given)
    found = sorted(p for p in seq_dir.glob("*voc*.txt") if p.is_file())
    return found[0] if len(found) == 1 else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--sequence", help="EuRoC-layout folder with ground truth")
    src.add_argument("--preset", choices=("easy", "hard"), help="render the synthetic rock wall")
    ap.add_argument("--frames", type=int, help="use the first N frames (synthetic default 300)")
    ap.add_argument("--vocabulary", help="DBoW2 text vocabulary for ORB-SLAM3")
    ap.add_argument("--work", default="/tmp/hdlr-bench-vo", help="where synthetic sequences are rendered")
    ap.add_argument("--train-images", type=int, default=80, help="synthetic: images for the site vocabulary")
    ap.add_argument("--rpe-delta-m", type=float, default=1.0, help="RPE over this much path (evo --delta_unit m)")
    ap.add_argument("--runs", default="opencv,orbslam3,orbslam3-direct")
    args = ap.parse_args(argv)
    runs = [r.strip() for r in args.runs.split(",") if r.strip()]
    if args.preset:
        work = Path(args.work)
        frames = args.frames or 300
        seq_dir = work / f"{args.preset}_{frames}"
        _ensure_synthetic(seq_dir, frames, args.preset, seed=0)
        vocabulary = _site_vocabulary(work, args.train_images) if any("orbslam3" in r for r in runs) else None
    else:
        seq_dir = Path(args.sequence)
        vocabulary = _find_vocabulary(seq_dir, args.vocabulary)
    seq = Sequence(seq_dir, args.frames)
    t_gt, T_gt = load_ground_truth(seq_dir, seq.calib)
    h, w = seq.frames[0][1].shape
    if any("orbslam3" in r for r in runs) and vocabulary is None:
        raise SystemExit(f"{seq_dir}: give --vocabulary (no single *voc*.txt there) or --runs opencv")
    rows: dict[str, dict] = {}
    notes: dict[str, str] = {}
    cv2.setNumThreads(1)
    for name in runs:
        if name == "opencv":
            from drivers.vo_opencv import OpenCvStereoVO

            vo = OpenCvStereoVO(seq.K, seq.baseline_m, w, h)
            res = run_backend(vo, seq)
            notes[name] = (
                f"{vo.n_relocalisations} relocalisations, {vo.n_reanchors} re-anchors, "
                f"{vo.n_keyframes} keyframes, {vo.n_window_adjustments} window BAs"
            )
            vo.close()
        elif name == "orbslam3":
            from drivers.vo_orbslam3 import Orbslam3VO

            # offline there is no camera to keep up with: a loaded machine must not read as a hung worker
            vo = Orbslam3VO(seq.K, seq.baseline_m, w, h, vocabulary, fps=seq.fps, frame_timeout_s=60.0)
            try:
                res = run_backend(vo, seq, vo.worker_pid)
            finally:
                vo.close()
            notes[name] = f"{vo.restarts} worker restarts"
        elif name == "orbslam3-direct":
            from drivers.vo_orbslam3 import orbslam3_settings, write_settings

            with tempfile.TemporaryDirectory(prefix="hdlr-bench-os3-") as tmp:
                settings = Path(tmp) / "stereo.yaml"
                write_settings(settings, orbslam3_settings(seq.K, seq.baseline_m, w, h, seq.fps))
                res = run_orbslam3_direct(seq, vocabulary, settings)
            notes[name] = "baseline: pyorbslam3.Slam.track_stereo, same settings"
        else:
            raise SystemExit(f"unknown run {name!r} (opencv, orbslam3, orbslam3-direct)")
        rows[name] = score(res, seq, t_gt, T_gt, args.rpe_delta_m)
    first = next(iter(rows.values()))
    print(
        f"\nVO on {seq_dir.name}: {len(seq.frames)} frames {w}x{h} at {seq.fps:.1f} Hz, path {first['path']:.2f} m "
        f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)\n"
    )
    print(
        f"| run | tracked | sessions | ATE [m] | RPE [%/m, {args.rpe_delta_m:g} m] | RPE [deg/m] | "
        "ms/frame mean | p95 | CPU ms/frame | notes |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(
            f"| {name} | {r['tracked']}/{r['frames']} ({100 * r['tracked'] / r['frames']:.0f} %) | {r['sessions']} | "
            f"{r['ate']:.4f} | {100 * r['rpe_t']:.2f} | {r['rpe_r']:.3f} | {r['mean_ms']:.1f} | {r['p95_ms']:.1f} | "
            f"{r['cpu_ms']:.1f} | {notes[name]} |"
        )
    if "opencv" in rows and "orbslam3-direct" in rows:
        a, o = rows["opencv"], rows["orbslam3-direct"]
        met = a["tracked"] == a["frames"] and a["ate"] <= 1.2 * o["ate"] and a["mean_ms"] <= 0.5 * o["mean_ms"]
        print(
            f"\nopencv / orbslam3-direct: ATE {a['ate'] / o['ate']:.2f}x (target <= 1.2), time "
            f"{a['mean_ms'] / o['mean_ms']:.2f}x (target <= 0.5), tracked {a['tracked']}/{a['frames']}: "
            f"{'targets met' if met else 'targets NOT met'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
