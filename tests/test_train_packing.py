"""Shared-prefix packing: the same loss and gradients as training each record alone."""

from __future__ import annotations

import pytest
import torch

from dvvln.agent import prompts
from dvvln.train.data import collate, tokenize_records
from dvvln.train.loss import autocast_context, model_parts, target_loss_sum
from dvvln.train.packing import (collate_forest, collate_packed, collate_rows, common_prefix, mask_kind_for, pack_examples,
                                 packed_loss_sum)

pytestmark = pytest.mark.usefixtures("one_thread")

OPTIONS = ["A. stop", "B. go forward to <a hallway with a sofa>", "C. turn left to <a kitchen>", "D. go back to <a door>"]
INSTRUCTION = "Walk past the sofa, turn left into the kitchen and stop by the table."


def step_records(step: int, history: list[str]) -> list[dict]:
    """One step's CoT record, its TFV True and two TFV False records, and an MEV record."""
    base = {"episode_id": "7_0", "step": step}
    nav = prompts.build_task_prompt("cot", INSTRUCTION, OPTIONS, history)
    records = [dict(base, task="cot", prompt=nav, target=prompts.cot_target("sofa", "B"))]
    for letter, landmark, label in (("B", "sofa", True), ("C", "kitchen", False), ("D", "door", False)):
        candidate = prompts.cot_target(landmark, letter).strip()
        records.append(dict(base, task="tfv", prompt=prompts.build_tfv_prompt(INSTRUCTION, OPTIONS, history, candidate),
                            target=prompts.tfv_target(label)))
    masked = prompts.mask_entity(INSTRUCTION, "sofa")
    records.append(dict(base, task="mev", prompt=prompts.build_mev_prompt(masked, OPTIONS, history, OPTIONS[1]),
                        target=prompts.mev_target("sofa")))
    return records


def _loss_and_grads(model, fn):
    model.zero_grad(set_to_none=True)
    loss, count = fn()
    (loss / count).backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}
    return float(loss.detach()), count, grads


