"""The on-disk request cache: content addressing, atomic writes, torn entries, workers."""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor

from dvvln.llm.base import TokenUsage
from dvvln.llm.request_cache import RequestCache, request_key


def test_key_is_the_content_not_its_layout():
    a = request_key({"model": "m", "messages": [{"role": "user", "content": "hi"}], "seed": 1, "sample": 0})
    b = request_key({"sample": 0, "seed": 1, "messages": [{"content": "hi", "role": "user"}], "model": "m"})
    assert a == b and len(a) == 64
    assert request_key({"model": "m", "seed": 2, "sample": 0}) != request_key({"model": "m", "seed": 2, "sample": 1})


def test_put_get_and_counts(tmp_path):
    cache = RequestCache(tmp_path / "c")
    key = request_key({"x": 1})
    assert cache.get(key) is None
    cache.put(key, {"message": {"content": "Action: B."}})
    assert cache.get(key) == {"message": {"content": "Action: B."}}
    assert RequestCache(tmp_path / "c").get(key) == {"message": {"content": "Action: B."}}  # on disk
    assert (cache.hits, cache.misses, cache.torn) == (1, 1, 0)
    assert not list((tmp_path / "c").rglob("*.tmp"))  # no temporary file left


def test_torn_or_edited_entries_are_ignored(tmp_path):
    cache = RequestCache(tmp_path)
    torn, edited, other = request_key({"k": "torn"}), request_key({"k": "edited"}), request_key({"k": "other"})
    for key in (torn, edited, other):
        cache.put(key, {"text": key})
    path = cache.path(torn)
    path.write_text(path.read_text()[:-7])  # a write cut short
    entry = json.loads(cache.path(edited).read_text())
    entry["value"]["text"] = "changed"
    cache.path(edited).write_text(json.dumps(entry))
    cache.path(other).rename(cache.path(other).with_name(f"{torn}.json.x"))  # not where its key says
    assert cache.get(torn) is None and cache.get(edited) is None and cache.get(other) is None
    assert cache.torn == 2 and cache.misses == 3
    cache.put(torn, {"text": "again"})
    assert cache.get(torn) == {"text": "again"}


def _write_many(folder: str, worker: int) -> int:
    cache = RequestCache(folder)
    for round_ in range(3):
        for index in range(40):
            cache.put(request_key({"i": index}), {"index": index, "text": "x" * (index * 50)})
    return worker


def test_concurrent_workers_never_leave_a_torn_entry(tmp_path):
    with ProcessPoolExecutor(max_workers=2) as pool:
        assert sorted(pool.map(_write_many, [str(tmp_path)] * 4, range(4))) == [0, 1, 2, 3]
    cache = RequestCache(tmp_path)
    for index in range(40):
        assert cache.get(request_key({"i": index})) == {"index": index, "text": "x" * (index * 50)}
    assert cache.torn == 0 and not list(tmp_path.rglob("*.tmp"))


def test_usage_adds_cache_counts():
    total = TokenUsage()
    total.add(TokenUsage(calls=1, prompt_tokens=5, cache_hits=2, requests=1))
    total.add(TokenUsage(calls=1, cache_hits=3))
    assert total.cache_counts() == {"cache_hits": 5, "requests": 1} and total.prompt_tokens == 5
    assert TokenUsage(**total.as_dict()) == total  # records rebuild a TokenUsage from it, counts included
