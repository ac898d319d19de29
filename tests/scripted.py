"""A rule-driven backend for agent tests: answers are functions of the prompt.

Unlike :class:`dvvln.llm.scripted.ScriptedBackend`, which draws samples among
weighted alternatives, this one returns exactly the i-th scripted text as sample i
(and verifier answers as functions of the candidate and sample index), so the
tie-breaking and skip tests can fix candidate order and verification patterns."""

from __future__ import annotations

import math
import re

from dvvln.llm.base import TokenUsage


def prompt_kind(prompt: str) -> str:
    if prompt.rstrip().endswith("Masked entity:"):
        return "mev"
    if prompt.rstrip().endswith("Answer:"):
        return "tfv"
    return "nav"


def candidate_letter(prompt: str) -> str:
    """The candidate under verification (MEV: the action taken; TFV: the last action of
    the prompt, its candidate output -- an in-context example's comes before it)."""
    match = re.search(r"Action taken: ([A-Z]+)\.", prompt)
    return match.group(1) if match else re.findall(r"Action: ([A-Z]+)", prompt)[-1]


class RuleBackend:
    """nav(prompt) -> list of K texts; tfv/mev(letter, sample_index) -> text; logp(kind, letter, text) -> float."""

    name = "rules"

    def __init__(self, nav, tfv=None, mev=None, logp=None):
        self.nav, self.tfv, self.mev, self.logp = nav, tfv, mev, logp
        self.usage = TokenUsage()
        self.calls: list[tuple[str, int]] = []

    def generate(self, prompts, n=1, temperature=0.0, top_p=1.0, max_new_tokens=64, stop=(), seed=0):
        self.usage.calls += 1
        self.usage.prompts += len(prompts)
        kinds = {prompt_kind(p) for p in prompts}
        self.calls.append(("generate:" + ",".join(sorted(kinds)), len(prompts)))
        out = []
        for prompt in prompts:
            kind = prompt_kind(prompt)
            if kind == "nav":
                texts = self.nav(prompt)
                out.append([texts[i % len(texts)] for i in range(n)])
            else:
                rule = self.tfv if kind == "tfv" else self.mev
                out.append([rule(candidate_letter(prompt), i, prompt) for i in range(n)])
            self.usage.generated_tokens += n
        return out

    def score(self, prompts, continuations):
        self.usage.calls += 1
        self.calls.append(("score", len(prompts)))
        return [self.logp(prompt_kind(p), candidate_letter(p), c) for p, c in zip(prompts, continuations)]


def cot(letter: str, landmark: str = "door") -> str:
    return f" Prediction: {landmark}. View match: {letter} supports the prediction. Action: {letter}."


def log(p: float) -> float:
    return math.log(p)
