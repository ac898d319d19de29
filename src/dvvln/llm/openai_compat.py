"""Backend for any OpenAI-compatible ``/v1/completions`` server (vLLM serve,
SGLang, llama.cpp server, ``dvvln serve``).

Prompts go out in chunks of ``prompts_per_request`` (the server batches each
chunk), up to ``concurrency`` requests in flight. :class:`JSONClient` holds what
every HTTP backend shares (the chat backend, :mod:`dvvln.llm.openai_chat`, too):
retries with exponential backoff and seeded jitter, ``Retry-After``, a timeout per
request, the API key from the environment, masked in every error. Scoring
uses ``echo`` + ``logprobs`` with ``max_tokens=0``: the server returns the
log-probability of every prompt token and the continuation's tokens are summed.
"""

from __future__ import annotations

import os
import random
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Optional, Sequence

import httpx

from dvvln.llm.base import TokenUsage
from dvvln.llm.choices import normalize_logprobs
from dvvln.llm.util import check_generate_args, cut_at_stop, UsageAccounting

RETRY_STATUS = {408, 409, 425, 429, 500, 502, 503, 504}
API_KEY_VARS = ("DVVLN_API_KEY", "OPENAI_API_KEY")
MAX_STOP_STRINGS = 4  # the OpenAI API limit; longer lists are applied client-side


class BackendError(RuntimeError):
    """The server refused a request, kept failing after all retries, or answered
    outside the protocol."""


def api_key_from_env(variable: Optional[str] = None) -> Optional[str]:
    """The API key: from the environment variable ``variable`` when named (an error,
    naming the variable only, when it is unset), else $DVVLN_API_KEY, else
    $OPENAI_API_KEY, else none. Keys are read from the environment only."""
    if variable:
        key = os.environ.get(variable)
        if not key:
            raise BackendError(f"environment variable {variable} (the API key) is empty or unset")
        return key
    return next((os.environ[v] for v in API_KEY_VARS if os.environ.get(v)), None)


class JSONClient:
    """JSON over HTTP with the retry rules of every OpenAI-compatible backend.

    Transient failures (connection errors, timeouts, 429 and 5xx) are retried with
    exponential backoff and seeded jitter (a delay in [half, all] of
    ``backoff * 2**attempt``, capped at ``max_backoff``), honouring ``Retry-After``;
    other errors are raised with the server's message. ``timeout`` bounds each
    request. The key goes in the Authorization header only and is masked in every
    message this client raises.
    """

    def __init__(self, base_url: str, api_key: Optional[str] = None, concurrency: int = 4, timeout: float = 120.0,
                 max_retries: int = 6, backoff: float = 0.5, max_backoff: float = 30.0, jitter_seed: int = 0,
                 transport: Optional[httpx.BaseTransport] = None) -> None:
        if concurrency < 1:
            raise ValueError("concurrency must be >= 1")
        if max_retries < 0 or backoff < 0:
            raise ValueError("max_retries and backoff must be >= 0")
        if not timeout > 0:
            raise ValueError(f"timeout must be > 0 seconds, got {timeout}")
        self.base_url = base_url.rstrip("/")
        if not self.base_url.endswith("/v1"):
            self.base_url += "/v1"
        self._key = api_key
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._client = httpx.Client(
            headers=headers,
            timeout=httpx.Timeout(timeout, connect=min(timeout, 10.0)),
            transport=transport,
            limits=httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency),
        )
        self.max_retries = max_retries
        self.backoff = backoff
        self.max_backoff = max_backoff
        self.retries = 0
        self._jitter = random.Random(jitter_seed)
        self._lock = threading.Lock()

    def close(self) -> None:
        self._client.close()

    def redact(self, text: str) -> str:
        """``text`` with the API key masked (servers may echo it in their errors)."""
        return text.replace(self._key, "***") if self._key else text

    def delay(self, attempt: int, response: Optional[httpx.Response]) -> float:
        if response is not None:
            header = response.headers.get("Retry-After")
            if header:
                try:
                    return min(self.max_backoff, max(0.0, float(header)))
                except ValueError:
                    pass
        with self._lock:
            share = 0.5 + 0.5 * self._jitter.random()
        return min(self.max_backoff, self.backoff * (2**attempt)) * share

    def request(self, method: str, path: str, payload: Optional[dict] = None) -> dict[str, Any]:
        """The JSON object the server answers, after retries; BackendError otherwise."""
        url = f"{self.base_url}{path}"
        last_error = ""
        for attempt in range(self.max_retries + 1):
            response = None
            try:
                response = self._client.request(method, url, json=payload)
            except httpx.TransportError as error:
                last_error = f"{type(error).__name__}: {error}"
            else:
                if response.status_code < 400:
                    try:
                        body = response.json()
                    except ValueError as error:
                        raise BackendError(f"{method} {url}: response is not JSON ({error})") from None
                    if not isinstance(body, dict):
                        raise BackendError(f"{method} {url}: response is not a JSON object: {body!r:.200}")
                    return body
                message = self.redact(error_message(response))
                if response.status_code not in RETRY_STATUS:
                    raise BackendError(f"{method} {url}: HTTP {response.status_code}: {message}")
                last_error = f"HTTP {response.status_code}: {message}"
            if attempt == self.max_retries:
                break
            with self._lock:
                self.retries += 1
            time.sleep(self.delay(attempt, response))
        raise BackendError(self.redact(f"{method} {url}: gave up after {self.max_retries + 1} attempts ({last_error})"))

    def first_model(self) -> str:
        """The first model id ``/v1/models`` lists."""
        data = self.request("GET", "/models").get("data") or []
        if not isinstance(data, list) or not data or not isinstance(data[0], dict) or "id" not in data[0]:
            raise BackendError(f"GET {self.base_url}/models: no models listed (field 'data')")
        return str(data[0]["id"])


