"""Offline simulated scenarios (``hdlr-gateway sim scenario <name>``): each runs the
gateway's own code on simulated data and writes tables and figures."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def scenario_parser(
    scenarios: argparse._SubParsersAction | None, name: str, help_text: str, doc: str | None
) -> argparse.ArgumentParser:
    """A scenario's parser: ``sim scenario <name>`` under ``scenarios``, or, with None, the
    parser of its module run on its own (``python -m gateway.scenarios.<module>``).  Its
    description is the module's docstring as written."""
    formatter = argparse.RawDescriptionHelpFormatter
    if scenarios is None:
        return argparse.ArgumentParser(
            prog=f"hdlr-gateway sim scenario {name}", description=doc, formatter_class=formatter
        )
    return scenarios.add_parser(name, help=help_text, description=doc, formatter_class=formatter)


def run_standalone(
    name: str,
    doc: str | None,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    command: Callable[[argparse.Namespace], int],
    argv: list[str] | None,
) -> int:
    """The ``main`` of a scenario module run on its own: its arguments, then its command."""
    parser = scenario_parser(None, name, "", doc)
    add_arguments(parser)
    return command(parser.parse_args(argv))
