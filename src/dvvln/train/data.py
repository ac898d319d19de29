"""Training examples: JSONL records -> token ids with a target-only loss mask -> batches.

Prompt and target are tokenized separately and concatenated, so the boundary of the
loss mask is exact (no BPE merge across it) and the model is trained on the same
token sequence it will see when generating after the prompt. An EOS token ends every
target so a tuned model learns to stop after ``Action: X.``.

Batches are planned per epoch from ``(seed, epoch)`` alone, which is what lets a
resumed run see exactly the same data order as an uninterrupted one.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import torch

from dvvln.agent.parser import letter_spans, prediction_span
from dvvln.agent.prompts import FINETUNE_TASKS, PRETRAIN_TASKS, TASKS, VERIFIER_TASKS
from dvvln.env.datasets import open_text
from dvvln.env.errors import DataFormatError
from dvvln.env.observations import DEFAULT_OPTION_ORDER, OPTION_ORDERS

IGNORE_INDEX = -100

STAGES: dict[str, tuple[str, ...]] = {
    "pretrain": PRETRAIN_TASKS,
    "finetune": FINETUNE_TASKS,
    "verifier": VERIFIER_TASKS,
    "all": TASKS,
}
"""Which record tasks a training stage uses (paper: pretrain on Pred/VM/Act, then
finetune on the full CoT; the verifier stage is an explicit extension)."""


def tasks_for(stage: str, tasks: Optional[Sequence[str]] = None) -> tuple[str, ...]:
    """Explicit ``tasks`` win over the stage's default list."""
    if tasks:
        unknown = [t for t in tasks if t not in TASKS]
        if unknown:
            raise ValueError(f"unknown tasks {unknown}: expected some of {list(TASKS)}")
        return tuple(tasks)
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}: expected one of {sorted(STAGES)}")
    return STAGES[stage]


def records_option_order(records: Sequence[dict], source: Path | str) -> str:
    """The one option order a training set was lettered in (``dvvln labels
    --option-order``); records written before the field existed are left-to-right. A
    set mixing orders would teach the letters nothing, so it is refused."""
    def where(record: dict) -> str:
        return f"line {record.get('_line', '?')} ({record.get('episode_id', '?')} step {record.get('step', '?')})"

    found: Optional[tuple[str, dict]] = None
    for record in records:
        order = record.get("option_order", DEFAULT_OPTION_ORDER)
        if order not in OPTION_ORDERS:
            raise DataFormatError(f"unknown option order {order!r} (expected one of {', '.join(OPTION_ORDERS)})",
                                  file=source, record=where(record), field="option_order")
        if found is None:
            found = (order, record)
        elif order != found[0]:
            raise DataFormatError(f"option order {order!r}, but line {found[1].get('_line', '?')} has {found[0]!r}: "
                                  "one training set must use one order", file=source, record=where(record),
                                  field="option_order")
    return found[0] if found else DEFAULT_OPTION_ORDER


