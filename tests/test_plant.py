"""The simulated plant: true kinematics, bending, hydraulic joints, backlash, script, config."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import yaml

from sim_drivers.plant import (
    BendingParams,
    HydraulicJointParams,
    Plant,
    ScriptedMotion,
    default_hiab033_params,
    plant_params_from_dict,
    plant_params_to_dict,
)

N = 6
LIFT, TILT = 1, 2


def _plant(actuators=None, q_initial=None, bending=None, script=None, seed=0, **kw) -> Plant:
    over = dict(kw)
    if actuators is not None:
        over["actuators"] = actuators
    if q_initial is not None:
        over["q_initial"] = np.asarray(q_initial, dtype=float)
    if bending is not None:
        over["bending"] = bending
    if script is not None:
        over["script"] = script
    return Plant(default_hiab033_params(**over), seed=seed)


def _same_actuators(**kw) -> list[HydraulicJointParams]:
    base = dict(max_speed=0.3, deadband=0.05, time_constant_s=0.15, backlash=0.0)
    base.update(kw)
    return [HydraulicJointParams(**base) for _ in range(N)]


def _command(joint: int, value: float) -> np.ndarray:
    u = np.zeros(N)
    u[joint] = value
    return u


def _run(plant: Plant, u, seconds: float, dt: float = 0.001, enabled: bool = True) -> None:
    for _ in range(int(round(seconds / dt))):
        plant.step(dt, u, enabled)


# ------------------------------------------------------------------ true kinematics
def test_true_chain_differs_from_nominal_by_the_configured_dh_errors():
    params = default_hiab033_params()
    plant = Plant(params)
    for j_true, j_nom, err in zip(plant.true_chain.joints, params.nominal.joints, params.dh_errors, strict=True):
        for k in ("alpha", "a", "theta", "d"):
            assert getattr(j_true, k) - getattr(j_nom, k) == pytest.approx(err[k], abs=1e-12)
        assert (j_true.lower, j_true.upper, j_true.offset) == (j_nom.lower, j_nom.upper, j_nom.offset)
    # the defaults are "a few mm, tenths of a degree"
    errs = np.array([[e[k] for k in ("alpha", "a", "theta", "d")] for e in params.dh_errors])
    assert 0.0005 < np.abs(errs[:, [0, 2]]).max() < math.radians(0.5)
    assert 0.0005 < np.abs(errs[:, [1, 3]]).max() < 0.01


def test_tcp_error_of_the_nominal_model_at_home_is_mm_to_cm():
    plant = _plant(bending=BendingParams(0.0, 0.0, 400.0, 100.0))
    dp = np.linalg.norm(plant.T_base_tcp()[:3, 3] - plant.nominal_T_base_tcp()[:3, 3])
    assert 0.003 < dp < 0.05
    # and no errors at all -> identical
    exact = _plant(dh_errors=[{}] * N, bending=BendingParams(0.0, 0.0, 400.0, 100.0))
    np.testing.assert_allclose(exact.T_base_tcp(), exact.nominal_T_base_tcp(), atol=1e-12)


# -------------------------------------------------------------------------- bending
def _droop_at(plant: Plant, q: np.ndarray) -> np.ndarray:
    """TCP displacement due to bending at joint values q (placed there, no dynamics)."""
    plant.reset(q)
    return plant.T_base_tcp()[:3, 3] - plant.rigid_T_base_tcp()[:3, 3]


def _lift_lever(plant: Plant) -> float:
    """Horizontal lever of the (rigid) tip about the lift axis."""
    F = plant.true_chain.frames(plant.q_link)
    r = plant.rigid_T_base_tcp()[:3, 3] - F[LIFT, :3, 3]
    return abs(np.cross(F[LIFT, :3, 2], r)[2])


def test_bending_droop_points_down_and_grows_with_horizontal_reach():
    plant = _plant()
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0])
    levers, drops = [], []
    for lift in np.linspace(1.25, 0.0, 8):  # lowering the boom towards horizontal increases reach
        q[LIFT] = lift
        droop = _droop_at(plant, q)
        levers.append(_lift_lever(plant))
        drops.append(-droop[2])
        assert droop[2] < 0.0
    # with the boom horizontal the droop is (almost) purely vertical; on a steep boom the
    # same rotation also pulls the tip inwards, as a real boom does
    assert np.linalg.norm(droop[:2]) < 0.2 * abs(droop[2])
    assert np.all(np.diff(levers) > 0)
    assert np.all(np.diff(drops) > 0)
    assert 0.02 < drops[-1] < 0.05  # a few cm at (near) full reach


def test_bending_droop_is_submillimetre_near_the_mast():
    plant = _plant()
    # boom at its steepest, outer boom swept: find the tip closest to the lift axis horizontally
    best = None
    for tilt in np.linspace(-2.4, 0.6, 61):
        q = np.array([0.0, 1.3, tilt, 0.0, 0.5, 0.0])
        droop = _droop_at(plant, q)
        lever = _lift_lever(plant)
        if best is None or lever < best[0]:
            best = (lever, -droop[2])
    assert best[0] < 0.4
    assert 0.0 < best[1] < 0.001


def test_zero_compliance_gives_no_bending():
    plant = _plant(bending=BendingParams(0.0, 0.0, 400.0, 100.0))
    droop = _droop_at(plant, np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0]))
    assert np.abs(droop).max() < 1e-12
    np.testing.assert_array_equal(plant.bending_deflection(), [0.0, 0.0])


def test_payload_increases_droop():
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0])
    light = _droop_at(_plant(bending=BendingParams(1e-6, 1e-6, 400.0, 0.0)), q)
    heavy = _droop_at(_plant(bending=BendingParams(1e-6, 1e-6, 400.0, 300.0)), q)
    assert heavy[2] < light[2] < 0.0
    assert heavy[2] / light[2] == pytest.approx((200 + 300) / 200, rel=0.02)  # linear in W


def test_camera_rigid_body_and_tool_ride_on_the_true_tcp():
    p = default_hiab033_params()
    plant = Plant(p)
    _run(plant, None, 0.5, dt=0.005, enabled=False)
    T = plant.T_base_tcp()
    np.testing.assert_allclose(plant.T_base_cam(), T @ p.T_tcp_cam, atol=1e-12)
    np.testing.assert_allclose(plant.T_base_rb(), T @ p.T_tcp_rb, atol=1e-12)
    np.testing.assert_allclose(plant.T_base_tool(), T @ p.T_tcp_tool, atol=1e-12)
    # camera optical axis along the last link (TCP z), rigid body 0.1 m off the tip
    assert T[:3, 2] @ plant.T_base_cam()[:3, 2] > math.cos(math.radians(2))
    assert np.linalg.norm(plant.T_base_rb()[:3, 3] - T[:3, 3]) == pytest.approx(0.1)


# ------------------------------------------------------------------ hydraulic joint
def test_command_inside_deadband_does_not_move_the_joint_and_just_above_it_does():
    plant = _plant(actuators=_same_actuators(deadband=0.05))
    q0 = plant.q_link.copy()
    _run(plant, _command(LIFT, 0.049), 1.0)
    np.testing.assert_array_equal(plant.q_link, q0)
    _run(plant, _command(LIFT, -0.049), 1.0)
    np.testing.assert_array_equal(plant.q_link, q0)
    _run(plant, _command(LIFT, 0.10), 1.0)
    assert plant.q_link[LIFT] > q0[LIFT] + 0.005


def test_command_beyond_full_scale_saturates():
    a, b, half = (_plant(actuators=_same_actuators()) for _ in range(3))
    _run(a, _command(TILT, 1.0), 1.0)
    _run(b, _command(TILT, 2.0), 1.0)
    _run(half, _command(TILT, 0.5), 1.0)
    np.testing.assert_array_equal(a.q_link, b.q_link)
    assert a.qd[TILT] == pytest.approx(0.3, rel=0.01)  # full valve -> max_speed
    assert half.q_link[TILT] - half.params.q_initial[TILT] < 0.6 * (a.q_link[TILT] - a.params.q_initial[TILT])


def test_joint_speed_follows_a_first_order_lag():
    tau, vmax = 0.2, 0.3
    plant = _plant(actuators=_same_actuators(time_constant_s=tau, max_speed=vmax))
    _run(plant, _command(LIFT, -1.0), 0.1 * tau)
    assert abs(plant.qd[LIFT]) < 0.15 * vmax  # no step in speed
    _run(plant, _command(LIFT, -1.0), 0.9 * tau)
    assert plant.qd[LIFT] == pytest.approx(-vmax * (1 - math.exp(-1)), rel=0.01)  # 63 % after tau
    _run(plant, _command(LIFT, -1.0), 4 * tau)
    assert plant.qd[LIFT] == pytest.approx(-vmax * (1 - math.exp(-5)), rel=0.01)
    assert abs(plant.qd[LIFT]) <= vmax


def test_joint_stops_at_its_limit_and_leaves_it_when_reversed():
    plant = _plant(actuators=_same_actuators(max_speed=0.5))
    upper = plant.upper[LIFT]
    _run(plant, _command(LIFT, 1.0), 5.0)
    assert plant.q_link[LIFT] == upper
    assert plant.q_actuator[LIFT] == upper
    assert plant.qd[LIFT] == 0.0
    _run(plant, _command(LIFT, -1.0), 0.5)
    assert plant.q_link[LIFT] < upper - 0.05
    assert plant.lower[LIFT] <= plant.q_link[LIFT]


def test_nan_command_does_not_move_the_joint_and_is_counted():
    plant = _plant(actuators=_same_actuators())
    q0 = plant.q_link.copy()
    u = _command(TILT, 0.8)
    u[LIFT] = np.nan
    _run(plant, u, 0.5)  # 500 steps
    assert plant.q_link[LIFT] == q0[LIFT]
    assert plant.q_link[TILT] > q0[TILT] + 0.05  # the other joints still obey
    assert plant.nan_commands == 500


# ------------------------------------------------------------------------- backlash
def test_link_follows_the_actuator_only_after_the_backlash_dead_zone_on_reversal():
    play = 0.02
    plant = _plant(actuators=_same_actuators(backlash=play, deadband=0.0))
    _run(plant, _command(TILT, 0.5), 1.0)
    assert plant.q_actuator[TILT] - plant.q_link[TILT] == pytest.approx(play / 2)  # link lags by half play
    # reverse: the actuator decelerates, turns, and must cross the whole play before the link
    # leaves its furthest position
    peak_act, peak_link, travel_when_link_moved = plant.q_actuator[TILT], plant.q_link[TILT], None
    for _ in range(2000):
        plant.step(0.001, _command(TILT, -0.5), True)
        peak_act = max(peak_act, plant.q_actuator[TILT])
        if plant.q_link[TILT] >= peak_link:
            peak_link = plant.q_link[TILT]
        elif travel_when_link_moved is None:
            travel_when_link_moved = peak_act - plant.q_actuator[TILT]
    assert travel_when_link_moved == pytest.approx(play, abs=0.0005)
    assert plant.q_link[TILT] - plant.q_actuator[TILT] == pytest.approx(play / 2)


def test_link_position_follows_the_actuator_directly_without_backlash():
    plant = _plant(actuators=_same_actuators(backlash=0.0))
    _run(plant, _command(TILT, 0.5), 0.5)
    _run(plant, _command(TILT, -0.5), 0.5)
    np.testing.assert_array_equal(plant.q_link, plant.q_actuator)


# ------------------------------------------------------------------ scripted motion
def test_scripted_motion_is_followed_within_limits_and_speed_bounds_when_not_enabled():
    params = default_hiab033_params()
    plant = Plant(params)
    dt = 0.005
    vmax = np.array([a.max_speed for a in params.actuators])
    half_play = np.array([a.backlash for a in params.actuators]) / 2
    worst = np.zeros(N)
    for _ in range(int(20.0 / dt)):
        plant.step(dt, np.ones(N), False)  # a command is ignored when not enabled
        assert np.all(np.abs(plant.qd) <= vmax + 1e-12)
        assert np.all((plant.lower <= plant.q_link) & (plant.q_link <= plant.upper))
        if plant.t_s > 3.0:
            worst = np.maximum(worst, np.abs(plant.q_link - params.script.position(plant.t_s)))
    assert np.all(worst < 0.002 + half_play)
    assert np.ptp([params.script.position(t)[0] for t in np.linspace(0, 20, 50)]) > 0.5  # it did move


def test_scripted_motion_approaches_a_far_target_at_bounded_speed_and_respects_limits():
    p = default_hiab033_params()
    centre = p.q_initial.copy()
    centre[LIFT] = p.nominal.joints[LIFT].upper + 0.5  # script beyond the end stop
    script = ScriptedMotion(centre, np.zeros(N), np.full(N, 10.0))
    plant = Plant(dataclasses.replace(p, script=script))
    dt = 0.002
    vmax = p.actuators[LIFT].max_speed
    prev = plant.q_link[LIFT]
    for _ in range(int(8.0 / dt)):
        plant.step(dt, None, False)
        assert plant.q_link[LIFT] - prev <= vmax * dt + 1e-12
        prev = plant.q_link[LIFT]
    assert plant.q_link[LIFT] == plant.upper[LIFT]


def test_scripted_motion_is_a_smooth_function_of_time():
    s = ScriptedMotion([0.0, 1.0], [[0.2, 0.05], [0.1, 0.0]], [[10.0, 3.0], [5.0, 1.0]], [[0.0, 1.0], [0.5, 0.0]])
    t, h = 2.3, 1e-6
    np.testing.assert_allclose(s.velocity(t), (s.position(t + h) - s.position(t - h)) / (2 * h), rtol=1e-6)
    np.testing.assert_allclose(s.acceleration(t), (s.velocity(t + h) - s.velocity(t - h)) / (2 * h), rtol=1e-5)
    assert np.all(np.abs(s.velocity(t)) <= s.peak_speed())
    with pytest.raises(ValueError, match="period_s"):
        ScriptedMotion([0.0], [0.1], [0.0])


def test_parameter_dataclasses_reject_bad_values_naming_the_field():
    with pytest.raises(ValueError, match=r"HydraulicJointParams\.time_constant_s"):
        HydraulicJointParams(max_speed=0.3, time_constant_s=0.0)
    with pytest.raises(ValueError, match=r"HydraulicJointParams\.deadband"):
        HydraulicJointParams(max_speed=0.3, deadband=1.0)
    with pytest.raises(ValueError, match=r"BendingParams\.compliance_tilt"):
        BendingParams(1e-6, -1e-6, 400.0, 100.0)


# ---------------------------------------------------------------------- determinism
def _trajectory(seed: int) -> np.ndarray:
    plant = _plant(actuators=_same_actuators(speed_noise=0.05, backlash=0.01), seed=seed)
    out = []
    for k in range(600):
        enabled = k >= 300
        u = np.sin(np.arange(N) + 0.01 * k) if enabled else None
        plant.step(0.002, u, enabled)
        out.append(np.concatenate([plant.q_link, plant.qd, plant.T_base_tcp().ravel()]))
    return np.array(out)


def test_same_seed_and_inputs_give_the_identical_trajectory():
    a, b = _trajectory(7), _trajectory(7)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, _trajectory(8))  # the seed is actually used (speed ripple)


# --------------------------------------------------------------------------- config
def test_plant_params_dict_round_trip():
    params = default_hiab033_params()
    d = plant_params_to_dict(params)
    back = plant_params_from_dict(yaml.safe_load(yaml.safe_dump(d)), params.nominal)  # as from a YAML file
    d2 = plant_params_to_dict(back)
    for k in d:
        assert _flatten(d2[k]) == pytest.approx(_flatten(d[k]), abs=1e-12), k
    a, b = Plant(params), Plant(back)
    for plant in (a, b):
        _run(plant, None, 0.2, dt=0.005, enabled=False)
    np.testing.assert_allclose(a.T_base_cam(), b.T_base_cam(), atol=1e-12)
    # a partial dict keeps the defaults for the rest
    partial = plant_params_from_dict({"bending": {"payload_kg": 250.0}}, params.nominal)
    assert partial.bending.payload_kg == 250.0
    assert partial.bending.compliance_lift == params.bending.compliance_lift
    assert list(partial.dh_errors) == list(params.dh_errors)


def _flatten(v):
    if isinstance(v, dict):
        return [x for k in sorted(v) for x in _flatten(v[k])]
    if isinstance(v, (list, tuple)):
        return [x for e in v for x in _flatten(e)]
    return [float(v)]


@pytest.mark.parametrize(
    "patch, message",
    [
        ({"bending": {"compliance_lfit": 1e-7}}, r"bending: unknown key 'compliance_lfit'"),
        (
            {"actuators": [{"max_speed": 0.3}] * 2 + [{"max_speed": -1.0}] + [{"max_speed": 0.3}] * 3},
            r"actuators\[2\]\.max_speed: expected a number > 0",
        ),
        ({"actuators": {"max_speed": 0.3, "deadband": 1.5}}, r"actuators\.deadband"),
        ({"dh_errors": {"tilt": {"theta": "0.1"}}}, r"dh_errors\[2\]\.theta: expected a finite number"),
        ({"q_initial": [0.0, 5.0, 0.0, 0.0, 0.0, 0.0]}, r"q_initial\[1\]: 5.0 outside joint 'lift'"),
        ({"T_tcp_cam": {"position": [0, 0], "quaternion": [1, 0, 0, 0]}}, r"T_tcp_cam\.position: expected 3"),
        (
            {"script": {"centre": [0] * 6, "amplitude": [0.1] * 6, "period_s": [1, 1, 1, 0, 1, 1]}},
            r"script\.period_s\[3\]: expected a number > 0",
        ),
        ({"sript": {}}, r"^unknown key 'sript'"),
    ],
)
def test_plant_params_from_dict_names_the_bad_key(patch, message):
    nominal = default_hiab033_params().nominal
    with pytest.raises(ValueError, match=message):
        plant_params_from_dict(patch, nominal)
