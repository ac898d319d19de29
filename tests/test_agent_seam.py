"""One agent seam (env.agents.NavAgent: reset, act) and one episode loop (env.agents.run_agent)
for the reference agents and the LLM navigator."""

from __future__ import annotations

import json

from dvvln.agent.navigator import Navigator, NavigatorConfig
from dvvln.agent.selectors import make_selector
from dvvln.env.agents import ForwardHeuristicAgent, NavAgent, RandomWalkAgent, ShortestPathAgent, run_agent
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.data_root import connectivity_dir
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.nav_env import NavEnv
from dvvln.env.observations import ObservationBuilder
from dvvln.eval.runner import EvalRunner
from tests.runner_helpers import rule_backend


def _env(root):
    graphs = GraphStore(connectivity_dir(root))
    return NavEnv(load_episodes(root, "r2r", "val_seen"), graphs, ObservationBuilder(NavGPTCaptions(root))), graphs


def _navigator():
    return Navigator(rule_backend(), make_selector("vote", K=4), config=NavigatorConfig(seed=5))


def test_every_agent_has_the_two_methods_of_the_seam():
    for agent in (ShortestPathAgent(), RandomWalkAgent(), ForwardHeuristicAgent(), _navigator()):
        assert callable(agent.reset) and callable(agent.act) and isinstance(agent.name, str)
        # the Protocol's members, no more: reset and act (and a name)
        assert {m for m in vars(NavAgent) if not m.startswith("_")} == {"reset", "act"}


class _Logging:
    name = "logging"

    def __init__(self, inner):
        self.inner, self.log = inner, []

    def reset(self, episodes):
        self.log.append(("reset", [e.episode_id for e in episodes]))
        self.inner.reset(episodes)

    def act(self, env, indices, observations):
        self.log.append(("act", list(indices)))
        assert [o.viewpoint for o in observations] == [env.states[i].viewpoint for i in indices]
        return self.inner.act(env, indices, observations)


def test_the_loop_resets_once_then_acts_on_the_active_episodes_and_reports_each_ending_once(line_world):
    env, _ = _env(line_world)
    agent = _Logging(ShortestPathAgent())
    ended = []
    trajectories = run_agent(env, agent, on_finished=lambda index, state: ended.append((index, len(agent.log))))
    ids = [e.episode_id for e in env.episodes]
    assert ids == ["7_0", "7_1", "7_2", "8_0", "8_1", "8_2"] and agent.log[0] == ("reset", ids)
    # 8_* take two moves and stop at the third decision, 7_* three moves and stop at the fourth
    assert agent.log[1:] == [("act", list(range(6)))] * 3 + [("act", [0, 1, 2])]
    # each episode reported once, right after the step that ended it (before any next act)
    assert ended == [(3, 4), (4, 4), (5, 4), (0, 5), (1, 5), (2, 5)]
    assert trajectories == env.trajectories() and all(s.done for s in env.states)


def test_a_reset_starts_every_random_walk_over(line_world):
    agent = RandomWalkAgent(seed=3)
    first = run_agent(_env(line_world)[0], agent)
    again = run_agent(_env(line_world)[0], agent)  # the same agent, reused
    assert first == again == run_agent(_env(line_world)[0], RandomWalkAgent(seed=3))


def test_the_navigator_runs_in_the_loop_as_the_runner_runs_it(line_world, tmp_path):
    """run_agent(env, navigator) takes the trajectories the evaluation runner writes."""
    env, graphs = _env(line_world)
    direct = run_agent(env, _navigator())
    runner = EvalRunner(env.episodes, graphs, ObservationBuilder(NavGPTCaptions(line_world)), _navigator(), tmp_path)
    runner.run()
    written = {r["instr_id"]: r["trajectory"] for r in json.loads((tmp_path / "submission.json").read_text())}
    assert len(direct) == len(env.episodes) == 6
    assert direct == written