def test_packed_and_unpacked_loss_and_gradients_agree(tiny_llama):
    from dvvln.llm import normbias
    from dvvln.llm.loading import load_causal_lm

    model, tokenizer = load_causal_lm(tiny_llama, dtype="fp32")
    normbias.apply(model)
    normbias.trainable(model)
    torch.manual_seed(0)
    with torch.no_grad():  # non-zero biases, so the bias gradients are not trivially alike
        for name, parameter in model.named_parameters():
            if parameter.requires_grad:
                parameter.add_(0.05 * torch.randn_like(parameter))
    records = step_records(0, []) + step_records(1, ["go forward to <a hallway with a sofa>"])
    examples, _ = tokenize_records(records, tokenizer, max_length=2048)
    rows = pack_examples(records, examples, row_tokens=4096)
    # one episode: the two steps' CoT and TFV records share the task line and the
    # instruction, each step's the navigation prompt; the two MEV records the masked
    # instruction. With room for it, two rows, each a tree of several levels.
    assert sorted(len(r.members) for r in rows) == [2, 8]
    assert max(len(r.parents) for r in rows) > 8 and all(r.parents[0] == -1 for r in rows)
    assert sum(len(r) for r in rows) < 0.4 * sum(len(e) for e in examples)
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    decoder, head = model_parts(model)
    unpacked = _loss_and_grads(model, lambda: target_loss_sum(model, collate(examples, pad)))
    packed = _loss_and_grads(model, lambda: packed_loss_sum(
        model, collate_packed(rows, pad, mask_kind_for(model)), decoder, head, autocast_context("none")))
    assert packed[1] == unpacked[1] == sum(e.target_len for e in examples)
    assert packed[0] == pytest.approx(unpacked[0], rel=1e-5)
    assert set(packed[2]) == set(unpacked[2]) and len(packed[2]) > 10
    for name, grad in unpacked[2].items():
        assert torch.allclose(packed[2][name], grad, rtol=1e-4, atol=1e-6), name
    # tree attention over the rows as one forest sequence: the same loss and gradients
    tree = _loss_and_grads(model, lambda: packed_loss_sum(model, collate_forest(rows), decoder, head,
                                                          autocast_context("none")))
    assert tree[1] == unpacked[1] and tree[0] == pytest.approx(unpacked[0], rel=1e-5)
    assert set(tree[2]) == set(unpacked[2])
    for name, grad in unpacked[2].items():
        assert torch.allclose(tree[2][name], grad, rtol=1e-4, atol=1e-6), name
    assert model.config._attn_implementation == "sdpa"  # switched for the packed pass only
    # and the float (eager) mask gives the same loss
    eager = packed_loss_sum(model, collate_packed(rows, pad, "float"), decoder, head, autocast_context("none"))[0]
    assert float(eager.detach()) == pytest.approx(unpacked[0], rel=1e-5)
    # rows capped below two steps: a step's cluster (CoT and TFV) is never split, so each
    # step is a row, and each MEV record; still the same loss
    capped = pack_examples(records, examples, row_tokens=max(len(e) for e in examples) + 2)
    assert sorted(len(r.members) for r in capped) == [1, 1, 4, 4]
    for attention in ("dense", "tree"):
        loss = packed_loss_sum(model, collate_rows(capped, pad, attention), decoder, head, autocast_context("none"))[0]
        assert float(loss.detach()) == pytest.approx(unpacked[0], rel=1e-5), attention
    # the step layout (row_tokens 0): per step one row, the common beginning once and each
    # record's whole remainder a branch; longer than the trees, the same loss
    flat = pack_examples(records, examples, row_tokens=0)
    assert sorted(len(r.members) for r in flat) == [1, 1, 4, 4]
    for row in flat:
        if len(row.members) > 1:
            ids = [examples[m].input_ids for m in row.members]
            shared = min(common_prefix(ids), min(len(i) for i in ids) - 1)
            assert len(row) == shared + sum(len(i) - shared for i in ids) and len(row.parents) == 1 + len(ids)
    assert sum(len(r) for r in flat) > sum(len(r) for r in capped)
    for attention in ("dense", "tree"):
        loss = packed_loss_sum(model, collate_rows(flat, pad, attention), decoder, head, autocast_context("none"))[0]
        assert float(loss.detach()) == pytest.approx(unpacked[0], rel=1e-5), attention


@pytest.mark.parametrize("row_tokens", [0, 1024])
def test_a_branch_never_sees_another_branch(row_tokens):
    from dvvln.train.data import Example

    examples = [Example([1, 2, 3, 4, 5, 6], 4, "cot"), Example([1, 2, 3, 4, 7, 8, 9], 5, "tfv")]
    records = [{"episode_id": "e", "step": 0}, {"episode_id": "e", "step": 0}]
    (row,) = pack_examples(records, examples, min_shared=4, row_tokens=row_tokens)
    assert row.input_ids == [1, 2, 3, 4, 5, 6, 7, 8, 9] and row.position_ids == [0, 1, 2, 3, 4, 5, 4, 5, 6]
    # targets: 5 and 6 of the first (from positions 3 and 4), 8 and 9 of the second (from 6 and 7)
    assert list(zip(row.sources, row.targets)) == [(3, 5), (4, 6), (6, 8), (7, 9)]
    mask = collate_packed([row], 0, "bool")["attention_mask"][0, 0]
    assert mask[6, :4].all() and not mask[6, 4:6].any() and mask[6, 6]  # branch 2 sees the prefix, not branch 1
    assert mask[5, 4] and not mask[4, 5]


