"""A fault-injecting HTTP proxy for tests, on 127.0.0.1 in front of an S3 server (moto).

Every request is forwarded to the server as it came, unless a seeded schedule picks a fault for
it. The faults are those a real object store serves under load or across a flaky network:

- ``slowdown``: answered 503 SlowDown without reaching the server (nothing applied);
- ``error``: answered 500 InternalError without reaching the server (nothing applied);
- ``reset``: forwarded (so applied), then the connection is reset halfway through the answer;
- ``delay``: forwarded (applied), then the answer is held past the client's read timeout;
- ``drop``: a write (PUT/POST/DELETE) forwarded and applied, then the connection closed with no
  answer at all, so the client cannot tell whether its request happened.

The last three are the hard ones: the client sees a failure of a request that did take effect,
so a retry must be safe (a plain put rewrites the same bytes, a conditional put that finds its
own record must count as success). ``counts`` says how many of each were injected, ``requests``
how many came. ``S3Proxy(upstream, seed, rate).start()``; ``.endpoint``; ``.stop()``.
"""

from __future__ import annotations

import http.client
import random
import socket
import struct
import sys
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

KINDS = ("slowdown", "error", "reset", "delay", "drop")
WRITES = ("PUT", "POST", "DELETE")
_HOP = {"connection", "keep-alive", "proxy-connection", "transfer-encoding", "expect", "te"}
_XML = (
    '<?xml version="1.0" encoding="UTF-8"?>\n<Error><Code>{code}</Code>'
    "<Message>{msg} (injected by the test proxy)</Message></Error>"
)


class S3Proxy:
    """A proxy on 127.0.0.1 that forwards to ``upstream`` (``http://host:port``) and injects
    the faults of ``KINDS`` into a fraction ``rate`` of requests, drawn from ``seed``."""

    def __init__(
        self,
        upstream: str,
        seed: int,
        rate: float = 0.1,
        *,
        kinds: tuple[str, ...] = KINDS,
        delay_s: float = 3.0,
    ) -> None:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate must be in [0, 1], got {rate}")
        unknown = set(kinds) - set(KINDS)
        if unknown:
            raise ValueError(f"unknown fault kinds {sorted(unknown)}; expected some of {KINDS}")
        parts = urlsplit(upstream)
        self.upstream = (parts.hostname or "127.0.0.1", parts.port or 80)
        self.rate, self.kinds, self.delay_s = rate, tuple(kinds), delay_s
        self.enabled = True  # off: a plain proxy (a test sets things up, then lets the storm in)
        self.counts: Counter[str] = Counter()
        self.requests = 0
        self._rng = random.Random(seed)
        self._guard = threading.Lock()
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def endpoint(self) -> str:
        assert self._server is not None, "start() the proxy first"
        return f"http://127.0.0.1:{self._server.server_address[1]}"

    def start(self) -> S3Proxy:
        proxy = self

        class Handler(_Handler):
            owner = proxy

        self._server = _Server(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def pick(self, method: str) -> str | None:
        """The fault for the next request (None: forward it faithfully), from the seeded stream."""
        with self._guard:
            self.requests += 1
            roll, choice = self._rng.random(), self._rng.choice(self.kinds)
            if not self.enabled or roll >= self.rate:
                return None
            if choice == "drop" and method not in WRITES:
                choice = "reset"  # nothing to apply: the nearest fault of a read
            self.counts[choice] += 1
            return choice


class _Server(ThreadingHTTPServer):
    def handle_error(self, request, client_address) -> None:
        if not isinstance(sys.exc_info()[1], OSError):  # a killed client's connection is not news
            super().handle_error(request, client_address)


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as botocore's pooled connections expect
    owner: S3Proxy

    def log_message(self, *args) -> None:  # quiet: a storm makes thousands of requests
        pass

    def _any(self) -> None:
        body = self._read_body()
        fault = self.owner.pick(self.command)
        if fault in ("slowdown", "error"):
            code, status = ("SlowDown", 503) if fault == "slowdown" else ("InternalError", 500)
            msg = "Please reduce your request rate" if status == 503 else "We encountered an error"
            self._answer(
                status,
                {"Content-Type": "application/xml"},
                _XML.format(code=code, msg=msg).encode(),
            )
            return
        try:
            status, headers, data = self._forward(body)
        except OSError as e:
            self._answer(502, {"Content-Type": "text/plain"}, f"upstream failed: {e}".encode())
            return
        if fault == "drop":
            self._reset()
        elif fault == "reset":
            self._answer(status, headers, data, cut=True)
        elif fault == "delay":
            time.sleep(self.owner.delay_s)  # the client gave up meanwhile
            self._answer(status, headers, data)
        else:
            self._answer(status, headers, data)

    do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _any

    def _read_body(self) -> bytes:
        if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
            out = bytearray()
            while True:
                size = int(self.rfile.readline().split(b";")[0].strip() or b"0", 16)
                if size == 0:
                    while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                        pass  # trailers
                    return bytes(out)
                out += self.rfile.read(size)
                self.rfile.readline()
        n = int(self.headers.get("Content-Length") or 0)
        return self.rfile.read(n) if n else b""

    def _forward(self, body: bytes) -> tuple[int, dict[str, str], bytes]:
        conn = http.client.HTTPConnection(*self.owner.upstream, timeout=60)
        try:
            headers = {k: v for k, v in self.headers.items() if k.lower() not in _HOP}
            if body or self.command in WRITES:
                headers["Content-Length"] = str(len(body))
            conn.request(self.command, self.path, body=body, headers=headers)
            resp = conn.getresponse()
            data = resp.read()
            out = {k: v for k, v in resp.getheaders() if k.lower() not in _HOP}
            return resp.status, out, data
        finally:
            conn.close()

    def _answer(self, status: int, headers: dict[str, str], data: bytes, cut: bool = False) -> None:
        try:
            self.send_response_only(status)
            for k, v in headers.items():
                if k.lower() not in ("content-length", "date", "server"):
                    self.send_header(k, v)
            length = headers.get("Content-Length") or headers.get("content-length")
            if self.command == "HEAD" and length is not None:
                self.send_header("Content-Length", length)
            else:
                self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if self.command == "HEAD":
                self.wfile.flush()
                if cut:
                    self._reset()
                return
            if cut:
                self.wfile.write(data[: len(data) // 2])
                self.wfile.flush()
                self._reset()
                return
            self.wfile.write(data)
            self.wfile.flush()
        except OSError:
            self.close_connection = True  # the client went away (a delayed answer)

    def finish(self) -> None:
        try:
            super().finish()
        except (OSError, ValueError):
            pass  # the connection was reset on purpose

    def _reset(self) -> None:
        """Abort the connection with a TCP reset (SO_LINGER 0), not an orderly close."""
        self.close_connection = True
        try:
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.connection.close()
        except OSError:
            pass
