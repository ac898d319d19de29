import json

import pytest

from dvvln.agent.navigator import Navigator, NavigatorConfig
from dvvln.agent.selectors import make_selector
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder
from dvvln.eval.results_file import read_results
from dvvln.eval.runner import EvalRunner
from tests.runner_helpers import rule_backend


def _runner(root, out, backend=None, on_episode=None, batch=None, selector="dual", avoid_revisits=False):
    graphs = GraphStore(root / "matterport" / "connectivity")
    episodes = load_episodes(root, "r2r", "val_seen")
    backend = backend or rule_backend()
    navigator = Navigator(backend, make_selector(selector, K=4, P=2, R=1), config=NavigatorConfig(seed=5))
    return EvalRunner(episodes, graphs, ObservationBuilder(NavGPTCaptions(root)), navigator, out,
                      on_episode=on_episode, batch_episodes=batch, avoid_revisits=avoid_revisits)


class Killed(Exception):
    pass


def test_resume_after_kill_gives_the_same_files(line_world, tmp_path):
    reference = _runner(line_world, tmp_path / "ref").run()
    assert reference.new_episodes == 6 and reference.resumed_episodes == 0

    seen = []

    def kill_after_two(record):
        seen.append(record["episode_id"])
        if len(seen) == 2:
            raise Killed

    with pytest.raises(Killed):
        _runner(line_world, tmp_path / "run", on_episode=kill_after_two).run()
    assert len(read_results(tmp_path / "run" / "results.jsonl")) == 2
    # a torn last line, as if the process died mid-write
    with open(tmp_path / "run" / "results.jsonl", "a") as handle:
        handle.write('{"episode_id": "8_1", "traj')
    resumed = _runner(line_world, tmp_path / "run", batch=2).run()
    assert resumed.resumed_episodes == 2 and resumed.new_episodes == 4
    for name in ("submission.json",):
        assert (tmp_path / "run" / name).read_text() == (tmp_path / "ref" / name).read_text()
    lines = (tmp_path / "run" / "results.jsonl").read_text().splitlines()
    ids = [json.loads(line)["episode_id"] for line in lines]
    assert sorted(ids) == sorted(set(ids)) and len(ids) == 6  # nothing lost, nothing repeated
    ref_metrics = json.loads((tmp_path / "ref" / "metrics.json").read_text())
    run_metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for key in ("SR", "SPL", "NE", "nDTW", "episodes", "decisions"):
        assert run_metrics[key] == ref_metrics[key]
    # cost per decision survives a resume: it is kept per episode in results.jsonl
    assert run_metrics["cost_per_decision"]["backend_calls"] > 0


def test_traces_and_metrics(line_world, tmp_path):
    summary = _runner(line_world, tmp_path / "out").run()
    metrics = summary.metrics
    assert metrics["episodes"] == 6 and "CI" in metrics and metrics["decisions"] > 0
    assert metrics["cost_per_decision"]["backend_calls"] > 0
    record = next(iter(read_results(tmp_path / "out" / "results.jsonl").values()))
    step = record["steps"][0]
    assert set(step) >= {"options", "samples", "candidates", "choice", "verified", "skipped"}
    if step["verified"]:
        assert all(len(c["tfv"]) == 2 for c in step["candidates"])
    submission = json.loads((tmp_path / "out" / "submission.json").read_text())
    assert [s["instr_id"] for s in submission] == ["7_0", "7_1", "7_2", "8_0", "8_1", "8_2"]


def test_runs_record_their_numerics_and_a_resume_on_other_arithmetic_warns(line_world, tmp_path):
    def stop_after_three(record):
        if len(read_results(tmp_path / "run" / "results.jsonl")) == 3:
            raise Killed

    first = rule_backend()
    first.numerics = "cpu:float32+bf16-autocast"
    with pytest.raises(Killed):
        _runner(line_world, tmp_path / "run", backend=first, on_episode=stop_after_three).run()
    second = rule_backend()
    second.numerics = "cpu:float32"
    with pytest.warns(RuntimeWarning, match=r"other numerics \(3 on cpu:float32\+bf16-autocast\)"):
        metrics = _runner(line_world, tmp_path / "run", backend=second).run().metrics
    assert metrics["numerics"] == {"cpu:float32+bf16-autocast": 3, "cpu:float32": 3}
    records = read_results(tmp_path / "run" / "results.jsonl").values()
    assert sorted(r["numerics"] for r in records) == ["cpu:float32"] * 3 + ["cpu:float32+bf16-autocast"] * 3
    # the same arithmetic resumes silently; a backend that reports none is "unrecorded"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _runner(line_world, tmp_path / "run", backend=second).run().new_episodes == 0
    plain = _runner(line_world, tmp_path / "plain").run().metrics
    assert plain["numerics"] == {"unrecorded": 6}


