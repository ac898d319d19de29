"""A small OpenAI-compatible HTTP server over any local backend (``dvvln serve``).

Endpoints: ``GET /v1/models``, ``POST /v1/completions`` (prompt string or list,
n, temperature, top_p, max_tokens, stop, seed, echo + logprobs for scoring),
``POST /v1/chat/completions`` (messages under the model's chat template, n, seed,
logprobs + top_logprobs; :mod:`dvvln.llm.chat_service`) and ``GET /health``. It lets one machine hold the model while several evaluation
workers (or Ray shards) share it, with the same wire format as vLLM or llama.cpp
servers. Standard library only; one model call at a time (a lock), each call
batched over the request's prompts.

``fail_rate`` makes the server answer a seeded random share of requests with
503, to exercise client retries.
"""

from __future__ import annotations

import json
import random
import threading
import time
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Optional

from dvvln.llm.util import normalize_stop

MAX_BODY_BYTES = 16 * 1024 * 1024


class RequestError(ValueError):
    """A bad request: answered with 400 and the message."""


def request_number(body: dict, key: str, default, kind, low=None, high=None):
    """Field ``key`` of a request body as ``kind`` (int or float) within bounds, or a RequestError naming it."""
    value = body.get(key, default)
    if value is None:
        value = default
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RequestError(f"field '{key}' must be a number, got {value!r}")
    if kind is int:
        if int(value) != value:
            raise RequestError(f"field '{key}' must be an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value)
    if low is not None and value < low:
        raise RequestError(f"field '{key}' must be >= {low}, got {value}")
    if high is not None and value > high:
        raise RequestError(f"field '{key}' must be <= {high}, got {value}")
    return value


class CompletionService:
    """Turns OpenAI completion requests into backend calls (no HTTP here, so it is
    testable on its own)."""

    def __init__(self, backend, model_name: str, max_tokens_limit: int = 2048, max_n: int = 64):
        self.backend = backend
        self.model_name = model_name
        self.max_tokens_limit = max_tokens_limit
        self.max_n = max_n
        self.lock = threading.Lock()
        self.created = int(time.time())

    def models(self) -> dict[str, Any]:
        return {
            "object": "list",
            "data": [{"id": self.model_name, "object": "model", "created": self.created, "owned_by": "dvvln"}],
        }

    def complete(self, body: Any) -> dict[str, Any]:
        if not isinstance(body, dict):
            raise RequestError("request body must be a JSON object")
        model = body.get("model")
        if model not in (None, "", "default", self.model_name):
            raise RequestError(f"unknown model {model!r}; this server serves {self.model_name!r}")
        prompt = body.get("prompt")
        prompts = [prompt] if isinstance(prompt, str) else prompt
        if not isinstance(prompts, list) or not prompts or not all(isinstance(p, str) for p in prompts):
            raise RequestError("field 'prompt' must be a string or a non-empty list of strings")
        n = request_number(body, "n", 1, int, 1, self.max_n)
        temperature = request_number(body, "temperature", 1.0, float, 0.0, 100.0)
        top_p = request_number(body, "top_p", 1.0, float, 0.0, 1.0)
        if top_p == 0:
            raise RequestError("field 'top_p' must be > 0")
        max_tokens = request_number(body, "max_tokens", 16, int, 0, self.max_tokens_limit)
        seed = request_number(body, "seed", 0, int)
        stop = body.get("stop")
        if stop is not None and not isinstance(stop, str) and not (
            isinstance(stop, list) and all(isinstance(s, str) for s in stop)
        ):
            raise RequestError("field 'stop' must be a string or a list of strings")
        echo = bool(body.get("echo", False))
        logprobs = body.get("logprobs")
        if logprobs is not None:
            logprobs = request_number(body, "logprobs", 0, int, 0, 5)
        if echo and max_tokens > 0:
            raise RequestError("echo is supported for scoring only: send max_tokens=0 with echo=true")
        if not echo and logprobs is not None:
            raise RequestError("logprobs of generated tokens are not supported; use echo with max_tokens=0")
        with self.lock:
            if echo:
                return self._echo(prompts, n, logprobs)
            return self._generate(prompts, n, temperature, top_p, max_tokens, normalize_stop(stop), seed)

    def chat(self, body: Any) -> dict[str, Any]:
        """One ``/v1/chat/completions`` request (:func:`dvvln.llm.chat_service.chat_completion`)."""
        from dvvln.llm.chat_service import chat_completion

        return chat_completion(self, body)

    def _envelope(self, choices: list[dict], prompt_tokens: int, completion_tokens: int) -> dict[str, Any]:
        return {
            "id": f"cmpl-{uuid.uuid4().hex[:24]}",
            "object": "text_completion",
            "created": int(time.time()),
            "model": self.model_name,
            "choices": choices,
            "usage": {
                "prompt_tokens": prompt_tokens,
                "completion_tokens": completion_tokens,
                "total_tokens": prompt_tokens + completion_tokens,
            },
        }

    def _generate(self, prompts, n, temperature, top_p, max_tokens, stop, seed) -> dict[str, Any]:
        texts = self.backend.generate(
            prompts, n=n, temperature=temperature, top_p=top_p, max_new_tokens=max_tokens, stop=stop, seed=seed
        )
        usage = getattr(self.backend, "last_usage", None)
        reasons = getattr(self.backend, "last_finish_reasons", None) or []
        choices = []
        for i, samples in enumerate(texts):
            for j, text in enumerate(samples):
                reason = reasons[i][j] if i < len(reasons) and j < len(reasons[i]) else "stop"
                choices.append({"index": i * n + j, "text": text, "logprobs": None, "finish_reason": reason})
        prompt_tokens = usage.prompt_tokens if usage is not None else 0
        completion_tokens = usage.generated_tokens if usage is not None else 0
        return self._envelope(choices, prompt_tokens, completion_tokens)

    def _echo(self, prompts, n, logprobs) -> dict[str, Any]:
        token_logprobs = getattr(self.backend, "token_logprobs", None)
        if token_logprobs is None:
            raise RequestError("this backend cannot return prompt log-probabilities")
        rows = token_logprobs(prompts)
        choices = []
        total = 0
        for i, (prompt, pieces) in enumerate(zip(prompts, rows)):
            total += len(pieces)
            payload = None
            if logprobs is not None:
                payload = {
                    "tokens": [piece for piece, _, _ in pieces],
                    "token_logprobs": [value for _, _, value in pieces],
                    "text_offset": [offset for _, offset, _ in pieces],
                    "top_logprobs": None,
                }
            for j in range(n):
                choices.append({"index": i * n + j, "text": prompt, "logprobs": payload, "finish_reason": "length"})
        return self._envelope(choices, total, 0)


class _Handler(BaseHTTPRequestHandler):
    server_version = "dvvln-serve/0.1"
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - stdlib signature
        if getattr(self.server, "verbose", False):
            super().log_message(format, *args)

    def _send(self, status: int, payload: dict, headers: Optional[dict] = None) -> None:
        data = json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.end_headers()
        self.wfile.write(data)

    def _error(self, status: int, message: str, kind: str, headers: Optional[dict] = None) -> None:
        self._send(status, {"error": {"message": message, "type": kind, "code": status}}, headers)

    def _injected_failure(self) -> bool:
        server = self.server
        with server.fail_lock:
            fail = server.fail_rate > 0 and server.fail_rng.random() < server.fail_rate
            if fail:
                server.failures += 1
        if fail:
            self._error(503, "injected failure (--fail-rate)", "server_unavailable", {"Retry-After": "0"})
        return fail

    def _authorized(self) -> bool:
        key = self.server.api_key
        if not key:
            return True
        if self.headers.get("Authorization", "") == f"Bearer {key}":
            return True
        self._error(401, "missing or wrong API key", "authentication_error")
        return False

    def do_GET(self) -> None:  # noqa: N802 - stdlib name
        if self.path.rstrip("/") == "/health":
            self._send(200, {"status": "ok", "model": self.server.service.model_name})
            return
        if not self._authorized() or self._injected_failure():
            return
        if self.path.rstrip("/") == "/v1/models":
            self._send(200, self.server.service.models())
            return
        self._error(404, f"no route {self.path}", "not_found")

    def do_POST(self) -> None:  # noqa: N802 - stdlib name
        length = int(self.headers.get("Content-Length") or 0)
        if length > MAX_BODY_BYTES:
            self._error(413, f"request body over {MAX_BODY_BYTES} bytes", "invalid_request_error")
            self.close_connection = True
            return
        raw = self.rfile.read(length) if length else b""
        if not self._authorized() or self._injected_failure():
            return
        routes = {"/v1/completions": self.server.service.complete, "/v1/chat/completions": self.server.service.chat}
        route = routes.get(self.path.rstrip("/"))
        if route is None:
            self._error(404, f"no route {self.path}", "not_found")
            return
        try:
            body = json.loads(raw or b"null")
        except json.JSONDecodeError as error:
            self._error(400, f"request body is not JSON: {error}", "invalid_request_error")
            return
        try:
            response = route(body)
        except RequestError as error:
            self._error(400, str(error), "invalid_request_error")
            return
        except ValueError as error:  # backend argument errors (e.g. prompt too long)
            self._error(400, str(error), "invalid_request_error")
            return
        except Exception as error:  # noqa: BLE001 - report, keep serving
            self._error(500, f"{type(error).__name__}: {error}", "server_error")
            return
        self._send(200, response)


class CompletionServer(ThreadingHTTPServer):
    """ThreadingHTTPServer carrying the service and failure-injection state."""

    daemon_threads = True

    def __init__(
        self,
        service: CompletionService,
        host: str = "127.0.0.1",
        port: int = 0,
        fail_rate: float = 0.0,
        fail_seed: int = 0,
        api_key: Optional[str] = None,
        verbose: bool = False,
    ):
        if not 0 <= fail_rate < 1:
            raise ValueError(f"fail_rate must be in [0, 1), got {fail_rate}")
        super().__init__((host, port), _Handler)
        self.service = service
        self.fail_rate = fail_rate
        self.fail_rng = random.Random(fail_seed)
        self.fail_lock = threading.Lock()
        self.failures = 0
        self.api_key = api_key
        self.verbose = verbose

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/v1"

    def start_background(self) -> threading.Thread:
        """Serve from a daemon thread (tests, notebooks); stop with shutdown()."""
        thread = threading.Thread(
            target=self.serve_forever, kwargs={"poll_interval": 0.05}, name="dvvln-serve", daemon=True
        )
        thread.start()
        return thread


def make_server(
    backend,
    model_name: Optional[str] = None,
    host: str = "127.0.0.1",
    port: int = 0,
    fail_rate: float = 0.0,
    fail_seed: int = 0,
    api_key: Optional[str] = None,
    verbose: bool = False,
) -> CompletionServer:
    """A server for ``backend`` (port 0 picks a free port; see ``server.url``)."""
    service = CompletionService(backend, model_name or getattr(backend, "name", "dvvln"))
    return CompletionServer(service, host, port, fail_rate, fail_seed, api_key, verbose)
