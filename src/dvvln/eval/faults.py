"""Backend wrappers for fault-tolerance testing: injected failures, retries, crashes.

Why they live in the eval layer: they are harness tools for sharded and resumable
evaluation (the soak benchmark, the distributed tests), and they must be importable
inside Ray workers, which only see the installed package.

* :class:`FlakyBackend` raises :class:`InjectedFault` on a seeded fraction of calls
  (before the call reaches the model, or after it, as if the reply were lost).
* :class:`RetryingBackend` retries calls that failed with a transient error. Because
  a backend's samples depend only on (seed, prompt, sample index), a retried call
  returns exactly what the first attempt would have: retries never change results.
* :class:`CrashingBackend` SIGKILLs its own process on a given call, a real worker
  death for the driver to recover from.
* :class:`DigestAnswers` turns the random text of an untrained tiny model into
  well-formed navigation/verification answers chosen by a hash of that text, so tests
  and benchmarks exercise candidate disagreement and verification, and any change in
  the sampled text changes the trajectory.
* :class:`FaultPlan` builds the wrapper stack for one shard and attempt; it is
  picklable and is what ``run_sharded(wrap_backend=...)`` takes.
"""

from __future__ import annotations

import os
import random
import re
import signal
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

from dvvln.agent.prompts import MEV_ACTION_PREFIX, prompt_observation_options
from dvvln.env.seeds import digest_seed
from dvvln.llm.base import LLMBackend, TokenUsage

__all__ = [
    "InjectedFault",
    "BackendRetryError",
    "FlakyBackend",
    "RetryingBackend",
    "CrashingBackend",
    "DigestAnswers",
    "FaultPlan",
    "fault_counts",
]


class InjectedFault(RuntimeError):
    """A failure raised on purpose by :class:`FlakyBackend`."""


class BackendRetryError(RuntimeError):
    """A call still failed after every retry."""


class _Wrapper:
    """Passes ``name``, ``usage`` and any other attribute through to the inner backend."""

    def __init__(self, inner: LLMBackend):
        self.inner = inner
        self.counts: Counter = Counter()

    @property
    def name(self) -> str:
        return getattr(self.inner, "name", type(self.inner).__name__)

    @property
    def usage(self) -> TokenUsage:
        return self.inner.usage

    @usage.setter
    def usage(self, value: TokenUsage) -> None:
        # experiments.run_one swaps the usage record to measure one run alone
        self.inner.usage = value

    def __getattr__(self, attribute: str):
        if attribute == "inner":  # not yet set (e.g. while unpickling)
            raise AttributeError(attribute)
        return getattr(self.inner, attribute)


def fault_counts(backend) -> dict[str, int]:
    """Sum of the ``counts`` of every wrapper in a backend stack (injected, retries, ...),
    plus the innermost backend's own retry counter when it has one (``client_retries``,
    e.g. the OpenAI-compatible client retrying 503s)."""
    total: Counter = Counter()
    layer = backend
    while isinstance(layer, _Wrapper):
        total.update(layer.counts)
        layer = layer.inner
    own = getattr(layer, "retries", None)
    if isinstance(own, int) and not isinstance(own, bool) and own:
        total["client_retries"] += own
    return dict(total)


class FlakyBackend(_Wrapper):
    """Raises :class:`InjectedFault` on a seeded ``rate`` of generate/score calls.

    ``when="before"``: the call never reaches the model. ``when="after"``: the model
    does the work (and its usage is counted) but the reply is lost. The draws come from
    ``random.Random(seed)`` in call order, so one seed gives one failure pattern.
    """

    def __init__(self, inner: LLMBackend, rate: float = 0.1, seed: int = 0, when: str = "before"):
        super().__init__(inner)
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"fault rate must be in [0, 1), got {rate}")
        if when not in ("before", "after"):
            raise ValueError(f"when must be 'before' or 'after', got {when!r}")
        self.rate = rate
        self.when = when
        self._draws = random.Random(seed)

    def _call(self, method: str, *args, **kwargs):
        self.counts["calls"] += 1
        fail = self._draws.random() < self.rate
        if fail and self.when == "before":
            self.counts["injected"] += 1
            raise InjectedFault(f"injected failure of {method} (call {self.counts['calls']})")
        result = getattr(self.inner, method)(*args, **kwargs)
        if fail:
            self.counts["injected"] += 1
            raise InjectedFault(f"injected loss of the {method} reply (call {self.counts['calls']})")
        return result

    def generate(self, prompts, n=1, temperature=0.0, top_p=1.0, max_new_tokens=64, stop=(), seed=0):
        return self._call("generate", prompts, n=n, temperature=temperature, top_p=top_p,
                          max_new_tokens=max_new_tokens, stop=stop, seed=seed)

    def score(self, prompts, continuations):
        return self._call("score", prompts, continuations)


#: Errors worth retrying by default: injected faults and network-level failures.
TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (InjectedFault, ConnectionError, TimeoutError)


