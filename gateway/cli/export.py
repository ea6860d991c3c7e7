"""``hdlr-gateway export REC.mcap --tum DIR --csv DIR`` (gateway/recording/export.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_export(args: argparse.Namespace) -> int:
    from gateway.recording.export import export_csv, export_tum
    from gateway.recording.reader import read_recording
    from gateway.tools.progress import ProgressBar

    if not args.tum and not args.csv:
        print("hdlr-gateway export: nothing to do: give --tum DIR and/or --csv DIR", file=sys.stderr)
        return 2
    bar = ProgressBar("reading")
    rec = read_recording(args.recording, progress=bar)
    bar.close()
    for problem in rec.problems:
        print(f"hdlr-gateway export: {problem}", file=sys.stderr)
    written: dict[str, dict[str, int]] = {}
    if args.tum:
        written["tum"] = export_tum(rec, Path(args.tum))
    if args.csv:
        written["csv"] = export_csv(rec, Path(args.csv))
    print(json.dumps(written, indent=1))
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    r = sub.add_parser("export", help="a recording's trajectories as TUM files (evo) and its telemetry as CSV")
    r.add_argument("recording", nargs="+", help="the .mcap file (or the parts of a rotated recording, in order)")
    r.add_argument("--tum", help="directory for tcp_<source>.tum, sensor_<source>.tum, truth_tcp.tum")
    r.add_argument("--csv", help="directory for telemetry.csv and fusion.csv")
    r.set_defaults(func=cmd_export)
    return r
