"""Benchmark: per-tick cost of the fusion (``PoseFusion.step``) for n = 2 and 4 sources and
N_max from 200 to 4000, in both orientation modes, after the initialisation phase.

Sources sample a moving TCP at their own rates (120 Hz marker, 40 Hz SLAM; with n = 4 also
100 Hz and 60 Hz), with noise, held on a 1 kHz loop clock and handed over as 4x4 transforms,
as the pipeline does.  The cost must not grow with N (O(1) windows): the last column is p50
and p99 relative to N_max = 200.  Baselines measured in the same run: the bare loop that
builds the inputs (subtracted from nothing; shown for scale) and ``DHChain.forward`` of the
6-joint chain (the kinematics of the same tick).  Prints figures, asserts nothing.

    .venv/bin/python tests/bench/bench_fusion.py [--ticks 10000] [--modes so3,paper]
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import time

import numpy as np

from core.fusion import FusionParams, FusionSource, PoseFusion
from core.se3 import quat_from_euler_xyz, transform_from_pose
from sim_drivers.plant import hiab033_nominal_chain

RATES = (120.0, 40.0, 100.0, 60.0)
NOISE = (0.0005, 0.003, 0.002, 0.004)


def make_inputs(n: int, ticks: int, seed: int = 0):
    """Per tick: sample times and 4x4 poses of each source (held between its samples)."""
    rng = np.random.default_rng(seed)
    t = np.arange(ticks) * 1e-3
    poses, stamps = [], []
    for i in range(n):
        period = 1.0 / RATES[i]
        k = np.floor((t - rng.uniform(0, period)) / period)  # index of the latest sample
        ts = k * period
        p = np.stack([2.0 + 0.3 * np.sin(0.2 * ts), 0.5 * np.cos(0.15 * ts), 1.0 + 0.1 * np.sin(0.3 * ts)], axis=1)
        p += rng.normal(0, NOISE[i], p.shape)
        q = quat_from_euler_xyz(np.stack([0.1 * np.sin(0.1 * ts), 0.2 + 0 * ts, 0.3 * np.cos(0.1 * ts)], axis=1))
        Ts, last, cur = [], None, None
        for j in range(ticks):
            if k[j] != last:
                cur = transform_from_pose(p[j], q[j])
                last = k[j]
            Ts.append(cur)
        poses.append(Ts)
        stamps.append((np.round(ts * 1e9)).astype(np.int64).tolist())
    return poses, stamps


class Case:
    """One fusion stepping through the input streams; ``run`` times its next ticks."""

    def __init__(self, mode: str, n: int, N_max: int, inputs) -> None:
        self.poses, self.stamps = inputs
        self.n = n
        self.f = PoseFusion(
            FusionParams(orientation=mode, N_min=min(200, N_max), N_max=N_max),
            [FusionSource(f"s{i}", 0.03) for i in range(n)],
        )
        self.k = 0
        self.avail, self.st, self.ps = [True] * n, [0] * n, [None] * n
        self.samples: list[np.ndarray] = []

    def run(self, ticks: int, record: bool) -> None:
        n, st, ps, poses, stamps = self.n, self.st, self.ps, self.poses, self.stamps
        step, avail, now = self.f.step, self.avail, time.perf_counter_ns
        out = np.empty(ticks, np.int64)
        k0 = self.k
        for j in range(ticks):
            k = k0 + j
            for i in range(n):
                st[i] = stamps[i][k]
                ps[i] = poses[i][k]
            a = now()
            step(k * 1_000_000, avail, st, ps)
            out[j] = now() - a
        self.k = k0 + ticks
        if record:
            self.samples.append(out)


def bench_all(mode: str, n: int, Ns: list[int], measure: int, inputs, rounds: int = 10) -> dict[int, np.ndarray]:
    """All N_max at once, interleaved in rounds, so that a change of the machine's load
    falls on every N alike."""
    cases = {N: Case(mode, n, N, inputs) for N in Ns}
    for N, c in cases.items():
        c.run(N + 2000, record=False)  # through the initialisation phase
    gc.collect()
    gc.disable()
    try:
        for _ in range(rounds):
            for c in cases.values():
                c.run(measure // rounds, record=True)
    finally:
        gc.enable()
    for c in cases.values():
        assert c.f.out.state == "fused", c.f.out.state
    return {N: np.concatenate(c.samples) for N, c in cases.items()}


def baseline_loop(n: int, measure: int, inputs) -> np.ndarray:
    poses, stamps = inputs
    st, ps = [0] * n, [None] * n
    out = np.empty(measure, np.int64)
    now = time.perf_counter_ns
    for k in range(measure):
        a = now()
        for i in range(n):
            st[i] = stamps[i][k]
            ps[i] = poses[i][k]
        out[k] = now() - a
    return out


def baseline_fk(measure: int) -> np.ndarray:
    chain = hiab033_nominal_chain()
    q = np.array([0.0, 0.3, -0.8, 0.0, 0.5, 0.0])
    out = np.empty(measure, np.int64)
    now = time.perf_counter_ns
    for k in range(measure):
        a = now()
        chain.forward(q)
        out[k] = now() - a
    return out


def pct(a: np.ndarray) -> tuple[float, float, float]:
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9]) / 1e3
    return p50, p99, p999


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=20000, help="measured ticks per case (after the start-up)")
    ap.add_argument("--modes", default="so3,paper")
    ap.add_argument("--N", default="200,500,1000,2000,4000")
    args = ap.parse_args()
    Ns = [int(x) for x in args.N.split(",")]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average {load:.2f}; {args.ticks} ticks measured per case, gc off"
    )
    fk = pct(baseline_fk(args.ticks))
    print(f"baseline: DHChain.forward, 6 joints          p50 {fk[0]:6.1f}  p99 {fk[1]:6.1f}  p99.9 {fk[2]:6.1f} µs")
    for n in (2, 4):
        inputs = make_inputs(n, 2 * max(Ns) + 2000 + args.ticks)
        lp = pct(baseline_loop(n, args.ticks, inputs))
        print(
            f"baseline: the input loop alone, n = {n}         p50 {lp[0]:6.1f}  p99 {lp[1]:6.1f}  p99.9 {lp[2]:6.1f} µs"
        )
        for mode in args.modes.split(","):
            res = bench_all(mode, n, Ns, args.ticks, inputs)
            ref = pct(res[Ns[0]])
            for N_max in Ns:
                c = pct(res[N_max])
                print(
                    f"fusion {mode:5s} n = {n}  N_max = {N_max:4d}        p50 {c[0]:6.1f}  p99 {c[1]:6.1f}  "
                    f"p99.9 {c[2]:6.1f} µs   vs N_max={Ns[0]}: p50 x{c[0] / ref[0]:.2f}, p99 x{c[1] / ref[1]:.2f}; "
                    f"p99 = {c[1] / fk[1]:.2f} x FK p99"
                )


if __name__ == "__main__":
    main()
