"""An HTTP server on 127.0.0.1 for download tests: started by a test, stopped when it ends (never another address).

``serve(handler)`` runs ``handler(request)`` for every request in a thread of a ``ThreadingHTTPServer`` bound to
an ephemeral loopback port and yields the base URL; leaving the ``with`` block shuts it down. Sockets time out
after a few seconds, so a stuck client can never hang a test for long.
"""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

Handler = Callable[[BaseHTTPRequestHandler], None]
HOST = "127.0.0.1"


@contextlib.contextmanager
def serve(handle: Handler) -> Iterator[str]:
    """Serve ``handle`` on ``http://127.0.0.1:PORT`` for the duration of the block; yields that base URL."""

    class _Request(BaseHTTPRequestHandler):
        timeout = 10

        def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
            handle(self)

        do_HEAD = do_POST = do_PUT = do_GET  # noqa: N815

        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer((HOST, 0), _Request)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield f"http://{HOST}:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def refused_url(path: str = "/file") -> str:
    """A loopback URL on a port nothing listens on (a connection to it is refused, as with no network)."""
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        port = sock.getsockname()[1]
    return f"http://{HOST}:{port}{path}"


def send(request: BaseHTTPRequestHandler, body: bytes, status: int = 200, length: int | None = None,
         headers: dict[str, str] | None = None) -> None:
    """Answer with ``body`` (HEAD: headers only); ``length`` declares another Content-Length (a truncated body)."""
    request.send_response(status)
    request.send_header("Content-Length", str(len(body) if length is None else length))
    for key, value in (headers or {}).items():
        request.send_header(key, value)
    request.end_headers()
    if request.command != "HEAD":
        request.wfile.write(body)
    request.close_connection = True