def test_a_record_sees_only_the_nodes_on_its_path():
    """Three records: two share [1..4, 5], the third only [1..4]. The tree is root [1..4],
    then [5] with leaves [6] and [7], and the leaf [8, 9] beside it."""
    from dvvln.train.data import Example

    examples = [Example([1, 2, 3, 4, 5, 6], 4, "cot"), Example([1, 2, 3, 4, 5, 7], 4, "tfv"),
                Example([1, 2, 3, 4, 8, 9], 4, "mev"), Example([1, 2, 3], 1, "act")]
    records = [{"episode_id": "e", "step": s} for s in (0, 0, 1)] + [{"step": 0}]  # no episode: alone
    rows = pack_examples(records, examples, min_shared=4)
    assert [r.members for r in rows] == [[0, 1, 2], [3]]
    row = rows[0]
    assert row.input_ids == [1, 2, 3, 4, 5, 6, 7, 8, 9] and row.position_ids == [0, 1, 2, 3, 4, 5, 5, 4, 5]
    assert row.node == [0, 0, 0, 0, 1, 2, 3, 4, 4] and row.parents == [-1, 0, 1, 1, 0]
    # record 1 predicts 5 from 4 (row 3) and 7 from the shared 5 (row 4); record 2: 8 from 4, 9 from 8
    assert list(zip(row.sources, row.targets)) == [(3, 5), (4, 6), (3, 5), (4, 7), (3, 8), (7, 9)]
    masks = collate_packed(rows, 0, "bool")["attention_mask"][:, 0]
    mask = masks[0]
    assert mask[6, :5].all() and not mask[6, 5]  # leaf [7] sees root and [5], not its sibling [6]
    assert mask[8, :4].all() and not mask[8, 4:7].any() and mask[8, 7] and mask[8, 8]
    assert not masks[1, :3, 3:].any() and masks[1, 3:].any(dim=1).all()  # nobody attends to a pad; a pad to something
    assert rows[1].parents == [-1] and rows[1].sources == [0, 1]
    # a cap that cannot hold two steps: step 0's cluster stays whole (7 tokens), step 1 apart
    assert [r.members for r in pack_examples(records, examples, min_shared=4, row_tokens=6)] == [[0, 1], [2], [3]]
    assert [r.members for r in pack_examples(records, examples, min_shared=4, row_tokens=9)] == [[0, 1, 2], [3]]


def test_tree_attention_gives_each_token_the_keys_of_the_dense_mask():
    """Block by block, each query token attends to exactly the row positions the dense
    tree mask allows it, and the forest sequence lays the rows end to end unpadded."""
    from dvvln.train.data import Example
    from dvvln.train.tree_attention import row_blocks

    examples = [Example([1, 2, 3, 4, 5, 6], 4, "cot"), Example([1, 2, 3, 4, 5, 7], 4, "tfv"),
                Example([1, 2, 3, 4, 8, 9], 4, "mev"), Example([1, 2, 3], 1, "act")]
    records = [{"episode_id": "e", "step": s} for s in (0, 0, 1)] + [{"step": 0}]
    rows = pack_examples(records, examples, min_shared=4)
    dense = collate_packed(rows, 0, "bool")["attention_mask"][:, 0]
    for r, row in enumerate(rows):
        blocks = row_blocks(row.node, row.parents)
        assert [b.start for b in blocks] == [0, *[b.end for b in blocks[:-1]]] and blocks[-1].end == len(row)
        for block in blocks:
            for i, query in enumerate(range(block.start, block.end)):
                allowed = block.mask[i].nonzero().flatten().tolist()
                assert allowed == dense[r, query, : len(row)].nonzero().flatten().tolist(), (r, query)
    # the root [1..4] alone, causal; the branches [5], [6], [7], [8, 9] in one masked block
    assert [(b.start, b.end, b.keys) for b in row_blocks(rows[0].node, rows[0].parents)] == [(0, 4, 4), (4, 9, 9)]
    assert [(b.start, b.end) for b in row_blocks(rows[1].node, rows[1].parents)] == [(0, 3)]  # one node
    forest = collate_forest(rows)
    assert forest["input_ids"].tolist() == [rows[0].input_ids + rows[1].input_ids]
    assert forest["sources"].tolist() == rows[0].sources + [9 + s for s in rows[1].sources]
    assert [(s, e) for s, e, _ in forest["tree_layout"].rows] == [(0, 9), (9, 12)]
    with pytest.raises(ValueError, match="packed attention"):
        collate_rows(rows, 0, "flex")
    with pytest.raises(ValueError, match="root node"):
        row_blocks([1, 1, 0], [-1, 0])


