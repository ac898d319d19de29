"""True-False Verification (TFV) and Masked-Entity Verification (MEV).

Each verifier scores (context, candidate) pairs in one batched backend call. Sampled
mode follows the paper: P sampled judgements, the score counts successes. Expected
mode replaces the P samples by P times the model's probability from one scored pass
(same expectation, no sampling noise); it is reported under its own selector name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Protocol, Sequence

from dvvln.agent.entities import salient_entities
from dvvln.agent.parser import parse_entity_answer, parse_true_false
from dvvln.agent.prompts import (
    build_mev_prompt,
    build_tfv_prompt,
    mask_entity,
    normalize_entity,
    tfv_prompt_from_navigation,
)
from dvvln.env.observations import Observation
from dvvln.env.seeds import derive_seed
from dvvln.llm.base import LLMBackend
from dvvln.llm.choices import score_choices


@dataclass
class DecisionContext:
    """Everything a decision at one step of one episode depends on."""

    episode_id: str
    step: int
    instruction: str
    observation: Observation
    history: list[str]
    entities: list[str] = field(default_factory=list)
    #: the prompt the candidates were sampled from (set by the navigator); TFV extends it
    navigation_prompt: str = ""
    #: the candidates' predicted landmarks in decoding order (MEV's "predicted" salience)
    predictions: list[str] = field(default_factory=list)
    #: the teacher's option letters here (env.teacher; set by the evaluation runner):
    #: read only by controlled verifiers and by the traces, never by a model verifier
    teacher: Optional[frozenset] = None
    #: masked instructions by salience rule and entity count, computed once per decision
    #: (see MaskedEntityVerifier.masked)
    masked_cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def option_texts(self) -> list[str]:
        return [o.text for o in self.observation.options]


@dataclass
class Candidate:
    letter: str
    cot: str
    prediction: Optional[str]
    votes: int = 1
    first_sample: int = 0
    tfv_pattern: str = ""
    mev_pattern: str = ""
    mev_semantic: float = 0.0
    tfv_score: float = 0.0
    mev_score: float = 0.0

    @property
    def score(self) -> float:
        return self.tfv_score + self.mev_score

    def action_text(self, observation: Observation) -> str:
        option = observation.option(self.letter)
        return option.text if option else self.letter

    def trace(self) -> dict:
        return {
            "letter": self.letter, "cot": self.cot, "votes": self.votes, "tfv": self.tfv_pattern,
            "mev": self.mev_pattern, "tfv_score": round(self.tfv_score, 4), "mev_score": round(self.mev_score, 4),
            "mev_semantic": round(self.mev_semantic, 4), "score": round(self.score, 4),
        }


@dataclass
class VerifierStats:
    tfv_unparsable: int = 0
    tfv_judgements: int = 0
    mev_recoveries: int = 0
    mev_exact: int = 0
    mev_semantic: int = 0


class Verifier(Protocol):
    name: str

    def verify(self, backend: LLMBackend, items: Sequence[tuple[DecisionContext, Candidate]], seed: int) -> None:
        """Fill in the candidates' scores and patterns."""
        ...


def _sampling_kwargs(samples: int, temperature: float, top_p: float, seed: int, max_new_tokens: int) -> dict:
    return dict(n=samples, temperature=temperature, top_p=top_p, max_new_tokens=max_new_tokens, stop=("\n",), seed=seed)


class TrueFalseVerifier:
    """S_TFV = number of True among P sampled judgements (or P * p(True) in expected mode)."""

    def __init__(self, samples: int = 4, temperature: float = 1.0, top_p: float = 1.0, expected: bool = False):
        self.samples = samples
        self.temperature = temperature
        self.top_p = top_p
        self.expected = expected
        self.name = "tfv-ev" if expected else "tfv"
        self.stats = VerifierStats()

    def prompt(self, context: DecisionContext, candidate: Candidate) -> str:
        if context.navigation_prompt:
            return tfv_prompt_from_navigation(context.navigation_prompt, candidate.cot)
        return build_tfv_prompt(context.instruction, context.option_texts, context.history, candidate.cot)

    def verify(self, backend, items, seed):
        if not items:
            return
        prompts = [self.prompt(c, k) for c, k in items]
        if self.expected:
            # p(True) normalised over {True, False}: one forward pass per prompt when
            # both answers are single tokens (HFBackend), else two scored continuations
            probabilities = score_choices(backend, prompts, [[" True", " False"]] * len(prompts))
            for (_, candidate), (p_true, _) in zip(items, probabilities):
                candidate.tfv_score = self.samples * p_true
                candidate.tfv_pattern = f"p={p_true:.3f}"
            return
        outputs = backend.generate(prompts, **_sampling_kwargs(self.samples, self.temperature, self.top_p, seed, 3))
        for (_, candidate), answers in zip(items, outputs):
            pattern = []
            for answer in answers:
                verdict = parse_true_false(answer)
                self.stats.tfv_judgements += 1
                if verdict is None:
                    self.stats.tfv_unparsable += 1
                pattern.append("T" if verdict else ("F" if verdict is False else "?"))
            candidate.tfv_pattern += "".join(pattern)
            candidate.tfv_score += pattern.count("T")


