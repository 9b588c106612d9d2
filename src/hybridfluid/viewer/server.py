"""The viewer's server: one aiohttp app on one port for the page, its files and the
WebSocket (protocol: :mod:`hybridfluid.viewer.protocol`).

Security, as Jupyter does it (the server steers a process on the user's machine, so any web
page the user visits must not be able to reach it):

* a random token (:func:`secrets.token_urlsafe`), for ``hybridfluid view`` this user's, kept
  across restarts in a file only they can read (:func:`user_token`: 0600 in a 0700 folder,
  as the printed URL is theirs only), so that a page left open reconnects to a restarted
  viewer on the same port instead of meeting 403; ``--new-token`` replaces it. ``GET
  /?token=T`` sets the
  ``hf_token_PORT`` cookie (HttpOnly, SameSite=Strict, Path=/; named after the port, so that
  two viewers on one host do not log each other out) and redirects to ``/``; every request
  without the right cookie or ``?token=`` gets 403 (compared with
  :func:`hmac.compare_digest`, in constant time);
* the browser is opened on a redirect file (mode 0600, in a private temporary folder), not
  on the URL: a command line is readable by every local user (``/proc/PID/cmdline``), a
  0600 file only by its owner (as Jupyter does);
* the WebSocket ``/ws`` is refused unless its ``Origin`` is the page's own
  (``http://<Host header>``): a foreign page cannot open it even with the cookie;
* bound to loopback, the ``Host`` header must name the bound host, ``localhost``,
  ``127.0.0.1`` or ``::1`` (a DNS-rebinding page sends its own name);
* files are served only from the static folder: a path with ``..``, ``.`` or empty
  segments, a backslash or a NUL is refused before the file system is asked.

HTTP connections that have not sent a whole request within :data:`HTTP_IDLE_TIMEOUT_S` are
closed, and a malformed request is logged as one line (no traceback).

Per WebSocket client: a receive loop that never waits for the simulation (each text message
goes through :func:`~hybridfluid.viewer.protocol.parse_client_message`; a refused one gets an
``error`` event and the loop carries on; a command is queued on the runner, and its ``ack``
or ``error`` is sent when the runner has applied it, so the loop goes on reading, and
aiohttp's heartbeat is answered, whatever the simulation does; it yields to the event loop
after every message; messages beyond :data:`RATE_PER_S` a second, after a burst of
:data:`RATE_BURST`, get an ``error`` and are dropped) and one sender task, the only writer of
that socket: it sends
the client's queued events in order, then the newest frame of its colour mode, skipping any
it missed (latest-wins), at most ``max_fps`` frames a second. The socket's unsent-data low
mark is set (``TCP_NOTSENT_LOWAT``) so that frames wait in the runner, where newer ones
replace them, not in a kernel buffer.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import errno
import functools
import hmac
import html
import ipaddress
import json
import logging
import os
import secrets
import signal
import socket
import sys
import tempfile
import threading
import time
import webbrowser
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

from aiohttp import WSMsgType, web
from aiohttp.http_exceptions import HttpProcessingError

from ..params import ParamError, spec_dicts
from ..scenes import SceneError, builtin_scene_names
from . import protocol
from .runner import DEFAULT_COLOUR_MODE, DEFAULT_RECORD_DIR, RunnerStoppedError, SimRunner

__all__ = [
    "COOKIE_NAME",
    "STATIC_DIR",
    "ServerThread",
    "ViewerError",
    "ViewerServer",
    "make_app",
    "serve",
]

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).parent / "static"
"""The page's files: index.html, app.js, vendor/ (served under /static/, index.html at /)."""
COOKIE_NAME = "hf_token"
"""The login cookie's name before the port: ``hf_token_8765`` (:func:`cookie_name`)."""
DEFAULT_PORT = 8765
PORT_TRIES = 21
"""Ports tried from the one asked for: P, P+1, ..., P+20."""
STATUS_INTERVAL_S = 0.25
"""Status events go to every client this often (4 Hz)."""
MAX_FPS = 60.0
"""The most frames a second sent to one client: a display shows no more."""
MAX_PENDING_EVENTS = 1000
"""A client with this many events unsent (it stopped reading) is disconnected."""
READ_PAUSE_EVENTS = 200
"""A client with this many replies unsent is not read from until its sender has sent half of
them: one that sends faster than it reads is slowed down (TCP's own back-pressure), not
dropped, and its replies never pile up to MAX_PENDING_EVENTS."""
WS_MAX_MSG_SIZE = 4 * protocol.MAX_MESSAGE_BYTES
"""WebSocket messages above this are cut off by aiohttp (close code 1009); those between
MAX_MESSAGE_BYTES and this get an error event from parse_client_message."""
NOTSENT_LOWAT = 16 * 1024
"""Unsent bytes the kernel may hold per socket before the sender task waits."""
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
CLOSE_TIMEOUT_S = 2.0
"""How long a WebSocket's closing handshake may take before the connection is cut."""
RATE_PER_S = 200.0
"""Messages a second one client may send, on average (the page sends ~60 pushes a second
while the mouse hovers, and a slider ~60 changes a second while dragged)."""
RATE_BURST = 400
"""Messages one client may send at once, above the rate, before it gets errors."""
HTTP_IDLE_TIMEOUT_S = 15.0
"""A connection that has not sent a whole HTTP request for this long is closed (aiohttp's
keep-alive timeout, which also runs from the connection's start; the default is an hour)."""
STOP_TIMEOUT_S = 5.0
"""How long shutdown waits for the simulation thread's current batch (a first step that
compiles the kernels can take longer; the thread is a daemon and does not hold the exit)."""

