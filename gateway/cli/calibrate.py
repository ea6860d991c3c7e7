"""``hdlr-gateway calibrate`` and ``hdlr-gateway sim calibration-data`` (docs/methods.md §6, P-III).

``calibrate`` solves ``T_base_tcp(t) · T_tcp_sensor = T_base_world · T_world_sensor(t + δ)``
from a robot TCP trajectory and a sensor trajectory (TUM files) with one of the methods of
``core.calibration`` and writes the extrinsics YAML that ``sources.<name>.extrinsics.file``
loads.  Bad input exits with code 2 and one line naming the file and the problem; the
output is written through a temporary file and a rename, never half.

``sim calibration-data`` writes a simulated data set (``sim_drivers/calibration_data.py``)
with its truth, for trying and benchmarking the methods.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import TextIO

import numpy as np
import yaml

from core.calibration.dispatch import METHODS, CalibrationOptionError, motion_warnings, run_calibration
from gateway.tools.progress import ProgressBar

EXIT_BAD_INPUT = 2
# The command-line flag of each option of core.calibration.dispatch
FLAG_OF_OPTION = {
    "method": "--method",
    "estimate_delay": "--estimate-delay",
    "deflection": "--estimate-deflection",
    "correspondence": "--correspondence",
}


def option_error_text(exc: CalibrationOptionError) -> str:
    """A method option refused by the dispatch, worded in this command's flags."""
    needs = exc.needs.replace("method ", "--method ")
    return f"{FLAG_OF_OPTION.get(exc.option, exc.option)} {needs} ({exc.why})"


