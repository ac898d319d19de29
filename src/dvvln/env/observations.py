"""Textual observations: what the agent "sees" at a viewpoint, as lettered options.

An observation is ``A. stop`` and one lettered option per navigable neighbour: its
direction phrase relative to the agent's heading and the caption of its view (from a
caption source of ``dvvln.env.captions``). The letters' order, the instruction-free
forward rule and the builder that counts missing captions live here.
"""

from __future__ import annotations

import math
import random
import string
from collections import Counter
from dataclasses import dataclass
from typing import Collection, Optional, Sequence

from dvvln.env.captions import MISSING_CAPTION, CaptionSource, shorten_caption
from dvvln.env.graph import NavGraph, wrap_angle
from dvvln.env.seeds import digest_seed

# Direction thresholds (radians). A move whose elevation exceeds ELEVATION_THRESHOLD in
# magnitude is "go up"/"go down" (stairs: real stair edges sit at 25-40 degrees, flat
# moves within a few degrees). Otherwise |dh| <= FORWARD_HALF_ANGLE is "go forward",
# |dh| > BACK_HALF_ANGLE is "go back", and the rest is "turn left" (dh < 0) or
# "turn right" (dh > 0). Boundaries belong to the inner class (<=).
ELEVATION_THRESHOLD = math.radians(15.0)
FORWARD_HALF_ANGLE = math.radians(30.0)
BACK_HALF_ANGLE = math.radians(90.0)

DIRECTIONS = ("go forward", "turn left", "turn right", "go back", "go up", "go down")


def direction_phrase(relative_heading: float, elevation: float) -> str:
    """One of the six direction phrases for a move relative to the agent's heading."""
    if elevation > ELEVATION_THRESHOLD:
        return "go up"
    if elevation < -ELEVATION_THRESHOLD:
        return "go down"
    dh = wrap_angle(relative_heading)
    if abs(dh) <= FORWARD_HALF_ANGLE:
        return "go forward"
    if abs(dh) > BACK_HALF_ANGLE:
        return "go back"
    return "turn left" if dh < 0 else "turn right"


