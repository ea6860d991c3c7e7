"""``hdlr-gateway ui``: the cabin UI, a web server that is a Zenoh client of the site."""

from __future__ import annotations

import argparse
import logging
import sys


def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"--listen {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        action="append",
        metavar="LOCATOR",
        help="Zenoh router or gateway to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; default: the file's, "
        "else tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh's own JSON5 config (credentials under transport/auth/usrpwd, TLS, ...); multicast scouting "
        "stays off",
    )


def zenoh_client_config(args: argparse.Namespace):
    from gateway.ui.site import client_config

    connect = args.connect
    if not connect and not args.zenoh_config:
        connect = ["tcp/127.0.0.1:7447"]
    return client_config(args.zenoh_config, connect=connect)


def cmd_ui(args: argparse.Namespace) -> int:
    from gateway.ui.server import run_server
    from gateway.ui.site import Site

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    logging.getLogger("aiohttp.access").setLevel(logging.WARNING)
    host, port = args.listen
    site = Site(zenoh_client_config(args)).open()
    print(f"hdlr-gateway ui: http://{host}:{port}/ (zenoh connect {args.connect or '-'})", file=sys.stderr, flush=True)
    try:
        run_server(site, host, port)
    finally:
        site.close()
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("ui", help="the cabin UI: a web page of every gateway on the site, live over a WebSocket")
    p.add_argument(
        "--listen", type=parse_listen, default=("127.0.0.1", 8080), metavar="HOST:PORT", help="default 127.0.0.1:8080"
    )
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_ui)
    return p
