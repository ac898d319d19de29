"""Numerics of the HF backend: which arithmetic a model runs in, and the pieces that
keep it fast without changing a number.

Owns the CPU kernel family and native-bf16 detection, the ``autocast="auto"``
choice, the ``numerics`` label runs record with every episode, the bf16 autocast
contexts (decoding, and scoring with fp32 output logits), the bf16 weight copies
(:func:`precast_linear_weights`) and the fp32 scoring head (:class:`ExactScoringHead`).
"""

from __future__ import annotations

import contextlib
from functools import lru_cache
from pathlib import Path
from typing import Optional

import torch


@lru_cache(maxsize=1)
def cpu_kernel_family() -> str:
    """``cpu-<torch's vector ISA>`` plus ``-bf16`` where bf16 is native, e.g.
    ``cpu-avx512-bf16``: the CPUs on which the same model computes the same numbers."""
    try:
        capability = str(torch.backends.cpu.get_cpu_capability()).lower()
    except (AttributeError, RuntimeError):
        capability = "unknown"
    return f"cpu-{capability}" + ("-bf16" if cpu_has_fast_bf16() else "")


@lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """True when the CPU has native bf16 matrix instructions (AVX512-BF16 or AMX),
    where bf16 autocast speeds up prefill about 3x; elsewhere it is emulated."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_autocast(autocast: bool | str, device: torch.device, dtype: torch.dtype) -> bool:
    """The backend's ``autocast`` argument as a flag: "auto" runs fp32 weights on a CPU
    with native bf16 under bf16 autocast; True/False force it."""
    if autocast == "auto":
        autocast = device.type == "cpu" and dtype == torch.float32 and cpu_has_fast_bf16()
    return bool(autocast)


def numerics_label(device: torch.device, dtype: torch.dtype, autocast: bool, exact_scores: bool) -> str:
    """The arithmetic the results come from, e.g. ``cpu-avx512-bf16:float32+bf16-autocast``:
    the same seed gives the same trajectories only on the same path (bf16 autocast
    rounds differently from fp32, and the kernels differ between CPUs with and
    without native bf16), so runs record it with every episode. ``exact_scores``:
    scoring runs through an :class:`ExactScoringHead`."""
    device_name = cpu_kernel_family() if device.type == "cpu" else device.type
    path = f"{device_name}:{str(dtype).replace('torch.', '')}"
    if autocast:
        path += "+bf16-autocast"
        if exact_scores:
            path += "+fp32-scores"
    return path


def precision(device_type: str, autocast: bool):
    """The context a forward runs in: bf16 autocast on ``device_type``, or nothing."""
    if autocast:
        return torch.autocast(device_type=device_type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@contextlib.contextmanager
def scoring_precision(head: Optional["ExactScoringHead"], device_type: str, autocast: bool):
    """:func:`precision`, with fp32 output logits where the head allows it."""
    if head is not None:
        head.exact = True
    try:
        with precision(device_type, autocast):
            yield
    finally:
        if head is not None:
            head.exact = False


def precast_linear_weights(model) -> int:
    """Keep bf16 copies of the projection weights, for a model run under bf16 autocast.

    Autocast casts every fp32 weight at the start of each call (its cache lives for
    one autocast region): for the 135M embedded model that is about 80 ms a call, and
    a DV-VLN decision makes three calls where a greedy one makes one. A weight cast
    once gives the same bf16 numbers. Embeddings and norms stay fp32, so the residual
    stream is unchanged; a tied output head gets its own bf16 copy. Only for a model
    the backend owns (never one that is being trained). Returns the weights cast."""
    embeddings = model.get_input_embeddings() if hasattr(model, "get_input_embeddings") else None
    embedding_weight = getattr(embeddings, "weight", None)
    count = 0
    for module in model.modules():
        if not isinstance(module, torch.nn.Linear) or module.weight.dtype != torch.float32:
            continue
        if module.weight is embedding_weight:
            module.weight = torch.nn.Parameter(module.weight.detach().to(torch.bfloat16), requires_grad=False)
        else:
            module.weight.data = module.weight.data.to(torch.bfloat16)
        count += 1
    return count


class ExactScoringHead(torch.nn.Module):
    """The output head of a model run under bf16 autocast, with an fp32 path for scoring.

    Under autocast the head's logits come out in bf16, whose step at logit magnitudes
    of 16-32 is 0.125: a True/False probability moves in steps of about 0.03, so the
    expected-value verifiers of most candidates tie exactly (measured on the shipped
    adapters: 4-6 distinct p(True) values over 200 verifier prompts, 56-58% of the
    correct-vs-wrong pairs tied; fp32 logits give 200 distinct values). With ``exact``
    set, the head runs in fp32 on the fp32 weights; otherwise (decoding) it is the bf16
    head it wraps. Scoring keeps few positions, so the fp32 head costs little there."""

    def __init__(self, head: torch.nn.Linear, weight: torch.Tensor, bias: Optional[torch.Tensor]):
        super().__init__()
        self.head = head
        # plain attributes, not parameters: the fp32 weight is often the input
        # embedding itself (a tied head), and must not be counted or cast twice
        self.fp32_weight = weight
        self.fp32_bias = bias
        self.exact = False

    @property
    def weight(self) -> torch.Tensor:  # code that inspects the head sees the one decoding uses
        return self.head.weight

    @property
    def bias(self) -> Optional[torch.Tensor]:
        return self.head.bias

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        if not self.exact:
            return self.head(hidden)
        with torch.autocast(device_type=hidden.device.type, enabled=False):
            return torch.nn.functional.linear(hidden.float(), self.fp32_weight, self.fp32_bias)


def install_exact_scoring_head(model) -> Optional[ExactScoringHead]:
    """Wrap a float32 model's linear output head in :class:`ExactScoringHead` (before
    :func:`precast_linear_weights` casts the head); None where there is no such head."""
    head = model.get_output_embeddings() if hasattr(model, "get_output_embeddings") else None
    if not isinstance(head, torch.nn.Linear) or head.weight.dtype != torch.float32:
        return None
    embeddings = model.get_input_embeddings() if hasattr(model, "get_input_embeddings") else None
    tied = head.weight is getattr(embeddings, "weight", None)
    weight = head.weight.detach() if tied else head.weight.detach().clone()
    bias = head.bias.detach().clone() if head.bias is not None else None
    wrapper = ExactScoringHead(head, weight, bias)
    model.set_output_embeddings(wrapper)
    if model.get_output_embeddings() is not wrapper:
        model.set_output_embeddings(head)
        return None
    return wrapper
