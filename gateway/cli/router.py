"""``hdlr-gateway router``: a Zenoh router for a site (the Python binding in router mode).

Gateways, cabin UIs and monitors connect to it as clients; its Zenoh config file carries
the site's access control and user dictionary (see config/site/ and README "A site").
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def cmd_router(args: argparse.Namespace) -> int:
    import zenoh

    from gateway.ui.site import client_config

    listen = args.listen
    if not listen and not args.zenoh_config:
        listen = ["tcp/127.0.0.1:7447"]
    conf = client_config(args.zenoh_config, listen=listen, mode="router")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = zenoh.open(conf)
    endpoints = conf.get_json("listen/endpoints")
    acl = '"enabled":true' in conf.get_json("access_control").replace(" ", "")
    print(
        f"hdlr-gateway router: zid {session.info.zid()}, listening on {endpoints}, "
        f"access control {'on' if acl else 'off'}",
        file=sys.stderr,
        flush=True,
    )
    try:
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("router", help="run a Zenoh router for a site of several gateways")
    p.add_argument(
        "--listen",
        action="append",
        metavar="LOCATOR",
        help="where to listen, e.g. tcp/127.0.0.1:7447 (repeatable; default: the file's, else tcp/127.0.0.1:7447)",
    )
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh's own JSON5 config: access control, users, TLS")
    p.set_defaults(func=cmd_router)
    return p
