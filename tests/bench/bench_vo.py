"""Benchmark: the two VO backends on a synthetic HARD stereo sequence, in the same run.

The sequence (``sim_drivers/stereo_sequence.py``, preset ``hard``: motion blur, exposure
ramps and steps, right/left gain mismatch 0.88, noise, vignetting; 672x376 at 30 Hz, the
thesis's ZED VGA mode, P-I, P-II) is rendered once into ``--work`` and reused.  The
ORB-SLAM3 vocabulary is trained (``drivers/orb_vocabulary.py``) on ANOTHER rendering of
the same kind of rock wall (other seed), as a site vocabulary would be.

Printed per backend (markdown): tracked / lost frames, ATE (RMS after the best SE(3)
alignment, Umeyama without scale, over the tracked frames), drift (position error at the
last tracked frame WITHOUT alignment -- ``vo`` is the first camera, as the ground truth's
frame -- per metre travelled), per-frame time p50/p95, and the ratios opencv/orbslam3;
each twice: with the tool marker (rigid with the eye-in-hand camera, always at the same
image place) masked out of both images (``static_mask``, from markers.yaml), and with it
left in view, where every feature on it votes for "no motion".

Threads: the OpenCV backend runs in this process with ``cv2.setNumThreads(1)`` and one
BLAS thread: one core.  ORB-SLAM3 runs in its worker with its own threads (tracking, local
mapping, loop closing; its bundled OpenCV is not reachable to limit); its "per-frame time"
is the wall time of ``track_stereo`` inside the worker (the tracking thread's latency,
local mapping running in parallel), and "CPU/frame" is the worker's total CPU time (all
threads, /proc/<pid>/stat utime+stime) divided by the frames -- what it costs in cores.
For opencv "CPU/frame" is the calling thread's CPU time (``time.thread_time``), which
other load on a shared machine does not inflate; the wall-time percentiles it does (the
load average is printed).

    .venv/bin/python tests/bench/bench_vo.py [--frames 300] [--work /tmp/hdlr-bench-vo]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from core.calibration.alignment import fit_rigid  # noqa: E402
from drivers.euroc_sequence import EurocSequence  # noqa: E402
from drivers.stereo_types import TrackingState, iterate  # noqa: E402
from gateway.cli.fuse import read_tum  # noqa: E402


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def _ensure_sequence(path: Path, frames: int, preset_name: str, seed: int) -> None:
    from sim_drivers.stereo_sequence import preset, write_sequence

    if (path / "groundtruth.tum").is_file() and len(read_tum(path / "groundtruth.tum").t_ns) == frames:
        return
    p = preset(preset_name)
    t0 = time.perf_counter()
    write_sequence(path, frames, p["rate_hz"], p["width"], p["height"], p["effects"], seed=seed)
    print(f"rendered {frames} {preset_name} frames into {path} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


def _ensure_vocabulary(work: Path, images: int) -> Path:
    from drivers.orb_vocabulary import extract_orb_descriptors, save_vocabulary, train_vocabulary

    voc = work / "site_voc.txt"
    if voc.is_file():
        return voc
    train_dir = work / "train"
    _ensure_sequence(train_dir, images, "easy", seed=11)
    with EurocSequence(train_dir) as seq:
        lefts = [f.left for f in iterate(seq)]
    t0 = time.perf_counter()
    desc, index = extract_orb_descriptors(lefts, n_features=1000)
    save_vocabulary(train_vocabulary(desc, index, k=10, levels=4), voc)
    print(
        f"trained {voc} from {len(lefts)} images ({len(desc)} descriptors) in {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )
    return voc


def _run(backend, frames, pid: int | None):
    poses, times, states, cpu_here = [], [], [], 0.0
    cpu0 = _cpu_seconds(pid) if pid else 0.0
    for frame in frames:
        t0, c0 = time.perf_counter(), time.thread_time()
        r = backend.track(frame.left, frame.right, frame.t_ns * 1e-9)
        wall = time.perf_counter() - t0
        cpu_here += time.thread_time() - c0
        times.append(getattr(backend, "last_track_s", wall) if pid else wall)
        states.append(r.state)
        poses.append(r.T_vo_cam[:3, 3].copy() if r.T_vo_cam is not None and r.state == TrackingState.OK else None)
    # In-process backend: this thread's CPU time (unaffected by other load on the machine).
    cpu = (_cpu_seconds(pid) - cpu0) / len(frames) if pid else cpu_here / len(frames)
    return poses, np.array(times), states, cpu


def _tool_masks(seq_dir: Path, calib) -> tuple[np.ndarray, np.ndarray] | None:
    """Left/right masks of the tool marker plate (rigid with the camera, markers.yaml), 10 px margin."""
    import yaml

    from core.se3 import transform_from_pose
    from sim_drivers.stereo_scene import marker_plate_masks

    doc = yaml.safe_load((seq_dir / "markers.yaml").read_text())
    tool = doc.get("tool_marker")
    if tool is None:
        return None
    T_cam_tool = transform_from_pose(tool["position"], tool["quaternion_wxyz"])
    half = 0.5 * tool["size_m"] * 1.6  # the plate: square + 0.25 size margin each side, + slack
    return marker_plate_masks(T_cam_tool, half, calib, dilate_px=21)


def _metrics(poses, truth: np.ndarray) -> dict:
    ok = np.array([p is not None for p in poses])
    est = np.array([p for p in poses if p is not None])
    gt = truth[ok]
    R, t = fit_rigid(est, gt)
    ate = float(np.sqrt(np.mean(np.sum((est @ R.T + t - gt) ** 2, axis=1))))
    last = int(np.nonzero(ok)[0][-1])
    travelled = float(np.sum(np.linalg.norm(np.diff(truth[: last + 1], axis=0), axis=1)))
    drift = float(np.linalg.norm(est[-1] - gt[-1]) / travelled)
    return {"tracked": int(ok.sum()), "lost": int((~ok).sum()), "ate": ate, "drift": drift, "travelled": travelled}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--work", default="/tmp/hdlr-bench-vo")
    ap.add_argument("--train-images", type=int, default=80)
    ap.add_argument("--backends", default="opencv,orbslam3")
    args = ap.parse_args(argv)
    work = Path(args.work)
    seq_dir = work / f"hard_{args.frames}"
    _ensure_sequence(seq_dir, args.frames, "hard", seed=0)
    truth = read_tum(seq_dir / "groundtruth.tum").position
    with EurocSequence(seq_dir) as seq:
        frames = list(iterate(seq))
    calib = seq.calibration
    K, b, w, h = calib.K_left, calib.baseline_m, calib.width, calib.height
    masks = _tool_masks(seq_dir, calib)
    rows = {}
    variants = [("tool masked", masks), ("tool in view", None)] if masks is not None else [("", None)]
    for label, mask in variants:
        if "opencv" in args.backends:
            from drivers.vo_opencv import OpenCvStereoVO

            cv2.setNumThreads(1)
            vo = OpenCvStereoVO(K, b, w, h, static_mask=mask)
            poses, times, states, cpu = _run(vo, frames, None)
            rows[("opencv", label)] = dict(
                _metrics(poses, truth),
                p50=np.median(times),
                p95=np.percentile(times, 95),
                cpu=cpu,
                extra=f"{vo.n_relocalisations} relocalisations, {vo.n_reanchors} "
                f"re-anchors, {len(vo.keyframes)} keyframes",
            )
        if "orbslam3" in args.backends:
            from drivers.vo_orbslam3 import Orbslam3VO

            vo = Orbslam3VO(K, b, w, h, _ensure_vocabulary(work, args.train_images), fps=30.0, static_mask=mask)
            try:
                poses, times, states, cpu = _run(vo, frames, vo.worker_pid)
            finally:
                vo.close()
            rows[("orbslam3", label)] = dict(
                _metrics(poses, truth),
                p50=np.median(times),
                p95=np.percentile(times, 95),
                cpu=cpu,
                extra=f"{vo.restarts} worker restarts",
            )
    print(
        f"\nVO on {args.frames} frames, preset hard, {w}x{h} @ 30 Hz "
        f"(path {next(iter(rows.values()))['travelled']:.2f} m; load average {os.getloadavg()[0]:.1f} "
        f"on {os.cpu_count()} CPUs)\n"
    )
    print(
        "| backend | tool marker | tracked | lost | ATE [mm] | drift [% of path] | p50 [ms] | p95 [ms] | "
        "CPU/frame [ms] | notes |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (name, label), r in rows.items():
        cpu = f"{r['cpu'] * 1e3:.1f}"
        print(
            f"| {name} | {label} | {r['tracked']} | {r['lost']} | {r['ate'] * 1e3:.1f} | {r['drift'] * 100:.2f} | "
            f"{r['p50'] * 1e3:.1f} | {r['p95'] * 1e3:.1f} | {cpu} | {r['extra']} |"
        )
    for _label, _mask in variants:
        if ("opencv", _label) in rows and ("orbslam3", _label) in rows:
            a, o = rows[("opencv", _label)], rows[("orbslam3", _label)]
            print(
                f"| opencv/orbslam3 | {_label} | | | {a['ate'] / o['ate']:.2f} | "
                f"{a['drift'] / max(o['drift'], 1e-12):.2f} | {a['p50'] / o['p50']:.2f} | "
                f"{a['p95'] / o['p95']:.2f} | "
                f"{a['cpu'] / o['cpu']:.2f} | targets: ATE <= 1.5, time <= 0.5 |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
