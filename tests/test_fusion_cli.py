"""``hdlr-gateway fuse`` (offline, TUM in and out) and ``hdlr-gateway sim scenario fusion-cases``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gateway.cli import fuse as fuse_cli
from gateway.cli.fuse import TumError, read_tum
from gateway.scenarios import fusion_cases as fusion_scenarios


def truth(t):
    return np.stack([1.0 + 0.05 * np.sin(0.5 * t), 2.0 + 0.0 * t, 0.5 + 0.03 * np.cos(0.4 * t)], axis=1)


def write_source(path: Path, rate: float, sigma: float, seed: int, t_end: float = 8.0, t0: float = 1700000000.0):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, t_end, 1 / rate)
    p = truth(t) + rng.normal(0, sigma, (len(t), 3))
    q = Rotation.from_euler("xyz", np.stack([0.1 + 0 * t, 0.2 + 0.05 * np.sin(t), 0.3 + 0 * t], axis=1)).as_quat()
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for ti, pi, qi in zip(t, p, q):
            f.write(
                f"{t0 + ti:.6f} {pi[0]:.6f} {pi[1]:.6f} {pi[2]:.6f} {qi[0]:.8f} {qi[1]:.8f} {qi[2]:.8f} {qi[3]:.8f}\n"
            )
    return t0


def test_fuse_writes_the_fused_trajectory_and_its_telemetry(tmp_path, capsys):
    t0 = write_source(tmp_path / "slam.tum", 30, 0.004, 1)
    write_source(tmp_path / "marker.tum", 100, 0.004, 2, t_end=6.0)  # the marker stops at 6 s
    rc = fuse_cli.main(
        [
            "--source",
            "slam=" + str(tmp_path / "slam.tum"),
            "--source",
            "marker=" + str(tmp_path / "marker.tum"),
            "--out",
            str(tmp_path / "fused.tum"),
            "--telemetry",
            str(tmp_path / "fusion.csv"),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    fused = read_tum(tmp_path / "fused.tum")
    # 1 kHz from the first to the last sample (8 s), every tick with a source has an output
    assert len(fused.t_ns) == pytest.approx(8000, abs=40)
    assert np.all(np.diff(fused.t_ns) == 1_000_000) and fused.t_ns[0] == int(t0 * 1e9)
    t = (fused.t_ns - fused.t_ns[0]) / 1e9
    err = np.linalg.norm(fused.position - truth(t), axis=1)
    assert np.sqrt(np.mean(err[t > 4.5] ** 2)) < 0.01
    rows = list(csv.DictReader(open(tmp_path / "fusion.csv")))
    assert len(rows) == len(fused.t_ns)
    assert {
        "t",
        "state",
        "selected",
        "slam_w_x",
        "marker_var_orientation",
        "N_x",
        "fused_var_z",
        "marker_rejections",
        "smoothing_orientation",
    } <= set(rows[0])
    states = [r["state"] for r in rows]
    assert states[0] == "warmup" and rows[0]["selected"] == "slam"  # the first --source is preferred
    assert "fused" in states
    # the marker's samples stop at 6 s: it is lost after the timeout (0.1 s) and slam goes on alone
    late = rows[-500]
    assert late["marker_available"] == "0" and late["state"] == "single" and late["selected"] == "slam"
    assert float(late["slam_w_x"]) == 1.0


def test_fuse_paper_mode_and_config(tmp_path, capsys):
    write_source(tmp_path / "a.tum", 50, 0.002, 1, t_end=6.0)
    write_source(tmp_path / "b.tum", 50, 0.002, 2, t_end=6.0)
    cfg = Path(__file__).resolve().parent.parent / "config" / "default.yaml"
    rc = fuse_cli.main(
        [
            "--source",
            f"marker={tmp_path / 'a.tum'}",
            "--source",
            f"slam={tmp_path / 'b.tum'}",
            "--orientation",
            "paper",
            "--rate",
            "500",
            "--config",
            str(cfg),
            "--out",
            str(tmp_path / "f.tum"),
            "--telemetry",
            str(tmp_path / "f.csv"),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    header = next(csv.reader(open(tmp_path / "f.csv")))
    assert "marker_w_a" in header and "N_c" in header  # per-variable fusion of x y z a b c
    assert len(read_tum(tmp_path / "f.tum").t_ns) == pytest.approx(3000, abs=10)
    assert "(paper)" in capsys.readouterr().err


@pytest.mark.parametrize(
    "content,message",
    [
        ("0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0\n", "a.tum:2: expected 8 numbers"),
        ("0.0 1 2 x 0 0 0 1\n", "a.tum:1: not a number"),
        ("0.1 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 1\n", "timestamps must increase"),
        ("0.0 1 2 3 0 0 0 0\n", "zero quaternion"),
        ("# only a comment\n", "no poses"),
    ],
)
def test_bad_tum_input_is_refused_with_file_and_line(tmp_path, capsys, content, message):
    (tmp_path / "a.tum").write_text(content)
    write_source(tmp_path / "b.tum", 50, 0.002, 2, t_end=1.0)
    rc = fuse_cli.main(
        ["--source", f"a={tmp_path / 'a.tum'}", "--source", f"b={tmp_path / 'b.tum'}", "--out", str(tmp_path / "o.tum")]
    )
    assert rc == 2 and message in capsys.readouterr().err


def test_tum_timestamps_are_read_exactly():
    assert fuse_cli._time_ns("1700000000.123456789") == 1_700_000_000_123_456_789
    assert fuse_cli._time_ns("0.5") == 500_000_000 and fuse_cli._time_ns("1e-3") == 1_000_000
    assert fuse_cli._format_time(1_700_000_000_000_000_001) == "1700000000.000000001"
    with pytest.raises(TumError, match="cannot read"):
        read_tum("/nonexistent/x.tum")


def test_source_spec_must_be_name_equals_file(tmp_path):
    with pytest.raises(SystemExit, match="NAME=FILE"):
        fuse_cli.main(["--source", "slam.tum", "--out", str(tmp_path / "o.tum")])


def test_the_command_line_has_fuse_at_the_top_and_fusion_cases_under_sim_scenario():
    from gateway.cli import build_parser

    p = build_parser()
    a = p.parse_args(["fuse", "--source", "a=x.tum", "--out", "o.tum"])
    assert a.func is fuse_cli.cmd_fuse and a.rate == 1000.0 and a.orientation is None
    a = p.parse_args(["sim", "scenario", "fusion-cases", "--out", "d"])
    assert a.func is fusion_scenarios.cmd_fusion_cases and a.scenario_duration == 60.0
    from gateway.cli.sim import cmd_sim

    assert p.parse_args(["sim", "--duration", "5"]).func is cmd_sim


def test_fusion_cases_write_the_figures_and_the_table(tmp_path, capsys):
    out = tmp_path / "cases"
    rc = fusion_scenarios.main(["--out", str(out), "--duration", "12", "--rate", "200"])
    assert rc == 0, capsys.readouterr().err
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == [
        "fig03_case1_poses.png",
        "fig04_case1_weights.png",
        "fig05_case1_variances.png",
        "fig06_case1_windows.png",
        "fig07_case2_Nmin.png",
        "fig08_case2_Nmax.png",
        "fig09_case2_adaptive.png",
        "fig10_case3_smoothing.png",
        "fig11_case2_paper_vs_so3.png",
    ]
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    rows = list(csv.DictReader(open(out / "fusion_cases.csv")))
    assert len(rows) == 14 and "| case |" in (out / "fusion_cases.md").read_text()
    by = {(r["case"], r["variant"], r["mode"]): r for r in rows}
    # case 1: the marker's orientation is 15 × noisier than SLAM's: SLAM carries the orientation
    assert float(by[("1 normal", "adaptive N", "so3")]["w_slam_rot"]) > 0.95
    assert float(by[("1 normal", "adaptive N", "paper")]["w_slam_rot"]) > 0.8
    # case 3: with smoothing no step exceeds ε = 3 cm; without, the loss of a source jumps
    for mode in ("paper", "so3"):
        assert float(by[("3 loss", "smoothing", mode)]["max_step_mm"]) <= 30.0 + 1e-6
        assert float(by[("3 loss", "no smoothing", mode)]["max_step_mm"]) > 60.0


def test_latency_delays_a_sources_samples_to_their_arrival_and_is_validated(tmp_path, capsys):
    t0 = write_source(tmp_path / "slam.tum", 50, 0.0, 1, t_end=2.0)
    src = read_tum(tmp_path / "slam.tum")
    out = tmp_path / "fused.tum"
    args = ["--source", "slam=" + str(tmp_path / "slam.tum"), "--out", str(out), "--timeout", "0.2"]
    assert fuse_cli.main([*args, "--latency", "slam=0.05"]) == 0, capsys.readouterr().err
    fused = read_tum(out)
    # the first sample (acquired at t0) reaches the loop 50 ms later: nothing before that
    assert fused.t_ns[0] == int(round(t0 * 1e9)) + 50_000_000
    # each tick holds the newest sample acquired at least 50 ms before it
    k = 500  # 0.5 s after the first output
    t_tick = fused.t_ns[k]
    newest = src.t_ns[src.t_ns <= t_tick - 50_000_000][-1]
    assert np.allclose(fused.position[k], src.position[src.t_ns == newest][0], atol=1e-6)
    assert fuse_cli.main(args) == 0
    assert read_tum(out).t_ns[0] == int(round(t0 * 1e9))  # without it: from the first sample on
    for spec, message in (
        ("marker=0.03", "no --source named 'marker'"),
        ("slam=-0.01", "within 0..10"),
        ("slam=nan", "within 0..10"),
        ("slam=fast", "not a number"),
        ("slam", "NAME=SECONDS"),
    ):
        with pytest.raises(SystemExit, match=message):
            fuse_cli.main([*args, "--latency", spec])
