"""``hdlr-gateway`` command line."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path

from gateway.config import ConfigError, default_config_path, load_config


def _load(path: str | None):
    cfg_path = Path(path) if path else default_config_path()
    return load_config(cfg_path), str(cfg_path)


def cmd_run(args: argparse.Namespace) -> int:
    from gateway.supervisor import Gateway

    cfg, path = _load(args.config)
    logging.basicConfig(level=cfg.log_level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    gw = Gateway(cfg, path)
    print(f"hdlr-gateway: {path}: key root {cfg.key_root}, zenoh {cfg.zenoh.mode} "
          f"listen {cfg.zenoh.listen or '-'} connect {cfg.zenoh.connect or '-'}", file=sys.stderr, flush=True)
    gw.start()
    return gw.run(args.duration)  # events were logged as they happened


def cmd_sim(args: argparse.Namespace) -> int:
    from gateway.sim_process import Simulation, sim_zenoh_config

    cfg, path = _load(args.config)
    if cfg.sim is None:
        print(f"{path}: has no sim: section; nothing to simulate", file=sys.stderr)
        return 2
    simulation = Simulation(cfg)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: setattr(simulation, "stop_requested", True))
    try:
        simulation.open_zenoh(sim_zenoh_config(cfg))
        print(f"hdlr-gateway sim: plant at {cfg.sim.rate_hz} Hz, shared memory {cfg.sim.shm_name!r}, "
              f"truth on {cfg.key_root}/sim/truth/**", file=sys.stderr, flush=True)
        simulation.run(args.duration)
    finally:
        simulation.close()
    return 0


def cmd_check_config(args: argparse.Namespace) -> int:
    cfg, path = _load(args.path)
    drivers = ", ".join(f"{k}={v['type']}" for k, v in cfg.driver_blocks().items())
    print(f"{path}: OK ({len(cfg.kinematics.joints)} joints, key root {cfg.key_root}, drivers: {drivers})")
    return 0


def cmd_bench_loop(args: argparse.Namespace) -> int:
    from gateway.bench import bench_loop

    cfg, path = _load(args.config)
    if args.cpu is not None:
        cfg.loop.cpu_affinity = [args.cpu]
    result = bench_loop(cfg, path, args.seconds, warmup_s=args.warmup)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        from gateway.bench import format_loop_result

        print(format_loop_result(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hdlr-gateway", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the gateway (default config: the embedded simulation)")
    r.add_argument("--config", help="YAML config (default: the bundled default.yaml)")
    r.add_argument("--duration", type=float, help="stop after this many seconds")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("sim", help="run only the simulated devices, for a gateway started separately")
    s.add_argument("--config", help="YAML config with a sim: section (default: bundled default.yaml)")
    s.add_argument("--duration", type=float, help="stop after this many seconds")
    s.set_defaults(func=cmd_sim)
    from gateway import fusion_scenarios

    sim_commands = s.add_subparsers(dest="sim_command")  # offline simulations: scenario, data sets
    fusion_scenarios.register_scenario(sim_commands)
    from gateway import calibrate_cli

    calibrate_cli.register_calibration_data(sim_commands)
    from sim_drivers.stereo_sequence import register_stereo_sequence

    register_stereo_sequence(sim_commands)

    c = sub.add_parser("check-config", help="validate a config file and say what is wrong")
    c.add_argument("path", nargs="?", help="YAML config (default: the bundled default.yaml)")
    c.set_defaults(func=cmd_check_config)

    b = sub.add_parser("bench", help="benchmarks")
    bsub = b.add_subparsers(dest="bench", required=True)
    bl = bsub.add_parser("loop", help="the core loop as deployed, with io and the simulation running")
    bl.add_argument("--seconds", type=float, default=10.0)
    bl.add_argument("--warmup", type=float, default=3.0)
    bl.add_argument("--config")
    bl.add_argument("--json", action="store_true")
    bl.add_argument("--cpu", type=int, help="pin the core process to this CPU and keep the rest off it")
    bl.set_defaults(func=cmd_bench_loop)

    from gateway import fuse_cli, natnet_cli

    natnet_cli.register(sub)
    fuse_cli.register(sub)
    calibrate_cli.register(sub)
    from gateway import vo_cli

    vo_cli.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
