"""The DV-VLN decision procedure, batched over many episodes.

Per step: sample K chain-of-thought answers per episode (one backend call for all
episodes; with ``greedy_candidate`` the first is the temperature-0 decode, one more
call), keep the distinct parsable actions in decoding order, execute at once when
they all agree, and otherwise let the selector verify and choose (one call per
verifier for all episodes).

It is an env ``NavAgent`` (``reset``/``act``), driven by the one episode loop
``dvvln.env.agents.run_agent`` like the reference agents; the evaluation runner splits
``act`` into :meth:`Navigator.contexts` and :meth:`Navigator.decide` to trace and cost it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Optional, Sequence

from dvvln.agent.entities import EntityExtractor, LexicalEntityExtractor
from dvvln.agent.parser import FALLBACK_RULE, parse_cot
from dvvln.agent.prompts import build_navigation_prompt
from dvvln.agent.selectors import Selector
from dvvln.agent.verification import Candidate, DecisionContext
from dvvln.env.datasets import Episode
from dvvln.env.nav_env import NavEnv
from dvvln.env.observations import Observation, forward_letter
from dvvln.env.seeds import derive_seed
from dvvln.env.teacher import Teacher
from dvvln.llm.base import LLMBackend

__all__ = ["Navigator", "NavigatorConfig", "Decision", "FALLBACK_RULE", "CANDIDATE_RULES"]

CANDIDATE_RULES = ("per-action", "per-sample")
"""What the verifiers score when the K samples disagree.

per-action  samples with the same action merge into one candidate (its CoT: the first
            sample's; ``votes``: how many chose it), and each action is verified once
per-sample  every parsable sample is its own candidate, verified with its own CoT, and
            the best-scoring sample's action is executed (the paper scores k = 1..K and
            takes the argmax). ``votes`` is still the count of samples with that action.
            It verifies up to K candidates instead of the distinct actions: its cost.

