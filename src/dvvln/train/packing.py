"""Shared-prefix packing: the records of one step that share the navigation prompt train
as one sequence.

Every label of a step repeats the same ~300-token navigation prompt: the CoT record's
prompt is it, and each TFV record is it plus a candidate and the question. Unpacked,
the trainer computes that prompt once per record. Packed, a row holds the shared
prefix once, then each record's remainder as a **branch**:

    [ shared prefix | branch 1 | branch 2 | ... ]

- a prefix token attends causally to the prefix;
- a branch token attends to the whole prefix and to its own branch up to itself, never
  to another branch (a block attention mask);
- position ids restart after the prefix in every branch, so each branch sees exactly
  the positions it has in its own unpacked sequence;
- the loss covers each record's target tokens only. A record's first target token may
  be predicted from the last prefix token (a CoT record's target follows its prompt),
  so the loss gathers, for every target token, the hidden state of the position that
  precedes it in that record's own sequence, wherever in the row it lies.

So the loss and its gradients equal the unpacked ones up to float rounding (tested).
Records are grouped by (episode, step, deviation) and, within a step, by a common token
prefix of at least ``min_shared`` tokens with the group's first record. Records with
their own prompt (MEV's masked instruction, the pretraining tasks' task lines) become
single-branch rows, batched under the token budget as before.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import torch
import torch.nn.functional as F

from dvvln.train.data import Example

MIN_SHARED = 32
"""Tokens two records must share from the start to pack into one row."""

PAD_BRANCH = -2
PREFIX = -1


@dataclass
class PackedRow:
    input_ids: list[int]
    position_ids: list[int]
    #: per token: PREFIX, or the index of the branch it belongs to
    branch: list[int]
    #: for each supervised token: the row position whose hidden state predicts it, and its id
    sources: list[int] = field(default_factory=list)
    targets: list[int] = field(default_factory=list)
    #: indices of the examples packed here
    members: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.input_ids)

    @property
    def target_len(self) -> int:
        return len(self.targets)


def common_prefix(sequences: Sequence[Sequence[int]]) -> int:
    if not sequences:
        return 0
    first = sequences[0]
    length = min(len(s) for s in sequences)
    for i in range(length):
        token = first[i]
        if any(s[i] != token for s in sequences[1:]):
            return i
    return length


def pack(examples: Sequence[Example], members: Sequence[int]) -> PackedRow:
    """One row from examples that share a prefix (a single example is a one-branch row)."""
    chosen = [examples[i] for i in members]
    shared = common_prefix([e.input_ids for e in chosen])
    if len(chosen) > 1:
        shared = min(shared, min(len(e) for e in chosen) - 1)  # every branch keeps at least one token
    else:
        shared = chosen[0].prompt_len
    row = PackedRow(list(chosen[0].input_ids[:shared]), list(range(shared)), [PREFIX] * shared,
                    members=list(members))
    for b, example in enumerate(chosen):
        start = len(row.input_ids)  # where this branch's first token sits in the row
        tail = example.input_ids[shared:]
        row.input_ids.extend(tail)
        row.position_ids.extend(range(shared, shared + len(tail)))
        row.branch.extend([b] * len(tail))

        def at(position: int) -> int:  # row index of the record's own position
            return position if position < shared else start + position - shared

        for t in range(max(example.prompt_len, 1), len(example)):
            row.sources.append(at(t - 1))
            row.targets.append(example.input_ids[t])
    return row


def pack_examples(records: Sequence[dict], examples: Sequence[Example], min_shared: int = MIN_SHARED) -> list[PackedRow]:
    """Rows for a whole training set: shared-prefix groups per step, the rest alone."""
    groups: dict[tuple, list[list[int]]] = {}
    order: list[tuple] = []
    for index, record in enumerate(records):
        if "episode_id" not in record or "step" not in record:
            key = ("alone", index)
        else:
            key = (record["episode_id"], record["step"], record.get("deviation"))
        if key not in groups:
            groups[key] = []
            order.append(key)
        clusters = groups[key]
        ids = examples[index].input_ids
        for cluster in clusters:
            head = examples[cluster[0]].input_ids
            if common_prefix([head[:min_shared], ids[:min_shared]]) >= min_shared:
                cluster.append(index)
                break
        else:
            clusters.append([index])
    return [pack(examples, cluster) for key in order for cluster in groups[key]]


def collate_packed(rows: Sequence[PackedRow], pad_id: int, mask_kind: str = "bool") -> dict[str, torch.Tensor]:
    """Right-padded rows with their block attention mask (batch, 1, L, L) and the
    flattened (row, position) sources and targets of the loss."""
    longest = max(len(r) for r in rows)
    ids = torch.full((len(rows), longest), pad_id, dtype=torch.long)
    positions = torch.zeros((len(rows), longest), dtype=torch.long)
    branch = torch.full((len(rows), longest), PAD_BRANCH, dtype=torch.long)
    for i, row in enumerate(rows):
        n = len(row)
        ids[i, :n] = torch.tensor(row.input_ids)
        positions[i, :n] = torch.tensor(row.position_ids)
        positions[i, n:] = torch.arange(longest - n) + (row.position_ids[-1] + 1 if n else 0)
        branch[i, :n] = torch.tensor(row.branch)
    causal = torch.ones((longest, longest), dtype=torch.bool).tril()
    same = (branch[:, :, None] == branch[:, None, :]) | (branch[:, None, :] == PREFIX)
    allowed = (causal[None] & same)[:, None]  # pads attend to the prefix and to each other: never an empty row
    if mask_kind == "float":
        mask = torch.zeros(allowed.shape, dtype=torch.float32).masked_fill(~allowed, torch.finfo(torch.float32).min)
    else:
        mask = allowed
    row_index = torch.tensor([i for i, r in enumerate(rows) for _ in r.sources], dtype=torch.long)
    sources = torch.tensor([s for r in rows for s in r.sources], dtype=torch.long)
    targets = torch.tensor([t for r in rows for t in r.targets], dtype=torch.long)
    return {"input_ids": ids, "position_ids": positions, "attention_mask": mask,
            "row_index": row_index, "sources": sources, "targets": targets}


def mask_kind_for(model) -> str:
    """SDPA takes a boolean mask; eager attention adds a float one."""
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    implementation = getattr(base.config, "_attn_implementation", "sdpa")
    return "bool" if implementation in ("sdpa", "flex_attention") else "float"


def packed_loss_sum(model, batch: dict[str, torch.Tensor], decoder, head, autocast_context,
                    device: str = "cpu") -> tuple[torch.Tensor, int]:
    """Summed cross-entropy over the packed rows' target tokens, and their count."""
    ids = batch["input_ids"].to(device)
    positions = batch["position_ids"].to(device)
    mask = batch["attention_mask"].to(device)
    rows, sources, targets = (batch[k].to(device) for k in ("row_index", "sources", "targets"))
    with autocast_context:
        if decoder is not None:
            hidden = decoder(input_ids=ids, attention_mask=mask, position_ids=positions).last_hidden_state
            logits = head(hidden[rows, sources])
        else:
            logits = model(input_ids=ids, attention_mask=mask, position_ids=positions).logits[rows, sources]
    return F.cross_entropy(logits.float(), targets, reduction="sum"), int(targets.numel())
