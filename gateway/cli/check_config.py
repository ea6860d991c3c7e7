"""``hdlr-gateway check-config``: validate a config file and say what is wrong."""

from __future__ import annotations

import argparse

from gateway.cli.common import load


def cmd_check_config(args: argparse.Namespace) -> int:
    cfg, path = load(args.path)
    drivers = ", ".join(f"{k}={v['type']}" for k, v in cfg.driver_blocks().items())
    print(f"{path}: OK ({len(cfg.kinematics.joints)} joints, key root {cfg.key_root}, drivers: {drivers})")
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    c = sub.add_parser("check-config", help="validate a config file and say what is wrong")
    c.add_argument("path", nargs="?", help="YAML config (default: the bundled default.yaml)")
    c.set_defaults(func=cmd_check_config)
    return c
