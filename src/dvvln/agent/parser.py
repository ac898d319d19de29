"""Reading the navigator's chain of thought.

Expected: ``Prediction: <landmark>. View match: <X> supports the prediction. Action: <X>.``

Small deviations are tolerated (case, missing periods, ``Action: (C)``, ``Action: C.
go forward``, ``Action: stop``). The rule for an answer that still yields no valid
letter is deterministic and counted, see :data:`FALLBACK_RULE`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Optional, Sequence

FALLBACK_RULE = (
    "1) the letter after 'Action:' if it names an option; else 2) the letter after "
    "'View match:' if it names an option; else 3) the sample is unparsable and is not a "
    "candidate. When no sample of a step is parsable, the step falls back to the "
    "instruction-free forward move: the move with the smallest absolute turn (ties to "
    "the earlier letter), or stop when there is no move."
)

_PREDICTION = re.compile(r"prediction\s*:\s*(.*?)\s*(?=view\s*match\s*:|action\s*:|\n|$)", re.I)
_VIEW = re.compile(r"view\s*match\s*:\s*\(?\s*([A-Za-z]{1,2})\b", re.I)
_ACTION = re.compile(r"action\s*:\s*\(?\s*([A-Za-z]{1,2}|stop)\b", re.I)


@dataclass
class ParsedCoT:
    raw: str
    prediction: Optional[str]
    view_match: Optional[str]
    action: Optional[str]
    source: str  # "action", "view_match" or "unparsable"

    @property
    def valid(self) -> bool:
        return self.action is not None


def _letter(token: Optional[str], valid: set[str]) -> Optional[str]:
    if token is None:
        return None
    token = token.strip()
    if token.lower() == "stop":
        return "A" if "A" in valid else None
    # Single lowercase letters are accepted ("action: c"); two-letter lowercase words
    # ("go", "to") are not letters.
    if len(token) == 2 and not token.isupper():
        return None
    token = token.upper()
    return token if token in valid else None


def parse_cot(text: str, valid_letters: Sequence[str]) -> ParsedCoT:
    valid = set(valid_letters)
    prediction_match = _PREDICTION.search(text)
    prediction = prediction_match.group(1).strip().rstrip(".").strip() if prediction_match else None
    view_matches = _VIEW.findall(text)
    action_matches = _ACTION.findall(text)
    view = _letter(view_matches[0], valid) if view_matches else None
    action = _letter(action_matches[0], valid) if action_matches else None
    if action is not None:
        return ParsedCoT(text, prediction or None, view, action, "action")
    if view is not None:
        return ParsedCoT(text, prediction or None, view, view, "view_match")
    return ParsedCoT(text, prediction or None, view, None, "unparsable")


_TRUE = re.compile(r"^\W*(true|yes|correct)\b", re.I)
_FALSE = re.compile(r"^\W*(false|no|incorrect|wrong)\b", re.I)


def prediction_span(text: str) -> Optional[tuple[int, int]]:
    """Character span of the landmark after 'Prediction:' (what :func:`parse_cot` reads),
    or None."""
    match = _PREDICTION.search(text)
    if match is None:
        return None
    start, end = match.span(1)
    return start, start + len(match.group(1).rstrip(". "))  # as parse_cot, without the closing period


def letter_spans(text: str) -> list[tuple[int, int]]:
    """Character spans of the letters that decide a chain of thought: the first after
    'View match:' and the first after 'Action:' (what :func:`parse_cot` reads)."""
    found = (pattern.search(text) for pattern in (_VIEW, _ACTION))
    return [match.span(1) for match in found if match is not None]


def parse_true_false(text: str) -> Optional[bool]:
    """True/False verifier answer; None when it is neither (counted, scored as not True)."""
    if _TRUE.match(text):
        return True
    if _FALSE.match(text):
        return False
    return None


def parse_entity_answer(text: str) -> str:
    """The recovered entity: the first line, up to the first period."""
    line = text.strip().splitlines()[0] if text.strip() else ""
    return line.split(".")[0].strip()
