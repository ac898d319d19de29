"""Normalised probabilities over a closed set of answers (e.g. True/False, option
letters) for any backend: the exact, sampling-free verification mode uses them."""

from __future__ import annotations

import math
from typing import Sequence

from dvvln.llm.base import LLMBackend


def normalize_logprobs(logprobs: Sequence[float]) -> list[float]:
    """Softmax of log-probabilities, stable for very negative values."""
    if not logprobs:
        return []
    top = max(logprobs)
    if top == float("-inf"):
        return [1.0 / len(logprobs)] * len(logprobs)
    weights = [math.exp(value - top) for value in logprobs]
    total = sum(weights)
    return [w / total for w in weights]


def score_choices(
    backend: LLMBackend, prompts: Sequence[str], options: Sequence[Sequence[str]]
) -> list[list[float]]:
    """For each prompt, p(option | prompt) normalised over its options.

    Uses the backend's own batched implementation when it has one (HFBackend reads
    single-token options from one forward pass), else one ``score`` call."""
    if len(prompts) != len(options):
        raise ValueError(f"score_choices: {len(prompts)} prompts but {len(options)} option lists")
    for index, option_list in enumerate(options):
        if not option_list:
            raise ValueError(f"score_choices: prompt {index} has no options")
    batched = getattr(backend, "score_choices_batch", None)
    if callable(batched):
        return batched(prompts, options)
    flat_prompts = [prompt for prompt, opts in zip(prompts, options) for _ in opts]
    flat_options = [option for opts in options for option in opts]
    scores = backend.score(flat_prompts, flat_options)
    results, cursor = [], 0
    for opts in options:
        results.append(normalize_logprobs(scores[cursor : cursor + len(opts)]))
        cursor += len(opts)
    return results
