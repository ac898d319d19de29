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
    # REVERIE: the task verb after the room ("and bring me the pillow"), relative clauses
    # ("that's sitting on the counter", "as well as") and superlatives after the object
    # ("the chair closest to the door")
    + """
    bring grab fetch pick wipe touch sit get put pull push remove carry lift find locate
    straighten adjust fold tidy wash scrub spray sweep mop vacuum polish rearrange unplug
    that's it's there's has have having located placed mounted
    connected attached well please check if replace halfway opposite
    closest nearest furthest farthest further farther closer
    """.split()
)
# Task verbs that are nouns or adjectives elsewhere ("the water fountain", "the open
# door"): a verb only right before a determiner or a particle ("water the plant"), an
# adjective after "is" ("if the towel is clean").
_VERB_BEFORE_OBJECT = frozenset("clean empty water dust open close light switch set iron".split())
_OBJECT_START = frozenset("the a an this that these those all my your some up off down out".split())
# Postures that are a room's name elsewhere ("the sitting room"): not a landmark word
# right before a stop word ("the cup sitting on the counter").
_POSTURES = frozenset("sitting hanging lying resting standing".split())
# "level 2", "second floor", "first level gym": a floor number, not a landmark
_FLOOR_WORDS = frozenset("level levels floor story storey".split())
_FLOOR_NUMBERS = frozenset(
    "first second third fourth fifth ground top upper lower main one two three four five".split()
)
# a few compounds whose head is a stop word ("the trash can")
_COMPOUND_HEADS = {"can": frozenset("trash garbage watering recycling".split())}
SHORT_LANDMARKS = frozenset({"tv"})
"""Landmarks shorter than three letters (every other one- or two-letter phrase is noise)."""
_WORD = re.compile(r"[A-Za-z][A-Za-z'-]*|\d+")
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
            words = _WORD.findall(chunk)
            for i, word in enumerate(words + [""]):
                if word and _content_word(words, i):
                    run.append(word.lower())
                    continue
                if run:
                    phrase = " ".join(run[-self.max_words:])
                    if (len(phrase) > 2 or phrase in SHORT_LANDMARKS) and phrase not in found:
                        found.append(phrase)
                    run = []
        return found


def _content_word(words: Sequence[str], i: int) -> bool:
    """Whether ``words[i]`` belongs to a landmark phrase (see the word lists above)."""
    word = words[i].lower()
    before = words[i - 1].lower() if i > 0 else ""
    after = words[i + 1].lower() if i + 1 < len(words) else ""
    if word.isdigit():
        return False
    if word in _STOP_WORDS:
        return before in _COMPOUND_HEADS.get(word, ())
    if word in _VERB_BEFORE_OBJECT and (after in _OBJECT_START or before in ("is", "are", "be")):
        return False
    if word in _POSTURES and (after in _STOP_WORDS or not after):
        return False
    if word in ("upper", "lower", "ground", "main") and after in _FLOOR_WORDS:
        return False
    if word in _FLOOR_WORDS and (before in _FLOOR_NUMBERS or after.isdigit() or after in _FLOOR_NUMBERS):
        return False
    if word in ("level", "levels") and not _content_at(words, i + 1):
        return False  # a bare "level" is never a landmark
    return True


def _content_at(words: Sequence[str], i: int) -> bool:
    return 0 <= i < len(words) and words[i].lower() not in _STOP_WORDS and not words[i].isdigit()


def salient_entities(entities: Sequence[str], step: int, count: int) -> list[str]:
    """The ``count`` entities to mask at a step: a window that slides with progress
    (instruction order roughly follows the route), clamped to the entity list."""
    if count <= 0 or not entities:
        return []
    count = min(count, len(entities))
    start = min(max(step, 0), len(entities) - count)
    return list(entities[start:start + count])
