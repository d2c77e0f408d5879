"""The live console's web server: the page, its static files, a websocket per page and the
operator actions (docs/monitor.md).

Routes:

- ``GET /`` the page (``static/index.html``); ``GET /static/...`` its scripts and styles,
  all from the installed package (lab PCs often have no internet);
- ``WS /ws`` a snapshot when a page connects, then the updates as the feed brings them;
- ``POST /api/action/{op}`` (op: mark, hold, resume, next, abort), a JSON body
  ``{"note": "..."}``; answers ``{"id": ...}``, the id the loop's "operator" event echoes;
- ``GET /api/frame?t=SECONDS`` (review mode) the stored frame nearest to that time with its
  tracked walls.

Security (:class:`Access`): loopback only by default; any other bind address needs the
run's token (``?token=`` on the page and the websocket, the ``X-ELPS-Token`` header on
actions, which the page sets): 403 without it. On loopback the Host header must name the
loopback address (no DNS rebinding). A POST or websocket whose ``Origin`` header (when
present) is not this server is refused with 403 (a cross-site page cannot steer a run on
loopback). Actions are POST only (405 otherwise), with ``Content-Type: application/json``
(415 otherwise); a note the loop would refuse (``elps.live.command_refusal``: longer than 500
characters, control characters) is a 400 with the reason and never reaches the run.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import hmac
import json
import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketDisconnect

from elps.errors import InputError
from elps.live import OPS, command_refusal
from elps.monitor.launch import is_loopback
from elps.monitor.sources import LiveSource, ReviewSource, clean_json

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).with_name("static")
TOKEN_HEADER = "x-elps-token"
CLIENT_QUEUE_MESSAGES = 64
"""Updates queued for one page; a page that falls this far behind gets a fresh snapshot
instead (a slow browser costs the server a bounded amount of memory)."""
MAX_BODY_BYTES = 16384
"""Largest action body read, bytes (a 500-character note in JSON is well below)."""

# Where the page may load from and connect to: this server only ('self' covers its websocket).
PAGE_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' data:; connect-src 'self'; "
        "frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-store",
}


class BindError(InputError):
    """The server could not listen where asked (a port in use, an address not on this
    machine): one line."""


@dataclass(frozen=True)
class Access:
    """Who may use the server: ``token`` (None on loopback: no token needed), and on
    loopback the ``host:port`` names the Host header may carry."""

    token: str | None
    loopback_hosts: frozenset[str] = frozenset()

    def token_ok(self, given: str | None) -> bool:
        """Whether ``given`` is the token (always, when there is none)."""
        if self.token is None:
            return True
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())

    def host_ok(self, host: str | None) -> bool:
        """Whether the Host header names this server (checked on loopback only)."""
        return not self.loopback_hosts or (host or "").lower() in self.loopback_hosts


def loopback_names(port: int) -> frozenset[str]:
    """The Host headers a browser sends for this machine's loopback at ``port``."""
    return frozenset(f"{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]"))


class _Hub:
    """The pages connected now, each with its bounded queue of updates (JSON text)."""

    RESYNC = object()

    def __init__(self) -> None:
        self.queues: set[asyncio.Queue] = set()

    def add(self) -> asyncio.Queue:
        queue: asyncio.Queue = asyncio.Queue(CLIENT_QUEUE_MESSAGES)
        self.queues.add(queue)
        return queue

    def publish(self, item: object) -> None:
        for queue in self.queues:
            if queue.full():  # a page that cannot keep up starts again from a snapshot
                while not queue.empty():
                    queue.get_nowait()
                item_for_it = self.RESYNC
            else:
                item_for_it = item
            queue.put_nowait(item_for_it)


class _Guard:
    """ASGI middleware: token, Host and Origin checks before any route (module docstring).
    ``/static`` is public (the package's own files, no run data)."""

    def __init__(self, app: ASGIApp, access: Access) -> None:
        self.app = app
        self.access = access

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
        path = scope["path"]
        why = None
        if not self.access.host_ok(headers.get("host")):
            why = "the Host header does not name this server's loopback address"
        elif not path.startswith("/static/"):
            query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            given = headers.get(TOKEN_HEADER) or (query.get("token") or [None])[0]
            if not self.access.token_ok(given):
                why = "missing or wrong token (use the URL the monitor printed)"
        if why is None and (scope["type"] == "websocket" or scope.get("method") != "GET"):
            origin = headers.get("origin")
            if origin is not None and origin.lower() != f"http://{headers.get('host', '')}".lower():
                why = f"cross-origin request from {origin[:80]} refused"
        if why is None:
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})
            return
        response = JSONResponse({"error": why}, status_code=403)
        await response(scope, receive, send)


def _refusal(status: int, why: str) -> JSONResponse:
    return JSONResponse({"error": why}, status_code=status)


