"""LoRA through PEFT, one of the three adapter methods, with the same shape as
:mod:`dvvln.llm.normbias`: :func:`apply`, :func:`trainable`, :func:`save`, :func:`load`.

A LoRA adapter is a PEFT directory (``adapter_model.safetensors``); its
``adapter_config.json`` carries PEFT's fields plus ours.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, Optional

from dvvln.llm.hub import ADAPTER_CONFIG, ModelLoadError, atomic_directory, offline_hub

WEIGHTS = "adapter_model.safetensors"
TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
"""Every linear layer of a Llama-style block."""


def apply(model, r: int = 8, alpha: int = 16, dropout: float = 0.0):
    """Wrap ``model`` in fresh LoRA layers on :data:`TARGETS`; returns the PEFT model."""
    from peft import LoraConfig, get_peft_model

    config = LoraConfig(r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=list(TARGETS),
                        bias="none", task_type="CAUSAL_LM")
    return get_peft_model(model, config)


def trainable(model) -> int:
    """Scalars PEFT left trainable (the LoRA matrices)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def load_weights(model, adapter_dir: str | Path) -> None:
    """Read a LoRA adapter's tensors into a PEFT model built by :func:`apply`."""
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    path = Path(adapter_dir) / WEIGHTS
    if not path.is_file():
        raise ModelLoadError(f"adapter {adapter_dir}: missing {WEIGHTS}")
    set_peft_model_state_dict(model, load_file(str(path)))


def save(
    peft_model, out_dir: str | Path, base_model: str, extra: Optional[dict[str, Any]] = None
) -> Path:
    """Save a PEFT LoRA model and add our fields to its ``adapter_config.json``."""
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as scratch:
        peft_model.save_pretrained(str(scratch), safe_serialization=True)
        path = scratch / ADAPTER_CONFIG
        config = json.loads(path.read_text())
        config.update({"method": "lora", "base_model": str(base_model)})
        if extra:
            config.update(extra)
        path.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return out_dir




def load(model, adapter_dir: Path, config: dict[str, Any], merge: bool = True):
    """The base ``model`` with the adapter of ``adapter_dir``; merged into its weights
    when ``merge``."""
    from peft import LoraConfig, PeftModel

    weights = adapter_dir / WEIGHTS
    if not weights.is_file():
        raise ModelLoadError(f"adapter {adapter_dir}: missing {WEIGHTS}")
    known = set(LoraConfig.__dataclass_fields__)
    lora_config = LoraConfig(**{k: v for k, v in config.items() if k in known})
    with offline_hub(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        peft_model = PeftModel.from_pretrained(model, str(adapter_dir), config=lora_config)
    if merge:
        return peft_model.merge_and_unload()
    return peft_model
