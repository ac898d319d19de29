"""A content-addressed request cache on disk for HTTP backends.

An entry is the answer to one logical request: its key is the SHA-256 of the
canonical JSON of everything the answer depends on (base URL, model, messages,
sampling parameters, seed, sample index). A rerun or a resumed run finds every
answer it already paid for and sends no request for it.

Several workers may share one folder: an entry is written to a temporary file in
the same folder and moved into place with ``os.replace`` (atomic), so a reader sees
a whole entry or none. An entry also carries the SHA-256 of its value; one that does
not parse or whose checksum does not match (a torn or edited file) is ignored and
counted in ``torn``, and the request is sent again.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import threading
from pathlib import Path
from typing import Any, Optional

FORMAT = 1


def canonical(value: Any) -> str:
    """The one JSON text of ``value`` (sorted keys, no spaces, UTF-8 kept)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def request_key(fields: dict) -> str:
    """The hex SHA-256 of a request's canonical JSON."""
    return hashlib.sha256(canonical(fields).encode("utf-8")).hexdigest()


class RequestCache:
    """Answers by request key, one JSON file each under ``folder/ab/<key>.json``."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.hits = 0
        self.misses = 0
        self.torn = 0
        self._lock = threading.Lock()

    def path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.json"

    def get(self, key: str) -> Optional[Any]:
        """The stored value, or None (absent, torn or for another key); counts hits and misses."""
        value = self._read(key)
        with self._lock:
            if value is None:
                self.misses += 1
            else:
                self.hits += 1
        return value

    def _read(self, key: str) -> Optional[Any]:
        path = self.path(key)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except OSError:
            return None
        try:
            entry = json.loads(text)
            value = entry["value"]
            whole = (isinstance(entry, dict) and entry.get("format") == FORMAT and entry.get("key") == key
                     and entry.get("sha256") == hashlib.sha256(canonical(value).encode("utf-8")).hexdigest())
        except (ValueError, KeyError, TypeError):
            whole = False
        if not whole:
            with self._lock:
                self.torn += 1
            return None
        return value

    def put(self, key: str, value: Any) -> None:
        """Store ``value`` (JSON data) under ``key``: temp file, then an atomic replace."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = canonical(value)
        entry = {"format": FORMAT, "key": key, "sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
                 "value": value}
        handle, temporary = tempfile.mkstemp(prefix=f".{key[:12]}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(handle, "w", encoding="utf-8") as stream:
                stream.write(canonical(entry))
            os.replace(temporary, path)
        except BaseException:
            try:
                os.unlink(temporary)
            except OSError:
                pass
            raise
