"""Benchmark: P-III's comparison (Tables III–V) on simulated data, and the cost of the HMM.

1. HMM vs CPD vs paired least squares (and ICP, P-I/P-II's method) with Gaussian noise
   added to the sensor's X position at SNR 10, 20 and 30 dB, several seeds.  SNR here is
   ``10·log10(P_signal / P_noise)`` of the X-coordinate series of the sensor trajectory,
   with ``P_signal`` its variance (the series minus its mean: the mean is only where the
   frame's origin happens to be) and ``P_noise = σ²`` of the added noise.  Every pose also
   carries a small base noise (5 mm, 0.3°), the stand-in for the kinematic and VO errors of
   the real crane; the sensor sits on the TCP with a 3–4° mount rotation (the model of
   every method here).  Printed per SNR and method, mean ± standard deviation over seeds:
   the calibration error (RMS over the clean trajectory of the distance between its points
   mapped with the estimated and with the true T_base_world; the rotation error of
   T_base_world) and the residual RMSE after calibration as P-III's tables give it
   (calibrated sensor vs kinematic TCP, which includes the injected noise).  A second
   table: 3 % outliers (VO-like jumps of 0.3–1 m) with 10 mm / 0.5° noise.
2. HMM wall time on 3000 poses with and without correspondences on one core (targets
   ≤ 1 s and ≤ 10 s), with least squares on the same data as the baseline.

Prints markdown tables, asserts nothing.

    .venv/bin/python tests/bench/bench_calibration_snr.py [--seeds 5] [--poses 1000]
"""

from __future__ import annotations

import os

# One core, as the targets are stated; set before numpy loads its BLAS.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from core.calibration.cpd import calibrate_cpd  # noqa: E402
from core.calibration.hmm import calibrate_hmm  # noqa: E402
from core.calibration.icp import calibrate_icp  # noqa: E402
from core.calibration.lsq import calibrate_lsq  # noqa: E402
from core.calibration.trajectory import PoseTrajectory  # noqa: E402

# the same synthetic crane sweep and extrinsics as the tests
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/
from test_calibration_methods import T_BASE_WORLD, T_TCP_SENSOR, boom_sweep  # noqa: E402

METHODS = {
    "HMM": calibrate_hmm,
    "HMM (time corr.)": lambda r, s: calibrate_hmm(r, s, correspondence=True),
    "CPD": calibrate_cpd,
    "least squares": calibrate_lsq,
    "ICP": calibrate_icp,
}


