"""``hdlr-gateway sim scenario fusion-rates --out DIR``: the fusion at real sensor rates.

Two sources see a moving TCP (slow sinusoids, up to about 8 mm/s and 2°/10 s) at their own
rates, unsynchronised (random phase, ±5 % jitter on every sample interval), with white noise,
and are replayed on the 1 kHz loop clock through the gateway's own fusion
(``core.fusion.fuse_trajectories``, the code of the loop and of ``hdlr-gateway fuse``).  The
sweep, in both orientation modes (``so3``, ``paper``):

- source rates: every pair of {20, 50, 120, 200, 1000} Hz, equal ones included; the better
  source is the slower one of an unequal pair (the harder case: it has the fewer samples);
- noise ratios (σ of the better : σ of the other) 1:1, 1:2, 1:5, the better σ = 4 mm per axis
  and 0.1° (the other: that times the ratio);
- ``epsilon_calib`` 2 mm, 1 cm, 3 cm (transition smoothing's ε, well below and above the noise);
- latency 0 or 30 ms on the better source (its samples arrive late, stamped with their
  acquisition time).

Per cell, over the ticks after the warm-up (N_max = 4 s) and the join transition, against the
simulated truth *at each tick* (what the loop would act on): the RMS position error (per axis)
of each source's held value, of the fused output, and of the inverse-variance optimum -- the
held values weighted with the true noise variances, on the same noise realisation, so that
fused / optimum isolates what the estimation of the weights (and any smoothing) costs.  Also
the share of ticks on which smoothing was active.  Outputs: ``fusion_rates.md`` / ``.csv``
and one heat-map PNG per mode (fused / better source, each cell annotated with fused /
optimum).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.fusion import FusionParams, Trajectory, fuse_trajectories
from core.se3 import quat_from_euler_xyz
from gateway.scenarios import run_standalone, scenario_parser

__all__ = ["register", "main", "run_sweep", "Cell", "cells"]

S = 1_000_000_000
RATES = (20, 50, 120, 200, 1000)
NOISE_RATIOS = (1, 2, 5)
EPSILONS = (0.002, 0.01, 0.03)
LATENCIES = (0.0, 0.030)
MODES = ("so3", "paper")
SIGMA_M = 0.004  # the better source's position noise per axis [m]
SIGMA_DEG = 0.1  # … and its orientation noise per axis [deg]
WARMUP_S = 5.0  # N_max = 4 s of warm-up, then the join's transition (t2 − t1 = 0.5 s)
RATE_HZ = 1000.0
#: The criteria of issue 13, checked per cell and reported.
SO3_MAX_VS_BETTER = 0.97
SO3_MAX_VS_OPTIMUM = 1.03


@dataclass(frozen=True)
class Cell:
    mode: str
    rate_better: int
    rate_other: int
    ratio: int
    epsilon: float
    latency: float


def cells(quick: bool = False) -> list[Cell]:
    if quick:  # a subset for the test: unequal rates, with and without latency, ε below the noise
        return [
            Cell(mode, rb, ro, 2, 0.002, lat)
            for mode in MODES
            for rb, ro in ((20, 200), (50, 1000))
            for lat in LATENCIES
        ]
    pairs = [(a, b) for a, b in itertools.combinations_with_replacement(RATES, 2)]
    return [
        Cell(mode, rb, ro, k, eps, lat)
        for mode in MODES
        for rb, ro in pairs
        for k in NOISE_RATIOS
        for eps in EPSILONS
        for lat in LATENCIES
    ]


# --------------------------------------------------------------------------- simulated data
def truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The TCP: position [m] and XYZ Euler angles [rad] at times t [s]."""
    w = 2 * np.pi
    p = np.stack(
        [
            2.5 + 0.05 * np.sin(w * t / 40.0),
            0.4 + 0.04 * np.sin(w * t / 55.0 + 0.7),
            1.1 + 0.03 * np.sin(w * t / 33.0 + 1.9),
        ],
        axis=1,
    )
    e = np.radians(
        np.stack(
            [
                5.0 + 2.0 * np.sin(w * t / 50.0),
                -10.0 + 2.0 * np.sin(w * t / 45.0 + 1),
                30.0 + 2.0 * np.sin(w * t / 60.0),
            ],
            axis=1,
        )
    )
    return p, e


