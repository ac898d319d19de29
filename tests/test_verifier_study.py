"""Controlled verifiers, the teacher action, the per-sample rule, the request memo and
the verifier study."""

from __future__ import annotations

import json
import random

import pytest

from dvvln.agent.navigator import Navigator, NavigatorConfig
from dvvln.agent.oracle import parse_verifier_spec, verifier_label
from dvvln.agent.selectors import make_selector
from dvvln.agent.verification import Candidate, DecisionContext
from dvvln.env.agents import ShortestPathAgent
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.metrics import SUCCESS_DISTANCE
from dvvln.env.nav_env import NavEnv
from dvvln.env.objects import BBoxIndex
from dvvln.env.observations import ObservationBuilder
from dvvln.env.teacher import Teacher
from dvvln.eval.experiments import run_one
from dvvln.eval.setup import EvalData, EvalSettings
from dvvln.llm.memo import MemoBackend
from tests.runner_helpers import rule_backend
from tests.scripted import RuleBackend, cot


def _world(line_world):
    graphs = GraphStore(line_world / "matterport" / "connectivity")
    observer = ObservationBuilder(NavGPTCaptions(line_world))
    return graphs, observer


# -- the teacher -----------------------------------------------------------------

def test_teacher_agrees_with_the_shortest_path_agent_along_reference_paths(line_world):
    graphs, observer = _world(line_world)
    episodes = load_episodes(line_world, "r2r", "val_seen")
    env = NavEnv(episodes, graphs, observer)
    teacher, oracle = Teacher(), ShortestPathAgent()
    checked = stopped_early = 0
    while not env.all_done:
        indices = env.active
        observations = [env.observe(i) for i in indices]
        letters = oracle.act(env, indices, observations)
        for i, obs, letter in zip(indices, observations, letters):
            episode = env.states[i].episode
            told = teacher.letters(env.graph(i), episode, obs)
            if env.graph(i).distance(obs.viewpoint, episode.goal_viewpoint) < SUCCESS_DISTANCE:
                assert told == {"A"}  # stop within 3 m; the oracle walks on to the goal itself
                stopped_early += letter != "A"
            else:
                assert letter in told
            checked += 1
        env.step(dict(zip(indices, letters)))
    assert checked >= 10 and stopped_early > 0


def test_a_teacher_driven_agent_succeeds_from_anywhere_on_the_graph(line_world):
    graphs, observer = _world(line_world)
    episodes = load_episodes(line_world, "r2r", "val_seen")
    graph, teacher = graphs.get("scanA"), Teacher()
    for episode in episodes:
        for start in graph.viewpoints:  # off the reference path too
            here, moves = start, 0
            while True:
                obs = observer.observe(graph, here, 0.0)
                letter = sorted(teacher.letters(graph, episode, obs))[0]
                if letter == "A":
                    break
                here, moves = obs.option(letter).viewpoint, moves + 1
                assert moves < 10
            assert graph.distance(here, episode.goal_viewpoint) < SUCCESS_DISTANCE


def test_teacher_lists_every_move_on_a_shortest_path(tmp_path):
    from tests.conftest import write_connectivity

    # a square: from S two equally short routes lead to G (4 m away), and a dead end D
    nodes = {"S": (0.0, 0.0, 1.5), "L": (-2.0, 2.0, 1.5), "R": (2.0, 2.0, 1.5), "G": (0.0, 4.0, 1.5), "D": (0.0, -2.0, 1.5)}
    folder = write_connectivity(tmp_path / "c", "sq", nodes, [("S", "L"), ("S", "R"), ("L", "G"), ("R", "G"), ("S", "D")])
    graph = GraphStore(folder).get("sq")
    from dvvln.env.datasets import Episode

    episode = Episode("e", "r2r", "sq", "S", 0.0, "go", ["S", "L", "G"], "p", "G")
    obs = ObservationBuilder(NavGPTCaptions(tmp_path)).observe(graph, "S", 0.0)
    told = Teacher().letters(graph, episode, obs)
    assert {obs.option(letter).viewpoint for letter in told} == {"L", "R"}


