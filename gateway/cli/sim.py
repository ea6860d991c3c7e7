"""``hdlr-gateway sim``: the simulated devices for a gateway started separately, and the
offline simulations under it (``sim scenario ...``, ``sim calibration-data``,
``sim stereo-sequence``)."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from gateway.cli.common import load

# Each module's ``register(scenario_subparsers)`` adds one ``sim scenario <name>``.
SCENARIO_MODULES = (
    "gateway.scenarios.fusion_cases",
    "gateway.scenarios.fusion_rates",
    "gateway.scenarios.positioning",
    "gateway.scenarios.faults",
)


def cmd_sim(args: argparse.Namespace) -> int:
    from gateway.runtime.sim_process import Simulation, sim_zenoh_config

    cfg, path = load(args.config)
    if cfg.sim is None:
        print(f"{path}: has no sim: section; nothing to simulate", file=sys.stderr)
        return 2
    from gateway.runtime.lifeline import AlreadyRunning, InstanceLock

    try:
        # the same lock as an embedded simulation's: one simulator per segment name
        lock = InstanceLock(f"shm-{cfg.sim.shm_name}", f"simulator segment {cfg.sim.shm_name}").acquire(
            [cfg.sim.shm_name]
        )
    except AlreadyRunning as exc:
        print(f"hdlr-gateway sim: {exc}", file=sys.stderr)
        return 4
    simulation = Simulation(cfg)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: setattr(simulation, "stop_requested", True))
    try:
        simulation.open_zenoh(sim_zenoh_config(cfg))
        print(
            f"hdlr-gateway sim: plant at {cfg.sim.rate_hz} Hz, shared memory {cfg.sim.shm_name!r}, "
            f"truth on {cfg.key_root}/sim/truth/**",
            file=sys.stderr,
            flush=True,
        )
        simulation.run(args.duration)
    finally:
        simulation.close()
        lock.release()
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    s = sub.add_parser("sim", help="run only the simulated devices, for a gateway started separately")
    s.add_argument("--config", help="YAML config with a sim: section (default: bundled default.yaml)")
    s.add_argument("--duration", type=float, help="stop after this many seconds")
    s.set_defaults(func=cmd_sim)
    sim_commands = s.add_subparsers(dest="sim_command")  # offline simulations: scenarios, data sets
    scenario = sim_commands.add_parser("scenario", help="run a simulated scenario offline and write its results")
    scenarios = scenario.add_subparsers(dest="scenario", required=True)
    for name in SCENARIO_MODULES:
        importlib.import_module(name).register(scenarios)
    from gateway.cli.calibrate import register_calibration_data
    from sim_drivers.stereo_sequence import register_stereo_sequence

    register_calibration_data(sim_commands)
    register_stereo_sequence(sim_commands)
    return s