def simulate(rate_hz: float, duration_s: float, sigma_m: float, sigma_deg: float, seed: int) -> Trajectory:
    """Samples at ``rate_hz`` with a random phase and ±5 % jitter on each interval, white noise."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz) + 2
    dt = (1.0 / rate_hz) * (1.0 + rng.uniform(-0.05, 0.05, n))
    t = rng.uniform(0.0, 1.0 / rate_hz) + np.concatenate([[0.0], np.cumsum(dt[:-1])])
    t = t[t < duration_s]
    p, e = truth(t)
    p = p + rng.normal(0.0, sigma_m, p.shape)
    e = e + np.radians(rng.normal(0.0, sigma_deg, e.shape))
    return Trajectory((t * S).round().astype(np.int64), p, quat_from_euler_xyz(e))


def _held(tr: Trajectory, ticks: np.ndarray, latency_s: float) -> np.ndarray:
    idx = np.searchsorted(tr.t_ns + int(round(latency_s * 1e9)), ticks, side="right") - 1
    return tr.position[np.maximum(idx, 0)]


def run_cell(cell: Cell, duration_s: float, seed: int) -> dict[str, Any]:
    """One cell: simulate, fuse, and measure against the truth at each tick."""
    # the same noise realisation for every ε and both modes (paired comparisons)
    s = seed + 1000 * RATES.index(cell.rate_better) + 100 * RATES.index(cell.rate_other) + 10 * cell.ratio
    s += int(cell.latency > 0)
    k = cell.ratio
    better = simulate(cell.rate_better, duration_s, SIGMA_M, SIGMA_DEG, s)
    other = simulate(cell.rate_other, duration_s, k * SIGMA_M, k * SIGMA_DEG, s + 7)
    prm = FusionParams(orientation=cell.mode, Ts=1.0 / RATE_HZ)
    t0 = time.perf_counter()
    run = fuse_trajectories(
        {"better": better, "other": other},
        prm,
        RATE_HZ,
        timeout_s=0.2,
        epsilon_calib={"better": cell.epsilon, "other": cell.epsilon},
        latency_s={"better": cell.latency},
    )
    wall = time.perf_counter() - t0
    keep = run.valid & (run.t_ns >= WARMUP_S * S)
    ticks = run.t_ns[keep]
    p_true, _ = truth(ticks / S)
    ha = _held(better, ticks, cell.latency)
    hb = _held(other, ticks, 0.0)
    wa = 1.0 / (1.0 + 1.0 / k**2)  # true inverse-variance weight of the better source

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean((x - p_true) ** 2)))

    e_a, e_b = rms(ha), rms(hb)
    e_f = rms(run.position[keep])
    e_o = rms(wa * ha + (1.0 - wa) * hb)
    e_best = min(e_a, e_b)
    fused = run.state[keep] == 3
    return {
        "mode": cell.mode,
        "rate_better_hz": cell.rate_better,
        "rate_other_hz": cell.rate_other,
        "noise_ratio": f"1:{k}",
        "epsilon_calib_mm": cell.epsilon * 1e3,
        "latency_ms": cell.latency * 1e3,
        "better_rms_mm": e_a * 1e3,
        "other_rms_mm": e_b * 1e3,
        "fused_rms_mm": e_f * 1e3,
        "optimum_rms_mm": e_o * 1e3,
        "fused_vs_better": e_f / e_best,
        "optimum_vs_better": e_o / e_best,
        "fused_vs_optimum": e_f / e_o,
        "theory_vs_better": 1.0 / math.sqrt(1.0 + 1.0 / k**2),
        "w_better": float(np.mean(run.weights[keep][fused, 0, :3])) if fused.any() else math.nan,
        "smoothing_share": float(np.mean(run.smoothing[keep].any(axis=1))),
        "fused_share": float(np.mean(fused)),
        "wall_s": wall,
    }


def _run_one(args: tuple[Cell, float, int]) -> dict[str, Any]:
    return run_cell(*args)


# --------------------------------------------------------------------------- the sweep
COLUMNS = [
    ("mode", "mode"),
    ("rate_better_hz", "better [Hz]"),
    ("rate_other_hz", "other [Hz]"),
    ("noise_ratio", "noise"),
    ("epsilon_calib_mm", "ε_calib [mm]"),
    ("latency_ms", "latency [ms]"),
    ("better_rms_mm", "better RMS [mm]"),
    ("other_rms_mm", "other RMS [mm]"),
    ("fused_rms_mm", "fused RMS [mm]"),
    ("optimum_rms_mm", "optimum RMS [mm]"),
    ("fused_vs_better", "fused / better"),
    ("optimum_vs_better", "optimum / better"),
    ("fused_vs_optimum", "fused / optimum"),
    ("theory_vs_better", "1/√(1+1/k²)"),
    ("w_better", "w better"),
    ("smoothing_share", "smoothing share"),
]


def check(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The criteria per mode: so3 every cell ≤ 0.97× the better source and within 3 % of the
    optimum; paper no cell worse than the better source.  Cells whose optimum itself is above
    0.97× (a 1:5 noise ratio: 1/√(1 + 1/25) = 0.981) cannot meet the 0.97 bound and are
    counted apart."""
    out: dict[str, Any] = {}
    for mode in MODES:
        rs = [r for r in rows if r["mode"] == mode]
        if not rs:
            continue
        fb = np.array([r["fused_vs_better"] for r in rs])
        fo = np.array([r["fused_vs_optimum"] for r in rs])
        feasible = np.array([r["theory_vs_better"] * SO3_MAX_VS_OPTIMUM <= SO3_MAX_VS_BETTER for r in rs])
        out[mode] = {
            "cells": len(rs),
            "max_fused_vs_better": float(fb.max()),
            "max_fused_vs_optimum": float(fo.max()),
            "worse_than_better": int(np.sum(fb > 1.0)),
            "above_0.97": int(np.sum(fb > SO3_MAX_VS_BETTER)),
            "above_0.97_where_feasible": int(np.sum((fb > SO3_MAX_VS_BETTER) & feasible)),
            "max_fused_vs_better_where_feasible": float(fb[feasible].max()) if feasible.any() else math.nan,
            "above_1.03_optimum": int(np.sum(fo > SO3_MAX_VS_OPTIMUM)),
            "max_smoothing_share": float(max(r["smoothing_share"] for r in rs)),
        }
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "–"
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def _write_tables(
    out: Path, rows: list[dict[str, Any]], summary: dict[str, Any], duration_s: float, wall: float
) -> None:
    with open(out / "fusion_rates.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k, _ in COLUMNS] + ["fused_share", "wall_s"])
        w.writeheader()
        for r in rows:
            w.writerow(r)
    lines = [
        f"# Fusion at sensor rates: {len(rows)} cells, {duration_s:g} s each on a {RATE_HZ:g} Hz loop "
        f"(evaluated from {WARMUP_S:g} s; {wall:.0f} s wall)",
        "",
        "RMS position error per axis against the truth at each tick; optimum: the held values weighted "
        "with the true noise variances, same noise; 1/√(1+1/k²): the optimum for simultaneous samples.",
        "",
        "## Criteria",
        "",
        "| mode | cells | max fused/better | max fused/optimum | cells > 1.00× better | cells > 0.97× better "
        "(where the optimum allows it) | cells > 1.03× optimum | max smoothing share |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for mode, s in summary.items():
        lines.append(
            f"| {mode} | {s['cells']} | {s['max_fused_vs_better']:.3f} | {s['max_fused_vs_optimum']:.3f} | "
            f"{s['worse_than_better']} | {s['above_0.97']} ({s['above_0.97_where_feasible']}; max "
            f"{s['max_fused_vs_better_where_feasible']:.3f}) | {s['above_1.03_optimum']} | "
            f"{s['max_smoothing_share']:.4f} |"
        )
    lines += ["", "## Cells", "", "| " + " | ".join(h for _, h in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r[k]) for k, _ in COLUMNS) + " |")
    (out / "fusion_rates.md").write_text("\n".join(lines) + "\n")


def _heatmaps(out: Path, rows: list[dict[str, Any]]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for mode in MODES:
        rs = [r for r in rows if r["mode"] == mode]
        if not rs:
            continue
        ratios = sorted({r["noise_ratio"] for r in rs}, key=lambda x: int(x.split(":")[1]))
        lats = sorted({r["latency_ms"] for r in rs})
        epss = sorted({r["epsilon_calib_mm"] for r in rs})
        rates = sorted({r["rate_better_hz"] for r in rs} | {r["rate_other_hz"] for r in rs})
        nr, nc = len(ratios) * len(lats), len(epss)
        fig, axes = plt.subplots(nr, nc, figsize=(3.6 * nc, 3.0 * nr), squeeze=False)
        im = None
        for i, (ratio, lat) in enumerate(itertools.product(ratios, lats)):
            for j, eps in enumerate(epss):
                ax = axes[i, j]
                grid = np.full((len(rates), len(rates)), np.nan)
                text = {}
                for r in rs:
                    if r["noise_ratio"] == ratio and r["latency_ms"] == lat and r["epsilon_calib_mm"] == eps:
                        a, b = rates.index(r["rate_better_hz"]), rates.index(r["rate_other_hz"])
                        grid[a, b] = r["fused_vs_better"]
                        text[(a, b)] = f"{r['fused_vs_better']:.3f}\n({r['fused_vs_optimum']:.3f})"
                im = ax.imshow(grid, vmin=0.6, vmax=1.1, cmap="RdYlGn_r")
                for (a, b), s in text.items():
                    ax.text(b, a, s, ha="center", va="center", fontsize=6)
                ax.set_xticks(range(len(rates)), [str(x) for x in rates], fontsize=7)
                ax.set_yticks(range(len(rates)), [str(x) for x in rates], fontsize=7)
                ax.set_title(f"noise {ratio}, latency {lat:g} ms, ε_calib {eps:g} mm", fontsize=8)
                if j == 0:
                    ax.set_ylabel("better source [Hz]", fontsize=7)
                if i == nr - 1:
                    ax.set_xlabel("other source [Hz]", fontsize=7)
        fig.suptitle(f"{mode}: fused RMS / better source RMS (in brackets: fused / inverse-variance optimum)")
        if im is not None:
            fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6)
        files.append(out / f"fusion_rates_{mode}.png")
        fig.savefig(files[-1], dpi=80)
        plt.close(fig)
    return files


def run_sweep(
    out_dir: str | Path,
    duration_s: float = 14.0,
    seed: int = 0,
    quick: bool = False,
    jobs: int = 2,
    figures: bool = True,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run every cell (``quick``: a subset) on ``jobs`` processes; write the table and figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    todo = [(c, duration_s, seed) for c in cells(quick)]
    t0 = time.perf_counter()
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            rows = list(pool.map(_run_one, todo, chunksize=4))
    else:
        rows = [_run_one(a) for a in todo]
    wall = time.perf_counter() - t0
    summary = check(rows)
    _write_tables(out, rows, summary, duration_s, wall)
    if figures:
        _heatmaps(out, rows)
    return rows, summary


# --------------------------------------------------------------------------- command line
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="directory for fusion_rates.md / .csv and the heat-map PNGs")
    p.add_argument(
        "--duration",
        dest="scenario_duration",
        metavar="S",
        type=float,
        default=14.0,
        help=f"length of each cell in s, evaluated from {WARMUP_S:g} s (default 14)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a subset of the cells (for a test)")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default 2)")
    p.add_argument("--no-figures", action="store_true", help="the table only")


