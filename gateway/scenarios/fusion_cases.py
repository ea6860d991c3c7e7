"""``hdlr-gateway sim scenario fusion-cases --out DIR``: P-IV cases 1–3 on simulated data.

A TCP moves smoothly (a few cm/s, a few degrees) and is seen by two redundant sources, as in
P-IV: a SLAM camera (red; 30 Hz, 4 mm, 0.1°, with a small calibration offset) and a marker
tracker (green; 100 Hz, 4 mm, 1.5°: positions of similar quality, noisy orientations).  Both
are replayed on the 1 kHz loop clock through the gateway's own fusion (core.fusion).

- Case 1 (Figs. 3–6): normal operation; poses, weights, variances and window lengths.
- Case 2 (Figs. 7–9): at half time the SLAM positions step by +0.15 m and its Euler angles
  by +5°; window length fixed at N_min, fixed at N_max, and adaptive (eq. 7).
- Case 3 (Fig. 10): the same step, then SLAM is switched off and on, then the marker; the
  fused signal with and without transition smoothing.

The figures use the ``paper`` mode (the thesis's method); ``fusion_cases.md`` /
``fusion_cases.csv`` give the key numbers of both modes, and Fig. 11 compares them.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from core.fusion import STATES, FusedRun, FusionParams, Trajectory, fuse_trajectories
from core.se3 import euler_xyz_from_quat, quat_from_euler_xyz
from gateway.scenarios import run_standalone, scenario_parser

__all__ = ["register", "main", "run_cases", "simulate_sources"]

S = 1_000_000_000
RED, GREEN, BLACK, MAGENTA = "#d62728", "#2ca02c", "black", "#e377c2"
LABELS = ("x [m]", "y [m]", "z [m]", "a [deg]", "b [deg]", "c [deg]")
EPSILON_CALIB = {"slam": 0.03, "marker": 0.01}  # as config/default.yaml
SOURCES = {  # rate [Hz], position noise [m], orientation noise [deg], position offset [m], orientation offset [deg]
    "slam": (30.0, 0.004, 0.1, (0.004, -0.003, 0.002), (0.2, 0.0, -0.2)),
    "marker": (100.0, 0.004, 1.5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
}


# --------------------------------------------------------------------------- simulated data
def truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The TCP: position [m] and XYZ Euler angles [rad] at times t [s]."""
    p = np.stack(
        [
            3.0 + 0.25 * np.sin(2 * np.pi * t / 40.0),
            0.5 + 0.20 * np.sin(2 * np.pi * t / 55.0 + 0.7),
            1.2 + 0.10 * np.sin(2 * np.pi * t / 33.0 + 1.9),
        ],
        axis=1,
    )
    e = np.radians(
        np.stack(
            [
                5.0 + 4.0 * np.sin(2 * np.pi * t / 50.0),
                -10.0 + 3.0 * np.sin(2 * np.pi * t / 45.0 + 1),
                30.0 + 5.0 * np.sin(2 * np.pi * t / 60.0 + 2),
            ],
            axis=1,
        )
    )
    return p, e


