"""Step accuracy: parsing, baselines, and a tiny model that learns the output format."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dvvln.agent import prompts
from dvvln.llm.hf import HFBackend
from dvvln.llm.tiny import build_tiny_llama
from dvvln.train.config import TrainConfig
from dvvln.train.evaluate import (forward_baseline, given_prediction, greedy_outputs, mev_option_ranking, read_letter,
                                  step_accuracy, tfv_pair_ranking)
from dvvln.train.labels import write_jsonl
from dvvln.train.trainer import train

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# outputs of one step with options A-D: what the letter is read from
OUTPUTS = [
    (" Prediction: sofa. View match: C supports the prediction. Action: C.", "C"),
    (" Prediction: sofa. View match: D supports the prediction.", "D"),  # only View match
    ("prediction: sofa view match: b action: (b)", "B"),
    (" Prediction: hall. View match: B supports. Action: stop.", "A"),
    (" Action: AB. Action: C.", None),  # AB is no option here and only the first Action counts
    (" Prediction: sofa.", None),  # unparsable
    ("", None),
]


def test_metric_reads_the_letter_the_navigator_reads(line_world):
    """The step-accuracy metric and the navigator parse a sample with one parser."""
    from dvvln.agent.navigator import Navigator
    from dvvln.agent.selectors import make_selector
    from dvvln.env.captions import NavGPTCaptions
    from dvvln.env.graph import GraphStore
    from dvvln.env.observations import ObservationBuilder
    from tests.scripted import RuleBackend

    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    observation = ObservationBuilder(NavGPTCaptions(line_world)).observe(graph, "B", 0.0)
    assert observation.letters == ["A", "B", "C", "D"]
    record = {"task": "cot", "gt_letter": "B", "n_options": len(observation.options)}
    navigator = Navigator(RuleBackend(nav=lambda p: pytest.fail("nothing is generated")), make_selector("greedy"))
    for text, expected in OUTPUTS:
        candidates = navigator.candidates(navigator.context("ep", 0, "Walk.", observation, []), [text])
        navigator_letter = candidates[0].letter if candidates else None
        assert read_letter(record, text) == navigator_letter == expected, text
    # without n_options the letters come from the prompt's observation
    prompted = {"prompt": "Input: Instruction: Walk. Observation: [A. stop, B. go forward to <a hall>] History: none."}
    assert read_letter(prompted, OUTPUTS[0][0]) is None and read_letter(prompted, " Action: B.") == "B"


def test_forward_baseline_is_the_recorded_rule_with_an_oracle_stop():
    assert forward_baseline({"gt_letter": "C", "forward": "B"}) == "B"
    assert forward_baseline({"gt_letter": "A", "forward": "B"}) == "A"  # the oracle stop
    with pytest.raises(ValueError, match="'forward' field.*rebuild the labels with `dvvln labels`"):
        forward_baseline({"gt_letter": "C", "directions": ["stop", "go forward"]})


def test_step_accuracy_refuses_labels_without_the_forward_field():
    from dvvln.llm.scripted import ScriptedBackend

    backend = ScriptedBackend.from_rules([("", " Action: B.")])
    records = [{"task": "cot", "episode_id": "1", "step": 0, "gt_letter": "B", "n_options": 2, "prompt": "Output:"}]
    with pytest.raises(ValueError, match="1 of 1 records have no 'forward' field.*`dvvln labels`"):
        step_accuracy(backend, records)
    assert step_accuracy(backend, [dict(records[0], forward="B")])["forward_with_oracle_stop"] == 1.0


def test_bias_tuning_teaches_a_tiny_model_the_action_format(tmp_path: Path):
    records = []
    for i in range(12):
        options = prompts.letter_options(["stop"] + ["go forward to a hallway"] * (1 + i % 3))
        records.append({
            "task": "act", "episode_id": str(i), "step": 0, "gt_letter": "B", "n_options": len(options),
            "directions": ["stop"] + ["go forward"] * (len(options) - 1), "forward": "B",
            "prompt": prompts.build_task_prompt("act", f"Walk ahead {i} metres.", options, []),
            "target": prompts.action_target("B"),
        })
    write_jsonl(records, tmp_path / "train.jsonl")
    model_dir = build_tiny_llama(tmp_path / "model", seed=0)
    config = TrainConfig(train=str(tmp_path / "train.jsonl"), out=str(tmp_path / "run"), model=str(model_dir),
                         stage="pretrain", steps=25, lr=1e-1, warmup=3, batch_tokens=4096)
    result = train(config, progress=False, log=lambda _: None)
    result.model.eval()
    after = step_accuracy(HFBackend.from_model(result.model, result.tokenizer), records)
    assert after["parsed"] == 1.0 and after["accuracy"] == 1.0
    assert after["chance"] == sum(1 / r["n_options"] for r in records) / len(records)
    from dvvln.llm.loading import load_causal_lm

    base, tokenizer = load_causal_lm(str(model_dir))
    before = step_accuracy(HFBackend.from_model(base, tokenizer), records)
    assert before["accuracy"] < 0.5


def test_step_accuracy_reports_first_steps_apart():
    from dvvln.llm.scripted import ScriptedBackend

    backend = ScriptedBackend.from_rules([("History: none", " Action: C."), ("", " Action: B.")])
    directions = ["stop", "go forward", "go back"]
    records = [{"task": "cot", "episode_id": "1", "step": step, "gt_letter": gt, "n_options": 3,
                "directions": directions, "forward": "B", "prompt": f"Observation: [...] History: {history}.\nOutput:"}
               for step, gt, history in [(0, "C", "none"), (1, "B", "Step 1. go back"), (2, "A", "Step 2. go forward"),
                                         (0, "B", "none")]]
    report = step_accuracy(backend, records)
    assert report["accuracy"] == 0.5 and report["first_steps"] == 2
    assert report["first_step_accuracy"] == 0.5  # C right on the first record, wrong on the last
    assert report["first_step_forward"] == 0.5  # the forward rule takes B at both first steps
    assert step_accuracy(backend, records[1:3])["first_step_accuracy"] is None
    # where the expert moves: C at step 0 (the rule says B, the model takes C), B at step 1
    # (the rule's letter; the model says B) and B at the last step (the model says C)
    assert report["moves_forward_wrong"] == 1 and report["expert_move_where_forward_wrong"] == 1.0
    assert report["moves_forward_right"] == 2 and report["missed_move_where_forward_right"] == 0.5


def test_given_prediction_tells_the_landmark_from_the_match():
    from dvvln.llm.scripted import ScriptedBackend

    # the model names the sofa and takes the forward letter B; once told the landmark
    # (the prompt then ends with the label's "Prediction: X. View match:") it matches C
    # for the sofa, B for the hall and nothing for the lamp
    backend = ScriptedBackend.from_rules([
        (r"(?i)sofa\. View match:$", " C supports the prediction. Action: C."),
        (r"hall\. View match:$", " B supports the prediction. Action: B."),
        (r"lamp\. View match:$", " none."),
        ("", " Prediction: sofa. View match: B supports the prediction. Action: B."),
    ])

    def record(step, gt, landmark, target=None):
        return {"task": "cot", "episode_id": "1", "step": step, "gt_letter": gt, "n_options": 4, "forward": "B",
                "prompt": f"Input: step {step}\nOutput:",
                "target": target or f" Prediction: {landmark}. View match: {gt} supports the prediction. Action: {gt}."}

    records = [record(0, "C", "Sofa"), record(1, "C", "sofa"), record(2, "B", "hall"), record(3, "D", "lamp"),
               record(4, "B", None, target=" Action: B.")]
    report = given_prediction(backend, records)
    assert report["steps"] == 4 and report["skipped"] == 1  # no Prediction in the last target
    assert report["own_prediction_is_the_label"] == 0.5  # "Sofa" is "sofa" once normalised
    assert report["accuracy_where_own_prediction_right"] == 0.0  # B where the expert takes C
    assert report["accuracy_where_own_prediction_wrong"] == 0.5  # B right at the hall, wrong at the lamp
    assert report["accuracy_given_prediction"] == 0.75
    split = report["given_prediction"]
    assert split["moves_forward_wrong"] == 3 and split["expert_move_where_forward_wrong"] == 2 / 3
    assert split["moves_forward_right"] == 1 and split["missed_move_where_forward_right"] == 0.0
    with pytest.raises(ValueError, match="no cot records with a Prediction"):
        given_prediction(backend, records[-1:])

    # outputs generated once are not generated again: the free ones come from `known`
    asked: list[str] = []
    rules = backend.respond

    def counting(prompt: str):
        asked.append(prompt)
        return rules(prompt)

    counted = ScriptedBackend(counting)
    prompts = [r["prompt"] for r in records]
    known = dict(zip(prompts, greedy_outputs(counted, prompts + prompts[:2], batch_size=2)))
    assert len(asked) == len(records)  # repeated prompts are generated once
    asked.clear()
    assert given_prediction(counted, records, known=known) == report
    assert asked and all(p.endswith("View match:") for p in asked)  # only the continuations from the label's Prediction
    asked.clear()
    assert step_accuracy(counted, records, known=known)["accuracy"] == step_accuracy(backend, records)["accuracy"]
    assert not asked


def test_tfv_pair_ranking_counts_ordered_pairs_per_step_and_ties_as_half():
    records = [
        {"episode_id": "1", "step": 0, "label": True}, {"episode_id": "1", "step": 0, "label": False},
        {"episode_id": "1", "step": 0, "label": False},
        {"episode_id": "1", "step": 1, "label": True}, {"episode_id": "1", "step": 1, "label": False},
        {"episode_id": "2", "step": 0, "label": False},  # no correct record at this step: no pair
    ]
    p_true = [0.6, 0.5, 0.7, 0.4, 0.4, 0.9]
    report = tfv_pair_ranking(records, p_true)
    assert report["tfv_pairs"] == 3
    assert report["tfv_pair_ranking"] == pytest.approx((1 + 0 + 0.5) / 3)
    assert report["tfv_pair_ties"] == pytest.approx(1 / 3)


class _PrefersOption:
    """Scores a continuation by which option the MEV prompt's action line names."""

    def __init__(self, preferred: str):
        self.preferred = preferred
        self.calls: list[tuple[str, str]] = []

    def score(self, prompts_, continuations):
        self.calls += list(zip(prompts_, continuations))
        return [0.0 if f"\nAction taken: {self.preferred}." in p else -1.0 for p in prompts_]


