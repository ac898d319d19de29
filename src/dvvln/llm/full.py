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

import json
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from dvvln.llm.hub import ADAPTER_CONFIG, ModelLoadError, atomic_directory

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
    from safetensors.torch import save_file

    tensors = {name: p.detach().to("cpu", torch.float32).contiguous() for name, p in _named_unique(model)}
    config = {
        "method": "full",
        "base_model": str(base_model),
        "tensors": len(tensors),
        "trainable_parameters": int(sum(t.numel() for t in tensors.values())),
    }
    if extra:
        config.update(extra)
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as scratch:
        save_file(tensors, str(scratch / WEIGHTS), metadata={"format": "pt"})
        (scratch / ADAPTER_CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return out_dir


def load_weights(model: nn.Module, adapter_dir: str | Path) -> int:
    """Overwrite every parameter from ``model.safetensors``: the file must hold exactly
    the model's parameters (a tied one once), each with the model's shape. Returns the
    scalar count loaded."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(adapter_dir) / WEIGHTS
    if not path.is_file():
        raise ModelLoadError(f"adapter {adapter_dir}: missing {WEIGHTS}")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as error:
        raise ModelLoadError(f"{path}: unreadable safetensors file ({error})") from error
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
    count = 0
    with torch.no_grad():
        for name, target in expected.items():
            tensor = tensors[name]
            if tuple(target.shape) != tuple(tensor.shape):
                raise ModelLoadError(f"{path}: tensor {name!r} has shape {tuple(tensor.shape)}, the model "
                                     f"expects {tuple(target.shape)}")
            target.copy_(tensor.to(target.dtype))
            count += tensor.numel()
    return count



def load(model: nn.Module, adapter_dir: str | Path) -> nn.Module:
    """``model`` with every parameter read from the adapter."""
    load_weights(model, adapter_dir)
    return model
