"""core.positioning.sequence on a fake clock: transitions, the tolerance, every abort and failure path."""

import numpy as np
import pytest

from core.positioning.sequence import (
    ABORTED,
    CALIBRATING,
    DONE,
    FAILED,
    LOOKING,
    MOVING,
    SETTLING,
    PositioningSequence,
    SequenceInputs,
    SequenceParams,
)
from core.se3 import make_transform
from sim_drivers.plant import default_hiab033_params
from sim_drivers.stereo_scene import tool_marker_pose_in_cam

PLANT = default_hiab033_params()
CHAIN = PLANT.nominal
TOOL = np.array([0.0, 0.0, 0.25])
Q0 = np.array([0.1, 0.45, -0.8, 0.1, 0.6, 0.0])
STEP_NS = 10_000_000


class IdealWorld:
    """Joints that go where they are told in ``lag_steps`` ticks; an exact camera on the nominal chain;
    an OOI board ``offset`` (base) from the tool tip, facing it."""

    def __init__(self, offset=(0.05, -0.1, -0.2), lag_steps=5, standoff=0.05):
        self.q = Q0.copy()
        self.t_ns = 1_000_000_000
        self.lag = lag_steps
        self.target = None
        self.left = 0
        self.controller = "idle"
        self.halt = False
        self.target_visible = True
        T = CHAIN.forward(self.q)
        tip = T[:3, :3] @ TOOL + T[:3, 3]
        R_board = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        self.goal = tip + np.asarray(offset)
        self.T_base_board = make_transform(R_board, self.goal - standoff * R_board[:, 2])
        self.T_cam_tool = tool_marker_pose_in_cam(PLANT.T_tcp_cam, make_transform(np.eye(3), TOOL))

    def inputs(self):
        T = CHAIN.forward(self.q)
        T_cam_ooi = np.linalg.inv(T @ PLANT.T_tcp_cam) @ self.T_base_board
        return SequenceInputs(
            t_ns=self.t_ns,
            q=self.q.copy(),
            T_base_tcp=T,
            controller=self.controller,
            halt=self.halt,
            halt_reason="no visual source available" if self.halt else "",
            target_valid=self.target_visible,
            target_t_ns=self.t_ns,
            T_cam_tool=self.T_cam_tool,
            T_cam_ooi=T_cam_ooi,
        )

    def apply(self, cmd):
        if cmd.kind == "goto":
            self.target, self.left, self.controller = cmd.q_target.copy(), self.lag, "joint_goto"
        elif cmd.kind == "stop":
            self.controller, self.target = "idle", None
        elif cmd.kind == "hold":
            self.controller = "hold"

    def tick(self):
        self.t_ns += STEP_NS
        if self.target is not None and self.left > 0:
            self.left -= 1
            self.q = self.q + (self.target - self.q) / (self.left + 1)

    def tip(self):
        T = CHAIN.forward(self.q)
        return T[:3, :3] @ TOOL + T[:3, 3]


def params(**kw):
    base = dict(chain=CHAIN, T_tcp_cam=PLANT.T_tcp_cam, point_tcp=TOOL, look_frames=3, settle_s=0.1, still_s=0.05)
    base.update(kw)
    return SequenceParams(**base)


def run(seq, world, max_steps=20000, on_step=None):
    phases = [seq.phase]
    commands = []
    for k in range(max_steps):
        if on_step is not None:
            on_step(k, world, seq)
        cmd = seq.step(world.inputs())
        commands.append(cmd.kind)
        world.apply(cmd)
        if seq.phase != phases[-1]:
            phases.append(seq.phase)
        if seq.finished and cmd.kind != "none":
            break
        world.tick()
    return phases, commands


