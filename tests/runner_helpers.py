"""Shared scripted backends for runner/eval tests."""

from dvvln.llm.base import prompt_seed
from tests.scripted import RuleBackend, cot


def seeded_nav(prompt):
    """Samples depend only on the prompt (the backend contract): pick among the listed letters."""
    letters = [part.split(".")[0].strip() for part in prompt.split("Observation: [")[-1].split("]")[0].split(", ")]
    r = prompt_seed(0, prompt)
    return [cot(letters[(r >> (4 * i)) % len(letters)]) for i in range(4)]


def rule_backend():
    return RuleBackend(
        nav=seeded_nav,
        tfv=lambda letter, i, p: " True" if (prompt_seed(i, p) % 3) else " False",
        mev=lambda letter, i, p: " sofa",
        logp=lambda kind, letter, c: -0.5 if c == " True" else -1.5,
    )
