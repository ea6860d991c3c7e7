"""``hdlr-gateway`` command line: one module per command, each with ``register(subparsers)``.

The daemon itself is ``run``; everything else is an offline tool or a client.  Commands
import their heavy dependencies inside the handler, so ``--help`` and ``check-config`` stay
fast and a command never pays for another's imports.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from gateway.config import ConfigError

# In the order ``--help`` lists them.
COMMAND_MODULES = (
    "gateway.cli.run",
    "gateway.cli.sim",
    "gateway.cli.check_config",
    "gateway.cli.bench",
    "gateway.cli.natnet",
    "gateway.cli.fuse",
    "gateway.cli.calibrate",
    "gateway.cli.vo",
    "gateway.cli.replay",
    "gateway.cli.export",
    "gateway.cli.report",
    "gateway.cli.foxglove",
    "gateway.cli.ui",
    "gateway.cli.monitor",
    "gateway.cli.router",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hdlr-gateway",
        description="Real-time gateway for heavy-duty long-reach hydraulic manipulators (see README.md).",
    )
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        return 2