def _without_wall_time(record: dict) -> dict:
    record = json.loads(json.dumps(record))
    record["cost"].pop("wall_seconds")
    return record


@pytest.mark.parametrize("killed_after", [1, 2], ids=["inside-a-group", "between-groups"])
def test_a_resume_keeps_lock_step_groups_and_starts_each_from_a_clear_prefix_store(
        line_world, tmp_path, tiny_llama, killed_after):
    """A run killed after its first episode (inside the first lock-step group) or its
    second (between groups), resumed in a fresh backend, computes the later groups
    exactly as the uninterrupted run did: with the same members (a phase's cost is
    shared among them), and with no prompt states kept from earlier groups (the
    reused-token counts would differ, and under bf16 the choices could)."""
    from dvvln.llm.hf import HFBackend

    def run(out, **kwargs):
        backend = HFBackend(tiny_llama, device="cpu", dtype="fp32", autocast=False, prefix_cache_tokens=1 << 16)
        return _runner(line_world, out, backend=backend, batch=2, selector="greedy", **kwargs).run()

    run(tmp_path / "ref")
    reference = read_results(tmp_path / "ref" / "results.jsonl")
    assert sum(r["cost"]["cached_prompt_tokens"] for r in reference.values()) > 0

    def kill(record):
        if len(read_results(tmp_path / "run" / "results.jsonl")) == killed_after:
            raise Killed

    with pytest.raises(Killed):
        run(tmp_path / "run", on_episode=kill)
    assert run(tmp_path / "run").new_episodes == 6 - killed_after
    resumed = read_results(tmp_path / "run" / "results.jsonl")
    later_groups = ["7_2", "8_0", "8_1", "8_2"]  # groups of two: [7_0 7_1] [7_2 8_0] [8_1 8_2]
    for episode_id in later_groups:
        assert _without_wall_time(resumed[episode_id]) == _without_wall_time(reference[episode_id]), episode_id


def _step(viewpoint, targets, choice, candidates=(), verified=False, forward=None):
    step = {"viewpoint": viewpoint, "targets": targets, "choice": choice, "verified": verified,
            "candidates": [{"letter": letter, "votes": votes} for letter, votes in candidates]}
    if forward is not None:
        step["forward"] = forward
    return step


def test_decisions_on_the_reference_path_score_the_choice_and_the_vote_it_overrode():
    from dvvln.env.datasets import Episode
    from dvvln.eval.runner import decisions_on_reference_path

    episode = Episode("7_0", "r2r", "scanA", "A", 0.0, "Go to D.", ["A", "B", "C", "D"], "7", "D")
    steps = [
        _step("A", {"A": None, "B": "B", "C": "E"}, "B", forward="C"),                    # expert, unverified
        _step("B", {"A": None, "C": "E", "D": "C"}, "D", [("C", 3), ("D", 1)], True, "D"),  # overrides a wrong vote
        _step("C", {"A": None, "B": "D", "C": "B"}, "C", [("B", 2), ("C", 2)], True, "C"),  # overrides the right one (tie: earliest)
        _step("E", {"A": None, "B": "B"}, "B", forward="B"),                              # off the path: not counted
        _step("D", {"A": None, "B": "C"}, "A", forward="B"),                              # stop at the path's end: expert
        {"viewpoint": "A", "choice": "B", "verified": False, "candidates": []},           # a trace without targets
    ]
    summary = decisions_on_reference_path([episode], {"7_0": {"steps": steps}})
    assert summary == {"decisions": 4, "chose_expert": 75.0, "verified": 2, "verified_chose_expert": 50.0,
                       "verified_top_voted_expert": 50.0, "verified_overrode_vote": 2,
                       # where the expert moves (the stop at D is not compared), the forward rule's picks
                       # lead to E, C and B: one of three is the expert's move, against the agent's two
                       "forward_rule": {"decisions": 3, "agent_chose_expert": 66.67, "forward_chose_expert": 33.33},
                       "by_path_position": {"0": {"decisions": 1, "chose_expert": 100.0, "forward_rule_expert": 0.0},
                                            "1": {"decisions": 1, "chose_expert": 100.0, "forward_rule_expert": 100.0},
                                            "2": {"decisions": 1, "chose_expert": 0.0, "forward_rule_expert": 0.0},
                                            "3": {"decisions": 1, "chose_expert": 100.0, "forward_rule_expert": None}}}
    off_path = decisions_on_reference_path([episode], {"7_0": {"steps": steps[3:4]}})
    assert off_path["chose_expert"] is None and off_path["by_path_position"] == {}
    long_path = Episode("9_0", "r2r", "scanA", "P0", 0.0, "Go on.", [f"P{i}" for i in range(8)], "9", "P7")
    far = [_step(f"P{i}", {"A": None, "B": f"P{i + 1}"}, "B" if i < 6 else "A") for i in range(8)]
    pooled = decisions_on_reference_path([long_path], {"9_0": {"steps": far}})["by_path_position"]
    assert list(pooled) == ["0", "1", "2", "3", "4", "5+"]
    assert pooled["5+"] == {"decisions": 3, "chose_expert": 66.67, "forward_rule_expert": None}


