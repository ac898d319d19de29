"""The agent against the instruction-free forward rule at the very states its own
trajectories reached: `on_reference_path.forward_rule` of `metrics.json`, recomputed
for a results file whose traces predate the `forward` field (or `targets`), from the
graphs and each step's recorded heading.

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
from typing import Optional

from dvvln.agent.navigator import forward_fallback
from dvvln.env import data_root as layout
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder
from dvvln.eval.runner import decisions_on_reference_path, read_results


class NoCaptions:
    """Option letters and turns depend on the graph alone; captions are not needed."""

    def caption(self, scan: str, viewpoint: str, heading: float, elevation: float) -> Optional[str]:
        return None


def fill_forward(record: dict, graphs: GraphStore, observer: ObservationBuilder) -> dict:
    graph = graphs.get(record["scan"])
    for index, step in enumerate(record["steps"]):
        if "forward" in step and "targets" in step:
            continue
        viewpoint, heading, _ = record["trajectory"][index]
        if viewpoint != step["viewpoint"]:
            raise ValueError(f"episode {record['episode_id']}, step {index}: the trajectory is at {viewpoint}, "
                             f"the trace at {step['viewpoint']}")
        recorded = step.get("targets")
        # the options the step was offered: all of the graph's, less any a run left out
        exclude = set(graph.neighbors(viewpoint)) - set(recorded.values()) if recorded is not None else ()
        observation = observer.observe(graph, viewpoint, heading, exclude=exclude)
        targets = {o.letter: o.viewpoint for o in observation.options}
        if recorded is not None and targets != recorded:
            raise ValueError(f"episode {record['episode_id']}, step {index}: the recorded options {recorded} "
                             f"are not the graph's {targets}")
        step["targets"] = targets
        step["forward"] = forward_fallback(observation)
    return record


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

    def steps(part: slice) -> dict:
        return {i: {**record, "steps": record["steps"][part]} for i, record in filled.items()}

    print(json.dumps({"all": decisions_on_reference_path(episodes, filled),
                      "first_move": decisions_on_reference_path(episodes, steps(slice(0, 1))),
                      "after_first_move": decisions_on_reference_path(episodes, steps(slice(1, None)))}, indent=1))


if __name__ == "__main__":
    main()
