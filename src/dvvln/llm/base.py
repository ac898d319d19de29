"""The one seam between the agent and any language model.

Every backend (local Hugging Face, vLLM, an OpenAI-compatible server, scripted test
backends) implements :class:`LLMBackend`. Calls are batched: the agent sends all
prompts of a phase for all active episodes at once, so backends can batch, cache
prefixes and parallelise as they see fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

from dvvln.env.seeds import digest_seed


@dataclass
class TokenUsage:
    """Running token and call accounting, for cost-per-decision reports."""

    calls: int = 0
    prompts: int = 0
    prompt_tokens: int = 0
    generated_tokens: int = 0
    scored_tokens: int = 0
    seconds: float = 0.0
    #: Prompt tokens served from a head prefilled once for several prompts (HF backend).
    cached_prompt_tokens: int = 0
    #: HTTP backends: answers served from the request cache (no request sent, no token
    #: paid) and requests sent to the server (retries not counted)
    cache_hits: int = 0
    requests: int = 0

    def add(self, other: "TokenUsage") -> None:
        self.calls += other.calls
        self.prompts += other.prompts
        self.prompt_tokens += other.prompt_tokens
        self.generated_tokens += other.generated_tokens
        self.scored_tokens += other.scored_tokens
        self.seconds += other.seconds
        self.cached_prompt_tokens += other.cached_prompt_tokens
        self.cache_hits += other.cache_hits
        self.requests += other.requests

    def as_dict(self) -> dict:
        return {
            "calls": self.calls,
            "prompts": self.prompts,
            "prompt_tokens": self.prompt_tokens,
            "generated_tokens": self.generated_tokens,
            "scored_tokens": self.scored_tokens,
            "seconds": round(self.seconds, 4),
            "cached_prompt_tokens": self.cached_prompt_tokens,
            "cache_hits": self.cache_hits,
            "requests": self.requests,
        }

    def cache_counts(self) -> dict:
        """Answers served from the request cache and requests sent."""
        return {"cache_hits": self.cache_hits, "requests": self.requests}


@dataclass
class GenerationRequest:
    """Sampling settings shared by every prompt of one batched call.

    temperature == 0 means greedy decoding (then n identical texts are returned
    without sampling). ``seed`` makes sampling reproducible: the same prompts,
    settings and seed give the same texts.
    """

    n: int = 1
    temperature: float = 0.0
    top_p: float = 1.0
    max_new_tokens: int = 64
    stop: Sequence[str] = field(default_factory=tuple)
    seed: int = 0


def prompt_seed(seed: int, prompt: str, index: int = 0) -> int:
    """A 63-bit seed for one prompt (and sample index) of a call, independent of the batch."""
    return digest_seed(f"{seed}\x00{index}\x00{prompt}", bits=63)


@runtime_checkable
class LLMBackend(Protocol):
    """Batched text generation and continuation scoring."""

    name: str
    usage: TokenUsage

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
        """Return ``n`` completions for every prompt (outer list aligned with prompts).

        Completions are cut before the first stop string (the stop string excluded).

        Reproducibility contract: the samples for a prompt depend only on (seed, the
        prompt text, the sample index, the settings), never on which other prompts share
        the batch or their order. Backends derive a per-prompt stream, e.g. with
        :func:`prompt_seed`. This is what makes resumed and sharded runs identical to
        one uninterrupted run.

        A backend that keeps prompt states from one call for later ones may offer
        ``clear_prefix_cache()``: the evaluation runner calls it at the start of every
        lock-step group, so what a group computes does not depend on the groups before
        it (reused states change the arithmetic a little, and a resumed run lacks them).
        """
        ...

    def score(self, prompts: Sequence[str], continuations: Sequence[str]) -> list[float]:
        """Return log p(continuation | prompt), summed over the continuation's tokens."""
        ...
