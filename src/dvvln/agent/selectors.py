"""Selectors: how one action is chosen among the distinct sampled candidates.

greedy   no sampling (K = 1, temperature 0)
vote     majority of the K samples, ties to the earliest candidate
tfv      S = S_TFV
mev      S = S_MEV
dual     S = S_TFV + S_MEV (the paper's DV-VLN)
dual-ev  dual with expected scores from one scored pass (P * probability)
dual-adaptive  dual, sampling judgements round by round and stopping as soon as the
         leader can no longer be overtaken by the remaining samples

For every verified selector: argmax S, ties to the higher S_TFV, then to the earliest
candidate in decoding order.
"""

from __future__ import annotations

from typing import Protocol, Sequence

from dvvln.agent.verification import Candidate, DecisionContext, MaskedEntityVerifier, TrueFalseVerifier
from dvvln.env.seeds import derive_seed
from dvvln.llm.base import LLMBackend

SELECTOR_NAMES = ("greedy", "vote", "tfv", "mev", "dual", "dual-ev", "dual-adaptive")

CANDIDATE_TEMPERATURE = 0.2
"""Default temperature of the K candidates. The paper states none. Chosen on val_seen
(R2R and the synthetic world) from 0.2 / 0.4 / 0.7 with the shipped adapters: the
paper's dual picked the expert's action as often or more at 0.2, and verified about
half as many decisions as at 0.7, since more steps' K samples agree (docs/results.md,
"Candidate temperature"). With verifiers that carry more signal a higher temperature
may pay; ``dvvln sweep --temperatures`` measures it."""


def best_index(candidates: Sequence[Candidate]) -> int:
    """argmax S, ties to higher S_TFV, then to the earliest candidate."""
    return max(range(len(candidates)), key=lambda i: (candidates[i].score, candidates[i].tfv_score, -i))


class Selector(Protocol):
    name: str
    samples: int
    temperature: float

    def choose(self, backend: LLMBackend, items: Sequence[tuple[DecisionContext, list[Candidate]]], seed: int) -> list[int]:
        """Index of the chosen candidate for each context (each has >= 2 candidates)."""
        ...


class GreedySelector:
    name = "greedy"

    def __init__(self):
        self.samples = 1
        self.temperature = 0.0
        self.verifiers: list = []

    def choose(self, backend, items, seed):
        return [0 for _ in items]


def most_voted(votes: Sequence[int]) -> int:
    """The index ``vote`` executes: most votes, ties to the earliest-decoded candidate."""
    return max(range(len(votes)), key=lambda i: (votes[i], -i))


class VoteSelector:
    name = "vote"

    def __init__(self, samples: int = 4, temperature: float = CANDIDATE_TEMPERATURE):
        self.samples = samples
        self.temperature = temperature
        self.verifiers: list = []

    def choose(self, backend, items, seed):
        return [most_voted([candidate.votes for candidate in c]) for _, c in items]


class VerifiedSelector:
    """Scores every candidate with its verifiers in one batched call per verifier."""

    def __init__(self, name: str, verifiers: Sequence, samples: int = 4, temperature: float = CANDIDATE_TEMPERATURE):
        self.name = name
        self.verifiers = list(verifiers)
        self.samples = samples
        self.temperature = temperature

    def choose(self, backend, items, seed):
        pairs = [(context, candidate) for context, candidates in items for candidate in candidates]
        for verifier in self.verifiers:
            verifier.verify(backend, pairs, derive_seed(seed, verifier.name))
        return [best_index(candidates) for _, candidates in items]


