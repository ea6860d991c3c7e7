"""Reading recordings: finished files and files cut short by a crash alike.

A file's records are read in order (``mcap.stream_reader.StreamReader``), so nothing
depends on the summary at its end: a file whose writer was killed reads back up to its
last whole chunk, and the reader says that it ended early.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

RECORD_LIMIT = 1 << 30  # a larger length is garbage at the end of a crashed file


@dataclass
class Recording:
    paths: list[Path]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    # topic -> [(log_time_ns, message)], in file order
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=lambda: defaultdict(list))
    schemas: dict[str, tuple[str, str, bytes]] = field(default_factory=dict)  # topic -> (name, encoding, data)
    finished: list[bool] = field(default_factory=list)  # per file: it has its footer (closed cleanly)
    problems: list[str] = field(default_factory=list)

    def topic(self, name: str) -> list[dict[str, Any]]:
        return [m for _, m in self.messages.get(name, [])]

    @property
    def key_root(self) -> str:
        return self.metadata.get("hdlr.recording", {}).get("key_root", "")

    @property
    def joint_names(self) -> list[str]:
        return json.loads(self.metadata.get("hdlr.recording", {}).get("joint_names", "[]"))

    def config(self, generation: int | None = None) -> dict[str, Any]:
        """The configuration of ``generation`` (default: the first in the recording)."""
        for msg in self.topic("/config"):
            if generation is None or msg["generation"] == generation:
                return msg["config"]
        meta = self.metadata.get("hdlr.config")
        if meta and (generation is None or int(meta["generation"]) == generation):
            return json.loads(meta["json"])
        raise KeyError(f"the recording holds no configuration of generation {generation}")


def read_recording(
    paths: Path | str | Iterable[Path | str],
    topics: set[str] | None = None,
    progress: Callable[[float], None] | None = None,
) -> Recording:
    """Every message of ``paths`` (one file, or the parts of a rotated recording in order)."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    rec = Recording(paths)
    sizes = [max(p.stat().st_size, 1) for p in paths]
    total, done = sum(sizes), 0
    for path, size in zip(paths, sizes):
        channels: dict[int, str] = {}
        schemas: dict[int, Schema] = {}
        finished = False
        with open(path, "rb") as f:
            reader = StreamReader(f, record_size_limit=RECORD_LIMIT)
            try:
                for i, r in enumerate(reader.records):
                    if isinstance(r, Message):
                        topic = channels.get(r.channel_id)
                        if topic is not None and (topics is None or topic in topics):
                            rec.messages[topic].append((r.log_time, orjson.loads(r.data)))
                    elif isinstance(r, Channel):
                        channels[r.id] = r.topic
                        s = schemas.get(r.schema_id)
                        if s is not None:
                            rec.schemas[r.topic] = (s.name, s.encoding, s.data)
                    elif isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Metadata):
                        rec.metadata.setdefault(r.name, dict(r.metadata))
                    elif isinstance(r, Attachment):
                        rec.attachments.setdefault(r.name, r.data)
                    elif isinstance(r, Footer):
                        finished = True
                    if progress is not None and i % 2000 == 0:
                        progress((done + min(f.tell(), size)) / total)
            except Exception as exc:  # the end of a file whose writer died: keep what was read
                rec.problems.append(f"{path}: ends early after byte {f.tell()} ({type(exc).__name__}: {exc})")
        rec.finished.append(finished)
        if not finished and not any(str(path) in p for p in rec.problems):
            rec.problems.append(f"{path}: no footer (the writer did not finish it)")
        done += size
    if progress is not None:
        progress(1.0)
    return rec