def cmd_fusion_rates(args: argparse.Namespace) -> int:
    if args.scenario_duration < WARMUP_S + 3.0 or args.jobs < 1:
        print(
            f"hdlr-gateway sim scenario fusion-rates: --duration must be at least {WARMUP_S + 3.0:g} s "
            "(the fusion starts after N_max = 4 s) and --jobs at least 1",
            file=sys.stderr,
        )
        return 2
    if not args.no_figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print(
                "hdlr-gateway sim scenario fusion-rates: the figures need matplotlib: "
                "pip install 'hdlr-gateway[figures]' (or pass --no-figures)",
                file=sys.stderr,
            )
            return 2
    rows, summary = run_sweep(
        args.out, args.scenario_duration, args.seed, args.quick, args.jobs, figures=not args.no_figures
    )
    text = (Path(args.out) / "fusion_rates.md").read_text()
    print(text.split("## Cells")[0].rstrip())
    print(
        f"hdlr-gateway sim scenario fusion-rates: {len(rows)} cells, table and figures in {args.out}", file=sys.stderr
    )
    return 0


def register(scenarios: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``fusion-rates`` to the ``sim scenario`` sub-parsers."""
    p = scenario_parser(
        scenarios,
        "fusion-rates",
        "the fusion swept over source rates, noise ratios, epsilon_calib and latency",
        __doc__,
    )
    _add_arguments(p)
    p.set_defaults(func=cmd_fusion_rates)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_standalone("fusion-rates", __doc__, _add_arguments, cmd_fusion_rates, argv)


if __name__ == "__main__":
    sys.exit(main())
