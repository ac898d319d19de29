"""Instruction landmarks for Masked-Entity Verification and for training labels.

The one extractor protocol of the project: ``extract(instructions)`` takes a batch of
instructions and returns, for each, its landmark phrases in order of appearance. The
agent layer ships a dependency-free lexical extractor; the spaCy noun-phrase and
LLM-prompt extractors of :mod:`dvvln.train.entities` implement the same protocol (the
label builder batches whole chunks of episodes through them; the navigator asks for
one instruction at a time and caches the answer).
"""

from __future__ import annotations

import re
from typing import Protocol, Sequence

# Words that never belong to a landmark phrase: motion verbs, directions, function words.
_STOP_WORDS = set(
    """
    a an the this that these those it its your you yourself me my i we our us then and or but so
    to into onto in on at of off by for from with without through past toward towards up down over under
    until till when where while after before once as than there here which who whom
    walk walking go going head heading turn turning take exit enter leave leaving stop wait continue
    proceed move moving keep follow make pass passing cross climb climbing descend reach reaching
    stand face facing veer bear step steps use using is are be been being will should can
    left right straight forward forwards ahead back backward around across along slightly
    first second third next last other another end side front behind between beside near next
    just all way few couple little bit very again now one two three four five
    enter entering towards inside outside out away front top bottom middle far
    """.split()
)
_WORD = re.compile(r"[A-Za-z][A-Za-z'-]*")
_SPLIT = re.compile(r"[,.;:!?()\"]")


class EntityExtractor(Protocol):
    """Turns instructions into lists of landmark phrases (lowercase, in order of mention)."""

    name: str

    def extract(self, instructions: Sequence[str]) -> list[list[str]]:
        ...


def instruction_batch(instructions: Sequence[str]) -> list[str]:
    """The protocol's input, checked: a single string would be read character by character."""
    if isinstance(instructions, str):
        raise TypeError("EntityExtractor.extract takes a list of instructions, not one string")
    return [" ".join(text.split()) for text in instructions]


class LexicalEntityExtractor:
    """Maximal runs of content words (at most ``max_words``), deduplicated in order."""

    name = "lexical"

    def __init__(self, max_words: int = 3):
        self.max_words = max_words

    def extract(self, instructions: Sequence[str]) -> list[list[str]]:
        return [self.phrases(instruction) for instruction in instruction_batch(instructions)]

    def phrases(self, instruction: str) -> list[str]:
        found: list[str] = []
        for chunk in _SPLIT.split(instruction):
            run: list[str] = []
            for word in _WORD.findall(chunk) + [""]:
                if word and word.lower() not in _STOP_WORDS:
                    run.append(word.lower())
                    continue
                if run:
                    phrase = " ".join(run[-self.max_words:])
                    if len(phrase) > 2 and phrase not in found:
                        found.append(phrase)
                    run = []
        return found


def salient_entities(entities: Sequence[str], step: int, count: int) -> list[str]:
    """The ``count`` entities to mask at a step: a window that slides with progress
    (instruction order roughly follows the route), clamped to the entity list."""
    if count <= 0 or not entities:
        return []
    count = min(count, len(entities))
    start = min(max(step, 0), len(entities) - count)
    return list(entities[start:start + count])
