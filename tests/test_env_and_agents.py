import json
import math

import pytest

from dvvln.env.agents import (ForwardHeuristicAgent, InstructionCueAgent, RandomWalkAgent, ShortestPathAgent, make_agent,
                              run_agent)
from dvvln.env.cues import instruction_cues, next_cue, turn_word
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.datasets import Episode, load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.nav_env import NavEnv
from dvvln.env.observations import ObservationBuilder
from dvvln.env.submission import read_submission, score_predictions, write_submission


def _env(root, episodes=None):
    graphs = GraphStore(root / "matterport" / "connectivity")
    episodes = episodes if episodes is not None else load_episodes(root, "r2r", "val_seen")
    return NavEnv(episodes, graphs, ObservationBuilder(NavGPTCaptions(root))), graphs, episodes


def test_heading_follows_the_move(line_world):
    env, _, _ = _env(line_world)
    env.step({0: "B"})  # A -> B (north)
    assert env.states[0].viewpoint == "B" and env.states[0].heading == pytest.approx(0.0)
    obs = env.observe(0)
    right = [o for o in obs.options if o.viewpoint == "E"][0]
    assert right.direction == "turn right"
    env.step({0: right.letter})
    assert env.states[0].heading == pytest.approx(math.pi / 2)
    assert env.states[0].history == ["go forward to <an area with no caption>", "turn right to <an area with no caption>"]
    env.step({0: "A"})
    assert env.states[0].done and env.states[0].ended_by == "agent"
    assert [p[0] for p in env.trajectories()["7_0"]] == ["A", "B", "E"]
    with pytest.raises(RuntimeError):
        env.step({0: "A"})


def test_step_limit_forces_stop(line_world):
    episode = Episode("x", "r2r", "scanA", "A", 0.0, "pace", ["A", "B"], "1", "B", max_steps=4)
    env, _, _ = _env(line_world, [episode])
    for _ in range(3):
        assert not env.states[0].done
        env.step({0: env.observe(0).option_for_viewpoint("B" if env.states[0].viewpoint == "A" else "A").letter})
    assert env.states[0].done and env.states[0].ended_by == "step_limit"
    assert env.states[0].moves == 3


def test_invalid_action_is_clear(line_world):
    env, _, _ = _env(line_world)
    with pytest.raises(ValueError, match="'Z' is not one of"):
        env.step({0: "Z"})


def test_oracle_scores_perfectly(line_world, tmp_path):
    env, graphs, episodes = _env(line_world)
    trajectories = run_agent(env, ShortestPathAgent())
    write_submission(tmp_path / "sub.json", trajectories)
    _, metrics = score_predictions(read_submission(tmp_path / "sub.json"), episodes, graphs)
    assert metrics["SR"] == 100.0 and metrics["SPL"] == 100.0 and metrics["NE"] == 0.0


def test_random_walk_is_seeded(line_world):
    runs = []
    for seed in (1, 1, 2):
        env, _, _ = _env(line_world)
        runs.append(run_agent(env, RandomWalkAgent(seed=seed)))
    assert runs[0] == runs[1]
    assert all(len(t) >= 2 for t in runs[0].values())  # at least one move


def test_heuristic_goes_forward_and_stops(line_world):
    env, _, _ = _env(line_world)
    trajectories = run_agent(env, ForwardHeuristicAgent(moves=2))
    assert [p[0] for p in trajectories["7_0"]] == ["A", "B", "C"]
    # from E facing west (4.71 rad): B is ahead, then A/C are left/right; it prefers the smaller turn
    assert [p[0] for p in trajectories["8_0"]][:2] == ["E", "B"]


def test_turn_words_of_directions_and_instructions():
    assert [turn_word(d) for d in ("go forward", "turn left", "turn right", "go back", "go up", "go down", "stop")] == [
        None, "left", "right", "back", "up", "down", None]
    assert instruction_cues("Turn AROUND, go upstairs, then left; the leftover sofa is behind you. Walk down.") == [
        "back", "up", "left", "back", "down"]
    assert instruction_cues("Walk straight past the sofa.") == []
    cues = ["left", "right", "left"]
    assert next_cue(cues, []) == "left" and next_cue(cues, ["go forward", "turn right"]) == "left"
    assert next_cue(cues, ["turn left", "go back", "turn right"]) == "left"
    assert next_cue(cues, ["turn left", "turn right", "turn left"]) is None and next_cue([], []) is None


def test_cue_agent_turns_where_the_instructions_next_turn_word_can_be_followed(line_world):
    def walk(start, heading, instruction, moves, agent=None):
        episode = Episode("c", "r2r", "scanA", start, heading, instruction, [start], "1", start)
        env, _, _ = _env(line_world, [episode])
        return [p[0] for p in run_agent(env, agent or InstructionCueAgent(moves=moves))["c"]]

    # at A the only move is ahead: the word "right" waits, and is used at B, where E is on the right
    assert walk("A", 0.0, "Walk ahead and turn right at the office, then left.", 2) == ["A", "B", "E"]
    assert walk("A", 0.0, "Walk ahead and turn right at the office, then left.", 2, ForwardHeuristicAgent(2)) == [
        "A", "B", "C"]
    # "around" reads as back; the move back is the one taken
    assert walk("B", 0.0, "Turn around and stop.", 1) == ["B", "A"]
    # facing east at B: left is C; "right" then waits at C (no move to the right) and the agent goes on to D
    assert walk("B", math.pi / 2, "Turn left, then turn right.", 2) == ["B", "C", "D"]
    # from E facing north the only move, B, is a left turn: it uses "left", so "right" picks C at B
    assert walk("E", 0.0, "Turn left, then turn right.", 2) == ["E", "B", "C"]
    assert walk("E", 0.0, "Turn left, then turn right.", 3) == ["E", "B", "C", "D"]  # no words left: the forward rule
    assert isinstance(make_agent("cue", moves=3), InstructionCueAgent) and make_agent("cue", moves=3).moves == 3
    assert make_agent("cue").moves == 5 and make_agent("heuristic").moves == 4


def test_avoid_revisits_drops_options_back_and_keeps_letters_gapless(line_world):
    graphs = GraphStore(line_world / "matterport" / "connectivity")
    episodes = load_episodes(line_world, "r2r", "val_seen")[:1]
    observer = ObservationBuilder(NavGPTCaptions(line_world))
    env = NavEnv(episodes, graphs, observer, avoid_revisits=True)
    plain = NavEnv(episodes, graphs, ObservationBuilder(NavGPTCaptions(line_world)))
    for e in (env, plain):
        e.step({0: "B"})  # A -> B
    assert {o.viewpoint for o in plain.observe(0).options} == {None, "A", "C", "E"}
    obs = env.observe(0)
    assert {o.viewpoint for o in obs.options} == {None, "C", "E"}
    assert obs.letters == ["A", "B", "C"]
    assert observer.counts["excluded_options"] == 1
    env.step({0: obs.option_for_viewpoint("E").letter})  # B -> E, a dead end: only B is next to it
    dead_end = env.observe(0)
    assert [o.viewpoint for o in dead_end.options] == [None, "B"]  # all kept rather than stop alone
    assert observer.counts["exclusion_kept_all"] == 1 and observer.counts["excluded_options"] == 1