def option_letter(index: int) -> str:
    """A, B, ..., Z, then AA, AB, ... (some Matterport viewpoints have many neighbours)."""
    letters = string.ascii_uppercase
    if index < 26:
        return letters[index]
    return letters[index // 26 - 1] + letters[index % 26]


def option_index(letter: str) -> int:
    """The inverse of :func:`option_letter` ("A" -> 0, "AA" -> 26); anything else: ValueError."""
    letters = string.ascii_uppercase
    if len(letter) == 1 and letter in letters:
        return letters.index(letter)
    if len(letter) == 2 and letter[0] in letters and letter[1] in letters:
        return (letters.index(letter[0]) + 1) * 26 + letters.index(letter[1])
    raise ValueError(f"{letter!r} is not an option letter (A-Z, then AA, AB, ...)")


OPTION_ORDERS = ("left-to-right", "straight-first", "shuffled")
"""How moves are lettered after ``A. stop``. left-to-right: as the agent faces, from
its left round to its right. straight-first: by how far a move turns from straight
ahead, so ``B`` is the move closest to the current heading (the paper's example puts
``B. go forward`` first). shuffled: a permutation fixed by the state (scan, viewpoint,
heading; :func:`shuffle_key`), so no letter carries a prior and a model must read the
options' direction phrases to find a move. The orders carry the same information; they
differ in where a model finds the forward prior (R2R's expert takes the smallest-turn
move at 56% of steps), so an adapter records the order it was trained on."""

DEFAULT_OPTION_ORDER = "left-to-right"


def shuffle_key(scan: str, viewpoint: str, heading: float) -> int:
    """The seed of the shuffled lettering at a state: a hash of the scan, the viewpoint and
    the heading (rounded to 1e-4 rad), the same in every process, run and label file."""
    return digest_seed(f"{scan}|{viewpoint}|{heading:.4f}", byteorder="big")


def check_option_order(order: str) -> str:
    if order not in OPTION_ORDERS:
        raise ValueError(f"unknown option order {order!r}: choose from {', '.join(OPTION_ORDERS)}")
    return order


@dataclass
class Option:
    letter: str
    viewpoint: Optional[str]  # None means stop
    direction: str
    caption: str
    relative_heading: float = 0.0
    heading: float = 0.0
    elevation: float = 0.0
    distance: float = 0.0
    caption_missing: bool = False

    @property
    def is_stop(self) -> bool:
        return self.viewpoint is None

    @property
    def action_text(self) -> str:
        if self.is_stop:
            return "stop"
        return f"{self.direction} to <{self.caption}>"

    @property
    def text(self) -> str:
        return f"{self.letter}. {self.action_text}"


@dataclass
class Observation:
    scan: str
    viewpoint: str
    heading: float
    options: list[Option]
    missing_captions: int = 0
    #: how the moves were lettered (:data:`OPTION_ORDERS`); an adapter learns one
    order: str = DEFAULT_OPTION_ORDER

    def option(self, letter: str) -> Optional[Option]:
        letter = letter.strip().upper()
        for option in self.options:
            if option.letter == letter:
                return option
        return None

    def option_for_viewpoint(self, viewpoint: Optional[str]) -> Optional[Option]:
        for option in self.options:
            if option.viewpoint == viewpoint:
                return option
        return None

    @property
    def letters(self) -> list[str]:
        return [o.letter for o in self.options]

    def text(self) -> str:
        return "[" + ", ".join(o.text for o in self.options) + "]"


FORWARD_RULE = (
    "the move with the smallest absolute turn (|relative_heading|; ties to the shorter, then "
    "the earlier letter, so B before AA), moves to avoided viewpoints after all others; stop "
    "(A) when there is no move"
)
"""The instruction-free forward rule, in words: what :func:`forward_letter` computes."""


def forward_letter(observation: Observation, avoid: Collection[str] = ()) -> str:
    """The instruction-free forward rule (:data:`FORWARD_RULE`), the one definition of it.

    Its users: the navigator's fallback for a step with no parsable sample and the
    ``forward`` field of its traces, the forward heuristic agent (which avoids the
    viewpoints it has visited), the ``forward`` field of label records (the step-accuracy
    baseline) and the teacher's tie-break among several shortest-path moves (which
    avoids the moves that are not the teacher's).
    """
    moves = [o for o in observation.options if not o.is_stop]
    if not moves:
        return "A"
    return min(moves, key=lambda o: (o.viewpoint in avoid, abs(o.relative_heading), len(o.letter), o.letter)).letter


class ObservationBuilder:
    """Builds observations from a graph store and a caption source, counting gaps.

    ``max_caption_words`` shortens option captions (None keeps them whole); training
    labels and evaluation must use the same value, which is why both default to
    :data:`DEFAULT_CAPTION_WORDS`. ``order`` letters the moves (:data:`OPTION_ORDERS`);
    likewise it must be the order the adapter was trained on.
    """

    def __init__(self, captions: CaptionSource, max_caption_words: Optional[int] = None,
                 order: str = DEFAULT_OPTION_ORDER):
        self.captions = captions
        self.max_caption_words = max_caption_words
        self.order = check_option_order(order)
        self.counts: Counter = Counter()

    def check(self, scan: str, viewpoints: Sequence[str] = ()) -> None:
        """Read the scan's caption file now: a malformed one is a DataFormatError
        naming it (missing captions stay counted gaps)."""
        check = getattr(self.captions, "check", None)
        if check is not None:
            check(scan, viewpoints)

    def observe(self, graph: NavGraph, viewpoint: str, heading: float, allow_moves: bool = True,
                exclude: Collection[str] = ()) -> Observation:
        """``exclude``: viewpoints whose options are left out (the rest are lettered
        without gaps), unless that would leave only stop; both cases are counted."""
        options = [Option(letter="A", viewpoint=None, direction="stop", caption="")]
        missing = 0
        if allow_moves:
            neighbours = list(graph.neighbors(viewpoint))
            if exclude:
                kept = [n for n in neighbours if n not in exclude]
                if kept:
                    self.counts["excluded_options"] += len(neighbours) - len(kept)
                    neighbours = kept
                else:
                    self.counts["exclusion_kept_all"] += 1
            moves = []
            for neighbour in neighbours:
                absolute, elevation = graph.heading_elevation(viewpoint, neighbour)
                relative = wrap_angle(absolute - heading)
                moves.append((relative, neighbour, absolute, elevation))
            # ties broken by id for determinism
            if self.order == "straight-first":
                moves.sort(key=lambda m: (round(abs(m[0]), 9), round(m[0], 9), m[1]))
            elif self.order == "shuffled":
                moves.sort(key=lambda m: m[1])
                random.Random(shuffle_key(graph.scan, viewpoint, heading)).shuffle(moves)
            else:  # left to right as the agent faces
                moves.sort(key=lambda m: (round(m[0], 9), m[1]))
            for k, (relative, neighbour, absolute, elevation) in enumerate(moves, start=1):
                text = self.captions.caption(graph.scan, viewpoint, absolute, elevation)
                caption_missing = text is None
                if caption_missing:
                    missing += 1
                options.append(
                    Option(
                        letter=option_letter(k), viewpoint=neighbour,
                        direction=direction_phrase(relative, elevation),
                        caption=MISSING_CAPTION if caption_missing else shorten_caption(text, self.max_caption_words),
                        relative_heading=relative, heading=absolute, elevation=elevation,
                        distance=graph.edge_length(viewpoint, neighbour),
                        caption_missing=caption_missing,
                    )
                )
        self.counts["observations"] += 1
        self.counts["options"] += len(options) - 1
        self.counts["missing_captions"] += missing
        return Observation(graph.scan, viewpoint, heading, options, missing_captions=missing, order=self.order)


def options_text(options: Sequence[Option]) -> str:
    return "[" + ", ".join(o.text for o in options) + "]"