def test_attend_is_masked_attention_with_grouped_heads():
    """The matmul attention of bf16 blocks: PyTorch's attention over the key-value heads
    repeated for their query heads, through the same mask, values and gradients."""
    from dvvln.train.tree_attention import attend

    torch.manual_seed(0)
    q = torch.randn(1, 6, 7, 8, requires_grad=True)
    k, v = (torch.randn(1, 2, 11, 8, requires_grad=True) for _ in range(2))
    mask = torch.rand(7, 11) > 0.5
    mask[:, 0] = True  # every query sees something
    out = attend(q, k, v, mask, 0.3)
    grads = torch.autograd.grad(out.square().sum(), (q, k, v))
    ref = torch.nn.functional.scaled_dot_product_attention(q, k.repeat_interleave(3, 1), v.repeat_interleave(3, 1),
                                                           attn_mask=mask, scale=0.3)
    assert torch.allclose(out, ref, atol=1e-5)
    for got, want in zip(grads, torch.autograd.grad(ref.square().sum(), (q, k, v))):
        assert torch.allclose(got, want, atol=1e-5)


def test_tree_attention_under_bf16_autocast_gives_the_unpacked_loss(tiny_llama):
    """bf16 (the matmul attention): the packed loss is the unpacked bf16 one up to bf16 rounding."""
    from dvvln.llm.loading import load_causal_lm

    model, tokenizer = load_causal_lm(tiny_llama, dtype="fp32")
    records = step_records(0, []) + step_records(1, ["go forward to <a hallway with a sofa>"])
    examples, _ = tokenize_records(records, tokenizer, max_length=2048)
    rows = pack_examples(records, examples)
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    decoder, head = model_parts(model)
    with torch.no_grad():
        tree = packed_loss_sum(model, collate_forest(rows), decoder, head, autocast_context("bf16"))
        unpacked = target_loss_sum(model, collate(examples, pad), "bf16")
        exact = target_loss_sum(model, collate(examples, pad), "none")
    assert tree[1] == unpacked[1]
    assert float(tree[0]) == pytest.approx(float(unpacked[0]), rel=2e-2)
    assert float(tree[0]) != float(exact[0])  # it did run in bf16


WEIGHT_FILES = {"normbias": "adapter.safetensors", "lora": "adapter_model.safetensors", "full": "model.safetensors"}


@pytest.mark.parametrize("attention", ["tree", "dense"])
@pytest.mark.parametrize("method", sorted(WEIGHT_FILES))
def test_a_packed_training_step_equals_the_unpacked_one(tiny_llama, tmp_path, method, attention):
    """One optimizer step over the same records in one micro-batch: the same loss and,
    after the step, the same weights, for every method and either packed attention; the
    run records that it packed."""
    import json

    from safetensors.torch import load_file

    from dvvln.train.config import TrainConfig
    from dvvln.train.trainer import train

    records = step_records(0, []) + step_records(1, ["go forward to <a hallway with a sofa>"])
    path = tmp_path / "train.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    results, lr = {}, 1e-2
    for packing in (False, True):
        config = TrainConfig(train=str(path), out=str(tmp_path / f"packing-{packing}"), model=str(tiny_llama),
                             tasks=("cot", "tfv", "mev"), steps=1, lr=lr, warmup=0, batch_tokens=100_000,
                             autocast="none", packing=packing, method=method, lora_r=4,
                             packing_attention=attention)
        results[packing] = train(config, progress=False, log=lambda *_: None)
    assert results[True].final_loss == pytest.approx(results[False].final_loss, rel=1e-5)
    weights = [load_file(str(results[p].adapter / WEIGHT_FILES[method])) for p in (False, True)]
    assert set(weights[0]) == set(weights[1])
    # Adam's first step is lr * g / (|g| + eps): where a gradient is near eps (1e-8), float
    # rounding of it moves the step by up to a few 1e-4 of lr, so the weights are compared at
    # 1e-3 of lr; a packing error flips or rescales whole steps (differences of order lr).
    for name in weights[0]:
        assert torch.allclose(weights[0][name], weights[1][name], rtol=1e-4, atol=1e-3 * lr), name
    assert json.loads((tmp_path / "packing-True" / "train_config.json").read_text())["packing"] is True


