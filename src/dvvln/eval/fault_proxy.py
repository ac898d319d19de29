"""A loopback HTTP proxy that injects failures between an HTTP backend and its server.

:class:`FaultProxy` forwards every request to ``upstream`` (e.g. a ``dvvln serve``
URL) and, on a seeded share ``rate`` of them, does one of:

* ``429``: answers 429 with ``Retry-After: 0`` (nothing forwarded);
* ``500``: answers 500 (nothing forwarded);
* ``drop``: forwards the request, then closes the connection without answering (the
  server did the work, the answer is lost);
* ``slow``: waits ``slow_seconds``, then forwards and answers normally.

The client's retries (``llm.openai_compat.JSONClient``) must make a run through the
proxy give the same results as a clean one: the answers depend only on the request
(its seed included), never on how often it was sent. ``counts`` says what was
injected. Standard library and httpx only; for tests and soak benchmarks.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Sequence

import httpx

FAULT_KINDS = ("429", "500", "drop", "slow")


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: "FaultProxy"

    def log_message(self, *args) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802
        self._forward("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._forward("POST")

    def _reply(self, status: int, body: bytes, headers: dict) -> None:
        self.send_response(status)
        for key, value in headers.items():
            self.send_header(key, value)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _forward(self, method: str) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
        fault = self.server.draw()
        if fault == "429":
            self._reply(429, b'{"error": {"message": "injected rate limit"}}',
                        {"Content-Type": "application/json", "Retry-After": "0"})
            return
        if fault == "500":
            self._reply(500, b'{"error": {"message": "injected server error"}}', {"Content-Type": "application/json"})
            return
        if fault == "slow":
            time.sleep(self.server.slow_seconds)
        headers = {k: v for k, v in self.headers.items() if k.lower() in ("authorization", "content-type")}
        answer = self.server.client.request(method, self.server.upstream + self.path, content=body, headers=headers)
        if fault == "drop":
            self.close_connection = True  # the answer is lost
            return
        self._reply(answer.status_code, answer.content,
                    {k: v for k, v in answer.headers.items() if k.lower() in ("content-type", "retry-after")})


class FaultProxy(ThreadingHTTPServer):
    """``FaultProxy(upstream, rate=0.2, seed=0)``; ``url`` is the proxy's base URL with
    ``/v1``, like ``CompletionServer.url``. Start with :meth:`start_background`, stop
    with ``shutdown()`` and ``server_close()``."""

    daemon_threads = True

    def __init__(self, upstream: str, rate: float = 0.2, seed: int = 0, kinds: Sequence[str] = FAULT_KINDS,
                 slow_seconds: float = 0.2, host: str = "127.0.0.1", port: int = 0) -> None:
        if not 0 <= rate < 1:
            raise ValueError(f"rate must be in [0, 1), got {rate}")
        unknown = set(kinds) - set(FAULT_KINDS)
        if unknown or not kinds:
            raise ValueError(f"fault kinds must be among {', '.join(FAULT_KINDS)}, got {list(kinds)}")
        super().__init__((host, port), _Handler)
        self.upstream = upstream.rstrip("/")
        if self.upstream.endswith("/v1"):
            self.upstream = self.upstream[: -len("/v1")]
        self.rate, self.kinds, self.slow_seconds = rate, tuple(kinds), slow_seconds
        self.rng = random.Random(seed)
        self.lock = threading.Lock()
        self.counts: Counter = Counter()
        self.client = httpx.Client(timeout=httpx.Timeout(300.0))

    def draw(self) -> str:
        """This request's fault ("" for none), from the seeded stream."""
        with self.lock:
            self.counts["requests"] += 1
            fault = self.rng.choice(self.kinds) if self.rng.random() < self.rate else ""
            if fault:
                self.counts[fault] += 1
            return fault

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/v1"

    def start_background(self) -> threading.Thread:
        thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.05}, name="dvvln-fault-proxy",
                                  daemon=True)
        thread.start()
        return thread

    def server_close(self) -> None:
        super().server_close()
        self.client.close()
