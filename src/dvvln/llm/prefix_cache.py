"""Key/value states of recently prefilled prompts, kept so a later call that starts
with the same tokens computes only the rest.

Why across calls: one DV-VLN decision sends the same context to the backend several
times -- the K samples of the navigation prompt, then True-False prompts that extend
that very prompt with each candidate, then (adaptive mode) the same verifier prompts
round after round, and the next step repeats the instruction. Within one call the HF
backend already prefills a shared head once; this store carries heads over from one
call to the next.

Lookup is by blocks of ``BLOCK`` tokens, chained so that a block's key stands for the
whole prefix up to it (the way vLLM's prefix cache finds blocks), then extended token
by token inside the last block. Entries are whole sequences, evicted least recently
used first once the stored tokens pass ``max_tokens``.

The states are only valid for the weights that made them: a backend whose weights
change (mid-training evaluation) must not keep a store, or must ``clear()`` it.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Optional, Sequence

import torch

BLOCK = 16
"""Tokens per lookup block (prefixes shorter than one block are never reused)."""


@dataclass
class StoredPrefix:
    ids: tuple[int, ...]
    #: per layer, (kv_heads, len(ids), head_dim); cloned, so the batch they came from can go
    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    number: int = 0
    last_used: int = 0
    block_keys: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.ids)


def _block_keys(ids: Sequence[int], limit: Optional[int] = None) -> list[int]:
    """Chained hashes of the first ``limit // BLOCK`` full blocks of ``ids``."""
    count = (len(ids) if limit is None else min(limit, len(ids))) // BLOCK
    keys, previous = [], 0
    for block in range(count):
        previous = hash((previous, tuple(ids[block * BLOCK : (block + 1) * BLOCK])))
        keys.append(previous)
    return keys


class PrefixStore:
    """Least-recently-used store of per-sequence KV states, searched by prefix."""

    def __init__(self, max_tokens: int):
        if max_tokens < 0:
            raise ValueError(f"max_tokens must be >= 0, got {max_tokens}")
        self.max_tokens = max_tokens
        self._entries: dict[int, StoredPrefix] = {}
        self._by_block: dict[int, set[int]] = {}
        self._ids = itertools.count()
        self._clock = itertools.count(1)
        self.tokens = 0
        self.hits = 0
        self.reused_tokens = 0

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        self._entries.clear()
        self._by_block.clear()
        self.tokens = 0

    def match(self, ids: Sequence[int], cap: Optional[int] = None) -> tuple[int, Optional[StoredPrefix]]:
        """Longest stored prefix of ``ids`` (at most ``cap`` tokens), and its entry."""
        cap = len(ids) if cap is None else min(cap, len(ids))
        if cap < BLOCK or not self._entries:
            return 0, None
        best: Optional[StoredPrefix] = None
        blocks = 0
        for block, key in enumerate(_block_keys(ids, cap)):
            owners = self._by_block.get(key)
            if not owners:
                break
            entry = max((self._entries[i] for i in owners), key=lambda e: e.last_used)
            end = (block + 1) * BLOCK
            if entry.ids[:end] != tuple(ids[:end]):
                break  # a hash collision: treat as the end of the match
            best, blocks = entry, block + 1
        if best is None:
            return 0, None
        length = blocks * BLOCK
        limit = min(cap, len(best))
        while length < limit and best.ids[length] == ids[length]:
            length += 1
        return length, best

    def touch(self, entry: StoredPrefix, reused: int) -> None:
        entry.last_used = next(self._clock)
        self.hits += 1
        self.reused_tokens += reused

    def add(self, ids: Sequence[int], keys: list[torch.Tensor], values: list[torch.Tensor]) -> bool:
        """Store a sequence's states; False when it is too short, too long for the
        budget, or already held as (a prefix of) a stored sequence."""
        ids = tuple(ids)
        if len(ids) < BLOCK or len(ids) > self.max_tokens:
            return False
        length, entry = self.match(ids)
        if entry is not None:
            if length == len(ids):
                entry.last_used = next(self._clock)
                return False  # already held, whole
            if length == len(entry):
                self._remove(entry.number)  # the new sequence extends it
        while self._entries and self.tokens + len(ids) > self.max_tokens:
            oldest = min(self._entries, key=lambda i: self._entries[i].last_used)
            self._remove(oldest)
        number = next(self._ids)
        stored = StoredPrefix(ids, [k.clone() for k in keys], [v.clone() for v in values], number=number,
                              last_used=next(self._clock), block_keys=_block_keys(ids))
        self._entries[number] = stored
        for key in stored.block_keys:
            self._by_block.setdefault(key, set()).add(number)
        self.tokens += len(ids)
        return True

    def _remove(self, number: int) -> None:
        entry = self._entries.pop(number)
        for key in entry.block_keys:
            owners = self._by_block.get(key)
            if owners is not None:
                owners.discard(number)
                if not owners:
                    del self._by_block[key]
        self.tokens -= len(entry)
