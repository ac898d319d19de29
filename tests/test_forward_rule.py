"""One forward rule (env.observations.forward_letter), and every user takes its letter:
the navigator's fallback and trace field, the forward heuristic agent, the label records'
``forward`` field behind the step-accuracy baseline, and the trace completion of old
results files."""

from __future__ import annotations

import math

import pytest

from dvvln.agent.entities import LexicalEntityExtractor
from dvvln.agent.navigator import Navigator
from dvvln.agent.selectors import make_selector
from dvvln.env.agents import ForwardHeuristicAgent, RandomWalkAgent, run_agent
from dvvln.env.captions import NavGPTCaptions, NoCaptions
from dvvln.env.data_root import connectivity_dir
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.nav_env import NavEnv
from dvvln.env.observations import Observation, ObservationBuilder, Option, forward_letter
from dvvln.env.teacher import Teacher
from dvvln.eval.forward_traces import fill_forward
from dvvln.train.evaluate import forward_baseline, step_accuracy
from dvvln.train.labels import LabelBuilder
from dvvln.train.replay import replay_episode
from dvvln.train.matching import LexicalMatcher
from dvvln.train.offpath import teacher_letter
from tests.scripted import RuleBackend


def _observation(*moves: tuple[str, float]) -> Observation:
    options = [Option("A", None, "stop", "")]
    options += [Option(letter, f"v{letter}", "go forward", "x", relative_heading=turn) for letter, turn in moves]
    return Observation("scan", "here", 0.0, options)


def test_the_rule_smallest_turn_ties_to_the_shorter_then_earlier_letter_and_stop_without_moves():
    assert forward_letter(_observation(("B", -0.4), ("C", 0.1), ("D", 0.3))) == "C"
    assert forward_letter(_observation(("B", -0.2), ("C", 0.2))) == "B"  # a tie on |turn|: the earlier letter
    assert forward_letter(_observation(("AA", 0.2), ("B", -0.2))) == "B"  # B before AA
    assert forward_letter(_observation(("AB", 0.2), ("AA", -0.2))) == "AA"
    assert forward_letter(_observation()) == "A"
    # avoided viewpoints go after all others, even a smaller turn; all avoided: the rule again
    assert forward_letter(_observation(("B", 0.0), ("C", 2.0)), avoid={"vB"}) == "C"
    assert forward_letter(_observation(("B", 0.0), ("C", 2.0)), avoid={"vB", "vC"}) == "B"


class _Spy:
    """Drives a random walk and asks, at every state it reaches, what the heuristic agent
    takes there (with the walk's own visited viewpoints)."""

    name = "spy"

    def __init__(self, seed: int):
        self.walk = RandomWalkAgent(seed=seed)
        self.heuristic = ForwardHeuristicAgent(moves=10 ** 6)
        self.seen: list[tuple[Observation, set, str]] = []

    def reset(self, episodes):
        self.walk.reset(episodes)
        self.heuristic.reset(episodes)

    def act(self, env, indices, observations):
        taken = self.heuristic.act(env, indices, observations)
        for index, observation, letter in zip(indices, observations, taken):
            self.seen.append((observation, {p[0] for p in env.states[index].trajectory}, letter))
        return self.walk.act(env, indices, observations)


def _states(episodes, graphs, observer, seeds=(0, 1, 2)):
    seen = []
    for seed in seeds:
        spy = _Spy(seed)
        run_agent(NavEnv(episodes, graphs, observer), spy)
        seen += spy.seen
    return seen


def _check_agents(episodes, graphs, observer, some_avoided: bool):
    seen = _states(episodes, graphs, observer)
    assert len(seen) >= 2 * len(episodes)
    # the heuristic: the rule with its visited viewpoints avoided
    for observation, visited, heuristic in seen:
        assert heuristic == forward_letter(observation, avoid=visited)
    if some_avoided:  # the walks come back to where the plain rule would lead
        assert any(forward_letter(o, avoid=v) != forward_letter(o) for o, v, _ in seen)
    # the navigator: no parsable sample falls back to the rule, and every trace records it
    navigator = Navigator(RuleBackend(nav=lambda p: ["no idea"]), make_selector("vote", K=2))
    contexts = [navigator.context(f"e{k}", 0, "Walk ahead.", observation, []) for k, (observation, _, _) in
                enumerate(seen)]
    decisions = navigator.decide(contexts)
    assert len(decisions) == len(seen)
    for context, decision in zip(contexts, decisions):
        assert decision.fallback
        assert decision.letter == decision.trace(context)["forward"] == forward_letter(context.observation)
    # the trace completion of old results files rebuilds the same letter from the graph alone
    bare = ObservationBuilder(NoCaptions())
    for observation, _, _ in seen:
        record = {"episode_id": "e", "scan": observation.scan,
                  "trajectory": [[observation.viewpoint, observation.heading, 0.0]],
                  "steps": [{"viewpoint": observation.viewpoint}]}
        assert fill_forward(record, graphs, bare)["steps"][0]["forward"] == forward_letter(observation)


