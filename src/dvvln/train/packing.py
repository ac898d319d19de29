"""Shared-prefix packing: records that begin with the same tokens train as one sequence,
their common beginning computed once.

Every label of a step repeats the same ~300-token navigation prompt: the CoT record's
prompt is it, and each TFV record is it plus a candidate and the question. The steps of
one episode share more: the task line and the instruction open every one of their
prompts (the MEV records of an episode share theirs, with the instruction masked).
Unpacked, the trainer computes all of it once per record. Packed, a row holds the
records' **prefix tree**: each run of tokens that several records begin with appears
once, as a node, and each record is a path from the root node to a leaf::

    [ task + instruction | step 0 observation | step 0 CoT | TFV True | TFV False | step 1 ... ]

- a token attends to the tokens of its own node up to itself and to every token of the
  nodes above it on its path, never to a sibling branch (a tree attention mask);
- position ids are each token's position in its own record, so each record sees
  exactly the positions it has in its own unpacked sequence;
- the loss covers each record's target tokens only, and for every target token gathers
  the hidden state of the position that precedes it in that record's own sequence,
  wherever in the row that lies (a CoT record's first target token is predicted from
  the last token of a shared node).

So the loss and its gradients equal the unpacked ones up to float rounding (tested).
A step's records that share the navigation prompt form a cluster, and the clusters of
one episode that begin alike fill rows of at most ``row_tokens`` tokens (pack_examples).
Longer rows share more, but below a short root more of their tokens attend through the
masked block of tree attention (train.tree_attention), where every pair of the row costs,
masked or not. Records without an episode, or sharing nothing, are one-node rows batched
under the token budget as before. A micro-batch of rows is collated for tree attention
(collate_forest: end to end, unpadded) or for a dense (L, L) tree mask (collate_packed).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Sequence

import torch

from dvvln.train.config import PACKED_ATTENTION, PACKING_ROW_TOKENS
from dvvln.train.data import Example
from dvvln.train.loss import summed_cross_entropy
from dvvln.train.tree_attention import TreeLayout, row_blocks, use_tree_attention

MIN_SHARED = 32
"""Tokens two records must share from the start to pack into one row."""


@dataclass
class PackedRow:
    input_ids: list[int]
    position_ids: list[int]
    #: per token: the index of the tree node it belongs to
    node: list[int]
    #: per node: the index of its parent node (-1 for a root)
    parents: list[int]
    #: for each supervised token: the row position whose hidden state predicts it, and its id
    sources: list[int] = field(default_factory=list)
    targets: list[int] = field(default_factory=list)
    #: per supervised token, its loss weight (train.data.decision_weights); empty: all 1
    weights: list[float] = field(default_factory=list)
    #: indices of the examples packed here
    members: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.input_ids)

    @property
    def target_len(self) -> int:
        return len(self.targets)

    def ancestors(self) -> torch.Tensor:
        """(nodes, nodes) bool: [n, m] when m is n or above n on its path."""
        count = len(self.parents)
        table = torch.eye(count, dtype=torch.bool)
        for n, parent in enumerate(self.parents):  # parents come before their children
            if parent >= 0:
                table[n] |= table[parent]
        return table


def common_prefix(sequences: Sequence[Sequence[int]], start: int = 0) -> int:
    """How many tokens from ``start`` on all sequences share (a binary search over
    slice comparisons, which run in C)."""
    if not sequences:
        return 0
    first = sequences[0]
    low, high = 0, min(len(s) for s in sequences) - start
    while low < high:
        mid = (low + high + 1) // 2
        if all(s[start:start + mid] == first[start:start + mid] for s in sequences[1:]):
            low = mid
        else:
            high = mid - 1
    return max(low, 0)


Paths = dict[int, list[tuple[int, int, int]]]
"""Per member: (row start, first depth, end depth) of each node on its path."""


def add_node(row: PackedRow, paths: Paths, group: Sequence[int], depth: int, end: int, parent: int,
             tokens: Sequence[int]) -> int:
    """Append the node holding positions ``depth:end`` of ``tokens``, shared by ``group``."""
    node, start = len(row.parents), len(row.input_ids)
    row.parents.append(parent)
    row.input_ids.extend(tokens[depth:end])
    row.position_ids.extend(range(depth, end))
    row.node.extend([node] * (end - depth))
    for m in group:
        paths[m].append((start, depth, end))
    return node


def add_targets(row: PackedRow, examples: Sequence[Example], paths: Paths) -> PackedRow:
    """Each member's target tokens, each gathered from the row index of the position
    before it on that member's own path."""
    weighted = any(examples[m].weights is not None for m in row.members)
    for m in row.members:
        example, path = examples[m], paths[m]

        def at(position: int) -> int:  # row index of the record's own position
            for start, depth, end in path:
                if depth <= position < end:
                    return start + position - depth
            raise AssertionError("position outside the record's path")

        for t in range(max(example.prompt_len, 1), len(example)):
            row.sources.append(at(t - 1))
            row.targets.append(example.input_ids[t])
            if weighted:
                row.weights.append(example.weights[t - example.prompt_len] if example.weights is not None else 1.0)
    return row


