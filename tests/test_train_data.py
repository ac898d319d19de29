"""Training examples: JSONL validation, loss mask, batch planning."""

from __future__ import annotations

import json

import pytest

from dvvln.env.errors import DataFormatError
from dvvln.llm.tiny import build_tiny_tokenizer
from dvvln.train.data import (IGNORE_INDEX, collate, draw_steps, plan_batches, read_records, step_key, tasks_for,
                              tokenize_records)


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


def test_a_step_draw_depends_on_the_cot_states_and_the_seed_only():
    # 12 episodes, 3 steps each, on the path and after one deviation; every state has
    # a cot record and two verifier records
    states = [(f"{e}_0", s, d) for e in range(12) for s in range(3) for d in (None, 0)]
    records = [{"task": task, "episode_id": e, "step": s, **({} if d is None else {"deviation": d})}
               for e, s, d in states for task in ("cot", "tfv", "tfv")]
    drawn = draw_steps(records, 10, seed=3)
    assert len(drawn) == 10 and drawn <= set(states)
    # the verifier records and the file's order change nothing: two benchmarks, one reading
    # only the cot records, score the same states
    cot_only = [r for r in reversed(records) if r["task"] == "cot"]
    assert draw_steps(cot_only, 10, seed=3) == drawn
    assert draw_steps(records, 10, seed=4) != drawn
    assert {step_key(r) for r in records if r.get("deviation") == 0} & drawn  # off-path states are states too
    assert draw_steps(records, 500, seed=3) == set(states)  # more than there are: all of them
    # a state with no cot record is never drawn
    assert draw_steps([{"task": "tfv", "episode_id": "x", "step": 0}], 5, seed=0) == set()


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
