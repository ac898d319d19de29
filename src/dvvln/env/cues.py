"""Direction cues: the turn word of an option's direction phrase, and the turn words of
an instruction in the order it gives them.

Five turn words stand for the five direction phrases that are not ``go forward``:
left (``turn left``), right (``turn right``), back (``go back``), up (``go up``) and down
(``go down``). In an instruction, ``around`` and ``behind`` also read as back,
``upstairs`` as up and ``downstairs`` as down. The cue agent (``dvvln.env.agents``)
and ``benchmarks/caption_signal.py`` read directions through these two functions.
"""

from __future__ import annotations

import re
from typing import Optional, Sequence

TURN_WORDS = ("left", "right", "back", "up", "down")
"""The turn words, each a word of one direction phrase (``dvvln.env.observations.DIRECTIONS``)."""

CUE_SYNONYMS = {"around": "back", "behind": "back", "upstairs": "up", "downstairs": "down"}
"""Instruction words read as a turn word."""

_CUE = re.compile(r"\b(" + "|".join(TURN_WORDS + tuple(CUE_SYNONYMS)) + r")\b")


def turn_word(direction: str) -> Optional[str]:
    """The turn word of a direction phrase ("turn left" -> left); None for ``go forward`` and ``stop``."""
    return next((word for word in TURN_WORDS if re.search(rf"\b{word}\b", direction)), None)


def instruction_cues(instruction: str) -> list[str]:
    """The instruction's turn words in order, synonyms read as their turn word
    ("Turn around, then go up the stairs and left" -> [back, up, left])."""
    return [CUE_SYNONYMS.get(word, word) for word in _CUE.findall(instruction.lower())]


def next_cue(cues: Sequence[str], taken: Sequence[str]) -> Optional[str]:
    """The turn word still to follow after the moves ``taken`` (their direction phrases,
    in order): each move whose turn word is the next word uses it up. None when all are
    used."""
    used = 0
    for direction in taken:
        if used < len(cues) and turn_word(direction) == cues[used]:
            used += 1
    return cues[used] if used < len(cues) else None
