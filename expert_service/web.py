"""The operator page over HTTP and its WebSocket, on one port (``websockets``' process_request hook).

Browsers cannot speak Zenoh, so the page talks JSON over a WebSocket to this server, which runs an
asyncio loop on its own thread. Bound to anything but loopback, the page and the WebSocket require
the random token printed at start (``?token=...``); the WebSocket also requires an Origin of this
very server, so another site open in the same browser cannot connect, and every request must name
this server in its Host (so a site that rebinds its name to this address cannot either). One page is
live at a time: a connection becomes the page with its first valid message and replaces the previous
one, which is closed with :data:`REPLACED`; until then it gets only ``hello``.

Server → page: ``hello`` once, ``status`` ~10 times a second, after every input and once more as the
server stops (with ``cost``: what the person has paid and what is left of the expert budget), ``panel``
every second and as the server stops, ``view`` whenever the watched actor moved (followed by a binary
JPEG when ``frame`` is true).
Page → server: ``{"type": "keys", "keys": [...], "visible": bool}`` on every key change, every 50 ms and
on every message it receives, at most every 20 ms (the heartbeat: a timer alone slips on a loaded
machine), ``{"type": "watch", "actor": n}``.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import ipaddress
import json
import logging
import secrets
import threading
import weakref
from pathlib import Path
from typing import Protocol
from urllib.parse import parse_qs

from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request, Response

from protocol.guard import OnDeath, exit_role, guarded_thread

log = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}
ALIASES = {"": "index.html", "favicon.ico": "favicon.svg"}
STATUS_EVERY_S = 0.1
PANEL_EVERY_S = 1.0
MAX_PAGE_MESSAGE = 16 * 1024
LAST_WORD_S = 1.0
"""How long the stopping server tries to give the page its last status and panel."""
LOOPBACK_NAMES = {"localhost", "127.0.0.1", "[::1]"}
REPLACED = 4001
"""The close code of a page another page replaced: it says so and waits for the person, instead of
reconnecting (two tabs would otherwise take over from each other forever)."""


class Hub(Protocol):
    """What the page server shows and where the page's input goes (the human backend)."""

    def hello(self) -> dict: ...

    def status(self) -> dict: ...

    def panel(self) -> dict: ...

    def view(self, after: int, scene_sent: tuple[int, int]) -> tuple[int, dict, bytes] | None:
        """The watched actor's view if newer than version ``after``: (version, json, jpeg or b"");
        the json carries the scene only if it is not ``scene_sent`` (actor, episode)."""

    def page_message(self, message: dict, transit_s: float) -> bool:
        """Apply one message of the page; False if it is not a message the page sends (nothing changed)."""

    def page_gone(self) -> None: ...


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _response(status: http.HTTPStatus, body: bytes, content_type: str) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-store"), ("Connection", "close")])
    return Response(status.value, status.phrase, headers, body)


