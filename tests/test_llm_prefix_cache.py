"""PrefixStore: prefix lookup by token blocks, subsumption and least-recently-used eviction."""

from __future__ import annotations

import pytest
import torch

from dvvln.llm.prefix_cache import BLOCK, PrefixStore


def states(ids, layers=2):
    """Fake per-layer states whose values encode the token ids (to check slicing)."""
    t = torch.tensor(ids, dtype=torch.float32).view(1, -1, 1)
    return [t.clone() for _ in range(layers)], [-t for _ in range(layers)]


def test_match_finds_the_longest_prefix_and_extends_inside_a_block():
    store = PrefixStore(1000)
    base = list(range(100, 100 + 3 * BLOCK + 5))
    assert store.add(base, *states(base))
    length, entry = store.match(base[: 2 * BLOCK + 3] + [7, 7, 7])
    assert length == 2 * BLOCK + 3 and entry.ids == tuple(base)
    assert torch.equal(entry.keys[0][0, :length, 0], torch.tensor(base[:length], dtype=torch.float32))
    assert store.match(base, cap=BLOCK + 1)[0] == BLOCK + 1  # a cap holds back the tail a caller needs
    assert store.match(base[: BLOCK - 1])[0] == 0  # shorter than a block: never reused
    assert store.match([1] + base[1:])[0] == 0  # differs in the first token


def test_add_skips_held_prefixes_and_replaces_extended_ones():
    store = PrefixStore(1000)
    long = list(range(3 * BLOCK))
    assert store.add(long[: 2 * BLOCK], *states(long[: 2 * BLOCK]))
    assert store.add(long, *states(long))  # extends the stored one: it replaces it
    assert len(store) == 1 and store.tokens == len(long)
    assert not store.add(long[: BLOCK + 3], *states(long[: BLOCK + 3]))  # already held inside `long`
    other = long[:BLOCK] + [999] * BLOCK
    assert store.add(other, *states(other))
    assert len(store) == 2
    assert store.match(other)[1].ids == tuple(other)
    assert store.match(long)[1].ids == tuple(long)


def test_least_recently_used_entries_go_first():
    store = PrefixStore(3 * BLOCK)
    a, b, c = ([k] * BLOCK for k in (1, 2, 3))
    for seq in (a, b):
        store.add(seq, *states(seq))
    length, entry = store.match(a)
    store.touch(entry, length)  # a used after b
    store.add(c, *states(c))
    store.add([4] * BLOCK, *states([4] * BLOCK))  # over budget: b goes, not a
    assert store.match(b)[0] == 0 and store.match(a)[0] == BLOCK
    assert store.tokens <= 3 * BLOCK
    assert not store.add([5] * (4 * BLOCK), *states([5] * (4 * BLOCK)))  # larger than the whole budget
    store.clear()
    assert len(store) == 0 and store.tokens == 0 and store.match(a)[0] == 0
    with pytest.raises(ValueError):
        PrefixStore(-1)
