"""Step accuracy: parsing, baselines, and a tiny model that learns the output format."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dvvln.agent import prompts
from dvvln.llm.hf import HFBackend
from dvvln.llm.tiny import build_tiny_llama
from dvvln.train.evaluate import forward_rule, mev_option_ranking, parse_action, step_accuracy, tfv_pair_ranking
from dvvln.train.labels import write_jsonl
from dvvln.train.trainer import TrainConfig, train

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def test_parse_action_and_forward_rule():
    assert parse_action(" Prediction: sofa. View match: C supports the prediction. Action: C.") == "C"
    assert parse_action(" Action: AB. Action: C.") == "AB"
    assert parse_action(" Prediction: sofa.") is None
    record = {"gt_letter": "C", "directions": ["stop", "turn left", "go forward", "go forward"]}
    assert forward_rule(record) == "C"
    assert forward_rule({"gt_letter": "A", "directions": ["stop", "go forward"]}) == "A"
    assert forward_rule({"gt_letter": "B", "directions": ["stop", "turn left", "go back"]}) == "B"


def test_bias_tuning_teaches_a_tiny_model_the_action_format(tmp_path: Path):
    records = []
    for i in range(12):
        options = prompts.letter_options(["stop"] + ["go forward to a hallway"] * (1 + i % 3))
        records.append({
            "task": "act", "episode_id": str(i), "step": 0, "gt_letter": "B", "n_options": len(options),
            "directions": ["stop"] + ["go forward"] * (len(options) - 1),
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
                "directions": directions, "prompt": f"Observation: [...] History: {history}.\nOutput:"}
               for step, gt, history in [(0, "C", "none"), (1, "B", "Step 1. go back"), (2, "A", "Step 2. go forward"),
                                         (0, "B", "none")]]
    report = step_accuracy(backend, records)
    assert report["accuracy"] == 0.5 and report["first_steps"] == 2
    assert report["first_step_accuracy"] == 0.5  # C right on the first record, wrong on the last
    assert report["first_step_forward"] == 0.5  # the forward rule takes B at both first steps
    assert step_accuracy(backend, records[1:3])["first_step_accuracy"] is None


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