def pack(examples: Sequence[Example], members: Sequence[int]) -> PackedRow:
    """One row holding the prefix tree of the given examples (one example: one node)."""
    row = PackedRow([], [], [], [], members=list(members))
    paths: Paths = {m: [] for m in members}
    pending = [(list(members), 0, -1)]  # (members below this node, depth it starts at, parent node)
    while pending:  # depth first, so a node always follows its parent
        group, depth, parent = pending.pop()
        sequences = [examples[m].input_ids for m in group]
        end = depth + common_prefix(sequences, depth)
        node = add_node(row, paths, group, depth, end, parent, sequences[0])
        children: dict[int, list[int]] = {}
        for m, sequence in zip(group, sequences):
            if len(sequence) > end:
                children.setdefault(sequence[end], []).append(m)
        pending.extend((child, end, node) for child in reversed(list(children.values())))
    return add_targets(row, examples, paths)


def pack_step(examples: Sequence[Example], members: Sequence[int]) -> PackedRow:
    """The step layout: the members' common beginning once (each keeps at least one token
    of its own), then each member's remainder as a branch of its own."""
    row = PackedRow([], [], [], [], members=list(members))
    paths: Paths = {m: [] for m in members}
    sequences = [examples[m].input_ids for m in members]
    end = common_prefix(sequences)
    if len(members) > 1:
        end = min(end, min(len(s) for s in sequences) - 1)
    root = add_node(row, paths, members, 0, end, -1, sequences[0])
    for m, sequence in zip(members, sequences):
        if len(sequence) > end:
            add_node(row, paths, [m], end, len(sequence), root, sequence)
    return add_targets(row, examples, paths)


def tree_tokens(examples: Sequence[Example], members: Sequence[int]) -> int:
    """Tokens of the members' prefix tree: each record adds what lies past its longest
    common beginning with those before it."""
    total = 0
    for k, index in enumerate(members):
        ids = examples[index].input_ids
        total += len(ids) - max((common_prefix([examples[m].input_ids, ids]) for m in members[:k]), default=0)
    return total


def pack_examples(records: Sequence[dict], examples: Sequence[Example], min_shared: int = MIN_SHARED,
                  row_tokens: int = PACKING_ROW_TOKENS) -> list[PackedRow]:
    """Rows for a whole training set, in two passes. First the records of one step
    (episode, step, deviation) that begin alike (``min_shared`` tokens) form a cluster:
    the navigation prompt's records, CoT and TFV. Then the clusters of one episode that
    begin alike fill rows of at most ``row_tokens`` tokens, a cluster never split. A
    cluster longer than that, and a record without an episode, is a row of its own.
    ``row_tokens=0``: the step layout, each cluster a row of its own (``pack_step``).
    Rows follow the order in which their first steps first appear."""
    steps: dict[tuple, list[list[int]]] = {}  # in order of first appearance
    for index, record in enumerate(records):
        if "episode_id" not in record or "step" not in record:
            steps[("alone", index)] = [[index]]
            continue
        found = steps.setdefault((record["episode_id"], record["step"], record.get("deviation")), [])
        for cluster in found:
            if common_prefix([examples[cluster[0]].input_ids, examples[index].input_ids]) >= min_shared:
                cluster.append(index)
                break
        else:
            found.append([index])
    clusters = [cluster for found in steps.values() for cluster in found]
    if row_tokens == 0:
        return [pack_step(examples, cluster) for cluster in clusters]
    # A cluster joining a row adds at most its own tree less what its first record shares
    # with the row's first record (sharing more with another member only saves more), so
    # a row's count is an upper bound of its length, found with one comparison a row.
    open_rows: dict[object, list[list]] = {}  # episode -> [[members, tokens at most]]
    rows: list[list[int]] = []
    for cluster in clusters:
        episode, size = records[cluster[0]].get("episode_id"), tree_tokens(examples, cluster)
        best, most = None, min_shared - 1
        for row in open_rows.get(episode, []) if episode is not None else []:
            shared = common_prefix([examples[row[0][0]].input_ids, examples[cluster[0]].input_ids])
            if shared > most and row[1] + size - shared <= row_tokens:
                best, most = row, shared
        if best is not None:
            best[0].extend(cluster)
            best[1] += size - most
            continue
        row = [list(cluster), size]
        rows.append(row[0])
        if episode is not None:
            open_rows.setdefault(episode, []).append(row)
    return [pack(examples, members) for members in rows]


