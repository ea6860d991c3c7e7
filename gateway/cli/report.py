"""``hdlr-gateway report REC.mcap --out DIR``: the papers' error tables and figures (gateway/recording/report.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_report(args: argparse.Namespace) -> int:
    from gateway.recording.reader import read_recording
    from gateway.recording.report import write_report
    from gateway.tools.progress import ProgressBar

    topics = {"/telemetry", "/sim/truth/tcp"}
    bar = ProgressBar("reading")
    rec = read_recording(args.recording, topics=topics, progress=bar)
    bar.close()
    for problem in rec.problems:
        print(f"hdlr-gateway report: {problem}", file=sys.stderr)
    bar = ProgressBar("report")
    try:
        result = write_report(rec, Path(args.out), args.reference, progress=bar)
    except ValueError as exc:
        bar.close()
        print(f"hdlr-gateway report: {exc}", file=sys.stderr)
        return 2
    bar.close()
    print((Path(args.out) / "errors.md").read_text())
    print(json.dumps({"figures": result["figures"], "out": result["out"]}, indent=1))
    return 0


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    r = sub.add_parser("report", help="error tables (P-I/P-II style) and figures of a recording")
    r.add_argument("recording", nargs="+", help="the .mcap file (or the parts of a rotated recording, in order)")
    r.add_argument("--out", required=True, help="directory for errors.md, errors.csv and the PNG figures")
    r.add_argument("--reference", choices=("kinematic", "truth"), default="kinematic", help="what errors are against")
    r.set_defaults(func=cmd_report)
    return r
