"""``hdlr-gateway foxglove``: the live Foxglove bridge (gateway/recording/foxglove_bridge.py)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def cmd_foxglove(args: argparse.Namespace) -> int:
    try:
        import foxglove  # noqa: F401
    except ImportError:
        print("hdlr-gateway foxglove: needs foxglove-sdk: pip install 'hdlr-gateway[foxglove]'", file=sys.stderr)
        return 2
    from gateway.cli.common import load
    from gateway.recording.foxglove_bridge import FoxgloveBridge

    cfg, path = load(args.config)
    host, _, port = args.listen.rpartition(":")
    connect = args.connect or cfg.zenoh.listen or ["tcp/127.0.0.1:7447"]
    bridge = FoxgloveBridge(cfg, connect, host or "127.0.0.1", int(port))
    print(
        f"hdlr-gateway foxglove: ws://{host}:{bridge.port} (subprotocol foxglove.sdk.v1), "
        f"Zenoh {', '.join(connect)}, key root {cfg.key_root}",
        file=sys.stderr,
        flush=True,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        stop.wait(args.duration)
    finally:
        bridge.close()
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    r = sub.add_parser("foxglove", help="live Foxglove bridge: the gateway's streams over a Foxglove WebSocket")
    r.add_argument("--config", help="the gateway's config: key root and DH chain (default: the bundled default.yaml)")
    r.add_argument("--listen", default="127.0.0.1:8765", help="WebSocket HOST:PORT (default 127.0.0.1:8765)")
    r.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (default: the config's listen)")
    r.add_argument("--duration", type=float, help="stop after this many seconds")
    r.set_defaults(func=cmd_foxglove)
    return r
