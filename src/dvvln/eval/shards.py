"""A sharded run's files (the layout is in :mod:`dvvln.eval.distributed`, which runs the
shards): which episodes go to which shard, the driver's results.jsonl written once per
episode, and the merge of the workers' shard files into it."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional, Sequence

from dvvln.eval.results_file import RESULTS, read_results, repair_tail

SHARDS_DIR = "shards"



class ShardFailed(RuntimeError):
    """A shard kept failing after every allowed replacement of its worker."""


def assign_shards(episode_ids: Sequence[str], workers: int) -> list[list[str]]:
    """Deterministic assignment: the i-th pending episode (in dataset order) goes to
    shard i mod workers, which balances long and short scans across shards."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    shards: list[list[str]] = [[] for _ in range(workers)]
    for position, episode_id in enumerate(episode_ids):
        shards[position % workers].append(episode_id)
    return shards


def shard_path(out: Path, shard: int) -> Path:
    return Path(out) / SHARDS_DIR / f"{shard}.jsonl"


class ResultSink:
    """The driver's append-only view of OUT/results.jsonl: each episode written once."""

    def __init__(self, out: Path, wanted: Optional[set[str]] = None):
        self.path = Path(out) / RESULTS
        self.path.parent.mkdir(parents=True, exist_ok=True)
        repair_tail(self.path)
        self.done: set[str] = set(read_results(self.path))
        self.wanted = wanted
        self.duplicates_dropped = 0
        self._handle = open(self.path, "a", encoding="utf-8")

    def add(self, records: Sequence[dict], count_duplicates: bool = True) -> int:
        """Append the records not yet present (fsynced); returns how many were new.
        ``duplicates_dropped`` counts records that arrived twice (e.g. a replaced
        worker reporting an episode again), not shard-file copies of streamed ones."""
        new = 0
        for record in records:
            episode_id = record.get("episode_id")
            if episode_id is None:
                raise ValueError(f"{self.path}: a worker sent a record with no 'episode_id' field")
            if self.wanted is not None and episode_id not in self.wanted:
                continue
            if episode_id in self.done:
                self.duplicates_dropped += count_duplicates
                continue
            self._handle.write(json.dumps(record) + "\n")
            self.done.add(episode_id)
            new += 1
        if new:
            self._handle.flush()
            os.fsync(self._handle.fileno())
        return new

    def close(self) -> None:
        self._handle.close()


def merge_shard_files(out: Path, sink: ResultSink, remove: bool = True,
                      shards: Optional[Sequence[int]] = None) -> int:
    """Move finished episodes from OUT/shards/*.jsonl into results.jsonl.

    Safe to interrupt: a record is only removed with its file, after it is in
    results.jsonl, and the sink never writes an episode twice."""
    folder = Path(out) / SHARDS_DIR
    if not folder.is_dir():
        return 0
    if shards is None:
        files = sorted(folder.glob("*.jsonl"))
    else:
        files = [shard_path(out, k) for k in shards]
    merged = 0
    for path in files:
        if not path.is_file():
            continue
        records = list(read_results(path).values())
        merged += sink.add(records, count_duplicates=False)
        if remove:
            path.unlink()
    return merged