def case(
    n: int,
    seed: int,
    snr_db: float | None,
    sigma_m: float = 0.005,
    sigma_deg: float = 0.3,
    outlier_fraction: float = 0.0,
):
    """(robot, noisy sensor, clean sensor); outliers are VO-like jumps of 0.3–1 m."""
    t, T_base_tcp = boom_sweep(n, seed, duration_s=60.0)
    clean = np.linalg.inv(T_BASE_WORLD) @ T_base_tcp @ T_TCP_SENSOR
    rng = np.random.default_rng(1000 + seed)
    noisy = clean.copy()
    noisy[:, :3, 3] += rng.normal(0.0, sigma_m, (n, 3))
    noisy[:, :3, :3] = (
        Rotation.from_rotvec(rng.normal(0.0, np.radians(sigma_deg), (n, 3))).as_matrix() @ noisy[:, :3, :3]
    )
    if snr_db is not None:
        signal_power = np.var(clean[:, 0, 3])
        noisy[:, 0, 3] += rng.normal(0.0, np.sqrt(signal_power / 10 ** (snr_db / 10)), n)
    if outlier_fraction > 0:
        jumped = rng.choice(np.arange(1, n), int(round(outlier_fraction * n)), replace=False)
        direction = rng.normal(size=(len(jumped), 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        noisy[jumped, :3, 3] += direction * rng.uniform(0.3, 1.0, (len(jumped), 1))
    return (
        PoseTrajectory(t, T_base_tcp, "robot"),
        PoseTrajectory(t, noisy, "sensor"),
        PoseTrajectory(t, clean, "sensor"),
    )


def calibration_error(result, clean: PoseTrajectory) -> tuple[float, float]:
    T = result.T_base_world
    d = (clean.positions @ T[:3, :3].T + T[:3, 3]) - (clean.positions @ T_BASE_WORLD[:3, :3].T + T_BASE_WORLD[:3, 3])
    rotation = Rotation.from_matrix(T[:3, :3].T @ T_BASE_WORLD[:3, :3]).magnitude()
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), float(np.degrees(rotation))


def snr_table(seeds: int, poses: int) -> None:
    print(f"\n## Calibration error vs SNR on the sensor's X position ({poses} poses, {seeds} seeds, mean ± sd)\n")
    print(
        "| SNR (dB) | method | position error (mm) | rotation error (°) | residual pos. RMSE (mm) "
        "| residual orient. RMSE (°) | iterations |"
    )
    print("|---|---|---|---|---|---|---|")
    for snr_db in (10.0, 20.0, 30.0):
        rows_for(f"{snr_db:.0f}", [case(poses, seed, snr_db) for seed in range(seeds)])
    print(
        f"\n## With 3 % outliers (jumps of 0.3–1 m), 10 mm / 0.5° noise, no SNR noise ({poses} poses, {seeds} seeds)\n"
    )
    print(
        "| case | method | position error (mm) | rotation error (°) | residual pos. RMSE (mm) "
        "| residual orient. RMSE (°) | iterations |"
    )
    print("|---|---|---|---|---|---|---|")
    rows_for("3 % outliers", [case(poses, seed, None, 0.01, 0.5, 0.03) for seed in range(seeds)])


def rows_for(label: str, cases) -> None:
    rows: dict[str, list[tuple[float, ...]]] = {name: [] for name in METHODS}
    for robot, sensor, clean in cases:
        for name, method in METHODS.items():
            result = method(robot, sensor)
            position, rotation = calibration_error(result, clean)
            stats = result.residual_stats()
            rows[name].append(
                (
                    position * 1e3,
                    rotation,
                    stats["position_rmse_m"] * 1e3,
                    stats["orientation_rmse_deg"],
                    result.iterations,
                )
            )
    for name, values in rows.items():
        a = np.array(values)
        cells = " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in zip(a[:, :4].mean(0), a[:, :4].std(0)))
        print(f"| {label} | {name} | {cells} | {a[:, 4].mean():.0f} |")


def timing(poses: int = 3000, repeats: int = 3) -> None:
    robot, sensor, _ = case(poses, seed=0, snr_db=20.0)
    print(
        f"\n## Wall time on {poses} poses, one core ({platform.processor() or platform.machine()}, "
        f"median of {repeats})\n"
    )
    print("| method | time (s) | iterations | target |")
    print("|---|---|---|---|")
    runs = [
        ("least squares (baseline)", lambda: calibrate_lsq(robot, sensor), "—"),
        ("HMM, time correspondences", lambda: calibrate_hmm(robot, sensor, correspondence=True), "≤ 1 s"),
        ("HMM, correspondence-free (max_points=1000)", lambda: calibrate_hmm(robot, sensor), "≤ 10 s"),
        (
            f"HMM, correspondence-free (max_points={poses}, 32-NN posterior)",
            lambda: calibrate_hmm(robot, sensor, max_points=poses),
            "≤ 10 s",
        ),
        ("CPD, correspondence-free (max_points=1000)", lambda: calibrate_cpd(robot, sensor), "—"),
    ]
    for name, run, target in runs:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            result = run()
            times.append(time.perf_counter() - start)
        print(f"| {name} | {np.median(times):.3f} | {result.iterations} | {target} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--poses", type=int, default=1000, help="poses per trajectory in the SNR table")
    parser.add_argument("--skip-timing", action="store_true")
    args = parser.parse_args()
    snr_table(args.seeds, args.poses)
    if not args.skip_timing:
        timing()


if __name__ == "__main__":
    main()