@pytest.mark.parametrize("method", ["trajectory", "line"])
def test_calibrate_look_move_settle_look_done(method):
    world = IdealWorld()
    seq = PositioningSequence(params(calibration=method), "board")
    phases, commands = run(seq, world)
    assert phases[:5] == [CALIBRATING, LOOKING, MOVING, SETTLING, LOOKING]
    assert phases[-1] == DONE and seq.reason == ""
    assert commands[-1] == "hold"  # done holds the tool where it is
    assert np.linalg.norm(world.tip() - world.goal) <= 0.003
    assert seq.iteration == 1  # exact camera and model: one visual control input
    msg = seq.to_message()
    assert msg["phase"] == "done" and msg["calibration"]["method"] == method
    assert msg["error_m"] <= 0.003 and len(msg["looks"]) == 2
    assert msg["calibration"]["correction_deg"] < 0.01


def test_none_uses_the_kinematic_rotation_and_reuse_takes_a_calibration():
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="none"), "board")
    phases, _ = run(seq, world)
    assert phases[0] == LOOKING and phases[-1] == DONE
    assert seq.calibration.method == "kinematic"
    seq2 = PositioningSequence(params(calibration="reuse"), "board", reuse=seq.calibration)
    assert seq2.phase == LOOKING
    with pytest.raises(ValueError, match="reuse"):
        PositioningSequence(params(calibration="reuse"), "board")


def test_max_iterations_reached_fails_with_the_error():
    # a camera whose error is scaled: each move does only half, so 1 input cannot reach 3 mm
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="none", max_iterations=1), "board")
    orig = world.inputs

    def biased():
        inp = orig()
        inp.T_cam_ooi = inp.T_cam_ooi.copy()
        inp.T_cam_ooi[:3, 3] = world.T_cam_tool[:3, 3] + 0.5 * (inp.T_cam_ooi[:3, 3] - world.T_cam_tool[:3, 3])
        return inp

    world.inputs = biased
    phases, commands = run(seq, world)
    assert phases[-1] == FAILED and "after 1 visual control inputs" in seq.reason
    assert commands[-1] == "stop"


@pytest.mark.parametrize(
    "event, phase, reason",
    [
        ("halt", ABORTED, "HALT: no visual source available"),
        ("operator", ABORTED, "operator abort"),
        ("controller", ABORTED, "controller changed to hold"),
        ("encoders", ABORTED, "joint encoders invalid"),
    ],
)
def test_abort_paths(event, phase, reason):
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="trajectory", target_timeout_s=0.5), "board")
    orig = world.inputs
    state = {"fired": None}

    def on_step(k, w, s):
        if k != 60:  # during the calibration motion, the core on joint_goto
            return
        state["fired"] = s.phase
        if event == "halt":
            w.halt = True
        elif event == "operator":
            s.abort()
        elif event == "controller":
            w.controller = "hold"  # someone sent cmd/mode hold
        elif event == "encoders":

            def no_joints():
                inp = orig()
                inp.q = inp.T_base_tcp = None
                return inp

            w.inputs = no_joints

    phases, commands = run(seq, world, on_step=on_step)
    assert state["fired"] == CALIBRATING
    assert seq.phase == phase and seq.reason.startswith(reason), seq.reason
    assert commands[-1] == "stop"  # valves zero
    # it stays stopped: nothing resumes, and stop is sent once
    world.halt = False
    world.target_visible = True
    assert seq.step(world.inputs()).kind == "none" and seq.phase == phase


def test_a_calibration_waypoint_without_a_view_of_the_ooi_is_skipped_and_the_rest_suffice():
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="trajectory", target_timeout_s=0.5), "board")

    def hide_at_waypoint_2(k, w, s):
        w.target_visible = not (s.phase == CALIBRATING and s._wp_index == 2)

    phases, _ = run(seq, world, on_step=hide_at_waypoint_2)
    assert seq.skipped_waypoints == [2]
    assert phases[-1] == DONE, seq.reason
    msg = seq.to_message()
    assert msg["calibration_skipped"] == [2] and msg["calibration_waypoints"] == 5
    assert msg["calibration"]["correction_deg"] < 0.01
    assert np.linalg.norm(world.tip() - world.goal) <= 0.003


