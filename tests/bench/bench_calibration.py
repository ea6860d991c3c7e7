"""Benchmark: calibration-induced TCP error and wall time of every calibration method
(docs/methods.md §6, P-III Table 2 style) against OpenCV's robot-world-hand-eye solvers.

Data: ``sim_drivers.calibration_data`` with the bundled default.yaml (the HIAB033-like
crane), 3000 sensor poses at 30 Hz, 10 mm / 0.5° sensor noise per axis, 3 % gross
outliers, gravity bending on, no time offset (OpenCV has no delay term), 100 Hz joint
readings.  The kinematic TCP is the nominal (rigid) chain, so it misses the bending.

Figure of merit: the TCP the gateway would compute from the *true* (noise-free) sensor
trajectory through the estimated extrinsics, ``Ẑ · B_true(t) · X̂⁻¹``, against the true bent
TCP at the same instants: position mean / max [mm], orientation mean / max [deg].  The
zero-lever-arm methods (hmm, cpd, lsq, icp: P-III's model) carry the sensor's offset from
the TCP in this error by construction.

OpenCV: ``cv2.calibrateRobotWorldHandEye`` (SHAH, LI) on pose pairs (the robot
interpolated at the sensor stamps); Park is a hand-eye method only, so
``cv2.calibrateHandEye(CALIB_HAND_EYE_PARK)`` gives X and Z follows by least squares
(chordal mean of ``B⁻¹``-mapped rotations, mean translation: ``Z = mean(A X B⁻¹)``).
Prints a markdown table and each method's ratio to Shah; asserts nothing.

    .venv/bin/python tests/bench/bench_calibration.py [--poses 3000] [--sensor camera|rigid_body]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # see tests/conftest.py: set before numpy is imported
import platform
import time

import numpy as np
from scipy.spatial.transform import Rotation

from core.calibration.dispatch import robot_at_sensor_stamps, run_calibration
from core.calibration.trajectory import CalibrationResult, PoseTrajectory
from core.se3 import make_transform, transform_inverse
from gateway.config import default_config_path, load_config
from sim_drivers.calibration_data import CalibrationDataOptions, simulate_calibration_data

PARK_MAX_POSES = 500


def tcp_error(result_X: np.ndarray, result_Z: np.ndarray, B_true: np.ndarray, T_true: np.ndarray) -> dict:
    T_hat = result_Z @ B_true @ transform_inverse(result_X)
    dp = np.linalg.norm(T_hat[:, :3, 3] - T_true[:, :3, 3], axis=1)
    dR = np.einsum("nji,njk->nik", T_hat[:, :3, :3], T_true[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {
        "pos_mean_mm": 1e3 * dp.mean(),
        "pos_max_mm": 1e3 * dp.max(),
        "rot_mean_deg": ang.mean(),
        "rot_max_deg": ang.max(),
    }


def _project_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def opencv_solvers(A: np.ndarray, B: np.ndarray):
    """(name, X, Z, seconds) for OpenCV's SHAH, LI and Park (+ least-squares Z); A = T_base_tcp,
    B = T_world_sensor, paired, model A X = Z B."""
    import cv2

    out = []
    # OpenCV's robot-world-hand-eye: ^cT_w · ^wT_b = ^cT_g · ^gT_b, i.e. (B⁻¹)(Z⁻¹) = (X⁻¹)(A⁻¹)
    cam_T_world = transform_inverse(B)
    gripper_T_base = transform_inverse(A)
    for name, flag in (
        ("opencv SHAH", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH),
        ("opencv LI", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI),
    ):
        t0 = time.perf_counter()
        R_wb, t_wb, R_cg, t_cg = cv2.calibrateRobotWorldHandEye(
            list(cam_T_world[:, :3, :3]),
            list(cam_T_world[:, :3, 3:4]),
            list(gripper_T_base[:, :3, :3]),
            list(gripper_T_base[:, :3, 3:4]),
            method=flag,
        )
        seconds = time.perf_counter() - t0
        Z = transform_inverse(make_transform(np.asarray(R_wb), np.asarray(t_wb).reshape(3)))
        X = transform_inverse(make_transform(np.asarray(R_cg), np.asarray(t_cg).reshape(3)))
        out.append((name, X, Z, seconds))
    # OpenCV's hand-eye forms the motions between every pair of poses (O(N²)): at most
    # PARK_MAX_POSES evenly spread poses go in, so that it ends in seconds
    step = max(1, int(np.ceil(len(A) / PARK_MAX_POSES)))
    A_park, cam_park = A[::step], cam_T_world[::step]
    t0 = time.perf_counter()
    R_cg, t_cg = cv2.calibrateHandEye(
        list(A_park[:, :3, :3]),
        list(A_park[:, :3, 3:4]),
        list(cam_park[:, :3, :3]),
        list(cam_park[:, :3, 3:4]),
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    X = make_transform(np.asarray(R_cg), np.asarray(t_cg).reshape(3))  # cam2gripper = T_tcp_sensor
    Zs = A @ X @ transform_inverse(B)
    Z = make_transform(_project_rotation(Zs[:, :3, :3].sum(axis=0)), Zs[:, :3, 3].mean(axis=0))
    out.append((f"opencv PARK ({len(A_park)} poses) + lsq Z", X, Z, time.perf_counter() - t0))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensor", choices=("camera", "rigid_body"), default="camera")
    ap.add_argument("--time-offset-s", type=float, default=0.0)
    ap.add_argument(
        "--methods",
        default="robust+deflection,robust,hmm,hmm+correspondence,cpd,lsq,icp,opencv",
        help="comma-separated subset",
    )
    args = ap.parse_args()
    wanted = set(args.methods.split(","))

    cfg = load_config(default_config_path())
    chain = cfg.kinematics.chain()
    opts = CalibrationDataOptions(
        poses=args.poses,
        rate_hz=30.0,
        position_noise_m=0.01,
        orientation_noise_deg=0.5,
        outliers=0.03,
        time_offset_s=args.time_offset_s,
        bending=True,
        seed=args.seed,
    )
    t0 = time.perf_counter()
    d = simulate_calibration_data(chain, cfg.sim.plant, cfg.sim.T_base_vo.matrix(), cfg.sim.T_base_mocap.matrix(), opts)
    sim_s = time.perf_counter() - t0
    robot = PoseTrajectory(d.t_robot, d.T_base_tcp, "kinematic TCP")
    if args.sensor == "camera":
        sensor = PoseTrajectory(d.t_sensor, d.T_vo_cam, "camera")
        B_true = d.T_vo_cam_true
    else:
        sensor = PoseTrajectory(d.t_sensor, d.T_mocap_rb, "rigid body")
        B_true = d.T_mocap_rb_true
    T_true = d.T_base_tcp_true_at_sensor

    from core.calibration.deflection import GravityDeflection

    deflection = GravityDeflection(chain, lift_joint=1, tilt_joint=2)
    # The registration methods start their coarse alignment from the nominal mount (as the
    # CLI does from the config): the drawings' rotation, rounded to whole degrees, no lever arm.
    X_true = np.asarray(d.truth["T_tcp_cam" if args.sensor == "camera" else "T_tcp_rb"])
    nominal = np.eye(4)
    nominal[:3, :3] = Rotation.from_euler(
        "xyz", np.round(Rotation.from_matrix(X_true[:3, :3]).as_euler("xyz", degrees=True)), degrees=True
    ).as_matrix()
    runs = {
        "robust+deflection": dict(
            method="robust",
            estimate_delay=args.time_offset_s != 0.0,
            deflection=deflection,
            joints=(d.t_robot, d.q_robot),
        ),
        "robust": dict(method="robust", estimate_delay=args.time_offset_s != 0.0),
        "hmm": dict(method="hmm", mount_guess=nominal),
        "hmm+correspondence": dict(method="hmm", correspondence=True, mount_guess=nominal),
        "cpd": dict(method="cpd", mount_guess=nominal),
        "lsq": dict(method="lsq"),
        "icp": dict(method="icp", mount_guess=nominal),
    }
    rows = []
    # import the solvers before timing (the first import of scipy.optimize etc. is not the method's time)
    import importlib

    for module in ("cpd", "hmm", "icp", "lsq", "robust"):
        importlib.import_module(f"core.calibration.{module}")

    for label, kw in runs.items():
        if label not in wanted:
            continue
        kw = dict(kw)
        method = kw.pop("method")
        t0 = time.perf_counter()
        try:
            res: CalibrationResult = run_calibration(method, robot, sensor, **kw)
        except Exception as exc:  # a failing method is a row of the table, not the end of the run
            rows.append((label, None, time.perf_counter() - t0, f"{type(exc).__name__}: {exc}"[:80]))
            continue
        seconds = time.perf_counter() - t0
        rows.append(
            (
                label,
                tcp_error(res.T_tcp_sensor, res.T_base_world, B_true, T_true),
                seconds,
                f"δ̂ {1e3 * res.time_offset_s:.1f} ms" + (f", p̂ {res.deflection}" if res.deflection else ""),
            )
        )
    if "opencv" in wanted:
        paired_robot, paired_sensor = robot_at_sensor_stamps(robot, sensor)
        keep = np.isin(d.t_sensor, paired_sensor.t)
        for name, X, Z, seconds in opencv_solvers(paired_robot.T, paired_sensor.T):
            rows.append((name, tcp_error(X, Z, B_true[keep], T_true[keep]), seconds, ""))

    shah = next((r[1] for r in rows if r[0] == "opencv SHAH" and r[1] is not None), None)
    print(
        f"# calibration benchmark: {args.poses} {args.sensor} poses at 30 Hz, 10 mm / 0.5° noise, 3 % outliers, "
        f"bending on, δ = {1e3 * args.time_offset_s:.0f} ms; truth: deflection p = "
        f"{d.truth['deflection_parameters']}"
    )
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}; "
        f"simulating the data set took {sim_s:.1f} s\n"
    )
    print(
        "| method | pos mean [mm] | pos max [mm] | rot mean [deg] | rot max [deg] | wall [s] "
        "| Shah / method (pos mean) | notes |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for label, err, seconds, note in rows:
        if err is None:
            print(f"| {label} | – | – | – | – | {seconds:.2f} | – | failed: {note} |")
            continue
        ratio = f"{shah['pos_mean_mm'] / err['pos_mean_mm']:.1f}×" if shah else "–"
        print(
            f"| {label} | {err['pos_mean_mm']:.2f} | {err['pos_max_mm']:.2f} | {err['rot_mean_deg']:.3f} | "
            f"{err['rot_max_deg']:.3f} | {seconds:.2f} | {ratio} | {note} |"
        )


if __name__ == "__main__":
    main()
