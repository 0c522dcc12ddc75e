"""The view's HTTP server: the page, its frames as server-sent events, the history (``docs/view.md``).

:class:`ViewServer` runs aiohttp on its own thread and event loop, beside the daemon's own
threads: nothing here runs on the detection cycle.  :meth:`ViewServer.publish` (called by
whoever makes frames, never the cycle) serialises a frame once and hands the text to the
loop.  Each browser has a one-frame slot: a newer frame replaces one it has not been sent
yet (counted as ``view_frames_dropped``), so a slow or stalled browser costs one frame of
memory and never slows anyone else, let alone the cycle.  The history for the time slider is
bounded in bytes and drops its oldest frames.

Read-only by construction: the only routes are GETs of the page, the frames and the history.
On a loopback bind (the default) it answers only requests whose ``Host`` is a loopback name
(a page elsewhere cannot reach it by DNS rebinding); a non-loopback bind needs ``[view]
token``, and then every request for data (``/events``, ``/api/*``) must carry it (``?token=``
or ``Authorization: Bearer``); the page and its assets, the same for everyone, need none.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import threading
from collections import deque
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

from aiohttp import web

from gcs.config import http_bind, is_loopback
from gcs.counters import Counters
from gcs.errors import ConfigError, ViewError

_log = logging.getLogger("gcs.view")

STATIC_DIR = Path(__file__).resolve().parent / "static"
KEEPALIVE_S = 15.0
_LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1"}


class _Client:
    __slots__ = ("event", "latest", "sent")

    def __init__(self) -> None:
        self.event = asyncio.Event()
        self.latest: bytes | None = None
        self.sent = 0


class ViewServer:
    """Serves the page and the frames (see the module docstring); a context manager."""

    def __init__(self, bind: str, *, token: str = "", tile_url: str = "", history_mb: float = 200.0,
                 counters: Counters | None = None, static_dir: Path = STATIC_DIR) -> None:
        try:
            self.host, self.port = http_bind(bind, "--http", "command line")
        except ConfigError as exc:
            raise ViewError("serving the view", exc.problem) from None
        self.loopback = is_loopback(self.host)
        if not self.loopback and len(token) < 16:  # [view] is checked before; this is the last line of defence
            raise ViewError(f"serving the view on {bind}", "a non-loopback bind needs [view] token (16+ characters)")
        self.token = token
        self.counters = counters if counters is not None else Counters()
        self.static_dir = static_dir
        self.history_bytes_max = int(history_mb * 1e6)
        # a {s} subdomain placeholder (a, b, c) becomes the CSP's wildcard subdomain
        self._tile_origin = "" if not tile_url else "{0.scheme}://{0.netloc}".format(urlsplit(tile_url)).replace(
            "{s}", "*")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._closing = False
        self._clients: set[_Client] = set()
        self._latest: bytes | None = None
        self._history: deque[tuple[float, bytes]] = deque()
        self._history_first = 0  # the index of the history's oldest frame (indices never shift)
        self._history_bytes = 0
        self.frames = 0
        self.dropped = 0  # frames replaced in a browser's slot before it was sent them

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> ViewServer:
        if self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._serve, name="view-http", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            self._thread.join(2.0)
            self._thread = None
            raise ViewError(f"serving the view on {self.host}:{self.port}", str(self._error)) from self._error
        _log.info("view: %s", self.url)
        return self

    def stop(self) -> None:
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        asyncio.run_coroutine_threadsafe(self._shutdown(), loop)
        thread.join(10.0)
        self._thread = self._loop = None

    def __enter__(self) -> ViewServer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    @property
    def clients(self) -> int:
        return len(self._clients)

    # -- frames in (any thread) -------------------------------------------------------------
    def publish(self, frame: dict[str, Any]) -> None:
        """Serve ``frame`` as the latest one (serialised here, on the caller's thread)."""
        text = json.dumps(frame, separators=(",", ":")).encode()
        loop = self._loop
        if loop is not None and not self._closing:
            loop.call_soon_threadsafe(self._on_frame, float(frame.get("time") or 0.0), text)

    def _on_frame(self, time_s: float, text: bytes) -> None:
        self.frames += 1
        self._latest = text
        self._history.append((time_s, text))
        self._history_bytes += len(text)
        while self._history_bytes > self.history_bytes_max and len(self._history) > 1:
            _, old = self._history.popleft()
            self._history_bytes -= len(old)
            self._history_first += 1
        for c in self._clients:
            if c.latest is not None:
                self.dropped += 1
                self.counters.count("view_frames_dropped")
            c.latest = text
            c.event.set()

    # -- the loop's thread ------------------------------------------------------------------
    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._open())
        except BaseException as exc:  # OSError: address in use, cannot assign: reported by start()
            self._error = exc
            self._ready.set()
            loop.close()
            self._loop = None
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    async def _open(self) -> None:
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/events", self._events)
        app.router.add_get("/api/frame", self._frame)
        app.router.add_get("/api/history", self._history_times)
        app.router.add_static("/static/", self.static_dir, show_index=False, follow_symlinks=False)
        runner = web.AppRunner(app, handle_signals=False, access_log=None, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, self.host, self.port)
        try:
            await site.start()
        except BaseException:
            await runner.cleanup()
            raise
        self._runner = runner
        if self.port == 0:
            server = getattr(site, "_server", None)
            sockets = getattr(server, "sockets", None) or []
            if sockets:
                self.port = int(sockets[0].getsockname()[1])

    async def _shutdown(self) -> None:
        self._closing = True
        for c in self._clients:
            c.event.set()
        if self._runner is not None:
            await self._runner.cleanup()
        loop = asyncio.get_running_loop()
        loop.stop()

    @web.middleware
    async def _guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        if request.method not in ("GET", "HEAD"):
            raise web.HTTPMethodNotAllowed(request.method, ["GET", "HEAD"], text="the view is read-only\n")
        if self.loopback:
            host = (request.url.host or "").strip("[]")  # from the Host header, without its port
            if host not in _LOOPBACK_NAMES and host != self.host:
                self.counters.problem("view_refused", f"view: refused a request for Host {request.host!r} "
                                      "(a loopback view answers loopback names only)")
                raise web.HTTPForbidden(text="this view answers loopback names only\n")
        if self.token and (request.path == "/events" or request.path.startswith("/api/")):
            # The page and its assets are the same for everyone and carry no data (and the page must
            # load to pass its own ?token= on); the frames need the token.
            given = request.query.get("token", "")
            auth = request.headers.get("Authorization", "")
            if auth.startswith("Bearer "):
                given = auth[7:]
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                self.counters.problem("view_refused", f"view: refused {request.path} from {request.remote}: "
                                      "no or a wrong token")
                raise web.HTTPUnauthorized(text="a token is needed: open the URL gcs printed (…/?token=…)\n")
        response: web.StreamResponse = await handler(request)
        response.headers.setdefault("Cache-Control", "no-cache")
        csp_img = "'self' data:" + (f" {self._tile_origin}" if self._tile_origin else "")
        response.headers["Content-Security-Policy"] = (f"default-src 'self'; img-src {csp_img}; "
                                                       "connect-src 'self'; style-src 'self' 'unsafe-inline'")
        response.headers["X-Content-Type-Options"] = "nosniff"
        return response

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(self.static_dir / "index.html")

    async def _frame(self, request: web.Request) -> web.Response:
        i = request.query.get("i")
        if i is None:
            if self._latest is None:
                raise web.HTTPNotFound(text="no frame yet\n")
            return web.Response(body=self._latest, content_type="application/json")
        try:
            k = int(i) - self._history_first
        except ValueError:
            raise web.HTTPBadRequest(text=f"i must be an integer, got {i!r}\n") from None
        if not 0 <= k < len(self._history):
            raise web.HTTPNotFound(text=f"no frame {i} (the history holds {self._history_first}.."
                                   f"{self._history_first + len(self._history) - 1})\n")
        return web.Response(body=self._history[k][1], content_type="application/json")

    async def _history_times(self, request: web.Request) -> web.Response:
        return web.json_response({"first": self._history_first, "times": [t for t, _ in self._history]})

    async def _events(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache",
                                           "X-Accel-Buffering": "no"})
        await resp.prepare(request)
        client = _Client()
        client.latest = self._latest
        if client.latest is not None:
            client.event.set()
        self._clients.add(client)
        try:
            while not self._closing:
                try:
                    await asyncio.wait_for(client.event.wait(), KEEPALIVE_S)
                except TimeoutError:
                    await resp.write(b": keep-alive\n\n")
                    continue
                client.event.clear()
                text, client.latest = client.latest, None
                if text is None:
                    continue
                await resp.write(b"event: frame\ndata: " + text + b"\n\n")  # waits while this browser is full
                client.sent += 1
        except (ConnectionResetError, ConnectionError):
            pass
        finally:
            self._clients.discard(client)
        return resp
