"""``hdlr-gateway bench loop``: the core loop as deployed, measured.

The whole gateway runs (supervisor, core, io, camera and the embedded simulation), on a
free loopback port so it cannot disturb a gateway already running.  After a warm-up the
core's own lateness/compute histograms (1 µs bins, in shared memory) are snapshotted at
the start and end of the window; where ``cyclictest`` (Debian ``rt-tests``) is installed
it runs in the same window at the same period and priority, and its figures are printed
as the floor this machine allows.
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
from typing import Any

import numpy as np

from gateway.config import GatewayConfig
from gateway.ipc.records import LATENCY_HIST_BINS
from gateway.tools.cyclictest import cyclictest_available, percentiles_from_histogram, run_cyclictest_with_reason


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(hist: np.ndarray) -> dict[str, float | None]:
    """Percentiles of a 1 µs histogram whose last bin collects the overflow."""
    counts = hist[:-1].astype(np.int64)
    overflow = int(hist[-1])
    total = int(counts.sum()) + overflow
    if total == 0:
        return {"p50": None, "p99": None, "p99.9": None, "max": None, "samples": 0}
    p50, p99, p999 = percentiles_from_histogram(
        counts.tolist(), overflow, [50, 99, 99.9], overflow_value=float(LATENCY_HIST_BINS - 1)
    )
    nonzero = np.nonzero(hist)[0]
    return {"p50": p50, "p99": p99, "p99.9": p999, "max": float(nonzero[-1]), "samples": total, "overflow": overflow}


def _bench_config(cfg: GatewayConfig, recording_dir: str | None = None) -> GatewayConfig:
    """``cfg`` on free loopback ports and its own simulation segment."""
    data = cfg.model_dump(mode="json")
    data["zenoh"]["listen"] = [f"tcp/127.0.0.1:{_free_port()}"]
    data["zenoh"]["connect"] = []
    if data.get("sim"):
        data["sim"]["shm_name"] = f"hdlr-bench-{_free_port()}"
        natnet = data["sim"].get("natnet")
        marker = data.get("sources", {}).get("marker", {}).get("driver", {})
        if natnet is not None and marker.get("type") == "natnet":
            natnet["command_port"], natnet["data_port"] = _free_udp_port(), _free_udp_port()
            marker["command_port"], marker["data_port"] = natnet["command_port"], natnet["data_port"]
    if recording_dir is not None:
        data["recording"] = {**data.get("recording", {}), "enabled": False, "directory": recording_dir}
    return GatewayConfig.model_validate(data)


def _wait_ready(gw: Any, warmup_s: float) -> None:
    deadline = time.monotonic() + 90.0
    while not gw.all_ready():
        if time.monotonic() > deadline:
            raise RuntimeError("the gateway did not come up within 90 s; see its log")
        gw.poll(0.02)
    end_warmup = time.monotonic() + warmup_s
    while time.monotonic() < end_warmup:
        gw.poll(0.02)


def bench_loop(cfg: GatewayConfig, config_path: str | None, seconds: float, warmup_s: float = 3.0) -> dict[str, Any]:
    from gateway.runtime.supervisor import Gateway

    cfg = _bench_config(cfg)
    gw = Gateway(cfg, config_path)
    gw.start()
    try:
        _wait_ready(gw, warmup_s)
        seg = gw.segment
        assert seg is not None
        hist_slot = seg.slot("core_hist")
        status = seg.slot("core_status")
        st0 = status.read()[0].copy()
        h0 = hist_slot.read()[0].copy()

        cyclic: dict[str, Any] = {}
        thread = None
        interval_us = int(round(1e6 / cfg.loop.rate_hz))
        if cyclictest_available():

            def run() -> None:
                result, reason = run_cyclictest_with_reason(seconds, interval_us, cfg.loop.sched_fifo_priority)
                cyclic["result"], cyclic["reason"] = result, reason

            thread = threading.Thread(target=run, name="cyclictest", daemon=True)
            thread.start()
        else:
            cyclic["reason"] = "cyclictest not installed (Debian package rt-tests)"
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            gw.poll(0.02)
        h1 = hist_slot.read()[0].copy()
        st1 = status.read()[0].copy()
        if thread is not None:
            while thread.is_alive():
                gw.poll(0.05)
        lateness = h1["lateness_us"].astype(np.int64) - h0["lateness_us"].astype(np.int64)
        compute = h1["compute_us"].astype(np.int64) - h0["compute_us"].astype(np.int64)
        period_us = interval_us
        result: dict[str, Any] = {
            "config": config_path,
            "seconds": seconds,
            "rate_hz": cfg.loop.rate_hz,
            "joints": len(cfg.kinematics.joints),
            "visual_sources": len(cfg.sources),
            "ticks": int(st1["ticks"] - st0["ticks"]),
            "overruns": int(st1["overruns"] - st0["overruns"]),
            "misses": int(lateness[period_us:].sum()),
            "sched_fifo": bool(st1["sched_fifo"]),
            "memory_locked": bool(st1["memory_locked"]),
            "lateness_us": _stats(lateness),
            "compute_us": _stats(compute),
        }
        cr = cyclic.get("result")
        if cr is not None:
            result["cyclictest"] = {
                "p50": cr.p50_us,
                "p99": cr.p99_us,
                "p99.9": cr.p999_us,
                "max": cr.max_us,
                "samples": cr.samples,
                "command": " ".join(cr.command),
            }
            if cr.p99_us:
                result["lateness_p99_ratio_to_cyclictest"] = result["lateness_us"]["p99"] / cr.p99_us
        else:
            result["cyclictest"] = {"unavailable": cyclic.get("reason")}
        return result
    finally:
        gw.shutdown()


def format_loop_result(r: dict[str, Any]) -> str:
    def row(name: str, s: dict) -> str:
        if "unavailable" in s:
            return f"  {name:<22} unavailable: {s['unavailable']}"
        return (
            f"  {name:<22} p50 {s['p50']:>7.0f}  p99 {s['p99']:>7.0f}  p99.9 {s['p99.9']:>7.0f}  "
            f"max {s['max']:>7.0f}  µs  ({s['samples']} samples)"
        )

    lines = [
        f"hdlr-gateway bench loop: {r['seconds']:.0f} s at {r['rate_hz']} Hz, {r['joints']} joints, "
        f"{r['visual_sources']} visual sources, SCHED_FIFO {'on' if r['sched_fifo'] else 'off'}, "
        f"mlockall {'on' if r['memory_locked'] else 'off'}",
        row("core loop lateness", r["lateness_us"]),
        row("cyclictest (floor)", r["cyclictest"]),
        row("per-tick compute", r["compute_us"]),
        f"  ticks {r['ticks']}, deadline misses (late ≥ 1 period) {r['misses']}, "
        f"overruns (periods skipped) {r['overruns']}",
    ]
    if "lateness_p99_ratio_to_cyclictest" in r:
        lines.append(f"  lateness p99 / cyclictest p99 = {r['lateness_p99_ratio_to_cyclictest']:.2f} (target ≤ 1.5)")
    lines.append(f"  compute p99 {r['compute_us']['p99']:.0f} µs (target ≤ 100 µs)")
    return "\n".join(lines)


def bench_recording(
    cfg: GatewayConfig, config_path: str | None, window_s: float, rounds: int, warmup_s: float = 3.0
) -> dict[str, Any]:
    """Core lateness with and without the recorder, in one gateway run: windows of
    ``window_s`` alternate off / on (``cmd/recording/start`` / ``stop`` over Zenoh), and
    the core's own 1 µs histograms are summed per condition."""
    import tempfile

    import zenoh

    from gateway.runtime.supervisor import Gateway

    with tempfile.TemporaryDirectory(prefix="hdlr-bench-rec-") as rec_dir:
        cfg = _bench_config(cfg, rec_dir)
        gw = Gateway(cfg, config_path)
        gw.start()
        session = None
        try:
            _wait_ready(gw, warmup_s)
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("connect/endpoints", json.dumps(cfg.zenoh.listen))
            session = zenoh.open(conf)

            def command(name: str) -> dict[str, Any]:
                for _ in range(3):  # a loaded machine may miss one
                    for reply in session.get(f"{cfg.key_root}/cmd/recording/{name}", timeout=10.0):
                        if reply.ok is not None:
                            return json.loads(reply.ok.payload.to_string())
                        err = reply.err.payload.to_string() if reply.err is not None else "no payload"
                        raise RuntimeError(f"cmd/recording/{name}: {err}")
                raise RuntimeError(f"cmd/recording/{name}: no reply")

            seg = gw.segment
            assert seg is not None
            hist_slot, status = seg.slot("core_hist"), seg.slot("core_status")
            hists = {c: np.zeros(LATENCY_HIST_BINS, np.int64) for c in ("off", "on")}
            compute = {c: np.zeros(LATENCY_HIST_BINS, np.int64) for c in ("off", "on")}
            overruns = {"off": 0, "on": 0}
            recorded: dict[str, Any] = {}
            for _ in range(rounds):
                for cond in ("off", "on"):
                    if cond == "on":
                        command("start")
                    h0, st0 = hist_slot.read()[0].copy(), status.read()[0].copy()
                    t0 = time.monotonic()
                    while time.monotonic() - t0 < window_s:
                        gw.poll(0.02)
                    h1, st1 = hist_slot.read()[0].copy(), status.read()[0].copy()
                    hists[cond] += h1["lateness_us"].astype(np.int64) - h0["lateness_us"].astype(np.int64)
                    compute[cond] += h1["compute_us"].astype(np.int64) - h0["compute_us"].astype(np.int64)
                    overruns[cond] += int(st1["overruns"] - st0["overruns"])
                    if cond == "on":
                        st = command("status")
                        recorded["bytes"] = recorded.get("bytes", 0) + (st.get("bytes") or 0)
                        recorded["dropped_ticks"] = st["dropped_ticks"]
                        recorded["state"] = st["state"]
                        command("stop")
            return {
                "config": config_path,
                "window_s": window_s,
                "rounds": rounds,
                "rate_hz": cfg.loop.rate_hz,
                "sched_fifo": bool(status.read()[0]["sched_fifo"]),
                "without_recording": {
                    "lateness_us": _stats(hists["off"]),
                    "compute_us": _stats(compute["off"]),
                    "overruns": overruns["off"],
                },
                "with_recording": {
                    "lateness_us": _stats(hists["on"]),
                    "compute_us": _stats(compute["on"]),
                    "overruns": overruns["on"],
                },
                "recorder": recorded,
            }
        finally:
            if session is not None:
                session.close()
            gw.shutdown()


