"""``hdlr-gateway replay REC.mcap``: the core's pipeline on a recording's inputs (gateway/recording/replay.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_replay(args: argparse.Namespace) -> int:
    from gateway.recording.reader import read_recording
    from gateway.recording.replay import replay
    from gateway.tools.progress import ProgressBar

    bar = ProgressBar("reading")
    rec = read_recording(args.recording, progress=bar)
    bar.close()
    for problem in rec.problems:
        print(f"hdlr-gateway replay: {problem}", file=sys.stderr)
    override = None
    if args.config:
        from gateway.config import load_config

        override = load_config(args.config)
    publisher = None
    if args.publish:
        from gateway.recording.publish import ReplayPublisher

        publisher = ReplayPublisher(rec, override, args.connect, args.listen)
    speed = None if args.as_fast_as_possible else args.speed
    bar = ProgressBar("replaying")
    try:
        res = replay(
            rec,
            override,
            speed=speed,
            on_tick=publisher.on_tick if publisher else None,
            progress=bar,
            keep_telemetry=bool(args.out),
        )
    finally:
        bar.close()
        if publisher is not None:
            publisher.close()
    summary = res.summary()
    if args.out:
        from gateway.recording.export import write_replay

        out = Path(args.out)
        write_replay(out, rec, res)
        summary["out"] = str(out)
    print(json.dumps(summary, indent=1))
    if res.what_if or res.equal:
        return 0
    print("hdlr-gateway replay: the replayed outputs differ from the recorded ones", file=sys.stderr)
    return 1


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    r = sub.add_parser("replay", help="run the pipeline on a recording's inputs (deterministic; what-if with --config)")
    r.add_argument("recording", nargs="+", help="the .mcap file (or the parts of a rotated recording, in order)")
    r.add_argument("--config", help="another configuration (what-if): fusion parameters, extrinsics, ...")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, help="recorded time / speed (default 1: real time)")
    g.add_argument("--as-fast-as-possible", action="store_true", help="no waiting between ticks")
    r.add_argument("--publish", action="store_true", help="republish on Zenoh under the recorded key root")
    r.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to (with --publish)")
    r.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on (with --publish)")
    r.add_argument("--out", help="write the replayed telemetry (replay.mcap) and the comparison (replay.json) here")
    r.set_defaults(func=cmd_replay)
    return r
