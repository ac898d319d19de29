"""Sharded evaluation over Ray workers, resumable and tolerant of worker deaths.

Why it gives the same submission as one process: a backend's samples depend only on
(seed, prompt text, sample index), never on the batch (see :mod:`dvvln.llm.base`), and
every decision of an episode depends only on that episode's own prompts. So which
worker runs an episode, and beside which others, cannot change its trajectory -- bit
for bit as far as the backend keeps that contract bit for bit: HFBackend in fp32 with
``batch_size=1`` does; with bf16 autocast, and rarely with padded multi-prompt fp32
batches, float differences flip a sample now and then (docs/scaling.md).

Layout of a run directory::

    OUT/results.jsonl        finished episodes, appended by the driver only
    OUT/shards/<k>.jsonl     worker k's own results (same record format)
    OUT/submission.json, OUT/metrics.json   written by finalize()

Flow: the driver merges any shard files left by a killed run into results.jsonl,
assigns the pending episodes to shards (dataset order, position modulo the number of
shards) and starts one Ray streaming task per shard. Each task builds its own backend,
runs its shard with EvalRunner (lock-step batched) into its shard file and yields
every finished record, which the driver appends to results.jsonl at once (fsynced,
never twice). Tasks, unlike actors, run in pooled worker processes, so a process
imports torch once and serves many shards and runs. A task whose worker dies, or whose
backend call raises, is started again for only that shard's unfinished episodes (Ray's
own task retry is off so that every re-run is counted); after ``max_retries`` re-runs
of one shard the run stops with :class:`ShardFailed` and can be resumed. Killing the
driver loses at most the episodes in flight: the next run resumes from results.jsonl
and the shard files.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

from dvvln.eval.backends import BackendSpec, build_backend
from dvvln.eval.results_file import RESULTS, check_verifiers, read_results, warn_on_other_numerics
from dvvln.eval.runner import EvalRunner
from dvvln.eval.setup import EvalData, EvalSettings, make_navigator
from dvvln.eval.shards import SHARDS_DIR, ResultSink, ShardFailed, assign_shards, merge_shard_files, shard_path
from dvvln.llm.base import TokenUsage

__all__ = ["ShardWorker", "shard_stream", "run_sharded"]


class _ShardRunner(EvalRunner):
    """EvalRunner writing to OUT/shards/<k>.jsonl instead of OUT/results.jsonl."""

    def __init__(self, *args, results_file: Path, **kwargs):
        super().__init__(*args, **kwargs)
        self._results_file = Path(results_file)

    @property
    def results_path(self) -> Path:
        return self._results_file


class ShardWorker:
    """One shard's evaluation with its own backend: in a Ray task, or in-process."""

    def __init__(self, data: EvalData, settings: EvalSettings, spec: BackendSpec, out: str,
                 shard: int, attempt: int = 0, wrap_backend: Optional[Callable] = None):
        begin = time.perf_counter()
        self.data = data
        self.settings = settings
        self.shard = shard
        self.attempt = attempt
        self.out = Path(out)
        backend = build_backend(spec)
        if wrap_backend is not None:
            backend = wrap_backend(backend, shard, attempt)
        self.backend = backend
        self.navigator = make_navigator(backend, settings)
        self.load_seconds = time.perf_counter() - begin

    def run(self, episode_ids: Sequence[str], on_record: Callable[[dict], None]) -> dict:
        """Run the episodes into OUT/shards/<k>.jsonl, handing each finished record to
        ``on_record``; returns a summary (usage, counts, timings, fault counts)."""
        from dvvln.eval.faults import fault_counts

        by_id = {e.episode_id: e for e in self.data.episodes}
        missing = [i for i in episode_ids if i not in by_id]
        if missing:
            raise KeyError(f"shard {self.shard}: episodes {missing[:3]} are not in the worker's data")
        path = shard_path(self.out, self.shard)
        path.parent.mkdir(parents=True, exist_ok=True)
        # a previous attempt on this node may have finished some already (the driver
        # cannot always read this file: on a multi-node cluster it is node-local)
        existing = read_results(path)
        for episode_id in episode_ids:
            if episode_id in existing:
                on_record(existing[episode_id])
        todo = [by_id[i] for i in episode_ids if i not in existing]
        shard_episodes = [by_id[i] for i in episode_ids]
        runner = _ShardRunner(shard_episodes, self.data.graphs, self.data.observer, self.navigator, self.out,
                              bbox=self.data.bbox, batch_episodes=self.settings.batch_episodes,
                              config=self.settings.as_dict(), on_episode=on_record, results_file=path,
                              avoid_revisits=self.settings.avoid_revisits, verifiers=self.settings.verifiers)
        finished = runner.run_episodes(shard_episodes, skip=existing) if todo else 0
        return {
            "shard": self.shard,
            "attempt": self.attempt,
            "finished": finished,
            "reused_from_shard_file": len(episode_ids) - len(todo),
            "usage": self.backend.usage.as_dict(),
            "navigator_counts": dict(self.navigator.counts),
            "observer_counts": dict(self.data.observer.counts),
            "run_seconds": round(runner.seconds, 3),
            "load_seconds": round(self.load_seconds, 3),
            "faults": fault_counts(self.backend),
            "backend": getattr(self.backend, "name", type(self.backend).__name__),
            "pid": os.getpid(),
        }


