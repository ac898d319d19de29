"""Small helpers shared by every backend (no torch import, so the scripted and
HTTP backends stay light)."""

from __future__ import annotations

from typing import Optional, Sequence

from dvvln.llm.base import TokenUsage, prompt_seed


def row_seed(seed: int, sample_index: int, prompt: str) -> int:
    """The seed of one sample of one prompt (:func:`dvvln.llm.base.prompt_seed`): a
    prompt's samples depend only on (seed, sample index, prompt text), never on the
    batch it travels in."""
    return prompt_seed(seed, prompt, sample_index)


def common_prefix_length(a: Sequence[int], b: Sequence[int]) -> int:
    length = min(len(a), len(b))
    for index in range(length):
        if a[index] != b[index]:
            return index
    return length


def apply_chat_template(tokenizer, user: str, system: Optional[str] = None) -> str:
    """Wrap text in the tokenizer's chat template (instruct models answer better);
    unchanged when the tokenizer has none."""
    if not getattr(tokenizer, "chat_template", None):
        return user
    messages = ([{"role": "system", "content": system}] if system else []) + [{"role": "user", "content": user}]
    return tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)


def cut_at_stop(text: str, stop: Sequence[str]) -> tuple[str, bool]:
    """Text before the earliest stop string, and whether one was found."""
    cut = len(text)
    for token in stop:
        if token:
            index = text.find(token)
            if 0 <= index < cut:
                cut = index
    return text[:cut], cut < len(text)


def normalize_stop(stop: Sequence[str] | str | None) -> tuple[str, ...]:
    """Accept one string or a sequence; drop empty strings (they would cut everything)."""
    if stop is None:
        return ()
    if isinstance(stop, str):
        stop = [stop]
    return tuple(s for s in stop if s)


def validate_sampling(n: int, temperature: float, top_p: float, max_new_tokens: int) -> None:
    """The argument checks every backend applies before doing any work."""
    import math

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if temperature < 0 or not math.isfinite(temperature):
        raise ValueError(f"temperature must be a finite number >= 0, got {temperature}")
    if not 0 < top_p <= 1:
        raise ValueError(f"top_p must be in (0, 1], got {top_p}")
    if max_new_tokens < 0:
        raise ValueError(f"max_new_tokens must be >= 0, got {max_new_tokens}")


def check_generate_args(prompts, n: int, temperature: float, top_p: float, max_new_tokens: int, stop) -> tuple[str, ...]:
    """Validate a ``generate`` call the same way in every backend; returns the stop strings."""
    if isinstance(prompts, str):
        raise TypeError("prompts must be a sequence of strings, not one string")
    validate_sampling(n, temperature, top_p, max_new_tokens)
    return normalize_stop(stop)


class UsageAccounting:
    """Keeps ``usage`` (running totals) and ``last_usage`` (the latest call) in step."""

    usage: TokenUsage
    last_usage: TokenUsage

    def _account(self, usage: TokenUsage) -> None:
        self.last_usage = usage
        self.usage.add(usage)
