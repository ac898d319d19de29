"""Batched graph navigation over many episodes at once.

The agent faces where it moved (heading = direction of the last move, elevation
levelled to 0). An episode ends when the agent chooses stop or when it has made
``max_steps - 1`` moves: the last of its ``max_steps`` decisions is a forced stop
(15 for R2R/REVERIE, 20 for RxR).

With ``avoid_revisits`` an observation leaves out the options that lead back to a
viewpoint the episode has already stood on (unless only stop would remain). R2R's
reference paths are shortest paths and never revisit, so a return is always a detour;
the rule is off by default because the paper's agent sees every neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence

from dvvln.env.datasets import Episode
from dvvln.env.graph import GraphStore, NavGraph
from dvvln.env.observations import Observation, ObservationBuilder, Option


@dataclass
class EpisodeState:
    episode: Episode
    viewpoint: str
    heading: float
    elevation: float = 0.0
    trajectory: list[list] = field(default_factory=list)
    history: list[str] = field(default_factory=list)
    moves: int = 0
    done: bool = False
    ended_by: Optional[str] = None  # "agent" or "step_limit"


class NavEnv:
    def __init__(self, episodes: Sequence[Episode], graphs: GraphStore, observer: ObservationBuilder,
                 avoid_revisits: bool = False):
        self.episodes = list(episodes)
        self.graphs = graphs
        self.observer = observer
        self.avoid_revisits = avoid_revisits
        self.states: list[EpisodeState] = []
        self._observations: dict[int, Observation] = {}
        self.reset()

    def reset(self) -> None:
        self.states = []
        for episode in self.episodes:
            graph = self.graphs.get(episode.scan)
            if episode.start_viewpoint not in graph:
                raise KeyError(
                    f"episode {episode.episode_id}: start viewpoint {episode.start_viewpoint} is not in scan {episode.scan}"
                )
            state = EpisodeState(episode, episode.start_viewpoint, episode.start_heading % (2 * 3.141592653589793))
            state.trajectory.append([state.viewpoint, state.heading, 0.0])
            self.states.append(state)
        self._observations = {}

    def graph(self, index: int) -> NavGraph:
        return self.graphs.get(self.states[index].episode.scan)

    @property
    def active(self) -> list[int]:
        return [i for i, s in enumerate(self.states) if not s.done]

    @property
    def all_done(self) -> bool:
        return all(s.done for s in self.states)

    def observe(self, index: int) -> Observation:
        cached = self._observations.get(index)
        if cached is None:
            state = self.states[index]
            visited = {point[0] for point in state.trajectory} if self.avoid_revisits else ()
            cached = self.observer.observe(self.graph(index), state.viewpoint, state.heading, exclude=visited)
            self._observations[index] = cached
        return cached

    def step(self, actions: Mapping[int, Optional[str] | Option]) -> None:
        """Apply one decision per episode: an option letter, an Option, a viewpoint id, or None/'stop'."""
        for index, action in actions.items():
            state = self.states[index]
            if state.done:
                raise RuntimeError(f"episode {state.episode.episode_id} is already finished")
            target = self._resolve(index, action)
            if target is None:
                state.done = True
                state.ended_by = "agent"
            else:
                graph = self.graph(index)
                if not graph.has_edge(state.viewpoint, target.viewpoint):
                    raise ValueError(
                        f"episode {state.episode.episode_id}: {state.viewpoint} -> {target.viewpoint} is not an edge"
                    )
                state.heading = target.heading
                state.elevation = 0.0
                state.viewpoint = target.viewpoint
                state.moves += 1
                state.history.append(target.action_text)
                state.trajectory.append([state.viewpoint, state.heading, 0.0])
                if state.moves >= state.episode.max_steps - 1:
                    state.done = True
                    state.ended_by = "step_limit"
            self._observations.pop(index, None)

    def _resolve(self, index: int, action) -> Optional[Option]:
        if action is None:
            return None
        observation = self.observe(index)
        if isinstance(action, Option):
            option = action
        else:
            text = str(action).strip()
            if text.lower() == "stop":
                return None
            option = observation.option(text) or observation.option_for_viewpoint(text)
            if option is None:
                raise ValueError(
                    f"episode {self.states[index].episode.episode_id}: action {text!r} is not one of {observation.letters}"
                )
        return None if option.is_stop else option

    def trajectories(self) -> dict[str, list[list]]:
        return {s.episode.episode_id: [list(p) for p in s.trajectory] for s in self.states}
