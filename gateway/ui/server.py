"""The cabin UI's web server: one page, pushed live over a WebSocket.

The server is a Zenoh client (``gateway.ui.site.Site``); the gateway stays headless.  Each
browser connection gets a ``state`` message ``PUSH_HZ`` times a second for the gateway it
has selected (and the site's overview), the camera preview as a binary message whenever a
new one arrived, and the answers to the commands it sends.  A command is forwarded as a
Zenoh query under the server's own Zenoh user whether or not the page showed its control:
Zenoh's access control is what refuses it.  The static files are package data.
"""

from __future__ import annotations

import asyncio
import importlib.resources
import json
import logging
import math
from typing import Any

from aiohttp import WSMsgType, web

from gateway.ui.site import Site

log = logging.getLogger("hdlr.ui")

PUSH_HZ = 20.0
STATIC = importlib.resources.files("gateway.ui") / "static"
CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css", ".svg": "image/svg+xml"}
# the commands the page may send, by name; anything else is answered with an error
PAGE_COMMANDS = {
    "mode",
    "positioning/goto",
    "positioning/abort",
    "calibration/start",
    "calibration/stop",
    "calibration/status",
    "calibration/apply",
    "recording/start",
    "recording/stop",
    "status",
}


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _static(name: str) -> web.Response:
    resource = STATIC / name
    if not resource.is_file():
        raise web.HTTPNotFound()
    suffix = name[name.rfind(".") :]
    return web.Response(
        body=resource.read_bytes(),
        content_type=CONTENT_TYPES.get(suffix, "application/octet-stream"),
        headers={"Cache-Control": "no-cache"},
    )


class UiServer:
    def __init__(self, site: Site) -> None:
        self.site = site
        self.clients = 0
        self.pushed = 0

    def app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self.index)
        app.router.add_get("/static/{name}", self.static)
        app.router.add_get("/ws", self.websocket)
        app.router.add_get("/api/site", self.api_site)
        app.router.add_get("/favicon.ico", self.favicon)
        app.on_startup.append(self._start_prober)
        app.on_cleanup.append(self._stop_prober)
        return app

    async def index(self, request: web.Request) -> web.Response:
        return _static("index.html")

    async def static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if "/" in name or name.startswith("."):
            raise web.HTTPNotFound()
        return _static(name)

    async def favicon(self, request: web.Request) -> web.Response:
        return _static("favicon.svg")

    async def api_site(self, request: web.Request) -> web.Response:
        """The overview as JSON, for scripts (the page itself uses the WebSocket)."""
        return web.json_response({"gateways": self.site.summaries()})

    # -- command access -----------------------------------------------------------------
    async def _start_prober(self, app: web.Application) -> None:
        self._prober = asyncio.create_task(self._probe_loop())

    async def _stop_prober(self, app: web.Application) -> None:
        self._prober.cancel()
        try:
            await self._prober
        except asyncio.CancelledError:
            pass

    async def _probe_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            for root in self.site.roots_to_probe():
                try:
                    await loop.run_in_executor(None, self.site.probe_commands, root)
                except Exception as exc:  # a session closing under us; try again later
                    log.debug("probe of %s failed: %s", root, exc)
            await asyncio.sleep(0.25)

    # -- the live page ------------------------------------------------------------------
    async def websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=64 * 1024)
        await ws.prepare(request)
        self.clients += 1
        state: dict[str, Any] = {"root": None, "fusion_after": 0, "jpeg_seq": 0}
        pusher = asyncio.create_task(self._push(ws, state))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    data = json.loads(msg.data)
                except ValueError:
                    continue
                if not isinstance(data, dict):
                    continue
                if "select" in data:
                    state.update(root=str(data["select"]), fusion_after=0, jpeg_seq=0)
                if "command" in data:
                    asyncio.create_task(self._command(ws, data))
        finally:
            pusher.cancel()
            self.clients -= 1
        return ws

    async def _command(self, ws: web.WebSocketResponse, data: dict[str, Any]) -> None:
        name, root, payload = data.get("command"), data.get("root"), data.get("payload")
        request_id = data.get("id")
        if name not in PAGE_COMMANDS:
            answer: tuple[bool, dict[str, Any]] = (False, {"ok": False, "error": f"unknown command {name!r}"})
        elif not isinstance(root, str) or root not in self.site.roots():
            answer = (False, {"ok": False, "error": f"unknown gateway {root!r}"})
        elif payload is not None and not isinstance(payload, dict):
            answer = (False, {"ok": False, "error": "payload must be an object"})
        else:
            loop = asyncio.get_running_loop()
            answer = await loop.run_in_executor(None, self.site.command, root, name, payload)
        ok, body = answer
        if not ws.closed:
            await ws.send_str(
                json.dumps(_clean({"type": "reply", "id": request_id, "command": name, "ok": ok, "answer": body}))
            )

    async def _push(self, ws: web.WebSocketResponse, state: dict[str, Any]) -> None:
        period = 1.0 / PUSH_HZ
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        seq = 0
        try:
            while not ws.closed:
                gateways = self.site.summaries()
                root = state["root"]
                if root is None or root not in {g["root"] for g in gateways}:
                    live = [g["root"] for g in gateways if g["alive"]]
                    root = live[0] if live else (gateways[0]["root"] if gateways else None)
                    if root != state["root"]:
                        state.update(root=root, fusion_after=0, jpeg_seq=0)
                view = self.site.view_snapshot(root, state["fusion_after"]) if root else None
                if view is not None:
                    state["fusion_after"] = view["fusion_seq"]
                seq += 1
                message = {"type": "state", "seq": seq, "gateways": gateways, "selected": root, "view": view}
                await ws.send_str(json.dumps(_clean(message), separators=(",", ":")))
                self.pushed += 1
                if root is not None:
                    jpeg_seq, jpeg = self.site.jpeg(root)
                    if jpeg is not None and jpeg_seq != state["jpeg_seq"]:
                        state["jpeg_seq"] = jpeg_seq
                        await ws.send_bytes(jpeg)
                next_t += period
                delay = next_t - loop.time()
                if delay < -period:  # fell behind (a slow client): start again from now
                    next_t, delay = loop.time(), 0.0
                await asyncio.sleep(max(0.0, delay))
        except (ConnectionResetError, RuntimeError, asyncio.CancelledError):
            pass


def run_server(site: Site, host: str, port: int) -> None:
    server = UiServer(site)
    web.run_app(server.app(), host=host, port=port, print=None, handle_signals=True, access_log=None)