def residual_table(result, kind: str) -> str:
    s = result.residual_stats()
    rows = [
        ("position RMSE", f"{1e3 * s['position_rmse_m']:.2f} mm"),
        ("position max", f"{1e3 * s['position_max_m']:.2f} mm"),
        ("orientation RMSE", f"{s['orientation_rmse_deg']:.3f} deg"),
        ("orientation max", f"{s['orientation_max_deg']:.3f} deg"),
        ("epsilon_calib", f"{1e3 * result.epsilon_calib:.2f} mm"),
        ("outlier poses", f"{result.n_outliers}"),
        ("time offset", f"{1e3 * result.time_offset_s:.1f} ms"),
        ("iterations", f"{result.iterations}{'' if result.converged else ' (not converged)'}"),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [f"calibration {result.method} ({kind})", "-" * (width + 18)]
    lines += [f"{name:<{width}}  {value:>14}" for name, value in rows]
    for group, sigma in result.uncertainty.items():
        lines.append(f"{'1-sigma ' + group:<{width}}  {np.array2string(np.asarray(sigma), precision=4)}")
    for key, value in result.deflection.items():
        lines.append(f"{'deflection ' + key:<{width}}  {value:>14.4g}")
    return "\n".join(lines)


# -- calibrate ------------------------------------------------------------------------


def _add_calibrate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", required=True, help="TUM file of the kinematic TCP (T_base_tcp)")
    p.add_argument("--sensor", required=True, help="TUM file of the sensor pose (T_world_sensor)")
    p.add_argument("--kind", required=True, choices=("eye-in-hand", "eye-to-hand"))
    p.add_argument("--method", default="robust", choices=METHODS)
    p.add_argument("--estimate-delay", action="store_true", help="estimate the time offset δ (robust)")
    p.add_argument(
        "--estimate-deflection",
        action="store_true",
        help="estimate the gravity bending of the booms (robust; needs --joints)",
    )
    p.add_argument("--joints", help="CSV of joint readings (t, one column per joint) for --estimate-deflection")
    p.add_argument("--config", help="gateway config for the nominal chain (default: the bundled default.yaml)")
    p.add_argument("--correspondence", action="store_true", help="hmm: use the time stamps to pair poses")
    p.add_argument(
        "--mount-guess",
        choices=("config", "identity"),
        default="config",
        help="hmm/cpd/icp: start the coarse alignment from the sensor mount in --config "
        "(sources.slam or .marker extrinsics T_tcp_sensor; default) or from the identity",
    )
    p.add_argument("--out", required=True, help="extrinsics YAML to write")
    p.add_argument("--report", help="directory for PNG figures of the residuals")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_calibrate(args: argparse.Namespace, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    from core.calibration.trajectory import CalibrationInputError
    from gateway.calibration.files import CalibrationFileError, read_joints_csv, read_tum, write_extrinsics
    from gateway.config import ConfigError, default_config_path, load_config

    out_stream = stdout if stdout is not None else sys.stdout
    err_stream = stderr if stderr is not None else sys.stderr

    def fail(message: str) -> int:
        print(f"hdlr-gateway calibrate: error: {message}", file=err_stream)
        return EXIT_BAD_INPUT

    out = Path(args.out)
    if not out.parent.is_dir():
        return fail(f"--out {out}: directory {out.parent} does not exist")
    if args.report:
        try:
            importlib.import_module("matplotlib")  # checked before solving, not after
        except ImportError:
            return fail("--report needs matplotlib: pip install 'hdlr-gateway[figures]'")
    try:
        robot = read_tum(args.robot, name=f"robot ({args.robot})")
        sensor = read_tum(args.sensor, name=f"sensor ({args.sensor})")
        deflection = joints = None
        if args.estimate_deflection:
            if not args.joints:
                return fail("--estimate-deflection needs --joints JOINTS.csv")
            from core.calibration.deflection import GravityDeflection

            cfg_path = args.config or default_config_path()
            chain = load_config(cfg_path).kinematics.chain()
            t_q, q, names = read_joints_csv(args.joints, n_joints=chain.n_joints)
            if tuple(names) != tuple(chain.names):
                return fail(
                    f"--joints {args.joints}: columns {names} do not match the chain's joints "
                    f"{list(chain.names)} of {cfg_path}"
                )
            deflection = GravityDeflection(chain, lift_joint=1, tilt_joint=2)
            joints = (t_q, q)
        elif args.joints:
            return fail("--joints is used only with --estimate-deflection")
        mount_guess = None
        if args.mount_guess == "config" and args.method in ("hmm", "cpd", "icp"):
            # The registration methods refine the coarse alignment only locally: they start
            # from the mount the config states (the nominal one from the drawings).
            cfg_path = args.config or default_config_path()
            source = "slam" if args.kind == "eye-in-hand" else "marker"
            sources = load_config(cfg_path).sources
            if source in sources:
                mount_guess = sources[source].extrinsics.T_tcp_sensor.matrix()
    except (CalibrationFileError, CalibrationInputError) as exc:
        return fail(str(exc))
    except ConfigError as exc:
        return fail(str(exc).replace("\n", " "))

    progress = None if args.quiet else ProgressBar(f"{args.method:>6}", err_stream)
    try:
        warnings = motion_warnings(robot, sensor)
        result = run_calibration(
            args.method,
            robot,
            sensor,
            estimate_delay=args.estimate_delay,
            deflection=deflection,
            joints=joints,
            correspondence=args.correspondence,
            progress=progress,
            mount_guess=mount_guess,
        )
    except CalibrationInputError as exc:
        return fail(str(exc))
    except CalibrationOptionError as exc:
        return fail(option_error_text(exc))
    finally:
        if progress is not None:
            progress.close()
    for w in warnings:
        if w not in result.warnings:
            result.warnings.append(w)
    inputs = {"robot": args.robot, "sensor": args.sensor}
    if joints is not None:
        inputs["joints"] = args.joints
    write_extrinsics(out, result, args.kind, inputs)
    print(residual_table(result, args.kind), file=out_stream)
    for w in result.warnings:
        print(f"warning: {w}", file=err_stream)
    print(f"wrote {out}", file=out_stream)
    if args.report:
        from gateway.calibration.report import write_report

        figures = write_report(args.report, robot, sensor, result)
        print(f"wrote {len(figures)} figures to {args.report}", file=out_stream)
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``calibrate`` to the top-level sub-parsers of ``hdlr-gateway``."""
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate a visual sensor against the kinematic TCP",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_calibrate_arguments(p)
    p.set_defaults(func=cmd_calibrate)
    return p


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="hdlr-gateway calibrate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    _add_calibrate_arguments(p)
    return cmd_calibrate(p.parse_args(argv))


# -- sim calibration-data -------------------------------------------------------------


def write_calibration_data(data, out_dir: str | Path) -> dict[str, Path]:
    """The data set's files in ``out_dir`` (created): robot_tcp.tum, joints.csv, camera.tum,
    rigid_body.tum, true_tcp.tum, camera_true.tum, rigid_body_true.tum, truth.yaml."""
    from gateway.calibration.files import write_joints_csv, write_text_atomic, write_tum

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "robot_tcp": write_tum(
            out / "robot_tcp.tum",
            data.t_robot,
            data.T_base_tcp,
            ["kinematic TCP T_base_tcp: nominal chain at the encoder readings"],
        ),
        "joints": write_joints_csv(out / "joints.csv", data.t_robot, data.q_robot, data.joint_names),
        "camera": write_tum(
            out / "camera.tum",
            data.t_sensor,
            data.T_vo_cam,
            ["eye-in-hand camera T_vo_cam (noise, outliers, time offset)"],
        ),
        "rigid_body": write_tum(
            out / "rigid_body.tum",
            data.t_sensor,
            data.T_mocap_rb,
            ["eye-to-hand rigid body T_mocap_rb (noise, outliers, time offset)"],
        ),
        "true_tcp": write_tum(
            out / "true_tcp.tum", data.t_robot, data.T_base_tcp_true, ["true TCP T_base_tcp (true chain and bending)"]
        ),
        "camera_true": write_tum(
            out / "camera_true.tum",
            data.t_sensor_true,
            data.T_vo_cam_true,
            ["true camera pose T_vo_cam at the true instants (no noise, no offset)"],
        ),
        "rigid_body_true": write_tum(
            out / "rigid_body_true.tum",
            data.t_sensor_true,
            data.T_mocap_rb_true,
            ["true rigid-body pose T_mocap_rb at the true instants"],
        ),
    }
    files["truth"] = write_text_atomic(
        out / "truth.yaml", yaml.safe_dump(data.truth, sort_keys=False, default_flow_style=None)
    )
    return files


def _add_data_arguments(p: argparse.ArgumentParser) -> None:
    from sim_drivers.calibration_data import CalibrationDataOptions

    d = CalibrationDataOptions()
    p.add_argument("--out", required=True, help="directory to write the data set into")
    p.add_argument("--poses", type=int, default=d.poses, help="sensor poses per sensor")
    p.add_argument("--rate-hz", type=float, default=d.rate_hz, help="sensor rate")
    p.add_argument("--robot-rate-hz", type=float, default=d.robot_rate_hz, help="joint readings rate")
    p.add_argument("--position-noise-m", type=float, default=d.position_noise_m)
    p.add_argument("--orientation-noise-deg", type=float, default=d.orientation_noise_deg)
    p.add_argument("--outliers", type=float, default=d.outliers, help="fraction of gross outliers")
    p.add_argument("--time-offset-s", type=float, default=d.time_offset_s, help="δ: sensor stamp minus true instant")
    p.add_argument("--no-bending", action="store_true", help="a rigid crane (no gravity bending)")
    p.add_argument("--dh-errors", action="store_true", help="keep the plant's DH errors (true chain ≠ nominal)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--config", help="gateway config with a sim: section (default: the bundled default.yaml)")


def cmd_calibration_data(args: argparse.Namespace) -> int:
    """Run the simulated plant offline and write a calibration data set with its truth."""
    from gateway.config import ConfigError, default_config_path, load_config
    from sim_drivers.calibration_data import CalibrationDataOptions, simulate_calibration_data

    try:
        options = CalibrationDataOptions(
            poses=args.poses,
            rate_hz=args.rate_hz,
            robot_rate_hz=args.robot_rate_hz,
            position_noise_m=args.position_noise_m,
            orientation_noise_deg=args.orientation_noise_deg,
            outliers=args.outliers,
            time_offset_s=args.time_offset_s,
            bending=not args.no_bending,
            dh_errors=args.dh_errors,
            seed=args.seed,
        )
        path = args.config or default_config_path()
        cfg = load_config(path)
        if cfg.sim is None:
            raise ValueError(f"{path}: no sim: section (the plant and the sensors' world frames)")
        data = simulate_calibration_data(
            cfg.kinematics.chain(), cfg.sim.plant, cfg.sim.T_base_vo.matrix(), cfg.sim.T_base_mocap.matrix(), options
        )
    except (ValueError, ConfigError) as exc:
        print(f"hdlr-gateway sim calibration-data: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    files = write_calibration_data(data, args.out)
    print(
        f"wrote {len(data.t_sensor)} sensor poses, {len(data.t_robot)} robot poses to {args.out}: "
        f"{', '.join(p.name for p in files.values())}"
    )
    return 0


def register_calibration_data(sim_subparsers) -> argparse.ArgumentParser:
    """Add ``calibration-data`` under the ``sim`` sub-command's sub-parsers object."""
    p = sim_subparsers.add_parser(
        "calibration-data",
        help="write a simulated calibration data set with its truth",
        description=cmd_calibration_data.__doc__,
    )
    _add_data_arguments(p)
    p.set_defaults(func=cmd_calibration_data)
    return p


def data_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hdlr-gateway sim calibration-data")
    _add_data_arguments(p)
    return cmd_calibration_data(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
