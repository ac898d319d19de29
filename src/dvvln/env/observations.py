"""Textual observations: what the agent "sees" at a viewpoint, as lettered options.

A caption source maps (scan, viewpoint, absolute heading, elevation) to the caption of
the view that direction falls in. Two layouts are supported behind one protocol: the
NavGPT 8-sector files and the NavCoT 36-view files. A missing caption is an explicit,
counted condition rendered as ``MISSING_CAPTION``, never a silent empty string.
"""

from __future__ import annotations

import json
import math
import string
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Collection, Optional, Protocol, Sequence

from dvvln.env import data_root as layout
from dvvln.env.errors import DataFormatError
from dvvln.env.graph import NavGraph, wrap_angle

MISSING_CAPTION = "an area with no caption"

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


class CaptionSource(Protocol):
    """Captions of the views around a viewpoint."""

    name: str

    def caption(self, scan: str, viewpoint: str, heading: float, elevation: float = 0.0) -> Optional[str]:
        """Caption of the view containing this absolute direction, or None if absent."""
        ...


def _load_json(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DataFormatError(f"not valid JSON ({error})", file=path) from error


def sector_index(heading: float, sectors: int) -> int:
    """Index of the sector (centred on k * 2pi/sectors) containing an absolute heading."""
    width = 2.0 * math.pi / sectors
    return int(math.floor((heading % (2.0 * math.pi)) / width + 0.5)) % sectors


def elevation_row(elevation: float) -> int:
    """0 = looking down (-30), 1 = level, 2 = looking up (+30): rows of the 36-view layout."""
    if elevation < -math.radians(15.0):
        return 0
    if elevation > math.radians(15.0):
        return 2
    return 1


class NavGPTCaptions:
    """NavGPT layout: ``observations_list[_summarized]/<scan>.json``, 8 sectors of 45 deg.

    The full layout has ``down:/middle:/top:`` lines per sector; the line matching the
    move's elevation is used. The summarized layout has one sentence per sector.
    """

    SECTORS = 8

    def __init__(self, root: Path | str, summarized: bool = True):
        self.root = Path(root)
        self.summarized = summarized
        self.folder = layout.navgpt_dir(self.root) / (
            "observations_list_summarized" if summarized else "observations_list"
        )
        self.name = "navgpt-summarized" if summarized else "navgpt"
        self._scans: dict[str, dict] = {}

    def _scan(self, scan: str) -> dict:
        data = self._scans.get(scan)
        if data is None:
            path = self.folder / f"{scan}.json"
            if not path.is_file():
                data = {}
            else:
                loaded = _load_json(path)
                if not isinstance(loaded, dict):
                    raise DataFormatError("expected {viewpoint: [8 captions]}", file=path)
                data = loaded
            self._scans[scan] = data
        return data

    def check(self, scan: str, viewpoints: Sequence[str] = ()) -> None:
        """Read the scan's caption file now (when there is one): a malformed file is a
        DataFormatError naming it, the viewpoint and the field."""
        path = self.folder / f"{scan}.json"
        for viewpoint, entry in self._scan(scan).items():
            if not isinstance(entry, list) or len(entry) != self.SECTORS:
                raise DataFormatError(f"expected {self.SECTORS} sector captions", file=path, record=viewpoint)
            for k, text in enumerate(entry):
                if text is not None and not isinstance(text, str):
                    raise DataFormatError("expected a string", file=path, record=viewpoint, field=f"[{k}]")

    def sector_captions(self, scan: str, viewpoint: str) -> Optional[list[str]]:
        entry = self._scan(scan).get(viewpoint)
        if entry is None:
            return None
        if not isinstance(entry, list) or len(entry) != self.SECTORS:
            raise DataFormatError(
                f"expected {self.SECTORS} sector captions", file=self.folder / f"{scan}.json", record=viewpoint
            )
        return entry

    def caption(self, scan: str, viewpoint: str, heading: float, elevation: float = 0.0) -> Optional[str]:
        sectors = self.sector_captions(scan, viewpoint)
        if sectors is None:
            return None
        text = sectors[sector_index(heading, self.SECTORS)]
        if not isinstance(text, str) or not text.strip():
            return None
        if self.summarized or ":" not in text:
            return _clean_caption(text)
        lines = {}
        for line in text.splitlines():
            key, _, value = line.partition(":")
            lines[key.strip().lower()] = value.strip()
        wanted = ("down", "middle", "top")[elevation_row(elevation)]
        chosen = lines.get(wanted) or lines.get("middle") or next(iter(lines.values()), "")
        return _clean_caption(chosen) or None


class NavCoTCaptions:
    """NavCoT layout: ``captions/<scan>/<vp>/<scan>_<vp>.json`` keyed ``<scan>_<vp>_<ix>``.

    36 views: ix % 12 is the heading step (30 deg, view centred on it), ix // 12 the
    elevation row (-30, 0, +30 deg).
    """

    VIEWS = 36

    def __init__(self, root: Path | str, captions_dir: Optional[Path | str] = None):
        self.root = Path(root)
        self.folder = Path(captions_dir) if captions_dir is not None else layout.navcot_captions_dir(self.root)
        self.name = "navcot-36"
        self._viewpoints: dict[tuple[str, str], Optional[dict]] = {}

    def view_captions(self, scan: str, viewpoint: str) -> Optional[dict]:
        key = (scan, viewpoint)
        if key not in self._viewpoints:
            path = self.folder / scan / viewpoint / f"{scan}_{viewpoint}.json"
            if not path.is_file():
                self._viewpoints[key] = None
            else:
                loaded = _load_json(path)
                if not isinstance(loaded, dict):
                    raise DataFormatError("expected {'<scan>_<vp>_<ix>': caption}", file=path)
                self._viewpoints[key] = loaded
        return self._viewpoints[key]

    def check(self, scan: str, viewpoints: Sequence[str] = ()) -> None:
        """Read the caption files of ``viewpoints`` (those that exist) without keeping
        them: a malformed one is a DataFormatError naming it."""
        for viewpoint in viewpoints:
            if (scan, viewpoint) in self._viewpoints:
                continue
            path = self.folder / scan / viewpoint / f"{scan}_{viewpoint}.json"
            if path.is_file() and not isinstance(_load_json(path), dict):
                raise DataFormatError("expected {'<scan>_<vp>_<ix>': caption}", file=path)

    @staticmethod
    def view_index(heading: float, elevation: float) -> int:
        return elevation_row(elevation) * 12 + sector_index(heading, 12)

    def caption(self, scan: str, viewpoint: str, heading: float, elevation: float = 0.0) -> Optional[str]:
        views = self.view_captions(scan, viewpoint)
        if views is None:
            return None
        ix = self.view_index(heading, elevation)
        text = views.get(f"{scan}_{viewpoint}_{ix}")
        if not isinstance(text, str) or not text.strip():
            return None
        return _clean_caption(text)


class NavGPTObjects:
    """NavGPT ``objects_list/<scan>.json``: per viewpoint, 8 sectors of {name: {heading, distance}}."""

    def __init__(self, root: Path | str):
        self.folder = layout.navgpt_dir(Path(root)) / "objects_list"
        self._scans: dict[str, dict] = {}

    def _scan(self, scan: str) -> dict:
        data = self._scans.get(scan)
        if data is None:
            path = self.folder / f"{scan}.json"
            data = _load_json(path) if path.is_file() else {}
            if not isinstance(data, dict):
                raise DataFormatError("expected {viewpoint: [sectors of {name: {heading, distance}}]}", file=path)
            self._scans[scan] = data
        return data

    def check(self, scan: str) -> None:
        """Read the scan's object file now (when there is one); malformed: DataFormatError."""
        path = self.folder / f"{scan}.json"
        for viewpoint, sectors in self._scan(scan).items():
            if not isinstance(sectors, list) or not all(isinstance(sector, dict) for sector in sectors):
                raise DataFormatError("expected a list of sectors of {name: {heading, distance}}", file=path,
                                      record=viewpoint)

    def objects(self, scan: str, viewpoint: str, heading: float, max_distance: float = 3.0) -> list[str]:
        data = self._scan(scan)
        sectors = data.get(viewpoint)
        if not sectors:
            return []
        sector = sectors[sector_index(heading, len(sectors))]
        names = [
            name.strip()
            for name, info in sorted(sector.items(), key=lambda item: item[1].get("distance", 0.0))
            if info.get("distance", 0.0) <= max_distance and "unknown" not in name
        ]
        return list(dict.fromkeys(names))


class NoCaptions:
    """A caption source with no captions (every option reads :data:`MISSING_CAPTION`):
    option letters, turns and targets depend on the graph alone, so code that needs only
    those (e.g. rebuilding the options a recorded step was offered) needs no captions."""

    name = "none"

    def caption(self, scan: str, viewpoint: str, heading: float, elevation: float = 0.0) -> Optional[str]:
        return None


def _clean_caption(text: str) -> str:
    """One line, no final period, and a lower-case first word (unless it is an acronym
    such as "TV"), so a caption that starts with "A bedroom" never reads as option A."""
    text = " ".join(text.split()).strip().rstrip(".")
    if len(text) >= 2 and text[0].isupper() and not text[1].isupper():
        text = text[0].lower() + text[1:]
    elif len(text) == 1:
        text = text.lower()
    return text


CAPTION_LAYOUTS = ("navgpt-summarized", "navgpt", "navcot")
"""The caption layouts by name (``summarized`` and ``navcot-36`` are accepted aliases)."""
CAPTION_ALIASES = {"summarized": "navgpt-summarized", "navcot-36": "navcot"}


def check_caption_layout(layout_name: str) -> str:
    """The layout's name, or a ValueError listing :data:`CAPTION_LAYOUTS`."""
    name = CAPTION_ALIASES.get(layout_name, layout_name)
    if name not in CAPTION_LAYOUTS:
        raise ValueError(f"unknown caption layout {layout_name!r}: choose from {', '.join(CAPTION_LAYOUTS)}")
    return name


def caption_source(root: Path | str, layout_name: str = "navgpt-summarized") -> CaptionSource:
    """Pick a caption layout by name (:data:`CAPTION_LAYOUTS`)."""
    name = check_caption_layout(layout_name)
    if name == "navcot":
        return NavCoTCaptions(root)
    return NavGPTCaptions(root, summarized=name == "navgpt-summarized")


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


OPTION_ORDERS = ("left-to-right", "straight-first")
"""How moves are lettered after ``A. stop``. left-to-right: as the agent faces, from
its left round to its right. straight-first: by how far a move turns from straight
ahead, so ``B`` is the move closest to the current heading (the paper's example puts
``B. go forward`` first). The two carry the same information; they differ in where a
model finds the forward prior (R2R's expert takes the smallest-turn move at 56% of
steps), so an adapter records the order it was trained on."""

DEFAULT_OPTION_ORDER = "left-to-right"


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
    objects: list[str] = field(default_factory=list)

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


DEFAULT_CAPTION_WORDS = 12
"""Option captions are cut to this many words by default: the key objects come first in
both caption layouts, and prompt length dominates training and inference cost on CPU."""


def shorten_caption(text: str, max_words: Optional[int]) -> str:
    if not max_words:
        return text
    words = text.split()
    if len(words) <= max_words:
        return text
    return " ".join(words[:max_words]).rstrip(",;:.")


class ObservationBuilder:
    """Builds observations from a graph store and a caption source, counting gaps.

    ``max_caption_words`` shortens option captions (None keeps them whole); training
    labels and evaluation must use the same value, which is why both default to
    :data:`DEFAULT_CAPTION_WORDS`. ``order`` letters the moves (:data:`OPTION_ORDERS`);
    likewise it must be the order the adapter was trained on.
    """

    def __init__(self, captions: CaptionSource, objects: Optional[NavGPTObjects] = None,
                 max_caption_words: Optional[int] = None, order: str = DEFAULT_OPTION_ORDER):
        self.captions = captions
        self.objects = objects
        self.max_caption_words = max_caption_words
        self.order = check_option_order(order)
        self.counts: Counter = Counter()

    def check(self, scan: str, viewpoints: Sequence[str] = ()) -> None:
        """Read the scan's caption and object files now: a malformed one is a
        DataFormatError naming it (missing captions stay counted gaps)."""
        check = getattr(self.captions, "check", None)
        if check is not None:
            check(scan, viewpoints)
        if self.objects is not None:
            self.objects.check(scan)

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
            else:  # left to right as the agent faces
                moves.sort(key=lambda m: (round(m[0], 9), m[1]))
            for k, (relative, neighbour, absolute, elevation) in enumerate(moves, start=1):
                text = self.captions.caption(graph.scan, viewpoint, absolute, elevation)
                caption_missing = text is None
                if caption_missing:
                    missing += 1
                objects = self.objects.objects(graph.scan, viewpoint, absolute) if self.objects else []
                options.append(
                    Option(
                        letter=option_letter(k), viewpoint=neighbour,
                        direction=direction_phrase(relative, elevation),
                        caption=MISSING_CAPTION if caption_missing else shorten_caption(text, self.max_caption_words),
                        relative_heading=relative, heading=absolute, elevation=elevation,
                        distance=graph.edge_length(viewpoint, neighbour),
                        caption_missing=caption_missing, objects=objects,
                    )
                )
        self.counts["observations"] += 1
        self.counts["options"] += len(options) - 1
        self.counts["missing_captions"] += missing
        return Observation(graph.scan, viewpoint, heading, options, missing_captions=missing, order=self.order)


def options_text(options: Sequence[Option]) -> str:
    return "[" + ", ".join(o.text for o in options) + "]"