def simulate_sources(
    duration_s: float,
    seed: int = 0,
    step_at_s: float | None = None,
    off: dict[str, list[tuple[float, float]]] | None = None,
) -> dict[str, Trajectory]:
    """Noisy SLAM and marker trajectories; ``step_at_s``: +0.15 m / +5° on SLAM from then on;
    ``off``: per source, intervals [s] without samples (the source is switched off)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (rate, sp, sq, bias_p, bias_e) in SOURCES.items():
        t = np.arange(rng.uniform(0, 1 / rate), duration_s, 1 / rate)
        p, e = truth(t)
        p = p + np.asarray(bias_p) + rng.normal(0, sp, p.shape)
        e = e + np.radians(bias_e) + np.radians(rng.normal(0, sq, e.shape))
        if name == "slam" and step_at_s is not None:
            after = t >= step_at_s
            p[after] += 0.15
            e[after] += np.radians(5.0)
        keep = np.ones(len(t), bool)
        for a, b in (off or {}).get(name, []):
            keep &= ~((t >= a) & (t < b))
        out[name] = Trajectory((t[keep] * S).round().astype(np.int64), p[keep], quat_from_euler_xyz(e[keep]))
    return out


# --------------------------------------------------------------------------- evaluation
def _errors(run: FusedRun, t0_s: float, t1_s: float | None = None) -> tuple[float, float]:
    """RMS position error [m] (per axis) and RMS orientation error [rad] of the fused output."""
    t = run.t_ns / S
    keep = run.valid & (t >= t0_s) & (t < (t1_s if t1_s is not None else np.inf))
    if not keep.any():
        return math.nan, math.nan
    p, e = truth(t[keep])
    q = quat_from_euler_xyz(e)
    dp = run.position[keep] - p
    dots = np.abs(np.sum(run.quaternion[keep] * q, axis=1))
    ang = 2 * np.arccos(np.clip(dots, -1, 1))
    return float(np.sqrt(np.mean(dp**2))), float(np.sqrt(np.mean(ang**2)))


def _source_errors(tr: Trajectory, t0_s: float, t1_s: float | None = None) -> tuple[float, float]:
    t = tr.t_ns / S
    keep = (t >= t0_s) & (t < (t1_s if t1_s is not None else np.inf))
    p, e = truth(t[keep])
    dots = np.abs(np.sum(tr.quaternion[keep] * quat_from_euler_xyz(e), axis=1))
    ang = 2 * np.arccos(np.clip(dots, -1, 1))
    return float(np.sqrt(np.mean((tr.position[keep] - p) ** 2))), float(np.sqrt(np.mean(ang**2)))


def _max_steps(run: FusedRun, t0_s: float) -> tuple[float, float]:
    """Largest per-tick step of the output after t0: position [m], orientation [rad]."""
    keep = run.valid & (run.t_ns / S >= t0_s)
    p, q = run.position[keep], run.quaternion[keep]
    dp = np.linalg.norm(np.diff(p, axis=0), axis=1)
    dq = 2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), -1, 1))
    return float(dp.max(initial=0.0)), float(dq.max(initial=0.0))


def _row(
    case: str,
    variant: str,
    run: FusedRun,
    src: dict[str, Trajectory],
    t0: float,
    t1: float | None = None,
    steps_from: float | None = None,
) -> dict[str, Any]:
    ep, eq = _errors(run, t0, t1)
    sp, sq = _source_errors(src["slam"], t0, t1)
    mp, mq = _source_errors(src["marker"], t0, t1)
    fused = run.state == STATES.index("fused")
    t = run.t_ns / S
    in_window = (t >= t0) & (t < (t1 if t1 is not None else np.inf))
    sel = fused & in_window
    w = run.weights[sel, 0] if sel.any() else np.full((1, len(run.variables)), np.nan)
    nv = len(run.variables)
    row = {
        "case": case,
        "variant": variant,
        "mode": "paper" if nv == 6 else "so3",
        "window": f"{t0:g}-{t1:g} s" if t1 is not None else f"{t0:g} s-end",
        "fused_pos_rms_mm": ep * 1e3,
        "slam_pos_rms_mm": sp * 1e3,
        "marker_pos_rms_mm": mp * 1e3,
        "fused_rot_rms_deg": math.degrees(eq),
        "slam_rot_rms_deg": math.degrees(sq),
        "marker_rot_rms_deg": math.degrees(mq),
        "w_slam_pos": float(np.nanmean(w[:, :3])),
        "w_slam_rot": float(np.nanmean(w[:, 3:])),
        "N_median": float(np.median(run.window[sel])) if sel.any() else math.nan,
        "rejections": int(
            run.rejections[np.nonzero(in_window)[0][-1]].sum() - run.rejections[np.nonzero(in_window)[0][0]].sum()
        )
        if in_window.any()
        else 0,
    }
    if steps_from is not None:
        dp, dq = _max_steps(run, steps_from)
        row["max_step_mm"] = dp * 1e3
        row["max_step_deg"] = math.degrees(dq)
    return row


# --------------------------------------------------------------------------- figures
def _euler_deg(q: np.ndarray) -> np.ndarray:
    return np.degrees(np.unwrap(euler_xyz_from_quat(q), axis=0))


def _signals(run: FusedRun, src: dict[str, Trajectory]):
    """(t, 6 columns) per signal: SLAM, marker (at their samples) and fused (per tick)."""
    out = {}
    for name, tr in src.items():
        out[name] = (tr.t_ns / S, np.concatenate([tr.position, _euler_deg(tr.quaternion)], axis=1))
    v = run.valid
    e = np.degrees(np.unwrap(run.euler[v], axis=0)) if len(run.variables) == 6 else _euler_deg(run.quaternion[v])
    out["fused"] = (run.t_ns[v] / S, np.concatenate([run.position[v], e], axis=1))
    return out


def _decimate(t, y, every=10):
    return t[::every], y[::every]


EVERY = [10]  # plot every n-th tick (10 at 1 kHz)


def _pose_axes(axes, run: FusedRun, src, extra: FusedRun | None = None, extra_label: str = "") -> None:
    sig = _signals(run, src)
    ex = _signals(extra, src)["fused"] if extra is not None else None
    for k, ax in enumerate(axes):
        for name, color in (("slam", RED), ("marker", GREEN)):
            t, y = sig[name]
            ax.plot(t, y[:, k], color=color, lw=0.6, label=name if k == 0 else None)
        if ex is not None:
            t, y = _decimate(ex[0], ex[1], EVERY[0])
            ax.plot(t, y[:, k], color=MAGENTA, lw=0.9, label=extra_label if k == 0 else None)
        t, y = _decimate(sig["fused"][0], sig["fused"][1], EVERY[0])
        ax.plot(t, y[:, k], color=BLACK, lw=0.9, label="fused" if k == 0 else None)
        ax.set_ylabel(LABELS[k])
        ax.grid(alpha=0.3)


def _save(fig, path: Path) -> None:
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.06, top=0.93, wspace=0.25, hspace=0.25)
    fig.savefig(path, dpi=80)
    import matplotlib.pyplot as plt

    plt.close(fig)


def _figures(out: Path, runs: dict[str, FusedRun], srcs: dict[str, dict[str, Trajectory]]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    d = EVERY[0]
    r1, s1 = runs["case1_paper"], srcs["case1"]
    t = r1.t_ns / S
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    _pose_axes(axes.T.ravel(), r1, s1)
    axes[0, 0].legend(loc="upper right", fontsize=7)
    fig.suptitle("Fig. 3 — Case 1: poses (red SLAM, green marker, black fused)")
    files.append(out / "fig03_case1_poses.png")
    _save(fig, files[-1])

    for name, title, fn in (
        (
            "fig04_case1_weights.png",
            "Fig. 4 — Case 1: weights (red SLAM, green marker)",
            lambda ax, k: [
                ax.plot(t[::d], r1.weights[::d, 0, k], color=RED, lw=0.8),
                ax.plot(t[::d], r1.weights[::d, 1, k], color=GREEN, lw=0.8),
                ax.set_ylim(-0.05, 1.05),
            ],
        ),
        (
            "fig05_case1_variances.png",
            "Fig. 5 — Case 1: sliding-window variances (black fused)",
            lambda ax, k: [
                ax.semilogy(t[::d], r1.variances[::d, 0, k], color=RED, lw=0.8),
                ax.semilogy(t[::d], r1.variances[::d, 1, k], color=GREEN, lw=0.8),
                ax.semilogy(t[::d], r1.fused_variance[::d, k], color=BLACK, lw=0.8),
            ],
        ),
        (
            "fig06_case1_windows.png",
            "Fig. 6 — Case 1: sliding window lengths N (eq. 7)",
            lambda ax, k: [ax.plot(t[::d], r1.window[::d, k], color=BLACK, lw=0.8)],
        ),
    ):
        fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
        for k, ax in enumerate(axes.T.ravel()):
            fn(ax, k)
            ax.set_ylabel(r1.variables[k])
            ax.grid(alpha=0.3)
        fig.suptitle(title)
        files.append(out / name)
        _save(fig, files[-1])

    for key, fig_no, title in (
        ("case2_Nmin", 7, "constant N = N_min"),
        ("case2_Nmax", 8, "constant N = N_max"),
        ("case2_adaptive", 9, "adaptive N (eq. 7)"),
    ):
        run = runs[key]
        tt = run.t_ns / S
        fig, axes = plt.subplots(6, 2, figsize=(11, 11), sharex=True)
        _pose_axes(axes[:, 0], run, srcs["case2"])
        for k in range(6):
            axes[k, 1].plot(tt[::d], run.window[::d, k], color=BLACK, lw=0.8)
            axes[k, 1].set_ylabel(f"N {run.variables[k]}")
            axes[k, 1].grid(alpha=0.3)
        axes[0, 0].legend(loc="upper left", fontsize=7)
        fig.suptitle(f"Fig. {fig_no} — Case 2: {title}; +0.15 m / +5° on SLAM at half time")
        files.append(out / f"fig{fig_no:02d}_{key}.png")
        _save(fig, files[-1])

    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    _pose_axes(axes.T.ravel(), runs["case3_smoothing"], srcs["case3"], runs["case3_no_smoothing"], "no smoothing")
    axes[0, 0].legend(loc="upper left", fontsize=7)
    fig.suptitle("Fig. 10 — Case 3: a source lost and restored (black smoothing, magenta none)")
    files.append(out / "fig10_case3_smoothing.png")
    _save(fig, files[-1])

    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for key, color, label in (("case2_adaptive", BLACK, "paper"), ("case2_adaptive_so3", "#1f77b4", "so3")):
        run = runs[key]
        tt = run.t_ns[run.valid] / S
        p, e = truth(tt)
        axes[0].plot(
            tt[::d], 1e3 * np.linalg.norm(run.position[run.valid] - p, axis=1)[::d], color=color, lw=0.8, label=label
        )
        dots = np.abs(np.sum(run.quaternion[run.valid] * quat_from_euler_xyz(e), axis=1))
        axes[1].plot(tt[::d], np.degrees(2 * np.arccos(np.clip(dots, -1, 1)))[::d], color=color, lw=0.8)
    axes[0].set_ylabel("position error [mm]")
    axes[1].set_ylabel("orientation error [deg]")
    axes[0].set_yscale("log")
    axes[1].set_yscale("log")
    axes[0].legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 11 — Case 2, adaptive N: fused error, paper vs so3 mode")
    files.append(out / "fig11_case2_paper_vs_so3.png")
    _save(fig, files[-1])
    return files


# --------------------------------------------------------------------------- the cases
def run_cases(
    out_dir: str | Path, duration_s: float = 60.0, seed: int = 0, rate_hz: float = 1000.0, figures: bool = True
) -> list[dict[str, Any]]:
    """Run cases 1–3 (case 3 lasts 1.5 × ``duration_s``) and write the table and figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    D = float(duration_s)
    # Table 1 is for Ts = 1 ms; at another loop rate the windows keep their length in time.
    scale = rate_hz / 1000.0
    base = FusionParams(
        orientation="paper",
        Ts=1.0 / rate_hz,
        N_min=max(2, round(200 * scale)),
        N_max=max(2, round(4000 * scale)),
        k_N=30e4 * scale,
    )
    so3 = dataclasses.replace(base, orientation="so3")
    t_init = base.N_max / rate_hz + 1.0
    step = D / 2
    D3 = 1.5 * D
    off = {"slam": [(D3 * 4 / 9, D3 * 5 / 9)], "marker": [(D3 * 13 / 18, D3 * 15 / 18)]}
    srcs = {
        "case1": simulate_sources(D, seed),
        "case2": simulate_sources(D, seed + 1, step_at_s=step),
        "case3": simulate_sources(D3, seed + 2, step_at_s=step, off=off),
    }

    def fuse(src, prm):
        return fuse_trajectories(src, prm, rate_hz, timeout_s=0.1, epsilon_calib=EPSILON_CALIB)

    runs = {
        "case1_paper": fuse(srcs["case1"], base),
        "case1_so3": fuse(srcs["case1"], so3),
        "case2_Nmin": fuse(srcs["case2"], dataclasses.replace(base, N_max=base.N_min)),
        "case2_Nmax": fuse(srcs["case2"], dataclasses.replace(base, N_min=base.N_max)),
        "case2_adaptive": fuse(srcs["case2"], base),
        "case2_adaptive_so3": fuse(srcs["case2"], so3),
        "case3_smoothing": fuse(srcs["case3"], base),
        "case3_no_smoothing": fuse(srcs["case3"], dataclasses.replace(base, smoothing=False)),
        "case3_so3_smoothing": fuse(srcs["case3"], so3),
        "case3_so3_no_smoothing": fuse(srcs["case3"], dataclasses.replace(so3, smoothing=False)),
    }
    rows = [
        _row("1 normal", "adaptive N", runs["case1_paper"], srcs["case1"], t_init),
        _row("1 normal", "adaptive N", runs["case1_so3"], srcs["case1"], t_init),
    ]
    for key, variant in (
        ("case2_Nmin", "N = N_min"),
        ("case2_Nmax", "N = N_max"),
        ("case2_adaptive", "adaptive N"),
        ("case2_adaptive_so3", "adaptive N"),
    ):
        t0 = t_init
        rows.append(_row("2 step", variant + ", before step", runs[key], srcs["case2"], t0, step))
        rows.append(_row("2 step", variant + ", after step", runs[key], srcs["case2"], step))
    for key, variant in (
        ("case3_smoothing", "smoothing"),
        ("case3_no_smoothing", "no smoothing"),
        ("case3_so3_smoothing", "smoothing"),
        ("case3_so3_no_smoothing", "no smoothing"),
    ):
        rows.append(_row("3 loss", variant, runs[key], srcs["case3"], step + 1.0, None, steps_from=step + 1.0))
    _write_table(out, rows, D, rate_hz)
    if figures:
        EVERY[0] = max(1, round(10 * scale))
        _figures(out, runs, srcs)
    return rows


