"""The recorder: MCAP files written by a thread of the io process.

The core never waits for it: the core writes its telemetry ring as always, the io loop
hands each drained batch (already a private copy) to a bounded queue and goes on, and
this thread turns records into messages, compresses chunks and writes the file.  A full
queue drops batches and counts the ticks lost; it never blocks the io loop.

Crash safety: the writer finishes its chunk at least every ``recording.flush_s`` (and
whenever it holds ``chunk_kb`` of messages) and flushes it to the kernel, so after a
SIGKILL of the whole gateway the file reads back up to its last finished chunk
(``gateway.recording.reader``): at most ``flush_s`` seconds, or one chunk, is lost
(``fsync: true`` extends this to a power loss, at the price of a sync per chunk).

A disk that fills up or a directory that cannot be written is a health state (``error``
with the reason in words) and never an exception in io; the recorder tries a fresh file
every ``RETRY_S`` seconds and goes on recording once it can.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from gateway.recording.channels import FORMAT_VERSION, PROFILE, TelemetryEncoder, schema_of, wanted

log = logging.getLogger("hdlr.recorder")

QUEUE_ITEMS = 2048  # batches (io drains every 5 ms: about 10 s of backlog)
RETRY_S = 5.0


class RecordingPathError(ValueError):
    pass


def resolve_recording_path(directory: str | Path, path: str | None) -> Path | None:
    """``path`` (absolute, or relative to ``directory``) made absolute; refused unless it lies
    inside ``directory`` and ends in ``.mcap``.  None: a name is chosen at start."""
    if path is None:
        return None
    d = Path(directory).resolve()
    p = Path(path)
    p = (p if p.is_absolute() else d / p).resolve()
    if p == d or not p.is_relative_to(d):
        raise RecordingPathError(f"{path!r} is outside the recording directory {d}")
    if p.suffix != ".mcap":
        raise RecordingPathError(f"{path!r}: a recording's name ends in .mcap")
    return p


def config_snapshot(cfg: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """The configuration as JSON (what the core parses) and the extrinsics in force."""
    data = cfg.model_dump(mode="json")
    extrinsics = {name: src.get("extrinsics") for name, src in data.get("sources", {}).items()}
    return data, extrinsics


def encode_json(message: dict[str, Any]) -> bytes:
    """Compact JSON; floats in their shortest exact form (they read back bit for bit), and a
    NaN or infinity as null (JSON has no spelling for them)."""
    return orjson.dumps(message, default=str, option=orjson.OPT_SERIALIZE_NUMPY)


class _File:
    """One open MCAP file and its channels."""

    def __init__(self, path: Path, compression: str, chunk_bytes: int) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = open(path, "xb")  # never overwrite a recording
        try:
            self._start(compression, chunk_bytes)
        except BaseException:
            self.abandon()
            raise
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.messages = 0
        self.opened = time.monotonic()

    def _start(self, compression: str, chunk_bytes: int) -> None:
        self.writer = Writer(
            self.stream,
            chunk_size=chunk_bytes,
            compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.LZ4,
        )
        self.writer.start(profile=PROFILE, library="hdlr-gateway")

    def channel(self, topic: str) -> int:
        cid = self.channels.get(topic)
        if cid is None:
            schema = schema_of(topic)
            name = schema.get("title", "hdlr.Message")
            sid = self.schemas.get(name)
            if sid is None:
                sid = self.writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
                self.schemas[name] = sid
            cid = self.writer.register_channel(topic, "json", sid)
            self.channels[topic] = cid
        return cid

    def write(self, topic: str, t_ns: int, message: dict[str, Any]) -> None:
        data = encode_json(message)
        self.writer.add_message(self.channel(topic), log_time=t_ns, data=data, publish_time=t_ns)
        self.messages += 1

    @property
    def size(self) -> int:
        return self.stream.tell()

    def finish(self) -> None:
        try:
            self.writer.finish()
        finally:
            self.stream.close()

    def abandon(self) -> None:
        """After a write error: close without a summary (it reads back like a crashed file)."""
        try:
            self.stream.close()
        except OSError:
            pass


class Recorder:
    """The io process's recorder (see the module's docstring).  Every method is cheap and
    never blocks on the disk: the work is done by the writer thread."""

    def __init__(self, cfg: Any, config_path: str | None = None, generation: int = 0) -> None:
        self.cfg = cfg
        self.config_path = config_path
        self.generation = generation
        self._q: queue.Queue = queue.Queue(maxsize=QUEUE_ITEMS)
        self._lock = threading.Lock()
        self._state = "off"
        self._detail = ""
        self._file: _File | None = None
        self._files: list[str] = []
        self._requested: Path | None = None  # the path asked for, parts numbered from it
        self._part = 0
        self._active = False  # the user wants a recording
        self._retry_at = 0.0
        self._last_flush = time.monotonic()
        self.dropped_ticks = 0
        self.lost_ticks = 0  # ticks that arrived while no file could be written
        self.messages = 0
        self._last_tick: int | None = None
        self._flushed_tick: int | None = None  # the last tick in a finished chunk: safe from a crash
        self._encoder = self._make_encoder(cfg)
        self._thread = threading.Thread(target=self._run, name="hdlr-recorder", daemon=True)
        self._thread.start()

    @staticmethod
    def _make_encoder(cfg: Any) -> TelemetryEncoder:
        from core.pipeline import Pipeline
        from gateway.wiring import pipeline_params

        fused = Pipeline(pipeline_params(cfg)).fused_names
        rates = {"tcp": cfg.rate_hz("tcp/fused"), "fusion": cfg.rate_hz("fusion")}
        return TelemetryEncoder(tuple(cfg.sources), fused, cfg.joint_names, rates)

    # -- from the io loop and the command handlers --------------------------------------
    def start(self, path: str | None = None) -> dict[str, Any]:
        """Start recording (``cmd/recording/start``); raises RecordingPathError for a path
        outside ``recording.directory``."""
        resolved = resolve_recording_path(self.cfg.recording.directory, path)
        self._put(("start", resolved), force=True)
        return {**self.status(), "requested": str(resolved) if resolved else None}

    def stop(self) -> dict[str, Any]:
        self._put(("stop",), force=True)
        return self.status()

    def on_telemetry(self, recs: np.ndarray) -> None:
        if self._active and len(recs):
            self._put(("tele", recs), ticks=len(recs))

    @property
    def active(self) -> bool:
        """A recording is wanted (messages given now are kept): callers skip costly conversions otherwise."""
        return self._active

    def on_message(self, topic: str, message: dict[str, Any], t_ns: int | None = None) -> None:
        if self._active:
            self._put(("msg", topic, time.monotonic_ns() if t_ns is None else int(t_ns), message))

    def on_command(self, name: str, payload: Any, ok: bool, reply: dict[str, Any]) -> None:
        msg = {"t_ns": time.monotonic_ns(), "name": name, "payload": payload, "ok": ok, "reply": reply}
        self.on_message("/commands", msg, msg["t_ns"])

    def on_config(self, cfg: Any, generation: int, reason: str) -> None:
        """A new configuration is in force (a reload, an applied calibration)."""
        self._put(("config", cfg, generation, reason), force=True)

    def status(self) -> dict[str, Any]:
        with self._lock:
            f = self._file
            return {
                "state": self._state,
                "detail": self._detail,
                "path": str(f.path) if f else None,
                "bytes": f.size if f and not f.stream.closed else None,
                "files": list(self._files),
                "messages": self.messages,
                "dropped_ticks": self.dropped_ticks,
                "lost_ticks": self.lost_ticks,
                "flushed_tick": self._flushed_tick,
                "directory": str(self.cfg.recording.directory),
            }

    def close(self, timeout_s: float = 10.0) -> None:
        """Finish the file (with its summary) and end the thread."""
        self._put(("quit",), force=True)
        self._thread.join(timeout_s)

    def _put(self, item: tuple, force: bool = False, ticks: int = 0) -> None:
        if item[0] == "start":
            self._active = True
        try:
            if force:
                self._q.put(item, timeout=1.0)
            else:
                self._q.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.dropped_ticks += ticks
                if self._state == "recording":
                    self._state, self._detail = "degraded", "queue full: the disk is too slow, ticks were dropped"

    # -- the writer thread --------------------------------------------------------------
    def _run(self) -> None:
        while True:
            rc = self.cfg.recording
            timeout = max(0.01, rc.flush_s - (time.monotonic() - self._last_flush))
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = None
            try:
                if item is not None and item[0] == "quit":
                    self._close_file()
                    with self._lock:
                        self._state = "off"
                    return
                if item is not None:
                    self._handle(item)
                self._housekeeping()
            except OSError as exc:
                self._fail(exc)
            except Exception as exc:  # a bug must not end the recorder thread silently
                log.exception("recorder failed")
                self._fail(exc)

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "start":
            self._close_file()
            self._requested, self._part, self._files = item[1], 0, []
            self.dropped_ticks = self.lost_ticks = 0
            self._active = True
            self._open()
        elif kind == "stop":
            self._active = False
            self._close_file()
            with self._lock:
                self._state, self._detail = "off", ""
        elif kind == "config":
            _, cfg, generation, reason = item
            self.cfg, self.generation = cfg, generation
            self._encoder = self._make_encoder(cfg)
            if self._file is not None:
                self._write_config(reason)
        elif self._file is None:
            if kind == "tele":
                self.lost_ticks += len(item[1])
        elif kind == "tele":
            for topic, t, msg in self._encoder.encode(item[1], self._want):
                self._file.write(topic, t, msg)
            self._last_tick = int(item[1]["tick"][-1])
            self._count()
        elif kind == "msg":
            _, topic, t, msg = item
            if self._want(topic):
                self._file.write(topic, t, msg)
                self._count()

    def _want(self, topic: str) -> bool:
        return wanted(topic, self.cfg.recording.channels)

    def _count(self) -> None:
        with self._lock:
            self.messages = (self._file.messages if self._file else 0) + self._closed_messages

    _closed_messages = 0

    def _housekeeping(self) -> None:
        rc = self.cfg.recording
        now = time.monotonic()
        if self._file is None:
            if self._active and now >= self._retry_at:
                self._open()
            return
        if now - self._last_flush >= rc.flush_s:
            self._flush()
        if self._file.size >= rc.rotate_mb * 1e6 or now - self._file.opened >= rc.rotate_s:
            self._close_file()
            self._open()

    def _flush(self) -> None:
        self._last_flush = time.monotonic()
        if self._file is not None:
            self._file.writer.flush()  # finishes the chunk: what a crash can lose ends here
            if self.cfg.recording.fsync:
                os.fsync(self._file.stream.fileno())
            with self._lock:
                self._flushed_tick = self._last_tick

    def _next_path(self) -> Path:
        rc = self.cfg.recording
        if self._requested is not None:
            base = self._requested
            path = base if self._part == 0 else base.with_name(f"{base.stem}_{self._part:03d}{base.suffix}")
        else:
            stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
            path = Path(rc.directory) / f"{self.cfg.machine}_{self.cfg.boom}_{stamp}_{self._part:03d}.mcap"
        self._part += 1
        return path

    def _open(self) -> None:
        rc = self.cfg.recording
        self._retry_at = time.monotonic() + RETRY_S
        path = self._next_path()
        f = _File(path, rc.compression, int(rc.chunk_kb * 1024))
        with self._lock:
            self._file = f
            self._files.append(str(path))
            self._state, self._detail = "recording", ""
        self._encoder.reset()
        data, extrinsics = config_snapshot(self.cfg)
        f.writer.add_metadata(
            "hdlr.recording",
            {
                "format_version": FORMAT_VERSION,
                "machine": self.cfg.machine,
                "boom": self.cfg.boom,
                "key_root": self.cfg.key_root,
                "config_path": str(self.config_path or ""),
                "started_utc": datetime.now(UTC).isoformat(),
                "started_monotonic_ns": str(time.monotonic_ns()),
                "part": str(self._part - 1),
                "rate_hz": str(self.cfg.loop.rate_hz),
                "joint_names": json.dumps(list(self.cfg.joint_names)),
            },
        )
        f.writer.add_metadata("hdlr.config", {"generation": str(self.generation), "json": json.dumps(data)})
        now = time.monotonic_ns()
        f.writer.add_attachment(now, now, "config.json", "application/json", json.dumps(data, indent=1).encode())
        f.writer.add_attachment(
            now, now, "extrinsics.json", "application/json", json.dumps(extrinsics, indent=1).encode()
        )
        self._write_config("file start")
        self._flush()
        log.info("recording to %s", path)

    def _write_config(self, reason: str) -> None:
        assert self._file is not None
        data, extrinsics = config_snapshot(self.cfg)
        t = time.monotonic_ns()
        msg = {"t_ns": t, "generation": self.generation, "reason": reason, "config": data, "extrinsics": extrinsics}
        self._file.write("/config", t, msg)

    def _close_file(self) -> None:
        f = self._file
        if f is None:
            return
        with self._lock:
            self._file = None
            self._closed_messages += f.messages
        f.finish()

    def _fail(self, exc: BaseException) -> None:
        f = self._file
        with self._lock:
            self._file = None
            if f is not None:
                self._closed_messages += f.messages
            where = f.path if f is not None else self.cfg.recording.directory
            self._state = "error"
            self._detail = f"{where}: {exc.strerror if isinstance(exc, OSError) and exc.strerror else exc}"
            self._detail += f" (retrying every {RETRY_S:g} s)" if self._active else ""
        if f is not None:
            f.abandon()
        self._retry_at = time.monotonic() + RETRY_S
        log.error("recording: %s", self._detail)