def semantic_match(answer: str, entity: str) -> bool:
    """A looser match reported beside the exact one: the entity's last word (its head
    noun) appears in the answer, or the word sets overlap by at least half."""
    a, e = set(normalize_entity(answer).split()), normalize_entity(entity).split()
    if not a or not e:
        return False
    if e[-1] in a:
        return True
    return len(a & set(e)) / len(a | set(e)) >= 0.5


SALIENCE_RULES = ("window", "predicted")
"""How MEV picks the R salient entities of a step (the paper does not say):

window     a window over the instruction's entities that slides with the step index
predicted  the landmarks the step's candidates predicted ("Prediction: ..."), distinct,
           in decoding order, those that occur in the instruction; the window's
           entities, then the instruction's others in order, fill what is left of R.
           Every candidate of the step is checked on the same entities, so the
           scores stay comparable across candidates.
"""


class MaskedEntityVerifier:
    """S_MEV = sum over R masked entities of exact recoveries among P samples."""

    def __init__(self, entities: int = 1, samples: int = 4, temperature: float = 1.0, top_p: float = 1.0,
                 expected: bool = False, salience: str = "window"):
        if salience not in SALIENCE_RULES:
            raise ValueError(f"unknown MEV salience rule {salience!r}: choose from {', '.join(SALIENCE_RULES)}")
        self.entities = entities
        self.samples = samples
        self.temperature = temperature
        self.top_p = top_p
        self.expected = expected
        self.salience = salience
        self.name = "mev-ev" if expected else "mev"
        self.stats = VerifierStats()

    def masked(self, context: DecisionContext) -> list[tuple[str, str]]:
        """(entity, masked instruction) pairs for the R salient entities of this step
        (cached on the context: every candidate and every adaptive round asks again)."""
        key = (self.salience, self.entities)
        cached = context.masked_cache.get(key)
        if cached is not None:
            return cached
        chosen: list[str] = []
        pairs = []

        def take(entity: str) -> None:
            if len(pairs) >= self.entities or not entity or normalize_entity(entity) in chosen:
                return
            try:
                pairs.append((entity, mask_entity(context.instruction, entity)))
            except ValueError:
                return  # not in the instruction's surface form (a paraphrase, an extractor's normalisation)
            chosen.append(normalize_entity(entity))

        if self.salience == "predicted":
            for prediction in context.predictions:
                take(prediction)
        for entity in salient_entities(context.entities, context.step, self.entities):
            take(entity)
        if len(pairs) < self.entities and self.salience == "predicted":
            for entity in context.entities:
                take(entity)
        context.masked_cache[key] = pairs
        return pairs

    def verify(self, backend, items, seed):
        jobs = []  # (candidate, entity, prompt)
        if self.salience == "predicted":
            for context, candidate in items:
                if candidate.prediction and candidate.prediction not in context.predictions:
                    context.predictions.append(candidate.prediction)
        for context, candidate in items:
            for entity, masked in self.masked(context):
                prompt = build_mev_prompt(masked, context.option_texts, context.history, candidate.action_text(context.observation))
                jobs.append((candidate, entity, prompt))
        if not jobs:
            return
        prompts = [p for _, _, p in jobs]
        if self.expected:
            logps = backend.score(prompts, [" " + entity for _, entity, _ in jobs])
            for (candidate, _, _), lp in zip(jobs, logps):
                p = math.exp(lp)
                candidate.mev_score += self.samples * p
                candidate.mev_pattern += ("|" if candidate.mev_pattern else "") + f"p={p:.3f}"
            return
        outputs = backend.generate(prompts, **_sampling_kwargs(self.samples, self.temperature, self.top_p, seed, 8))
        for (candidate, entity, _), answers in zip(jobs, outputs):
            target = normalize_entity(entity)
            marks = []
            for answer in answers:
                recovered = parse_entity_answer(answer)
                exact = normalize_entity(recovered) == target
                semantic = semantic_match(recovered, entity)
                self.stats.mev_recoveries += 1
                self.stats.mev_exact += exact
                self.stats.mev_semantic += semantic
                candidate.mev_semantic += semantic
                marks.append("T" if exact else "F")
            candidate.mev_pattern += ("|" if candidate.mev_pattern else "") + "".join(marks)
            candidate.mev_score += marks.count("T")