COLUMNS = [
    ("case", "case"),
    ("variant", "variant"),
    ("mode", "mode"),
    ("window", "evaluated"),
    ("fused_pos_rms_mm", "fused pos RMS [mm]"),
    ("slam_pos_rms_mm", "SLAM pos [mm]"),
    ("marker_pos_rms_mm", "marker pos [mm]"),
    ("fused_rot_rms_deg", "fused rot RMS [°]"),
    ("slam_rot_rms_deg", "SLAM rot [°]"),
    ("marker_rot_rms_deg", "marker rot [°]"),
    ("w_slam_pos", "w SLAM pos"),
    ("w_slam_rot", "w SLAM rot"),
    ("N_median", "N median"),
    ("max_step_mm", "max step [mm]"),
    ("max_step_deg", "max step [°]"),
    ("rejections", "gate rejections"),
]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if math.isnan(v) else f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def _write_table(out: Path, rows: list[dict[str, Any]], D: float, rate_hz: float) -> None:
    with open(out / "fusion_cases.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k, _ in COLUMNS])
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k, _ in COLUMNS})
    lines = [
        f"# P-IV cases 1–3 on simulated data ({D:g} s, case 3 {1.5 * D:g} s, loop {rate_hz:g} Hz)",
        "",
        "RMS errors against the simulated truth (position per axis); w SLAM: mean weight of SLAM on fused "
        "ticks; max step: the largest change of the output in one tick after the step.",
        "",
        "| " + " | ".join(h for _, h in COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k, "")) if k in r else "" for k, _ in COLUMNS) + " |")
    (out / "fusion_cases.md").write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------- command line
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="directory for the PNG figures and fusion_cases.md / .csv")
    p.add_argument(
        "--duration",
        dest="scenario_duration",
        metavar="S",
        type=float,
        default=60.0,
        help="length of cases 1 and 2 in s (case 3: 1.5 x); events scale with it (default 60)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--rate",
        dest="scenario_rate",
        metavar="HZ",
        type=float,
        default=1000.0,
        help="loop clock in Hz (default 1000, Table 1's Ts = 1 ms; the windows N_min, N_max and k_N "
        "are scaled so that they keep their length in seconds)",
    )
    p.add_argument("--no-figures", action="store_true", help="the table only")


