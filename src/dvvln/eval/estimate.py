"""``dvvln eval --dry-run``: the requests and tokens a run would take, estimated from a
few episodes and scaled by the split's episode count.

The estimate comes from the finished episodes already in the run folder when it has
some (nothing is sent), else from the first few episodes run into a temporary folder
(their requests are sent, and kept in the request cache when one is on, so the real
run does not pay for them again). Either way it is a mean over those episodes only:
episodes differ in length, so a few of them give a rough figure.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Mapping

from dvvln.eval.budget import Budget, Spent
from dvvln.eval.results_file import RESULTS, read_results
from dvvln.eval.setup import EvalData, EvalSettings
from dvvln.llm.base import LLMBackend

#: episodes run for an estimate when the run folder has none finished
SAMPLE_EPISODES = 2
#: what the estimate reports per episode (keys of a record's cost, and its decisions)
ESTIMATED = ("requests", "cache_hits", "prompt_tokens", "generated_tokens", "backend_calls", "wall_seconds")


def estimate_run(backend: LLMBackend, data: EvalData, settings: EvalSettings, out: Path,
                 sample: int = SAMPLE_EPISODES) -> dict:
    """The estimate (a JSON-ready dict); writes nothing into ``out``."""
    from dvvln.eval.experiments import run_one

    wanted = {e.episode_id for e in data.episodes}
    finished = [r for key, r in read_results(Path(out) / RESULTS).items() if key in wanted and "cost" in r]
    if finished:
        records, source = finished, f"the {len(finished)} finished episodes in {out}"
    else:
        subset = dataclasses.replace(data, episodes=data.episodes[:sample])
        unlimited = dataclasses.replace(settings, max_tokens_total=None, max_cost=None)
        with tempfile.TemporaryDirectory(prefix="dvvln-dry-run-") as folder:
            run_one(backend, subset, unlimited, Path(folder))
            records = list(read_results(Path(folder) / RESULTS).values())
        source = f"the first {len(records)} episodes, run in a temporary folder"
    return summarize(records, len(data.episodes), len(data.episodes) - len(finished), source,
                     Budget.of(settings.as_dict()), Spent.of(finished))


def summarize(records: list[Mapping], episodes: int, to_run: int, source: str, budget: Budget,
              spent: Spent) -> dict:
    """Means per episode over ``records``, scaled to the ``to_run`` episodes left; with a
    limit, how many of those fit after what the run folder's episodes ``spent``."""
    count = max(len(records), 1)
    per = {key: sum(float(r["cost"].get(key, 0.0)) for r in records) / count for key in ESTIMATED}
    per["decisions"] = sum(int(r.get("decisions", 0)) for r in records) / count
    estimate = {
        "estimate_from_episodes": len(records), "source": source, "episodes": episodes, "to_run": to_run,
        "per_episode": {k: round(v, 2) for k, v in per.items()},
        "to_run_total": {k: round(v * to_run) for k, v in per.items() if k != "wall_seconds"},
    }
    if budget.priced:
        usd = budget.usd(per["prompt_tokens"], per["generated_tokens"])
        estimate["usd_per_episode"] = round(usd, 6)
        estimate["usd_to_run"] = round(usd * to_run, 4)
    if budget.limited and records:
        estimate["budget_fits_episodes"] = budget.fit(spent, to_run, sample=Spent.of(records))
    return estimate


def estimate_text(estimate: dict) -> str:
    """Two plain lines saying what the estimate is and where it comes from."""
    per, total = estimate["per_episode"], estimate["to_run_total"]
    usd = f", ${estimate['usd_per_episode']:.4f}" if "usd_per_episode" in estimate else ""
    lines = [
        f"dry run: an estimate from {estimate['source']}: per episode {per['requests']:.1f} requests "
        f"({per['cache_hits']:.1f} more answered by the cache, free), {per['prompt_tokens']:.0f} prompt + "
        f"{per['generated_tokens']:.0f} completion tokens{usd}, {per['decisions']:.1f} decisions",
        f"for the {estimate['to_run']} of {estimate['episodes']} episodes still to run: about {total['requests']} "
        f"requests, {total['prompt_tokens']} prompt + {total['generated_tokens']} completion tokens"
        + (f", ${estimate['usd_to_run']:.4f}" if "usd_to_run" in estimate else "")
        + (f"; the budget fits about {estimate['budget_fits_episodes']} of them"
           if estimate.get("budget_fits_episodes") is not None else ""),
    ]
    return "\n".join(lines)