def test_the_row_cap_keys_a_packed_run_and_zero_keys_as_before():
    """A packed run's rows depend on the cap, so resume checks it; the step layout (0) is
    what a packed run's key without the field meant, so those runs resume as they were."""
    from dvvln.train.config import PACKING_ROW_TOKENS, TrainConfig

    base = {"train": "t.jsonl", "out": "o"}
    assert "packing_row_tokens" not in TrainConfig(**base).resume_key()
    assert "packing_row_tokens" not in TrainConfig(**base, packing=True, packing_row_tokens=0).resume_key()
    assert TrainConfig(**base, packing=True).resume_key()["packing_row_tokens"] == PACKING_ROW_TOKENS
    with pytest.raises(ValueError, match="packing_row_tokens"):
        TrainConfig(**base, packing_row_tokens=-1)
    # the attention changes the arithmetic: tree keys a run, dense (what earlier packed runs used) does not
    assert TrainConfig(**base, packing=True).resume_key()["packing_attention"] == "tree"
    assert "packing_attention" not in TrainConfig(**base, packing=True, packing_attention="dense").resume_key()
    with pytest.raises(ValueError, match="packing_attention"):
        TrainConfig(**base, packing=True, packing_attention="flex")


@pytest.mark.slow
def test_packed_rows_give_the_unpacked_loss_on_the_embedded_model():
    """SmolLM2-135M (grouped-query attention, 9 query and 3 key-value heads): two steps'
    records packed as prefix trees give the loss they give one by one, through the dense
    mask and through tree attention, and under bf16 autocast up to its rounding."""
    from dvvln.llm.loading import load_causal_lm

    model, tokenizer = load_causal_lm("embedded", dtype="fp32")
    records = step_records(0, []) + step_records(1, ["go forward to <a hallway with a sofa>"])
    examples, _ = tokenize_records(records, tokenizer, max_length=2048)
    rows = pack_examples(records, examples)
    assert sorted(len(r.members) for r in rows) == [2, 8]
    decoder, head = model_parts(model)
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    with torch.no_grad():
        packed = packed_loss_sum(model, collate_packed(rows, pad, mask_kind_for(model)), decoder, head,
                                 autocast_context("none"))
        tree = packed_loss_sum(model, collate_forest(rows), decoder, head, autocast_context("none"))
        unpacked = target_loss_sum(model, collate(examples, pad))
        # bf16 autocast: the matmul attention against the model's own (fused) attention
        tree_bf16 = packed_loss_sum(model, collate_forest(rows), decoder, head, autocast_context("bf16"))
        unpacked_bf16 = target_loss_sum(model, collate(examples, pad), "bf16")
    assert packed[1] == tree[1] == unpacked[1]
    assert float(packed[0]) == pytest.approx(float(unpacked[0]), rel=1e-5)
    assert float(tree[0]) == pytest.approx(float(unpacked[0]), rel=1e-5)
    assert float(tree_bf16[0]) == pytest.approx(float(unpacked_bf16[0]), rel=1e-2)


