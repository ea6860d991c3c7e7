"""Per-tick compute of the core loop in isolation (no other process competing).

Runs ``CoreLoop.tick`` of the shipped default config (6 joints, two visual sources, both
available) on synthetic mailbox contents, and as a baseline the bare forward kinematics
of the same chain, in the same run.  Prints percentiles; asserts nothing.  By default both
sources deliver a new sample on every tick (the worst case: every tick gates, books and
fuses two samples); ``--every N`` delivers them on every N-th tick only, one source offset by
half of that from the other (``--every 10``: 100 Hz, as a tracker).

    .venv/bin/python tests/bench/bench_tick.py [--ticks 20000] [--every 1]
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from core.se3 import pose_from_transform, transform_inverse
from gateway.config import default_config_path, load_config
from gateway.ipc.mailbox import SharedSegment
from gateway.ipc.records import layout_for
from gateway.runtime.core_process import CoreLoop


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--every", type=int, default=1, help="a new sample of each source every N ticks")
    args = ap.parse_args()
    cfg = load_config(default_config_path())
    with SharedSegment(layout_for(cfg), create=True) as seg:
        loop = CoreLoop(cfg, seg)
        q = np.array(cfg.sim.plant["q_initial"])
        T = loop.pipeline.params.chain.forward(q)
        samples = []
        for sp in loop.pipeline.params.sources:
            p, quat = pose_from_transform(transform_inverse(sp.T_base_world) @ T @ sp.T_tcp_sensor)
            samples.append((seg.slot(sp.name), p, quat))
        joints = seg.slot("joints")
        io_status = seg.slot("io_status")
        gc.collect()
        gc.disable()
        tick_ns = np.empty(args.ticks, np.int64)
        fk_ns = np.empty(args.ticks, np.int64)
        chain = loop.pipeline.params.chain
        now = time.monotonic_ns
        for i in range(args.ticks):
            # Fresh samples each tick, written outside the timed part (drivers do this in io).
            t = now()
            joints.write(t_ns=t, positions=q, valid=np.ones(len(q), bool))
            io_status.write(heartbeat=i + 1, output_path_ok=True)
            for k, (slot, p, quat) in enumerate(samples):
                if (i + k * (args.every // 2)) % args.every == 0:
                    slot.write(t_ns=t, position=p, quaternion=quat, valid=True, quality=0.0)
            a = now()
            loop.tick(a, 0)
            b = now()
            chain.forward(q)
            c = now()
            tick_ns[i], fk_ns[i] = b - a, c - b
        gc.enable()
        mode = loop.pipeline.outputs.mode
        del loop
    for name, v in (("core tick (inputs+pipeline+outputs)", tick_ns), ("baseline: forward kinematics", fk_ns)):
        p50, p99, p999 = np.percentile(v, [50, 99, 99.9]) / 1e3
        print(f"{name:<38} p50 {p50:7.1f}  p99 {p99:7.1f}  p99.9 {p999:7.1f}  max {v.max() / 1e3:7.1f} µs")
    print(f"mode during the run: {mode}; tick p50 / FK p50 = {np.median(tick_ns) / np.median(fk_ns):.1f}")


if __name__ == "__main__":
    main()
