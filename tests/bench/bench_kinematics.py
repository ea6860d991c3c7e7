"""Benchmark: single-pose DHChain.forward() of the 6-joint HIAB-like chain (docs/methods.md §1)
against a baseline measured in the same run — the bare numpy product of six precomputed
4x4 matrices (what forward() would cost if the DH matrices were free). Also prints the
single-pose se3 hot-path helpers and the per-pose cost of a batched forward().

Prints figures, asserts nothing.  Run:  .venv/bin/python tests/bench/bench_kinematics.py
"""

from __future__ import annotations

import math
import platform
import timeit

import numpy as np

from core import se3
from core.kinematics import DHChain, DHJoint

PI = math.pi


def hiab_chain() -> DHChain:
    return DHChain(
        [
            DHJoint("rotation", alpha=PI / 2, a=0.2, d=1.0),
            DHJoint("lift", a=2.5),
            DHJoint("tilt", alpha=PI / 2, a=0.3, d=2.0, offset=PI / 2),
            DHJoint("wrist1", alpha=PI / 2, d=0.2),
            DHJoint("wrist2", alpha=-PI / 2),
            DHJoint("wrist3", d=0.15),
        ]
    )


def us_per_call(fn, number: int, repeat: int = 7) -> float:
    """Best of ``repeat`` runs of ``number`` calls, in µs per call."""
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def main() -> None:
    chain = hiab_chain()
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.0, 1.0, 6)
    mats = list(chain.frames(q)[1:])  # any six 4x4 float arrays
    A0, A1, A2, A3, A4, A5 = [m.copy() for m in mats]

    def baseline():
        return A0 @ A1 @ A2 @ A3 @ A4 @ A5

    n = 20000
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}; best of 7 x {n} calls")
    t_base = us_per_call(baseline, n)
    t_fwd = us_per_call(lambda: chain.forward(q), n)
    print(f"baseline: numpy product of six 4x4 matrices   {t_base:7.2f} us/call")
    print(f"DHChain.forward(q), 6 joints, q ndarray (6,)  {t_fwd:7.2f} us/call ({t_fwd / t_base:.2f} x baseline)")
    ql = q.tolist()
    print(f"DHChain.forward(q), q as a list               {us_per_call(lambda: chain.forward(ql), n):7.2f} us/call")
    print(
        f"DHChain.jacobian(q), single pose              {us_per_call(lambda: chain.jacobian(q), n // 4):7.2f} us/call"
    )
    print(f"DHChain.frames(q), single pose                {us_per_call(lambda: chain.frames(q), n // 4):7.2f} us/call")
    qb = rng.uniform(-1.0, 1.0, (1000, 6))
    t_batch = us_per_call(lambda: chain.forward(qb), 20, repeat=5)
    print(f"DHChain.forward(q (1000, 6)) batch            {t_batch / 1000:7.2f} us/pose")

    T = chain.forward(q)
    T2 = chain.forward(-q)
    p, qu = se3.pose_from_transform(T)
    print("se3 single-pose helpers:")
    for name, fn in [
        ("transform_inverse(T)", lambda: se3.transform_inverse(T)),
        ("transform_compose(T, T2)", lambda: se3.transform_compose(T, T2)),
        ("transform_from_pose(p, q)", lambda: se3.transform_from_pose(p, qu)),
        ("pose_from_transform(T)", lambda: se3.pose_from_transform(T)),
        ("baseline: T @ T2", lambda: T @ T2),
        ("baseline: np.linalg.inv(T)", lambda: np.linalg.inv(T)),
    ]:
        print(f"  {name:<30s} {us_per_call(fn, n):7.2f} us/call")


if __name__ == "__main__":
    main()
