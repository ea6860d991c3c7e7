"""Synthetic stereo sequences with ground truth, in the EuRoC layout, for the VO backends
and the marker detection (docs/architecture.md "Simulation"; thesis ch. 3 on P-I: ORB-SLAM2 Stereo on a ZED
at 672×376 in front of a textured test wall; P-V markers, docs/methods.md §7).

``write_sequence`` drives the simulated crane (:class:`~sim_drivers.plant.Plant`, default
HIAB033-like truth) along a sped-up, smaller version of its scripted motion, so that in
~10 s (300 frames at 30 Hz) the camera travels a few metres and turns by a few tens of
degrees while the wall stays in view, renders each true camera pose and writes:

* ``mav0/cam0|cam1/{data/<t_ns>.png, data.csv, sensor.yaml}`` through
  :class:`drivers.euroc_sequence.EurocWriter` (rectified ideal rig, ``T_BS`` = identity for
  the left camera);
* ``groundtruth.tum``: the left camera in the ``vo`` frame (the left camera at the first
  frame, so the first pose is the identity), one line ``t tx ty tz qx qy qz qw`` per frame,
  ``t`` the image stamp in seconds;
* ``markers.yaml``: the OOI markers' true poses and corners in ``vo``, the tool marker's
  pose in the camera frame, per frame too (it is constant: camera and tool are rigid on the
  TCP).  Quaternions there are w-x-y-z (keys say so).

Presets: ``easy`` (no effects) and ``hard`` (motion blur, exposure ramps and steps,
left/right gain mismatch, noise, vignetting), both 672×376 at 30 Hz.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from core.se3 import pose_from_transform
from drivers.euroc_sequence import EurocWriter
from drivers.stereo_types import StereoCalibration, StereoFrame
from sim_drivers.plant import Plant, PlantParams, ScriptedMotion, default_hiab033_params
from sim_drivers.stereo_render import RenderEffects, StereoRenderer
from sim_drivers.stereo_scene import Scene

ZED_FX_AT_672 = 350.0  # ZED at VGA (672×376): fx ≈ 350 px, 12 cm baseline
ZED_BASELINE_M = 0.12
WALL_DISTANCE_M = 2.5
T0_NS = 1_000_000_000  # first stamp: 1 s, so no file is called 0.png

PRESETS: dict[str, dict] = {
    "easy": {"width": 672, "height": 376, "rate_hz": 30.0, "effects": RenderEffects()},
    "hard": {
        "width": 672,
        "height": 376,
        "rate_hz": 30.0,
        "effects": RenderEffects(
            noise_sigma=3.0,
            exposure_time_s=0.015,
            max_blur_samples=6,
            gain_ramp_amplitude=0.2,
            gain_ramp_period_s=6.0,
            gain_step=0.15,
            gain_step_interval_s=2.5,
            right_gain=0.88,
            vignetting=0.25,
        ),
    },
}

# The crane's script (sim_drivers/plant.py) runs 15-40 s periods with amplitudes up to 0.6 rad;
# the sequence runs it SPEEDUP times faster with these amplitudes [rad], which keeps the
# wall in view from 2.5 m over 300 frames at 30 Hz while the camera moves ~3.8 m along its
# path (up to 1.2 m from the start) and turns by up to ~33°.
SPEEDUP = 3.0
SEQUENCE_AMPLITUDE = (0.3, 0.1, 0.12, 0.12, 0.10, 0.25)


def preset(name: str) -> dict:
    """``{"width", "height", "rate_hz", "effects"}`` of a named preset."""
    if name not in PRESETS:
        raise ValueError(f"unknown stereo sequence preset {name!r}; expected one of {sorted(PRESETS)}")
    return dict(PRESETS[name])


def crane_motion(
    params: PlantParams | None = None, speedup: float = SPEEDUP, amplitude=SEQUENCE_AMPLITUDE
) -> Callable[[float], np.ndarray]:
    """``t_s -> T_base_cam``: the true plant (kinematic errors, bending) placed on the
    sped-up script at each instant (the script's joint path itself, not the servo's lag,
    so the trajectory is a pure function of time)."""
    params = default_hiab033_params() if params is None else params
    if not (math.isfinite(speedup) and speedup > 0):
        raise ValueError(f"speedup must be > 0, got {speedup!r}")
    script = params.script
    amp = np.asarray(amplitude, dtype=float).reshape(-1)
    if amp.size != script.n_joints:
        raise ValueError(f"amplitude needs {script.n_joints} values (one per joint), got {amp.size}")
    fast = ScriptedMotion(script.centre, amp, script.period_s[:, 0] / speedup, script.phase[:, 0])
    plant = Plant(params)

    def motion(t_s: float) -> np.ndarray:
        plant.reset(fast.position(t_s), t_s)
        return plant.T_base_cam()

    motion.params = params  # type: ignore[attr-defined]
    return motion


def _clean(x: float) -> float:
    """Rounded to 1e-9, and never -0.0 (it would print as "-0.0")."""
    return round(float(x), 9) + 0.0


def _pose_entry(T: np.ndarray) -> dict:
    p, q = pose_from_transform(T)
    return {"position": [_clean(x) for x in p], "quaternion_wxyz": [_clean(x) for x in q]}


def write_sequence(
    out_dir: str | os.PathLike,
    n_frames: int,
    rate_hz: float = 30.0,
    width: int = 672,
    height: int = 376,
    effects: RenderEffects | None = None,
    seed: int = 0,
    *,
    motion: Callable[[float], np.ndarray] | None = None,
    scene: Scene | None = None,
    fx: float | None = None,
    baseline_m: float = ZED_BASELINE_M,
    texel_m: float | None = None,
    tool_marker: bool = True,
) -> dict:
    """Render ``n_frames`` along ``motion`` (``t_s -> T_base_cam``, default
    :func:`crane_motion`) into ``out_dir`` (see the module docstring).  ``scene`` defaults to
    the rock wall facing the first pose at 2.5 m with the default OOI markers and the plant's
    tool marker; ``fx`` to the ZED's 350 px scaled to ``width``; ``texel_m`` to half the pixel
    footprint on the wall; ``tool_marker`` False leaves the tool marker out (it sits still
    in the image, which some VO tests may not want).  Returns a summary (paths, counts, wall coverage min/mean)."""
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise ValueError(f"n_frames must be an integer >= 1, got {n_frames!r}")
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
        raise ValueError(f"rate_hz must be in (0, 1000], got {rate_hz!r}")
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 16 <= v <= 8192:
            raise ValueError(f"{name} must be an integer in [16, 8192], got {v!r}")
    motion = crane_motion() if motion is None else motion
    fx = ZED_FX_AT_672 * width / 672.0 if fx is None else float(fx)
    calibration = StereoCalibration.ideal(int(width), int(height), fx, baseline_m)
    T_base_cam0 = np.asarray(motion(0.0), dtype=float)
    if scene is None:
        params = getattr(motion, "params", None)
        texel = texel_m if texel_m is not None else min(0.02, max(0.002, WALL_DISTANCE_M / fx / 2.0))
        tool_kw = (
            {}
            if params is None or not tool_marker
            else {"T_tcp_cam": params.T_tcp_cam, "T_tcp_tool": params.T_tcp_tool}
        )
        scene = Scene.facing_camera(T_base_cam0, distance_m=WALL_DISTANCE_M, texel_m=texel, seed=seed, **tool_kw)
    renderer = StereoRenderer(scene, calibration, seed=seed, effects=effects)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    T_vo_base = np.linalg.inv(T_base_cam0)
    period_ns = 1e9 / float(rate_hz)
    coverage = []
    tum_lines = []
    frames_yaml = []
    tool = scene.tool_marker
    with EurocWriter(out, calibration, float(rate_hz), comment="hdlr-gateway synthetic stereo") as writer:
        for i in range(int(n_frames)):
            t_ns = T0_NS + int(round(i * period_ns))
            t_s = (t_ns - T0_NS) * 1e-9
            T_base_cam = np.asarray(motion(t_s), dtype=float)
            left, right = renderer.render(T_base_cam, t_s)
            writer.write(StereoFrame(t_ns=t_ns, left=left, right=right, index=i, rectified=True))
            coverage.append(renderer.wall_coverage(T_base_cam))
            p_vo, q_vo = pose_from_transform(T_vo_base @ T_base_cam)
            p, q = [_clean(x) for x in p_vo], [_clean(x) for x in q_vo]
            tum_lines.append(
                f"{t_ns * 1e-9:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}"
            )
            if tool is not None:
                frames_yaml.append({"t_ns": t_ns, "tool_marker_in_cam": _pose_entry(tool.T_ref_marker)})
    (out / "groundtruth.tum").write_text(
        "# t tx ty tz qx qy qz qw: left camera in vo (the first frame)\n" + "\n".join(tum_lines) + "\n"
    )
    markers_doc = {
        "frame": "vo (the left camera optical frame at the first image)",
        "dictionary": "DICT_4X4_50",
        "corner_order": "top-left, top-right, bottom-right, bottom-left of the marker image (OpenCV)",
        "markers": [
            dict(
                {"id": m.marker_id, "size_m": m.size_m},
                **_pose_entry(T_vo_base @ m.T_ref_marker),
                corners=[[_clean(x) for x in c] for c in (m.corners() @ T_vo_base[:3, :3].T + T_vo_base[:3, 3])],
            )
            for m in scene.markers
        ],
        "tool_marker": None
        if tool is None
        else dict(
            {"id": tool.marker_id, "size_m": tool.size_m, "frame": "cam (fixed: camera and tool are rigid on the TCP)"},
            **_pose_entry(tool.T_ref_marker),
        ),
        "frames": frames_yaml,
    }
    (out / "markers.yaml").write_text(yaml.safe_dump(markers_doc, sort_keys=False))
    return {
        "out_dir": str(out),
        "frames": int(n_frames),
        "width": int(width),
        "height": int(height),
        "rate_hz": float(rate_hz),
        "fx": fx,
        "baseline_m": float(baseline_m),
        "wall_coverage_min": float(min(coverage)),
        "wall_coverage_mean": float(np.mean(coverage)),
    }


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder (EuRoC layout under OUT/mav0)")
    p.add_argument("--frames", type=int, required=True, help="number of stereo pairs")
    p.add_argument("--preset", choices=sorted(PRESETS), default="easy", help="image effects and default size/rate")
    p.add_argument("--width", type=int, help="image width (default: the preset's)")
    p.add_argument("--height", type=int, help="image height (default: the preset's)")
    p.add_argument("--rate-hz", type=float, help="frame rate (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="texture and noise seed")


def cmd_stereo_sequence(args: argparse.Namespace) -> int:
    cfg = preset(args.preset)
    summary = write_sequence(
        args.out,
        args.frames,
        rate_hz=args.rate_hz or cfg["rate_hz"],
        width=args.width or cfg["width"],
        height=args.height or cfg["height"],
        effects=cfg["effects"],
        seed=args.seed,
    )
    print(
        f"wrote {summary['frames']} stereo pairs {summary['width']}x{summary['height']} at "
        f"{summary['rate_hz']:g} Hz to {summary['out_dir']} (wall coverage min {summary['wall_coverage_min']:.2f},"
        f" mean {summary['wall_coverage_mean']:.2f})"
    )
    return 0


def register_stereo_sequence(sim_subparsers) -> argparse.ArgumentParser:
    """Add ``stereo-sequence`` to the ``sim`` sub-command's sub-parsers
    (``hdlr-gateway sim stereo-sequence --out DIR --frames N [--preset easy|hard] ...``)."""
    p = sim_subparsers.add_parser(
        "stereo-sequence",
        help="render a synthetic stereo sequence (EuRoC layout) with ground truth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(p)
    p.set_defaults(func=cmd_stereo_sequence)
    return p