def test_decision_weight_weights_the_two_letters_alike_packed_or_not(tiny_llama):
    from dvvln.llm.loading import load_causal_lm
    from dvvln.train.config import TrainConfig
    from dvvln.env.errors import DataFormatError
    from dvvln.train.data import decision_weights

    model, tokenizer = load_causal_lm(tiny_llama, dtype="fp32")
    records = step_records(0, []) + step_records(1, ["go forward to <a hallway with a sofa>"])
    plain, _ = tokenize_records(records, tokenizer, max_length=2048)
    weighted, _ = tokenize_records(records, tokenizer, max_length=2048, decision_weight=4.0)
    assert [e.input_ids for e in weighted] == [e.input_ids for e in plain]
    for record, example in zip(records, weighted):
        if record["task"] != "cot":
            assert example.weights is None
            continue
        # exactly the letters after 'View match:' and 'Action:' (here "B" and "B"); the EOS counts once
        assert len(example.weights) == example.target_len and example.weights[-1] == 1.0
        marked = [tokenizer.decode([t]).strip()
                  for t, w in zip(example.input_ids[example.prompt_len:], example.weights) if w == 4.0]
        assert marked == ["B", "B"] and example.weights.count(1.0) == example.target_len - 2
    # the weighted loss is the plain one plus (4 - 1) times the letters' own loss
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    batch = collate(plain, pad)
    assert "weights" not in batch  # weight 1: the loss is summed exactly as before
    with torch.no_grad():
        logits = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]).logits[:, :-1]
        per_token = torch.nn.functional.cross_entropy(logits.transpose(1, 2), batch["labels"][:, 1:],
                                                      reduction="none", ignore_index=-100)
        letters = collate(weighted, pad)["weights"][:, 1:] == 4.0
        expected = float(per_token.sum() + 3.0 * per_token[letters].sum())
    decoder, head = model_parts(model)
    unpacked = _loss_and_grads(model, lambda: target_loss_sum(model, collate(weighted, pad)))
    assert int(letters.sum()) == 4 and unpacked[1] == sum(e.target_len for e in plain)
    assert unpacked[0] == pytest.approx(expected, rel=1e-5)
    assert unpacked[0] > _loss_and_grads(model, lambda: target_loss_sum(model, batch))[0]
    # packed, in both attentions and in the step layout: the same weighted loss and gradients
    for row_tokens in (4096, 0):
        rows = pack_examples(records, weighted, row_tokens=row_tokens)
        assert any(r.weights for r in rows) and not all(r.weights for r in rows)  # the MEV rows stay unweighted
        for attention in ("dense", "tree"):
            packed = _loss_and_grads(model, lambda: packed_loss_sum(
                model, collate_rows(rows, pad, attention, mask_kind_for(model)), decoder, head, autocast_context("none")))
            assert packed[1] == unpacked[1] and packed[0] == pytest.approx(unpacked[0], rel=1e-5), attention
            for name, grad in unpacked[2].items():
                assert torch.allclose(packed[2][name], grad, rtol=1e-4, atol=1e-6), (attention, name)
    # a CoT target without the two letters is an error naming the record, not an unweighted record
    with pytest.raises(ValueError, match="View match"):
        decision_weights(" Prediction: sofa.", [(0, 11), (11, 17)], 4.0)
    bad = dict(records[0], target=" Prediction: sofa. Action: B.", _line=7)
    with pytest.raises(DataFormatError, match="labels.jsonl.*line 7.*target"):
        tokenize_records([bad], tokenizer, max_length=2048, source="labels.jsonl", decision_weight=4.0)
    # the weight keys a resumed run only when it is not 1; it must be positive
    assert "decision_weight" not in TrainConfig(train="t", out="o").resume_key()
    assert TrainConfig(train="t", out="o", decision_weight=4.0).resume_key()["decision_weight"] == 4.0
    with pytest.raises(ValueError, match="decision_weight"):
        TrainConfig(train="t", out="o", decision_weight=0.0)
