"""``hdlr-gateway run``: the gateway daemon (the supervisor and its processes)."""

from __future__ import annotations

import argparse
import logging
import sys

from gateway.cli.common import load


def cmd_run(args: argparse.Namespace) -> int:
    from gateway.runtime.supervisor import Gateway

    cfg, path = load(args.config)
    logging.basicConfig(level=cfg.log_level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    gw = Gateway(cfg, path)
    print(
        f"hdlr-gateway: {path}: key root {cfg.key_root}, zenoh {cfg.zenoh.mode} "
        f"listen {cfg.zenoh.listen or '-'} connect {cfg.zenoh.connect or '-'}",
        file=sys.stderr,
        flush=True,
    )
    from gateway.runtime.lifeline import AlreadyRunning
    from gateway.runtime.supervisor import EXIT_START_FAILED

    try:
        gw.start()
    except AlreadyRunning as exc:
        print(f"hdlr-gateway: {exc}", file=sys.stderr, flush=True)
        return EXIT_START_FAILED
    return gw.run(args.duration)  # events were logged as they happened


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    r = sub.add_parser("run", help="run the gateway (default config: the embedded simulation)")
    r.add_argument("--config", help="YAML config (default: the bundled default.yaml)")
    r.add_argument("--duration", type=float, help="stop after this many seconds")
    r.set_defaults(func=cmd_run)
    return r