class OperatorPage:
    """Serves ``static/`` and the WebSocket at ``/ws`` on ``host:port`` (port 0: any free port)."""

    def __init__(self, host: str, port: int, hub: Hub, on_death: OnDeath = exit_role) -> None:
        self.host, self.port, self.hub = host, port, hub
        self.token = None if is_loopback(host) else secrets.token_urlsafe(18)
        self.refused = 0
        self.dropped = 0
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None
        self._live: ServerConnection | None = None
        self._closing: set[asyncio.Task] = set()
        self._retired: weakref.WeakSet[ServerConnection] = weakref.WeakSet()
        self._input = False
        self._thread = guarded_thread("operator-page", self._run, on_death)

    @property
    def url(self) -> str:
        shown = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{shown}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def start(self) -> str:
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None or not self._ready.is_set():
            raise RuntimeError(f"operator page cannot serve on {self.host}:{self.port}: {self._error}")
        return self.url

    def notify(self) -> None:
        """Something new to show (any thread): wake the page's sender."""
        if self._loop is not None and self._wake is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._wake.set)

    def close(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5.0)

    def _run(self) -> None:
        """The server's loop; a failure to start is raised by start() in the caller's thread, any later
        one ends this (guarded) thread."""
        try:
            asyncio.run(self._main())
        except BaseException as exc:
            if self._ready.is_set():
                raise
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop, self._wake = asyncio.Event(), asyncio.Event()
        async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                         max_size=MAX_PAGE_MESSAGE, ping_interval=1.0, ping_timeout=10.0) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()
            await self._last_word()

    async def _last_word(self) -> None:
        """The live page's last status and panel as the server stops (the run ended), so that the page keeps
        the run's final counts: the actors' last metrics came before the end of the run."""
        if self._live is None:
            return
        with contextlib.suppress(ConnectionClosed, TimeoutError):
            async with asyncio.timeout(LAST_WORD_S):
                await self._live.send(json.dumps({"type": "status", **self.hub.status()}))
                await self._live.send(json.dumps({"type": "panel", **self.hub.panel()}))

    def _token_ok(self, query: str) -> bool:
        given = parse_qs(query).get("token", [""])[0]
        return self.token is None or secrets.compare_digest(given, self.token)

    def _host_ok(self, host: str | None) -> bool:
        """The request's Host names this server: one of the names of a loopback address it is bound
        to, or the address itself (so a site that rebinds its own name to 127.0.0.1 is refused); any
        name when bound to every interface, where the token guards the page instead."""
        name, _, port = (host or "").rpartition(":")
        if port != str(self.port):
            return False
        if self.host in ("0.0.0.0", "::"):
            return True
        names = {self.host.lower(), f"[{self.host.lower()}]"}
        if is_loopback(self.host):
            names |= LOOPBACK_NAMES
        return name.lower() in names

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        path, _, query = request.path.partition("?")
        if not self._host_ok(request.headers.get("Host")):
            self.refused += 1
            log.warning("operator page: refused a request for host %r", request.headers.get("Host"))
            return _response(http.HTTPStatus.FORBIDDEN, b"this server does not serve that host name\n", "text/plain")
        if path == "/ws":
            origin, host = request.headers.get("Origin"), request.headers.get("Host")
            if not self._token_ok(query) or origin != f"http://{host}":
                self.refused += 1
                log.warning("operator page: WebSocket refused (bad token or origin %r)", origin)
                return _response(http.HTTPStatus.FORBIDDEN, b"forbidden\n", "text/plain")
            return None
        name = path.lstrip("/")
        name = ALIASES.get(name, name)
        file = STATIC / name
        if name == "index.html" and not self._token_ok(query):
            self.refused += 1
            return _response(http.HTTPStatus.FORBIDDEN, b"this page needs the token printed at start\n", "text/plain")
        if "/" in name or file.suffix not in CONTENT_TYPES or not file.is_file():
            return _response(http.HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        return _response(http.HTTPStatus.OK, file.read_bytes(), CONTENT_TYPES[file.suffix])

    async def _handler(self, ws: ServerConnection) -> None:
        """One connection. It becomes the live page with its first message the hub accepts, so a client
        that only sends garbage, or nothing at all, never displaces the page. The page it replaces is
        closed in the background (a peer that never reads would hold its close handshake for the close
        timeout), and what that one still sends is ignored."""
        log.info("operator page: connection from %s", ws.remote_address)
        assert self._wake is not None, "the server's loop is running"
        sender = asyncio.create_task(self._send(ws))
        try:
            async for raw in ws:
                if ws not in self._retired and self._receive(raw, ws.latency / 2):
                    if ws is not self._live:
                        self._take_over(ws)
                    self._input = True
                    self._wake.set()
        except ConnectionClosed as closed:
            if closed.sent is not None and closed.sent.code == CloseCode.MESSAGE_TOO_BIG:
                self._drop("an over-size message")
        finally:
            sender.cancel()
            if self._live is ws:
                self._live = None
                self.hub.page_gone()
                log.info("operator page disconnected")

    def _take_over(self, ws: ServerConnection) -> None:
        replaced, self._live = self._live, ws
        log.info("operator page live from %s", ws.remote_address)
        if replaced is not None:
            self._retired.add(replaced)
            closing = asyncio.create_task(replaced.close(REPLACED, "another page took over"))
            self._closing.add(closing)
            closing.add_done_callback(self._closing.discard)

    def _receive(self, raw: str | bytes, transit_s: float) -> bool:
        """One message of the page; anything but a JSON object the hub accepts is counted and dropped."""
        try:
            message = json.loads(raw) if isinstance(raw, str) else None
        except (ValueError, RecursionError):
            message = None
        if isinstance(message, dict) and self.hub.page_message(message, transit_s):
            return True
        self._drop("a malformed message")
        return False

    def _drop(self, what: str) -> None:
        self.dropped += 1
        log.warning("operator page: dropped %s (%d so far)", what, self.dropped)

    async def _send(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        assert self._wake is not None, "the server's loop is running"
        version, scene = -1, (-1, -1)
        next_status = next_panel = 0.0
        try:
            await ws.send(json.dumps({"type": "hello", **self.hub.hello()}))
            while True:
                try:
                    await asyncio.wait_for(self._wake.wait(), STATUS_EVERY_S)
                except TimeoutError:
                    pass
                self._wake.clear()
                if ws is not self._live:
                    continue
                update = self.hub.view(version, scene)
                if update is not None:
                    version, view, frame = update
                    if "scene" in view:
                        scene = (view["actor"], view["episode"])
                    await ws.send(json.dumps({"type": "view", **view}))
                    if frame:
                        await ws.send(frame)
                now = loop.time()
                if self._input or now >= next_status:
                    self._input, next_status = False, now + STATUS_EVERY_S
                    await ws.send(json.dumps({"type": "status", **self.hub.status()}))
                if now >= next_panel:
                    next_panel = now + PANEL_EVERY_S
                    await ws.send(json.dumps({"type": "panel", **self.hub.panel()}))
        except ConnectionClosed:
            pass