_SERVER_KEY = web.AppKey("viewer", object)
_Pending = concurrent.futures.Future
"""What a handler returns for a command the runner applies: its reply waits for it."""
_JS_TYPES = {".js": "text/javascript", ".mjs": "text/javascript", ".wasm": "application/wasm"}


class ViewerError(Exception):
    """The server cannot start (no free port, a host it cannot bind): one line for the
    user."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _same(given: str | None, token: str) -> bool:
    """Constant-time comparison of a token given by a request with the server's."""
    if not given:
        return False
    return hmac.compare_digest(given.encode("utf-8", "replace"), token.encode("utf-8"))


def _host_name(host_header: str) -> str | None:
    """The name part of a Host header (``[::1]:8765`` -> ``::1``); None if malformed."""
    if not host_header:
        return None
    if host_header.startswith("["):
        end = host_header.find("]")
        if end < 0:
            return None
        rest = host_header[end + 1 :]
        if rest and not (rest.startswith(":") and rest[1:].isdigit()):
            return None
        return host_header[1:end].lower()
    name, sep, port = host_header.rpartition(":")
    if not sep:
        return host_header.lower()
    if not port.isdigit() or ":" in name:
        return None
    return name.lower()


def cookie_name(port: int | None) -> str:
    """The login cookie of the viewer on ``port``: one per port, so that two viewers on one
    host (cookies are per host, not per port) keep their own."""
    return f"{COOKIE_NAME}_{port}"


class _TokenBucket:
    """A rate limit: ``rate`` events a second on average, ``burst`` at once."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, float(burst)
        self.tokens = float(burst)
        self.at = time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class _OneLineHttpErrors(logging.Filter):
    """aiohttp logs a malformed HTTP request with its traceback; make it one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, HttpProcessingError):
            what = " ".join(str(exc.message).split())  # aiohttp's message has line breaks
            record.msg = f"viewer: malformed HTTP request ({record.getMessage()}): {what}"
            record.args = None
            record.exc_info = record.exc_text = None
            if record.levelno > logging.WARNING:  # the client's fault, not the server's
                record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


_http_log = logging.getLogger(__name__ + ".http")
_http_log.addFilter(_OneLineHttpErrors())


def _forbidden(why: str) -> web.Response:
    return web.Response(
        status=403,
        text=f"403 Forbidden: {why}. Open the URL that 'hybridfluid view' printed "
        f"(it ends with ?token=...).\n",
    )


class _Client:
    """One WebSocket client: its colour mode, its ordered events, its sender's wake-up."""

    def __init__(self, ws: web.WebSocketResponse, request: web.Request) -> None:
        self.ws = ws
        self.peer = request.remote or "?"
        self._transport = request.transport
        self.mode = DEFAULT_COLOUR_MODE
        self.events: collections.deque[str] = collections.deque()
        self.wake = asyncio.Event()
        self.room = asyncio.Event()  # set while its events are few enough to read on
        self.room.set()
        self.welcomed = False
        self.last_sent: tuple[str, int] | None = None
        self.sender: asyncio.Task | None = None
        self.bucket = _TokenBucket(RATE_PER_S, RATE_BURST)

    def send_event(self, text: str) -> None:
        """Queue an event for the sender task (never blocks)."""
        if len(self.events) >= MAX_PENDING_EVENTS:
            # it stopped reading long ago: drop it rather than hold its backlog forever
            if self.sender is not None:
                self.sender.cancel()
            return
        self.events.append(text)
        if len(self.events) >= READ_PAUSE_EVENTS:
            self.room.clear()
        self.wake.set()

    def sent_one(self) -> None:
        """The sender took an event off the queue: reading may go on below half the mark."""
        if len(self.events) <= READ_PAUSE_EVENTS // 2:
            self.room.set()

    async def close(self, *, code: int, message: bytes) -> None:
        """Close the socket; a client that does not answer the closing handshake within
        CLOSE_TIMEOUT_S (it stopped reading) has its connection cut instead."""
        try:
            await asyncio.wait_for(self.ws.close(code=code, message=message), CLOSE_TIMEOUT_S)
        except (TimeoutError, ConnectionError, RuntimeError):
            if self._transport is not None:
                self._transport.abort()


