"""The live page of `vapmodel serve --ui`: static files and rooms on the WebSocket port.

:class:`PageServer` is the stream server (:mod:`vapmodel.serve`) plus two things:

- a plain HTTP GET (no WebSocket upgrade) is answered with the page's packaged static
  files (``vapmodel/ui``: no CDN, no build step), each with a Content-Security-Policy
  that lets the page load and connect to nothing but this server;
- a WebSocket URL with ``?room=NAME&speaker=a|b`` joins a two-device room
  (:mod:`vapmodel.rooms`); any other WebSocket URL is one client's own stream.

The page itself holds no secret, so it is served without the token; every WebSocket
still needs it (the page reads it from its URL's fragment, which browsers never send).
"""

from __future__ import annotations

from collections.abc import Callable
from http import HTTPStatus
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Response

from vapmodel.predicted_events import MomentTracker, rules_json, run_thresholds
from vapmodel.rooms import DEFAULT_DEPTH, Rooms
from vapmodel.serve import StreamServer

CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}  # fmt: skip
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "media-src 'self' blob: mediastream:; connect-src 'self'; worker-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Permissions-Policy": "camera=(self), microphone=(self), geolocation=()",
    "Cache-Control": "no-store",
}


def static_files() -> dict[str, tuple[bytes, str]]:
    """The page's files by URL name: (content, content type), read once from the package."""
    folder = resources.files("vapmodel") / "ui"
    return {entry.name: (entry.read_bytes(), CONTENT_TYPES[Path(entry.name).suffix])
            for entry in folder.iterdir() if Path(entry.name).suffix in CONTENT_TYPES}  # fmt: skip


def moment_factory(run_dir: Path, frame_hz: int) -> tuple[Callable[[], MomentTracker], dict[str, Any]]:
    """Per-stream moment trackers at the run's tuned thresholds, and what the hello says about them."""
    thresholds, source = run_thresholds(run_dir)
    return (lambda: MomentTracker(thresholds, frame_hz)), rules_json(thresholds, source)


class PageServer(StreamServer):
    """The stream server with rooms and, with ``ui``, the live page on the same port."""

    def __init__(self, *args: Any, ui: bool = False, room_buffer: int = DEFAULT_DEPTH, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.files = static_files() if ui else {}
        self.rooms = Rooms(self, room_buffer)

    def process_request(self, connection: ServerConnection, request: Any) -> Any:
        """A page file for a plain GET (with ``ui``); else the token check of every WebSocket."""
        if self.files and request.headers.get("Upgrade", "").lower() != "websocket":
            return self.page_file(connection, request.path)
        return super().process_request(connection, request)

    def page_file(self, connection: ServerConnection, path: str) -> Response:
        """One of the page's files (``/`` is index.html), or 404; always with the security headers."""
        name = urlsplit(path).path.lstrip("/") or "index.html"
        found = self.files.get(name)
        if found is None:
            response = connection.respond(HTTPStatus.NOT_FOUND, f"no such page file: /{name}\n")
        else:
            body, content_type = found
            response = Response(HTTPStatus.OK, "OK", Headers({"Content-Type": content_type,
                                                               "Content-Length": str(len(body))}), body)  # fmt: skip
        for key, value in SECURITY_HEADERS.items():
            response.headers[key] = value
        return response

    async def run_forever(self, host: str, port: int, ready: Callable[[str], None] | None = None) -> None:
        """:meth:`StreamServer.run_forever`, also naming the page's address with ``ui``."""
        ready = ready or (lambda line: print(line, flush=True))

        def announce(line: str) -> None:  # "serving MM-VAP on ws://HOST:PORT (...)"
            ready(line)
            if self.files:
                ready(f"live page on http://{line.split()[3].removeprefix('ws://')}/")

        await super().run_forever(host, port, announce)

    async def handler(self, connection: ServerConnection) -> None:
        """A room's seat for ``?room=NAME&speaker=a|b``, else the client's own stream."""
        query = parse_qs(urlsplit(connection.request.path).query)
        if "room" in query:
            await self.rooms.handler(connection, query["room"][0], query.get("speaker", [""])[0])
        else:
            await super().handler(connection)
