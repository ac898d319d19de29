"""Training to a wall-clock budget: time a few real micro-batches, then fix the step
count so that the stage ends by its deadline.

A cosine schedule needs its length up front, so a run that must fit a time budget
(the GPU recipe, train.recipe) measures before it starts: after the model is loaded
and the records are tokenized, ``time_micro_batches`` runs forward and backward on the
first micro-batches of the data order (their gradients are dropped and no optimizer
step is taken, so the weights are untouched), and :meth:`StepBudget.plan` turns the
time per step into a step count for the seconds left. The count is printed with the
measured tokens per second and becomes the run's ``steps``: ``--steps N`` reproduces
the run exactly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import torch

SAFETY = 1.05
"""Steps are planned at this many times the measured time per step (the optimizer
step and logging are not in the probe)."""


def synchronize(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def time_micro_batches(micro_loss: Callable[[Sequence[int]], tuple[torch.Tensor, int]], schedule, model,
                       probe: int, device: str) -> tuple[float, float]:
    """(seconds, tokens) per micro-batch, the mean over ``probe`` micro-batches after a
    first one that warms up kernels and allocators (with ``probe`` 1, that one counts)."""
    if probe < 1:
        raise ValueError(f"probe must be >= 1, got {probe}")
    seconds: list[float] = []
    tokens: list[int] = []
    for k in range(probe + 1 if probe > 1 else 1):
        batch = schedule.micro_batch(k)
        synchronize(device)
        began = time.perf_counter()
        loss_sum, count = micro_loss(batch)
        loss_sum.backward()
        synchronize(device)
        if k > 0 or probe == 1:
            seconds.append(time.perf_counter() - began)
            tokens.append(count)
    model.zero_grad(set_to_none=True)
    return sum(seconds) / len(seconds), sum(tokens) / len(tokens)


@dataclass(frozen=True)
class StepBudget:
    """A stage's deadline (a ``time.perf_counter()`` value) and how to plan for it."""

    deadline: float
    #: micro-batches timed after the warm-up one
    probe: int = 3
    #: at most this many passes over the data, however much time is left
    max_epochs: float = 1.0
    #: seconds kept back for saving the adapter at the end
    reserve: float = 5.0

    def plan(self, seconds_per_step: float, micro_per_epoch: int, grad_accum: int, tokens_per_second: float,
             log: Callable[[str], None] = print) -> int:
        """The step count that ends the stage by the deadline (at least 1), logged."""
        left = self.deadline - time.perf_counter() - self.reserve
        steps_per_epoch = max(1, math.ceil(micro_per_epoch / grad_accum))
        cap = max(1, math.floor(self.max_epochs * steps_per_epoch))
        fit = int(max(left, 0.0) // (seconds_per_step * SAFETY))
        steps = max(1, min(cap, fit))
        epochs = steps / steps_per_epoch
        if fit > cap:
            reason = f"capped at {self.max_epochs:g} epochs"
        else:
            reason = f"{left:.0f} s left" if left > 0 else "the budget is spent"
        log(f"measured {tokens_per_second:,.0f} tokens/s ({seconds_per_step:.3f} s per step); planning {steps:,} "
            f"step{'s' if steps != 1 else ''} = {epochs:.2f} epochs ({reason}; --steps {steps} reproduces this run)")
        if epochs < 1.0:
            log(f"note: the budget covers {epochs:.0%} of one pass over the records; the rest are not seen")
        return steps
