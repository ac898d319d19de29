"""Caption sources: the text of the view in each direction around a viewpoint.

A caption source maps (scan, viewpoint, absolute heading, elevation) to the caption of
the view that direction falls in. Two layouts are supported behind one protocol: the
NavGPT 8-sector files and the NavCoT 36-view files. A missing caption is an explicit,
counted condition rendered as ``MISSING_CAPTION``, never a silent empty string. NavGPT's
per-sector object lists (``NavGPTObjects``) are read here too.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional, Protocol, Sequence

from dvvln.env import data_root as layout
from dvvln.env.errors import DataFormatError

MISSING_CAPTION = "an area with no caption"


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
