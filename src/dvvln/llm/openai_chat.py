"""Backend for any ``/v1/chat/completions`` server (hosted APIs, vllm serve,
llama.cpp, Ollama, ``dvvln serve``).

The agent's prompts are completion prompts; ``messages`` turns each into chat
messages (the evaluation passes :func:`dvvln.agent.prompts.chat_messages`, which
keeps their content; without it a prompt is one user message).

* Samples: one request per prompt with ``n``. A server that refuses ``n`` (a 400
  naming it) or returns fewer choices is asked once per sample instead, sample ``i``
  with seed ``seed + i``; a warning says so once.
* ``seed`` goes to the server, so a seeded server reproduces a run.
* Expected-value scoring over a closed set of one-token answers (True/False) reads
  the ``top_logprobs`` of the first answer token (:meth:`score_choices_batch`); a
  chat server cannot score a given continuation, so :meth:`score` refuses, and
  :meth:`require_scores` says at start which selector cannot run and why.
* ``cache``: a :class:`~dvvln.llm.request_cache.RequestCache`; every answer is stored
  under the hash of (base URL, model, messages, sampling parameters, seed, sample
  index), and an answer found there is never asked again (``usage.cache_hits``).
* Retries, backoff, ``Retry-After``, timeouts and the API key:
  :class:`~dvvln.llm.openai_compat.JSONClient`, shared with the completions backend.
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Optional, Sequence

import httpx

from dvvln.llm.base import TokenUsage
from dvvln.llm.openai_compat import MAX_STOP_STRINGS, BackendError, JSONClient, ServedBackend, api_key_from_env
from dvvln.llm.request_cache import RequestCache, request_key
from dvvln.llm.util import check_generate_args, cut_at_stop

Messages = list[dict]
TOP_LOGPROBS = 20  # the OpenAI API limit


def user_message(prompt: str) -> Messages:
    return [{"role": "user", "content": prompt}]


class OpenAIChatBackend(ServedBackend):
    """LLMBackend over ``/v1/chat/completions``.

    ``model``: the served model id; "default" asks ``/v1/models`` for the first.
    ``messages``: prompt -> chat messages. ``api_key_env``: the variable holding the
    key (else $DVVLN_API_KEY, else $OPENAI_API_KEY). ``cache``: a folder or a
    RequestCache; None sends every request.
    """

    def __init__(self, base_url: str, model: str = "default", messages: Optional[Callable[[str], Messages]] = None,
                 api_key_env: Optional[str] = None, concurrency: int = 4, timeout: float = 120.0,
                 max_retries: int = 6, backoff: float = 0.5, max_backoff: float = 30.0, jitter_seed: int = 0,
                 cache: Optional[str | os.PathLike | RequestCache] = None, name: Optional[str] = None,
                 adapter: Optional[str | os.PathLike] = None,
                 transport: Optional[httpx.BaseTransport] = None) -> None:
        self.http = JSONClient(base_url, api_key_from_env(api_key_env), concurrency, timeout, max_retries, backoff,
                               max_backoff, jitter_seed, transport)
        self.base_url = self.http.base_url
        self.concurrency = concurrency
        self.messages = messages or user_message
        self.cache = cache if isinstance(cache, RequestCache) or cache is None else RequestCache(cache)
        self.serve(model, adapter)
        self.name = name or f"openai-chat:{self._model or 'default'}@{self.base_url}"
        #: False once the server refused ``n`` or answered fewer choices: one request per sample
        self.multiple_choices = True
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ http

    def _map(self, function, items: list) -> list:
        if len(items) <= 1 or self.concurrency == 1:
            return [function(item) for item in items]
        with ThreadPoolExecutor(max_workers=min(self.concurrency, len(items))) as pool:
            return list(pool.map(function, items))

    def _post(self, payload: dict, expected: int, usage: TokenUsage) -> list[dict]:
        """The choices of one request, checked against the protocol."""
        url = f"{self.base_url}/chat/completions"
        body = self.http.request("POST", "/chat/completions", payload)
        with self._lock:
            usage.requests += 1
            reported = body.get("usage")
            if isinstance(reported, dict):
                usage.prompt_tokens += int(reported.get("prompt_tokens") or 0)
                usage.generated_tokens += int(reported.get("completion_tokens") or 0)
        choices = body.get("choices")
        if not isinstance(choices, list):
            raise BackendError(f"POST {url}: the answer has no list 'choices' (got {choices!r:.100})")
        if len(choices) > expected:
            raise BackendError(f"POST {url}: asked for n={expected}, 'choices' has {len(choices)}")
        ordered: list[Optional[dict]] = [None] * len(choices)
        for position, choice in enumerate(choices):
            index = choice.get("index", position) if isinstance(choice, dict) else None
            if not isinstance(index, int) or not 0 <= index < len(choices) or ordered[index] is not None:
                raise BackendError(f"POST {url}: choices[{position}] has a bad or repeated 'index' ({index!r})")
            message = choice.get("message")
            content = message.get("content", None) if isinstance(message, dict) else message
            if not isinstance(message, dict) or not isinstance(content, (str, type(None))):
                raise BackendError(f"POST {url}: choices[{position}].message.content is not a string")
            ordered[index] = choice
        return ordered  # type: ignore[return-value]

    # ------------------------------------------------------------ generation

    def _fields(self, messages: Messages, samples: int, temperature: float, top_p: float, max_tokens: int,
                stop: Sequence[str], seed: int, extra: Optional[dict] = None) -> dict:
        """What an answer depends on: the cache key's fields and the request's."""
        payload = {"model": self.model, "messages": messages, "temperature": float(temperature),
                   "top_p": float(top_p), "max_tokens": int(max_tokens), "seed": int(seed), "n": samples}
        if stop:
            payload["stop"] = list(stop[:MAX_STOP_STRINGS])
        payload.update(extra or {})
        return payload

    def _sample(self, payload: dict, usage: TokenUsage) -> list[dict]:
        """``payload["n"]`` choices: from the cache, one request with ``n``, or one request per sample."""
        samples = payload["n"]
        keys = [request_key({"base_url": self.base_url, **payload, "sample": i}) for i in range(samples)]
        cached = [self.cache.get(key) for key in keys] if self.cache is not None else [None] * samples
        missing = [i for i, value in enumerate(cached) if value is None]
        with self._lock:
            usage.cache_hits += samples - len(missing)
        if not missing:
            return cached  # type: ignore[return-value]
        fresh: dict[int, dict] = {}
        if self.multiple_choices and samples > 1:
            try:
                choices = self._post(payload, samples, usage)
            except BackendError as error:
                if not refuses_n(str(error)):
                    raise
                choices = []
            if len(choices) == samples:
                fresh = dict(enumerate(choices))
            else:
                self._single_requests(len(choices))
        for i in missing:
            if i not in fresh:
                one = dict(payload, n=1, seed=(payload["seed"] + i) % (1 << 63)) if samples > 1 else payload
                answer = self._post(one, 1, usage)
                if not answer:
                    raise BackendError(f"POST {self.base_url}/chat/completions: 'choices' is empty")
                fresh[i] = answer[0]
        for i in missing:
            cached[i] = {"message": {"content": fresh[i]["message"].get("content") or ""},
                         "logprobs": fresh[i].get("logprobs")}
            if self.cache is not None:
                self.cache.put(keys[i], cached[i])
        return cached  # type: ignore[return-value]

    def _single_requests(self, got: int) -> None:
        with self._lock:
            if not self.multiple_choices:
                return
            self.multiple_choices = False
        warnings.warn(f"{self.base_url}/chat/completions does not return n choices per request (it answered "
                      f"{got}): asking once per sample, sample i with seed + i", RuntimeWarning, stacklevel=4)

    def generate(self, prompts: Sequence[str], n: int = 1, temperature: float = 0.0, top_p: float = 1.0,
                 max_new_tokens: int = 64, stop: Sequence[str] = (), seed: int = 0) -> list[list[str]]:
        """``n`` answers per prompt, each prompt sent as ``messages(prompt)``."""
        check_generate_args(prompts, n, temperature, top_p, max_new_tokens, stop)
        return self.generate_messages([self.messages(p) for p in prompts], n, temperature, top_p, max_new_tokens,
                                      stop, seed)

    def generate_messages(self, conversations: Sequence[Messages], n: int = 1, temperature: float = 0.0,
                          top_p: float = 1.0, max_new_tokens: int = 64, stop: Sequence[str] = (),
                          seed: int = 0) -> list[list[str]]:
        """``n`` answers per conversation (temperature 0: one greedy answer, n times)."""
        stop = check_generate_args(list(conversations), n, temperature, top_p, max_new_tokens, stop)
        if max_new_tokens == 0:
            return [[""] * n for _ in conversations]
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(conversations))
        samples = 1 if temperature == 0 else n

        def run(messages: Messages) -> list[str]:
            payload = self._fields(messages, samples, temperature, top_p if temperature > 0 else 1.0,
                                   max_new_tokens, stop, seed)
            texts = [cut_at_stop(c["message"]["content"], stop)[0] for c in self._sample(payload, usage)]
            return texts * n if samples == 1 and n > 1 else texts

        results = self._map(run, list(conversations))
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return results

    # --------------------------------------------------------------- scoring

    def score(self, prompts: Sequence[str], continuations: Sequence[str]) -> list[float]:
        raise BackendError(f"{self.base_url}/chat/completions cannot score a given continuation (chat servers "
                           "return log-probabilities of the tokens they generate only)")

    def score_choices(self, prompt: str, options: Sequence[str]) -> list[float]:
        return self.score_choices_batch([prompt], [options])[0]

    def score_choices_batch(self, prompts: Sequence[str], options: Sequence[Sequence[str]]) -> list[list[float]]:
        """p(option) normalised over each prompt's options, from the ``top_logprobs``
        of the first answer token (greedy, one token): an option's probability sums
        the alternatives whose text, stripped, is the option's; one not among the
        top alternatives gets none (all absent: uniform). Options must differ in
        their first token, as True/False do."""
        if len(prompts) != len(options):
            raise ValueError(f"score_choices: {len(prompts)} prompts but {len(options)} option lists")
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(prompts))
        extra = {"logprobs": True, "top_logprobs": TOP_LOGPROBS}

        def run(item: tuple[str, Sequence[str]]) -> list[float]:
            payload = self._fields(self.messages(item[0]), 1, 0.0, 1.0, 1, (), 0, extra)
            choice = self._sample(payload, usage)[0]
            tops = first_token_alternatives(choice.get("logprobs"), f"{self.base_url}/chat/completions")
            weights = [sum(math.exp(lp) for token, lp in tops if token.strip() == option.strip())
                       for option in item[1]]
            total = sum(weights)
            return [w / total for w in weights] if total > 0 else [1.0 / len(weights)] * len(weights)

        results = self._map(run, list(zip(prompts, options)))
        usage.scored_tokens = len(prompts)
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return results

    def require_scores(self, selector: str, continuations: bool) -> None:
        """Fail now, naming ``selector`` and the server, when its expected scores need
        what this server cannot give: log p of a given continuation (``continuations``),
        or log-probabilities of the answer token at all (asked once with a probe)."""
        where = f"{self.base_url}/chat/completions ({self.model})"
        if continuations:
            raise BackendError(f"selector {selector} needs log p(entity | prompt) for MEV's expected score, which "
                               f"{where} cannot return (a chat server scores only the tokens it generates): use "
                               "--backend openai (a /v1/completions server with echo) or the sampled selector dual")
        try:
            self.score_choices_batch(["True or False?"], [[" True", " False"]])
        except BackendError as error:
            raise BackendError(f"selector {selector} needs the answer token's top_logprobs, which {where} did not "
                               f"return ({error}): use a sampled selector (dual, tfv, mev)") from None


def refuses_n(message: str) -> bool:
    """Whether an error is a 400 about the ``n`` parameter (a server without ``n``)."""
    return "HTTP 400" in message and re.search(r"(?<![\w-])['\"`]?n['\"`]?(?![\w-])", message.split("HTTP 400", 1)[1]) is not None


def first_token_alternatives(logprobs: Any, where: str) -> list[tuple[str, float]]:
    """(token, log p) of the first answer token's ``top_logprobs`` in a chat choice."""
    content = logprobs.get("content") if isinstance(logprobs, dict) else None
    if not isinstance(content, list) or not content or not isinstance(content[0], dict):
        raise BackendError(f"{where}: the answer has no 'logprobs.content' (does the server support logprobs?)")
    tops = content[0].get("top_logprobs")
    if not isinstance(tops, list) or not tops:
        tops = [content[0]]  # the chosen token only
    pairs = []
    for entry in tops:
        if not isinstance(entry, dict) or not isinstance(entry.get("token"), str) or not isinstance(
                entry.get("logprob"), (int, float)):
            raise BackendError(f"{where}: a 'logprobs.content[0].top_logprobs' entry lacks 'token' or 'logprob'")
        pairs.append((entry["token"], float(entry["logprob"])))
    return pairs
