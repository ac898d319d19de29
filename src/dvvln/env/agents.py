"""Reference agents: sanity anchors and instruction-free baselines.

They act through the same observations as the LLM agent, so they also exercise the
observation and environment code.
"""

from __future__ import annotations

import hashlib
from typing import Protocol, Sequence

import numpy as np

from dvvln.env.nav_env import NavEnv
from dvvln.env.observations import Observation


class NavAgent(Protocol):
    name: str

    def act(self, env: NavEnv, indices: Sequence[int], observations: Sequence[Observation]) -> list[str]:
        """One option letter per active episode."""
        ...


def episode_seed(seed: int, episode_id: str) -> int:
    """A per-episode seed, so results do not depend on batch composition or order."""
    digest = hashlib.sha256(f"{seed}:{episode_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


class ShortestPathAgent:
    """Follows the graph-shortest path to the goal viewpoint: SR = SPL = 100 by construction."""

    name = "oracle"

    def act(self, env, indices, observations):
        letters = []
        for index, observation in zip(indices, observations):
            state = env.states[index]
            goal = state.episode.goal_viewpoint
            if state.viewpoint == goal:
                letters.append("A")
                continue
            path = env.graph(index).shortest_path(state.viewpoint, goal)
            option = observation.option_for_viewpoint(path[1])
            letters.append(option.letter if option else "A")
        return letters


class RandomWalkAgent:
    """Uniform over all options including stop, seeded per episode."""

    name = "random"

    def __init__(self, seed: int = 0, min_moves: int = 1):
        self.seed = seed
        self.min_moves = min_moves
        self._rngs: dict[str, np.random.Generator] = {}

    def act(self, env, indices, observations):
        letters = []
        for index, observation in zip(indices, observations):
            state = env.states[index]
            rng = self._rngs.setdefault(
                state.episode.episode_id, np.random.default_rng(episode_seed(self.seed, state.episode.episode_id))
            )
            choices = observation.options if state.moves >= self.min_moves else observation.options[1:]
            if not choices:
                choices = observation.options
            letters.append(choices[int(rng.integers(len(choices)))].letter)
        return letters


class ForwardHeuristicAgent:
    """Instruction-free: take the move closest to straight ahead, prefer unvisited
    viewpoints, and stop after ``moves`` moves."""

    name = "heuristic"

    def __init__(self, moves: int = 4):
        self.moves = moves

    def act(self, env, indices, observations):
        letters = []
        for index, observation in zip(indices, observations):
            state = env.states[index]
            moves = [o for o in observation.options if not o.is_stop]
            if state.moves >= self.moves or not moves:
                letters.append("A")
                continue
            visited = {p[0] for p in state.trajectory}
            moves.sort(key=lambda o: (o.viewpoint in visited, abs(o.relative_heading), o.letter))
            letters.append(moves[0].letter)
        return letters


def make_agent(name: str, seed: int = 0, moves: int = 4) -> NavAgent:
    if name == "oracle":
        return ShortestPathAgent()
    if name == "random":
        return RandomWalkAgent(seed=seed)
    if name == "heuristic":
        return ForwardHeuristicAgent(moves=moves)
    raise ValueError(f"unknown reference agent {name!r}: use oracle, random or heuristic")


def run_agent(env: NavEnv, agent: NavAgent) -> dict[str, list[list]]:
    """Drive every episode to the end in lock step; returns leaderboard trajectories."""
    while not env.all_done:
        indices = env.active
        observations = [env.observe(i) for i in indices]
        letters = agent.act(env, indices, observations)
        env.step(dict(zip(indices, letters)))
    return env.trajectories()
