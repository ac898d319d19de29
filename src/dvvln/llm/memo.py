"""A content-addressed request memo in front of any backend.

The backend contract makes a prompt's samples a function of (seed, prompt, sample
index, settings) alone, never of the batch (:func:`dvvln.llm.base.prompt_seed`). So an
identical request can be answered from what an earlier one returned: several runs over
the same episodes (a verifier study's rows, an ablation's modes) reach many of the same
states and ask for the same candidates. :class:`MemoBackend` keys every prompt of a
``generate`` call by sha256(prompt, n, temperature, top_p, max_new_tokens, stop, seed),
and every ``score`` pair by sha256(prompt, continuation); it sends only the misses to
the wrapped backend, in one batched call.

With ``path`` the memo is also a JSONL file, appended and fsynced once per call, read
back on start (a torn last line is ignored), so a resumed study pays for no request
twice. What differs from running without it: a state's samples are those computed in
whichever batch first asked for them; a batch's arithmetic can move logits in the last
bits, so near ties may break differently than in a run without the memo.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Optional, Sequence

from dvvln.llm.base import LLMBackend


def request_key(kind: str, *parts: object) -> str:
    return hashlib.sha256(json.dumps([kind, *parts], ensure_ascii=False).encode("utf-8")).hexdigest()


class MemoBackend:
    """Answers repeated requests from memory (and a file); everything else is the inner backend's."""

    def __init__(self, inner: LLMBackend, path: Optional[Path | str] = None):
        self.inner = inner
        self.path = Path(path) if path is not None else None
        self.hits = 0
        self.misses = 0
        self._memo: dict[str, object] = {}
        if self.path is not None and self.path.is_file():
            self._load(self.path)

    def _load(self, path: Path) -> None:
        lines = path.read_text(encoding="utf-8").splitlines()
        for number, line in enumerate(lines, start=1):
            try:
                key, value = json.loads(line)
            except (json.JSONDecodeError, ValueError, TypeError):
                if number == len(lines):
                    break  # killed mid-write
                raise ValueError(f"{path}: line {number} is not a [key, value] JSON pair") from None
            self._memo[key] = value
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            with open(path, "r+b") as handle:
                handle.truncate(data.rfind(b"\n") + 1)

    def _store(self, entries: list[tuple[str, object]]) -> None:
        for key, value in entries:
            self._memo[key] = value
        if self.path is None or not entries:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as sink:
            for key, value in entries:
                sink.write(json.dumps([key, value], ensure_ascii=False) + "\n")
            sink.flush()
            os.fsync(sink.fileno())

    # the wrapped backend's attributes (name, numerics, adapter_config, clear_prefix_cache, ...)
    def __getattr__(self, name: str):
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def usage(self):
        return self.inner.usage

    @usage.setter
    def usage(self, value) -> None:
        self.inner.usage = value

    def generate(self, prompts: Sequence[str], n: int = 1, temperature: float = 0.0, top_p: float = 1.0,
                 max_new_tokens: int = 64, stop: Sequence[str] = (), seed: int = 0) -> list[list[str]]:
        keys = [request_key("generate", p, n, float(temperature), float(top_p), max_new_tokens, list(stop), seed)
                for p in prompts]
        missing = [i for i, key in enumerate(keys) if key not in self._memo]
        unique = list(dict.fromkeys(keys[i] for i in missing))
        first = {}
        for i in missing:
            first.setdefault(keys[i], i)
        if unique:
            answers = self.inner.generate([prompts[first[k]] for k in unique], n=n, temperature=temperature,
                                          top_p=top_p, max_new_tokens=max_new_tokens, stop=stop, seed=seed)
            self._store([(key, list(texts)) for key, texts in zip(unique, answers)])
        self.misses += len(unique)
        self.hits += len(prompts) - len(unique)
        return [list(self._memo[key]) for key in keys]

    def score(self, prompts: Sequence[str], continuations: Sequence[str]) -> list[float]:
        keys = [request_key("score", p, c) for p, c in zip(prompts, continuations)]
        unique = list(dict.fromkeys(k for k in keys if k not in self._memo))
        where = {}
        for i, key in enumerate(keys):
            where.setdefault(key, i)
        if unique:
            values = self.inner.score([prompts[where[k]] for k in unique], [continuations[where[k]] for k in unique])
            self._store([(key, float(v)) for key, v in zip(unique, values)])
        self.misses += len(unique)
        self.hits += len(keys) - len(unique)
        return [float(self._memo[key]) for key in keys]

    def counts(self) -> dict:
        return {"memo_hits": self.hits, "memo_misses": self.misses}