def test_reverie_teacher_stops_only_where_the_object_is_annotated(line_world, tmp_path):
    graphs, observer = _world(line_world)
    graph = graphs.get("scanA")
    bbox = tmp_path / "BBox"
    bbox.mkdir()
    (bbox / "scanA_E.json").write_text(json.dumps({"E": {"42": {"name": "vase"}}}))
    from dvvln.env.datasets import Episode

    episode = Episode("e", "reverie", "scanA", "D", 0.0, "find the vase", ["D", "C", "B", "E"], "p", "E",
                      target_object_id="42")
    teacher = Teacher(BBoxIndex(bbox))
    at_b = teacher.letters(graph, episode, observer.observe(graph, "B", 0.0))  # 2 m from E: not a success
    assert at_b != {"A"} and {observer.observe(graph, "B", 0.0).option(x).viewpoint for x in at_b} == {"E"}
    assert teacher.letters(graph, episode, observer.observe(graph, "E", 0.0)) == {"A"}


@pytest.mark.realdata
def test_teacher_follows_real_r2r_reference_paths(real_data):
    """R2R's reference paths are shortest paths: the teacher takes each next viewpoint
    wherever the goal is more than 3 m away, and stops within 3 m."""
    episodes = load_episodes(real_data, "r2r", "val_seen")[:150:3]
    graphs = GraphStore(real_data / "matterport" / "connectivity")
    observer = ObservationBuilder(NavGPTCaptions(real_data))
    teacher = Teacher()
    checked = 0
    for episode in episodes:
        graph = graphs.get(episode.scan)
        path = episode.reference_path
        for here, nxt in zip(path, path[1:] + [None]):
            obs = observer.observe(graph, here, 0.0)
            told = teacher.letters(graph, episode, obs)
            if graph.distance(here, episode.goal_viewpoint) < SUCCESS_DISTANCE:
                assert told == {"A"}
            else:
                assert obs.option_for_viewpoint(nxt).letter in told, (episode.episode_id, here)
            checked += 1
    assert checked > 100


# -- controlled verifiers --------------------------------------------------------

def test_verifier_specs():
    assert parse_verifier_spec("model") is None
    assert parse_verifier_spec("oracle:0.8") == 0.8
    assert verifier_label("ORACLE:1") == "oracle:1"
    for bad in ("oracle", "oracle:1.5", "oracle:x", "perfect"):
        with pytest.raises(ValueError, match="--tfv"):
            parse_verifier_spec(bad, "--tfv")
    with pytest.raises(ValueError, match="controlled verifiers apply to"):
        make_selector("dual-ev", tfv="oracle:0.9")
    with pytest.raises(ValueError, match="unknown selector"):
        EvalSettings(selector="bogus")
    assert EvalSettings(selector="dual", tfv="oracle:0.80").verifiers == "tfv=oracle:0.8"
    assert EvalSettings(selector="vote", tfv="oracle:0.8").verifiers == "model"


def _decision_items(rng, count, letters="BCDE"):
    """Decisions of 2-4 candidates with a random (seeded) teacher set each."""
    from dvvln.env.observations import Observation, Option

    items = []
    for index in range(count):
        k = rng.randint(2, min(4, len(letters)))
        chosen = rng.sample(letters, k)
        options = [Option("A", None, 0.0, 0.0, "stop", "stop")] + [
            Option(x, f"v{x}", 0.1 * i, 0.0, "go forward", f"go forward to {x}") for i, x in enumerate(letters)]
        obs = Observation("scan", "here", 0.0, options)
        teacher = frozenset(rng.sample(chosen, rng.randint(0, 1)) + ([rng.choice(letters)] if rng.random() < 0.3 else []))
        context = DecisionContext(f"ep{index}", 0, "walk past the sofa to the door", obs, [], ["sofa", "door"],
                                  teacher=teacher)
        items.append((context, [Candidate(x, cot(x), None, first_sample=i) for i, x in enumerate(chosen)]))
    return items


def test_perfect_controlled_dual_always_executes_a_teacher_candidate_when_there_is_one():
    rng = random.Random(7)
    selector = make_selector("dual", K=4, P=4, R=2, tfv="oracle:1.0", mev="oracle:1.0")
    items = _decision_items(rng, 400)
    picks = selector.choose(None, items, seed=3)
    with_teacher = 0
    for (context, candidates), pick in zip(items, picks):
        if any(c.letter in context.teacher for c in candidates):
            with_teacher += 1
            assert candidates[pick].letter in context.teacher
            assert candidates[pick].tfv_pattern == "TTTT" and candidates[pick].mev_pattern == "TTTT|TTTT"
    assert with_teacher > 100


