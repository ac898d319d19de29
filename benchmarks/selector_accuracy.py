"""Selectors on the same candidates, teacher forced: how often each picks the expert's
action along the reference paths, where the K candidates disagree.

Episode runs compare selectors through trajectories that part at the first differing
choice, so SR over a few hundred episodes has intervals of +-4 points. Here every
selector sees the same steps (the expert's history) and the same K sampled candidates,
so the comparison is paired step by step and isolates what verification adds over
the first candidate and over the vote. Greedy (temperature 0) is decoded apart.

    python benchmarks/selector_accuracy.py --split val_seen --adapter r2r --episodes 60
    python benchmarks/selector_accuracy.py --data runs/world --split val_seen --adapter world --episodes 60 \\
        --selectors mev,dual --salience window,predicted

Prints JSON: the steps, how many were verified (the candidates disagreed), how often
the expert's action was among the candidates there (the ceiling of any selector), and
per selector its expert-action share over all steps and over the verified ones, with
the paired difference (all steps, points) to greedy and to vote and a 95% bootstrap
interval over episodes. Where nothing was verified every selector executes the one
candidate; greedy is its own decode everywhere. ``--greedy-candidate`` makes the first
candidate the temperature-0 decode (K - 1 sampled), as ``dvvln eval --greedy-candidate``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time
from collections import defaultdict

import numpy as np

from dvvln.agent.selectors import make_selector, most_voted
from dvvln.agent.verification import SALIENCE_RULES
from dvvln.env.data_root import resolve_data_root
from dvvln.eval.backends import make_backend
from dvvln.eval.setup import EvalSettings, load_eval_data, make_navigator
from dvvln.train.replay import TrajectoryError, replay_episode


def paired_interval(rows: list[tuple[str, int]], samples: int = 1000, seed: int = 0) -> tuple[float, list[float]]:
    """Mean of per-step differences (points) with a bootstrap interval resampling episodes."""
    by_episode: dict[str, list[int]] = defaultdict(list)
    for episode, value in rows:
        by_episode[episode].append(value)
    groups = list(by_episode.values())
    if not groups:
        return 0.0, [0.0, 0.0]
    sums = np.array([sum(g) for g in groups], dtype=float)
    counts = np.array([len(g) for g in groups], dtype=float)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(groups), size=(samples, len(groups)))
    means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return round(100 * sums.sum() / counts.sum(), 2), [round(100 * low, 2), round(100 * high, 2)]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=None)
    parser.add_argument("--dataset", default="r2r")
    parser.add_argument("--split", default="val_seen")
    parser.add_argument("--adapter", default="r2r")
    parser.add_argument("--model", default=None)
    parser.add_argument("--episodes", type=int, default=60, help="first N episodes of the split")
    parser.add_argument("--selectors", default="tfv,mev,dual", help="verified selectors to compare")
    parser.add_argument("--salience", default="window", help=f"MEV salience rules, some of {','.join(SALIENCE_RULES)}")
    parser.add_argument("--K", type=int, default=4)
    parser.add_argument("--P", type=int, default=4)
    parser.add_argument("--R", type=int, default=1)
    parser.add_argument("--temperature", type=float, default=None, help="candidate temperature (default: the eval default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--chunk", type=int, default=64, help="decisions per backend call")
    parser.add_argument("--greedy-candidate", action="store_true", help="the first candidate is the temperature-0 decode")
    args = parser.parse_args()

    settings = EvalSettings(dataset=args.dataset, split=args.split, limit=args.episodes, selector="vote",
                            K=args.K, P=args.P, R=args.R, seed=args.seed, greedy_candidate=args.greedy_candidate)
    if args.temperature is not None:
        settings.temperature = args.temperature
    data = load_eval_data(resolve_data_root(args.data), settings)
    backend = make_backend("hf", model=args.model, adapter=args.adapter, threads=args.threads)
    sampler = make_navigator(backend, settings)
    greedy = make_navigator(backend, dataclasses.replace(settings, selector="greedy", greedy_candidate=False))

    contexts, experts = [], []
    for episode in data.episodes:
        try:
            replay = replay_episode(episode, data.graphs, data.observer)
        except TrajectoryError:
            continue
        for t, (observation, letter, history, _) in enumerate(replay):
            contexts.append(sampler.context(episode.episode_id, t, episode.instruction, observation, history))
            experts.append(letter)

    begin = time.perf_counter()
    greedy_letters, decisions = [], []
    for start in range(0, len(contexts), args.chunk):
        chunk = contexts[start:start + args.chunk]
        greedy_letters += [d.letter for d in greedy.decide(copy.deepcopy(chunk))]
        decisions += sampler.decide(chunk)
    verified = [i for i, d in enumerate(decisions) if d.verified]
    report: dict = {
        "adapter": args.adapter, "split": args.split, "episodes": len(data.episodes), "steps": len(contexts),
        "temperature": settings.temperature, "K": args.K, "P": args.P, "R": args.R,
        "greedy_candidate": args.greedy_candidate, "numerics": getattr(backend, "numerics", None),
        "verified_steps": len(verified),
        "expert_among_candidates": round(100 * np.mean([experts[i] in {c.letter for c in decisions[i].candidates}
                                                        for i in verified]), 2) if verified else None,
    }
    # every selector executes the one candidate (or the fallback) where nothing was verified
    executed = [d.letter for d in decisions]
    picks: dict[str, list[str]] = {"greedy": greedy_letters}

    def with_choices(chosen: dict[int, str]) -> list[str]:
        return [chosen.get(i, letter) for i, letter in enumerate(executed)]

    picks["first"] = with_choices({i: decisions[i].candidates[0].letter for i in verified})
    picks["vote"] = with_choices({i: decisions[i].candidates[most_voted([c.votes for c in decisions[i].candidates])].letter
                                  for i in verified})
    for name in [s for s in args.selectors.split(",") if s]:
        for salience in [s for s in args.salience.split(",") if s] if name != "tfv" else ["window"]:
            selector = make_selector(name, K=args.K, P=args.P, R=args.R, temperature=settings.temperature,
                                     verify_temperature=settings.verify_temperature, salience=salience)
            chosen: dict[int, str] = {}
            for start in range(0, len(verified), args.chunk):
                items, indices = [], verified[start:start + args.chunk]
                for i in indices:
                    context = copy.deepcopy(contexts[i])
                    context.masked_cache.clear()
                    context.predictions = []
                    items.append((context, copy.deepcopy(decisions[i].candidates)))
                for i, (context, candidates), pick in zip(indices, items, selector.choose(backend, items, args.seed)):
                    chosen[i] = candidates[pick].letter
            picks[name if name == "tfv" else f"{name}/{salience}"] = with_choices(chosen)
    episodes_of = [c.episode_id for c in contexts]
    hits = {name: [int(letter == expert) for letter, expert in zip(letters, experts)] for name, letters in picks.items()}
    rows = {}
    for name, own in hits.items():
        row = {"all_steps": round(100 * float(np.mean(own)), 2),
               "verified_steps": round(100 * float(np.mean([own[i] for i in verified])), 2) if verified else None}
        for base in ("greedy", "vote"):
            if name != base:
                row[f"minus_{base}"] = paired_interval(list(zip(episodes_of, [h - b for h, b in zip(own, hits[base])])))
        rows[name] = row
    report["expert_share"] = rows
    report["seconds"] = round(time.perf_counter() - begin, 1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
