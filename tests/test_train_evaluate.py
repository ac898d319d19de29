"""Step accuracy: parsing, baselines, and a tiny model that learns the output format."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dvvln.agent import prompts
from dvvln.llm.hf import HFBackend
from dvvln.llm.tiny import build_tiny_llama
from dvvln.train.evaluate import forward_rule, parse_action, step_accuracy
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
    from dvvln.llm.adapters import load_causal_lm

    base, tokenizer = load_causal_lm(str(model_dir))
    before = step_accuracy(HFBackend.from_model(base, tokenizer), records)
    assert before["accuracy"] < 0.5