def _teacher_pick_rates(quality: float, count: int = 4000) -> tuple[float, float]:
    """How often the first of two candidates is chosen, when it is the teacher's and when the second is."""
    rng = random.Random(11)
    items = _decision_items(rng, count, letters="BC")
    for index, (context, candidates) in enumerate(items):
        context.teacher = frozenset({candidates[index % 2].letter})
    picks = make_selector("dual", K=4, P=4, R=1, tfv=f"oracle:{quality}", mev=f"oracle:{quality}").choose(None, items, 5)
    first_is_teacher = [p == 0 for i, p in enumerate(picks) if i % 2 == 0]
    second_is_teacher = [p == 0 for i, p in enumerate(picks) if i % 2 == 1]
    return sum(first_is_teacher) / len(first_is_teacher), sum(second_is_teacher) / len(second_is_teacher)


def test_a_coin_flip_verifier_chooses_independently_of_the_truth():
    """At q = 0.5 the choice does not depend on which candidate is the teacher's (fixed
    seeds, so the numbers are fixed; 0.05 is about three standard errors of 2,000 vs
    2,000 draws); at q = 0.8 it clearly does, so the test can tell the two apart."""
    first, second = _teacher_pick_rates(0.5)
    assert abs(first - second) < 0.05
    informed = _teacher_pick_rates(0.8)
    assert informed[0] - informed[1] > 0.5


def test_controlled_judgements_are_right_with_probability_q_and_reproduce():
    items = _decision_items(random.Random(3), 600)
    selector = make_selector("tfv", K=4, P=4, tfv="oracle:0.7")
    selector.choose(None, items, seed=1)
    marks = [(m == "T") == (c.letter in ctx.teacher) for ctx, cands in items for c in cands for m in c.tfv_pattern]
    assert abs(sum(marks) / len(marks) - 0.7) < 0.03
    again = _decision_items(random.Random(3), 600)
    make_selector("tfv", K=4, P=4, tfv="oracle:0.7").choose(None, list(reversed(again)), seed=1)
    assert [c.tfv_pattern for _, cs in items for c in cs] == [c.tfv_pattern for _, cs in again for c in cs]


def test_a_controlled_verifier_needs_the_teacher():
    items = _decision_items(random.Random(1), 1)
    items[0][0].teacher = None
    with pytest.raises(ValueError, match="teacher action"):
        make_selector("tfv", tfv="oracle:0.9").choose(None, items, 0)


# -- the per-sample rule -----------------------------------------------------------

def _contexts(line_world, navigator):
    graphs, observer = _world(line_world)
    obs = observer.observe(graphs.get("scanA"), "B", 0.0)  # A stop, B C D moves
    context = navigator.context("ep", 0, "Walk past the sofa and stop at the door.", obs, [])
    context.teacher = frozenset({"C"})
    return [context]


@pytest.mark.parametrize("selector, specs", [("dual", {}), ("dual", {"tfv": "oracle:1", "mev": "oracle:1"}),
                                             ("dual-ev", {})])
def test_per_sample_with_identical_samples_per_action_reduces_to_per_action(line_world, selector, specs):
    texts = [cot("B"), cot("B"), cot("C", "sofa"), cot("C", "sofa")]
    def backend():
        return RuleBackend(nav=lambda p: texts,
                           tfv=lambda letter, i, p: " True" if letter == "C" else " False",
                           mev=lambda letter, i, p: " sofa" if letter == "C" else " lamp",
                           logp=lambda kind, letter, c: -0.2 if (letter == "C") == (c.strip() in ("True", "sofa")) else -2.0)
    chosen = {}
    for rule in ("per-action", "per-sample"):
        nav = Navigator(backend(), make_selector(selector, K=4, P=4, R=1, **specs),
                        config=NavigatorConfig(candidates=rule))
        decision = nav.decide(_contexts(line_world, nav))[0]
        chosen[rule] = (decision.letter, len(decision.candidates), [c.votes for c in decision.candidates])
    assert chosen["per-action"] == ("C", 2, [2, 2])
    assert chosen["per-sample"] == ("C", 4, [2, 2, 2, 2])