def test_mev_option_ranking_rescores_every_option_of_the_step():
    options = prompts.letter_options(["stop", "go forward to <a sofa, a lamp>", "turn left to <a door>"])
    masked = prompts.mask_entity("Walk past the sofa and stop at the door.", "door")
    record = {"prompt": prompts.build_mev_prompt(masked, options, ["Step 1. go forward to <a hall>"], options[2]),
              "gt_letter": "C", "n_options": 3, "masked_entity": "door"}
    broken = dict(record, n_options=4)
    backend = _PrefersOption("C")
    report = mev_option_ranking(backend, [record, broken])
    assert report["mev_ranked_steps"] == 1 and report["mev_skipped"] == 1
    assert report["mev_expert_option_top1"] == 1.0
    assert report["mev_top1_chance"] == pytest.approx(1 / 3)
    built = {prompts.build_mev_prompt(masked, options, ["Step 1. go forward to <a hall>"], option) for option in options}
    assert {p for p, _ in backend.calls} == built and {c for _, c in backend.calls} == {" door"}
    assert mev_option_ranking(_PrefersOption("B"), [record])["mev_expert_option_top1"] == 0.0


def test_caption_signal_counts_what_the_prompt_text_says_about_the_expert_move():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "caption_signal.py"
    spec = importlib.util.spec_from_file_location("caption_signal", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)

    def record(gt, landmark, instruction, options, **extra):
        directions = ["stop"] + [direction for direction, _ in options]
        listed = ", ".join(["A. stop"] + [f"{chr(66 + i)}. {d} to <{c}>" for i, (d, c) in enumerate(options)])
        return {"task": "cot", "episode_id": "1", "step": 0, "gt_letter": gt, "forward": "B", "landmark": landmark,
                "directions": directions, "prompt": f"Input: Instruction: {instruction} Observation: [{listed}] "
                "History: none.\nOutput:", **extra}

    records = [
        # the expert turns left to the mirror the caption names: the overlap rule finds it
        record("C", "mirror", "Walk ahead, then turn left at the mirror.",
               [("go forward", "a kitchen with a sink"), ("turn left", "a hallway with a mirror")]),
        # the expert goes on: the forward rule and the overlap rule agree
        record("B", "sink", "Walk past the sink.", [("go forward", "a kitchen with a sink"), ("turn right", "a bed")]),
        # the expert turns right, but the landmark is in the forward caption: the overlap rule misses
        record("D", "stairs", "Turn right and go up the stairs.",
               [("go forward", "stairs going up"), ("turn left", "a wall"), ("turn right", "a bedroom")]),
        record("A", "door", "Stop at the door.", [("go forward", "a door")]),  # a stop: no move
        record("C", "mirror", "Turn left.", [("go forward", "a hall"), ("turn left", "a mirror")], off_path=True),
    ]
    records = [dict(r, step=step) for step, r in enumerate(records)]
    report = module.signal(records)
    assert report["moves"] == 3
    assert report["forward_rule_move_accuracy"] == round(1 / 3, 4)
    assert report["overlap_rule_move_accuracy"] == round(2 / 3, 4)
    turn = report["turn"]
    assert turn["steps"] == 2 and turn["overlap_rule_right"] == 0.5
    assert turn["head_noun_in_expert_caption"] == 0.5  # the mirror yes, the stairs no
    assert turn["head_noun_in_other_caption"] == 0.25  # (0 of 1 + 1 of 2) / 2
    assert turn["expert_turn_word_in_instruction"] == 1.0  # left, right
    assert turn["other_turn_word_in_instruction"] == 0.0  # "left" of the third step's C is not in its instruction
    assert report["forward"]["steps"] == 1 and report["forward"]["overlap_rule_right"] == 1.0
    # the objects of each option (numbered names lose their number): they hold the mirror
    # and the stairs where the expert goes, so the overlap rule on them alone takes all three
    listed = {("1", 0): {"B": ["sink"], "C": ["mirror_1"]}, ("1", 1): {"B": [], "C": ["bed"]},
              ("1", 2): {"B": ["lamp"], "C": [], "D": ["stairs"]}}
    with_objects = module.signal(records, listed)
    assert {k: v for k, v in with_objects["turn"].items() if k in turn} == turn  # the caption counts stay
    assert with_objects["objects_overlap_rule_move_accuracy"] == 1.0
    # caption and objects: the stairs are in B's caption and D's objects, a tie the forward rule takes
    assert with_objects["caption_and_objects_overlap_rule_move_accuracy"] == round(2 / 3, 4)
    turn_objects = with_objects["turn"]
    assert turn_objects["expert_option_has_objects"] == 1.0 and turn_objects["head_noun_in_expert_objects"] == 1.0
    assert turn_objects["head_noun_in_other_objects"] == 0.0 and turn_objects["objects_overlap_rule_right"] == 1.0
    assert with_objects["forward"]["expert_option_has_objects"] == 0.0
    with pytest.raises(ValueError, match="episode 1 step 2: no objects for the options"):
        module.signal(records, {key: value for key, value in listed.items() if key != ("1", 2)})
    broken = [record("E", "mirror", "Go.", [("go forward", "a hall")])]
    with pytest.raises(ValueError, match="episode 1 step 0: the expert's letter E"):
        module.signal(broken)
    with pytest.raises(ValueError, match="no on-path cot records"):
        module.signal(records[3:])