def format_recording_result(r: dict[str, Any]) -> str:
    lines = [
        f"hdlr-gateway bench recording: {r['rounds']} x ({r['window_s']:.0f} s off + {r['window_s']:.0f} s on) "
        f"at {r['rate_hz']} Hz, SCHED_FIFO {'on' if r['sched_fifo'] else 'off'}"
    ]
    for name in ("without_recording", "with_recording"):
        s = r[name]["lateness_us"]
        c = r[name]["compute_us"]
        lines.append(
            f"  {name.replace('_', ' '):<18} lateness p50 {s['p50']:>6.0f}  p99 {s['p99']:>6.0f}  "
            f"p99.9 {s['p99.9']:>6.0f}  max {s['max']:>6.0f} µs  compute p99 {c['p99']:>5.0f} µs  "
            f"overruns {r[name]['overruns']}  ({s['samples']} ticks)"
        )
    rec = r["recorder"]
    lines.append(f"  recorder: {rec.get('bytes', 0) / 1e6:.1f} MB written, {rec.get('dropped_ticks')} ticks dropped")
    return "\n".join(lines)


def cmd_bench_recording(args: argparse.Namespace) -> int:
    from gateway.cli.common import load

    cfg, path = load(args.config)
    result = bench_recording(cfg, path, args.window, args.rounds, warmup_s=args.warmup)
    print(json.dumps(result, indent=2) if args.json else format_recording_result(result))
    return 0