def test_per_sample_scores_each_sample_and_keeps_the_skip_rule(line_world):
    # two B samples with different chains of thought: only the second convinces TFV
    texts = [cot("C"), cot("B", "lamp"), cot("B", "sofa"), cot("C")]
    backend = RuleBackend(nav=lambda p: texts, tfv=lambda letter, i, p: " True" if "Prediction: sofa" in p.split("Output:")[-1] else " False")
    nav = Navigator(backend, make_selector("tfv", K=4, P=2), config=NavigatorConfig(candidates="per-sample"))
    decision = nav.decide(_contexts(line_world, nav))[0]
    assert decision.letter == "B" and decision.verified and len(decision.candidates) == 4
    merged = Navigator(backend, make_selector("tfv", K=4, P=2)).decide(_contexts(line_world, nav))[0]
    assert merged.letter == "C"  # per action, B's first chain of thought (lamp) is the one judged
    agree = Navigator(RuleBackend(nav=lambda p: [cot("D")] * 4, tfv=lambda *a: pytest.fail("no TFV")),
                      make_selector("tfv", K=4), config=NavigatorConfig(candidates="per-sample"))
    assert agree.decide(_contexts(line_world, agree))[0].skipped


# -- the request memo --------------------------------------------------------------

def test_memo_answers_repeated_requests_without_the_backend_and_survives_a_restart(tmp_path):
    inner = rule_backend()
    memo = MemoBackend(inner, tmp_path / "memo.jsonl")
    prompts = ["Observation: [A. stop, B. go forward to x]\nOutput:", "Observation: [A. stop, C. turn left to y]\nOutput:"]
    first = memo.generate(prompts, n=4, temperature=0.5, seed=3)
    calls = inner.usage.calls
    assert memo.generate(prompts[::-1], n=4, temperature=0.5, seed=3) == first[::-1]
    assert inner.usage.calls == calls and memo.hits == 2
    memo.generate(prompts, n=4, temperature=0.7, seed=3)  # other settings: asked again
    assert inner.usage.calls == calls + 1
    scored = memo.score(["Action: B."], [" True"])
    with open(tmp_path / "memo.jsonl", "a") as handle:
        handle.write('["torn')
    again = MemoBackend(rule_backend(), tmp_path / "memo.jsonl")
    assert again.generate(prompts, n=4, temperature=0.5, seed=3) == first and again.misses == 0
    calls = again.inner.usage.calls
    assert again.score(["Action: B."], [" True"]) == scored and again.inner.usage.calls == calls


# -- runs and the study ------------------------------------------------------------

def _data(line_world):
    graphs, observer = _world(line_world)
    return EvalData(line_world, load_episodes(line_world, "r2r", "val_seen"), graphs, observer, None)


def test_runs_record_the_teacher_and_a_controlled_run_is_never_mixed_with_a_model_run(line_world, tmp_path):
    data = _data(line_world)
    metrics = run_one(rule_backend(), data, EvalSettings(selector="dual", tfv="oracle:1", mev="oracle:1"), tmp_path / "r")
    assert metrics["verifiers"] == "tfv=oracle:1,mev=oracle:1"
    records = [json.loads(line) for line in (tmp_path / "r" / "results.jsonl").read_text().splitlines()]
    assert all(r["verifiers"] == metrics["verifiers"] and all("teacher" in s for s in r["steps"]) for r in records)
    verified = [s for r in records for s in r["steps"] if s["verified"]]
    assert verified and all(s["choice"] in s["teacher"] for s in verified
                            if any(c["letter"] in s["teacher"] for c in s["candidates"]))
    assert metrics["teacher"]["tfv_accuracy"] == 100.0 and metrics["teacher"]["mev_accuracy"] == 100.0
    assert metrics["teacher"]["verified_chose_teacher"] == metrics["teacher"]["candidate_recall"]
    with pytest.raises(ValueError, match="use another --out"):
        run_one(rule_backend(), data, EvalSettings(selector="dual", limit=1), tmp_path / "r")


