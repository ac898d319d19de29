"""The teacher action at any state, on or off the reference path.

One implementation, used by the controlled verifiers (agent.oracle), by the runner's
per-step traces (the ``teacher`` letters and the candidate ceiling) and by off-path
training labels. It is computed from the connectivity graph alone, never from a model:

- **stop** (``A``) when stopping here would succeed: R2R and RxR, the agent stands
  within 3 m (graph distance) of the goal, the reference path's last viewpoint;
  REVERIE, it stands at a viewpoint from which the target object is annotated as
  visible, with a box (the benchmark's own success rule; see below);
- otherwise **every move that starts a shortest path to the goal**: the options whose
  edge length plus remaining distance equals the shortest distance from here (within
  1 mm). REVERIE's goal is the nearest viewpoint that sees the object.

When the observation leaves some neighbours out (``--avoid-revisits``) and none of the
remaining moves starts a shortest path, the teacher takes the moves that minimise edge
length plus remaining distance: the best the agent can still do from here.

REVERIE: a viewpoint within 3 m of such a one does not count as success (the benchmark
scores the boxes of the stop viewpoint's objects), so the teacher stops only where
stopping succeeds.
"""

from __future__ import annotations

from typing import Optional

from dvvln.env.datasets import Episode
from dvvln.env.graph import NavGraph
from dvvln.env.metrics import SUCCESS_DISTANCE
from dvvln.env.objects import BBoxIndex
from dvvln.env.observations import Observation

TOLERANCE = 1e-3
"""Metres: moves within this of the best count as starting a shortest path."""


class Teacher:
    """Teacher letters for observations of one data set (R2R/RxR by goal distance,
    REVERIE by the object boxes). Success viewpoints of REVERIE objects are cached."""

    def __init__(self, bbox: Optional[BBoxIndex] = None, threshold: float = SUCCESS_DISTANCE):
        self.bbox = bbox
        self.threshold = threshold
        self._object_goals: dict[tuple[str, str], tuple[str, ...]] = {}

    def goals(self, graph: NavGraph, episode: Episode) -> tuple[str, ...]:
        """The viewpoints where stopping succeeds by the object rule, or the goal viewpoint."""
        if episode.target_object_id is None or self.bbox is None:
            return (episode.goal_viewpoint,)
        key = (episode.scan, str(episode.target_object_id))
        if key not in self._object_goals:
            found = tuple(v for v in graph.viewpoints if self.bbox.holds(episode.scan, v, episode.target_object_id))
            # an object annotated nowhere in the scan: fall back to the reference path's end
            self._object_goals[key] = found or (episode.goal_viewpoint,)
        return self._object_goals[key]

    def stop_succeeds(self, graph: NavGraph, episode: Episode, viewpoint: str) -> bool:
        if episode.target_object_id is not None and self.bbox is not None:
            return viewpoint in self.goals(graph, episode)
        return graph.distance(viewpoint, episode.goal_viewpoint) < self.threshold

    def distance_to_goal(self, graph: NavGraph, episode: Episode, viewpoint: str) -> float:
        return min(graph.distance(viewpoint, goal) for goal in self.goals(graph, episode))

    def letters(self, graph: NavGraph, episode: Episode, observation: Observation) -> frozenset[str]:
        """The teacher's option letters at this observation (never empty)."""
        here = observation.viewpoint
        stop = next((o.letter for o in observation.options if o.is_stop), "A")
        if self.stop_succeeds(graph, episode, here):
            return frozenset({stop})
        moves = [o for o in observation.options if not o.is_stop]
        if not moves:
            return frozenset({stop})
        totals = {o.letter: graph.edge_length(here, o.viewpoint) + self.distance_to_goal(graph, episode, o.viewpoint)
                  for o in moves}
        best = min(totals.values())
        return frozenset(letter for letter, total in totals.items() if total <= best + TOLERANCE)