def create_app(source: LiveSource | ReviewSource, access: Access) -> Starlette:
    """The ASGI application serving ``source`` to the pages that ``access`` lets in."""
    hub = _Hub()

    async def page(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "index.html", headers=PAGE_HEADERS)

    async def websocket(ws: WebSocket) -> None:
        await ws.accept()
        queue = hub.add()

        async def pump() -> None:
            await ws.send_text(json.dumps(clean_json(source.snapshot())))
            while True:
                item = await queue.get()
                if item is _Hub.RESYNC:
                    item = json.dumps(clean_json(source.snapshot()))
                await ws.send_text(item)

        sender = asyncio.create_task(pump())
        try:
            while True:
                message = await ws.receive()
                if message["type"] == "websocket.disconnect":
                    break
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            sender.cancel()
            hub.queues.discard(queue)

    async def action(request: Request) -> Response:
        op = request.path_params["op"]
        if op not in OPS:
            return _refusal(404, f"unknown action {op[:40]!r}; expected one of {', '.join(OPS)}")
        content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if content_type != "application/json":
            return _refusal(415, "expected a JSON body (Content-Type: application/json)")
        body = await request.body()
        if len(body) > MAX_BODY_BYTES:
            return _refusal(400, f"body of {len(body)} bytes; at most {MAX_BODY_BYTES}")
        try:
            data = json.loads(body or b"{}")
        except ValueError:
            return _refusal(400, "body is not valid JSON")
        note = data.get("note", "") if isinstance(data, dict) else None
        if not isinstance(note, str):
            return _refusal(400, 'expected a JSON object {"note": "text"}')
        if op == "mark" and not note.strip():
            return _refusal(400, "a mark needs a note (what happened)")
        why = command_refusal(op, note)
        if why is not None:
            return _refusal(400, why)
        client = f"http {request.client.host}:{request.client.port}" if request.client else "http"
        try:
            command_id = source.send(op, note, client)
        except InputError as exc:
            return _refusal(409, str(exc))
        log.info("operator action %s from %s (id %s)", op, client, command_id)
        return JSONResponse({"id": command_id, "op": op})

    async def frame(request: Request) -> Response:
        if not isinstance(source, ReviewSource):
            return _refusal(404, "frames by time are for review mode; live frames come on /ws")
        try:
            t_s = float(request.query_params.get("t", "nan"))
        except ValueError:
            t_s = float("nan")
        if t_s != t_s:
            return _refusal(400, "expected ?t=SECONDS, a number")
        try:
            found = await asyncio.to_thread(source.frame_at, t_s)
        except InputError as exc:
            return _refusal(404, str(exc))
        return JSONResponse(clean_json(found))

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette):
        if isinstance(source, LiveSource):
            loop = asyncio.get_running_loop()

            def forward(update: dict) -> None:  # on the feed thread: serialise there, once
                item = (
                    _Hub.RESYNC
                    if update.get("type") == "snapshot"
                    else json.dumps(clean_json(update))
                )
                loop.call_soon_threadsafe(hub.publish, item)

            source.start(forward)
        try:
            yield
        finally:
            if isinstance(source, LiveSource):
                source.stop()

    app = Starlette(
        routes=[
            Route("/", page, methods=["GET"]),
            WebSocketRoute("/ws", websocket),
            Route("/api/action/{op}", action, methods=["POST"]),
            Route("/api/frame", frame, methods=["GET"]),
            Mount("/static", StaticFiles(directory=STATIC_DIR), name="static"),
        ],
        lifespan=lifespan,
    )
    app.add_middleware(_Guard, access=access)
    app.state.hub = hub
    return app


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (port 0: a free one); BindError with one line
    if the port is in use, the address is not this machine's or does not resolve."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise BindError(
            f"{host}: cannot resolve the address to listen on ({exc.strerror})"
        ) from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
        sock.listen(64)
    except OSError as exc:
        sock.close()
        where = f"{host}:{port}"
        if exc.errno == errno.EADDRINUSE:
            raise BindError(
                f"{where}: port {port} is in use; choose another, or 0 for a free one"
            ) from None
        if exc.errno == errno.EADDRNOTAVAIL:
            raise BindError(
                f"{where}: not an address of this machine; expected a local address"
            ) from None
        if exc.errno == errno.EACCES:
            raise BindError(f"{where}: not permitted (ports below 1024 need privileges)") from None
        raise BindError(f"{where}: cannot listen there ({exc.strerror})") from None
    return sock


def url_of(sock: socket.socket, token: str | None) -> str:
    """The page's URL for a bound socket (with the token when there is one)."""
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


def serve(
    source: LiveSource | ReviewSource,
    sock: socket.socket,
    token: str | None,
    on_ready: Callable[[str], Any] = lambda url: None,
) -> None:
    """Serve ``source`` on the bound ``sock`` until SIGINT/SIGTERM. ``on_ready(url)`` is
    called once the server listens."""
    import uvicorn

    host, port = sock.getsockname()[:2]
    access = Access(token, loopback_names(port) if is_loopback(host) else frozenset())
    config = uvicorn.Config(
        create_app(source, access),
        log_level="warning",
        access_log=False,
        ws="auto",
        lifespan="on",
        timeout_graceful_shutdown=2,
    )
    server = uvicorn.Server(config)
    url = url_of(sock, token)

    async def main() -> None:
        task = asyncio.create_task(server.serve(sockets=[sock]))
        while not server.started and not task.done():
            await asyncio.sleep(0.02)
        if server.started:
            on_ready(url)
        await task

    asyncio.run(main())