def test_loss_parts_split_the_summed_loss_into_landmark_letters_and_the_rest(tiny_llama):
    import importlib.util

    import torch

    from dvvln.agent import prompts
    from dvvln.llm.loading import load_causal_lm
    from dvvln.train.data import collate, tokenize_records
    from dvvln.train.loss import target_loss_sum

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "loss_parts.py"
    spec = importlib.util.spec_from_file_location("loss_parts", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    options = ["A. stop", "B. go forward to <a hallway>", "C. turn left to <a kitchen>"]
    nav = prompts.build_task_prompt("cot", "Turn left into the kitchen.", options, [])
    records = [{"task": "cot", "episode_id": "1", "step": 0, "prompt": nav, "target": prompts.cot_target("kitchen", "C")},
               {"task": "tfv", "episode_id": "1", "step": 0, "target": prompts.tfv_target(True),
                "prompt": prompts.build_tfv_prompt("Turn left into the kitchen.", options, [],
                                                   prompts.cot_target("kitchen", "C").strip())}]
    model, tokenizer = load_causal_lm(tiny_llama, dtype="fp32")
    report = module.loss_parts(model, tokenizer, records, "none")
    parts = report["parts"]
    assert set(parts) == {"letters", "landmark", "fixed words, EOS", "tfv answer"}
    assert parts["letters"]["tokens"] == 2 and parts["tfv answer"]["tokens"] == 1
    assert parts["landmark"]["tokens"] == len(tokenizer(" kitchen", add_special_tokens=False)["input_ids"])
    assert sum(p["share_of_loss"] for p in parts.values()) == pytest.approx(1.0)
    # the parts add up to the training loss of the same records
    examples, _ = tokenize_records(records, tokenizer)
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    with torch.no_grad():
        loss, count = target_loss_sum(model, collate(examples, pad))
    assert report["tokens"] == count and report["mean_loss"] == pytest.approx(float(loss) / count, rel=1e-4)