def test_a_run_reports_its_decisions_on_the_reference_path(line_world, tmp_path):
    metrics = _runner(line_world, tmp_path / "out").run().metrics
    on_path = metrics["on_reference_path"]
    records = read_results(tmp_path / "out" / "results.jsonl").values()
    first_steps = [r["steps"][0] for r in records]  # every episode starts on its path
    assert all(set(s["targets"]) == {o.split(".")[0] for o in s["options"]} for s in first_steps)
    assert all(s["forward"] in s["targets"] and s["targets"][s["forward"]] is not None for s in first_steps)
    assert on_path["forward_rule"]["decisions"] >= len(first_steps)
    assert on_path["decisions"] >= len(first_steps) and 0.0 <= on_path["chose_expert"] <= 100.0
    paths = {"7": ["A", "B", "C", "D"], "8": ["E", "B", "A"]}  # by path id, the line world's two paths
    assert on_path["verified"] == sum(s["verified"] for r in records for s in r["steps"]
                                      if s["viewpoint"] in paths[r["episode_id"].split("_")[0]])


def test_avoid_revisits_leaves_out_visited_viewpoints_unless_nothing_else_is_left(line_world, tmp_path):
    plain = _runner(line_world, tmp_path / "plain", selector="vote").run()
    _runner(line_world, tmp_path / "avoid", selector="vote", avoid_revisits=True).run()

    def offered_revisits(path):
        count = 0
        for record in read_results(path / "results.jsonl").values():
            visited = set()
            for step in record["steps"]:
                visited.add(step["viewpoint"])
                targets = {t for t in step["targets"].values() if t is not None}
                if targets & visited and not targets <= visited:
                    count += 1
        return count

    assert offered_revisits(tmp_path / "plain") > 0  # the scripted agent does wander back
    assert offered_revisits(tmp_path / "avoid") == 0
    written = json.loads((tmp_path / "avoid" / "metrics.json").read_text())
    assert written["observation_counts"]["excluded_options"] > 0
    assert "excluded_options" not in plain.metrics["observation_counts"]


def test_forward_rule_traces_recomputes_what_a_run_records(line_world, tmp_path):
    import copy

    from dvvln.env.captions import NoCaptions
    from dvvln.eval.forward_traces import fill_forward

    graphs = GraphStore(line_world / "matterport" / "connectivity")
    observer = ObservationBuilder(NoCaptions())
    # traces older than `targets` (rebuilt from the graph), and a --avoid-revisits run's
    # traces older than `forward` (rebuilt from the options they were offered)
    for avoid, stripped in ((False, ("forward", "targets")), (True, ("forward",))):
        out = tmp_path / f"avoid-{avoid}"
        _runner(line_world, out, selector="vote", avoid_revisits=avoid).run()
        records = read_results(out / "results.jsonl")
        assert len(records) == 6
        for record in records.values():
            assert record["steps"]
            bare = copy.deepcopy(record)
            for step in bare["steps"]:
                for key in stripped:
                    del step[key]
            filled = fill_forward(bare, graphs, observer)
            assert [(s["forward"], s["targets"]) for s in filled["steps"]] == \
                [(s["forward"], s["targets"]) for s in record["steps"]]