"""Training examples: JSONL validation, loss mask, batch planning."""

from __future__ import annotations

import json

import pytest

from dvvln.env.errors import DataFormatError
from dvvln.llm.tiny import build_tiny_tokenizer
from dvvln.train.data import IGNORE_INDEX, collate, plan_batches, read_records, tasks_for, tokenize_records


@pytest.fixture(scope="module")
def tokenizer():
    return build_tiny_tokenizer()


def _write(path, rows):
    path.write_text("\n".join(json.dumps(r) if isinstance(r, dict) else r for r in rows) + "\n")
    return path


def test_read_records_filters_tasks_and_names_bad_fields(tmp_path):
    good = {"task": "cot", "prompt": "Input: x\nOutput:", "target": " Action: B."}
    path = _write(tmp_path / "a.jsonl", [good, {**good, "task": "act"}, ""])
    assert [r["task"] for r in read_records(path)] == ["cot", "act"]
    assert [r["task"] for r in read_records(path, tasks=tasks_for("pretrain"))] == ["act"]
    bad = _write(tmp_path / "b.jsonl", [good, {"task": "cot", "prompt": "p"}])
    with pytest.raises(DataFormatError) as error:
        read_records(bad)
    assert "b.jsonl" in str(error.value) and "line 2" in str(error.value) and "'target'" in str(error.value)
    broken = _write(tmp_path / "c.jsonl", ["{not json"])
    with pytest.raises(DataFormatError, match="line 1"):
        read_records(broken)
    with pytest.raises(ValueError, match="unknown stage"):
        tasks_for("warmup")


def test_loss_mask_covers_exactly_the_target_tokens(tokenizer):
    records = [
        {"task": "cot", "prompt": "Instruction: go to the kitchen\nOutput:", "target": " Prediction: kitchen. Action: C."},
        {"task": "act", "prompt": "Output:", "target": " Action: B."},
    ]
    examples, truncated = tokenize_records(records, tokenizer, max_length=256)
    assert truncated == 0
    batch = collate(examples, tokenizer.pad_token_id)
    for row, (record, example) in enumerate(zip(records, examples)):
        target_ids = tokenizer(record["target"], add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id]
        labels = batch["labels"][row]
        supervised = labels[labels != IGNORE_INDEX].tolist()
        assert supervised == target_ids
        assert tokenizer.decode(supervised[:-1]) == record["target"]
        prompt_ids = tokenizer(record["prompt"])["input_ids"]
        assert batch["input_ids"][row, : len(prompt_ids)].tolist() == prompt_ids
        assert (labels[: len(prompt_ids)] == IGNORE_INDEX).all()
        assert int(batch["attention_mask"][row].sum()) == len(example)
    # padding is never supervised
    assert (batch["labels"][1, len(examples[1]) :] == IGNORE_INDEX).all()


def test_long_prompts_are_cut_from_the_left(tokenizer):
    record = {"task": "act", "prompt": "word " * 200 + "Output:", "target": " Action: B."}
    (example,), truncated = tokenize_records([record], tokenizer, max_length=40)
    assert truncated == 1 and len(example) == 40
    assert tokenizer.decode(example.input_ids[: example.prompt_len]).endswith("Output:")
    with pytest.raises(DataFormatError, match="target"):
        tokenize_records([record], tokenizer, max_length=3)


def test_bucketed_batches_are_deterministic_within_budget_and_cover_everything():
    lengths = [(i * 37) % 300 + 20 for i in range(500)]
    first = plan_batches(lengths, seed=1, epoch=0, batching="bucket", batch_tokens=2048)
    assert first == plan_batches(lengths, seed=1, epoch=0, batching="bucket", batch_tokens=2048)
    assert first != plan_batches(lengths, seed=1, epoch=1, batching="bucket", batch_tokens=2048)
    assert sorted(i for b in first for i in b) == list(range(500))
    assert all(max(lengths[i] for i in b) * len(b) <= 2048 for b in first)
    padded_bucket = sum(max(lengths[i] for i in b) * len(b) for b in first)
    naive = plan_batches(lengths, seed=1, epoch=0, batching="random", batch_size=8)
    padded_naive = sum(max(lengths[i] for i in b) * len(b) for b in naive)
    assert padded_bucket < 0.8 * padded_naive
    with pytest.raises(ValueError, match="longest example"):
        plan_batches(lengths, seed=1, epoch=0, batch_tokens=100)