_DONE = object()


def shard_stream(data: EvalData, settings: EvalSettings, spec: BackendSpec, out: str, shard: int, attempt: int,
                 wrap_backend: Optional[Callable], episode_ids: Sequence[str]) -> Iterator[tuple[str, dict]]:
    """Run one shard, yielding ("record", r) as each episode finishes, then ("summary", s).

    A Ray streaming-generator task: records reach the driver while the shard runs, and
    the task runs in a pooled worker process, so torch and transformers are imported
    once per process, not once per shard."""
    worker = ShardWorker(data, settings, spec, out, shard, attempt, wrap_backend)
    mailbox: queue.Queue = queue.Queue()
    outcome: dict = {}

    def work() -> None:
        try:
            outcome["summary"] = worker.run(episode_ids, mailbox.put)
        except BaseException as error:  # re-raised in the task's own thread below
            outcome["error"] = error
        finally:
            mailbox.put(_DONE)

    thread = threading.Thread(target=work, name=f"dvvln-shard-{shard}", daemon=True)
    thread.start()
    while True:
        item = mailbox.get()
        if item is _DONE:
            break
        yield ("record", item)
    thread.join()
    if "error" in outcome:
        raise outcome["error"]
    yield ("summary", outcome["summary"])


class _Totals:
    """What finalize() reads from a navigator, summed over the workers of this run."""

    def __init__(self, name: str):
        self.name = name
        self.usage = TokenUsage()
        self.counts: Counter = Counter()
        self.backend = self


class _ObserverTotals:
    def __init__(self):
        self.counts: Counter = Counter()


def _connect(address: Optional[str], workers: int, cpus_per_worker: float) -> bool:
    """Join a cluster (address) or start a light local one; True when we started it."""
    import ray

    if ray.is_initialized():
        return False
    if address in (None, "", "local"):
        ray.init(
            num_cpus=max(1, math.ceil(workers * cpus_per_worker)),
            include_dashboard=False,
            object_store_memory=256 * 1024 * 1024,
            log_to_driver=False,
            configure_logging=False,
        )
    else:
        ray.init(address=address)
    return True


@dataclass
class _Shard:
    index: int
    ids: list[str]
    attempt: int = 0
    stream: object = None
    summary: Optional[dict] = None