def test_every_agent_takes_the_rules_letter(line_world):
    graphs = GraphStore(connectivity_dir(line_world))
    _check_agents(load_episodes(line_world, "r2r", "val_seen"), graphs, ObservationBuilder(NavGPTCaptions(line_world)),
                  some_avoided=False)


def test_every_agent_takes_the_rules_letter_on_real_data(real_data):
    graphs = GraphStore(connectivity_dir(real_data))
    _check_agents(load_episodes(real_data, "r2r", "val_seen")[:40], graphs, ObservationBuilder(NavGPTCaptions(real_data)),
                  some_avoided=True)


@pytest.mark.parametrize("order", ["left-to-right", "straight-first", "shuffled"])
def test_label_records_and_the_step_accuracy_baseline_take_the_rules_letter(line_world, order):
    graphs = GraphStore(connectivity_dir(line_world))
    observer = ObservationBuilder(NavGPTCaptions(line_world), order=order)
    episodes = load_episodes(line_world, "r2r", "val_seen")
    builder = LabelBuilder(graphs, observer, LexicalEntityExtractor(), LexicalMatcher())
    records = [r for r in builder.records(episodes) if r["task"] == "cot"]
    steps = {(e.episode_id, t): observation for e in episodes
             for t, (observation, _, _, _) in enumerate(replay_episode(e, graphs, observer))}
    assert len(records) == len(steps) == sum(len(e.reference_path) for e in episodes)
    for record in records:
        rule = forward_letter(steps[(record["episode_id"], record["step"])])
        assert record["forward"] == rule
        assert forward_baseline(record) == ("A" if record["gt_letter"] == "A" else rule)
    # the baseline step accuracy reports is the share of steps where that letter is the expert's
    report = step_accuracy(RuleBackend(nav=lambda p: ["Action: B."]), records)
    expected = sum(("A" if r["gt_letter"] == "A" else r["forward"]) == r["gt_letter"] for r in records) / len(records)
    assert report["forward_with_oracle_stop"] == expected
    assert expected > 0


def test_the_teachers_tie_break_is_the_rule_among_the_teachers_moves(tmp_path):
    """Two moves start a shortest path (L and R, mirror images): the label takes the one
    that turns less (R: the agent faces a little right), not the earlier letter (L)."""
    from dvvln.env.datasets import Episode
    from tests.conftest import write_connectivity

    nodes = {"S": (0.0, 0.0, 1.5), "L": (-2.0, 2.0, 1.5), "R": (2.0, 2.0, 1.5), "G": (0.0, 4.0, 1.5),
             "X": (0.0, -1.0, 1.5)}
    edges = [("S", "L"), ("S", "R"), ("L", "G"), ("R", "G"), ("S", "X")]
    graphs = GraphStore(write_connectivity(tmp_path / "connectivity", "scanT", nodes, edges))
    episode = Episode("t_0", "r2r", "scanT", "S", 0.1, "Walk to the goal.", ["S", "L", "G"], "t", "G")
    observation = ObservationBuilder(NoCaptions()).observe(graphs.get("scanT"), "S", 0.1)
    teacher = Teacher()
    letters = teacher.letters(graphs.get("scanT"), episode, observation)
    by_viewpoint = {o.viewpoint: o.letter for o in observation.options}
    assert letters == {by_viewpoint["L"], by_viewpoint["R"]} and by_viewpoint["L"] < by_viewpoint["R"]
    chosen = teacher_letter(teacher, graphs, episode, observation)
    assert chosen == by_viewpoint["R"]
    assert chosen == forward_letter(observation, avoid={"X"})  # the rule, the non-teacher move avoided
    assert forward_letter(observation) == by_viewpoint["R"]
    assert math.isclose(abs(observation.option(chosen).relative_heading), math.pi / 4 - 0.1)
