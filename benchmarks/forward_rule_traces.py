"""The agent against the instruction-free forward rule at the very states its own
trajectories reached: `on_reference_path.forward_rule` of `metrics.json`, recomputed
for a results file whose traces predate the `forward` field (or `targets`), from the
graphs and each step's recorded heading (`dvvln.eval.forward_traces`).

    python benchmarks/forward_rule_traces.py --results runs/r2r-v5-greedy400/results.jsonl

Prints the `on_reference_path` summary as JSON: over all decisions, over each episode's
first decision, and over the rest. Steps that record `forward` are taken as they are.
Steps that record `targets` keep the options they were offered, so a `--avoid-revisits`
run is rebuilt right; steps older than both come from runs made before that flag
existed, and their options are rebuilt from the graph.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from dvvln.env import data_root as layout
from dvvln.env.captions import NoCaptions
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder
from dvvln.eval.forward_traces import fill_forward, forward_rule_summary
from dvvln.eval.results_file import read_results


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--results", required=True, type=Path, help="results.jsonl of a dvvln eval run")
    parser.add_argument("--data", type=Path, default=Path(os.environ.get("DVVLN_DATA", "../shared/data")))
    parser.add_argument("--dataset", default="r2r")
    parser.add_argument("--split", default="val_seen")
    args = parser.parse_args()
    done = read_results(args.results)
    episodes = [e for e in load_episodes(args.data, args.dataset, args.split) if e.episode_id in done]
    graphs = GraphStore(layout.connectivity_dir(args.data))
    observer = ObservationBuilder(NoCaptions())
    filled = {e.episode_id: fill_forward(done[e.episode_id], graphs, observer) for e in episodes}
    print(json.dumps(forward_rule_summary(episodes, filled), indent=1))


if __name__ == "__main__":
    main()
