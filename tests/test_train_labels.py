"""CoT label construction along expert trajectories."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import pytest

from dvvln.agent import prompts
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.data_root import connectivity_dir
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder, option_index
from dvvln.train.entities import SpacyEntityExtractor, occurs_in, parse_entity_list
from dvvln.train.labels import LabelBuilder, LabelConfig, write_jsonl
from dvvln.train.replay import replay_episode
from dvvln.train.matching import LexicalMatcher, MiniLMMatcher, ViewRef, pick_entity

from tests.conftest import write_connectivity

NODES = {"A": (0.0, 0.0, 1.5), "B": (0.0, 2.0, 1.5), "C": (0.0, 4.0, 1.5), "D": (0.0, 6.0, 1.5), "E": (2.0, 2.0, 1.5)}
EDGES = [("A", "B"), ("B", "C"), ("C", "D"), ("B", "E")]


def _sectors(**by_sector: str) -> list[str]:
    out = ["a plain white wall"] * 8
    for key, text in by_sector.items():
        out[int(key[1:])] = text
    return out


@pytest.fixture
def caption_world(tmp_path: Path) -> Path:
    """A-B-C-D along +y, branch B-E along +x, with NavGPT summarized captions."""
    root = tmp_path / "world"
    write_connectivity(connectivity_dir(root), "scanA", NODES, EDGES)
    (connectivity_dir(root) / "scans.txt").write_text("scanA\n")
    captions = {
        "A": _sectors(s0="a hallway with a grey sofa"),
        "B": _sectors(s0="a kitchen with a table", s2="an office with a desk", s4="an entrance hall"),
        "C": _sectors(s0="a wooden door"),
        "D": _sectors(s0="a bedroom with a bed"),
        "E": _sectors(s6="a hall with a lamp"),
    }
    folder = root / "NavGPT" / "observations_list_summarized"
    folder.mkdir(parents=True)
    (folder / "scanA.json").write_text(json.dumps(captions))
    r2r = [
        {"scan": "scanA", "path_id": 1, "path": ["A", "B", "C", "D"], "heading": 0.0, "distance": 6.0,
         "instructions": ["Walk past the sofa, go through the kitchen and stop at the wooden door of the bedroom."]},
        {"scan": "scanA", "path_id": 2, "path": ["E", "B", "C"], "heading": 3 * math.pi / 2, "distance": 4.0,
         "instructions": ["Walk to the hall and turn right into the kitchen."]},
    ]
    (root / "R2R").mkdir()
    (root / "R2R" / "R2R_train.json").write_text(json.dumps(r2r))
    return root


@pytest.fixture(scope="module")
def spacy_extractor() -> SpacyEntityExtractor:
    return SpacyEntityExtractor()


def _builder(root: Path, extractor, matcher=None, config=None) -> LabelBuilder:
    return LabelBuilder(
        GraphStore(connectivity_dir(root)), ObservationBuilder(NavGPTCaptions(root, summarized=True)),
        extractor, matcher or LexicalMatcher(), config,
    )


def test_spacy_entities_drop_directions_and_determiners(spacy_extractor):
    found = spacy_extractor.extract([
        "Walk between the columns and make a sharp turn right. Stop on the landing to the left of the sofa.",
        "Walk past the refrigerator and dining table, then wait at the top of the stairs.",
    ])
    assert found[0] == ["columns", "landing", "sofa"]
    assert found[1] == ["refrigerator", "dining table", "stairs"]


def test_llm_entity_list_parsing_keeps_only_instruction_phrases():
    instruction = "Go past the sofa and stop by the bathroom door."
    assert parse_entity_list(" the sofa, bathroom door, television\nmore", instruction) == ["sofa", "bathroom door"]
    assert parse_entity_list("", instruction) == []
    assert occurs_in("bathroom  door", "the Bathroom door.") and not occurs_in("door", "doorway")


def test_pick_entity_breaks_ties_by_progress():
    entities = ["sofa", "kitchen", "door"]
    assert pick_entity(entities, [0.0, 0.0, 0.0], progress=0.0) == 0
    assert pick_entity(entities, [0.0, 0.0, 0.0], progress=1.0) == 2
    assert pick_entity(entities, [0.1, 0.9, 0.9], progress=1.0) == 2
    assert pick_entity(entities, [0.1, 0.9, 0.2], progress=1.0) == 1


def test_labels_follow_the_reference_path(caption_world, spacy_extractor):
    builder = _builder(caption_world, spacy_extractor)
    episodes = load_episodes(caption_world, "r2r", "train")
    records = list(builder.records(episodes))
    cot = {(r["episode_id"], r["step"]): r for r in records if r["task"] == "cot"}
    assert sorted(cot) == [("1_0", 0), ("1_0", 1), ("1_0", 2), ("1_0", 3), ("2_0", 0), ("2_0", 1), ("2_0", 2)]
    # geometry: at B facing -x (arrived from E), A is on the left, C on the right, E behind
    assert cot[("2_0", 1)]["gt_letter"] == "C"
    assert "C. turn right to <a kitchen with a table>" in cot[("2_0", 1)]["prompt"]
    assert [cot[("1_0", t)]["landmark"] for t in range(4)] == ["sofa", "kitchen", "wooden door", "bedroom"]
    assert cot[("1_0", 3)]["gt_letter"] == "A"
    assert cot[("1_0", 3)]["target"] == " Prediction: bedroom. View match: A supports the prediction. Action: A."
    assert "History: Step 1. go forward to <a hallway with a grey sofa>. Step 2. go forward to <a kitchen with a table>." in cot[("1_0", 2)]["prompt"]
    tasks = {r["task"] for r in records}
    assert tasks == {"pred", "vm", "act", "cot"}
    act = [r for r in records if r["task"] == "act" and r["episode_id"] == "2_0" and r["step"] == 1][0]
    assert act["target"] == " Action: C." and act["prompt"].splitlines()[0] != cot[("2_0", 1)]["prompt"].splitlines()[0]
    assert builder.stats.steps == 7 and builder.stats.skipped_episodes == 0


def test_straight_first_labels_letter_the_expert_move_by_turn_size(tmp_path, spacy_extractor):
    """At S facing north, L is a wide left turn (-80 deg) and R a slight right (+10
    deg): left-to-right letters L first, straight-first letters R first. The labels
    must follow, each naming its order."""
    root = tmp_path / "fork"
    nodes = {"S": (0.0, 0.0, 1.5), "L": (2 * math.sin(math.radians(-80)), 2 * math.cos(math.radians(-80)), 1.5),
             "R": (2 * math.sin(math.radians(10)), 2 * math.cos(math.radians(10)), 1.5)}
    write_connectivity(connectivity_dir(root), "scanF", nodes, [("S", "L"), ("S", "R")])
    (connectivity_dir(root) / "scans.txt").write_text("scanF\n")
    folder = root / "NavGPT" / "observations_list_summarized"
    folder.mkdir(parents=True)
    (folder / "scanF.json").write_text(json.dumps({"S": _sectors(s0="a kitchen with a sofa", s6="a bathroom"),
                                                  "R": _sectors(), "L": _sectors()}))
    (root / "R2R").mkdir()
    (root / "R2R" / "R2R_train.json").write_text(json.dumps([{
        "scan": "scanF", "path_id": 1, "path": ["S", "R"], "heading": 0.0, "distance": 2.0,
        "instructions": ["Walk ahead into the kitchen and stop by the sofa."]}]))
    episodes = load_episodes(root, "r2r", "train")
    by_order = {}
    for order in ("left-to-right", "straight-first"):
        builder = LabelBuilder(GraphStore(connectivity_dir(root)), ObservationBuilder(NavGPTCaptions(root), order=order),
                               spacy_extractor, LexicalMatcher())
        by_order[order] = [r for r in builder.records(episodes) if r["task"] == "cot" and r["step"] == 0][0]
    plain, straight = by_order["left-to-right"], by_order["straight-first"]
    assert prompts.prompt_observation_options(plain["prompt"]) == [
        "A. stop", "B. turn left to <a bathroom>", "C. go forward to <a kitchen with a sofa>"]
    assert prompts.prompt_observation_options(straight["prompt"]) == [
        "A. stop", "B. go forward to <a kitchen with a sofa>", "C. turn left to <a bathroom>"]
    assert (plain["gt_letter"], straight["gt_letter"]) == ("C", "B")
    assert straight["target"].endswith("Action: B.") and straight["directions"] == ["stop", "go forward", "turn left"]
    assert (plain["option_order"], straight["option_order"]) == ("left-to-right", "straight-first")
    assert (straight["captions"], straight["caption_words"]) == ("navgpt-summarized", 0)  # whole captions


def test_gt_letter_is_the_env_option_of_the_next_viewpoint(caption_world):
    graphs = GraphStore(connectivity_dir(caption_world))
    observations = ObservationBuilder(NavGPTCaptions(caption_world))
    episodes = load_episodes(caption_world, "r2r", "train")
    assert episodes
    for episode in episodes:
        steps = replay_episode(episode, graphs, observations)
        path = episode.reference_path
        assert len(path) >= 2 and len(steps) == len(path)  # one step per reference viewpoint, the last a stop
        for t, (observation, letter, history, view) in enumerate(steps):
            assert observation.viewpoint == path[t]
            if t + 1 < len(path):
                assert observation.option(letter).viewpoint == path[t + 1]
                assert len(history) == t
            else:
                assert letter == "A" and observation.option("A").is_stop


def test_verifier_records_are_an_explicit_option(caption_world, spacy_extractor):
    episodes = load_episodes(caption_world, "r2r", "train")
    plain = list(_builder(caption_world, spacy_extractor).records(episodes))
    assert not [r for r in plain if r["task"] in ("tfv", "mev")]
    config = LabelConfig(verifier=True, tfv_negatives=2, mev_entities=1, seed=3)
    records = list(_builder(caption_world, spacy_extractor, config=config).records(episodes))
    tfv = [r for r in records if r["task"] == "tfv"]
    mev = [r for r in records if r["task"] == "mev"]
    assert {r["target"] for r in tfv if r["label"]} == {" True"}
    assert {r["target"] for r in tfv if not r["label"]} == {" False"}
    for r in tfv:
        assert (r["candidate_letter"] == r["gt_letter"]) == r["label"]
        assert f"Action: {r['candidate_letter']}." in r["prompt"]
    assert len([r for r in tfv if r["label"]]) == 7
    for r in mev:
        assert "[MASK]" in r["prompt"] and r["target"] == " " + r["masked_entity"]
        assert r["masked_entity"] not in r["prompt"].split("Observation:")[0].lower()
    again = list(_builder(caption_world, spacy_extractor, config=config).records(episodes))
    assert again == records


def test_move_predictions_name_the_options_move_toward_the_landmark(caption_world, spacy_extractor):
    episodes = load_episodes(caption_world, "r2r", "train")
    landmark_form = LabelConfig(tasks=("pred", "cot"), verifier=True, tfv_negatives=2, mev_mask="landmark", seed=3)
    move_form = LabelConfig(tasks=("pred", "cot"), verifier=True, tfv_negatives=2, mev_mask="landmark", seed=3,
                            prediction="move")
    plain = list(_builder(caption_world, spacy_extractor, config=landmark_form).records(episodes))
    moved = list(_builder(caption_world, spacy_extractor, config=move_form).records(episodes))
    assert len(plain) == len(moved)
    cot = {(r["episode_id"], r["step"]): r for r in moved if r["task"] == "cot"}
    # at B facing -x the expert's C turns right (the geometry of the test above); at the goal A stops
    assert cot[("2_0", 1)]["target"].startswith(" Prediction: turn right to ")
    assert cot[("1_0", 3)]["target"] == " Prediction: stop at bedroom. View match: A supports the prediction. Action: A."
    assert cot[("1_0", 0)]["target"] == (" Prediction: go forward to sofa. View match: B supports the prediction."
                                         " Action: B.")
    def said(record: dict, letter: str) -> str:
        return "stop at" if letter == "A" else f"{record['directions'][option_index(letter)]} to"

    for before, after in zip(plain, moved):
        assert before["prompt"].split("Prediction:")[0] == after["prompt"].split("Prediction:")[0]
        if after["task"] in ("pred", "cot"):
            expected = before["target"].replace(" Prediction: ", f" Prediction: {said(after, after['gt_letter'])} ", 1)
            assert after["target"] == expected
        elif after["task"] == "tfv":
            letter = after["candidate_letter"]
            assert f"Prediction: {said(after, letter)} " in after["prompt"] and f"Action: {letter}." in after["prompt"]
            assert after["target"] == before["target"]
        else:  # mev: the prompt's candidate and the target stay the entity
            assert after["target"] == before["target"] and after["prompt"] == before["prompt"]
    with pytest.raises(ValueError, match="prediction"):
        LabelConfig(prediction="direction")


def test_adjacent_tfv_negatives_are_the_options_lettered_next_to_the_expert(caption_world, spacy_extractor):
    episodes = load_episodes(caption_world, "r2r", "train")
    config = LabelConfig(verifier=True, tfv_negatives=2, tfv_negative_pick="adjacent", seed=3)
    records = list(_builder(caption_world, spacy_extractor, config=config).records(episodes))
    cot = {(r["episode_id"], r["step"]): r for r in records if r["task"] == "cot"}
    wrong: dict[tuple, list[str]] = {}
    for r in records:
        if r["task"] == "tfv" and not r["label"]:
            wrong.setdefault((r["episode_id"], r["step"]), []).append(r["candidate_letter"])
    assert set(wrong) == set(cot)
    seen_middle = False
    for key, step in cot.items():
        letters = [line.split(".")[0] for line in prompts.prompt_observation_options(step["prompt"])]
        expert = letters.index(step["gt_letter"])
        by_distance = sorted((l for l in letters if l != step["gt_letter"]),
                             key=lambda l: (abs(letters.index(l) - expert), letters.index(l)))
        assert wrong[key] == by_distance[:2]
        if step["gt_letter"] == "A":
            assert wrong[key][0] == "B"
        elif expert + 1 < len(letters):
            seen_middle = True
            assert wrong[key] == [letters[expert - 1], letters[expert + 1]]
    assert seen_middle
    # random picks differ somewhere, and the same seed gives the same records
    plain = LabelConfig(verifier=True, tfv_negatives=2, seed=3)
    random_wrong = [(r["episode_id"], r["step"], r["candidate_letter"])
                    for r in _builder(caption_world, spacy_extractor, config=plain).records(episodes)
                    if r["task"] == "tfv" and not r["label"]]
    assert random_wrong != [(k[0], k[1], l) for k, ls in wrong.items() for l in ls]
    assert list(_builder(caption_world, spacy_extractor, config=config).records(episodes)) == records
    with pytest.raises(ValueError, match="tfv_negative_pick"):
        LabelConfig(verifier=True, tfv_negative_pick="nearest")


def test_landmark_mev_records_mask_the_step_landmark_with_wrong_actions(caption_world, spacy_extractor):
    episodes = load_episodes(caption_world, "r2r", "train")
    config = LabelConfig(verifier=True, tfv_negatives=2, mev_mask="landmark", seed=3)
    records = list(_builder(caption_world, spacy_extractor, config=config).records(episodes))
    cot = {(r["episode_id"], r["step"]): r for r in records if r["task"] == "cot"}
    tfv_wrong = {(r["episode_id"], r["step"], r["candidate_letter"]) for r in records if r["task"] == "tfv" and not r["label"]}
    mev = [r for r in records if r["task"] == "mev"]
    positives = [r for r in mev if r["label"]]
    negatives = [r for r in mev if not r["label"]]
    assert len(positives) == 7 and negatives
    for r in positives:
        step = cot[(r["episode_id"], r["step"])]
        assert r["masked_entity"] == step["landmark"] and r["candidate_letter"] == step["gt_letter"]
        assert r["target"] == " " + step["landmark"]
    for r in negatives:
        assert (r["episode_id"], r["step"], r["candidate_letter"]) in tfv_wrong
        assert r["candidate_letter"] != r["gt_letter"] and f"Action taken: {r['candidate_letter']}." in r["prompt"]
        assert r["masked_entity"] == cot[(r["episode_id"], r["step"])]["landmark"]
    # a wrong action names what its own view shows, never the landmark itself, never for stop
    assert all(r["target"] != " " + r["masked_entity"] for r in negatives)
    assert all(r["candidate_letter"] != "A" for r in negatives)
    with pytest.raises(ValueError, match="mev_mask"):
        LabelConfig(verifier=True, mev_mask="nearest")


def test_write_jsonl_is_atomic_and_readable(tmp_path):
    path = tmp_path / "out" / "labels.jsonl"
    assert write_jsonl([{"task": "act", "prompt": "p", "target": " t"}], path) == 1
    with pytest.raises(RuntimeError):
        def broken():
            yield {"task": "act", "prompt": "p2", "target": " t"}
            raise RuntimeError("interrupted")

        write_jsonl(broken(), path)
    assert [json.loads(line)["prompt"] for line in path.read_text().splitlines()] == ["p"]
    assert [p.name for p in path.parent.iterdir()] == ["labels.jsonl"]


def test_minilm_matcher_prefers_the_semantically_closest_entity():
    matcher = MiniLMMatcher()
    view = ViewRef("s", "v", 0.0, 0.0, "a bathroom with a white sink and a toilet")
    scores = matcher.scores([(["sofa", "bathroom sink", "staircase"], view)])[0]
    assert max(range(3), key=scores.__getitem__) == 1
    assert matcher.scores([(["sofa"], ViewRef("s", "v", 0.0, 0.0, None))]) == [[0.0]]


@pytest.mark.realdata
def test_labels_on_real_r2r_train_slice(real_data, spacy_extractor):
    episodes = load_episodes(real_data, "r2r", "train")[:24]
    graphs = GraphStore(connectivity_dir(real_data))
    builder = LabelBuilder(graphs, ObservationBuilder(NavGPTCaptions(real_data)), spacy_extractor, LexicalMatcher(),
                           LabelConfig(tasks=("cot",)))
    records = [r for r in builder.records(episodes)]
    assert builder.stats.skipped_episodes == 0
    by_id = {e.episode_id: e for e in episodes}
    assert len(records) == sum(len(e.reference_path) for e in episodes)
    instruction_landmarks = 0
    for record in records:
        episode = by_id[record["episode_id"]]
        if record["landmark_source"] == "instruction":
            assert occurs_in(record["landmark"], episode.instruction)
            instruction_landmarks += 1
        # independent replay: heading after each move is the move's own heading
        graph = graphs.get(episode.scan)
        heading = episode.start_heading
        for a, b in zip(episode.reference_path[: record["step"]], episode.reference_path[1 : record["step"] + 1]):
            heading = graph.heading_elevation(a, b)[0]
        t = record["step"]
        observation = ObservationBuilder(NavGPTCaptions(real_data)).observe(graph, episode.reference_path[t], heading)
        if t + 1 < len(episode.reference_path):
            expected = observation.option_for_viewpoint(episode.reference_path[t + 1]).letter
        else:
            expected = "A"
        assert record["gt_letter"] == expected
        assert record["target"] == prompts.cot_target(record["landmark"], expected)
        assert observation.text()[1:-1] in record["prompt"]
    assert instruction_landmarks >= 0.9 * len(records)


@pytest.mark.realdata
def test_caption_signal_finds_each_options_navgpt_objects_on_real_r2r(real_data, spacy_extractor):
    import importlib.util

    from dvvln.env.captions import NavGPTObjects

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "caption_signal.py"
    spec = importlib.util.spec_from_file_location("caption_signal", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    episodes = load_episodes(real_data, "r2r", "train-holdout")[:12]
    graphs = GraphStore(connectivity_dir(real_data))
    builder = LabelBuilder(graphs, ObservationBuilder(NavGPTCaptions(real_data, summarized=True)), spacy_extractor,
                           LexicalMatcher(), LabelConfig(tasks=("cot",)))
    records = list(builder.records(episodes))
    found = module.option_objects(records, real_data, "train-holdout")
    assert set(found) == {(r["episode_id"], r["step"]) for r in records}
    objects, by_id = NavGPTObjects(real_data), {e.episode_id: e for e in episodes}
    for record in records:
        # independent replay: the heading after each move is the move's own heading
        episode = by_id[record["episode_id"]]
        graph = graphs.get(episode.scan)
        heading = episode.start_heading
        for a, b in zip(episode.reference_path[: record["step"]], episode.reference_path[1 : record["step"] + 1]):
            heading = graph.heading_elevation(a, b)[0]
        observation = ObservationBuilder(NavGPTCaptions(real_data), order=record["option_order"]).observe(
            graph, episode.reference_path[record["step"]], heading)
        assert found[(record["episode_id"], record["step"])] == {
            o.letter: objects.objects(episode.scan, observation.viewpoint, o.heading)
            for o in observation.options if o.letter != "A"}
    assert any(names for options in found.values() for names in options.values())
    report = module.signal(records, found)
    assert 0.0 <= report["objects_overlap_rule_move_accuracy"] <= 1.0
    assert report["turn"]["expert_option_has_objects"] is not None
    moved = [dict(records[0], directions=["stop"] + ["go up"] * (len(records[0]["directions"]) - 1))]
    with pytest.raises(ValueError, match="the replayed options"):
        module.option_objects(moved, real_data, "train-holdout")
    with pytest.raises(ValueError, match="episode nowhere: not in the train-holdout split"):
        module.option_objects([dict(records[0], episode_id="nowhere")], real_data, "train-holdout")


def test_llm_extractor_runs_through_a_real_backend_and_falls_back(tmp_path, spacy_extractor):
    import torch

    from dvvln.llm.loading import load_causal_lm
    from dvvln.llm.hf import HFBackend
    from dvvln.llm.tiny import build_tiny_llama
    from dvvln.train.entities import LLMEntityExtractor

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, tokenizer = load_causal_lm(str(build_tiny_llama(tmp_path / "model", seed=0)))
        backend = HFBackend.from_model(model, tokenizer)
        instructions = ["Walk past the sofa and stop at the bathroom door.", "Go up the stairs to the bedroom."]
        found = LLMEntityExtractor(backend, max_new_tokens=12).extract(instructions)
        with_fallback = LLMEntityExtractor(backend, max_new_tokens=12, fallback=spacy_extractor).extract(instructions)
    finally:
        torch.set_num_threads(previous)
    assert all(occurs_in(e, text) for entities, text in zip(found, instructions) for e in entities)
    expected = spacy_extractor.extract(instructions)
    # an untrained model names nothing usable, so every list comes from the fallback
    for mine, theirs, spacy in zip(found, with_fallback, expected):
        assert theirs == (mine or spacy)
    assert backend.usage.prompts >= 4


def test_clip_matcher_uses_the_image_scorer_and_falls_back_without_images():
    from dvvln.train.matching import ClipMatcher

    seen = []

    def scorer(entities, view):
        """Stands in for CLIP: views with a viewpoint named 'img*' have images."""
        seen.append(view.viewpoint)
        if not view.viewpoint.startswith("img"):
            return None
        return [float(len(e)) for e in entities]

    matcher = ClipMatcher(scorer, fallback=LexicalMatcher())
    with_image = ViewRef("s", "img1", 0.0, 0.0, "a sofa")
    without = ViewRef("s", "vp2", 0.0, 0.0, "a sofa")
    scores = matcher.scores([(["sofa", "bathroom door"], with_image), (["sofa", "bathroom door"], without)])
    assert scores[0] == [4.0, 13.0]
    assert scores[1] == LexicalMatcher().scores([(["sofa", "bathroom door"], without)])[0]
    assert seen == ["img1", "vp2"]
    with pytest.raises(FileNotFoundError, match="no image"):
        ClipMatcher(scorer).scores([(["sofa"], without)])


def test_off_path_labels_follow_the_teacher_after_a_seeded_wrong_move(caption_world, spacy_extractor):
    from dvvln.env.teacher import Teacher

    episodes = load_episodes(caption_world, "r2r", "train")
    plain = list(_builder(caption_world, spacy_extractor).records(episodes))
    builder = _builder(caption_world, spacy_extractor, config=LabelConfig(off_path=4, off_path_follow=2, seed=1))
    records = list(builder.records(episodes))
    on_path = [r for r in records if not r.get("off_path")]
    assert on_path == plain  # the expert states are untouched
    off = [r for r in records if r.get("off_path") and r["task"] == "cot"]
    assert off and builder.stats.off_path_steps == len(off)
    graphs = GraphStore(connectivity_dir(caption_world))
    observer = ObservationBuilder(NavGPTCaptions(caption_world, summarized=True))
    by_id = {e.episode_id: e for e in episodes}
    reference = {e.episode_id: set(e.reference_path) for e in episodes}
    left_the_path = 0
    for record in off:
        episode = by_id[record["episode_id"]]
        left_the_path += record["viewpoint"] not in reference[episode.episode_id]
        # the label is a teacher action at the recorded state (rebuilt from the prompt's options)
        graph = graphs.get(episode.scan)
        candidates = [observer.observe(graph, record["viewpoint"], h / 8 * 2 * math.pi) for h in range(8)]
        observation = next(o for o in candidates if all(o.text in record["prompt"] for o in o.options))
        assert record["gt_letter"] in Teacher().letters(graph, episode, observation)
        assert record["target"].startswith(" Prediction: ") and record["deviation"] in range(4)
    assert left_the_path > 0
    again = list(_builder(caption_world, spacy_extractor, config=LabelConfig(off_path=4, off_path_follow=2, seed=1))
                 .records(episodes))
    assert again == records
    with pytest.raises(ValueError, match="off_path"):
        LabelConfig(off_path=-1)


def test_training_mix_can_leave_out_the_off_path_states(caption_world, spacy_extractor, tmp_path):
    import subprocess
    import sys

    episodes = load_episodes(caption_world, "r2r", "train")
    config = LabelConfig(off_path=4, off_path_follow=2, seed=1, verifier=True)
    labels = tmp_path / "labels.jsonl"
    write_jsonl(_builder(caption_world, spacy_extractor, config=config).records(episodes), labels)
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "make_training_mix.py"

    def mix(*flags: str) -> list[dict]:
        out = tmp_path / ("mix" + "".join(flags).replace("-", "_"))
        subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels), "--out", str(out),
                        "--whole-steps", "1000", "--seed", "3", *flags], check=True, capture_output=True)
        return [json.loads(line) for line in open(f"{out}_train_mix.jsonl")]

    every, on_path = mix(), mix("--on-path-only")
    assert any(r.get("off_path") for r in every)
    assert on_path and not any(r.get("off_path") for r in on_path)
    key = lambda r: json.dumps(r, sort_keys=True)  # noqa: E731
    assert sorted(map(key, on_path)) == sorted(key(r) for r in every if not r.get("off_path"))


def _step_records(episode: str, step: int, expert: str, landmark: str, captions: list[str]) -> list[dict]:
    listed = ", ".join(["A. stop"] + [f"{chr(66 + i)}. go somewhere to <{c}>" for i, c in enumerate(captions)])
    prompt = f"Input: Instruction: Go. Observation: [{listed}] History: none.\nOutput:"
    base = {"episode_id": episode, "step": step, "gt_letter": expert, "forward": "B", "landmark": landmark,
            "prompt": prompt}
    return [{**base, "task": "cot", "target": f" Action: {expert}."},
            {**base, "task": "tfv", "target": " True", "prompt": prompt + " Is it? Answer:"}]


def test_overlap_rule_and_the_mix_that_keeps_only_the_moves_it_takes(tmp_path):
    import subprocess
    import sys

    from dvvln.train.matching import overlap_agrees, overlap_letter

    captions = {"B": "a kitchen with a sink", "C": "a hallway with mirrors", "D": "a bedroom with a mirror"}
    assert overlap_letter("the mirror", captions, "B") == "C"  # a tie of C and D goes to the first letter
    assert overlap_letter("a sofa", captions, "B") == "B"  # no overlap anywhere: the forward rule
    assert overlap_letter("the kitchen sink", captions, "B") == "B"
    [agreeing, _] = _step_records("1", 0, "C", "mirror", ["a kitchen", "a mirror"])
    [disagreeing, _] = _step_records("1", 1, "B", "mirror", ["a kitchen", "a mirror"])
    [silent_turn, _] = _step_records("1", 2, "C", "sofa", ["a kitchen", "a mirror"])
    [stop, _] = _step_records("1", 3, "A", "door", ["a door"])
    assert overlap_agrees(agreeing) is True
    assert overlap_agrees(disagreeing) is False  # the caption points at C, the expert goes on
    assert overlap_agrees(silent_turn) is False  # nothing points at C: the rule goes forward
    assert overlap_agrees(stop) is None and overlap_agrees({"gt_letter": "B"}) is None

    # 40 episodes of four steps: an agreeing move, a disagreeing move, two silent
    # forward moves (agreeing), and a stop; a quarter of the moves disagree
    records = []
    for e in range(40):
        records += _step_records(str(e), 0, "C", "mirror", ["a kitchen", "a mirror"])
        records += _step_records(str(e), 1, "B", "mirror", ["a kitchen", "a mirror"])
        records += _step_records(str(e), 2, "B", "sofa", ["a kitchen", "a mirror"])
        records += _step_records(str(e), 3, "B", "sofa", ["a hall"])
        records += _step_records(str(e), 4, "A", "door", ["a door"])
    labels = tmp_path / "labels.jsonl"
    write_jsonl(records, labels)
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "make_training_mix.py"
    out = tmp_path / "agree"
    subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels), "--out", str(out),
                    "--whole-steps", "1000", "--tasks", "cot,tfv", "--seed", "3", "--overlap-agrees-only"],
                   check=True, capture_output=True)
    mix = [json.loads(line) for line in open(f"{out}_train_mix.jsonl")]
    steps = {(r["episode_id"], r["step"]) for r in mix}
    assert not any(step == 1 for _, step in steps)  # every disagreeing move is left out, with its tfv record
    assert sum(step in (0, 2, 3) for _, step in steps) == 120  # every agreeing move is kept
    assert sum(step == 4 for _, step in steps) == 30  # the stops thinned to three quarters, as the moves
    assert len(mix) == 2 * len(steps)  # a step's records go or stay together

    # a record without the fields of its state is an error that names the file, the record and the field
    write_jsonl(records[:3] + [{k: v for k, v in records[3].items() if k != "step"}], labels)
    failed = subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels), "--out", str(out),
                             "--whole-steps", "10"], capture_output=True, text=True)
    assert failed.returncode != 0 and f"{labels} record 4: no field 'step'" in failed.stderr


def _cue_record(episode: str, step: int, expert: str, instruction: str, history: list[str], directions: list[str],
                order: str = "straight-first") -> dict:
    options = [f"{chr(65 + i)}. {d}" + ("" if i == 0 else f" to <room {i}>") for i, d in enumerate(directions)]
    prompt = prompts.build_navigation_prompt(instruction, options, history)  # with the in-context example
    return {"task": "cot", "episode_id": episode, "step": step, "gt_letter": expert, "forward": "B",
            "directions": directions, "option_order": order, "landmark": "room", "prompt": prompt, "target": " x"}


def test_cue_rule_on_label_records_and_the_mix_of_the_moves_it_takes(tmp_path):
    import subprocess
    import sys

    from dvvln.train.matching import cue_agrees, cue_letter

    turn = ["stop", "go forward", "turn left", "turn right", "turn left"]
    walk = "Walk ahead, turn left at the sofa, then turn right and stop."
    first = _cue_record("1", 0, "B", walk, [], turn)
    # the query's instruction and History, not the in-context example's
    assert prompts.prompt_instruction(first["prompt"]) == walk
    later = _cue_record("1", 2, "D", walk, ["go forward to <a hall>", "turn left to <a sofa on the right>"], turn)
    assert prompts.prompt_history_directions(later["prompt"]) == ["go forward", "turn left"]
    assert cue_letter(first) == "C"  # the next word is left: the first (least turning) left move
    assert cue_letter(later) == "D"  # left is used up by the History's second move; right is next
    used_up = _cue_record("1", 3, "B", walk, ["turn left to <a>", "turn right to <b>"], turn)
    assert cue_letter(used_up) == "B"  # no words left: the forward rule
    ahead = _cue_record("1", 0, "B", "Go left.", [], ["stop", "turn left", "turn left"])
    assert cue_letter(ahead) == "B"  # the forward rule's move has the word's direction
    assert cue_agrees(first) is False and cue_agrees(later) is True and cue_agrees(dict(first, gt_letter="A")) is None
    with pytest.raises(ValueError, match="straight-first"):
        cue_letter(dict(first, option_order="left-to-right"))

    # 40 episodes: a move the rule takes (step 0, C), one it does not (step 1, B where the
    # rule says C), and a stop; half of the moves disagree, so half of the stops go
    records = []
    for e in range(40):
        records += [_cue_record(str(e), 0, "C", walk, [], turn),
                    _cue_record(str(e), 1, "B", walk, ["go forward to <a>"], turn),
                    _cue_record(str(e), 2, "A", walk, ["go forward to <a>", "go forward to <b>"], turn)]
    labels, out = tmp_path / "labels.jsonl", tmp_path / "cue"
    write_jsonl(records, labels)
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "make_training_mix.py"
    subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels), "--out", str(out),
                    "--whole-steps", "1000", "--tasks", "cot", "--seed", "3", "--cue-agrees-only"],
                   check=True, capture_output=True)
    mix = [json.loads(line) for line in open(f"{out}_train_mix.jsonl")]
    assert sorted({r["step"] for r in mix}) == [0, 2]
    assert sum(r["step"] == 0 for r in mix) == 40 and sum(r["step"] == 2 for r in mix) == 20
    # at most half a forward move (step 1, B) per turn (step 0, C): 20 of the 40 forward
    # moves stay, and the stops fall by the share of moves dropped, 40 * 60 / 80
    balanced = []
    for run in range(2):
        subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels),
                        "--out", str(out), "--whole-steps", "1000", "--tasks", "cot", "--seed", "3",
                        "--forward-per-turn", "0.5"], check=True, capture_output=True)
        balanced.append(open(f"{out}_train_mix.jsonl").read())
    assert balanced[0] == balanced[1]  # seeded
    steps = Counter(json.loads(line)["step"] for line in balanced[0].splitlines())
    assert steps == {0: 40, 1: 20, 2: 30}
    negative = subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels),
                               "--out", str(out), "--forward-per-turn", "-1"], capture_output=True, text=True)
    assert negative.returncode != 0 and "--forward-per-turn must be >= 0" in negative.stderr
    both = subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels), "--out", str(out),
                           "--whole-steps", "10", "--cue-agrees-only", "--overlap-agrees-only"],
                          capture_output=True, text=True)
    assert both.returncode != 0 and "choose one rule" in both.stderr

    # the twin of the cue mix from labels lettered otherwise: the same steps, in the same order
    twin_labels, twin = tmp_path / "shuffled.jsonl", tmp_path / "twin"
    write_jsonl([dict(r, option_order="shuffled", prompt=r["prompt"] + " ") for r in records], twin_labels)
    subprocess.run([sys.executable, str(script), "--train", str(twin_labels), "--val", str(twin_labels),
                    "--out", str(twin), "--whole-steps", "1000", "--tasks", "cot", "--seed", "3",
                    "--steps-of", f"{out}_train_mix.jsonl"], check=True, capture_output=True)
    source = [json.loads(line) for line in balanced[0].splitlines()]
    twins = [json.loads(line) for line in open(f"{twin}_train_mix.jsonl")]
    assert [(r["episode_id"], r["step"]) for r in twins] == [(r["episode_id"], r["step"]) for r in source]
    assert {r["option_order"] for r in twins} == {"shuffled"}
    write_jsonl(records[:30], twin_labels)  # ten episodes only: the others' steps are missing
    short = subprocess.run([sys.executable, str(script), "--train", str(twin_labels), "--val", str(twin_labels),
                            "--out", str(twin), "--whole-steps", "1000", "--steps-of", f"{out}_train_mix.jsonl"],
                           capture_output=True, text=True)
    assert short.returncode != 0 and "steps have no record in" in short.stderr
    rules = subprocess.run([sys.executable, str(script), "--train", str(labels), "--val", str(labels), "--out", str(twin),
                            "--steps-of", f"{out}_train_mix.jsonl", "--cue-agrees-only"], capture_output=True, text=True)
    assert rules.returncode != 0 and "--steps-of takes its steps" in rules.stderr