def collate_packed(rows: Sequence[PackedRow], pad_id: int, mask_kind: str = "bool") -> dict[str, torch.Tensor]:
    """Right-padded rows with their tree attention mask (batch, 1, L, L): boolean for
    SDPA, additive float for eager attention; and the flattened (row, position) sources
    and targets of the loss."""
    longest = max(len(r) for r in rows)
    ids = torch.full((len(rows), longest), pad_id, dtype=torch.long)
    positions = torch.zeros((len(rows), longest), dtype=torch.long)
    allowed = torch.zeros((len(rows), longest, longest), dtype=torch.bool)
    causal = torch.ones((longest, longest), dtype=torch.bool).tril()
    for i, row in enumerate(rows):
        n, node = len(row), torch.tensor(row.node, dtype=torch.long)
        ids[i, :n] = torch.tensor(row.input_ids)
        positions[i, :n] = torch.tensor(row.position_ids)
        positions[i, n:] = torch.arange(longest - n) + (row.position_ids[-1] + 1 if n else 0)
        allowed[i, :n, :n] = row.ancestors()[node[:, None], node[None, :]] & causal[:n, :n]
        allowed[i, n:] = causal[n:]  # a pad attends to all before it: never an empty row, and nothing attends to it
    allowed = allowed[:, None]
    if mask_kind == "float":
        mask = torch.zeros(allowed.shape, dtype=torch.float32).masked_fill(~allowed, torch.finfo(torch.float32).min)
    else:
        mask = allowed
    row_index = torch.tensor([i for i, r in enumerate(rows) for _ in r.sources], dtype=torch.long)
    sources = torch.tensor([s for r in rows for s in r.sources], dtype=torch.long)
    targets = torch.tensor([t for r in rows for t in r.targets], dtype=torch.long)
    return {"input_ids": ids, "position_ids": positions, "attention_mask": mask,
            "row_index": row_index, "sources": sources, "targets": targets, **row_weights(rows)}


def row_weights(rows: Sequence[PackedRow]) -> dict[str, torch.Tensor]:
    """{"weights": per supervised token} when a row is weighted, else nothing (an
    unweighted loss is summed as before, to the bit)."""
    if not any(r.weights for r in rows):
        return {}
    return {"weights": torch.tensor([w for r in rows for w in (r.weights or [1.0] * len(r.targets))])}


def collate_forest(rows: Sequence[PackedRow]) -> dict:
    """The rows one after another as one sequence (batch of 1, no padding) with their
    tree layout for tree attention (train.tree_attention), and the loss's sources and
    targets in that sequence."""
    layout, ids, positions, sources, targets, offset = [], [], [], [], [], 0
    for row in rows:
        layout.append((offset, offset + len(row), row_blocks(row.node, row.parents)))
        ids.extend(row.input_ids)
        positions.extend(row.position_ids)
        sources.extend(offset + s for s in row.sources)
        targets.extend(row.targets)
        offset += len(row)
    return {"input_ids": torch.tensor([ids], dtype=torch.long),
            "position_ids": torch.tensor([positions], dtype=torch.long),
            "tree_layout": TreeLayout(layout),
            "row_index": torch.zeros(len(sources), dtype=torch.long),
            "sources": torch.tensor(sources, dtype=torch.long), "targets": torch.tensor(targets, dtype=torch.long),
            **row_weights(rows)}


def collate_rows(rows: Sequence[PackedRow], pad_id: int, attention: str, mask_kind: str = "bool") -> dict:
    """A micro-batch of rows for ``attention``: "tree" (collate_forest) or "dense" (collate_packed)."""
    if attention == "tree":
        return collate_forest(rows)
    if attention == "dense":
        return collate_packed(rows, pad_id, mask_kind)
    raise ValueError(f"unknown packed attention {attention!r}: expected one of {', '.join(PACKED_ATTENTION)}")


def mask_kind_for(model) -> str:
    """For a dense mask: SDPA takes a boolean one; eager attention adds a float one."""
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    implementation = getattr(base.config, "_attn_implementation", "sdpa")
    return "bool" if implementation in ("sdpa", "flex_attention") else "float"


def packed_loss_sum(model, batch: dict[str, torch.Tensor], decoder, head, autocast_context,
                    device: str = "cpu") -> tuple[torch.Tensor, int]:
    """Summed cross-entropy over the packed rows' target tokens (each times its weight,
    where the rows have weights), and their count."""
    ids = batch["input_ids"].to(device)
    positions = batch["position_ids"].to(device)
    rows, sources, targets = (batch[k].to(device) for k in ("row_index", "sources", "targets"))
    if "tree_layout" in batch:  # a forest sequence (collate_forest)
        inputs = {"tree_layout": batch["tree_layout"].to(device)}
        attention = use_tree_attention(model)
    else:
        inputs = {"attention_mask": batch["attention_mask"].to(device)}
        attention = contextlib.nullcontext()
    with autocast_context, attention:
        if decoder is not None:
            hidden = decoder(input_ids=ids, position_ids=positions, **inputs).last_hidden_state
            logits = head(hidden[rows, sources])
        else:
            logits = model(input_ids=ids, position_ids=positions, **inputs).logits[rows, sources]
    weights = batch["weights"].to(device) if "weights" in batch else None
    return summed_cross_entropy(logits, targets, weights), int(targets.numel())
