"""Core loop lateness with and without the recorder writing, in one run (prints figures,
asserts nothing).

The real core process (``core_main``: SCHED_FIFO and mlockall where granted) runs on a
segment of its own; this process plays io: every 5 ms it drains the telemetry ring and,
in the "on" windows, hands each batch to a ``Recorder`` writing MCAP (its writer thread
encodes, compresses and writes in this process, as in io).  Windows alternate off / on and
the core's own 1 µs histograms are summed per condition.  Lighter than ``hdlr-gateway bench
recording`` (no simulation, drivers or Zenoh), so it runs on a loaded machine too; the
pipeline runs every tick in HALT (no inputs), the recorder writes every tick's telemetry.

    .venv/bin/python tests/bench/bench_recording.py [--window 10] [--rounds 3] [--config PATH]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gateway.cli.bench import _stats  # noqa: E402
from gateway.cli.common import load  # noqa: E402
from gateway.ipc.mailbox import SharedSegment  # noqa: E402
from gateway.ipc.records import LATENCY_HIST_BINS, layout_for  # noqa: E402
from gateway.recording.recorder import Recorder  # noqa: E402
from gateway.runtime.core_process import core_main  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--window", type=float, default=10.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--config")
    args = ap.parse_args()
    cfg, _ = load(args.config)
    with tempfile.TemporaryDirectory(prefix="hdlr-bench-rec-") as rec_dir:
        data = cfg.model_dump(mode="json")
        data["recording"] = {"enabled": False, "directory": rec_dir}
        cfg = type(cfg).model_validate(data)
        seg = SharedSegment(layout_for(cfg), create=True)
        ctx = mp.get_context("spawn")
        core = ctx.Process(target=core_main, args=(json.dumps(data), seg.name), name="core")
        core.start()
        recorder = Recorder(cfg)
        ring = seg.ring("telemetry")
        hist, status = seg.slot("core_hist"), seg.slot("core_status")
        io_status = seg.slot("io_status")
        hb = 0
        try:
            deadline = time.monotonic() + 120
            while int(status.read()[0]["ticks"]) < 2000:  # the core is up and ticking
                if time.monotonic() > deadline or not core.is_alive():
                    raise RuntimeError("the core did not start")
                time.sleep(0.05)
            ring.start_at_head()
            lat = {c: np.zeros(LATENCY_HIST_BINS, np.int64) for c in ("off", "on")}
            comp = {c: np.zeros(LATENCY_HIST_BINS, np.int64) for c in ("off", "on")}
            ticks = {"off": 0, "on": 0}
            for _ in range(args.rounds):
                for cond in ("off", "on"):
                    if cond == "on":
                        recorder.start()
                    h0, s0 = hist.read()[0].copy(), status.read()[0].copy()
                    t0 = time.monotonic()
                    while time.monotonic() - t0 < args.window:
                        hb += 1
                        io_status.write(heartbeat=hb, t_ns=time.monotonic_ns(), pid=os.getpid(), ready=True,
                                        output_path_ok=True, valves_safe=True)  # fmt: skip
                        recs = ring.pop_all()
                        if cond == "on":
                            recorder.on_telemetry(recs)
                        time.sleep(0.005)
                    h1, s1 = hist.read()[0].copy(), status.read()[0].copy()
                    lat[cond] += h1["lateness_us"].astype(np.int64) - h0["lateness_us"].astype(np.int64)
                    comp[cond] += h1["compute_us"].astype(np.int64) - h0["compute_us"].astype(np.int64)
                    ticks[cond] += int(s1["ticks"] - s0["ticks"])
                    if cond == "on":
                        st = recorder.stop()
            time.sleep(0.5)
            st = recorder.status()
            sched = bool(status.read()[0]["sched_fifo"])
        finally:
            sup = seg.slot("supervisor")
            sup.write(shutdown=True)
            core.join(10)
            if core.is_alive():
                core.kill()
            recorder.close()
            seg.close()
            seg.unlink()
        load_avg = os.getloadavg()[0]
        print(f"bench_recording: {args.rounds} x ({args.window:.0f} s off + {args.window:.0f} s on) at "
              f"{cfg.loop.rate_hz} Hz, core SCHED_FIFO {'on' if sched else 'off'}, load {load_avg:.1f}")  # fmt: skip
        for cond, name in (("off", "without recording"), ("on", "with recording")):
            s, c = _stats(lat[cond]), _stats(comp[cond])
            print(f"  {name:<18} lateness p50 {s['p50']:>6.0f}  p99 {s['p99']:>6.0f}  p99.9 {s['p99.9']:>6.0f}  "
                  f"max {s['max']:>6.0f} µs   compute p99 {c['p99']:>5.0f} µs   ({ticks[cond]} ticks)")  # fmt: skip
        print(f"  recorder: {st['messages']} messages in {len(st['files'])} files, {st['dropped_ticks']} ticks dropped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