def run_sharded(
    eval_data: EvalData,
    settings: EvalSettings,
    out: Path | str,
    backend: str = "hf",
    model: Optional[str] = None,
    adapter: Optional[str] = None,
    base_url: Optional[str] = None,
    address: Optional[str] = None,
    workers: int = 2,
    threads: Optional[int] = None,
    *,
    backend_options: Optional[dict] = None,
    wrap_backend: Optional[Callable] = None,
    max_retries: int = 3,
    cpus_per_worker: float = 1.0,
    poll_seconds: float = 0.25,
    progress: Optional[Callable[[int, int], None]] = None,
) -> dict:
    """Evaluate ``eval_data`` in ``workers`` Ray tasks; returns finalize()'s metrics.

    ``address``: a Ray cluster address, or None/"local" for a local cluster sized to
    the workers. Each worker builds its backend with ``build_backend(BackendSpec.of(backend, ...))``
    (with ``backend="openai"`` they all call the one server at ``base_url``);
    ``wrap_backend(backend, shard, attempt)`` may wrap it (e.g. a
    :class:`~dvvln.eval.faults.FaultPlan`). metrics["distributed"] reports shards,
    retries, worker failures and episodes re-run.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if max_retries < 0:
        raise ValueError(f"max_retries must be >= 0, got {max_retries}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()
    wanted = {e.episode_id for e in eval_data.episodes}
    if len(wanted) != len(eval_data.episodes):
        raise ValueError("episode ids are not unique; sharding needs one id per episode")
    check_verifiers(out / RESULTS, read_results(out / RESULTS).values(), settings.verifiers)
    sink = ResultSink(out, wanted)
    resumed = len(sink.done)
    recovered = merge_shard_files(out, sink)
    pending = [e.episode_id for e in eval_data.episodes if e.episode_id not in sink.done]
    info = {
        "address": address or "local",
        "workers": workers,
        "resumed_episodes": resumed,
        "recovered_from_shard_files": recovered,
        "pending_episodes": len(pending),
        "retries": 0,
        "worker_failures": 0,
        "rerun_episodes": 0,
        "failures": [],
        "shards": [],
    }
    totals = _Totals(name=str(backend))
    observer_totals = _ObserverTotals()
    started_ray = False
    try:
        if pending:
            started_ray = _connect(address, workers, cpus_per_worker)
            _drive(eval_data, settings, out, sink, pending, workers, info, totals, observer_totals,
                   BackendSpec.of(backend, model, adapter, base_url,
                                  threads if threads is not None else max(1, int(cpus_per_worker)),
                                  **dict(backend_options or {})),
                   wrap_backend, max_retries, cpus_per_worker, poll_seconds, progress, len(wanted))
            merge_shard_files(out, sink)
            if len(wanted) > len(pending):
                _check_resumed_numerics(sink.path, set(pending))
    finally:
        sink.close()
        if started_ray:
            import ray

            ray.shutdown()
    folder = out / SHARDS_DIR
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    info["wall_seconds"] = round(time.perf_counter() - begin, 3)
    info["duplicates_dropped"] = sink.duplicates_dropped
    config = settings.as_dict()
    config["distributed"] = {"address": info["address"], "workers": workers}
    runner = EvalRunner(eval_data.episodes, eval_data.graphs, observer_totals, totals, out,
                        bbox=eval_data.bbox, config=config, verifiers=settings.verifiers)
    runner.seconds = sum(s["run_seconds"] for s in info["shards"])
    metrics = runner.finalize()
    metrics["distributed"] = info
    from dvvln.env.submission import atomic_write_json
    from dvvln.eval.results_file import METRICS

    atomic_write_json(out / METRICS, metrics)
    return metrics


def _check_resumed_numerics(results_path: Path, this_run: set[str]) -> None:
    """The sharded twin of EvalRunner's resume check: the workers' arithmetic is only
    known from the records they wrote, so it is checked after they ran."""
    records = read_results(results_path)
    current = {r["numerics"] for key, r in records.items() if key in this_run and "numerics" in r}
    warn_on_other_numerics(results_path, (r for key, r in records.items() if key not in this_run), current,
                           stacklevel=4)


def _drive(eval_data, settings, out, sink, pending, workers, info, totals, observer_totals, spec,
           wrap_backend, max_retries, cpus_per_worker, poll_seconds, progress, total) -> None:
    import ray
    from ray.exceptions import RayError

    # max_retries=0: Ray must not re-run a crashed shard behind our back; the driver
    # re-runs only the unfinished episodes and counts it.
    task = ray.remote(shard_stream).options(num_returns="streaming", num_cpus=cpus_per_worker, max_retries=0)
    data_ref = ray.put(eval_data)
    streams: dict = {}

    def start(shard: _Shard) -> None:
        remaining = [i for i in shard.ids if i not in sink.done]
        shard.stream = task.remote(data_ref, settings, spec, str(out), shard.index, shard.attempt,
                                   wrap_backend, remaining)
        streams[shard.stream] = shard

    def fail(shard: _Shard, error: BaseException) -> None:
        streams.pop(shard.stream, None)
        if _failed(shard, error, out, sink, info, max_retries):
            shard.attempt += 1
            start(shard)

    for shard in (_Shard(k, ids) for k, ids in enumerate(assign_shards(pending, workers)) if ids):
        start(shard)
    try:
        while streams:
            ready, _ = ray.wait(list(streams), num_returns=1, timeout=poll_seconds)
            for stream in ready:
                shard = streams[stream]
                try:
                    ref = next(stream)
                except StopIteration:
                    streams.pop(stream)
                    left = [i for i in shard.ids if i not in sink.done]
                    if shard.summary is None or left:
                        fail(shard, RuntimeError(f"shard stream ended with {len(left)} episodes unreported"))
                    continue
                try:
                    kind, payload = ray.get(ref)
                except RayError as error:
                    fail(shard, error)
                    continue
                if kind == "record":
                    if sink.add([payload]) and progress is not None:
                        progress(len(sink.done), total)
                else:
                    shard.summary = payload
                    _account(payload, totals, observer_totals)
                    info["shards"].append({k: payload[k] for k in ("shard", "attempt", "finished", "run_seconds",
                                                                    "load_seconds", "faults", "pid")}
                                          | {"episodes": len(shard.ids)})
    except BaseException:
        for stream in streams:
            try:
                ray.cancel(stream, force=True)
            except Exception:  # already finished or gone
                pass
        raise


def _failed(shard: _Shard, error: BaseException, out: Path, sink: ResultSink, info: dict, max_retries: int) -> bool:
    """Record a shard failure and keep what it finished; True when a new worker should
    run the rest, False when nothing is left; raises after ``max_retries``."""

    info["worker_failures"] += 1
    merge_shard_files(out, sink, shards=[shard.index])
    left = [i for i in shard.ids if i not in sink.done]
    message = f"{type(error).__name__}: {str(error).strip().splitlines()[0] if str(error).strip() else ''}"
    info["failures"].append({"shard": shard.index, "attempt": shard.attempt, "error": message[:300],
                             "unfinished": len(left)})
    if not left:
        return False
    if shard.attempt >= max_retries:
        raise ShardFailed(
            f"shard {shard.index} failed {shard.attempt + 1} times ({len(left)} episodes unfinished); "
            f"last error: {message}. Finished episodes are kept in {Path(out) / RESULTS}: rerun to resume."
        ) from error
    info["retries"] += 1
    info["rerun_episodes"] += len(left)
    return True


def _account(summary: dict, totals: _Totals, observer_totals: _ObserverTotals) -> None:
    usage = summary["usage"]
    totals.usage.add(TokenUsage(**usage))
    totals.counts.update(summary["navigator_counts"])
    observer_totals.counts.update(summary["observer_counts"])
    totals.name = summary["backend"]
