"""Tree attention: the packed rows (train.packing) of a micro-batch as one sequence,
without padding, each row attended in two blocks.

Through a dense (L, L) tree mask, every row of a batch is padded to the longest, and
all its tokens go through one masked attention call. Here the rows lie end to end
(collate_forest), and each row is two calls (row_blocks): its root node, the prompt its
records share and most of the row, attends causally within itself; the short branches
below it (a CoT target, the TFV candidates) attend to the row through the tree mask,
all in one call (on CPU a call costs far more than a branch's few scores: one call per
node measured no faster than the dense mask, docs/training.md section 3).

Under bf16 autocast a block is two bf16 matmuls and a softmax (``attend``), which on
CPU is 1.5-3.4x as fast as PyTorch's fused CPU attention at these lengths (a few
hundred tokens), with the same rounding as transformers' eager attention under autocast;
in fp32 it is PyTorch's fused attention, which is faster there.

The function is registered with transformers' ``AttentionInterface`` under ``ATTENTION``;
``use_tree_attention`` switches a model to it for the packed forward passes only. Loss
and gradients equal the unpacked ones up to float rounding (tested).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from transformers import AttentionInterface

ATTENTION = "dvvln_tree"


@dataclass
class Block:
    """Query tokens ``start:end`` of a row attend to its tokens ``0:keys`` through
    ``mask`` (queries x keys)."""

    start: int
    end: int
    keys: int
    mask: torch.Tensor


@dataclass
class TreeLayout:
    """The rows of one forest sequence: per row its range in the sequence and its
    blocks, which cover the row's tokens in order."""

    rows: list[tuple[int, int, list[Block]]]

    @property
    def tokens(self) -> int:
        return self.rows[-1][1] if self.rows else 0

    def to(self, device) -> "TreeLayout":
        """The layout with its masks on ``device`` (moved once, not in every layer)."""
        return TreeLayout([(start, end, [Block(b.start, b.end, b.keys, b.mask.to(device)) for b in blocks])
                           for start, end, blocks in self.rows])


def row_blocks(node_of_token: Sequence[int], parents: Sequence[int]) -> list[Block]:
    """A packed row's attention in two blocks: the root node's tokens (the shared prompt,
    most of the row) attend causally among themselves, with no mask and no pair beyond
    the root; the tokens below it attend to the row through the tree mask. One call for
    the many short branches instead of one each: on CPU a call costs far more than its
    few scores."""
    length = len(node_of_token)
    nodes = torch.tensor(node_of_token, dtype=torch.long)
    if length == 0 or nodes[0] != 0 or parents[0] != -1 or any(p < 0 for p in parents[1:]):
        raise ValueError("a packed row starts with its root node, the one node without a parent")
    root = int((nodes == 0).sum())
    if bool((nodes[:root] != 0).any()):
        raise ValueError("a packed row's root node is its first run of tokens")
    blocks = [Block(0, root, root, torch.ones((root, root), dtype=torch.bool).tril())]
    if root < length:
        count = len(parents)
        above = torch.eye(count, dtype=torch.bool)  # [n, m]: m is n or above n on its path
        for n, parent in enumerate(parents):
            if parent >= 0:
                above[n] |= above[parent]
        below = nodes[root:]
        mask = above[below[:, None], nodes[None, :]] & torch.ones((length, length), dtype=torch.bool).tril()[root:]
        blocks.append(Block(root, length, length, mask))
    return blocks


def attend(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, mask: torch.Tensor,
           scaling: float) -> torch.Tensor:
    """Masked attention as two matmuls and a softmax: query (1, H, n, D), key and value
    (1, Hkv, m, D), mask (n, m). A group of query heads shares its key-value head
    without copying it. The scores are in the inputs' precision (bf16 under autocast,
    as transformers' eager attention computes them), the softmax accumulates in fp32."""
    batch, heads, n, dim = query.shape
    kv_heads, m = key.shape[1], key.shape[2]
    groups = heads // kv_heads
    scores = torch.matmul((query * scaling).reshape(batch, kv_heads, groups * n, dim), key.transpose(-1, -2))
    scores = scores.view(batch, kv_heads, groups, n, m).masked_fill(~mask, float("-inf"))
    probs = torch.softmax(scores, dim=-1).view(batch, kv_heads, groups * n, m)
    return torch.matmul(probs, value).view(batch, heads, n, dim)


def tree_attention_forward(module, query, key, value, attention_mask=None, dropout: float = 0.0,
                           scaling: float | None = None, tree_layout: TreeLayout | None = None, **kwargs):
    """transformers attention function: query (1, H, T, D), key and value (1, Hkv, T, D)
    of a forest sequence; returns (1, T, H, D) and no weights."""
    if tree_layout is None:
        raise RuntimeError(f"attention {ATTENTION!r} needs the packed rows' tree_layout")
    if query.shape[0] != 1 or query.shape[2] != tree_layout.tokens:
        raise RuntimeError(f"tree attention: a forest of {tree_layout.tokens} tokens, got query {tuple(query.shape)}")
    if dropout:
        raise RuntimeError("tree attention has no attention dropout")
    if torch.is_autocast_enabled(query.device.type):  # cast once here, not again for every block's slice
        dtype = torch.get_autocast_dtype(query.device.type)
        query, key, value = (t.to(dtype) for t in (query, key, value))
    scaling = query.shape[-1] ** -0.5 if scaling is None else scaling
    outputs = []
    for row_start, _, blocks in tree_layout.rows:
        for block in blocks:
            q = query[:, :, row_start + block.start:row_start + block.end]
            k, v = (t[:, :, row_start:row_start + block.keys] for t in (key, value))
            mask = block.mask
            if q.dtype in (torch.bfloat16, torch.float16):
                outputs.append(attend(q, k, v, mask, scaling))
            else:
                outputs.append(F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scaling, enable_gqa=True))
    return torch.cat(outputs, dim=2).transpose(1, 2).contiguous(), None


AttentionInterface.register(ATTENTION, tree_attention_forward)


@contextlib.contextmanager
def use_tree_attention(model):
    """Run the model's attention through ``tree_attention_forward`` inside the block."""
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    config = base.config
    previous = config._attn_implementation
    config._attn_implementation = ATTENTION
    try:
        yield
    finally:
        config._attn_implementation = previous
