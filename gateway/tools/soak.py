"""``hdlr-gateway bench soak --minutes M``: a long run of the gateway on its embedded
simulation, the boom kept moving, sampled every ``--every`` seconds per process (RSS, open
file descriptors, threads) plus the /dev/shm entries and the loop figures (lateness and
compute percentiles and overruns from ``health``, the mode).  Writes ``soak.csv`` and a
``soak.md`` summary: RSS growth after warm-up per process, fds and /dev/shm entries
min/max, mode changes after warm-up.  Flat means RSS growth < 5 % after warm-up and fds and
/dev/shm entries constant."""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import time
from pathlib import Path
from typing import Any

from gateway.ipc.records import MODES, PROCESS_NAMES
from gateway.runtime.lifeline import children_of


def proc_figures(pid: int) -> dict[str, int] | None:
    """RSS [kB], open fds, threads of ``pid`` (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            status = dict(line.split(":", 1) for line in f if ":" in line)
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    return {
        "rss_kb": int(status["VmRSS"].split()[0]) if "VmRSS" in status else 0,
        "fds": fds,
        "threads": int(status.get("Threads", "0").strip() or 0),
    }


def shm_entries(names: tuple[str, ...]) -> tuple[int, int]:
    """(this gateway's /dev/shm entries: its segments by name, and *.zenoh files on the host)."""
    try:
        entries = os.listdir("/dev/shm")
    except OSError:
        return -1, -1
    return sum(1 for e in entries if e in names), sum(1 for e in entries if e.endswith(".zenoh"))


def soak(base: dict[str, Any], out: Path, minutes: float, every_s: float, warmup_s: float, camera: str) -> int:
    from gateway.calibration.files import write_text_atomic
    from gateway.scenarios.faults import Mover, Run, sim_segment_name

    out.mkdir(parents=True, exist_ok=True)
    run = Run(base, camera, out, "soak")
    rows: list[dict[str, Any]] = []
    try:
        if run.wait_mode("FUSED", 120) is None:
            print(f"the gateway did not reach FUSED (mode {run.watch.mode()})")
        run.mover = Mover(run.client, run.watch)
        t0 = time.monotonic()
        end = t0 + minutes * 60.0
        next_sample = t0
        while time.monotonic() < end:
            now = time.monotonic()
            if now < next_sample:
                time.sleep(min(1.0, next_sample - now))
                continue
            next_sample += every_s
            sup = run.watch.gw.slot("supervisor").read()[0]
            ok, health = run.client.query("cmd/status", timeout=3.0)
            own, zenoh_files = shm_entries((run.segment, sim_segment_name(run.cfg)))
            row: dict[str, Any] = {"t_s": round(now - t0, 1), "shm_entries": own, "zenoh_shm_files": zenoh_files}
            pids = {"supervisor": run.gw.proc.pid} | {
                n: int(sup["pids"][i]) for i, n in enumerate(PROCESS_NAMES) if int(sup["pids"][i])
            }
            if "sim" in pids:
                pids |= {f"sim_can{'' if i == 0 else i}": p for i, p in enumerate(children_of(pids["sim"]))}
            for name, pid in pids.items():
                fig = proc_figures(pid) or {"rss_kb": 0, "fds": 0, "threads": 0}
                for k, v in fig.items():
                    row[f"{name}_{k}"] = v
            loop = health.get("loop", {}) if ok else {}
            row["mode"] = health.get("mode") if ok else run.watch.mode()
            for key in ("lateness_us", "compute_us"):
                stats = loop.get(key) or {}
                for p in ("p50", "p99", "max"):
                    row[f"{key}_{p}"] = stats.get(p)
            row["overruns"] = loop.get("overruns")
            row["restarts"] = sum(int(x) for x in sup["restarts"])
            rows.append(row)
            print(json.dumps(row), flush=True)
        # mode changes after warm-up, from the per-tick observer
        window = [s for s in run.watch.since(t0 + warmup_s) if s[1] >= 0]
        changes = sum(1 for a, b in zip(window, window[1:], strict=False) if a[1] != b[1])
        modes = sorted({MODES[s[1]] for s in window})
    finally:
        run.close()
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "t_s", k))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "soak.csv", buf.getvalue())
    after = [r for r in rows if r["t_s"] >= warmup_s]
    lines = [
        f"Soak: {minutes:g} min, sampled every {every_s:g} s, warm-up {warmup_s:g} s, eye-in-hand source "
        f"{'mock' if camera == 'mock' else 'rendered'}; {len(rows)} samples.",
        "",
        "| process | RSS after warm-up [MB] | RSS at end [MB] | growth | fds min-max | threads min-max |",
        "|---|---|---|---|---|---|",
    ]
    flat = True
    for name in ("supervisor", *PROCESS_NAMES, "sim_can"):
        rss: list[float] = [r[f"{name}_rss_kb"] for r in after if r.get(f"{name}_rss_kb")]
        if not rss:
            continue
        fds = [r[f"{name}_fds"] for r in after if r.get(f"{name}_fds")]
        thr = [r[f"{name}_threads"] for r in after if r.get(f"{name}_threads")]
        growth = (rss[-1] - rss[0]) / rss[0] * 100.0
        flat &= growth < 5.0 and max(fds) == min(fds)
        lines.append(
            f"| {name} | {rss[0] / 1024:.1f} | {rss[-1] / 1024:.1f} | {growth:+.1f} % | {min(fds)}-{max(fds)} "
            f"| {min(thr)}-{max(thr)} |"
        )
    shm = [r["shm_entries"] for r in after]
    if shm:
        flat &= max(shm) == min(shm)
        zf = [r["zenoh_shm_files"] for r in after]
        lines += [
            "",
            f"/dev/shm entries of this gateway after warm-up: {min(shm)}-{max(shm)}; "
            f"*.zenoh files on the host (other sessions'; this gateway's shm transport is off): {min(zf)}-{max(zf)}.",
        ]
    lines.append(f"Mode changes after warm-up: {changes} (modes seen: {', '.join(modes)}).")
    lat: list[float] = [r["lateness_us_p99"] for r in after if r.get("lateness_us_p99") is not None]
    if lat:
        lines.append(f"Loop lateness p99 over the samples: {min(lat):.0f}-{max(lat):.0f} µs.")
    overruns: list[int] = [r["overruns"] for r in after if r.get("overruns") is not None]
    if overruns:
        lines.append(f"Core overruns (skipped periods) during the run: {overruns[-1] - overruns[0]}.")
    lines.append(f"Restarts: {rows[-1]['restarts'] if rows else '-'}. Flat: {'yes' if flat else 'NO'}.")
    write_text_atomic(out / "soak.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if flat and not changes else 1


def cmd_soak(args: argparse.Namespace) -> int:
    from gateway.config import default_config_path, load_yaml

    path = Path(args.config) if args.config else default_config_path()
    return soak(load_yaml(path.read_text()), Path(args.out), args.minutes, args.every, args.warmup, args.camera)


def register(bsub: argparse._SubParsersAction) -> None:
    s = bsub.add_parser("soak", help="a long run: RSS, fds, /dev/shm entries per process and the loop figures")
    s.add_argument("--minutes", type=float, default=30.0)
    s.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    s.add_argument("--warmup", type=float, default=60.0, help="seconds before growth is counted")
    s.add_argument("--out", default="soak-out", help="directory for soak.csv, soak.md and the gateway's log")
    s.add_argument("--config", help="base config (default: the bundled default.yaml); ports are replaced")
    s.add_argument("--camera", choices=("mock", "rendered"), default="mock")
    s.set_defaults(func=cmd_soak)