def test_the_ooi_lost_for_good_during_calibration_fails_it_after_the_path():
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="trajectory", target_timeout_s=0.5), "board")

    def lose_after_waypoint_1(k, w, s):
        if s.phase == CALIBRATING and s._wp_index >= 2:
            w.target_visible = False

    phases, commands = run(seq, world, on_step=lose_after_waypoint_1)
    assert seq.skipped_waypoints == [2, 3, 4, 5]
    assert phases[-1] == FAILED and seq.reason.startswith("local calibration: "), seq.reason
    assert "(4 waypoints without a view of the OOI)" in seq.reason
    assert commands[-1] == "stop"


def test_the_ooi_never_seen_during_calibration_fails_it():
    world = IdealWorld()
    world.target_visible = False
    seq = PositioningSequence(params(calibration="trajectory", target_timeout_s=0.2), "board")
    phases, _ = run(seq, world)
    assert phases[-1] == FAILED and seq.skipped_waypoints == [0, 1, 2, 3, 4, 5]
    assert seq.reason == (
        "local calibration: the OOI was seen at none of the waypoints (6 waypoints without a view of the OOI)"
    )


def test_target_lost_is_timed_on_the_clock():
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="none", target_timeout_s=0.5), "board")
    world.target_visible = False
    for _ in range(49):  # 0.49 s
        world.apply(seq.step(world.inputs()))
        world.tick()
    assert seq.phase == LOOKING
    for _ in range(3):
        world.apply(seq.step(world.inputs()))
        world.tick()
    assert seq.phase == ABORTED and "target lost for 0.5" in seq.reason


def test_joint_limit_aborts():
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="none"), "board")
    world.q[4] = CHAIN.joints[4].upper  # wrist2 on its end stop
    cmd = seq.step(world.inputs())
    assert cmd.kind == "stop" and seq.phase == ABORTED and seq.reason.startswith("joint limit: wrist2")


def test_unreachable_goal_fails():
    world = IdealWorld(offset=(8.0, 0.0, 0.0))  # 8 m away: out of reach
    seq = PositioningSequence(params(calibration="none"), "board")
    phases, commands = run(seq, world)
    assert phases[-1] == FAILED and seq.reason.startswith("goal unreachable")
    assert commands[-1] == "stop"


def test_degenerate_calibration_fails():
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="trajectory", calibration_amplitude_m=0.001), "board")
    phases, _ = run(seq, world)
    assert phases[-1] == FAILED and "local calibration" in seq.reason and "too short" in seq.reason


def test_a_move_that_does_not_arrive_fails_and_the_core_must_take_the_target():
    world = IdealWorld(lag_steps=10**9)  # the joints never get there
    seq = PositioningSequence(params(calibration="none", move_timeout_s=2.0), "board")
    phases, _ = run(seq, world)
    assert phases[-1] == FAILED and "did not reach their target within 2 s" in seq.reason
    world = IdealWorld()
    seq = PositioningSequence(params(calibration="none"), "board")

    def refuse(k, w, s):
        if w.controller == "joint_goto":
            w.controller = "idle"  # the core never shows joint_goto

    phases, _ = run(seq, world, on_step=refuse)
    assert phases[-1] == FAILED and "did not take the joint target" in seq.reason


def test_overall_timeout_fails():
    world = IdealWorld(lag_steps=10**9)
    seq = PositioningSequence(params(calibration="none", timeout_s=1.0), "board")
    phases, _ = run(seq, world)
    assert phases[-1] == FAILED and seq.reason.startswith("timeout")


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"tolerance_m": 0.0}, "tolerance_m"),
        ({"tolerance_m": 0.6}, "tolerance_m"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"max_iterations": 21}, "max_iterations"),
        ({"calibration": "magic"}, "calibration"),
        ({"standoff_m": float("nan")}, "standoff_m"),
    ],
)
def test_parameters_are_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        params(**kw)