class ViewerServer:
    """The viewer's web app around a :class:`SimRunner`, and its socket.

    ``ViewerServer(runner, *, token=None, static_dir=STATIC_DIR, host="127.0.0.1",
    max_fps=MAX_FPS)``: ``token`` defaults to a fresh random one. ``await start(port=P)``
    binds (trying P..P+20 when taken; ``port=0``: any free port), attaches to the runner
    and starts it running; ``await close()`` closes every WebSocket, frees the port and
    stops the runner's thread. :attr:`app` is the aiohttp application (:func:`make_app`).
    """

    def __init__(
        self,
        runner: SimRunner,
        *,
        token: str | None = None,
        static_dir: Path | str = STATIC_DIR,
        host: str = "127.0.0.1",
        max_fps: float = MAX_FPS,
    ) -> None:
        self.runner = runner
        self.token = token or secrets.token_urlsafe(32)
        self.static_dir = Path(static_dir).resolve()
        self.host = host
        self.max_fps = max_fps
        self.port: int | None = None
        self.clients: set[_Client] = set()
        self._scene_names = builtin_scene_names()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._app_runner: web.AppRunner | None = None
        self._status_task: asyncio.Task | None = None
        self._sockets: set[_Client] = set()
        """Every open WebSocket, welcomed or not (closed on shutdown)."""
        self._welcome_cache: tuple[tuple[Any, ...], str] | None = None
        self._specs = spec_dicts()
        self._handlers: dict[str, Callable[[_Client, dict[str, Any]], _Pending | None]] = {
            "hello": self._on_hello,
            "set_params": self._on_set_params,
            "control": self._on_control,
            "push": self._on_push,
            "load_scene": self._on_load_scene,
            "fit": self._on_fit,
            "view": self._on_view,
            "record": self._on_record,
            "ping": self._on_ping,
        }
        """Each client message type (:data:`protocol.COMMANDS
        <hybridfluid.viewer.protocol.COMMANDS>`) and its handler: ``handler(client,
        request)`` returns the runner's Future for a command the runner applies, None for
        one answered here."""
        self.app = self._make_app()

    # --- URLs -------------------------------------------------------------------------------

    @property
    def origin(self) -> str:
        """``http://host:port`` of the bound socket (IPv6 hosts in brackets)."""
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    @property
    def url(self) -> str:
        """The URL to open: the page, with the token."""
        return f"{self.origin}/?token={self.token}"

    @property
    def cookie_name(self) -> str:
        """The login cookie of this viewer (:func:`cookie_name` of its port)."""
        return cookie_name(self.port)

    # --- app ----------------------------------------------------------------------------

    def _make_app(self) -> web.Application:
        app = web.Application(middlewares=[self._security])
        app[_SERVER_KEY] = self
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/static/{path:.*}", self._static)
        app.on_response_prepare.append(self._headers)
        app.on_startup.append(self._on_startup)
        app.on_shutdown.append(self._on_shutdown)
        app.on_cleanup.append(self._on_cleanup)
        return app

    def _allowed_host(self, request: web.Request) -> bool:
        if not is_loopback(self.host):
            return True  # reachable under any name: the token alone guards it
        name = _host_name(request.host)
        return name is not None and name in {self.host.lower(), *LOOPBACK_NAMES}

    @web.middleware
    async def _security(self, request: web.Request, handler: Callable) -> web.StreamResponse:
        """Host check, then token (query or cookie); ``GET /?token=T`` logs in."""
        if not self._allowed_host(request):
            return _forbidden(f"unexpected Host header {request.host!r}")
        query_token = request.query.get("token")
        if query_token is not None:
            if not _same(query_token, self.token):
                return _forbidden("wrong token")
            if request.path == "/":
                # logged in: the page without the token, its other query parameters kept
                # (?look=surface)
                rest = urlencode([(k, v) for k, v in request.query.items() if k != "token"])
                location = f"/?{rest}" if rest else "/"
                response = web.Response(status=303, headers={"Location": location})
                response.set_cookie(
                    self.cookie_name, self.token, httponly=True, samesite="Strict", path="/"
                )
                return response
            return await handler(request)
        if not _same(request.cookies.get(self.cookie_name), self.token):
            return _forbidden("no valid token")
        return await handler(request)

    @staticmethod
    async def _headers(request: web.Request, response: web.StreamResponse) -> None:
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        response.headers.setdefault("X-Frame-Options", "DENY")
        response.headers.setdefault("Cache-Control", "no-cache")

    def _file(self, relative: str) -> Path | None:
        """The file at ``relative`` inside the static folder, or None: a path with '..',
        '.', empty or hidden segments, a backslash or a NUL is refused without a look at
        the disk, and the resolved file must lie inside the folder."""
        if not relative or "\\" in relative or "\x00" in relative:
            return None
        parts = relative.split("/")
        if any(part in ("", ".", "..") or part.startswith(".") for part in parts):
            return None
        path = self.static_dir.joinpath(*parts)
        try:
            if not path.resolve().is_relative_to(self.static_dir) or not path.is_file():
                return None
        except OSError:
            return None
        return path

    def _serve_file(self, path: Path | None) -> web.StreamResponse:
        if path is None:
            raise web.HTTPNotFound(text="404 Not Found\n")
        headers = {}
        if path.suffix in _JS_TYPES:
            headers["Content-Type"] = _JS_TYPES[path.suffix]
        return web.FileResponse(path, headers=headers)

    async def _index(self, request: web.Request) -> web.StreamResponse:
        path = self._file("index.html")
        if path is None:
            raise web.HTTPNotFound(
                text=f"404: the viewer page is not installed ({self.static_dir / 'index.html'} "
                f"is missing)\n"
            )
        return self._serve_file(path)

    async def _static(self, request: web.Request) -> web.StreamResponse:
        return self._serve_file(self._file(request.match_info["path"]))

    # --- WebSocket --------------------------------------------------------------------------

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin != f"http://{request.host}":
            return _forbidden(f"WebSocket from a foreign origin {origin!r}")
        ws = web.WebSocketResponse(
            max_msg_size=WS_MAX_MSG_SIZE,
            compress=False,  # frames are quantised numbers: deflate costs more than it saves
            heartbeat=30.0,
            timeout=CLOSE_TIMEOUT_S,
            writer_limit=65536,
        )
        await ws.prepare(request)
        _limit_unsent(request)
        client = _Client(ws, request)
        client.sender = asyncio.create_task(self._sender(client))
        self._sockets.add(client)
        try:
            await self._receive(client)
        finally:
            self._sockets.discard(client)
            self.clients.discard(client)
            client.sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await client.sender
            self._update_modes()
            if not ws.closed:
                await client.close(code=1000, message=b"")
        return ws

    async def _receive(self, client: _Client) -> None:
        async for msg in client.ws:
            if msg.type == WSMsgType.TEXT:
                data: str | bytes = msg.data
            elif msg.type == WSMsgType.BINARY:
                data = msg.data
            else:  # ERROR (e.g. a message over max_msg_size): aiohttp closes the socket
                break
            self._on_message(client, data)
            # a burst of queued messages would otherwise be read without a pause, and the
            # sender (pongs, acks, frames) and the other clients would wait for its end
            await asyncio.sleep(0)
            if not client.room.is_set():
                await client.room.wait()  # its replies first: it reads slower than it sends

    def _on_message(self, client: _Client, data: str | bytes) -> None:
        """One client message: refused with an error event, answered at once, or queued on
        the runner with its reply sent when the runner has applied it. Never waits."""
        if not client.bucket.take():
            client.send_event(
                protocol.error_event(
                    f"too many messages: at most {RATE_PER_S:g} a second (bursts of "
                    f"{RATE_BURST}); this one was dropped",
                    _ref_of(data),
                )
            )
            return
        try:
            request = protocol.parse_client_message(data, scene_names=self._scene_names)
        except protocol.ProtocolError as exc:
            client.send_event(protocol.error_event(str(exc), _ref_of(data)))
            return
        ref = request["id"]
        if not client.welcomed and request["type"] != "hello":
            client.send_event(
                protocol.error_event(
                    f"the first message must be hello {{version: "
                    f"{protocol.PROTOCOL_VERSION}}}, not {request['type']}",
                    ref,
                )
            )
            return
        try:
            pending = self._handle(client, request)
        except Exception as exc:  # noqa: BLE001 - every failure becomes the client's error reply
            self._reply(client, request["type"], ref, exc)
            return
        if pending is None:
            self._reply(client, request["type"], ref, None)
        else:
            done = asyncio.wrap_future(pending)
            done.add_done_callback(
                functools.partial(self._reply_when_done, client, request["type"], ref)
            )

    def _reply_when_done(self, client: _Client, kind: str, ref: Any, done: asyncio.Future) -> None:
        if not done.cancelled():
            self._reply(client, kind, ref, done.exception())

    @staticmethod
    def _reply(client: _Client, kind: str, ref: Any, exc: BaseException | None) -> None:
        """``ack`` (messages with an id) or the ``error`` that says why it failed."""
        if exc is None:
            if ref is not None:
                client.send_event(protocol.event("ack", ref=ref))
        elif isinstance(exc, ParamError | SceneError | ValueError | RunnerStoppedError):
            client.send_event(protocol.error_event(str(exc), ref))
        else:  # a bug: say so, keep serving
            log.error("viewer: handling %s failed", kind, exc_info=exc)
            client.send_event(protocol.error_event(f"internal error: {exc!r}", ref))

    def _welcome(self) -> str:
        """The ``welcome`` event, built once per state of what it says (scene, parameters,
        running, recording): a ``hello`` costs a lookup, not 14 kB of JSON."""
        runner = self.runner
        info = runner.info
        recording = runner.recording_info()
        key = (info, runner.running, *recording.values())
        cached = self._welcome_cache
        if cached is not None and cached[0][0] is info and cached[0][1:] == key[1:]:
            return cached[1]
        text = protocol.event(
            "welcome",
            version=protocol.PROTOCOL_VERSION,
            scene=info["scene"],
            params=info["params"],
            scene_params=info.get("scene_params"),
            start_params=info.get("start_params"),
            specs=self._specs,
            scenes=self._scene_names,
            running=runner.running,
            recording=recording,
            token_required=True,
        )
        self._welcome_cache = (key, text)
        return text

    def _handle(self, client: _Client, request: dict[str, Any]) -> concurrent.futures.Future | None:
        """Carry out one valid message with its handler (:attr:`_handlers`, one per entry of
        :data:`protocol.COMMANDS <hybridfluid.viewer.protocol.COMMANDS>`); returns the
        runner's Future for a command (the reply waits for it), None when it is done (raises
        what the reply should say)."""
        return self._handlers[request["type"]](client, request)

    # --- the handlers, one per client message type ----------------------------------------

    def _on_hello(self, client: _Client, request: dict[str, Any]) -> None:
        client.send_event(self._welcome())
        if not client.welcomed:
            client.welcomed = True
            self.clients.add(client)
            self._update_modes()
            client.wake.set()

    def _on_set_params(self, client: _Client, request: dict[str, Any]) -> _Pending:
        return self.runner.set_params(**request["params"])

    def _on_control(self, client: _Client, request: dict[str, Any]) -> _Pending:
        runner = self.runner
        command = {
            "start": runner.start,
            "pause": runner.pause,
            "step": runner.step_once,
            "reset": runner.reset,
        }[request["action"]]
        return command()

    def _on_push(self, client: _Client, request: dict[str, Any]) -> _Pending:
        # the runner keeps at most MAX_PENDING_PUSHES queued: a newer one drops the oldest
        return self.runner.push(
            origin=request["origin"],
            direction=request["direction"],
            velocity=request["velocity"],
            duration=request["dt"],
        )

    def _on_load_scene(self, client: _Client, request: dict[str, Any]) -> _Pending:
        return self.runner.load_scene(
            request["scene"], particles=request["particles"], params=request["params"]
        )

    def _on_fit(self, client: _Client, request: dict[str, Any]) -> _Pending:
        # the runner emits fit events (measuring, verifying, done) to every client
        return self.runner.fit()

    def _on_view(self, client: _Client, request: dict[str, Any]) -> None:
        client.mode = request["colour_by"]
        client.last_sent = None
        self._update_modes()
        client.wake.set()

    def _on_record(self, client: _Client, request: dict[str, Any]) -> _Pending:
        # the runner emits the recording event (with the file's path) to every client
        runner = self.runner
        return runner.start_recording() if request["action"] == "start" else runner.stop_recording()

    def _on_ping(self, client: _Client, request: dict[str, Any]) -> None:
        client.send_event(protocol.event("pong", t=request["t"]))

    def _update_modes(self) -> None:
        self.runner.set_colour_modes({c.mode for c in self.clients})

    async def _sender(self, client: _Client) -> None:
        """The client's only writer: its events in order, then the newest frame of its
        colour mode if it has not had it, at most ``max_fps`` frames a second."""
        loop = asyncio.get_running_loop()
        interval = 1.0 / self.max_fps if self.max_fps > 0 else 0.0
        next_frame_at = 0.0
        ws = client.ws
        try:
            while True:
                await client.wake.wait()
                client.wake.clear()
                while client.events:
                    text = client.events.popleft()
                    client.sent_one()
                    await ws.send_str(text)
                if not client.welcomed:
                    continue
                latest = self.runner.latest(client.mode)
                if latest is None or client.last_sent == (client.mode, latest[0]):
                    continue
                delay = next_frame_at - loop.time()
                if delay > 0:
                    # too soon after the last frame: wait, then send whatever is newest then
                    await asyncio.sleep(delay)
                    client.wake.set()
                    continue
                await ws.send_bytes(latest[1])
                client.last_sent = (client.mode, latest[0])
                next_frame_at = loop.time() + interval
        except (ConnectionError, RuntimeError) as exc:
            log.debug("client %s gone: %r", client.peer, exc)
        finally:
            client.room.set()  # a receive loop waiting for room goes on, and sees the close
            if not ws.closed:
                # the sender stopped (gone, or too far behind): end the receive loop too
                await client.close(code=1008, message=b"client too far behind")

    # --- runner notifications (in the event loop) ------------------------------------------

    def _on_frame(self, seq: int) -> None:
        for client in self.clients:
            client.wake.set()

    def _on_event(self, text: str) -> None:
        self.broadcast(text)

    def broadcast(self, text: str) -> None:
        """Send an event to every client that said hello."""
        for client in list(self.clients):
            client.send_event(text)

    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(STATUS_INTERVAL_S)
            if self.clients:
                stats = self.runner.stats()
                self.broadcast(protocol.event("status", **stats, clients=len(self.clients)))

    # --- life cycle ---------------------------------------------------------------------

    async def _on_startup(self, app: web.Application) -> None:
        """Attach to the runner, start the status broadcasts, start the simulation."""
        self._loop = asyncio.get_running_loop()
        self.runner.attach(self._loop, on_frame=self._on_frame, on_event=self._on_event)
        self._status_task = asyncio.create_task(self._status_loop())
        await asyncio.wrap_future(self.runner.start())

    async def _on_shutdown(self, app: web.Application) -> None:
        """Close every WebSocket (their handlers then end, and the server can stop)."""
        if self._status_task is not None:
            self._status_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._status_task
            self._status_task = None
        await asyncio.gather(
            *(c.close(code=1001, message=b"server shutting down") for c in self._sockets)
        )

    async def _on_cleanup(self, app: web.Application) -> None:
        """Stop the runner's thread (joined in a worker thread: the loop stays free)."""
        stop = functools.partial(self.runner.stop, timeout=STOP_TIMEOUT_S)
        await asyncio.get_running_loop().run_in_executor(None, stop)

    async def start(self, *, port: int = DEFAULT_PORT, tries: int = PORT_TRIES) -> int:
        """Bind ``host:port``, or the next free port (``tries`` ports in all; ``port=0``:
        any free port), and start the runner. Returns the port. Raises
        :class:`ViewerError` (the runner is stopped then)."""
        app_runner = web.AppRunner(
            self.app,
            handle_signals=False,
            access_log=None,
            shutdown_timeout=5.0,
            keepalive_timeout=HTTP_IDLE_TIMEOUT_S,
            logger=_http_log,
        )
        await app_runner.setup()
        candidates = [0] if port == 0 else list(range(port, min(port + max(tries, 1), 65536)))
        problem = None
        for candidate in candidates:
            site = web.TCPSite(app_runner, self.host, candidate)
            try:
                await site.start()
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    problem = (
                        f"no free port from {port} to {candidates[-1]} on {self.host}; "
                        f"choose another with --port"
                    )
                    continue
                problem = f"cannot listen on {self.host} port {candidate}: {_why(exc)}"
                break
            self._app_runner = app_runner
            self.port = int(app_runner.addresses[0][1])
            return self.port
        await app_runner.cleanup()
        raise ViewerError(problem or f"no port to try from {port}")

    async def close(self) -> None:
        """Close every WebSocket, free the port, stop the runner's thread."""
        if self._app_runner is not None:
            await self._app_runner.cleanup()
            self._app_runner = None


