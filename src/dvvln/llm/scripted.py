"""A deterministic, rule-driven backend: the second real implementation of
:class:`~dvvln.llm.base.LLMBackend`.

It answers from a user-supplied function of the prompt, which returns either one
text or a weighted set of alternatives. Sampling draws among the alternatives with
a random stream seeded from (seed, sample index, prompt), exactly like
:class:`~dvvln.llm.hf.HFBackend`; ``score`` returns the log-probability of the same
distribution, so generation and scoring agree. Used for fast tests of the agent
and evaluation layers and for demos where the model's behaviour must be known.
"""

from __future__ import annotations

import math
import random
import re
import time
from typing import Callable, Mapping, Optional, Sequence, Union

from dvvln.llm.base import TokenUsage
from dvvln.llm.choices import normalize_logprobs
from dvvln.llm.util import check_generate_args, cut_at_stop, row_seed, UsageAccounting

Alternatives = Union[str, Sequence[str], Sequence[tuple[str, float]], Mapping[str, float]]
Responder = Callable[[str], Alternatives]

#: Floor for the probability of a continuation no alternative produces.
UNSEEN_LOGPROB = math.log(1e-9)


def _row_rng(seed: int, sample_index: int, prompt: str) -> random.Random:
    return random.Random(row_seed(seed, sample_index, prompt))


def count_tokens(text: str) -> int:
    """Whitespace-and-punctuation pieces: a stable stand-in for model tokens."""
    return len(re.findall(r"\w+|[^\w\s]", text))


def normalize_alternatives(value: Alternatives, prompt_index: int = 0) -> list[tuple[str, float]]:
    """(text, probability) pairs summing to 1, in the responder's order."""
    if isinstance(value, str):
        pairs = [(value, 1.0)]
    elif isinstance(value, Mapping):
        pairs = [(str(k), float(v)) for k, v in value.items()]
    else:
        pairs = []
        for item in value:
            if isinstance(item, str):
                pairs.append((item, 1.0))
            elif isinstance(item, (tuple, list)) and len(item) == 2:
                pairs.append((str(item[0]), float(item[1])))
            else:
                raise ValueError(
                    f"scripted responder, prompt {prompt_index}: alternative {item!r} is neither "
                    "a text nor a (text, weight) pair"
                )
    if not pairs:
        raise ValueError(f"scripted responder, prompt {prompt_index}: no alternatives returned")
    if any(weight < 0 or not math.isfinite(weight) for _, weight in pairs):
        raise ValueError(f"scripted responder, prompt {prompt_index}: weights must be finite and >= 0")
    total = sum(weight for _, weight in pairs)
    if total <= 0:
        raise ValueError(f"scripted responder, prompt {prompt_index}: weights sum to zero")
    return [(text, weight / total) for text, weight in pairs]


def _truncate_tokens(text: str, max_new_tokens: int) -> str:
    if max_new_tokens <= 0:
        return ""
    pieces = list(re.finditer(r"\w+|[^\w\s]", text))
    if len(pieces) <= max_new_tokens:
        return text
    return text[: pieces[max_new_tokens - 1].end()]


class ScriptedBackend(UsageAccounting):
    """Rule-driven backend.

    ``respond(prompt)`` returns a text, a list of texts (equal weights), a list of
    (text, weight) pairs or a {text: weight} mapping. Greedy decoding
    (temperature 0) returns the most probable alternative (the first on ties);
    sampling draws among them. ``scorer(prompt, continuation) -> log-prob``
    overrides the default score, which is the log of the total probability of
    alternatives that begin with the continuation (after stripping spaces).
    """

    def __init__(
        self,
        respond: Responder,
        scorer: Optional[Callable[[str, str], float]] = None,
        name: str = "scripted",
    ) -> None:
        self.respond = respond
        self.scorer = scorer
        self.name = name
        self.usage = TokenUsage()
        self.last_usage = TokenUsage()

    @classmethod
    def from_rules(
        cls,
        rules: Sequence[tuple[str, Alternatives]],
        default: Alternatives = "",
        name: str = "scripted-rules",
    ) -> "ScriptedBackend":
        """First rule whose regular expression matches the prompt answers."""
        compiled = [(re.compile(pattern, re.S), answer) for pattern, answer in rules]

        def respond(prompt: str) -> Alternatives:
            for pattern, answer in compiled:
                if pattern.search(prompt):
                    return answer
            return default

        return cls(respond, name=name)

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
        results: list[list[str]] = []
        for index, prompt in enumerate(prompts):
            usage.prompt_tokens += count_tokens(prompt)
            pairs = normalize_alternatives(self.respond(prompt), index)
            if temperature == 0:
                best = max(range(len(pairs)), key=lambda k: (pairs[k][1], -k))
                picks = [pairs[best][0]] * n
            else:
                picks = [self._sample(pairs, temperature, top_p, _row_rng(seed, j, prompt)) for j in range(n)]
            texts = [cut_at_stop(_truncate_tokens(text, max_new_tokens), stop)[0] for text in picks]
            usage.generated_tokens += sum(count_tokens(t) for t in (texts[:1] if temperature == 0 else texts))
            results.append(texts)
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return results

    @staticmethod
    def _sample(pairs: list[tuple[str, float]], temperature: float, top_p: float, rng: random.Random) -> str:
        """Temperature reshapes the weights (p^(1/T)); top_p keeps the smallest
        most-probable set reaching top_p."""
        weights = [p ** (1.0 / temperature) if p > 0 else 0.0 for _, p in pairs]
        total = sum(weights)
        weights = [w / total for w in weights]
        order = sorted(range(len(pairs)), key=lambda k: (-weights[k], k))
        kept, mass = [], 0.0
        for k in order:
            if mass >= top_p:
                break
            kept.append(k)
            mass += weights[k]
        kept.sort()
        draw = rng.random() * sum(weights[k] for k in kept)
        for k in kept:
            draw -= weights[k]
            if draw < 0:
                return pairs[k][0]
        return pairs[kept[-1]][0]

    def score(self, prompts: Sequence[str], continuations: Sequence[str]) -> list[float]:
        if len(prompts) != len(continuations):
            raise ValueError(f"score: {len(prompts)} prompts but {len(continuations)} continuations")
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(prompts))
        values = []
        for index, (prompt, continuation) in enumerate(zip(prompts, continuations)):
            usage.prompt_tokens += count_tokens(prompt)
            usage.scored_tokens += count_tokens(continuation)
            if self.scorer is not None:
                values.append(float(self.scorer(prompt, continuation)))
                continue
            if not continuation.strip():
                values.append(0.0)
                continue
            wanted = continuation.strip()
            pairs = normalize_alternatives(self.respond(prompt), index)
            mass = sum(p for text, p in pairs if text.strip().startswith(wanted))
            values.append(math.log(mass) if mass > 0 else UNSEEN_LOGPROB)
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return values

    def score_choices(self, prompt: str, options: Sequence[str]) -> list[float]:
        """Option probabilities normalised over the options."""
        return normalize_logprobs(self.score([prompt] * len(options), list(options)))