def read_records(path: Path | str, tasks: Optional[Iterable[str]] = None, limit: Optional[int] = None) -> list[dict]:
    """Read training JSONL (plain, .xz or .gz), validating each record; keep only the
    given tasks."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training file {path} does not exist")
    wanted = set(tasks) if tasks is not None else None
    records: list[dict] = []
    with open_text(path) as handle:
        for line_no, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as error:
                raise DataFormatError(f"not valid JSON ({error.msg})", file=path, record=f"line {line_no}") from error
            if not isinstance(record, dict):
                raise DataFormatError("expected a JSON object", file=path, record=f"line {line_no}")
            for key in ("task", "prompt", "target"):
                value = record.get(key)
                if not isinstance(value, str) or (key != "target" and not value):
                    raise DataFormatError(
                        "missing or not a non-empty string", file=path, record=f"line {line_no}", field=key
                    )
            if not record["target"].strip():
                raise DataFormatError("target is empty", file=path, record=f"line {line_no}", field="target")
            if wanted is not None and record["task"] not in wanted:
                continue
            record["_line"] = line_no
            records.append(record)
            if limit is not None and len(records) >= limit:
                break
    return records


def step_key(record: dict) -> tuple:
    """A labelled state: (episode, step, deviation); deviation is None on the reference path."""
    return (record["episode_id"], record["step"], record.get("deviation"))


def draw_steps(records: Iterable[dict], n: int, seed: int) -> set[tuple]:
    """N states drawn with ``random.Random(seed)`` from those of the cot records, in a
    fixed order (sorted by repr), so every benchmark drawing with one seed from one file
    scores the same steps."""
    steps = sorted({step_key(r) for r in records if r["task"] == "cot"}, key=repr)
    return set(random.Random(seed).sample(steps, min(n, len(steps))))


@dataclass
class Example:
    input_ids: list[int]
    prompt_len: int
    task: str
    #: per target token, the weight of its loss; None: every target token counts once
    weights: Optional[list[float]] = None

    def __len__(self) -> int:
        return len(self.input_ids)

    @property
    def target_len(self) -> int:
        return len(self.input_ids) - self.prompt_len


def tokenize_records(
    records: Sequence[dict],
    tokenizer,
    max_length: int = 1024,
    add_eos: bool = True,
    source: str = "records",
    decision_weight: float = 1.0,
) -> tuple[list[Example], int]:
    """Token ids per record; prompts longer than the budget are cut from the left
    (the instruction and the cue stay at the right end). Returns (examples, truncated).
    ``decision_weight`` != 1: the loss of a CoT target's deciding letters (after
    'View match:' and 'Action:') counts that many times (``decision_weights``)."""
    if not records:
        return [], 0
    prompt_ids = tokenizer([r["prompt"] for r in records], add_special_tokens=True)["input_ids"]
    targets = tokenizer([r["target"] for r in records], add_special_tokens=False,
                        return_offsets_mapping=decision_weight != 1.0)
    target_ids = targets["input_ids"]
    eos = tokenizer.eos_token_id
    if add_eos and eos is None:
        raise ValueError("tokenizer has no EOS token; pass add_eos=False")
    examples = []
    truncated = 0
    for index, (record, prompt, target) in enumerate(zip(records, prompt_ids, target_ids)):
        weights = None
        if decision_weight != 1.0 and record["task"] == "cot":
            try:
                weights = decision_weights(record["target"], targets["offset_mapping"][index], decision_weight)
            except ValueError as error:
                raise DataFormatError(str(error), file=source, record=f"line {record.get('_line', '?')}",
                                      field="target") from None
            weights += [1.0] if add_eos else []
        target = list(target) + ([eos] if add_eos else [])
        if len(target) >= max_length:
            raise DataFormatError(
                f"target has {len(target)} tokens, max_length is {max_length}",
                file=source, record=f"line {record.get('_line', '?')}", field="target",
            )
        room = max_length - len(target)
        if len(prompt) > room:
            prompt = prompt[-room:]
            truncated += 1
        examples.append(Example(list(prompt) + target, len(prompt), record["task"], weights))
    return examples, truncated


def cot_token_parts(target: str, offsets: Sequence[tuple[int, int]]) -> list[str]:
    """Per token of a CoT target (its character ``offsets``): "letters" where it overlaps
    a deciding letter (agent.parser.letter_spans), "landmark" where it overlaps the
    Prediction (agent.parser.prediction_span), else "fixed words"."""
    letters, landmark = letter_spans(target), prediction_span(target)

    def part(first: int, last: int) -> str:
        if any(first < stop and begin < last for begin, stop in letters):
            return "letters"
        if landmark is not None and first < landmark[1] and landmark[0] < last:
            return "landmark"
        return "fixed words"

    return [part(first, last) for first, last in offsets]


def decision_weights(target: str, offsets: Sequence[tuple[int, int]], weight: float) -> list[float]:
    """Per token of a CoT target: ``weight`` for its deciding letters (cot_token_parts),
    1 for the others."""
    if len(letter_spans(target)) != 2:
        raise ValueError(f"CoT target {target!r} has no 'View match: X' and 'Action: X' letters to weight")
    return [weight if part == "letters" else 1.0 for part in cot_token_parts(target, offsets)]


def plan_batches(
    lengths: Sequence[int],
    seed: int,
    epoch: int,
    batching: str = "bucket",
    batch_tokens: int = 4096,
    batch_size: int = 8,
    max_batch_size: int = 64,
    pool_batches: int = 50,
) -> list[list[int]]:
    """Index batches for one epoch, a pure function of (lengths, seed, epoch, settings).

    ``bucket``: shuffle, cut into pools of about ``pool_batches`` batches, sort each
    pool by length and pack batches whose padded size (rows x longest) stays within
    ``batch_tokens``; then shuffle the batch order. Little padding, still random.
    ``random``: shuffled fixed-size batches (the naive baseline).
    """
    n = len(lengths)
    if n == 0:
        return []
    rng = random.Random(f"{seed}:{epoch}")
    order = list(range(n))
    rng.shuffle(order)
    if batching == "random":
        return [order[i : i + batch_size] for i in range(0, n, batch_size)]
    if batching != "bucket":
        raise ValueError(f"unknown batching {batching!r}: expected bucket or random")
    if max(lengths) > batch_tokens:
        raise ValueError(
            f"batch_tokens={batch_tokens} is smaller than the longest example ({max(lengths)} tokens)"
        )
    mean = sum(lengths) / n
    pool_size = max(1, int(pool_batches * max(1.0, batch_tokens / mean)))
    batches: list[list[int]] = []
    for start in range(0, n, pool_size):
        pool = sorted(order[start : start + pool_size], key=lambda i: lengths[i])
        current: list[int] = []
        longest = 0
        for index in pool:
            new_longest = max(longest, lengths[index])
            if current and (new_longest * (len(current) + 1) > batch_tokens or len(current) >= max_batch_size):
                batches.append(current)
                current, new_longest = [], lengths[index]
            current.append(index)
            longest = new_longest
        if current:
            batches.append(current)
    rng.shuffle(batches)
    return batches


def collate(examples: Sequence[Example], pad_id: int) -> dict[str, torch.Tensor]:
    """Right-padded ids, attention mask, and labels that are IGNORE_INDEX outside targets."""
    longest = max(len(e) for e in examples)
    ids = torch.full((len(examples), longest), pad_id, dtype=torch.long)
    mask = torch.zeros((len(examples), longest), dtype=torch.long)
    labels = torch.full((len(examples), longest), IGNORE_INDEX, dtype=torch.long)
    weighted = any(e.weights is not None for e in examples)
    weights = torch.ones((len(examples), longest)) if weighted else None
    for row, example in enumerate(examples):
        length = len(example)
        ids[row, :length] = torch.tensor(example.input_ids, dtype=torch.long)
        mask[row, :length] = 1
        labels[row, example.prompt_len : length] = torch.tensor(example.input_ids[example.prompt_len :], dtype=torch.long)
        if weights is not None and example.weights is not None:
            weights[row, example.prompt_len : length] = torch.tensor(example.weights)
    batch = {"input_ids": ids, "attention_mask": mask, "labels": labels}
    if weights is not None:  # only then: an unweighted loss is summed as before, to the bit
        batch["weights"] = weights
    return batch
