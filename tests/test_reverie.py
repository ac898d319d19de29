"""REVERIE: goal-oriented instructions through the entity extractors and MEV, the
benchmark's metrics (object success, SPL), and the commands end to end on real files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dvvln.agent.entities import LexicalEntityExtractor
from dvvln.agent.prompts import MASK_TOKEN, build_mev_prompt
from dvvln.agent.verification import DecisionContext, MaskedEntityVerifier
from dvvln.cli import app
from dvvln.env.datasets import MAX_STEPS, load_reverie
from dvvln.env.graph import GraphStore
from dvvln.env.objects import BBoxIndex
from dvvln.env.observations import Observation, Option
from dvvln.env.submission import score_predictions

# (instruction, goal object, room): each extractor must return a phrase naming each
HAND_WRITTEN = [
    ("Go to the bedroom and bring the pillow on the bed", "pillow", "bedroom"),
    ("Bring me the pillow on the bed in the bedroom", "pillow", "bedroom"),
    ("Go to the office and empty the trash can", "trash can", "office"),
    ("Go to first level gym and turn on the tv", "tv", "gym"),
    ("Go to the second floor hall bathroom and bring me the container that's sitting on the counter", "container",
     "bathroom"),
    ("Go to the kitchen on level 2 and water the plant next to the sink", "plant", "kitchen"),
    ("Go to the foyer on level 1 and pull out the coffee table further from the chair", "coffee table", "foyer"),
    ("Clean the mirror in the bathroom on the upper level", "mirror", "bathroom"),
    ("Go to the lounge with 3 chairs 2 couches and grab the lamp", "lamp", "lounge"),
]

# real REVERIE v1 val_seen instructions, by record id and instruction index
REAL = [
    ("1357_66", 0, "coffee table", "entryway"), ("5200_238", 0, "decoration", "bedroom"),
    ("2329_464", 0, "bathtub", "bathroom"), ("4395_491", 0, "countertop", "bathroom"),
    ("4395_501", 0, "towel", "bathroom"), ("793_937", 0, "picture", "bedroom"),
    ("251_222", 0, "pillow", "living room"), ("5751_263", 0, "chair", "meeting room"),
    ("519_99", 0, "bench", "bedroom"), ("7047_455", 0, "chair", "office"),
    ("851_328", 0, "tv", "bedroom"), ("714_302", 0, "tissue paper", "bathroom"),
    ("6047_29", 0, "cushion", "altar"), ("2302_109", 0, "picture", "gym"),
    ("1883_61", 0, "box", "closet"), ("4784_751", 0, "clothes", "closet"),
    ("4774_267", 0, "pillow", "meeting room"),
]

NOT_LANDMARKS = {"bring", "clean", "grab", "pull", "pick", "wipe", "empty", "level", "floor", "me"}


@pytest.fixture(scope="module")
def extractors():
    from dvvln.train.entities import SpacyEntityExtractor

    return {"lexical": LexicalEntityExtractor(), "spacy": SpacyEntityExtractor()}


def names(phrases: list[str], target: str) -> list[str]:
    """The phrases that name ``target``: the target itself or it with modifiers in front."""
    return [p for p in phrases if p == target or p.endswith(" " + target)]


def real_instructions(root: Path) -> list[tuple[str, str, str]]:
    records = {r["id"]: r for r in json.loads((root / "REVERIE" / "REVERIE_val_seen.json").read_text())}
    return [(records[rid]["instructions"][j], obj, room) for rid, j, obj, room in REAL]


def check_extractor(extractor, cases) -> None:
    found = extractor.extract([text for text, _, _ in cases])
    for (text, obj, room), phrases in zip(cases, found):
        assert names(phrases, obj), (extractor.name, text, phrases)
        assert names(phrases, room), (extractor.name, text, phrases)
        assert not NOT_LANDMARKS & set(phrases), (extractor.name, text, phrases)
        check_mev_masks(text, phrases, [obj, room])


def check_mev_masks(instruction: str, entities: list[str], targets: list[str]) -> None:
    """Over an episode's steps MEV's sliding window masks every entity, the goal object
    and room included, and the prompt shows [MASK] where the phrase was."""
    options = [Option("A", None, "stop", "stop here"), Option("B", "vp", "forward", "a hallway")]
    observation = Observation("scan", "vp", 0.0, options)
    verifier = MaskedEntityVerifier(entities=1)
    masked: dict[str, str] = {}
    for step in range(MAX_STEPS["reverie"]):
        context = DecisionContext("ep", step, instruction, observation, [], entities=list(entities))
        masked.update(verifier.masked(context))
    for target in targets:
        phrase = names(entities, target)[0]
        assert phrase in masked, (instruction, phrase, sorted(masked))
        prompt = build_mev_prompt(masked[phrase], [o.text for o in options], [], "B. forward")
        assert MASK_TOKEN in prompt
        assert masked[phrase].lower().count(phrase) == " ".join(instruction.split()).lower().count(phrase) - 1


@pytest.mark.parametrize("name", ["lexical", "spacy"])
def test_extractors_find_goal_object_and_room_in_hand_written(extractors, name):
    check_extractor(extractors[name], HAND_WRITTEN)


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["lexical", "spacy"])
def test_extractors_find_goal_object_and_room_in_real_reverie(extractors, name, real_data):
    check_extractor(extractors[name], real_instructions(real_data))


def test_lexical_keeps_r2r_landmarks():
    found = LexicalEntityExtractor().extract([
        "Walk into the sitting room and stop by the water fountain on the wood floor.",
        "Go up to the second floor and wait by the open door.",
    ])
    assert found == [["sitting room", "water fountain", "wood floor"], ["open door"]]


# -- metrics on a hand-built graph: A-B-C-D along a line (2 m apart), branch B-E -----------

def reverie_root(line_world: Path) -> Path:
    """line_world plus a REVERIE split: route A-B-C-D, object 5 visible from B and D and
    listed without a box at C (not visible there)."""
    folder = line_world / "REVERIE"
    (folder / "BBox").mkdir(parents=True)
    record = {"id": "7_5", "scan": "scanA", "path_id": 7, "objId": 5, "path": ["A", "B", "C", "D"], "heading": 0.0,
              "distance": 6.0, "instructions": ["Go to the hall and bring me the lamp"]}
    (folder / "REVERIE_val_seen.json").write_text(json.dumps([record]))
    boxes = {"B": [1], "C": [], "D": [2]}
    for vp, visible in boxes.items():
        entry = {"5": {"name": "lamp", "visible_pos": visible, "bbox2d": [[0, 0, 10, 10]] * len(visible)}}
        (folder / "BBox" / f"scanA_{vp}.json").write_text(json.dumps({vp: entry}))
    return line_world


def test_object_success_needs_a_box(line_world):
    bbox = BBoxIndex(reverie_root(line_world) / "REVERIE" / "BBox")
    assert bbox.object_ids("scanA", "C") == {"5"} and bbox.visible_object_ids("scanA", "C") == set()
    assert [bbox.holds("scanA", vp, "5") for vp in "ABCDE"] == [False, True, False, True, False]
    assert bbox.goal_viewpoints("scanA", "ABCDE", "5") == ["B", "D"]


def test_spl_uses_the_reference_end_as_the_official_evaluation(line_world):
    root = reverie_root(line_world)
    episodes = load_reverie(root / "REVERIE" / "REVERIE_val_seen.json")
    graphs = GraphStore(root / "matterport" / "connectivity")
    bbox = BBoxIndex(root / "REVERIE" / "BBox")
    trajectories = {
        "to D": ["A", "B", "C", "D"],  # success at the reference end
        "to B": ["A", "B"],  # success at the nearest viewpoint that sees the lamp
        "detour": ["A", "B", "E", "B", "C", "D"],
        "at C": ["A", "B", "C"],  # the lamp is listed at C but has no box: no success
    }
    scores = {}
    for name, path in trajectories.items():
        (score,), _ = score_predictions({episodes[0].episode_id: path}, episodes, graphs, bbox, partial=True,
                                        bootstrap=0)
        scores[name] = score
    # official: shortest = d(A, D) = 6 m, the reference path's end
    assert scores["to D"].SR == 1 and scores["to D"].SPL == pytest.approx(1.0)
    assert scores["to B"].SR == 1 and scores["to B"].SPL == pytest.approx(1.0)
    assert scores["detour"].SPL == pytest.approx(6.0 / 10.0)
    assert (scores["at C"].SR, scores["at C"].OSR, scores["at C"].SPL) == (0.0, 1.0, 0.0)
    # the nearest-goal definition would give d(A, B) / TL: 2/6 and 2/10, not what is scored
    nearest = min(graphs.get("scanA").distance("A", v) for v in bbox.goal_viewpoints("scanA", "ABCDE", "5"))
    assert nearest == pytest.approx(2.0)
    assert scores["to D"].SPL != pytest.approx(nearest / scores["to D"].TL)
    assert scores["detour"].TL == pytest.approx(10.0) and scores["to B"].NE == pytest.approx(4.0)


# -- the commands on real REVERIE files, both versions -------------------------------------

def reverie_file(root: Path, version: str) -> Path:
    return root / "REVERIE" / ("data_v2" if version == "v2" else "") / "REVERIE_val_seen.json"


@pytest.mark.realdata
@pytest.mark.parametrize("version", ["v1", "v2"])
def test_ablate_and_score_on_real_reverie(real_data, tiny_llama, tmp_path, version, one_thread):
    annotations = reverie_file(real_data, version)
    out = tmp_path / "abl"
    args = ["ablate", "--data", str(real_data), "--dataset", "reverie", "--split", "val_seen", "--annotations",
            str(annotations), "--limit", "2", "--model", str(tiny_llama), "--modes", "greedy,vote,tfv,mev,dual",
            "--K", "2", "--P", "2", "--R", "1", "--max-new-tokens", "6", "--out", str(out), "-q"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "ablation.json").read_text())["rows"]
    assert [r["mode"] for r in rows] == ["greedy", "vote", "tfv", "mev", "dual"]
    assert all(r["episodes"] == 2 and r["SR_CI"] is not None for r in rows)
    scored = CliRunner().invoke(app, ["score", "--connectivity", str(real_data / "matterport" / "connectivity"),
                                      "--annotations", str(annotations), "--preds", str(out / "dual" / "submission.json"),
                                      "--dataset", "reverie", "--partial", "--json", "--bootstrap", "50"])
    assert scored.exit_code == 0, scored.output
    metrics = json.loads(scored.output.strip().splitlines()[-1])
    dual = json.loads((out / "dual" / "metrics.json").read_text())
    assert metrics["episodes"] == 2
    for key in ("SR", "OSR", "SPL", "TL"):
        assert metrics[key] == pytest.approx(dual[key]) and len(metrics["CI"][key]) == 2


@pytest.mark.realdata
@pytest.mark.parametrize("version", ["v1", "v2"])
def test_eval_then_score_on_real_reverie(real_data, tiny_llama, tmp_path, version, one_thread):
    """The documented pair: `dvvln eval --dataset reverie --annotations FILE ...`, then
    `dvvln score --dataset reverie` on its submission gives the run's own metrics."""
    annotations = reverie_file(real_data, version)
    out = tmp_path / "greedy"
    result = CliRunner().invoke(app, ["eval", "--data", str(real_data), "--dataset", "reverie", "--annotations",
                                      str(annotations), "--model", str(tiny_llama), "--selector", "greedy",
                                      "--limit", "3", "--max-new-tokens", "6", "--out", str(out), "-q"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 3 and metrics["backend"].startswith("hf:")
    scored = CliRunner().invoke(app, ["score", "--connectivity", str(real_data / "matterport" / "connectivity"),
                                      "--annotations", str(annotations), "--preds", str(out / "submission.json"),
                                      "--dataset", "reverie", "--partial", "--json", "--bootstrap", "20"])
    assert scored.exit_code == 0, scored.output
    again = json.loads(scored.output.strip().splitlines()[-1])
    for key in ("SR", "OSR", "SPL", "TL", "NE"):
        assert again[key] == pytest.approx(metrics[key])


@pytest.mark.realdata
@pytest.mark.parametrize("version", ["v1", "v2"])
@pytest.mark.parametrize("agent", ["oracle", "heuristic", "random"])
def test_reference_agents_on_real_reverie(real_data, tmp_path, agent, version):
    out = tmp_path / "sub.json"
    result = CliRunner().invoke(app, ["baseline", "--agent", agent, "--data", str(real_data), "--dataset", "reverie",
                                      "--annotations", str(reverie_file(real_data, version)), "--limit", "3",
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    submission = json.loads(out.read_text())
    assert len(submission) == 3
    if agent == "oracle":
        episodes = load_reverie(reverie_file(real_data, version))[:3]
        graphs = GraphStore(real_data / "matterport" / "connectivity")
        bbox = BBoxIndex(real_data / "REVERIE" / "BBox")
        predictions = {s["instr_id"]: s["trajectory"] for s in submission}
        scores, _ = score_predictions(predictions, episodes, graphs, bbox, partial=True, bootstrap=0)
        assert [s.SR for s in scores] == [1.0, 1.0, 1.0] and all(s.SPL == pytest.approx(1.0) for s in scores)


@pytest.mark.realdata
def test_labels_on_real_reverie_train(real_data, tmp_path):
    """`dvvln labels --dataset reverie` reads data_v2 train (v1 has no train file) with the
    R2R label builder: every step labelled, the last one a stop, and MEV masks the goal."""
    out = tmp_path / "labels.jsonl"
    result = CliRunner().invoke(app, ["labels", "--data", str(real_data), "--dataset", "reverie", "--split", "train",
                                      "--limit", "3", "--tasks", "cot", "--verifier", "--mev-mask", "landmark",
                                      "--matcher", "lexical", "--option-order", "straight-first", "--out", str(out),
                                      "-q"])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in out.read_text().splitlines()]
    episodes = load_reverie(real_data / "REVERIE" / "data_v2" / "REVERIE_train.json")
    by_id = {e.episode_id: e for e in episodes[:3]}
    cot = [r for r in records if r["task"] == "cot"]
    assert {r["dataset"] for r in records} == {"reverie"} and {r["episode_id"] for r in cot} == set(by_id)
    for episode_id, episode in by_id.items():
        steps = sorted((r for r in cot if r["episode_id"] == episode_id), key=lambda r: r["step"])
        assert [r["step"] for r in steps] == list(range(len(episode.reference_path)))  # every move, then the stop
        assert steps[-1]["gt_letter"] == "A" and steps[-1]["target"].endswith("Action: A.")
        assert all(r["target"].endswith(f"Action: {r['gt_letter']}.") for r in steps)
    first = next(iter(by_id.values()))  # "Go to the laundryroom ... remove the leopard trinket from the shelf"
    masked = {r["target"].strip() for r in records if r["task"] == "mev" and r["episode_id"] == first.episode_id}
    assert {"laundryroom", "leopard trinket"} <= masked
    for r in records:
        if r["task"] == "mev":
            assert MASK_TOKEN in r["prompt"]
