"""``hdlr-gateway monitor``: a terminal view of the site's gateways, for a machine computer
without a browser: the mode and HALT reasons, the TCP per source, the drivers, the loop.

Full screen, redrawn in place a few times a second until Ctrl-C; ``--once`` prints one
summary after listening for ``--wait`` seconds (``--json``: as a JSON document for scripts).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import signal
import sys
import threading
import time
from typing import Any

from gateway.cli.ui import add_zenoh_arguments, zenoh_client_config

TCP_SOURCES = {"kinematic": "tcp/kinematic", "slam": "tcp/slam", "marker": "tcp/marker", "fused": "tcp/fused"}


def summarise(view: dict[str, Any]) -> dict[str, Any]:
    """One gateway as the monitor reports it (the ``--json`` schema, README "monitor")."""
    latest = view["latest"]
    health = latest.get("health") or {}
    joints = latest.get("joints")
    tcp = {}
    for src, key in TCP_SOURCES.items():
        msg = latest.get(key)
        if msg is not None:
            tcp[src] = {"position": msg["position"], "valid": msg["valid"], "age_s": view["ages_s"].get(key)}
    truth = latest.get("sim/truth/tcp")
    if truth is not None:
        tcp["truth"] = {
            "position": truth["position"],
            "valid": truth["valid"],
            "age_s": view["ages_s"]["sim/truth/tcp"],
        }
    return {
        "root": view["root"],
        "machine": view["machine"],
        "boom": view["boom"],
        "alive": view["alive"],
        "mode": view["mode"],
        "halt_reasons": view["halt_reasons"],
        "controller": health.get("controller"),
        "selected_source": health.get("selected_source"),
        "joints": dict(zip(joints["names"], joints["positions"])) if joints else None,
        "tcp": tcp,
        "drivers": {
            name: {"state": d["state"], "detail": d["detail"], "errors": d["errors"]}
            for name, d in (health.get("drivers") or {}).items()
        },
        "processes": health.get("processes"),
        "loop": health.get("loop"),
        "last_message_age_s": view["last_message_age_s"],
    }


def collect(site, pattern: str) -> list[dict[str, Any]]:
    out = []
    for root in site.roots():
        if not fnmatch.fnmatchcase(root, pattern):
            continue
        view = site.view_snapshot(root)
        if view is not None:
            out.append(summarise(view))
    return out


def _fmt(x: float | None, nd: int = 3) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def render_text(gateways: list[dict[str, Any]], width: int = 100) -> str:
    lines = [f"hdlr-gateway monitor — {time.strftime('%H:%M:%S')} — {len(gateways)} gateway(s)", ""]
    if not gateways:
        lines.append("no gateway seen yet (no liveliness token under hdlr/*/*/alive)")
    for g in gateways:
        mode = g["mode"] or "no data" if g["alive"] else "GONE"
        head = f"{g['root']}  [{mode}]"
        if g["controller"]:
            head += f"  controller {g['controller']}"
        if g["selected_source"]:
            head += f"  selected {g['selected_source']}"
        lines.append(head)
        if g["halt_reasons"] and g["mode"] == "HALT":
            lines.append("  HALT: " + "; ".join(g["halt_reasons"]))
        for src, t in g["tcp"].items():
            p = ", ".join(_fmt(v) for v in t["position"])
            lines.append(f"  tcp {src:<9} [{p}] m{'' if t['valid'] else '  (unavailable)'}")
        if g["joints"]:
            lines.append("  joints " + "  ".join(f"{n} {_fmt(math.degrees(q), 1)}°" for n, q in g["joints"].items()))
        for name, d in g["drivers"].items():
            lines.append(f"  {name:<9} {d['state']:<8} errors {d['errors']:<4} {d['detail']}"[:width])
        loop = g["loop"]
        if loop:
            late = loop["lateness_us"]
            lines.append(
                f"  loop {loop['rate_hz']:.0f} Hz  lateness p50 {_fmt(late['p50'], 0)} p99 {_fmt(late['p99'], 0)} "
                f"max {_fmt(late['max'], 0)} µs  overruns {loop['overruns']}  "
                f"compute p99 {_fmt(loop['compute_us']['p99'], 0)} µs"
            )
        if g["processes"]:
            lines.append(
                "  processes "
                + "  ".join(
                    f"{n} {'up' if p['alive'] else 'DOWN'}" + (f" ({p['restarts']} restarts)" if p["restarts"] else "")
                    for n, p in g["processes"].items()
                )
            )
        lines.append("")
    return "\n".join(lines)


def cmd_monitor(args: argparse.Namespace) -> int:
    from gateway.ui.site import Site

    site = Site(zenoh_client_config(args)).open()
    try:
        if args.once:
            # listen long enough for every gateway's slow keys (health at 2 Hz) to arrive
            site.wait(lambda: _complete(site, args.machine), args.wait)
            gateways = collect(site, args.machine)
            if args.json:
                print(json.dumps({"gateways": gateways}, indent=1, allow_nan=False, default=str))
            else:
                print(render_text(gateways))
            return 0 if gateways else 1
        return _live(site, args)
    finally:
        site.close()


def _complete(site, pattern: str) -> bool:
    """Every live gateway seen has sent its health and joints (and at least one is there)."""
    views = [site.view_snapshot(r) for r in site.roots() if fnmatch.fnmatchcase(r, pattern)]
    live = [v for v in views if v is not None and v["alive"]]
    return bool(live) and all({"health", "joints"} <= set(v["latest"]) for v in live)


def _live(site, args: argparse.Namespace) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    out = sys.stdout
    tty = out.isatty()
    if tty:
        out.write("\x1b[?1049h\x1b[?25l")  # the alternate screen, cursor hidden
    try:
        while not stop.is_set():
            text = render_text(collect(site, args.machine))
            # home, then each line cleared to its end, then the rest of the screen cleared
            out.write("\x1b[H" + "\n".join(line + "\x1b[K" for line in text.split("\n")) + "\x1b[J")
            out.flush()
            stop.wait(args.interval)
    except KeyboardInterrupt:
        pass
    finally:
        if tty:
            out.write("\x1b[?25h\x1b[?1049l")
            out.flush()
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("monitor", help="a live terminal summary of the site's gateways (--once --json for scripts)")
    add_zenoh_arguments(p)
    p.add_argument("--machine", default="hdlr/*", metavar="PATTERN", help="key roots to show (glob, default hdlr/*)")
    p.add_argument("--once", action="store_true", help="print one summary and exit (status 1: no gateway seen)")
    p.add_argument("--json", action="store_true", help="with --once: the summary as JSON")
    p.add_argument("--wait", type=float, default=3.0, help="with --once: listen this long at most [s] (default 3)")
    p.add_argument("--interval", type=float, default=0.25, help="redraw period [s] (default 0.25)")
    p.set_defaults(func=cmd_monitor)
    return p