def test_study_writes_its_rows_table_and_figure_and_resumes_from_the_memo(line_world, tmp_path):
    from dvvln.eval.study import study_verifiers

    data = _data(line_world)
    backend = rule_backend()
    result = study_verifiers(backend, data, EvalSettings(), tmp_path / "s", qualities=[0.5, 1.0],
                             temperatures=[0.2, 0.8], per_sample=True)
    names = [r["name"] for r in result["rows"]]
    assert names[:2] == ["greedy", "vote"] and "dual-oracle1" in names and "mev-oracle0.5" in names
    assert {"dual-model", "T0.8/vote", "T0.8/dual-oracle1", "T0.8/dual-oracle0.8", "per-sample/dual-model",
            "per-sample/dual-oracle0.8"} <= set(names)
    for row in result["rows"]:
        assert {"selector", "quality", "verifier", "SR", "SPL", "episodes", "SR_CI", "ceiling"} <= set(row)
        assert set(row["ceiling"]) == {"SR", "candidate_recall"}
    by = {r["name"]: r for r in result["rows"]}
    assert by["dual-oracle1"]["SR"] >= by["vote"]["SR"]
    assert by["dual-model"]["verifier"] == "model" and by["dual-model"]["teacher"]["tfv_accuracy"] is not None
    assert by["dual-oracle0.5"]["ceiling"]["SR"] == by["dual-oracle1"]["SR"]
    assert (tmp_path / "s" / "study.png").stat().st_size > 10_000
    assert "ceiling" in (tmp_path / "s" / "study.md").read_text()
    assert json.loads((tmp_path / "s" / "study.json").read_text())["rows"] == result["rows"]
    from dvvln.eval.report import build_report

    page = build_report(tmp_path / "s").read_text()
    assert "dual-oracle1 [tfv=oracle:1,mev=oracle:1]" in page and "T0.8/vote" in page
    assert by["per-sample/dual-model"]["teacher"]["candidates_per_verified"] > by["dual-model"]["teacher"]["candidates_per_verified"]
    calls = backend.usage.calls
    again = study_verifiers(backend, data, EvalSettings(), tmp_path / "s", qualities=[0.5, 1.0],
                            temperatures=[0.2, 0.8], per_sample=True)
    assert backend.usage.calls == calls and again["rows"] == result["rows"]


# -- entity extractors behind the one protocol --------------------------------------

@pytest.mark.parametrize("name", ["lexical", "spacy"])
def test_mev_masks_real_entities_with_each_extractor(line_world, name):
    """--entities spacy once handed the navigator's one string to a batch extractor, which
    read it character by character: MEV found no entity and masked nothing."""
    from dvvln.eval.setup import make_extractor

    seen = []
    backend = RuleBackend(nav=lambda p: [cot("B"), cot("C")],
                          mev=lambda letter, i, p: seen.append(p) or " sofa")
    settings = EvalSettings(selector="mev", entities=name, K=2, P=1)
    from dvvln.eval.setup import make_navigator

    nav = make_navigator(backend, settings)
    context = _contexts(line_world, nav)[0]
    assert "sofa" in context.entities and all(len(e) > 2 for e in context.entities)
    nav.decide([context])
    assert seen and all("[MASK]" in p and "sofa" not in p.split("Instruction:")[-1].split("\n")[0] for p in seen)
    with pytest.raises(TypeError, match="list of instructions"):
        make_extractor(name).extract("Walk past the sofa.")
    with pytest.raises(ValueError, match="unknown entity extractor"):
        EvalSettings(entities="nouns")


@pytest.mark.parametrize("field, value, message", [("K", 0, "--K must be >= 1"), ("P", -1, "--P must be >= 1"),
                                                   ("R", 0, "--R must be >= 1"), ("limit", 0, "--limit"),
                                                   ("selector", "bogus", "unknown selector"),
                                                   ("candidates", "each", "unknown candidate rule")])
def test_settings_refuse_bad_values_before_anything_loads(field, value, message):
    with pytest.raises(ValueError, match=message):
        EvalSettings(**{field: value})


def test_eval_refuses_a_bad_option_before_the_model_loads(line_world, tmp_path):
    from typer.testing import CliRunner

    from dvvln.cli import app

    for option in (["--K", "0"], ["--selector", "bogus"], ["--tfv", "oracle:2"]):
        result = CliRunner().invoke(app, ["eval", "--data", str(line_world), "--out", str(tmp_path / "x"),
                                          "--model", str(tmp_path / "no-such-model"), *option])
        assert result.exit_code == 2 and "Traceback" not in result.output and "no-such-model" not in result.output
        assert not (tmp_path / "x").exists()