class RetryingBackend(_Wrapper):
    """Retries generate/score calls that raise one of ``retry_on``.

    Waits ``backoff_seconds * 2**k`` before retry k+1 (0 by default: tests and
    loopback servers need no wait). After ``attempts`` failures it raises
    :class:`BackendRetryError` naming the method and the last error.
    """

    def __init__(self, inner: LLMBackend, attempts: int = 4,
                 retry_on: Sequence[type[BaseException]] = TRANSIENT_ERRORS, backoff_seconds: float = 0.0):
        super().__init__(inner)
        if attempts < 1:
            raise ValueError(f"attempts must be >= 1, got {attempts}")
        self.attempts = attempts
        self.retry_on = tuple(retry_on)
        self.backoff_seconds = backoff_seconds

    def _call(self, method: str, *args, **kwargs):
        last: Optional[BaseException] = None
        for attempt in range(self.attempts):
            if attempt:
                self.counts["retries"] += 1
                if self.backoff_seconds > 0:
                    time.sleep(self.backoff_seconds * 2 ** (attempt - 1))
            try:
                return getattr(self.inner, method)(*args, **kwargs)
            except self.retry_on as error:
                last = error
        self.counts["gave_up"] += 1
        raise BackendRetryError(
            f"backend {self.name}: {method} failed {self.attempts} times; last error: {last}"
        ) from last

    def generate(self, prompts, n=1, temperature=0.0, top_p=1.0, max_new_tokens=64, stop=(), seed=0):
        return self._call("generate", prompts, n=n, temperature=temperature, top_p=top_p,
                          max_new_tokens=max_new_tokens, stop=stop, seed=seed)

    def score(self, prompts, continuations):
        return self._call("score", prompts, continuations)


class CrashingBackend(_Wrapper):
    """SIGKILLs its own process when call number ``after_calls`` (1-based) starts:
    the worker dies mid-shard with no cleanup, like an OOM kill or a lost node."""

    def __init__(self, inner: LLMBackend, after_calls: int):
        super().__init__(inner)
        if after_calls < 1:
            raise ValueError(f"after_calls must be >= 1, got {after_calls}")
        self.after_calls = after_calls

    def _tick(self) -> None:
        self.counts["calls_before_crash"] += 1
        if self.counts["calls_before_crash"] >= self.after_calls:
            os.kill(os.getpid(), signal.SIGKILL)

    def generate(self, prompts, n=1, temperature=0.0, top_p=1.0, max_new_tokens=64, stop=(), seed=0):
        self._tick()
        return self.inner.generate(prompts, n=n, temperature=temperature, top_p=top_p,
                                   max_new_tokens=max_new_tokens, stop=stop, seed=seed)

    def score(self, prompts, continuations):
        self._tick()
        return self.inner.score(prompts, continuations)


_ACTION_TAKEN = re.compile(re.escape(MEV_ACTION_PREFIX) + r"(.*)")
_WORD = re.compile(r"[a-z]+")


def prompt_letters(prompt: str) -> list[str]:
    """Option letters of the last observation in a prompt (the query, not the example)."""
    return [option.split(".", 1)[0] for option in prompt_observation_options(prompt)]


class DigestAnswers(_Wrapper):
    """Maps every generated text to a well-formed answer picked by a hash of that text.

    Navigation prompts get ``Prediction: ... Action: X.`` with X among the prompt's
    option letters; True/False prompts get ``True`` or ``False``; masked-entity prompts
    get a word of the action taken (or nothing). The answer is a function of the real
    sampled text, so reproducibility of the sampling is still what is being tested.
    ``score`` passes through unchanged.
    """

    def generate(self, prompts, n=1, temperature=0.0, top_p=1.0, max_new_tokens=64, stop=(), seed=0):
        outputs = self.inner.generate(prompts, n=n, temperature=temperature, top_p=top_p,
                                      max_new_tokens=max_new_tokens, stop=stop, seed=seed)
        return [[self._answer(prompt, text) for text in texts] for prompt, texts in zip(prompts, outputs)]

    def score(self, prompts, continuations):
        return self.inner.score(prompts, continuations)

    def _answer(self, prompt: str, text: str) -> str:
        value = digest_seed(text)
        cue = prompt.rstrip()
        if cue.endswith("Answer:"):
            self.counts["digest_tfv"] += 1
            return " True" if value % 2 else " False"
        if cue.endswith("Masked entity:"):
            self.counts["digest_mev"] += 1
            taken = _ACTION_TAKEN.findall(prompt)
            words = _WORD.findall(taken[-1].lower()) if taken else []
            choices = words + [""]
            return " " + choices[value % len(choices)]
        letters = prompt_letters(prompt)
        if not letters:
            return text
        self.counts["digest_nav"] += 1
        letter = letters[value % len(letters)]
        return f" Prediction: landmark {value % 7}. View match: {letter} supports the prediction. Action: {letter}."


@dataclass
class FaultPlan:
    """The wrapper stack for one shard attempt: ``plan(backend, shard, attempt)``.

    Order, innermost first: digest answers (optional), crash (only on the listed shards
    and attempts), flaky failures, retries. Failure draws are seeded by
    (seed, shard, attempt), so a replacement worker sees a different but fixed pattern.
    """

    rate: float = 0.0
    seed: int = 0
    attempts: int = 4
    when: str = "before"
    digest: bool = False
    crash_after_calls: Optional[int] = None
    crash_shards: Sequence[int] = (0,)
    crash_attempts: Sequence[int] = (0,)
    extra: dict = field(default_factory=dict)

    def __call__(self, backend: LLMBackend, shard: int = 0, attempt: int = 0) -> LLMBackend:
        layer = backend
        if self.digest:
            layer = DigestAnswers(layer)
        if self.crash_after_calls is not None and shard in self.crash_shards and attempt in self.crash_attempts:
            layer = CrashingBackend(layer, self.crash_after_calls)
        if self.rate > 0:
            seed = digest_seed(f"{self.seed}:{shard}:{attempt}")
            layer = FlakyBackend(layer, self.rate, seed, self.when)
            layer = RetryingBackend(layer, self.attempts)
        return layer


BackendWrap = Callable[[LLMBackend, int, int], LLMBackend]
