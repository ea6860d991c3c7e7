"""core.ik: round trips on random reachable poses, limits, prismatic joints, unreachable goals."""

import math

import numpy as np
import pytest

from core.ik import solve_ik
from core.kinematics import DHChain, DHJoint, JointType
from sim_drivers.plant import hiab033_nominal_chain

CHAIN = hiab033_nominal_chain()
TOOL = np.array([0.0, 0.0, 0.25])  # the tool tip in the TCP frame (sim.plant.T_tcp_tool)


def _random_q(rng, chain, margin=0.15):
    lo = np.array([j.lower for j in chain.joints]) + margin
    hi = np.array([j.upper for j in chain.joints]) - margin
    return rng.uniform(lo, hi)


@pytest.mark.parametrize("with_axis", [False, True])
def test_round_trip_on_random_reachable_poses(with_axis):
    rng = np.random.default_rng(12)
    lower = np.array([j.lower for j in CHAIN.joints])
    upper = np.array([j.upper for j in CHAIN.joints])
    for _ in range(40):
        q_true = _random_q(rng, CHAIN)
        T = CHAIN.forward(q_true)
        goal = T[:3, :3] @ TOOL + T[:3, 3]
        axis = T[:3, 2] if with_axis else None
        # start within 0.3 rad of the truth per joint (a move, not a global search)
        q_start = np.clip(q_true + rng.uniform(-0.3, 0.3, 6), lower, upper)
        res = solve_ik(CHAIN, q_start, goal, point_tcp=TOOL, axis_goal=axis)
        assert res.reachable, res.reason
        T2 = CHAIN.forward(res.q)
        p2 = T2[:3, :3] @ TOOL + T2[:3, 3]
        assert np.linalg.norm(p2 - goal) <= 1e-6
        assert np.all(res.q >= lower) and np.all(res.q <= upper)
        if with_axis:
            assert math.acos(min(1.0, float(T2[:3, 2] @ axis))) <= 1e-6


def test_limits_respected_when_the_free_solution_violates_one():
    # a planar 2R arm whose elbow is limited to [0, 2]: goals reachable only elbow-up
    chain = DHChain(
        [
            DHJoint("j1", a=1.0, lower=-math.pi, upper=math.pi),
            DHJoint("j2", a=1.0, lower=0.0, upper=2.0),
        ]
    )
    q_true = np.array([0.3, 1.2])
    goal = chain.forward(q_true)[:3, 3]
    # start on the other side, elbow at its lower limit: the mirrored (negative elbow) solution is forbidden
    res = solve_ik(chain, [1.5, 0.0], goal)
    assert res.reachable, res.reason
    assert 0.0 <= res.q[1] <= 2.0
    assert np.linalg.norm(chain.forward(res.q)[:3, 3] - goal) <= 1e-6


def test_prismatic_joint():
    chain = DHChain(
        [
            DHJoint("slew", alpha=math.pi / 2, d=0.5, lower=-3, upper=3),
            DHJoint("lift", a=0.0, lower=-1.0, upper=1.5),
            DHJoint(
                "extension", JointType.PRISMATIC, theta=math.pi / 2, alpha=math.pi / 2, d=1.0, lower=0.0, upper=2.0
            ),
        ]
    )
    rng = np.random.default_rng(3)
    for _ in range(20):
        q_true = rng.uniform([-2.5, -0.8, 0.2], [2.5, 1.3, 1.8])
        goal = chain.forward(q_true)[:3, 3]
        res = solve_ik(chain, q_true + rng.uniform(-0.2, 0.2, 3), goal)
        assert res.reachable, res.reason
        assert np.linalg.norm(chain.forward(res.q)[:3, 3] - goal) <= 1e-6
        assert 0.0 <= res.q[2] <= 2.0


def test_unreachable_goal_is_reported_not_answered():
    q0 = np.array([0.0, 0.3, -0.8, 0.0, 0.5, 0.0])
    res = solve_ik(CHAIN, q0, [20.0, 0.0, 1.0], point_tcp=TOOL)
    assert not res.reachable
    assert "unreachable" in res.reason and "mm from the goal" in res.reason
    assert res.position_error_m > 10.0
    lower = np.array([j.lower for j in CHAIN.joints])
    upper = np.array([j.upper for j in CHAIN.joints])
    assert np.all(res.q >= lower) and np.all(res.q <= upper)


def test_goal_only_reachable_outside_the_limits_is_unreachable():
    chain = DHChain([DHJoint("j1", a=1.0, lower=-0.5, upper=0.5), DHJoint("j2", a=1.0, lower=-0.5, upper=0.5)])
    goal = chain.forward([2.0, 0.0])[:3, 3]  # needs j1 = 2 rad
    res = solve_ik(chain, [0.0, 0.0], goal)
    assert not res.reachable and "unreachable" in res.reason


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"p_goal": [1.0, float("nan"), 0.0]}, "p_goal"),
        ({"p_goal": [1.0, 2.0]}, "p_goal"),
        ({"p_goal": [1.0, 2.0, 0.0], "axis_goal": [0.0, 0.0, 0.0]}, "axis_goal"),
        ({"p_goal": [1.0, 2.0, 0.0], "q_start": [0.0] * 5}, "q_start"),
        ({"p_goal": [1.0, 2.0, 0.0], "position_tolerance_m": -1.0}, "position_tolerance_m"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    args = {"q_start": np.zeros(6), **kwargs}
    with pytest.raises(ValueError, match=match):
        solve_ik(CHAIN, args.pop("q_start"), args.pop("p_goal"), **args)
