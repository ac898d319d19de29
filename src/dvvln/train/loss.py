"""The training loss: summed cross-entropy on target tokens only, with the LM head run
on target positions only (which saves most of its cost), under optional bf16 autocast;
and the mean validation loss built on it. Packed rows use train.packing's loss, which
takes the same (decoder, head) parts and autocast context."""

from __future__ import annotations

import contextlib
from typing import Sequence

import torch
import torch.nn.functional as F

from dvvln.train.config import TrainConfig
from dvvln.train.data import IGNORE_INDEX, Example, collate, plan_batches


def model_parts(model):
    """(decoder, lm_head) of a causal LM, looking through a PEFT wrapper."""
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    decoder = getattr(base, "model", None)
    head = base.get_output_embeddings()
    if decoder is None or head is None:
        return None, None
    return decoder, head


def autocast_context(kind: str, device: str = "cpu"):
    if kind == "bf16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def summed_cross_entropy(logits: torch.Tensor, targets: torch.Tensor, weights=None) -> torch.Tensor:
    """Cross-entropy summed over the target tokens, each times its weight when ``weights``
    is given (train.data.decision_weights); without weights, summed exactly as always."""
    if weights is None:
        return F.cross_entropy(logits.float(), targets, reduction="sum")
    return (F.cross_entropy(logits.float(), targets, reduction="none") * weights).sum()


def target_loss_sum(model, batch: dict[str, torch.Tensor], autocast: str = "none", device: str = "cpu") -> tuple[torch.Tensor, int]:
    """Summed cross-entropy over target tokens (each times its weight, where the batch
    has weights) and their count.

    The LM head is applied only where a target token is predicted: with ~10% of
    positions supervised, this skips most of the vocabulary projection.
    """
    input_ids = batch["input_ids"].to(device)
    attention_mask = batch["attention_mask"].to(device)
    labels = batch["labels"].to(device)[:, 1:]
    selected = labels != IGNORE_INDEX
    count = int(selected.sum())
    decoder, head = model_parts(model)
    with autocast_context(autocast, device):
        if decoder is not None:
            hidden = decoder(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
            logits = head(hidden[:, :-1][selected])
        else:
            logits = model(input_ids=input_ids, attention_mask=attention_mask).logits[:, :-1][selected]
    weights = batch["weights"].to(device)[:, 1:][selected] if "weights" in batch else None
    return summed_cross_entropy(logits, labels[selected], weights), count


@torch.no_grad()
def evaluate_loss(model, examples: Sequence[Example], pad_id: int, config: TrainConfig) -> float:
    """Mean target-token loss over examples (length-sorted batches, no padding waste)."""
    if not examples:
        return float("nan")
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    lengths = [len(e) for e in examples]
    batches = plan_batches(lengths, seed=0, epoch=0, batching="bucket",
                           batch_tokens=max(config.batch_tokens, max(lengths)),
                           max_batch_size=config.max_batch_size)
    for batch in batches:
        loss, n = target_loss_sum(model, collate([examples[i] for i in batch], pad_id), config.autocast, config.device)
        total += float(loss)
        count += n
    if was_training:
        model.train()
    return total / max(1, count)