Both execute at once, unverified, when every parsable sample chose the same action, and
break ties to the higher S_TFV, then to the earliest candidate in decoding order.
"""


@dataclass
class NavigatorConfig:
    top_p: float = 0.95
    max_new_tokens: int = 40
    in_context_example: bool = True
    seed: int = 0
    #: make the first of the K candidates the temperature-0 decode and sample K - 1;
    #: off is the paper's K samples. Ties then go to the direct prediction.
    greedy_candidate: bool = False
    #: the option order the model was trained on (env.observations.OPTION_ORDERS);
    #: observations lettered another way are refused. None accepts any order.
    option_order: Optional[str] = None
    #: what a verified selector scores (CANDIDATE_RULES): one candidate per distinct
    #: action (per-action), or every parsable sample (per-sample, the paper's argmax over k)
    candidates: str = "per-action"

    def __post_init__(self) -> None:
        if self.candidates not in CANDIDATE_RULES:
            raise ValueError(f"unknown candidate rule {self.candidates!r}: choose from {', '.join(CANDIDATE_RULES)}")


@dataclass
class Decision:
    letter: str
    candidates: list[Candidate]
    samples: list[str]
    verified: bool = False
    skipped: bool = False  # all samples agreed: executed with no verification
    fallback: bool = False  # no parsable sample: the documented fallback rule was used

    def trace(self, context: DecisionContext) -> dict:
        return {
            "step": context.step, "viewpoint": context.observation.viewpoint, "options": context.option_texts,
            # where each option leads (None: stop), so a trace can be scored against a reference path
            "targets": {o.letter: o.viewpoint for o in context.observation.options},
            # what the instruction-free forward rule would take here: an in-run baseline
            "forward": forward_letter(context.observation),
            "samples": self.samples, "candidates": [c.trace() for c in self.candidates], "choice": self.letter,
            "verified": self.verified, "skipped": self.skipped, "fallback": self.fallback,
            **({"teacher": sorted(context.teacher)} if context.teacher is not None else {}),
        }


class Navigator:
    name = "navigator"

    def __init__(self, backend: LLMBackend, selector: Selector, extractor: Optional[EntityExtractor] = None,
                 config: Optional[NavigatorConfig] = None):
        self.backend = backend
        self.selector = selector
        self.extractor = extractor or LexicalEntityExtractor()
        self.config = config or NavigatorConfig()
        self.counts: Counter = Counter()
        self._entity_cache: dict[str, list[str]] = {}

    # -- the env agent seam (dvvln.env.agents.NavAgent) -------------------------------
    def reset(self, episodes: Sequence[Episode]) -> None:
        """Nothing to forget: a decision's history comes from the env state, and the
        counts and entity cache span runs on purpose."""

    def act(self, env: NavEnv, indices: Sequence[int], observations: Sequence[Observation]) -> list[str]:
        """One letter per active episode (the controlled verifiers need the teacher on
        the contexts: decide on :meth:`contexts` with one)."""
        return [decision.letter for decision in self.decide(self.contexts(env, indices, observations))]

    def contexts(self, env: NavEnv, indices: Sequence[int], observations: Sequence[Observation],
                 teacher: Optional[Teacher] = None) -> list[DecisionContext]:
        """The decision contexts of the active episodes of ``env``; ``teacher`` puts the
        teacher letters on each (for the controlled verifiers and the traces)."""
        contexts = []
        for index, observation in zip(indices, observations):
            state = env.states[index]
            contexts.append(self.context(state.episode.episode_id, state.moves, state.episode.instruction,
                                         observation, state.history))
        if teacher is not None:
            for index, context in zip(indices, contexts):
                context.teacher = teacher.letters(env.graph(index), env.states[index].episode, context.observation)
        return contexts

    # -- decisions -----------------------------------------------------------------
    def entities(self, instruction: str) -> list[str]:
        cached = self._entity_cache.get(instruction)
        if cached is None:
            cached = list(self.extractor.extract([instruction])[0])
            self._entity_cache[instruction] = cached
        return cached

    def context(self, episode_id: str, step: int, instruction: str, observation: Observation,
                history: Sequence[str]) -> DecisionContext:
        return DecisionContext(episode_id, step, instruction, observation, list(history), self.entities(instruction))

    def prompt(self, context: DecisionContext) -> str:
        return build_navigation_prompt(context.instruction, context.option_texts, context.history,
                                       in_context_example=self.config.in_context_example)

    def candidates(self, context: DecisionContext, samples: Sequence[str]) -> list[Candidate]:
        """The parsable samples as candidates in decoding order, under the configured rule."""
        letters = context.observation.letters
        merged: dict[str, Candidate] = {}
        each: list[Candidate] = []
        for sample_index, text in enumerate(samples):
            parsed = parse_cot(text, letters)
            self.counts["samples"] += 1
            if parsed.source == "view_match":
                self.counts["samples_action_from_view_match"] += 1
            if not parsed.valid:
                self.counts["samples_unparsable"] += 1
                continue
            candidate = Candidate(parsed.action, text.strip(), parsed.prediction, first_sample=sample_index)
            each.append(candidate)
            if parsed.action in merged:
                merged[parsed.action].votes += 1
            else:
                merged[parsed.action] = candidate
        if self.config.candidates == "per-action":
            return list(merged.values())
        votes = Counter(c.letter for c in each)
        return [Candidate(c.letter, c.cot, c.prediction, votes=votes[c.letter], first_sample=c.first_sample)
                for c in each]

    def decide(self, contexts: Sequence[DecisionContext]) -> list[Decision]:
        if not contexts:
            return []
        selector = self.selector
        expected = self.config.option_order
        for context in contexts:
            if expected is not None and context.observation.order != expected:
                raise ValueError(
                    f"episode {context.episode_id} step {context.step}: options are lettered {context.observation.order}, "
                    f"but the model was trained on {expected} (build observations with that order, e.g. "
                    "EvalSettings(option_order=...))"
                )
            context.navigation_prompt = self.prompt(context)
        prompts = [c.navigation_prompt for c in contexts]
        greedy_first = self.config.greedy_candidate and selector.samples > 1 and selector.temperature > 0
        sampled = selector.samples - 1 if greedy_first else selector.samples
        outputs: list[list[str]] = [[] for _ in prompts]
        if greedy_first:
            outputs = [list(texts) for texts in self.backend.generate(
                prompts, n=1, temperature=0.0, top_p=1.0, max_new_tokens=self.config.max_new_tokens, stop=("\n",),
                seed=derive_seed(self.config.seed, "navigate-greedy"))]
        if sampled > 0:
            samples = self.backend.generate(
                prompts, n=sampled, temperature=selector.temperature,
                top_p=self.config.top_p if selector.temperature > 0 else 1.0,
                max_new_tokens=self.config.max_new_tokens, stop=("\n",), seed=derive_seed(self.config.seed, "navigate"),
            )
            outputs = [first + list(rest) for first, rest in zip(outputs, samples)]
        decisions: list[Optional[Decision]] = []
        to_verify: list[tuple[int, DecisionContext, list[Candidate]]] = []
        for index, (context, samples) in enumerate(zip(contexts, outputs)):
            self.counts["decisions"] += 1
            ordered = self.candidates(context, samples)
            actions = {c.letter for c in ordered}
            if not ordered:
                self.counts["fallback_decisions"] += 1
                # FALLBACK_RULE: the instruction-free forward rule (env.observations.forward_letter)
                decisions.append(Decision(forward_letter(context.observation), [], list(samples), fallback=True))
            elif len(actions) == 1:
                if selector.samples > 1:
                    self.counts["skipped_verification"] += 1
                decisions.append(Decision(ordered[0].letter, ordered[:1], list(samples), skipped=selector.samples > 1))
            else:
                decisions.append(None)
                to_verify.append((index, context, ordered))
        if to_verify:
            chosen = selector.choose(self.backend, [(c, k) for _, c, k in to_verify], self.config.seed)
            for (index, context, candidates), pick in zip(to_verify, chosen):
                self.counts["verified_decisions"] += 1
                if pick != 0:
                    self.counts["changed_from_first_sample"] += 1
                decisions[index] = Decision(candidates[pick].letter, candidates, list(outputs[index]), verified=True)
        return [d for d in decisions if d is not None]
