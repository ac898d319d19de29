"""Controlled verifiers: TFV and MEV that know the teacher action and are right with a
chosen probability q.

They answer the question the model's verifiers cannot: how good must a verifier be
before dual verification pays off, and does the selection machinery turn verifier
signal into navigation success? They take the place of a model verifier wherever one
is chosen (``--tfv oracle:0.8 --mev oracle:0.8``) and make no model call.

- The truth of a candidate is whether its action is one of the teacher's at that state
  (:mod:`dvvln.env.teacher`, set on the context by the evaluation runner).
- TFV: each of the P judgements is correct with probability q: True for a teacher
  candidate, False for any other. S_TFV counts the Trues.
- MEV: for each of the R masked entities (the same ones the model's MEV masks), each of
  the P recoveries is correct with probability q: the entity recovered for a teacher
  candidate, not recovered for any other. S_MEV counts the recoveries.
- Every judgement is its own draw, seeded from the run's seed, the check, the episode,
  the step, the candidate (its action and first sample index) and the sample, so runs
  reproduce and do not depend on batching. The TFV and MEV draws of a state are the same
  in every row of a study that reaches it (common random numbers across rows).

At q = 0.5 the judgements carry no information; at q = 1 a teacher candidate scores
the maximum and every other scores zero, so dual executes a teacher candidate whenever
one is among the candidates: the candidate ceiling.
"""

from __future__ import annotations

from typing import Optional

from dvvln.agent.verification import Candidate, DecisionContext, MaskedEntityVerifier, VerifierStats
from dvvln.env.seeds import derive_seed

MODEL = "model"
ORACLE = "oracle"


def parse_verifier_spec(spec: str, option: str = "verifier") -> Optional[float]:
    """``model`` -> None; ``oracle:Q`` (0 <= Q <= 1) -> Q. Anything else is a ValueError
    that names the option."""
    text = str(spec).strip().lower()
    if text == MODEL:
        return None
    head, _, value = text.partition(":")
    if head == ORACLE and value:
        try:
            quality = float(value)
        except ValueError:
            quality = None
        if quality is not None and 0.0 <= quality <= 1.0:
            return quality
    raise ValueError(f"{option}: {spec!r} is not 'model' or 'oracle:Q' with Q in [0, 1] (e.g. oracle:0.8)")


def verifier_label(spec: str, option: str = "verifier") -> str:
    """The canonical form of a spec, as runs record it (``model`` or ``oracle:0.8``)."""
    quality = parse_verifier_spec(spec, option)
    return MODEL if quality is None else f"{ORACLE}:{quality:g}"


def _draw(seed: int, *parts: object) -> float:
    """A uniform number in [0, 1) for one judgement."""
    return derive_seed(seed, *parts) / float(1 << 63)


def is_teacher(context: DecisionContext, candidate: Candidate) -> bool:
    if context.teacher is None:
        raise ValueError(
            f"episode {context.episode_id} step {context.step}: a controlled verifier needs the teacher action "
            "on the decision context (the evaluation runner sets it; set DecisionContext.teacher when driving the "
            "navigator by hand)"
        )
    return candidate.letter in context.teacher


class ControlledTrueFalseVerifier:
    """S_TFV from P judgements, each right with probability ``quality``."""

    controlled = True

    def __init__(self, quality: float, samples: int = 4):
        self.quality = quality
        self.samples = samples
        self.name = "tfv"  # the model TFV's seed stream name: see the module notes
        self.stats = VerifierStats()

    def verify(self, backend, items, seed):
        for context, candidate in items:
            truth = is_teacher(context, candidate)
            marks = []
            for sample in range(self.samples):
                right = _draw(seed, "tfv", context.episode_id, context.step, candidate.letter,
                              candidate.first_sample, sample) < self.quality
                marks.append("T" if right == truth else "F")
                self.stats.tfv_judgements += 1
            candidate.tfv_pattern += "".join(marks)
            candidate.tfv_score += marks.count("T")


class ControlledMaskedEntityVerifier:
    """S_MEV from R entities x P recoveries, each right with probability ``quality``."""

    controlled = True

    def __init__(self, quality: float, entities: int = 1, samples: int = 4, salience: str = "window"):
        self.quality = quality
        self.samples = samples
        self.entities = entities
        self.name = "mev"
        self.stats = VerifierStats()
        # only its choice of masked entities is used: the same ones the model's MEV masks
        self._masking = MaskedEntityVerifier(entities=entities, samples=samples, salience=salience)

    def verify(self, backend, items, seed):
        if self._masking.salience == "predicted":
            for context, candidate in items:
                if candidate.prediction and candidate.prediction not in context.predictions:
                    context.predictions.append(candidate.prediction)
        for context, candidate in items:
            truth = is_teacher(context, candidate)
            for index, _ in enumerate(self._masking.masked(context)):
                marks = []
                for sample in range(self.samples):
                    right = _draw(seed, "mev", context.episode_id, context.step, candidate.letter,
                                  candidate.first_sample, index, sample) < self.quality
                    recovered = right == truth
                    marks.append("T" if recovered else "F")
                    self.stats.mev_recoveries += 1
                    self.stats.mev_exact += recovered
                candidate.mev_pattern += ("|" if candidate.mev_pattern else "") + "".join(marks)
                candidate.mev_score += marks.count("T")
