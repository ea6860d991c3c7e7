"""``hdlr-gateway sim scenario positioning``: P-V's vision-aided positioning on N OOI placements.

Runs :class:`core.positioning.sequence.PositioningSequence` -- the same state object the
gateway's io process runs for ``cmd/positioning/goto`` -- in the fast in-process world of
:mod:`sim_drivers.positioning_world` (the true plant with DH errors, bending, deadband,
lag and backlash under the gateway's eq. 21 joint controller; a camera *model* with pixel
noise and OpenCV's planar PnP instead of the rendered camera).  Not the embedded
simulation: for that, see the integration test ``tests/test_positioning_integration.py``.

Each placement: a board of three 3 cm markers round its point, somewhere in the crane's
workspace, facing the tool with up to 8° of tilt; the tool starts 0.2-0.4 m back from the
goal and up to 0.15 m to the side, the board in view.  Methods:

* ``trajectory`` -- local calibration by trajectory matching on the asymmetric path, then
  look-then-move until within ``--tolerance`` (at most ``--max-iterations`` inputs);
* ``line`` -- the same with the line-equation calibration on a circular path;
* ``kinematic`` -- the conventional baseline: one look, the OOI put into ``base`` by the
  kinematic TCP and the camera extrinsics, IK there, no local calibration, no second look.

Writes ``positioning.md`` and ``positioning.csv`` (final tool-to-goal error by the
simulator's truth: 3-D, in the board's plane, along its normal; visual control inputs;
calibration residual and bound; time) and PNG figures of the tool's path in the board plane.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from core.control import Pt1Params
from core.ik import solve_ik
from core.positioning.sequence import PositioningSequence, SequenceInputs, SequenceParams
from core.se3 import make_transform
from gateway.scenarios import scenario_parser
from sim_drivers.plant import Plant, PlantParams, default_hiab033_params
from sim_drivers.positioning_world import Board, PositioningWorld

METHOD_CALIBRATION = {"trajectory": "trajectory", "line": "line", "kinematic": "none"}
DT_S = 0.004  # the world's controller tick: 250 Hz (the embedded plant steps at 500 Hz, the core at 1 kHz)
SEQUENCE_EVERY = 2  # the sequence runs every 8 ms (the io process's loop: 5 ms)
STANDOFF_M = 0.05
TOOL_TIP = np.array([0.0, 0.0, 0.25])  # sim.plant.T_tcp_tool
Q_LOW = np.array([-0.8, 0.15, -1.1, -0.5, 0.3, -0.6])
Q_HIGH = np.array([0.8, 0.6, -0.5, 0.5, 1.0, 0.6])

# the joint controller and trajectory limits of the scenario (README "Positioning")
CONTROLLER = Pt1Params(
    kp=6.0,
    time_constant_s=0.02,
    feedforward=(4.0, 5.0, 4.0, 2.0, 2.0, 2.0),
    deadband_compensation=(0.07, 0.06, 0.06, 0.09, 0.09, 0.09),
    tolerance=0.0005,
    max_command=0.8,
    rate_limit_per_s=10.0,
)
MAX_SPEED = np.array([0.15, 0.12, 0.15, 0.3, 0.3, 0.3])
MAX_ACCEL = np.array([0.3, 0.25, 0.3, 0.6, 0.6, 0.6])
# encoder steps: 16384 counts/rev (x4 gear on the slew); the lift's cylinder encoder ~2e-5 rad
ENCODER_RES = np.array(
    [2 * math.pi / 65536, 2e-5, 2 * math.pi / 16384, 2 * math.pi / 16384, 2 * math.pi / 16384, 2 * math.pi / 16384]
)


@dataclass
class CaseResult:
    case: int
    method: str
    phase: str
    reason: str
    error_3d_mm: float
    error_plane_mm: float
    error_normal_mm: float
    kinematic_error_mm: float
    inputs: int
    residual_mm: float
    bound_deg: float
    time_s: float
    looks_mm: list[float]


def make_placement(plant_params: PlantParams, rng: np.random.Generator, index: int) -> tuple[Board, np.ndarray]:
    """A board in the workspace facing the tool, and a start pose that sees it."""
    nominal = plant_params.nominal
    truth = Plant(plant_params)
    for _ in range(100):
        q_goal = rng.uniform(Q_LOW, Q_HIGH)
        truth.reset(q_goal)
        T_tool = truth.T_base_tool()
        axis = T_tool[:3, 2]
        if axis[2] > 0.3:  # tool pointing up: a board above the boom, not a realistic task
            continue
        tilt = Rotation.from_rotvec(rng.normal(0, 1, 3) * [1, 1, 0] / math.sqrt(2) * math.radians(rng.uniform(0, 8)))
        R_board = T_tool[:3, :3] @ np.diag([1.0, -1.0, -1.0]) @ tilt.as_matrix()  # z back at the tool
        R_board = R_board @ Rotation.from_rotvec([0, 0, rng.uniform(-math.pi, math.pi)]).as_matrix()
        p_board = T_tool[:3, 3] - STANDOFF_M * R_board[:, 2]
        T_board = make_transform(R_board, p_board)
        # the start: back along the tool axis and to the side, found on the nominal model
        T_nom = nominal.forward(q_goal)
        back = rng.uniform(0.25, 0.5)
        side = T_nom[:3, :3] @ np.array([*rng.uniform(-0.2, 0.2, 2), 0.0])
        p_start = T_nom[:3, :3] @ TOOL_TIP + T_nom[:3, 3] - back * T_nom[:3, 2] + side
        res = solve_ik(nominal, q_goal, p_start, point_tcp=TOOL_TIP, axis_goal=T_nom[:3, 2], position_tolerance_m=1e-6)
        # room for the calibration motion and the moves: 0.25 rad (m) from every limit
        lo = np.array([j.lower for j in nominal.joints]) + 0.25
        hi = np.array([j.upper for j in nominal.joints]) - 0.25
        if res.reachable and np.all(res.q > lo) and np.all(res.q < hi):
            return Board(f"ooi{index}", T_board), res.q
    raise RuntimeError("no placement found in 100 tries")  # the workspace box above always has some


def run_case(
    plant_params: PlantParams,
    board: Board,
    q_start: np.ndarray,
    method: str,
    *,
    seed: int,
    tolerance_m: float = 0.003,
    max_iterations: int = 4,
    pixel_noise: float = 0.15,
    T_tcp_cam_gateway: np.ndarray | None = None,
) -> tuple[CaseResult, PositioningWorld, PositioningSequence]:
    world = PositioningWorld(
        plant_params,
        q0=q_start,
        boards=[board],
        controller=CONTROLLER,
        max_speed=MAX_SPEED,
        max_accel=MAX_ACCEL,
        encoder_resolution=ENCODER_RES,
        pixel_noise=pixel_noise,
        seed=seed,
    )
    chain = plant_params.nominal
    # the gateway's extrinsics: the camera mount as a global calibration left it
    params = SequenceParams(
        chain=chain,
        T_tcp_cam=plant_params.T_tcp_cam if T_tcp_cam_gateway is None else T_tcp_cam_gateway,
        point_tcp=TOOL_TIP,
        tolerance_m=tolerance_m,
        max_iterations=1 if method == "kinematic" else max_iterations,
        calibration=METHOD_CALIBRATION[method],
        standoff_m=STANDOFF_M,
        calibration_amplitude_m=0.08,
    )
    seq = PositioningSequence(params, board.name)
    tick = 0
    world.hold()
    while (
        not seq.finished
        or world.controller == "joint_goto"
        and world.trajectory is not None
        and not world.trajectory.done(world.t_s)
    ):
        world.step(DT_S)
        tick += 1
        if tick % SEQUENCE_EVERY or seq.finished:
            if seq.finished and world.t_s > 400:
                break
            continue
        q = world.q_measured()
        T_ooi = world.T_cam_ooi.get(board.name)
        inp = SequenceInputs(
            t_ns=world.t_ns,
            q=q,
            T_base_tcp=chain.forward(q),
            controller=world.controller,
            target_valid=world.T_cam_tool is not None and T_ooi is not None,
            target_t_ns=world.frame_t_ns,
            T_cam_tool=world.T_cam_tool,
            T_cam_ooi=T_ooi,
        )
        cmd = seq.step(inp)
        if cmd.kind == "goto":
            assert cmd.q_target is not None
            world.goto(cmd.q_target)
        elif cmd.kind == "stop":
            world.stop()
        elif cmd.kind == "hold":
            pass  # the last trajectory's end is held
    # let the last move settle before judging by the truth
    for _ in range(int(1.0 / DT_S)):
        world.step(DT_S)
    goal = world.goal_truth(board.name, STANDOFF_M)
    tip = world.plant.T_base_tool()[:3, 3]
    err = tip - goal
    n = board.T_base_board[:3, 2]
    along = float(err @ n)
    q = world.q_measured()
    T_k = chain.forward(q)
    kin_tip = T_k[:3, :3] @ TOOL_TIP + T_k[:3, 3]
    cal = seq.calibration
    result = CaseResult(
        case=0,
        method=method,
        phase=seq.phase,
        reason=seq.reason,
        error_3d_mm=1000 * float(np.linalg.norm(err)),
        error_plane_mm=1000 * float(np.linalg.norm(err - along * n)),
        error_normal_mm=1000 * along,
        kinematic_error_mm=1000 * float(np.linalg.norm(kin_tip - tip)),
        inputs=seq.iteration,
        residual_mm=math.nan if cal is None else 1000 * cal.residual_m,
        bound_deg=math.nan if cal is None else cal.bound_deg,
        time_s=seq.to_message()["elapsed_s"],
        looks_mm=[1000 * x["error_m"] for x in seq.looks],
    )
    return result, world, seq


def _figure(out: Path, case: int, method: str, world: PositioningWorld, board: Board, seq: PositioningSequence) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T_board_base = np.linalg.inv(board.T_base_board)
    goal_b = T_board_base[:3, :3] @ world.goal_truth(board.name, STANDOFF_M) + T_board_base[:3, 3]
    path = np.array(world.path) @ T_board_base[:3, :3].T + T_board_base[:3, 3]
    rel = (path - goal_b) * 1000
    near = np.linalg.norm(rel, axis=1) < 150
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(rel[near, 0], rel[near, 1], lw=0.8, label="tool tip (truth)")
    ax.plot(0, 0, "k+", ms=14, label="goal")
    for k, look in enumerate(seq.looks):
        i = min(len(world.path) - 1, int(look["t_s"] * 20))
        ax.plot(rel[i, 0], rel[i, 1], "o", ms=5, label=f"look {k + 1}: {look['error_m'] * 1000:.1f} mm")
    ax.set_xlabel("board x [mm]")
    ax.set_ylabel("board y [mm]")
    ax.set_title(f"placement {case}, {method}")
    ax.axis("equal")
    ax.legend(fontsize=7)
    p = out / f"positioning_{method}_{case:02d}.png"
    fig.savefig(p, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return p


def gateway_extrinsics(T_tcp_cam: np.ndarray, error_deg: float, rng: np.random.Generator) -> np.ndarray:
    """The camera mount as the gateway knows it: the truth off by ``error_deg`` about a random
    axis and 5 mm -- what a global camera-to-kinematic calibration leaves (config/default.yaml's
    epsilon_calib is 3 cm; docs/methods.md §6)."""
    axis = rng.normal(size=3)
    dR = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.radians(error_deg)).as_matrix()
    dp = rng.normal(size=3)
    return make_transform(T_tcp_cam[:3, :3] @ dR, T_tcp_cam[:3, 3] + 0.005 * dp / np.linalg.norm(dp))


def run_scenario(
    out: Path, n: int, methods: list[str], seed: int, figures: bool = True, extrinsic_error_deg: float = 1.0
) -> list[CaseResult]:
    out.mkdir(parents=True, exist_ok=True)
    params = default_hiab033_params()
    rng = np.random.default_rng(seed)
    placements = [make_placement(params, rng, i) for i in range(n)]
    T_gw = gateway_extrinsics(params.T_tcp_cam, extrinsic_error_deg, rng)
    rows = []
    for method in methods:
        for i, (board, q0) in enumerate(placements):
            res, world, seq = run_case(params, board, q0, method, seed=seed * 1000 + i, T_tcp_cam_gateway=T_gw)
            res.case = i
            rows.append(res)
            if figures:
                _figure(out, i, method, world, board, seq)
    _write(out, rows)
    return rows


def _f(v: float, digits: int = 1) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def summary(rows: list[CaseResult]) -> list[dict[str, Any]]:
    out = []
    for method in dict.fromkeys(r.method for r in rows):
        e = np.array([r.error_3d_mm for r in rows if r.method == method])
        k = np.array([r.inputs for r in rows if r.method == method])
        done = sum(r.phase == "done" for r in rows if r.method == method)
        out.append(
            {
                "method": method,
                "n": len(e),
                "median_mm": float(np.median(e)),
                "max_mm": float(np.max(e)),
                "median_inputs": float(np.median(k)),
                "done": done,
            }
        )
    return out


def _write(out: Path, rows: list[CaseResult]) -> None:
    fields = [
        "case", "method", "phase", "error_3d_mm", "error_plane_mm", "error_normal_mm", "inputs",
        "residual_mm", "bound_deg", "time_s", "kinematic_error_mm", "looks_mm", "reason",
    ]  # fmt: skip
    with open(out / "positioning.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for r in rows:
            w.writerow([getattr(r, k) if k != "looks_mm" else " ".join(f"{x:.2f}" for x in r.looks_mm) for k in fields])
    lines = [
        "| method | placements | median 3-D error [mm] | max 3-D error [mm] | median visual control inputs | done |",
        "|---|---|---|---|---|---|",
    ]
    for s in summary(rows):
        cells = [s["method"], s["n"], f"{s['median_mm']:.2f}", f"{s['max_mm']:.2f}", f"{s['median_inputs']:g}"]
        lines.append("| " + " | ".join(str(c) for c in cells) + f" | {s['done']}/{s['n']} |")
    head = [
        "case", "method", "phase", "3-D [mm]", "in plane [mm]", "along normal [mm]", "inputs", "looks [mm]",
        "calib. residual [mm]", "bound [°]", "time [s]", "kinematic TCP error [mm]",
    ]  # fmt: skip
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r.case, r.method, r.phase, _f(r.error_3d_mm, 2), _f(r.error_plane_mm, 2), _f(r.error_normal_mm, 2),
            r.inputs, " → ".join(f"{x:.1f}" for x in r.looks_mm), _f(r.residual_mm, 2), _f(r.bound_deg, 2),
            f"{r.time_s:.1f}", f"{r.kinematic_error_mm:.1f}",
        ]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    (out / "positioning.md").write_text("\n".join(lines) + "\n")


def cmd_positioning(args: argparse.Namespace) -> int:
    if args.oois < 1:
        print("hdlr-gateway sim scenario positioning: --oois must be at least 1", file=sys.stderr)
        return 2
    methods = ["trajectory", "line", "kinematic"] if args.method == "all" else [args.method]
    if not args.no_figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print(
                "hdlr-gateway sim scenario positioning: the figures need matplotlib (or pass --no-figures)",
                file=sys.stderr,
            )
            return 2
    rows = run_scenario(
        Path(args.out),
        args.oois,
        methods,
        args.seed,
        figures=not args.no_figures,
        extrinsic_error_deg=args.extrinsic_error_deg,
    )
    print((Path(args.out) / "positioning.md").read_text())
    print(f"hdlr-gateway sim scenario positioning: {len(rows)} runs, results in {args.out}", file=sys.stderr)
    return 0


def register(scenarios: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = scenario_parser(
        scenarios, "positioning", "P-V: vision-aided positioning on N OOI placements (table and figures)", __doc__
    )
    p.add_argument("--oois", type=int, default=10, help="number of OOI placements (default 10)")
    p.add_argument("--method", choices=["trajectory", "line", "kinematic", "all"], default="trajectory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="directory for positioning.md / .csv and the figures")
    p.add_argument(
        "--extrinsic-error-deg",
        type=float,
        default=1.0,
        help="rotation error of the camera extrinsics the gateway is given (default 1°; the truth is the plant's)",
    )
    p.add_argument("--no-figures", action="store_true", help="the table only")
    p.set_defaults(func=cmd_positioning)
    return p