class ServedBackend(UsageAccounting):
    """What the HTTP backends share: the served model's id (asked from ``/v1/models``
    once when not given), the adapter whose prompt settings apply (the server holds
    the weights, e.g. `dvvln model merge` of it), usage accounting and closing."""

    http: JSONClient

    def serve(self, model: Optional[str], adapter: Optional[str | os.PathLike]) -> None:
        self._model = None if model in (None, "", "default") else model
        self.usage = TokenUsage()
        self.last_usage = TokenUsage()
        self.adapter = str(adapter) if adapter is not None else None
        self.adapter_config = None
        if adapter is not None:
            from dvvln.llm.adapters import read_adapter_config  # imports torch: only when asked

            self.adapter_config = read_adapter_config(adapter)

    @property
    def retries(self) -> int:
        return self.http.retries

    @property
    def model(self) -> str:
        """The served model id (asked from /v1/models once when not given)."""
        if self._model is None:
            self._model = self.http.first_model()
        return self._model

    def close(self) -> None:
        self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class OpenAICompatBackend(ServedBackend):
    """LLMBackend over HTTP.

    ``model``: the served model id; "default" asks ``/v1/models`` for the first.
    ``api_key``: else the variable ``api_key_env`` names, else $DVVLN_API_KEY, else
    $OPENAI_API_KEY, else none.
    """

    def __init__(
        self,
        base_url: str,
        model: str = "default",
        api_key: Optional[str] = None,
        concurrency: int = 4,
        prompts_per_request: int = 8,
        timeout: float = 120.0,
        max_retries: int = 6,
        backoff: float = 0.5,
        max_backoff: float = 30.0,
        score_max_tokens: int = 0,
        transport: Optional[httpx.BaseTransport] = None,
        name: Optional[str] = None,
        adapter: Optional[str | os.PathLike] = None,
        api_key_env: Optional[str] = None,
        jitter_seed: int = 0,
    ) -> None:
        if concurrency < 1 or prompts_per_request < 1:
            raise ValueError("concurrency and prompts_per_request must be >= 1")
        self.http = JSONClient(base_url, api_key if api_key is not None else api_key_from_env(api_key_env),
                               concurrency, timeout, max_retries, backoff, max_backoff, jitter_seed, transport)
        self.base_url = self.http.base_url
        self.concurrency = concurrency
        self.prompts_per_request = prompts_per_request
        self.score_max_tokens = score_max_tokens
        self.serve(model, adapter)
        self.name = name or f"openai:{self._model or 'default'}@{self.base_url}"

    # ------------------------------------------------------------------ http

    def _request(self, method: str, path: str, payload: Optional[dict] = None) -> dict[str, Any]:
        return self.http.request(method, path, payload)

    def _map_chunks(self, function, chunks: list) -> list:
        if len(chunks) == 1 or self.concurrency == 1:
            return [function(chunk) for chunk in chunks]
        with ThreadPoolExecutor(max_workers=min(self.concurrency, len(chunks))) as pool:
            return list(pool.map(function, chunks))

    def _chunked(self, count: int) -> list[list[int]]:
        size = self.prompts_per_request
        return [list(range(start, min(count, start + size))) for start in range(0, count, size)]

    # ------------------------------------------------------------ generation

    def generate(
        self,
        prompts: Sequence[str],
        n: int = 1,
        temperature: float = 0.0,
        top_p: float = 1.0,
        max_new_tokens: int = 64,
        stop: Sequence[str] = (),
        seed: int = 0,
    ) -> list[list[str]]:
        stop = check_generate_args(prompts, n, temperature, top_p, max_new_tokens, stop)
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(prompts))
        greedy = temperature == 0
        samples = 1 if greedy else n
        if max_new_tokens == 0:
            return [[""] * n for _ in prompts]
        model = self.model

        def run(chunk: list[int]) -> tuple[list[int], dict]:
            payload = {
                "model": model,
                "prompt": [prompts[i] for i in chunk],
                "n": samples,
                "temperature": float(temperature),
                "top_p": float(top_p),
                "max_tokens": int(max_new_tokens),
                "seed": int(seed),
            }
            if stop:
                payload["stop"] = list(stop[:MAX_STOP_STRINGS])
            return chunk, self._request("POST", "/completions", payload)

        results: list[list[str]] = [[""] * samples for _ in prompts]
        for chunk, body in self._map_chunks(run, self._chunked(len(prompts))):
            choices = body.get("choices")
            if not isinstance(choices, list) or len(choices) != len(chunk) * samples:
                raise BackendError(
                    f"POST {self.base_url}/completions: expected {len(chunk) * samples} choices, "
                    f"got {len(choices) if isinstance(choices, list) else choices!r}"
                )
            for position, choice in enumerate(choices):
                index = choice.get("index", position)
                if not isinstance(index, int) or not 0 <= index < len(chunk) * samples:
                    raise BackendError(f"completion choice has a bad index {index!r}")
                text = choice.get("text")
                if not isinstance(text, str):
                    raise BackendError(f"completion choice {index} has no text")
                results[chunk[index // samples]][index % samples] = cut_at_stop(text, stop)[0]
            reported = body.get("usage") or {}
            usage.prompt_tokens += int(reported.get("prompt_tokens") or 0)
            usage.generated_tokens += int(reported.get("completion_tokens") or 0)
        if greedy and n > 1:
            results = [row * n for row in results]
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return results

    # --------------------------------------------------------------- scoring

    def score(self, prompts: Sequence[str], continuations: Sequence[str]) -> list[float]:
        """Sum of the server's echoed log-probabilities over the tokens that cover
        the continuation's characters (a token straddling the boundary counts)."""
        if len(prompts) != len(continuations):
            raise ValueError(f"score: {len(prompts)} prompts but {len(continuations)} continuations")
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(prompts))
        totals = [0.0] * len(prompts)
        work = [i for i, c in enumerate(continuations) if c]
        model = self.model if work else None

        def run(chunk: list[int]) -> tuple[list[int], dict]:
            payload = {
                "model": model,
                "prompt": [prompts[work[k]] + continuations[work[k]] for k in chunk],
                "max_tokens": self.score_max_tokens,
                "echo": True,
                "logprobs": 1,
                "temperature": 0.0,
                "n": 1,
            }
            return chunk, self._request("POST", "/completions", payload)

        for chunk, body in self._map_chunks(run, self._chunked(len(work))):
            choices = body.get("choices")
            if not isinstance(choices, list) or len(choices) != len(chunk):
                raise BackendError(f"score: expected {len(chunk)} choices from the server, got {choices!r:.200}")
            for position, choice in enumerate(choices):
                index = work[chunk[choice.get("index", position)]]
                value, scored = _continuation_logprob(
                    choice.get("logprobs"), len(prompts[index]), len(prompts[index]) + len(continuations[index]), index
                )
                totals[index] = value
                usage.scored_tokens += scored
            usage.prompt_tokens += int((body.get("usage") or {}).get("prompt_tokens") or 0)
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return totals

    def score_choices(self, prompt: str, options: Sequence[str]) -> list[float]:
        return normalize_logprobs(self.score([prompt] * len(options), list(options)))


def error_message(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        return response.text[:300]
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        return str(body["error"].get("message", body["error"]))
    return str(body)[:300]


def _continuation_logprob(logprobs: Any, start: int, end: int, index: int) -> tuple[float, int]:
    if not isinstance(logprobs, dict):
        raise BackendError(f"score: the server returned no logprobs for pair {index} (does it support echo?)")
    offsets = logprobs.get("text_offset")
    values = logprobs.get("token_logprobs")
    if not isinstance(offsets, list) or not isinstance(values, list) or len(offsets) != len(values):
        raise BackendError(f"score: malformed logprobs for pair {index}")
    tokens = logprobs.get("tokens")
    lengths = [len(t) for t in tokens] if isinstance(tokens, list) and len(tokens) == len(offsets) else None
    total, count = 0.0, 0
    for position, (offset, value) in enumerate(zip(offsets, values)):
        if offset >= end:
            break  # tokens generated after the echoed text
        # A token covers its own text; without token texts, up to the next offset.
        if lengths is not None:
            token_end = offset + lengths[position]
        else:
            token_end = offsets[position + 1] if position + 1 < len(offsets) else end
        if token_end <= start:
            continue
        if value is None:
            raise BackendError(f"score: pair {index} has a continuation token without a log-probability")
        total += float(value)
        count += 1
    return total, count
