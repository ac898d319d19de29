"""The agent against the instruction-free forward rule on results files whose traces
predate the ``forward`` field (or ``targets``): the steps are completed from the graphs
and each step's recorded heading, so ``decisions_on_reference_path`` (its
``forward_rule`` part) can be recomputed (``benchmarks/forward_rule_traces.py``).

Steps that record ``forward`` and ``targets`` are taken as they are. Steps that record
``targets`` keep the options they were offered, so a ``--avoid-revisits`` run is rebuilt
right; steps older than both come from runs made before that flag existed, and their
options are rebuilt from the graph. The rule is the one the navigator records
(``dvvln.env.observations.forward_letter``).
"""

from __future__ import annotations

from typing import Mapping, Sequence

from dvvln.env.datasets import Episode
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder, forward_letter
from dvvln.eval.runner import decisions_on_reference_path


def fill_forward(record: dict, graphs: GraphStore, observer: ObservationBuilder) -> dict:
    """Complete each step of a results record with ``targets`` and ``forward`` (in
    place; returns the record). ``observer`` needs no captions
    (``dvvln.env.captions.NoCaptions``)."""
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
        step["forward"] = forward_letter(observation)
    return record


def forward_rule_summary(episodes: Sequence[Episode], filled: Mapping[str, dict]) -> dict:
    """``decisions_on_reference_path`` of completed records over all decisions, over each
    episode's first decision, and over the rest."""

    def steps(part: slice) -> dict:
        return {i: {**record, "steps": record["steps"][part]} for i, record in filled.items()}

    return {"all": decisions_on_reference_path(episodes, filled),
            "first_move": decisions_on_reference_path(episodes, steps(slice(0, 1))),
            "after_first_move": decisions_on_reference_path(episodes, steps(slice(1, None)))}