def _ref_of(data: str | bytes) -> Any:
    """The ``id`` of a refused message, where it has a readable one (for the error's ref)."""
    if isinstance(data, str) and len(data) <= protocol.MAX_MESSAGE_BYTES:
        with contextlib.suppress(ValueError, RecursionError):
            msg = json.loads(data)
            if isinstance(msg, dict):
                ref = msg.get("id")
                if isinstance(ref, int | str) and not isinstance(ref, bool) and len(str(ref)) <= 64:
                    return ref
    return None


def _limit_unsent(request: web.Request) -> None:
    """Keep little unsent data in the kernel for this socket (TCP_NOTSENT_LOWAT): the send
    then waits in the sender task, which sends the newest frame when it resumes."""
    transport = request.transport
    sock = transport.get_extra_info("socket") if transport is not None else None
    option = getattr(socket, "TCP_NOTSENT_LOWAT", None)
    if sock is None or option is None:
        return
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.IPPROTO_TCP, option, NOTSENT_LOWAT)


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def make_app(
    runner: SimRunner, *, token: str, static_dir: Path | str = STATIC_DIR, host: str = "127.0.0.1"
) -> web.Application:
    """The aiohttp application of a viewer around ``runner``, for aiohttp's own runners and
    test utilities (:class:`ViewerServer` also binds the port). On startup it attaches to
    the runner and starts it; on cleanup it closes the WebSockets and stops the runner."""
    return ViewerServer(runner, token=token, static_dir=static_dir, host=host).app


