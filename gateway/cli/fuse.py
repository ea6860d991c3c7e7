"""``hdlr-gateway fuse``: offline fusion of recorded trajectories, with the gateway's own code.

    hdlr-gateway fuse --source slam=A.tum --source marker=B.tum [--rate 1000]
                      [--orientation paper|so3] [--latency slam=0.03] --out fused.tum
                      [--telemetry fusion.csv]

Inputs are TUM trajectories (``timestamp tx ty tz qx qy qz qw``, seconds and metres, one
pose per line, ``#`` comments), each with its own timestamps and already in one common frame
(the base frame, after the extrinsic calibration).  Each source is sampled onto the loop clock
(``--rate``) with its latest sample held, as in the real loop; a source whose latest sample is
older than ``--timeout`` is lost (transition smoothing applies).  The first ``--source`` is the
preferred one (passed through during the initialisation phase).  ``--latency NAME=SECONDS``
replays a source as it reaches the loop: each sample keeps its acquisition time but is
available only that much later (as a camera's VO delivers), the way the fusion-rates
sweep measures it.  The output is the fused TUM
trajectory, one pose per tick where the fusion has an output; ``--telemetry`` writes the
weights, variances, window lengths, state and gate rejections of every tick as CSV.
``--config`` takes ``pipeline.fusion`` and each source's ``epsilon_calib`` from a gateway config.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from core.fusion import STATES, FusedRun, FusionParams, Prefilter, Trajectory, fuse_trajectories

__all__ = ["register", "main", "read_tum", "write_tum", "TumError"]


class TumError(ValueError):
    """A TUM file is wrong; the message names the file and line."""


def _time_ns(text: str) -> int:
    """Seconds as written (``1700000000.123456789``) to integer ns, exactly when decimal."""
    sign = -1 if text.startswith("-") else 1
    body = text.lstrip("+-")
    if body.replace(".", "", 1).isdigit():
        whole, _, frac = body.partition(".")
        frac = (frac + "000000000")[:9]
        return sign * (int(whole or "0") * 1_000_000_000 + int(frac))
    value = float(text)  # exponent notation
    if not math.isfinite(value):
        raise ValueError(text)
    return int(round(value * 1e9))


def read_tum(path: str | Path) -> Trajectory:
    """A TUM trajectory; quaternions are reordered to ``[w, x, y, z]``."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise TumError(f"{path}: cannot read the file: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise TumError(f"{path}: not a text file ({exc.reason})") from None
    t, rows = [], []
    for n, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise TumError(f"{path}:{n}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            t.append(_time_ns(parts[0]))
            rows.append([float(x) for x in parts[1:]])
        except ValueError:
            raise TumError(f"{path}:{n}: not a number in {line!r}") from None
    if not t:
        raise TumError(f"{path}: no poses (expected lines 'timestamp tx ty tz qx qy qz qw')")
    a = np.array(rows)
    if not np.isfinite(a).all():
        raise TumError(f"{path}:{1 + int(np.nonzero(~np.isfinite(a).all(axis=1))[0][0])}: NaN or infinite value")
    t_ns = np.array(t, dtype=np.int64)
    bad = np.nonzero(np.diff(t_ns) <= 0)[0]
    if len(bad):
        raise TumError(
            f"{path}: timestamps must increase; pose {bad[0] + 2} ({t_ns[bad[0] + 1] / 1e9:.9f} s) "
            f"is not after pose {bad[0] + 1} ({t_ns[bad[0]] / 1e9:.9f} s)"
        )
    q = a[:, [6, 3, 4, 5]]
    norms = np.linalg.norm(q, axis=1)
    if norms.min() < 1e-9:
        raise TumError(f"{path}: pose {int(np.argmin(norms)) + 1} has a zero quaternion")
    return Trajectory(t_ns, a[:, :3], q / norms[:, None])


def _format_time(t_ns: int) -> str:
    sign = "-" if t_ns < 0 else ""
    t = abs(int(t_ns))
    return f"{sign}{t // 1_000_000_000}.{t % 1_000_000_000:09d}"


def write_tum(path: str | Path, t_ns: np.ndarray, position: np.ndarray, quaternion: np.ndarray) -> int:
    """Write poses (quaternions ``[w, x, y, z]``) as TUM; returns the number of lines."""
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, p, q in zip(t_ns.tolist(), position.tolist(), quaternion.tolist()):
            f.write(f"{_format_time(t)} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}\n")
    return len(t_ns)


def write_telemetry(path: str | Path, run: FusedRun) -> None:
    """Per tick: state, selected source, fused pose, and per source and variable the weights,
    variances, window lengths, smoothing flags and gate rejections."""
    V = run.variables
    header = ["t", "valid", "state", "selected", "x", "y", "z", "qw", "qx", "qy", "qz"]
    for name in run.names:
        header += [f"{name}_available"] + [f"{name}_w_{v}" for v in V] + [f"{name}_var_{v}" for v in V]
        header += [f"{name}_rejections"]
    header += [f"fused_var_{v}" for v in V] + [f"N_{v}" for v in V] + [f"smoothing_{v}" for v in V]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for k, t in enumerate(run.t_ns.tolist()):
            row: list = [_format_time(t), int(run.valid[k]), STATES[run.state[k]], run.selected[k] or ""]
            row += [f"{x:.9f}" for x in run.position[k]] + [f"{x:.9f}" for x in run.quaternion[k]]
            for i in range(len(run.names)):
                row += [int(run.available[k, i])] + [f"{x:.6g}" for x in run.weights[k, i]]
                row += [f"{x:.6g}" for x in run.variances[k, i]] + [int(run.rejections[k, i])]
            row += [f"{x:.6g}" for x in run.fused_variance[k]] + run.window[k].tolist()
            row += [int(x) for x in run.smoothing[k]]
            w.writerow(row)


def _named(specs: list[str], option: str, form: str, example: str) -> dict[str, str]:
    """``NAME=VALUE`` options (``--source``, ``--latency``) by name, in the order given."""
    out: dict[str, str] = {}
    for spec in specs:
        name, sep, value = spec.partition("=")
        if not sep or not name or not value:
            raise SystemExit(f"hdlr-gateway fuse: {option} {spec!r}: expected {form}, e.g. {example}")
        if name in out:
            raise SystemExit(f"hdlr-gateway fuse: {option} {name!r} given twice")
        out[name] = value
    return out


def _sources(specs: list[str]) -> dict[str, str]:
    return _named(specs, "--source", "NAME=FILE.tum", "slam=slam.tum")


def _latencies(specs: list[str], sources: dict[str, str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, value in _named(specs, "--latency", "NAME=SECONDS", "slam=0.03").items():
        spec = f"{name}={value}"
        if name not in sources:
            raise SystemExit(
                f"hdlr-gateway fuse: --latency {spec!r}: no --source named {name!r} (sources: {', '.join(sources)})"
            )
        try:
            seconds = float(value)
        except ValueError:
            raise SystemExit(f"hdlr-gateway fuse: --latency {spec!r}: {value!r} is not a number of seconds") from None
        if not (math.isfinite(seconds) and 0.0 <= seconds <= 10.0):
            raise SystemExit(f"hdlr-gateway fuse: --latency {spec!r}: seconds must be within 0..10")
        out[name] = seconds
    return out


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--source",
        action="append",
        required=True,
        metavar="NAME=FILE.tum",
        help="a source's TUM trajectory (repeat per source; the first is preferred)",
    )
    p.add_argument("--rate", type=float, default=1000.0, help="loop clock in Hz (default 1000)")
    p.add_argument(
        "--orientation",
        choices=["so3", "paper"],
        help="so3 (default): quaternion average, noise from residuals; paper: per variable, as P-IV",
    )
    p.add_argument("--out", required=True, help="fused TUM trajectory to write")
    p.add_argument("--telemetry", help="CSV of the fusion's state per tick")
    p.add_argument(
        "--timeout",
        type=float,
        default=0.1,
        help="a source is lost when its latest sample is older than this, in s (default 0.1)",
    )
    p.add_argument("--config", help="gateway config: pipeline.fusion and each source's epsilon_calib")
    p.add_argument(
        "--latency",
        action="append",
        default=[],
        metavar="NAME=SECONDS",
        help="a source's delay from acquisition to arrival in the loop (repeat per source; default 0)",
    )


def cmd_fuse(args: argparse.Namespace) -> int:
    specs = _sources(args.source)
    latency = _latencies(args.latency, specs)
    if not (args.rate > 0 and math.isfinite(args.rate)) or not args.timeout > 0:
        print("hdlr-gateway fuse: --rate and --timeout must be positive", file=sys.stderr)
        return 2
    eps: dict[str, float] = {}
    prefilter: dict[str, Prefilter] = {}
    if args.config:
        from gateway.config import ConfigError, load_config
        from gateway.wiring import fusion_params
        from gateway.wiring import prefilter as prefilter_of

        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            print(str(exc), file=sys.stderr)
            return 2
        params = fusion_params(cfg.pipeline.fusion, args.rate)
        for name in specs:
            if name in cfg.sources:
                eps[name] = cfg.sources[name].extrinsics.epsilon_calib  # type: ignore[index]
                pf = prefilter_of(cfg.pipeline.fusion, name)
                if pf is not None:
                    prefilter[name] = pf
    else:
        params = FusionParams(Ts=1.0 / args.rate)
    if args.orientation:
        params = dataclasses.replace(params, orientation=args.orientation)
    try:
        trajectories = {name: read_tum(path) for name, path in specs.items()}
    except TumError as exc:
        print(f"hdlr-gateway fuse: {exc}", file=sys.stderr)
        return 2
    run = fuse_trajectories(
        trajectories,
        params,
        args.rate,
        timeout_s=args.timeout,
        epsilon_calib=eps,
        prefilter=prefilter,
        latency_s=latency,
    )
    n = write_tum(args.out, run.t_ns[run.valid], run.position[run.valid], run.quaternion[run.valid])
    if args.telemetry:
        write_telemetry(args.telemetry, run)
    fused = int(np.sum(run.state == STATES.index("fused")))
    print(
        f"hdlr-gateway fuse: {len(run.t_ns)} ticks at {args.rate:g} Hz ({params.orientation}), {n} poses to "
        f"{args.out}; fused on {fused} ticks, gate rejections "
        f"{dict(zip(run.names, run.rejections[-1].tolist()))}",
        file=sys.stderr,
    )
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``fuse`` to the ``hdlr-gateway`` sub-commands."""
    p = subparsers.add_parser(
        "fuse",
        help="fuse recorded TUM trajectories offline (the gateway's fusion)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(p)
    p.set_defaults(func=cmd_fuse)
    return p


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="hdlr-gateway fuse", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    _add_arguments(p)
    return cmd_fuse(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
