"""Off-path training states (DAgger-style): how to recover once off the reference path.

Expert trajectories only show states on the reference path; an agent that makes one
wrong move never saw what to do next. ``dvvln labels --off-path N`` adds, per episode,
N seeded deviations: at a random step of the reference path (one with a move), take a
random move that is not the teacher's, then follow the teacher for ``--off-path-follow``
states, labelling each with the teacher action (env.teacher, the same implementation
the controlled verifiers use): stop within 3 m of the goal, otherwise a move that starts
a shortest path to it.

Among several teacher moves the label takes the smallest turn (then the earlier letter):
one deterministic answer per state. The chain of thought of such a step names the
instruction landmark that best matches the teacher move's view (the label builder's
matcher, as on the path), so the Prediction says where the recovery leads.

Records of these states carry ``off_path: true`` and ``deviation`` (its index); their
``step`` is the number of moves made so far, as at evaluation.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from dvvln.env.datasets import Episode
from dvvln.env.graph import GraphStore
from dvvln.env.observations import Observation, ObservationBuilder, forward_letter
from dvvln.env.teacher import Teacher
from dvvln.train.matching import ViewRef


@dataclass
class OffPathState:
    observation: Observation
    letter: str
    history: list[str]
    next_view: ViewRef
    step: int
    deviation: int


def teacher_letter(teacher: Teacher, graphs: GraphStore, episode: Episode, observation: Observation) -> str:
    """One teacher letter: stop, or the forward rule's pick among the teacher moves (the
    smallest turn, then the earlier letter: env.observations.forward_letter)."""
    letters = teacher.letters(graphs.get(episode.scan), episode, observation)
    stop = [o.letter for o in observation.options if o.is_stop and o.letter in letters]
    if stop:
        return stop[0]
    return forward_letter(observation, avoid={o.viewpoint for o in observation.options if o.letter not in letters})


def _view(episode: Episode, observation: Observation, letter: str, builder: ObservationBuilder) -> ViewRef:
    option = observation.option(letter)
    if option.is_stop:
        caption = builder.captions.caption(episode.scan, observation.viewpoint, observation.heading, 0.0)
        return ViewRef(episode.scan, observation.viewpoint, observation.heading, 0.0, caption)
    return ViewRef(episode.scan, observation.viewpoint, option.heading, option.elevation,
                   None if option.caption_missing else option.caption)


def off_path_states(episode: Episode, replay: list, graphs: GraphStore, builder: ObservationBuilder,
                    teacher: Teacher, deviations: int, follow: int, seed: int) -> list[OffPathState]:
    """The labelled states of ``deviations`` seeded deviations from the replayed reference path
    (``replay``: replay.replay_episode's steps)."""
    rng = random.Random(f"{seed}:off-path:{episode.episode_id}")
    graph = graphs.get(episode.scan)
    moves_at = [t for t, (_, letter, _, _) in enumerate(replay) if letter != "A"]
    states: list[OffPathState] = []
    for deviation in range(deviations if moves_at else 0):
        t = rng.choice(moves_at)
        observation, _, history, _ = replay[t]
        told = teacher.letters(graph, episode, observation)
        wrong = [o for o in observation.options if not o.is_stop and o.letter not in told]
        if not wrong:
            continue
        option = rng.choice(wrong)
        history = list(history) + [option.action_text]
        here, heading = option.viewpoint, option.heading
        for k in range(follow):
            observation = builder.observe(graph, here, heading)
            letter = teacher_letter(teacher, graphs, episode, observation)
            states.append(OffPathState(observation, letter, list(history), _view(episode, observation, letter, builder),
                                       t + 1 + k, deviation))
            if letter == "A":
                break
            chosen = observation.option(letter)
            history.append(chosen.action_text)
            here, heading = chosen.viewpoint, chosen.heading
    return states
