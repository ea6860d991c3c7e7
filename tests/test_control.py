"""core.control: synchronised trapezoidal joint trajectories and the eq. 21 (P + first-order lag) controller."""

import numpy as np
import pytest

from core.control import JointTrajectory, Pt1JointController, Pt1Params
from sim_drivers.plant import Plant, default_hiab033_params


def test_trajectory_respects_speed_and_acceleration_limits_and_ends_at_the_goal():
    q0, q1 = np.array([0.0, 0.3, -0.8]), np.array([0.5, 0.1, -0.2])
    vmax, amax = np.array([0.2, 0.1, 0.25]), np.array([0.4, 0.2, 0.5])
    tr = JointTrajectory(q0, q1, vmax, amax, t0_s=2.0)
    ts = np.linspace(1.5, 2.0 + tr.duration_s + 0.5, 4001)
    q = np.array([tr.sample(t)[0] for t in ts])
    qd = np.array([tr.sample(t)[1] for t in ts])
    assert np.all(np.abs(qd) <= vmax + 1e-9)
    acc = np.diff(qd, axis=0) / np.diff(ts)[:, None]
    assert np.all(np.abs(acc) <= amax * 1.01 + 1e-9)
    np.testing.assert_allclose(q[0], q0)
    np.testing.assert_allclose(q[-1], q1)
    assert tr.done(2.0 + tr.duration_s) and not tr.done(2.0 + 0.5 * tr.duration_s)
    # the slowest joint decides: joint 2 (lift, 0.2 rad at 0.1 rad/s) limits the time to > 2 s
    assert tr.duration_s >= 0.2 / 0.1


def test_short_move_is_triangular_and_zero_move_is_instant():
    tr = JointTrajectory([0.0], [0.01], 1.0, 1.0)
    assert tr.t_flat == 0.0 and tr.duration_s == pytest.approx(2 * np.sqrt(0.01))
    assert JointTrajectory([1.0, 2.0], [1.0, 2.0], 1.0, 1.0).duration_s == 0.0


def test_bad_limits_are_named():
    with pytest.raises(ValueError, match="max_speed"):
        JointTrajectory([0.0], [1.0], 0.0, 1.0)
    with pytest.raises(ValueError, match="max_accel"):
        JointTrajectory([0.0], [1.0], 1.0, float("nan"))


def test_pt1_controller_saturation_rate_limit_deadband_lag():
    c = Pt1JointController(
        Pt1Params(kp=2.0, time_constant_s=0.1, deadband_compensation=0.05, tolerance=0.002, rate_limit_per_s=5.0),
        2,
    )
    q, ref, zero = np.zeros(2), np.array([1.0, 0.001]), np.zeros(2)
    u = c.step(q, ref, zero, 0.001)
    # rate limit: at most 5/s * 1 ms on the first tick; joint 2 is inside the tolerance: closed
    assert u[0] == pytest.approx(0.005) and u[1] == 0.0
    for _ in range(2000):
        u = c.step(q, ref, zero, 0.001)
    assert u[0] == pytest.approx(0.6)  # saturated at max_command
    # the lag: a step of the error moves u_f by dt/(tau+dt) of the difference
    c2 = Pt1JointController(Pt1Params(kp=1.0, time_constant_s=0.1, deadband_compensation=0.0, rate_limit_per_s=1e6), 1)
    u = c2.step(np.zeros(1), np.array([0.1]), np.zeros(1), 0.01)
    assert u[0] == pytest.approx(0.1 * 0.01 / 0.11)
    # deadband compensation adds u_db with the sign of the command
    c3 = Pt1JointController(Pt1Params(kp=1.0, time_constant_s=0.0, deadband_compensation=0.05, rate_limit_per_s=1e6), 1)
    assert c3.step(np.zeros(1), np.array([-0.1]), np.zeros(1), 0.001)[0] == pytest.approx(-0.15)


def test_closed_loop_on_the_simulated_plant_follows_the_trajectory_to_the_goal():
    params = default_hiab033_params()
    plant = Plant(params)
    q0 = plant.q_link.copy()
    goal = q0 + np.array([0.1, -0.05, 0.08, 0.1, -0.1, 0.05])
    tr = JointTrajectory(q0, goal, [0.2, 0.15, 0.2, 0.4, 0.4, 0.4], [0.3, 0.2, 0.3, 0.6, 0.6, 0.6])
    # deadband compensation a little above the valves' true dead zone: the gateway does not know it exactly
    ctl = Pt1JointController(
        Pt1Params(
            kp=6.0,
            time_constant_s=0.02,
            feedforward=(4.0, 5.0, 4.0, 2.0, 2.0, 2.0),
            deadband_compensation=(0.07, 0.06, 0.06, 0.09, 0.09, 0.09),
            tolerance=0.0005,
        ),
        6,
    )
    dt, t, worst = 0.002, 0.0, 0.0
    while t < tr.duration_s + 3.0:
        ref, vref = tr.sample(t)
        u = ctl.step(plant.q_link, ref, vref, dt)
        plant.step(dt, u, True)
        t += dt
        if t < tr.duration_s:
            worst = max(worst, float(np.max(np.abs(ref - plant.q_link))))
    assert np.all(np.abs(plant.q_link - goal) <= 0.001)
    assert worst < 0.05  # tracks the reference during the move
