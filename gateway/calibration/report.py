"""Figures of a calibration result, like P-III Figs. 3-6: the trajectories before and after
alignment in 3-D, the per-axis position residuals over time, the orientation residuals and
the residual histograms (docs/methods.md §6).

The residuals shown are recomputed here on one footing for every method: each sensor pose,
mapped through the estimated extrinsics into a TCP pose in ``base``
(``T_base_world · T_world_sensor(s) · T_tcp_sensor⁻¹``), against the kinematic TCP
interpolated at ``s − δ``.  matplotlib is imported only when figures are asked for.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.calibration.trajectory import CalibrationResult, PoseTrajectory
from core.se3 import transform_inverse


def interpolate_poses(traj: PoseTrajectory, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(T (K, 4, 4), inside (len(t),) bool)``: the trajectory at the instants ``t`` that lie
    within its span (positions linearly, rotations by scipy's Slerp)."""
    from scipy.spatial.transform import Rotation, Slerp

    t = np.asarray(t, float)
    inside = (t >= traj.t[0]) & (t <= traj.t[-1])
    ti = t[inside]
    T = np.zeros((len(ti), 4, 4))
    T[:, 3, 3] = 1.0
    if len(traj) == 1:
        T[:] = traj.T[0]
        return T, inside
    for axis in range(3):
        T[:, axis, 3] = np.interp(ti, traj.t, traj.T[:, axis, 3])
    T[:, :3, :3] = Slerp(traj.t, Rotation.from_matrix(traj.rotations))(ti).as_matrix()
    return T, inside


def aligned_residuals(
    robot: PoseTrajectory, sensor: PoseTrajectory, result: CalibrationResult
) -> dict[str, np.ndarray]:
    """Per paired instant: time, robot TCP, sensor-derived TCP, position residual (per axis,
    robot minus sensor) and orientation residual angle [rad]."""
    T_robot, inside = interpolate_poses(robot, sensor.t - result.time_offset_s)
    T_mapped = result.T_base_world @ sensor.T[inside] @ transform_inverse(np.asarray(result.T_tcp_sensor, float))
    dp = T_robot[:, :3, 3] - T_mapped[:, :3, 3]
    dR = np.einsum("nji,njk->nik", T_robot[:, :3, :3], T_mapped[:, :3, :3])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return {"t": sensor.t[inside], "robot": T_robot, "mapped": T_mapped, "position": dp, "orientation": np.arccos(cos)}


def write_report(
    out_dir: str | Path, robot: PoseTrajectory, sensor: PoseTrajectory, result: CalibrationResult
) -> list[Path]:
    """Write trajectories.png, position_residuals.png, orientation_residuals.png and
    histograms.png into ``out_dir`` (created); return their paths."""
    import matplotlib

    matplotlib.use("Agg")  # files only, whatever display the terminal has
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = aligned_residuals(robot, sensor, result)
    if len(res["t"]) == 0:
        raise ValueError("report: no sensor pose lies within the robot trajectory's time span")
    t0 = res["t"][0]
    t = res["t"] - t0
    paths = []

    fig = plt.figure(figsize=(12, 5.5))
    before = fig.add_subplot(1, 2, 1, projection="3d")
    before.plot(*robot.positions.T, label="robot TCP (base)", lw=1)
    before.plot(*sensor.positions.T, label="sensor (its world frame)", lw=1)
    before.set_title("before alignment")
    after = fig.add_subplot(1, 2, 2, projection="3d")
    after.plot(*res["robot"][:, :3, 3].T, label="robot TCP", lw=1)
    after.plot(*res["mapped"][:, :3, 3].T, label="sensor → TCP via extrinsics", lw=1, ls="--")
    after.set_title(f"after alignment ({result.method})")
    for ax in (before, after):
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    paths.append(out / "trajectories.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for axis, ax in enumerate(axes):
        ax.plot(t, 1e3 * res["position"][:, axis], lw=0.7)
        ax.set_ylabel(f"{'xyz'[axis]} residual [mm]")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"position residuals, robot − sensor ({result.method})")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    paths.append(out / "position_residuals.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 3.5))
    ax.plot(t, np.degrees(res["orientation"]), lw=0.7)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("orientation residual [deg]")
    ax.set_title(f"orientation residuals ({result.method})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "orientation_residuals.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.hist(1e3 * np.linalg.norm(res["position"], axis=1), bins=60)
    a1.set_xlabel("|position residual| [mm]")
    a1.set_ylabel("poses")
    a2.hist(np.degrees(res["orientation"]), bins=60)
    a2.set_xlabel("orientation residual [deg]")
    fig.suptitle(f"residual histograms ({result.method})")
    fig.tight_layout()
    paths.append(out / "histograms.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
