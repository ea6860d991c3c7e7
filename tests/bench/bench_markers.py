"""Benchmark: ArUco marker position error at 2 m after a 10-frame average (P-V's tool and
OOI markers, docs/methods.md §7), per corner refinement; target <= 5 mm.

Scene: 1280x720 pinhole camera (fx = fy = ``--fx``, no distortion), one 10 cm DICT_4X4_50
marker at 2 m depth, random lateral position inside the image, random tilt up to
``--max-tilt-deg`` and any in-plane rotation; exact renders (``sim_drivers.stereo_render.
render_marker_view``).  Per pose ``--frames`` frames, each with its own sensor noise
(Gaussian, sigma ``--noise`` grey levels, after an optional Gaussian optical blur
``--blur-px``) and a small pose jitter (``--jitter-mm`` /
``--jitter-deg`` per axis, boom vibration), averaged by ``MarkerPoseAverager``; the error is
that of the average against the nominal pose.  Baselines from the same frames: the
single-frame error, and the 10-frame average of poses from OpenCV's corners as they come
(no bias correction; for ``edge`` those of ``none``).  Prints a
markdown table, asserts nothing.

    .venv/bin/python tests/bench/bench_markers.py [--poses 100] [--fx 900] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from drivers.aruco_markers import REFINEMENTS, MarkerDetector, MarkerPoseAverager
from sim_drivers.stereo_render import render_marker_view

WIDTH, HEIGHT = 1280, 720
SIZE_M = 0.1
DEPTH_M = 2.0
MARKER_ID = 7
TARGET_MM = 5.0


def random_pose(rng: np.random.Generator, K: np.ndarray, max_tilt_deg: float) -> np.ndarray:
    """A marker facing the camera at DEPTH_M, tilted by up to max_tilt_deg, anywhere in the
    image with a margin of one marker side."""
    margin_px = K[0, 0] * SIZE_M / DEPTH_M * 1.5
    u = rng.uniform(margin_px, WIDTH - 1 - margin_px)
    v = rng.uniform(margin_px, HEIGHT - 1 - margin_px)
    axis = rng.normal(size=2)
    tilt = Rotation.from_rotvec(np.r_[axis / np.linalg.norm(axis), 0.0] * math.radians(rng.uniform(0, max_tilt_deg)))
    spin = Rotation.from_euler("z", rng.uniform(-math.pi, math.pi))
    T = np.eye(4)
    T[:3, :3] = (Rotation.from_euler("x", math.pi) * tilt * spin).as_matrix()
    T[:3, 3] = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]) * DEPTH_M
    return T


def jittered(T: np.ndarray, rng: np.random.Generator, jitter_m: float, jitter_rad: float) -> np.ndarray:
    J = T.copy()
    J[:3, 3] += rng.normal(0.0, jitter_m, 3)
    J[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, jitter_rad, 3)).as_matrix() @ T[:3, :3]
    return J


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=100)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--fx", type=float, default=900.0)
    ap.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, grey levels")
    ap.add_argument("--blur-px", type=float, default=0.0, help="Gaussian optical blur sigma, pixels")
    ap.add_argument("--jitter-mm", type=float, default=0.5)
    ap.add_argument("--jitter-deg", type=float, default=0.05)
    ap.add_argument("--max-tilt-deg", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cv2.setNumThreads(1)  # per-frame cost as in the camera process (one core), comparable across runs

    K = np.array([[args.fx, 0.0, (WIDTH - 1) / 2.0], [0.0, args.fx, (HEIGHT - 1) / 2.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(args.seed)
    methods = list(REFINEMENTS)
    detectors = {m: MarkerDetector(K, refinement=m, default_size_m=SIZE_M) for m in methods}
    errors = {m: {"single": [], "average": [], "raw_average": []} for m in methods}
    detected = {m: 0 for m in methods}
    ambiguous = {m: 0 for m in methods}
    full_windows = {m: 0 for m in methods}
    detect_s = {m: 0.0 for m in methods}
    render_s = 0.0
    for _ in range(args.poses):
        T_true = random_pose(rng, K, args.max_tilt_deg)
        averagers = {m: MarkerPoseAverager(window=args.frames) for m in methods}
        raw_averagers = {m: MarkerPoseAverager(window=args.frames) for m in methods}
        last = {m: None for m in methods}
        last_raw = {m: None for m in methods}
        for _frame in range(args.frames):
            T_frame = jittered(T_true, rng, args.jitter_mm * 1e-3, math.radians(args.jitter_deg))
            t0 = time.perf_counter()
            image = render_marker_view(K, T_frame, MARKER_ID, SIZE_M, WIDTH, HEIGHT).astype(np.float32)
            if args.blur_px > 0:  # optics before the sensor: blur the scene, then add the sensor's noise
                image = cv2.GaussianBlur(image, (0, 0), args.blur_px)
            image = np.clip(np.round(image + rng.normal(0.0, args.noise, image.shape)), 0, 255).astype(np.uint8)
            render_s += time.perf_counter() - t0
            for m, detector in detectors.items():
                t0 = time.perf_counter()
                corners = [c for i, c in detector.detect_corners(image) if i == MARKER_ID]
                found = [detector.estimate_pose(MARKER_ID, detector.refine_corners(image, c), SIZE_M) for c in corners]
                detect_s[m] += time.perf_counter() - t0  # what detect() does for this marker
                found = [o for o in found if o is not None]
                # OpenCV's corners as they come (no bias correction, no edge fit): the baseline
                raw = [o for o in (detector.estimate_pose(MARKER_ID, c, SIZE_M) for c in corners) if o is not None]
                last[m] = averagers[m].update(found).get(MARKER_ID)
                last_raw[m] = raw_averagers[m].update(raw).get(MARKER_ID)
                if found:
                    detected[m] += 1
                    ambiguous[m] += found[0].ambiguous
                    errors[m]["single"].append(np.linalg.norm(found[0].T_cam_marker[:3, 3] - T_frame[:3, 3]))
        for m in methods:
            if last[m] is not None:
                errors[m]["average"].append(np.linalg.norm(last[m][:3, 3] - T_true[:3, 3]))
                full_windows[m] += averagers[m].count(MARKER_ID) == args.frames
            if last_raw[m] is not None:
                errors[m]["raw_average"].append(np.linalg.norm(last_raw[m][:3, 3] - T_true[:3, 3]))

    n_frames = args.poses * args.frames
    print(
        f"# ArUco marker position error at {DEPTH_M:g} m, {WIDTH}x{HEIGHT}, fx {args.fx:g} px, "
        f"{SIZE_M * 100:g} cm marker ({args.fx * SIZE_M / DEPTH_M:.0f} px), {args.frames}-frame average"
    )
    print(
        f"{args.poses} random poses (tilt <= {args.max_tilt_deg:g} deg, any spin), noise sigma {args.noise:g} "
        f"grey levels, blur sigma {args.blur_px:g} px, jitter {args.jitter_mm:g} mm / {args.jitter_deg:g} deg "
        f"per axis per frame, seed {args.seed}; "
        f"{platform.processor() or platform.machine()}, OpenCV {cv2.__version__}, 1 thread; "
        f"render {render_s / n_frames * 1e3:.1f} ms/frame\n"
    )
    print(
        "| refinement | detected | ambiguous | full windows | single frame mean / p95 (mm) "
        "| 10-frame mean (mm) | p95 (mm) | max (mm) | OpenCV corners uncorrected: mean / p95 (mm) | detect ms/frame "
        f"| p95 <= {TARGET_MM:g} mm |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for m in methods:
        single = np.array(errors[m]["single"]) * 1e3
        average = np.array(errors[m]["average"]) * 1e3
        raw = np.array(errors[m]["raw_average"]) * 1e3

        def stat(a, q):
            return f"{np.percentile(a, q):.2f}" if a.size else "-"

        mean = lambda a: f"{a.mean():.2f}" if a.size else "-"  # noqa: E731
        ok = average.size == args.poses and np.percentile(average, 95) <= TARGET_MM
        print(
            f"| {m} | {detected[m] / n_frames:.1%} | {ambiguous[m] / max(detected[m], 1):.1%} "
            f"| {full_windows[m]}/{args.poses} | {mean(single)} / {stat(single, 95)} | {mean(average)} "
            f"| {stat(average, 95)} | {f'{average.max():.2f}' if average.size else '-'} "
            f"| {mean(raw)} / {stat(raw, 95)} | {detect_s[m] / n_frames * 1e3:.1f} | {'yes' if ok else 'no'} |"
        )


if __name__ == "__main__":
    main()
