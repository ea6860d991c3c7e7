"""The Zenoh side of the io process: publishers at per-key rates, liveliness, queryables.

Queryable callbacks run on Zenoh's own threads: the command table validates the payload
and runs the handler there, and a handler takes ``ZenohBus.lock`` (the state lock the io loop
also takes) only for its short state changes, never across file I/O or a spawn.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

import zenoh

from gateway.bus.commands import CommandError, CommandTable
from gateway.config import ZenohConfig

log = logging.getLogger("hdlr.zenoh")


SHM_KEY = "transport/shared_memory"


def zenoh_config(z: ZenohConfig) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(z.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(z.multicast_scouting)))
    # always: a peer given no listen endpoint would otherwise listen on every interface
    conf.insert_json5("listen/endpoints", json.dumps(z.listen))
    if z.connect:
        conf.insert_json5("connect/endpoints", json.dumps(z.connect))
    if not any(k == SHM_KEY or k.startswith(SHM_KEY + "/") for k in z.settings):
        # Zenoh's shared-memory transport leaves a "<n>.zenoh" file in /dev/shm for every
        # session that ends abnormally; the gateway's messages are small, so it stays off
        # unless a site turns it on in zenoh.settings.
        conf.insert_json5(SHM_KEY + "/enabled", "false")
    for path, value in z.settings.items():
        try:
            conf.insert_json5(path, json.dumps(value))
        except Exception as exc:  # zenoh raises its own error type; name the key
            raise ValueError(f"zenoh.settings.{path} = {value!r}: rejected by Zenoh: {exc}") from None
    return conf


class ZenohBus:
    def __init__(self, z: ZenohConfig, key_root: str) -> None:
        self.zcfg = z
        self.root = key_root
        self.session: zenoh.Session | None = None
        self._publishers: dict[str, Any] = {}
        self._queryables: list[Any] = []
        self._token: Any = None
        self.lock = threading.Lock()
        self.published: dict[str, int] = {}

    def open(self) -> None:
        self.session = zenoh.open(zenoh_config(self.zcfg))
        self._token = self.session.liveliness().declare_token(f"{self.root}/alive")

    def publisher(self, key: str):
        pub = self._publishers.get(key)
        if pub is None:
            assert self.session is not None
            pub = self.session.declare_publisher(f"{self.root}/{key}", encoding=zenoh.Encoding.APPLICATION_JSON)
            self._publishers[key] = pub
        return pub

    def put(self, key: str, message: dict[str, Any]) -> None:
        self.publisher(key).put(json.dumps(message, separators=(",", ":")))
        self.published[key] = self.published.get(key, 0) + 1

    def put_bytes(self, key: str, payload: bytes, encoding: zenoh.Encoding = zenoh.Encoding.IMAGE_JPEG) -> None:
        """A binary state key (the camera preview); its own publisher and encoding."""
        pub = self._publishers.get(key)
        if pub is None:
            assert self.session is not None
            pub = self.session.declare_publisher(f"{self.root}/{key}", encoding=encoding)
            self._publishers[key] = pub
        pub.put(payload)
        self.published[key] = self.published.get(key, 0) + 1

    def serve(self, table: CommandTable) -> None:
        """Declare ``<root>/cmd/<name>`` for every command of ``table``."""
        for name in table.commands:
            self._declare_command(table, name)

    def _declare_command(self, table: CommandTable, name: str) -> None:
        assert self.session is not None
        key = f"{self.root}/cmd/{name}"

        def on_query(query: zenoh.Query) -> None:
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                # The table serialises commands by its own lock; the handlers take the state
                # lock (self.lock, also the io loop's) only for their short state changes.
                result = table.handle(name, raw)
                query.reply(key, json.dumps({"ok": True, **result}), encoding=zenoh.Encoding.APPLICATION_JSON)
            except CommandError as exc:
                query.reply_err(json.dumps({"ok": False, "error": str(exc)}))
            except Exception as exc:  # a handler bug answers the client instead of killing io
                log.exception("command %s failed", name)
                query.reply_err(json.dumps({"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}))
            finally:
                # Finalise now: a traceback holding the query would keep the client waiting
                # for its timeout.
                query.drop()

        self._queryables.append(self.session.declare_queryable(key, on_query))

    def close(self) -> None:
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                pass
        self._queryables.clear()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        if self.session is not None:
            self.session.close()
            self.session = None


class RateGate:
    """Decimates a stream of records to a rate, in the records' own time.

    A record at time t is published when t has reached the key's next due time; the due
    time then advances by one period (re-anchored if the stream paused), so a 50 Hz key
    carries 50 messages per second of loop time however the io process batches them.
    """

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = int(round(1e9 / rate_hz))
        self.next_due = 0

    def due(self, t_ns: int) -> bool:
        if t_ns < self.next_due:
            return False
        self.next_due = (
            self.next_due + self.period_ns if t_ns - self.next_due < self.period_ns else t_ns + self.period_ns
        )
        return True
