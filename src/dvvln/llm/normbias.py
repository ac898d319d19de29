"""normBias: LLaMA2-Accessory style bias tuning, one of the three adapter methods.

Zero-initialised biases on the attention q/k/v/o and MLP gate/up/down projections plus
the norm weights are trained; ``adapter.safetensors`` holds exactly those tensors, named
like the model's state-dict keys (``model.layers.0.self_attn.q_proj.bias`` ...). The
module has the shape of every method here: :func:`apply`, :func:`trainable`,
:func:`save`, :func:`load`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from dvvln.llm.hub import ModelLoadError, copy_tensors, read_adapter_tensors, write_tensor_adapter

WEIGHTS = "adapter.safetensors"
ATTENTION_PROJECTIONS = ("q_proj", "k_proj", "v_proj", "o_proj")
MLP_PROJECTIONS = ("gate_proj", "up_proj", "down_proj")


def _projection(name: str) -> Optional[str]:
    leaf = name.rsplit(".", 1)[-1]
    if leaf in ATTENTION_PROJECTIONS:
        return "attention"
    if leaf in MLP_PROJECTIONS:
        return "mlp"
    return None


def apply(model: nn.Module) -> int:
    """Give every attention q/k/v/o and MLP projection a zero bias (where it has
    none) and set ``config.attention_bias = config.mlp_bias = True`` so the layout
    survives save/load. The output is unchanged. Returns the number of bias
    parameters added."""
    added = 0
    found = 0
    for name, module in model.named_modules():
        if not isinstance(module, nn.Linear) or _projection(name) is None:
            continue
        found += 1
        if module.bias is None:
            weight = module.weight
            module.bias = nn.Parameter(
                torch.zeros(module.out_features, dtype=weight.dtype, device=weight.device)
            )
            added += module.out_features
    if found == 0:
        raise ModelLoadError(
            f"{type(model).__name__}: no q/k/v/o or gate/up/down projections found; "
            "normbias tuning supports Llama-style attention and MLP blocks"
        )
    config = getattr(model, "config", None)
    if config is not None:
        config.attention_bias = True
        config.mlp_bias = True
    return added


def parameter_names(model: nn.Module) -> list[str]:
    """State-dict names of the parameters that normbias tuning trains: projection
    biases and normalisation weights/biases."""
    names: list[str] = []
    for module_name, module in model.named_modules():
        prefix = f"{module_name}." if module_name else ""
        if isinstance(module, nn.Linear) and _projection(module_name) is not None:
            if module.bias is not None:
                names.append(prefix + "bias")
        elif "norm" in type(module).__name__.lower():
            for param_name, _ in module.named_parameters(recurse=False):
                names.append(prefix + param_name)
    return names


def trainable(model: nn.Module) -> int:
    """Freeze everything except the normbias parameters; returns how many scalars
    are trainable."""
    wanted = set(parameter_names(model))
    count = 0
    for name, param in model.named_parameters():
        param.requires_grad_(name in wanted)
        if name in wanted:
            count += param.numel()
    return count


def save(
    model: nn.Module,
    out_dir: str | Path,
    base_model: str,
    extra: Optional[dict[str, Any]] = None,
) -> Path:
    """Write the normbias tensors and ``adapter_config.json`` atomically.

    ``base_model`` is what :func:`load_causal_lm` loads when no model is given:
    a path, or "embedded" for the packaged SmolLM2."""
    names = parameter_names(model)
    state = model.state_dict()
    tensors = {name: state[name].detach().to("cpu", torch.float32).contiguous() for name in names}
    config = {
        "method": "normbias",
        "base_model": str(base_model),
        "attention_bias": True,
        "mlp_bias": True,
        "tensors": len(tensors),
        "trainable_parameters": int(sum(t.numel() for t in tensors.values())),
    }
    return write_tensor_adapter(out_dir, WEIGHTS, tensors, {**config, **(extra or {})})


def load_weights(model: nn.Module, adapter_dir: str | Path) -> int:
    """Overwrite biases/norm weights from ``adapter.safetensors``; every tensor must
    name an existing parameter of the same shape. Returns the scalar count loaded."""
    path, tensors = read_adapter_tensors(adapter_dir, WEIGHTS)
    params = dict(model.named_parameters())
    for name in tensors:
        if name not in params:
            raise ModelLoadError(
                f"{path}: tensor {name!r} does not name a parameter of "
                f"{type(model).__name__} (is the adapter for another base model?)"
            )
    return copy_tensors(path, {name: params[name] for name in tensors}, tensors)


def load(model: nn.Module, adapter_dir: str | Path) -> nn.Module:
    """Apply the bias layout and read the adapter's tensors into ``model``."""
    apply(model)
    load_weights(model, adapter_dir)
    return model
