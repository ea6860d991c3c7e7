"""``hdlr-gateway report``: the papers' tables and figures from a recording.

Tables (Markdown and CSV), as P-I Tables III-IV and P-II Tables IV-V: the mean and the
maximum absolute error per axis (x, y, z in mm; Euler X-Y-Z angles a, b, c in degrees, of
``R_ref^T R_source``) of each TCP source against the reference, over the ticks where the
source is valid.  The reference is the kinematic TCP of the same tick (``kinematic``) or,
from a simulation, the plant's true TCP (``truth``: ``/sim/truth/tcp``, interpolated to the
tick times; position linearly, orientation by slerp).

Figures (PNG, matplotlib): 6-DOF traces per source, the fused signal against the reference,
fusion weights / variances / window lengths, the mode timeline with the HALT reasons, the
loop lateness histogram, the 3-D trajectories, and the errors over time.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core.se3 import euler_xyz_from_matrix, matrix_from_quat, quat_slerp
from gateway.ipc.records import HALT_REASONS, MODES
from gateway.recording.channels import POSE_SOURCES
from gateway.recording.reader import Recording

AXES = ("x", "y", "z", "a", "b", "c")
UNITS = {"x": "mm", "y": "mm", "z": "mm", "a": "deg", "b": "deg", "c": "deg"}
COLORS = {"kinematic": "tab:gray", "slam": "tab:blue", "marker": "tab:orange", "fused": "tab:green", "truth": "k"}


class Series:
    """The telemetry as arrays, one row per recorded tick."""

    def __init__(self, rec: Recording) -> None:
        tele = rec.topic("/telemetry")
        if not tele:
            raise ValueError("the recording has no /telemetry channel")
        self.t_ns = np.array([m["t_ns"] for m in tele], np.int64)
        self.t = (self.t_ns - self.t_ns[0]) / 1e9
        self.t0_ns = int(self.t_ns[0])
        self.T = {s: np.array([m[s]["T"] for m in tele], float).reshape(-1, 4, 4) for s in POSE_SOURCES}
        self.valid = {s: np.array([m[s]["valid"] for m in tele], bool) for s in POSE_SOURCES}
        self.mode = np.array([MODES.index(m["mode"]) for m in tele])
        self.halt_mask = np.array([m["halt_mask"] for m in tele], np.int64)
        self.lateness_us = np.array([m["lateness_ns"] for m in tele], float) / 1e3
        self.compute_us = np.array([m["compute_ns"] for m in tele], float) / 1e3
        fu = [m["fusion"] for m in tele]
        self.fusion_sources = list(fu[0]["weights"])
        self.variables = fu[0].get("variables", [])
        self.weights = {s: np.array([f["weights"][s] for f in fu], float) for s in self.fusion_sources}
        self.variances = {
            s: np.array([[np.nan if v is None else v for v in f["variances"][s]] for f in fu], float)
            for s in self.fusion_sources
        }
        self.window = np.array([f["window"] for f in fu], float)
        self.state = [f["state"] for f in fu]


def six_dof(T: np.ndarray) -> np.ndarray:
    """(k, 6): x y z [m], Euler X-Y-Z a b c [rad] of each transform."""
    out = np.zeros((len(T), 6))
    out[:, :3] = T[:, :3, 3]
    for i, R in enumerate(T[:, :3, :3]):
        out[i, 3:] = euler_xyz_from_matrix(R)
    return out


def truth_at(rec: Recording, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The true TCP at ``t_ns`` (k, 4, 4) and where it is known (inside the truth's span)."""
    msgs = [m for m in rec.topic("/sim/truth/tcp") if m.get("position") is not None]
    if len(msgs) < 2:
        raise ValueError("the recording has no /sim/truth/tcp (record a simulation with recording.truth: true)")
    tt = np.array([m["t_ns"] for m in msgs], np.int64)
    order = np.argsort(tt, kind="stable")
    tt = tt[order]
    P = np.array([msgs[i]["position"] for i in order], float)
    Q = np.array([msgs[i]["quaternion"] for i in order], float)
    known = (t_ns >= tt[0]) & (t_ns <= tt[-1])
    j = np.clip(np.searchsorted(tt, t_ns, side="right") - 1, 0, len(tt) - 2)
    span = (tt[j + 1] - tt[j]).astype(float)
    s = np.clip(np.where(span > 0, (t_ns - tt[j]) / np.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)
    T = np.tile(np.eye(4), (len(t_ns), 1, 1))
    T[:, :3, 3] = P[j] + s[:, None] * (P[j + 1] - P[j])
    for i in range(len(t_ns)):
        T[i, :3, :3] = matrix_from_quat(quat_slerp(Q[j[i]], Q[j[i] + 1], s[i]))
    return T, known


def errors(T_src: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """(k, 6) errors: position [mm], Euler X-Y-Z of R_ref^T R_src [deg]."""
    e = np.zeros((len(T_src), 6))
    e[:, :3] = (T_src[:, :3, 3] - T_ref[:, :3, 3]) * 1e3
    for i in range(len(T_src)):
        e[i, 3:] = np.degrees(euler_xyz_from_matrix(T_ref[i, :3, :3].T @ T_src[i, :3, :3]))
    return e


def error_table(series: Series, T_ref: np.ndarray, ref_ok: np.ndarray, sources: list[str]) -> list[dict[str, Any]]:
    rows = []
    for s in sources:
        ok = series.valid[s] & ref_ok
        row: dict[str, Any] = {"source": s, "samples": int(ok.sum())}
        if ok.any():
            e = np.abs(errors(series.T[s][ok], T_ref[ok]))
            for k, ax in enumerate(AXES):
                row[f"mean_{ax}"] = float(e[:, k].mean())
                row[f"max_{ax}"] = float(e[:, k].max())
        rows.append(row)
    return rows


def _markdown(rows: list[dict[str, Any]], reference: str) -> str:
    head = "| source | samples | " + " | ".join(f"{ax} [{UNITS[ax]}]" for ax in AXES) + " |\n"
    head += "|---|---:|" + "---:|" * len(AXES) + "\n"
    out = [f"Error against the {reference} reference: mean / max of the absolute error per axis\n\n", head]
    for r in rows:
        cells = [f"{r[f'mean_{ax}']:.2f} / {r[f'max_{ax}']:.2f}" if f"mean_{ax}" in r else "—" for ax in AXES]
        out.append(f"| {r['source']} | {r['samples']} | " + " | ".join(cells) + " |\n")
    return "".join(out)


def write_report(
    rec: Recording, out: Path, reference: str = "kinematic", progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    steps = 10
    step = 0

    def tick(what: str) -> None:
        nonlocal step
        step += 1
        if progress is not None:
            progress(step, steps)

    series = Series(rec)
    tick("telemetry")
    if reference == "truth":
        T_ref, ref_ok = truth_at(rec, series.t_ns)
        sources = ["kinematic", "slam", "marker", "fused"]
    elif reference == "kinematic":
        T_ref, ref_ok = series.T["kinematic"], series.valid["kinematic"]
        sources = ["slam", "marker", "fused"]
    else:
        raise ValueError(f"reference must be kinematic or truth, got {reference!r}")
    sources = [s for s in sources if series.valid[s].any()]
    rows = error_table(series, T_ref, ref_ok, sources)
    tick("errors")
    (out / "errors.md").write_text(_markdown(rows, reference))
    with open(out / "errors.csv", "w", newline="") as f:
        fields = ["source", "samples"] + [f"{k}_{ax}" for ax in AXES for k in ("mean", "max")]
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in fields})
    figures = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figures.append(name)
        tick(name)

    t = series.t
    shown = [s for s in POSE_SOURCES if series.valid[s].any()]
    dof = {s: six_dof(series.T[s]) for s in shown}
    ref_dof = six_dof(T_ref) if reference == "truth" else None

    # 1. 6-DOF traces per source
    fig, axs = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for k, ax_name in enumerate(AXES):
        ax = axs[k % 3, k // 3]
        scale = 1.0 if k < 3 else 180 / np.pi
        for s in shown:
            y = np.where(series.valid[s], dof[s][:, k] * scale, np.nan)
            ax.plot(t, y, lw=0.8, color=COLORS[s], label=s)
        if ref_dof is not None:
            ax.plot(t, np.where(ref_ok, ref_dof[:, k] * scale, np.nan), "--", lw=0.8, color="k", label="truth")
        ax.set_ylabel(f"{ax_name} [{'m' if k < 3 else 'deg'}]")
    axs[0, 0].legend(fontsize=8, ncol=3)
    axs[2, 0].set_xlabel("time [s]")
    axs[2, 1].set_xlabel("time [s]")
    fig.suptitle("TCP in base: 6-DOF traces per source (Euler X-Y-Z)")
    save(fig, "traces_6dof.png")

    # 2. the fused signal against the reference
    fig, axs = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    ref_name = "truth" if reference == "truth" else "kinematic"
    ref_pos = T_ref[:, :3, 3]
    for k in range(3):
        axs[k].plot(t, np.where(ref_ok, ref_pos[:, k], np.nan), color=COLORS[ref_name], lw=0.8, label=ref_name)
        if "fused" in shown:
            fused_k = np.where(series.valid["fused"], dof["fused"][:, k], np.nan)
            axs[k].plot(t, fused_k, color=COLORS["fused"], lw=0.8, label="fused")
        axs[k].set_ylabel(f"{AXES[k]} [m]")
    for s in [s for s in ("slam", "marker", "fused") if s in shown]:
        ok = series.valid[s] & ref_ok
        err = np.full(len(t), np.nan)
        err[ok] = np.linalg.norm(series.T[s][ok, :3, 3] - ref_pos[ok], axis=1) * 1e3
        axs[3].plot(t, err, lw=0.7, color=COLORS[s], label=s)
    axs[3].set_ylabel(f"|p - p_{ref_name}| [mm]")
    axs[3].set_xlabel("time [s]")
    axs[0].legend(fontsize=8)
    axs[3].legend(fontsize=8)
    fig.suptitle("fused TCP against the reference")
    save(fig, "fused.png")

    # 3. weights, variances, window lengths
    fig, axs = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    for s in series.fusion_sources:
        for v, var_name in enumerate(series.variables):
            style = "-" if v < 3 else ":"
            axs[0].plot(t, series.weights[s][:, v], style, lw=0.8, color=COLORS.get(s), label=f"{s} {var_name}")
            with np.errstate(invalid="ignore"):
                var_v = series.variances[s][:, v]
                axs[1].semilogy(t, var_v, style, lw=0.8, color=COLORS.get(s), label=f"{s} {var_name}")
    for v, var_name in enumerate(series.variables):
        axs[2].plot(t, series.window[:, v], lw=0.8, label=var_name)
    axs[0].set_ylabel("weight")
    axs[1].set_ylabel("variance [m², rad²]")
    axs[2].set_ylabel("window length [ticks]")
    axs[2].set_xlabel("time [s]")
    for a in axs:
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7, ncol=4)
    fig.suptitle("fusion: weights, variances, window lengths")
    save(fig, "fusion_state.png")

    # 4. mode timeline with HALT reasons
    fig, axs = plt.subplots(2, 1, figsize=(11, 5), sharex=True, gridspec_kw={"height_ratios": [1, 1.4]})
    axs[0].step(t, series.mode, where="post", lw=1.0)
    axs[0].set_yticks(range(len(MODES)), MODES)
    axs[0].set_ylabel("mode")
    for row, bit in enumerate(HALT_REASONS):
        on = (series.halt_mask & bit) != 0
        axs[1].fill_between(t, row - 0.4, row + 0.4, where=on, step="post", color="tab:red", alpha=0.7)
    axs[1].set_yticks(range(len(HALT_REASONS)), list(HALT_REASONS.values()), fontsize=8)
    axs[1].set_ylim(-0.6, len(HALT_REASONS) - 0.4)
    axs[1].set_xlabel("time [s]")
    axs[1].set_title("HALT reasons (red while raised)", fontsize=9)
    save(fig, "modes.png")

    # 5. loop lateness histogram
    fig, ax = plt.subplots(figsize=(8, 4.5))
    hi = max(float(np.percentile(series.lateness_us, 99.9)) * 1.5, 10.0)
    bins = np.linspace(0, hi, 120).tolist()
    ax.hist(np.clip(series.lateness_us, 0, hi), bins=bins, log=True, color="tab:blue", alpha=0.8, label="lateness")
    ax.hist(np.clip(series.compute_us, 0, hi), bins=bins, log=True, color="tab:orange", alpha=0.5, label="compute")
    p50, p99 = np.percentile(series.lateness_us, [50, 99])
    ax.set_title(f"loop lateness: p50 {p50:.0f} µs, p99 {p99:.0f} µs, max {series.lateness_us.max():.0f} µs")
    ax.set_xlabel("µs (clipped at the right edge)")
    ax.set_ylabel("ticks")
    ax.legend()
    save(fig, "lateness_hist.png")

    # 6. 3-D trajectories
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    for s in shown:
        p = series.T[s][series.valid[s], :3, 3]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=0.8, color=COLORS[s], label=s)
    if reference == "truth":
        p = T_ref[ref_ok, :3, 3]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], "--", lw=0.8, color="k", label="truth")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(fontsize=8)
    ax.set_title("TCP trajectories in base")
    save(fig, "trajectories_3d.png")

    # 7. errors over time
    fig, axs = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for s in sources:
        ok = series.valid[s] & ref_ok
        if not ok.any():
            continue
        e = np.full((len(t), 6), np.nan)
        e[ok] = errors(series.T[s][ok], T_ref[ok])
        for k in range(len(AXES)):
            axs[k % 3, k // 3].plot(t, e[:, k], lw=0.7, color=COLORS[s], label=s)
    for k, ax_name in enumerate(AXES):
        axs[k % 3, k // 3].set_ylabel(f"e_{ax_name} [{UNITS[ax_name]}]")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle(f"errors against the {reference} reference")
    save(fig, "errors.png")

    return {"reference": reference, "table": rows, "figures": figures, "out": str(out)}
