"""Full fine-tuning, the third adapter method, with the shape of :mod:`dvvln.llm.normbias`
and :mod:`dvvln.llm.lora`: :func:`apply`, :func:`trainable`, :func:`save`, :func:`load`.

Every parameter trains. The "adapter" is the whole tuned model's state dict
(``model.safetensors``, fp32, a tied LM head stored once) beside an
``adapter_config.json`` that names the base model, so loading, evaluation and
``dvvln model merge`` treat it like the other methods. For SmolLM2-135M that file is
about 540 MB, far above the 25 MB an adapter may ship with: the method exists to
compare capacity (docs/training.md), not to ship.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from dvvln.llm.hub import ModelLoadError, copy_tensors, read_adapter_tensors, write_tensor_adapter

WEIGHTS = "model.safetensors"


def apply(model: nn.Module) -> nn.Module:
    """Nothing to add: full fine-tuning trains the model as it is."""
    return model


def trainable(model: nn.Module) -> int:
    """Make every parameter trainable; returns how many scalars there are (a tied
    embedding and LM head count once)."""
    for param in model.parameters():
        param.requires_grad_(True)
    return sum(p.numel() for p in model.parameters())


def _named_unique(model: nn.Module):
    """Every parameter by state-dict name; a tensor shared by several names (tied
    embeddings) only under its first name, as safetensors requires."""
    seen: set[int] = set()
    for name, param in model.named_parameters():
        if id(param) not in seen:
            seen.add(id(param))
            yield name, param


def save(model: nn.Module, out_dir: str | Path, base_model: str, extra: Optional[dict[str, Any]] = None) -> Path:
    """Write every parameter and ``adapter_config.json`` atomically."""
    tensors = {name: p.detach().to("cpu", torch.float32).contiguous() for name, p in _named_unique(model)}
    config = {
        "method": "full",
        "base_model": str(base_model),
        "tensors": len(tensors),
        "trainable_parameters": int(sum(t.numel() for t in tensors.values())),
    }
    return write_tensor_adapter(out_dir, WEIGHTS, tensors, {**config, **(extra or {})})


def load_weights(model: nn.Module, adapter_dir: str | Path) -> int:
    """Overwrite every parameter from ``model.safetensors``: the file must hold exactly
    the model's parameters (a tied one once), each with the model's shape. Returns the
    scalar count loaded."""
    path, tensors = read_adapter_tensors(adapter_dir, WEIGHTS)
    expected = dict(_named_unique(model))
    missing = sorted(set(expected) - set(tensors))
    unknown = sorted(set(tensors) - set(expected))
    if missing or unknown:
        raise ModelLoadError(
            f"{path}: does not match {type(model).__name__}: "
            + (f"missing {missing[:3]}{' ...' if len(missing) > 3 else ''}" if missing else "")
            + ("; " if missing and unknown else "")
            + (f"unknown {unknown[:3]}{' ...' if len(unknown) > 3 else ''}" if unknown else "")
            + " (is the adapter for another base model?)")
    return copy_tensors(path, expected, tensors)


def load(model: nn.Module, adapter_dir: str | Path) -> nn.Module:
    """``model`` with every parameter read from the adapter."""
    load_weights(model, adapter_dir)
    return model