# --- the per-user token ------------------------------------------------------------------------

TOKEN_FILE_NAME = "viewer-token"


def token_path() -> Path:
    """Where ``hybridfluid view`` keeps its token: ``$XDG_STATE_HOME/hybridfluid/viewer-token``
    (``~/.local/state/hybridfluid/viewer-token`` by default)."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(Path.home(), ".local", "state")
    return Path(base) / "hybridfluid" / TOKEN_FILE_NAME


def user_token(*, new: bool = False, path: Path | None = None) -> tuple[str, str | None]:
    """The viewer's token for this user, kept across restarts, and a note (None when all is
    well): so that a restarted viewer on the same port takes the open tab back (its cookie
    still holds) instead of stranding it on 403.

    The file (``path``, default :func:`token_path`) is created with a fresh random token,
    mode 0600 in a folder of mode 0700: only this user can read it, as only they could read
    the URL it prints. ``new`` replaces it (the old cookies stop working). A file that other
    users may read or write, a symlink, or a folder that cannot be written is not used: a
    one-off token then, with a note saying why."""
    path = token_path() if path is None else Path(path)
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not new and path.exists():
            info = path.lstat()
            if not path.is_file() or path.is_symlink():
                raise PermissionError(f"{path} is not a plain file")
            if info.st_mode & 0o077 or info.st_uid != os.getuid():
                raise PermissionError(
                    f"{path} may be read or written by other users (mode "
                    f"{info.st_mode & 0o777:o}); remove it, or run with --new-token"
                )
            token = path.read_text(encoding="ascii").strip()
            if len(token) >= 32:
                return token, None
        token = secrets.token_urlsafe(32)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(token + "\n")
        os.replace(tmp, path)
        return token, None
    except (OSError, UnicodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        return secrets.token_urlsafe(32), (
            f"a one-off token (a restart will need the new URL): cannot keep the token in "
            f"{path}: {why}"
        )


# --- the `hybridfluid view` entry point ------------------------------------------------------


def serve(
    scene: Any,
    *,
    host: str = "127.0.0.1",
    port: int = DEFAULT_PORT,
    open_browser: bool = True,
    overrides: dict[str, Any] | None = None,
    token: str | None = None,
    static_dir: Path | str = STATIC_DIR,
    say: Callable[[str], None] | None = None,
    record_dir: Path | str = DEFAULT_RECORD_DIR,
    backend: str = "numba",
    fit: bool | None = None,
    new_token: bool = False,
) -> None:
    """Serve ``scene`` (a name, path or Scene, with ``overrides``) until Ctrl-C or SIGTERM,
    then shut down cleanly (runner thread stopped, sockets closed, port freed, a recording
    in progress finished) and return. The page's Record button writes sessions to
    ``record_dir`` (default ./sessions). ``backend``: the compute backend by name.
    ``fit``: after the kernels are ready, measure the real-time factor and lower the
    particle count to one that keeps up with real time (:meth:`SimRunner.fit`'s rule, never
    raising it); default: when ``overrides`` gives no ``particles`` (the user's count is
    kept).

    ``token``: the access token; default: this user's, kept across restarts in a 0600 file
    (:func:`user_token`; ``new_token`` replaces it), so that a page left open reconnects to
    a restarted viewer on the same port.

    Prints the URL with the token (``say``, default: stdout) and opens it in the browser
    unless ``open_browser`` is false. A scene problem raises SceneError/ParamError (the
    simulation is built before anything binds); a port or host problem, or another setting
    the simulation refuses, ViewerError.
    """
    say = _carry_on(say or (lambda line: print(line, flush=True)))
    try:
        runner = SimRunner(
            scene,
            overrides=overrides,
            record_dir=record_dir,
            backend=backend,
            say=warn,
            fit_on_start="particles" not in (overrides or {}) if fit is None else fit,
        )
    except (SceneError, ParamError):
        raise
    except ValueError as exc:  # a setting the simulation refuses (as 'run' reports it)
        raise ViewerError(str(exc)) from None
    if token is None:  # after the scene is known good: a refused one writes no file
        token, note = user_token(new=new_token)
        if note is not None:
            warn(f"hybridfluid view: note: {note}")
    server = ViewerServer(runner, token=token, static_dir=static_dir, host=host)
    asyncio.run(_serve(server, port=port, open_browser=open_browser, say=say))


def write_open_file(url: str) -> Path:
    """A page that sends the browser to ``url`` (which holds the token), in a new private
    folder (mode 0700) as a file of mode 0600: only this user can read it. ``serve`` opens
    the browser on it and deletes it when the viewer stops."""
    folder = Path(tempfile.mkdtemp(prefix="hybridfluid-view-"))
    path = folder / "open.html"
    href = html.escape(url, quote=True)
    script_url = json.dumps(url).replace("<", "\\u003c")  # no '</script>' inside the script
    page = (
        "<!doctype html>\n<meta charset='utf-8'>\n"
        f"<meta http-equiv='refresh' content='0;url={href}'>\n"
        "<title>Hybrid Fluid</title>\n"
        f"<p>Opening <a href='{href}'>the Hybrid Fluid viewer</a>...</p>\n"
        f"<script>window.location.replace({script_url});</script>\n"
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(page)
    return path


def warn(line: str) -> None:
    """A warning or status line on stderr (stdout has the URL); a closed stderr is no
    reason to stop serving."""
    with contextlib.suppress(OSError, ValueError):
        print(line, file=sys.stderr, flush=True)


def _carry_on(say: Callable[[str], None]) -> Callable[[str], None]:
    """``say`` that survives its reader leaving (``hybridfluid view | head -1``, a closed
    terminal): the viewer goes on serving, its lines go to stderr from then on, and stdout
    points at /dev/null so that the interpreter's final flush does not fail either (that
    BrokenPipeError ended the viewer in its first line, or, later, turned the clean Ctrl-C
    exit into exit 1)."""
    broken = False

    def line(text: str) -> None:
        nonlocal broken
        if not broken:
            try:
                say(text)
                return
            except (BrokenPipeError, ValueError, OSError):
                broken = True
                with contextlib.suppress(OSError, ValueError, AttributeError):
                    devnull = os.open(os.devnull, os.O_WRONLY)
                    os.dup2(devnull, sys.stdout.fileno())
                    os.close(devnull)
        warn(text)

    return line


async def _serve(
    server: ViewerServer, *, port: int, open_browser: bool, say: Callable[[str], None]
) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed: list[int] = []
    opener: Path | None = None

    def on_signal(signum: int) -> None:
        # first Ctrl-C: shut down cleanly; a second one gets Python's default (interrupt)
        for sig in installed:
            loop.remove_signal_handler(sig)
        warn("hybridfluid view: stopping...")
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, on_signal, sig)
                installed.append(sig)
    try:
        bound = await server.start(port=port)
        runner = server.runner
        info = runner.describe()["scene"]
        if bound != port and port != 0:
            warn(f"hybridfluid view: port {port} is taken; using {bound}")
        if not is_loopback(server.host):
            warn(
                f"hybridfluid view: WARNING: listening on {server.host}, reachable from other "
                f"machines (there: http://<this machine>:{bound}/?token=...); anyone with the "
                f"token can steer the simulation, and the connection is not encrypted"
            )
        backend = runner.sim.backend_name
        say(f"hybridfluid view: {info['name']} ({info['n']:,} particles, {backend} backend)")
        say(f"  open {server.url}")
        say("  Ctrl-C to stop")
        if open_browser:
            # the browser gets a 0600 file that redirects to the URL, never the token in its
            # command line (readable by every local user in /proc/PID/cmdline); in a daemon
            # thread: a console browser (no display) would block the loop, and an
            # executor's thread would hold up the exit until it returns
            opener = write_open_file(server.url)
            threading.Thread(target=webbrowser.open, args=(opener.as_uri(),), daemon=True).start()
        await stop.wait()
    finally:
        if opener is not None:
            with contextlib.suppress(OSError):
                opener.unlink()
                opener.parent.rmdir()
        for sig in installed:
            with contextlib.suppress(Exception):
                loop.remove_signal_handler(sig)
        await server.close()
        if not server.runner.stop(timeout=0):
            warn("hybridfluid view: the simulation thread is still busy; exiting anyway")


class ServerThread:
    """A :class:`ViewerServer` running in a thread of its own with its own event loop: for
    scripts and notebooks that keep the Python prompt, and for the tests and benchmarks.

        thread = ServerThread(ViewerServer(SimRunner("dam_break"))).start()
        print(thread.base)   # http://127.0.0.1:PORT
        thread.stop()        # closes the sockets, stops the simulation, frees the port
    """

    def __init__(self, server: ViewerServer) -> None:
        self.server = server
        self.runner = server.runner
        self.loop = asyncio.new_event_loop()
        self.port: int | None = None
        self._started: concurrent.futures.Future = concurrent.futures.Future()
        self._thread = threading.Thread(target=self._run, daemon=True, name="viewer-server")
        self._start_port = 0

    def start(self, port: int = 0, *, timeout: float = 300.0) -> ServerThread:
        """Start serving on ``port`` (0: any free port) and return once it listens; the
        server's own error (e.g. no free port) is raised here."""
        self._start_port = port
        self._thread.start()
        self.port = self._started.result(timeout=timeout)
        return self

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            port = self.loop.run_until_complete(self.server.start(port=self._start_port))
        except BaseException as exc:  # noqa: BLE001 - handed to the thread that called start()
            self._started.set_exception(exc)
            self.loop.close()
            return
        self._started.set_result(port)
        self.loop.run_forever()
        self.loop.close()

    def stop(self) -> None:
        """``await server.close()`` in the server's loop, then end the loop and its thread."""
        if not self.loop.is_closed():
            asyncio.run_coroutine_threadsafe(self.server.close(), self.loop).result(60)
            self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(30)

    @property
    def base(self) -> str:
        """``http://127.0.0.1:PORT``: the page's origin."""
        return f"http://127.0.0.1:{self.port}"