def cmd_bench_loop(args: argparse.Namespace) -> int:
    from gateway.cli.common import load

    cfg, path = load(args.config)
    if args.cpu is not None:
        cfg.loop.cpu_affinity = [args.cpu]
    result = bench_loop(cfg, path, args.seconds, warmup_s=args.warmup)
    print(json.dumps(result, indent=2) if args.json else format_loop_result(result))
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    b = sub.add_parser("bench", help="benchmarks")
    bsub = b.add_subparsers(dest="bench", required=True)
    bl = bsub.add_parser("loop", help="the core loop as deployed, with io and the simulation running")
    bl.add_argument("--seconds", type=float, default=10.0)
    bl.add_argument("--warmup", type=float, default=3.0)
    bl.add_argument("--config")
    bl.add_argument("--json", action="store_true")
    bl.add_argument("--cpu", type=int, help="pin the core process to this CPU and keep the rest off it")
    bl.set_defaults(func=cmd_bench_loop)
    br = bsub.add_parser("recording", help="core loop lateness with and without the recorder, in one run")
    br.add_argument("--window", type=float, default=10.0, help="seconds per window (default 10)")
    br.add_argument("--rounds", type=int, default=3, help="off/on pairs (default 3)")
    br.add_argument("--warmup", type=float, default=3.0)
    br.add_argument("--config")
    br.add_argument("--json", action="store_true")
    br.set_defaults(func=cmd_bench_recording)
    from gateway.tools.soak import register as register_soak

    register_soak(bsub)
    return b
