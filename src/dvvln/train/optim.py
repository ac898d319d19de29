"""The optimizer and its schedule: AdamW with weight-decay groups, the number of
optimizer steps, and linear warm-up then cosine decay of the learning rate."""

from __future__ import annotations

import math
from typing import Callable

import torch

from dvvln.train.config import TrainConfig


def make_optimizer(model, config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW. Following the usual bias-tuning practice, 1-D tensors (biases, norm
    weights) get no weight decay unless ``decay_1d``; LoRA matrices always do."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        (decay if param.dim() >= 2 or config.decay_1d else no_decay).append(param)
    groups = []
    if decay:
        groups.append({"params": decay, "weight_decay": config.weight_decay})
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    if not groups:
        raise ValueError("no trainable parameters")
    return torch.optim.AdamW(groups, lr=config.lr, betas=(0.9, 0.999), eps=1e-8)


def total_steps_for(config: TrainConfig, micro_per_epoch: int) -> int:
    if config.steps is not None:
        return int(config.steps)
    return max(1, math.ceil(config.epochs * micro_per_epoch / config.grad_accum))


def warmup_steps(config: TrainConfig, total_steps: int) -> int:
    """``warmup`` < 1 is a fraction of the run, otherwise a step count."""
    if config.warmup < 1:
        return max(0, int(round(config.warmup * total_steps)))
    return int(config.warmup)


def lr_lambda(total_steps: int, warmup: int, min_ratio: float) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        span = max(1, total_steps - warmup)
        progress = min(1.0, (step - warmup) / span)
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def make_lr_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig,
                      total_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up then cosine decay to ``min_lr_ratio`` over ``total_steps``."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda(total_steps, warmup_steps(config, total_steps), config.min_lr_ratio)
    )
