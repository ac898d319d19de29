"""The files of one evaluation run folder: ``results.jsonl`` (one finished episode a
line, appended and fsynced, so a killed run resumes; a torn last line is dropped),
``submission.json`` and ``metrics.json``, and the checks made before a run adds episodes
to a results file that holds some already (the arithmetic they were computed on, the
kind of verifier that decided them).
"""

from __future__ import annotations

import json
import warnings
from collections import Counter
from pathlib import Path
from typing import Iterable

RESULTS = "results.jsonl"
SUBMISSION = "submission.json"
METRICS = "metrics.json"


def read_results(path: Path) -> dict[str, dict]:
    """Finished episodes from a results file; a torn (unparsable) last line is dropped."""
    done: dict[str, dict] = {}
    if not path.is_file():
        return done
    lines = path.read_text(encoding="utf-8").splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):
                break  # killed mid-write
            raise ValueError(f"{path}: line {number} is not valid JSON") from None
        done.setdefault(record["episode_id"], record)
    return done


def repair_tail(path: Path) -> None:
    """Cut a torn last line so appended records start on a fresh line."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        with open(path, "r+b") as handle:
            handle.truncate(cut)


def warn_on_other_numerics(results_path: Path, earlier: Iterable[dict], current: set[str],
                           stacklevel: int = 2) -> None:
    """Warn when episodes already in a results file were computed on other arithmetic
    than the backend(s) computing the rest: the two parts may take different
    trajectories than one uninterrupted run would."""
    if not current:
        return
    counts = Counter(r.get("numerics", "unrecorded") for r in earlier)
    other = {path: count for path, count in counts.items() if path not in current}
    if other:
        listed = ", ".join(f"{count} on {path}" for path, count in sorted(other.items()))
        running = ", ".join(sorted(current))
        warnings.warn(f"{results_path}: resuming a run whose finished episodes were computed with other "
                      f"numerics ({listed}) on a backend running {running}; the rest may take different "
                      "trajectories than one uninterrupted run would", RuntimeWarning, stacklevel=stacklevel)


def check_verifiers(results_path: Path, records: Iterable[dict], verifiers: str) -> None:
    """Refuse to add episodes to a results file whose episodes another kind of verifier
    decided: a controlled-verifier run is never mixed into a model run, or the reverse."""
    other = Counter(r.get("verifiers", "model") for r in records if r.get("verifiers", "model") != verifiers)
    if other:
        found = ", ".join(f"{count} by {label}" for label, count in sorted(other.items()))
        raise ValueError(f"{results_path}: its finished episodes were verified {found}, but this run's "
                         f"verifiers are {verifiers}: use another --out")