def cmd_fusion_cases(args: argparse.Namespace) -> int:
    if args.scenario_duration < 12.0 or not args.scenario_rate >= 50.0:
        print(
            "hdlr-gateway sim scenario fusion-cases: --duration must be at least 12 s (the fusion starts after "
            "N_max = 4 s) and --rate at least 50 Hz",
            file=sys.stderr,
        )
        return 2
    if not args.no_figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print(
                "hdlr-gateway sim scenario fusion-cases: the figures need matplotlib: "
                "pip install 'hdlr-gateway[figures]' (or pass --no-figures)",
                file=sys.stderr,
            )
            return 2
    rows = run_cases(args.out, args.scenario_duration, args.seed, args.scenario_rate, figures=not args.no_figures)
    print((Path(args.out) / "fusion_cases.md").read_text())
    print(f"hdlr-gateway sim scenario fusion-cases: {len(rows)} rows, figures in {args.out}", file=sys.stderr)
    return 0


def register(scenarios: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``fusion-cases`` to the ``sim scenario`` sub-parsers."""
    p = scenario_parser(scenarios, "fusion-cases", "P-IV cases 1-3: figures like Figs. 3-10 and a table", __doc__)
    _add_arguments(p)
    p.set_defaults(func=cmd_fusion_cases)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_standalone("fusion-cases", __doc__, _add_arguments, cmd_fusion_cases, argv)


if __name__ == "__main__":
    sys.exit(main())
