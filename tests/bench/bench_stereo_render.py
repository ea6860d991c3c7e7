"""Render time of the synthetic stereo camera (target: ≤ 10 ms per pair at 672×376 on one
core, so a 30-40 Hz simulated ZED fits the camera process).

    .venv/bin/python tests/bench/bench_stereo_render.py [--frames 200] [--width 672 --height 376]
                                                       [--threads 1] [--preset easy|hard]

Prints scene build time, per-pair render time (median, p90, max) along the crane motion,
and the FAST/ORB corner counts of the first frame.  ``--threads`` is OpenCV's thread count
(1 = the one-core figure).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from drivers.stereo_types import StereoCalibration  # noqa: E402
from sim_drivers.stereo_render import StereoRenderer  # noqa: E402
from sim_drivers.stereo_scene import Scene  # noqa: E402
from sim_drivers.stereo_sequence import WALL_DISTANCE_M, ZED_FX_AT_672, crane_motion, preset  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--width", type=int, default=672)
    p.add_argument("--height", type=int, default=376)
    p.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (1: one core)")
    p.add_argument("--preset", default="easy", help="effects preset: easy or hard")
    args = p.parse_args(argv)
    cv2.setNumThreads(args.threads)
    motion = crane_motion()
    fx = ZED_FX_AT_672 * args.width / 672.0
    texel = min(0.02, max(0.002, WALL_DISTANCE_M / fx / 2.0))
    t0 = time.perf_counter()
    scene = Scene.facing_camera(
        motion(0.0), texel_m=texel, T_tcp_cam=motion.params.T_tcp_cam, T_tcp_tool=motion.params.T_tcp_tool
    )
    t_scene = time.perf_counter() - t0
    calib = StereoCalibration.ideal(args.width, args.height, fx, 0.12)
    renderer = StereoRenderer(scene, calib, effects=preset(args.preset)["effects"])
    poses = [motion(i / 30.0) for i in range(args.frames)]
    renderer.render(poses[0], 0.0)  # warm-up (allocations, caches)
    times = []
    for i, T in enumerate(poses):
        t0 = time.perf_counter()
        left, right = renderer.render(T, i / 30.0)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    # baseline, same run: one bilinear cv2.remap of the level-0 texture per image of the
    # pair along a smooth map (2 texels per pixel, rotated 10°): the floor of any
    # texture-mapping renderer at this size
    u = np.arange(args.width, dtype=np.float32)[None, :]
    v = np.arange(args.height, dtype=np.float32)[:, None]
    c, s = np.float32(2 * np.cos(0.17)), np.float32(2 * np.sin(0.17))
    mx = (100 + c * u - s * v + 0 * v).astype(np.float32)
    my = (400 + s * u + c * v).astype(np.float32)
    base = []
    for _ in range(max(20, args.frames // 2)):
        t0 = time.perf_counter()
        cv2.remap(scene.albedo, mx, my, cv2.INTER_LINEAR)
        cv2.remap(scene.albedo, mx, my, cv2.INTER_LINEAR)
        base.append(time.perf_counter() - t0)
    base_ms = np.median(base) * 1e3
    base_min_ms = np.min(base) * 1e3
    first_left, _ = renderer.render(poses[0], 0.0)
    n_fast = len(cv2.FastFeatureDetector_create(threshold=20).detect(first_left))
    n_orb = len(cv2.ORB_create(nfeatures=3000).detect(first_left))
    print(
        f"stereo render {args.width}x{args.height}, preset {args.preset}, OpenCV threads {args.threads}, "
        f"{args.frames} pairs along the crane motion"
    )
    print(
        f"  scene build: {t_scene:.2f} s "
        f"({scene.texture_shape[1]}x{scene.texture_shape[0]} texels of {texel * 1e3:.1f} mm)"
    )
    print(
        f"  per pair: median {np.median(ms):.2f} ms, p90 {np.percentile(ms, 90):.2f} ms, max {ms.max():.2f} ms, "
        f"min {ms.min():.2f} ms (the least disturbed by other load) -> {1e3 / np.median(ms):.0f} pairs/s"
    )
    print(
        f"  baseline (2 plain remaps of the texture, same run): median {base_ms:.2f} ms, min {base_min_ms:.2f} ms "
        f"-> the full render costs {np.median(ms) / base_ms:.1f}x the baseline (median), "
        f"{ms.min() / base_min_ms:.1f}x (min)"
    )
    print(f"  target: <= 10 ms per pair; load average during the run {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"  first frame corners: FAST(20) {n_fast}, ORB {n_orb}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
