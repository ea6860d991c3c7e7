"""A Zenoh client that watches every gateway of a site (the cabin UI's and the monitor's view).

It subscribes to ``hdlr/**`` and to the gateways' liveliness tokens (``hdlr/<machine>/<boom>/alive``)
and keeps, per key root, the latest message of every state key, the last minute of the
``fusion`` weights and variances, and the camera preview.  Commands go out as Zenoh queries
under the user's own credentials: whether a user may command a gateway is decided by the
Zenoh access control of the router or gateway it reaches, never here.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

log = logging.getLogger("hdlr.ui")

PREFIX = "hdlr"
FUSION_HISTORY_S = 60.0
JPEG_KEY = "camera/left/jpeg"
# The query that tells whether this user may command a gateway: cmd/mode with an empty
# object, which the gateway refuses by its schema ("controller: Field required") and so
# changes nothing.  Any reply, even that refusal, proves the query reaches the gateway;
# access control that denies cmd/** leaves it without a reply.
PROBE_COMMAND = "mode"
NO_REPLY = (
    "no reply: the command did not reach a gateway (Zenoh access control refuses cmd/** to this user, "
    "or the gateway is gone)"
)


def client_config(
    zenoh_config: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    mode: str = "client",
    multicast_scouting: bool = False,
) -> zenoh.Config:
    """A Zenoh config: the file (Zenoh's own JSON5 format) if given, then the mode and the
    endpoints from the command line; multicast scouting off unless asked for.  A relative
    ``transport/auth/usrpwd/dictionary_file`` is taken relative to the file.

    The UI and the monitor are Zenoh clients: a router routes between clients and peers
    (it does not route between two peers, which expect to reach each other directly), and
    a client reconnects by itself after its router or gateway restarts (``connect/retry``);
    ``Site`` retries the first connection.
    """
    conf = zenoh.Config.from_file(zenoh_config) if zenoh_config else zenoh.Config()
    if zenoh_config:
        raw = conf.get_json("transport/auth/usrpwd/dictionary_file")
        dictionary = json.loads(raw) if raw else None
        if dictionary and not Path(dictionary).is_absolute():
            resolved = (Path(zenoh_config).resolve().parent / dictionary).as_posix()
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(resolved))
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if mode == "client":
        # give up the first try after a second (Site tries again); once connected, reconnect fast
        conf.insert_json5("connect/timeout_ms", "1000")
        conf.insert_json5("connect/exit_on_failure", "true")
        retry = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
        conf.insert_json5("connect/retry", json.dumps(retry))
    return conf


def split_key(key: str) -> tuple[str, str] | None:
    """``hdlr/m1/boom1/tcp/fused`` -> (``hdlr/m1/boom1``, ``tcp/fused``)."""
    parts = key.split("/", 3)
    if len(parts) < 4 or parts[0] != PREFIX:
        return None
    return "/".join(parts[:3]), parts[3]


class GatewayView:
    """What the client knows of one gateway (one key root)."""

    def __init__(self, root: str) -> None:
        self.root = root
        self.alive = False
        self.alive_changed = time.monotonic()
        self.latest: dict[str, dict[str, Any]] = {}
        self.received_at: dict[str, float] = {}
        self.counts: collections.Counter[str] = collections.Counter()
        self.fusion_history: collections.deque[dict[str, Any]] = collections.deque()
        self.fusion_seq = 0
        self.jpeg: bytes | None = None
        self.jpeg_seq = 0
        self.can_command: bool | None = None  # None: not probed yet
        self.probed_at = 0.0

    @property
    def machine(self) -> str:
        return self.root.split("/")[1]

    @property
    def boom(self) -> str:
        return self.root.split("/")[2]

    def mode(self) -> str | None:
        """The freshest mode this client has seen (``fusion`` at its rate, ``health`` at its)."""
        best, best_t = None, -1.0
        for key in ("health", "fusion"):
            msg = self.latest.get(key)
            if msg is not None and self.received_at[key] > best_t and "mode" in msg:
                best, best_t = msg["mode"], self.received_at[key]
        return best

    def summary(self, now: float) -> dict[str, Any]:
        health = self.latest.get("health") or {}
        last = max(self.received_at.values(), default=None)
        return {
            "root": self.root,
            "machine": self.machine,
            "boom": self.boom,
            "alive": self.alive,
            "mode": self.mode() if self.alive else None,
            "halt_reasons": health.get("halt_reasons", []) if self.alive else [],
            "controller": health.get("controller"),
            "last_message_age_s": round(now - last, 3) if last is not None else None,
            "can_command": self.can_command,
        }


class Site:
    """Every gateway under ``hdlr/`` that this Zenoh session sees."""

    def __init__(self, conf: zenoh.Config) -> None:
        self.conf = conf
        self.lock = threading.Lock()
        self.gateways: dict[str, GatewayView] = {}
        self.session: zenoh.Session | None = None
        self._subs: list[Any] = []
        self.goto_started: dict[str, list[float]] = {}

    def open(self) -> Site:
        """Connect now if the router or gateway answers, else keep trying in the background."""
        self._stop = threading.Event()
        self.last_error: str | None = None
        if not self._try_open():
            self._opener = threading.Thread(target=self._open_loop, name="zenoh-open", daemon=True)
            self._opener.start()
        return self

    def _try_open(self) -> bool:
        try:
            session = zenoh.open(self.conf)
        except zenoh.ZError as exc:
            self.last_error = str(exc)
            return False
        self._subs.append(session.declare_subscriber(f"{PREFIX}/**", self._on_sample))
        self._subs.append(session.liveliness().declare_subscriber(f"{PREFIX}/*/*/alive", self._on_alive, history=True))
        self.session = session
        self.last_error = None
        # the tokens already there, asked once: a state message may come before its token's
        # history sample, and must not make a live gateway look gone meanwhile
        try:
            for reply in session.liveliness().get(f"{PREFIX}/*/*/alive", timeout=2.0):
                if reply.ok is not None:
                    self._mark_alive(str(reply.ok.key_expr), True)
        except zenoh.ZError as exc:
            log.debug("liveliness query failed: %s", exc)
        return True

    def _mark_alive(self, key: str, alive: bool) -> None:
        split = split_key(key)
        if split is None or split[1] != "alive":
            return
        with self.lock:
            view = self._view(split[0])
            if view.alive == alive:
                return
            view.alive = alive
            view.alive_changed = time.monotonic()
            view.can_command = None  # a restarted gateway, or another one: ask again
            if not alive:
                view.latest.clear()
                view.received_at.clear()
                view.jpeg = None

    def _open_loop(self) -> None:
        while not self._stop.is_set():
            if self._try_open():
                return
            log.info("Zenoh: %s; trying again", self.last_error)
            self._stop.wait(1.0)

    @property
    def connected(self) -> bool:
        return self.session is not None

    def close(self) -> None:
        self._stop.set()
        opener = getattr(self, "_opener", None)
        if opener is not None:
            opener.join(timeout=10)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subs.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> Site:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _view(self, root: str) -> GatewayView:
        view = self.gateways.get(root)
        if view is None:
            view = self.gateways[root] = GatewayView(root)
        return view

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._mark_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        split = split_key(str(sample.key_expr))
        if split is None:
            return
        root, key = split
        now = time.monotonic()
        if key == JPEG_KEY:
            data = sample.payload.to_bytes()
            with self.lock:
                view = self._view(root)
                view.jpeg = data
                view.jpeg_seq += 1
                view.counts[key] += 1
                view.received_at[key] = now
            return
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        with self.lock:
            view = self._view(root)
            view.latest[key] = msg
            view.received_at[key] = now
            view.counts[key] += 1
            if key == "fusion":
                view.fusion_seq += 1
                view.fusion_history.append(
                    {
                        "seq": view.fusion_seq,
                        "t": now,
                        "weights": msg.get("weights", {}),
                        "variances": msg.get("variances", {}),
                        "variables": msg.get("variables", []),
                    }
                )
                while view.fusion_history and now - view.fusion_history[0]["t"] > FUSION_HISTORY_S:
                    view.fusion_history.popleft()

    # -- reading ------------------------------------------------------------------------
    def roots(self) -> list[str]:
        with self.lock:
            return sorted(self.gateways)

    def summaries(self) -> list[dict[str, Any]]:
        now = time.monotonic()
        with self.lock:
            return [self.gateways[r].summary(now) for r in sorted(self.gateways)]

    def view_snapshot(self, root: str, fusion_after: int = 0) -> dict[str, Any] | None:
        """The latest messages of ``root`` and the fusion samples after ``fusion_after``."""
        now = time.monotonic()
        with self.lock:
            view = self.gateways.get(root)
            if view is None:
                return None
            return {
                **view.summary(now),
                "latest": dict(view.latest),
                "ages_s": {k: round(now - t, 3) for k, t in view.received_at.items()},
                "counts": dict(view.counts),
                "fusion_history": [
                    {**h, "t": round(h["t"] - now, 3)} for h in view.fusion_history if h["seq"] > fusion_after
                ],
                "fusion_seq": view.fusion_seq,
                "jpeg_seq": view.jpeg_seq,
                "goto_started": self.goto_started.get(root),
            }

    def jpeg(self, root: str) -> tuple[int, bytes | None]:
        with self.lock:
            view = self.gateways.get(root)
            return (view.jpeg_seq, view.jpeg) if view is not None else (0, None)

    def wait(self, predicate, timeout: float, interval: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(interval)
        return bool(predicate())

    # -- commanding ---------------------------------------------------------------------
    def command(
        self, root: str, name: str, payload: dict[str, Any] | None = None, timeout: float = 5.0
    ) -> tuple[bool, dict[str, Any]]:
        """Query ``<root>/cmd/<name>``: (ok, the gateway's answer), or (False, why) when no
        reply came (access control, or nobody answers)."""
        if self.session is None:
            return False, {"ok": False, "error": f"not connected to Zenoh: {self.last_error}", "no_reply": True}
        kwargs: dict[str, Any] = {"timeout": timeout}
        if payload is not None:
            kwargs["payload"] = json.dumps(payload)
        for reply in self.session.get(f"{root}/cmd/{name}", **kwargs):
            try:
                if reply.ok is not None:
                    answer = json.loads(reply.ok.payload.to_bytes())
                    if name == "positioning/goto" and isinstance(payload, dict):
                        self._remember_goto(root)
                    return True, answer
                return False, json.loads(reply.err.payload.to_bytes())
            except ValueError:
                return False, {"ok": False, "error": "the reply is not JSON"}
        return False, {"ok": False, "error": NO_REPLY, "no_reply": True}

    def _remember_goto(self, root: str) -> None:
        with self.lock:
            view = self.gateways.get(root)
            joints = (view.latest.get("joints") or {}).get("positions") if view else None
            if joints is not None:
                self.goto_started[root] = list(joints)

    def probe_commands(self, root: str, timeout: float = 2.0) -> bool:
        """Whether this user's queries under ``cmd/**`` reach ``root`` (see PROBE_COMMAND)."""
        ok, answer = self.command(root, PROBE_COMMAND, {}, timeout=timeout)
        allowed = ok or not answer.get("no_reply", False)
        with self.lock:
            view = self._view(root)
            view.can_command = allowed
            view.probed_at = time.monotonic()
        return allowed

    def roots_to_probe(self, allowed_every_s: float = 30.0, refused_every_s: float = 3.0) -> list[str]:
        """Live gateways whose command access is unknown, or was last asked a while ago (a
        refusal sooner: a gateway that has just started may not serve its commands yet)."""
        now = time.monotonic()
        with self.lock:
            return [
                r
                for r, v in self.gateways.items()
                if v.alive
                and (
                    v.can_command is None or now - v.probed_at > (allowed_every_s if v.can_command else refused_every_s)
                )
            ]
