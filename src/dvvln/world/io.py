"""Deterministic, atomic file output: same data -> same bytes, and no half-written files."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable


def dumps(data: Any, pretty: bool = False) -> str:
    """JSON with sorted keys and fixed separators (floats must already be rounded)."""
    if pretty:
        return json.dumps(data, sort_keys=True, indent=2, ensure_ascii=False) + "\n"
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def write_text(path: Path, text: str) -> None:
    """Write via a temporary file in the same directory, then os.replace."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a plain open (not mkstemp) so the file gets the usual umask permissions, not 0600
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_json(path: Path, data: Any, pretty: bool = False) -> None:
    write_text(path, dumps(data, pretty))


def write_jsonl(path: Path, records: Iterable[Any]) -> None:
    write_text(path, "".join(dumps(r) + "\n" for r in records))
