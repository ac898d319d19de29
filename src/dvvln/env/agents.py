"""The agent seam, the one episode loop, and the reference agents.

:class:`NavAgent` is the seam every agent implements, the reference agents here and
the LLM navigator (``dvvln.agent.navigator.Navigator``) alike: ``reset(episodes)``
before a lock-step run over those episodes, then ``act(env, indices, observations)``
once per step with the active episodes (habitat-lab's two-method ``Agent``).
:func:`run_agent` is the one episode loop that drives any of them: ``dvvln baseline``
runs a reference agent with it, the evaluation runner (``dvvln.eval.runner``) the
navigator.

The reference agents act through the same observations as the LLM agent, so they also
exercise the observation and environment code.
"""

from __future__ import annotations

from typing import Callable, Optional, Protocol, Sequence

import numpy as np

from dvvln.env.cues import instruction_cues, next_cue, turn_word
from dvvln.env.datasets import Episode
from dvvln.env.nav_env import EpisodeState, NavEnv
from dvvln.env.observations import Observation, forward_letter
from dvvln.env.seeds import digest_seed


class NavAgent(Protocol):
    """What :func:`run_agent` drives: two methods."""

    name: str

    def reset(self, episodes: Sequence[Episode]) -> None:
        """Forget per-episode state: a lock-step run over ``episodes`` (the env's, in its
        order; the env's indices refer to them) begins."""
        ...

    def act(self, env: NavEnv, indices: Sequence[int], observations: Sequence[Observation]) -> list[str]:
        """One option letter per active episode: ``indices`` into ``env.states``, with
        the observation at each (``env.observe(i)``)."""
        ...


def episode_seed(seed: int, episode_id: str) -> int:
    """A per-episode seed, so results do not depend on batch composition or order."""
    return digest_seed(f"{seed}:{episode_id}")


class ShortestPathAgent:
    """Follows the graph-shortest path to the goal viewpoint: SR = SPL = 100 by construction."""

    name = "oracle"

    def reset(self, episodes):
        pass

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

    def _rng(self, episode_id: str) -> np.random.Generator:
        return np.random.default_rng(episode_seed(self.seed, episode_id))

    def reset(self, episodes):
        """Every episode's walk starts from its own seed again."""
        self._rngs = {e.episode_id: self._rng(e.episode_id) for e in episodes}

    def act(self, env, indices, observations):
        letters = []
        for index, observation in zip(indices, observations):
            state = env.states[index]
            episode_id = state.episode.episode_id
            rng = self._rngs.get(episode_id)
            if rng is None:  # driven without reset
                rng = self._rngs[episode_id] = self._rng(episode_id)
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

    def reset(self, episodes):
        pass

    def act(self, env, indices, observations):
        """Stop after ``moves`` moves, else :meth:`choose` a move."""
        letters = []
        for index, observation in zip(indices, observations):
            state = env.states[index]
            if state.moves >= self.moves:
                letters.append("A")
                continue
            letters.append(self.choose(index, observation, {p[0] for p in state.trajectory}))
        return letters

    def choose(self, index: int, observation: Observation, visited: set[str]) -> str:
        """The forward rule (env.observations.forward_letter), visited viewpoints last."""
        return forward_letter(observation, avoid=visited)


CUE_RULE = (
    "while the instruction has turn words left (dvvln.env.cues.instruction_cues): when the forward "
    "rule's move has the next word's direction, take it and use the word; else, when an unvisited "
    "move has that direction, take the one closest to straight ahead and use the word; else take "
    "the forward rule's move and keep the word for the next step. With no words left, the forward "
    "rule. Stop after the given number of moves"
)
"""The cue agent's rule, in words: what :class:`InstructionCueAgent` does."""


class InstructionCueAgent(ForwardHeuristicAgent):
    """Reads only the instruction's direction words (:data:`CUE_RULE`): the forward
    heuristic, except that it turns where the instruction's next turn word can be
    followed. No captions, no model: a floor for what reading the instruction gives."""

    name = "cue"

    def __init__(self, moves: int = 5):  # chosen on train-holdout (docs/training.md, section 10)
        super().__init__(moves)
        self.cues: list[list[str]] = []
        self.taken: list[list[str]] = []

    def reset(self, episodes):
        self.cues = [instruction_cues(e.instruction) for e in episodes]
        self.taken = [[] for _ in episodes]

    def choose(self, index: int, observation: Observation, visited: set[str]) -> str:
        letter = forward_letter(observation, avoid=visited)
        cue = next_cue(self.cues[index], self.taken[index])
        if cue is not None and turn_word(observation.option(letter).direction) != cue:
            turns = [o for o in observation.options
                     if not o.is_stop and o.viewpoint not in visited and turn_word(o.direction) == cue]
            if turns:
                letter = min(turns, key=lambda o: (abs(o.relative_heading), len(o.letter), o.letter)).letter
        self.taken[index].append(observation.option(letter).direction)
        return letter


REFERENCE_AGENTS = ("oracle", "random", "heuristic", "cue")


def make_agent(name: str, seed: int = 0, moves: Optional[int] = None) -> NavAgent:
    """A reference agent by name (:data:`REFERENCE_AGENTS`); ``moves`` (None: the agent's
    default, 4 for ``heuristic`` and 5 for ``cue``) applies to those two."""
    if name == "oracle":
        return ShortestPathAgent()
    if name == "random":
        return RandomWalkAgent(seed=seed)
    if name == "heuristic":
        return ForwardHeuristicAgent() if moves is None else ForwardHeuristicAgent(moves=moves)
    if name == "cue":
        return InstructionCueAgent() if moves is None else InstructionCueAgent(moves=moves)
    raise ValueError(f"unknown reference agent {name!r}: choose from {', '.join(REFERENCE_AGENTS)}")


def run_agent(env: NavEnv, agent: NavAgent,
              on_finished: Optional[Callable[[int, EpisodeState], None]] = None) -> dict[str, list[list]]:
    """The episode loop: reset the agent on the env's episodes, then drive every episode
    to the end in lock step (each step, all active episodes act at once); returns
    leaderboard trajectories.

    ``on_finished(index, state)`` is called once per episode as soon as it has ended,
    before the next step is taken (in index order within a step), so a caller can
    write each finished episode at once.
    """
    agent.reset(env.episodes)
    reported: set[int] = set()
    while True:
        if on_finished is not None:
            for index, state in enumerate(env.states):
                if state.done and index not in reported:
                    reported.add(index)
                    on_finished(index, state)
        indices = env.active
        if not indices:
            break
        observations = [env.observe(i) for i in indices]
        letters = agent.act(env, indices, observations)
        env.step(dict(zip(indices, letters)))
    return env.trajectories()
