"""Replaying an episode's reference path (teacher forcing): the observation, the
expert's letter, the history and the next view at every step. Label building, the
off-path states and the step-level benchmarks all start from it.
"""

from __future__ import annotations

from dvvln.env.datasets import Episode
from dvvln.env.graph import GraphStore
from dvvln.env.observations import Observation, ObservationBuilder
from dvvln.train.matching import ViewRef


class TrajectoryError(ValueError):
    """A reference path that cannot be replayed on the graph; ``reason`` is a short key."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


def replay_episode(episode: Episode, graphs: GraphStore, builder: ObservationBuilder) -> list[tuple[Observation, str, list[str], ViewRef]]:
    """Observation, ground-truth letter, history and next view at every reference step."""
    graph = graphs.get(episode.scan)
    path = list(episode.reference_path)
    if not path:
        raise TrajectoryError(f"episode {episode.episode_id}: empty reference path", "empty_path")
    if path[0] != episode.start_viewpoint:
        raise TrajectoryError(
            f"episode {episode.episode_id}: reference path does not start at the start viewpoint", "bad_start"
        )
    heading = float(episode.start_heading)
    history: list[str] = []
    steps = []
    for t, viewpoint in enumerate(path):
        if viewpoint not in graph:
            raise TrajectoryError(
                f"episode {episode.episode_id}: viewpoint {viewpoint} (step {t}) not in scan {episode.scan}",
                "unknown_viewpoint",
            )
        observation = builder.observe(graph, viewpoint, heading)
        if t + 1 < len(path):
            option = observation.option_for_viewpoint(path[t + 1])
            if option is None:
                raise TrajectoryError(
                    f"episode {episode.episode_id}: step {t} -> {path[t + 1]} is not a navigable neighbour of {viewpoint}",
                    "not_neighbour",
                )
            view = ViewRef(episode.scan, viewpoint, option.heading, option.elevation,
                           None if option.caption_missing else option.caption)
            steps.append((observation, option.letter, list(history), view))
            history.append(option.action_text)
            heading = option.heading
        else:
            caption = builder.captions.caption(episode.scan, viewpoint, heading, 0.0)
            view = ViewRef(episode.scan, viewpoint, heading, 0.0, caption)
            steps.append((observation, "A", list(history), view))
    return steps