class AdaptiveDualSelector:
    """Dual verification with an adaptive budget: one judgement per candidate and
    check per round, stopping a decision once no remaining samples could change it."""

    name = "dual-adaptive"

    def __init__(self, samples: int = 4, judgements: int = 4, entities: int = 1, temperature: float = CANDIDATE_TEMPERATURE,
                 verify_temperature: float = 1.0, salience: str = "window"):
        self.samples = samples
        self.temperature = temperature
        self.judgements = judgements
        self.tfv = TrueFalseVerifier(samples=1, temperature=verify_temperature)
        self.mev = MaskedEntityVerifier(entities=entities, samples=1, temperature=verify_temperature, salience=salience)
        self.verifiers = [self.tfv, self.mev]
        self.rounds_used: list[int] = []

    @staticmethod
    def settled(candidates: Sequence[Candidate], remaining_gain: float) -> bool:
        leader = best_index(candidates)
        lead = candidates[leader].score
        return all(c.score + remaining_gain < lead for i, c in enumerate(candidates) if i != leader)

    def choose(self, backend, items, seed):
        live = list(range(len(items)))
        rounds = [0] * len(items)
        for round_index in range(self.judgements):
            pairs = [(items[i][0], c) for i in live for c in items[i][1]]
            self.tfv.verify(backend, pairs, derive_seed(seed, "tfv", round_index))
            self.mev.verify(backend, pairs, derive_seed(seed, "mev", round_index))
            remaining = self.judgements - round_index - 1
            still = []
            for i in live:
                rounds[i] = round_index + 1
                entities = len(self.mev.masked(items[i][0]))
                if not self.settled(items[i][1], remaining * (1 + entities)):
                    still.append(i)
            live = still
            if not live:
                break
        self.rounds_used.extend(rounds)
        return [best_index(candidates) for _, candidates in items]


CONTROLLABLE = ("tfv", "mev", "dual")
"""The selectors whose verifiers can be controlled (agent.oracle); greedy and vote verify nothing."""


def make_selector(name: str, K: int = 4, P: int = 4, R: int = 1, temperature: float = CANDIDATE_TEMPERATURE,
                  verify_temperature: float = 1.0, salience: str = "window", tfv: str = "model",
                  mev: str = "model") -> Selector:
    """A selector by name. ``tfv`` and ``mev`` choose each check's verifier: ``model`` (the
    LLM, the default) or ``oracle:Q`` (a controlled verifier right with probability Q)."""
    from dvvln.agent.oracle import ControlledMaskedEntityVerifier, ControlledTrueFalseVerifier, parse_verifier_spec

    tfv_quality = parse_verifier_spec(tfv, "--tfv")
    mev_quality = parse_verifier_spec(mev, "--mev")
    if name not in SELECTOR_NAMES:
        raise ValueError(f"unknown selector {name!r}: choose from {', '.join(SELECTOR_NAMES)}")
    if name == "greedy":
        return GreedySelector()
    if name == "vote":
        return VoteSelector(samples=K, temperature=temperature)
    uses = {"tfv": name in ("tfv", "dual"), "mev": name in ("mev", "dual")}
    for check, quality in (("tfv", tfv_quality), ("mev", mev_quality)):
        if quality is not None and name not in CONTROLLABLE:
            raise ValueError(f"--{check} oracle: controlled verifiers apply to {', '.join(CONTROLLABLE)}, not {name}")

    def make_tfv(expected: bool = False):
        if tfv_quality is not None:
            return ControlledTrueFalseVerifier(tfv_quality, samples=P)
        return TrueFalseVerifier(samples=P, temperature=verify_temperature, expected=expected)

    def make_mev(expected: bool = False):
        if mev_quality is not None:
            return ControlledMaskedEntityVerifier(mev_quality, entities=R, samples=P, salience=salience)
        return MaskedEntityVerifier(entities=R, samples=P, temperature=verify_temperature, expected=expected,
                                    salience=salience)

    if name in CONTROLLABLE:
        verifiers = ([make_tfv()] if uses["tfv"] else []) + ([make_mev()] if uses["mev"] else [])
        return VerifiedSelector(name, verifiers, samples=K, temperature=temperature)
    if name == "dual-ev":
        return VerifiedSelector("dual-ev", [make_tfv(True), make_mev(True)], samples=K, temperature=temperature)
    return AdaptiveDualSelector(samples=K, judgements=P, entities=R, temperature=temperature,
                                verify_temperature=verify_temperature, salience=salience)
