"""Batched, resumable evaluation of a navigator over many episodes.

Episodes advance in lock step: at every phase all prompts of all active episodes go to
the backend in one call. Each finished episode is appended to ``results.jsonl`` at
once (flushed and fsynced), so a killed run resumes without losing or repeating an
episode; a torn last line is ignored. At the end ``submission.json`` (leaderboard
format) and ``metrics.json`` (metrics with 95% intervals, counts, cost) are written
atomically. :meth:`EvalRunner.run` reports its progress (episodes, decisions per
second) to ``dvvln.eval.progress.current_reporter()``, silent unless a command set one.

Each record carries the backend's ``numerics`` (e.g. ``cpu-avx512-bf16:float32+bf16-autocast``)
when the backend reports one: greedy trajectories are the same run to run only on the
same arithmetic, so resuming a run on a machine that computes differently (a CPU
without native bf16 runs fp32) warns, and metrics.json counts the episodes per path.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from dvvln.agent.navigator import Navigator
from dvvln.agent.selectors import most_voted
from dvvln.env.agents import run_agent
from dvvln.env.datasets import Episode
from dvvln.env.graph import GraphStore
from dvvln.env.nav_env import NavEnv
from dvvln.env.objects import BBoxIndex
from dvvln.env.observations import ObservationBuilder
from dvvln.env.submission import atomic_write_json, score_predictions, write_submission
from dvvln.env.teacher import Teacher
from dvvln.eval.budget import Budget, BudgetReached, Spent, cost_totals
from dvvln.eval.ceiling import teacher_summary
from dvvln.eval.progress import Reporter, current_reporter, resuming_message
from dvvln.eval.results_file import (METRICS, RESULTS, SUBMISSION, check_verifiers, read_results, repair_tail,
                                     warn_on_other_numerics)

COST_KEYS = ("wall_seconds", "backend_calls", "prompt_tokens", "generated_tokens", "scored_tokens",
             "cached_prompt_tokens", "requests", "cache_hits")


def _cost_counters(usage) -> tuple:
    """The running values behind COST_KEYS, in that order."""
    return (time.perf_counter(), usage.calls, usage.prompt_tokens, usage.generated_tokens,
            usage.scored_tokens, getattr(usage, "cached_prompt_tokens", 0), getattr(usage, "requests", 0),
            getattr(usage, "cache_hits", 0))


class TracingAgent:
    """The navigator as the episode loop drives it (``dvvln.env.agents.run_agent``),
    keeping what ``results.jsonl`` records of each episode: its per-step traces (with the
    teacher letters) and its share of the backend cost of every lock-step phase it took
    part in (a phase serves every active episode, so its cost is shared equally)."""

    def __init__(self, navigator: Navigator, teacher: Teacher,
                 on_decisions: Optional[Callable[[int], None]] = None):
        self.navigator = navigator
        self.teacher = teacher
        #: called with the number of decisions after every lock-step phase (progress)
        self.on_decisions = on_decisions
        self.name = navigator.name
        self.traces: list[list[dict]] = []
        self.costs: list[dict] = []

    def reset(self, episodes: Sequence[Episode]) -> None:
        self.navigator.reset(episodes)
        self.traces = [[] for _ in episodes]
        self.costs = [dict.fromkeys(COST_KEYS, 0.0) for _ in episodes]

    def act(self, env: NavEnv, indices: Sequence[int], observations: Sequence) -> list[str]:
        contexts = self.navigator.contexts(env, indices, observations, teacher=self.teacher)
        usage = self.navigator.backend.usage
        before = _cost_counters(usage)
        decisions = self.navigator.decide(contexts)
        after = _cost_counters(usage)
        share = [(b - a) / len(indices) for a, b in zip(before, after)]
        for index, context, decision in zip(indices, contexts, decisions):
            self.traces[index].append(decision.trace(context))
            for key, value in zip(COST_KEYS, share):
                self.costs[index][key] += value
        if self.on_decisions is not None:
            self.on_decisions(len(decisions))
        return [decision.letter for decision in decisions]


@dataclass
class RunSummary:
    metrics: dict
    new_episodes: int
    resumed_episodes: int


LAST_PATH_POSITION = 5
"""Positions on the reference path from here on are pooled in ``by_path_position``."""


def decisions_on_reference_path(episodes: Sequence[Episode], done: dict[str, dict]) -> dict:
    """How often a run's own decisions took the expert's action, wherever the agent stood
    on its reference path (the expert's action there: the path's next viewpoint, or stop
    at its end). For verified decisions it also says how often the most-voted candidate
    (what ``vote`` would have executed) was the expert's, so a verifier that overrides
    the vote can be judged on the trajectories it produced, not only teacher-forced.
    ``by_path_position`` splits the share by how far along the path the agent stood
    (0: the start, where one wrong first move loses most R2R episodes; the last key
    pools the rest). Steps recorded before traces carried option targets are not counted.

    ``forward_rule`` compares, on the decisions where the expert moves, the agent with
    the instruction-free forward rule (smallest turn; the trace's ``forward``) at the
    very same states: where the agent falls below it, it would do better ignoring the
    instruction."""
    counts = Counter()
    by_position: dict[str, Counter] = {}
    for episode in episodes:
        path = episode.reference_path
        index = {viewpoint: i for i, viewpoint in enumerate(path)}
        for step in done[episode.episode_id]["steps"]:
            targets = step.get("targets")
            position = index.get(step["viewpoint"])
            if targets is None or position is None:
                continue
            expert = path[position + 1] if position + 1 < len(path) else None
            chose = step["choice"] in targets and targets[step["choice"]] == expert
            counts["decisions"] += 1
            counts["chose_expert"] += chose
            bucket = str(position) if position < LAST_PATH_POSITION else f"{LAST_PATH_POSITION}+"
            by_position.setdefault(bucket, Counter()).update(decisions=1, chose_expert=int(chose))
            forward = step.get("forward")
            if expert is not None and forward is not None:
                forward_right = targets.get(forward) == expert
                counts.update(moves=1, moves_chose_expert=int(chose), moves_forward_expert=int(forward_right))
                by_position[bucket].update(moves=1, forward_expert=int(forward_right))
            candidates = step["candidates"]
            if step["verified"] and candidates:
                top = candidates[most_voted([c["votes"] for c in candidates])]["letter"]
                counts["verified"] += 1
                counts["verified_chose_expert"] += chose
                counts["verified_top_voted_expert"] += top in targets and targets[top] == expert
                counts["verified_overrode_vote"] += top != step["choice"]

    def rate(part: str, whole: str) -> Optional[float]:
        return round(100.0 * counts[part] / counts[whole], 2) if counts[whole] else None

    return {
        "decisions": counts["decisions"],
        "chose_expert": rate("chose_expert", "decisions"),
        "verified": counts["verified"],
        "verified_chose_expert": rate("verified_chose_expert", "verified"),
        "verified_top_voted_expert": rate("verified_top_voted_expert", "verified"),
        "verified_overrode_vote": counts["verified_overrode_vote"],
        "forward_rule": {
            "decisions": counts["moves"],
            "agent_chose_expert": rate("moves_chose_expert", "moves"),
            "forward_chose_expert": rate("moves_forward_expert", "moves"),
        },
        "by_path_position": {
            key: {"decisions": c["decisions"], "chose_expert": round(100.0 * c["chose_expert"] / c["decisions"], 2),
                  "forward_rule_expert": round(100.0 * c["forward_expert"] / c["moves"], 2) if c["moves"] else None}
            for key, c in sorted(by_position.items(), key=lambda item: int(item[0].rstrip("+")))
        },
    }


class EvalRunner:
    def __init__(
        self,
        episodes: Sequence[Episode],
        graphs: GraphStore,
        observer: ObservationBuilder,
        navigator: Navigator,
        out_dir: Path | str,
        bbox: Optional[BBoxIndex] = None,
        batch_episodes: Optional[int] = None,
        config: Optional[dict] = None,
        on_episode: Optional[Callable[[dict], None]] = None,
        avoid_revisits: bool = False,
        verifiers: str = "model",
        progress: Optional[Reporter] = None,
        budget: Optional[Budget] = None,
    ):
        self.episodes = list(episodes)
        self.graphs = graphs
        self.observer = observer
        self.navigator = navigator
        self.out_dir = Path(out_dir)
        self.bbox = bbox
        self.batch_episodes = batch_episodes
        self.config = dict(config or {})
        self.on_episode = on_episode
        self.avoid_revisits = avoid_revisits
        #: what verified the decisions (EvalSettings.verifiers): a results file holds one kind only
        self.verifiers = verifiers
        self.teacher = Teacher(bbox)
        self.counts: Counter = Counter()
        self.seconds = 0.0
        #: where run() reports (default: dvvln.eval.progress.current_reporter(), silent outside a job)
        self.progress = progress
        self.task = None
        #: the token and cost budget (default: the one ``config`` holds, eval.budget)
        self.budget = budget if budget is not None else Budget.of(self.config)
        #: what the episodes in results.jsonl paid (read by run_episodes, added to by _write)
        self.spent = Spent()

    @property
    def results_path(self) -> Path:
        return self.out_dir / RESULTS

    def pending(self, done: Optional[dict[str, dict]] = None) -> list[Episode]:
        done = read_results(self.results_path) if done is None else done
        return [e for e in self.episodes if e.episode_id not in done]

    def run_episodes(self, episodes: Sequence[Episode], skip: Iterable[str] = ()) -> int:
        """Run episodes to completion, appending each finished one; returns the count.

        Lock-step groups are cut from ``episodes`` as given, and only then are the
        ``skip`` ids (finished before a kill) left out of their groups. So a resumed run
        puts every unfinished episode in the group it had in the uninterrupted run:
        only a group the kill fell inside runs with fewer members.

        With a budget (eval.budget) a group starts with only the episodes that fit in
        what is left at the mean cost of the finished ones (every episode in the
        results file counts); when fewer than the whole group fit, the run stops after
        them with :class:`~dvvln.eval.budget.BudgetReached`.
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        repair_tail(self.results_path)
        skip = set(skip)
        size = self.batch_episodes or max(1, len(episodes))
        self.spent = Spent.of(read_results(self.results_path).values()) if self.budget.limited else Spent()
        finished = 0
        with open(self.results_path, "a", encoding="utf-8") as sink:
            for start in range(0, len(episodes), size):
                group = [e for e in episodes[start:start + size] if e.episode_id not in skip]
                if not group:
                    continue
                fits = self.budget.fit(self.spent, len(group)) if self.budget.limited else len(group)
                if fits:
                    finished += self._run_group(group[:fits], sink)
                if fits < len(group):
                    saved = len({e.episode_id for e in self.episodes} & set(read_results(self.results_path)))
                    raise BudgetReached(self.budget.reached_message(self.spent, saved, len(self.episodes),
                                                                    self.out_dir))
        return finished

    def _run_group(self, group: Sequence[Episode], sink) -> int:
        # A group starts from a backend without prompt states kept from earlier groups:
        # reused states change where a prefill splits, and under bf16 that moves logits
        # enough to flip near ties, so a resumed run (a fresh process) would part from
        # the uninterrupted one. Recomputing the shared head once per group costs little.
        clear_prefix_cache = getattr(self.navigator.backend, "clear_prefix_cache", None)
        if callable(clear_prefix_cache):
            clear_prefix_cache()
        env = NavEnv(group, self.graphs, self.observer, avoid_revisits=self.avoid_revisits)
        agent = TracingAgent(self.navigator, self.teacher, on_decisions=self.task.count if self.task else None)
        finished = 0

        def write(index: int, state) -> None:
            nonlocal finished
            self._write(sink, state, agent.traces[index], agent.costs[index])
            finished += 1

        begin = time.perf_counter()
        run_agent(env, agent, on_finished=write)
        self.seconds += time.perf_counter() - begin
        return finished

    def _write(self, sink, state, trace: list[dict], cost: dict) -> None:
        record = {
            "episode_id": state.episode.episode_id,
            "scan": state.episode.scan,
            "instruction": state.episode.instruction,
            "trajectory": state.trajectory,
            "ended_by": state.ended_by,
            "decisions": len(trace),
            "cost": {k: round(v, 6) for k, v in cost.items()},
            "steps": trace,
        }
        numerics = getattr(self.navigator.backend, "numerics", None)
        if numerics:
            record["numerics"] = numerics
        if self.verifiers != "model":
            record["verifiers"] = self.verifiers
        sink.write(json.dumps(record) + "\n")
        sink.flush()
        os.fsync(sink.fileno())
        self.spent.add(record)
        self.counts["episodes"] += 1
        self.counts[f"ended_by_{state.ended_by}"] += 1
        if self.task is not None:
            self.task.advance()
        if self.on_episode is not None:
            self.on_episode(record)

    def finalize(self) -> dict:
        """Write submission.json and metrics.json from everything in results.jsonl."""
        done = read_results(self.results_path)
        missing = [e.episode_id for e in self.episodes if e.episode_id not in done]
        if missing:
            raise RuntimeError(f"{len(missing)} episodes have no result yet, e.g. {missing[:3]}")
        trajectories = {e.episode_id: done[e.episode_id]["trajectory"] for e in self.episodes}
        write_submission(self.out_dir / SUBMISSION, trajectories)
        _, metrics = score_predictions(trajectories, self.episodes, self.graphs, self.bbox)
        decisions = sum(done[e.episode_id]["decisions"] for e in self.episodes)
        flags = Counter()
        for e in self.episodes:
            for step in done[e.episode_id]["steps"]:
                flags["verified"] += step["verified"]
                flags["skipped_verification"] += step["skipped"]
                flags["fallback"] += step["fallback"]
        usage = self.navigator.backend.usage.as_dict()
        metrics.update({
            "decisions": decisions,
            "decision_flags": dict(flags),
            "ended_by": dict(Counter(done[e.episode_id]["ended_by"] for e in self.episodes)),
            "navigator_counts": dict(self.navigator.counts),
            "observation_counts": dict(self.observer.counts),
            "backend": getattr(self.navigator.backend, "name", type(self.navigator.backend).__name__),
            "usage_this_process": usage,
            "wall_seconds_this_process": round(self.seconds, 3),
            "config": self.config,
            "numerics": dict(Counter(done[e.episode_id].get("numerics", "unrecorded") for e in self.episodes)),
            "on_reference_path": decisions_on_reference_path(self.episodes, done),
            "verifiers": self.verifiers,
            "teacher": teacher_summary(done[e.episode_id] for e in self.episodes),
        })
        # cost per decision from the per-episode records, so a resumed run still reports it
        costed = [done[e.episode_id] for e in self.episodes if "cost" in done[e.episode_id]]
        costed_decisions = sum(r["decisions"] for r in costed)
        if costed_decisions:
            metrics["cost_per_decision"] = {
                key: round(sum(r["cost"].get(key, 0.0) for r in costed) / costed_decisions, 5) for key in COST_KEYS
            }
        # the run's totals and means per episode (and in USD with --price-in/--price-out)
        metrics.update(cost_totals(costed, COST_KEYS, self.budget))
        atomic_write_json(self.out_dir / METRICS, metrics)
        return metrics

    def run(self) -> RunSummary:
        done = read_results(self.results_path)
        check_verifiers(self.results_path, done.values(), self.verifiers)
        pending = self.pending(done)
        resumed = len(self.episodes) - len(pending)
        current = getattr(self.navigator.backend, "numerics", None)
        if pending and resumed and current:
            warn_on_other_numerics(self.results_path, done.values(), {current}, stacklevel=3)
        report = self.progress or current_reporter()
        if resumed:
            report.status(resuming_message(resumed, len(self.episodes), self.out_dir))
        self.task = report.task(self.out_dir.name, len(self.episodes), resumed, rate_unit="decisions")
        try:
            new = self.run_episodes(self.episodes, skip=done)
        finally:
            self.task.close()
            self.task = None
        return RunSummary(self.finalize(), new, resumed)
