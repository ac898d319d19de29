"""One loader for causal LMs and their adapters, for training and inference alike.

Training and inference both go through :func:`load_causal_lm`, so a model that was
tuned is evaluated exactly as it was trained (same bias layout, same tokenizer
settings). It reads a safetensors directory, a GGUF file or the embedded SmolLM2
(:mod:`dvvln.llm.embedded`), and applies an adapter directory
(:mod:`dvvln.llm.adapters`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dvvln.llm.adapters import method_module, read_adapter_config
from dvvln.llm.embedded import embedded_model_path
from dvvln.llm.hub import (
    ADAPTER_CONFIG,
    ModelLoadError,
    atomic_directory,
    forget_gguf_quantization,
    is_embedded_name,
    load_base,
    load_tokenizer,
    resolve_device,
    resolve_dtype,
)


def _base_of(adapter_config: dict[str, Any], adapter_dir: Path) -> str | Path:
    base = adapter_config.get("base_model")
    if not base:
        raise ModelLoadError(
            f"{adapter_dir / ADAPTER_CONFIG}: field 'base_model' is missing; pass the base "
            "model explicitly"
        )
    if is_embedded_name(base):
        return "embedded"
    candidate = Path(base)
    if not candidate.is_absolute():
        relative = (adapter_dir / candidate).resolve()
        if relative.exists():
            return relative
    return candidate


def load_causal_lm(
    model_path: str | Path | None,
    adapter: str | Path | None = None,
    dtype: str = "fp32",
    device: str = "cpu",
    *,
    merge_lora: bool = True,
):
    """Load ``(model, tokenizer)`` from a safetensors directory, a GGUF file or
    "embedded" (the packaged SmolLM2), optionally with an adapter applied.

    With ``model_path=None`` and an adapter, the adapter's ``base_model`` is used.
    The model is returned in eval mode on ``device``; callers that train switch it
    to train mode themselves.
    """
    adapter_dir = Path(adapter) if adapter is not None else None
    adapter_config = read_adapter_config(adapter_dir) if adapter_dir is not None else None
    if model_path is None and adapter_config is not None:
        model_path = _base_of(adapter_config, adapter_dir)
    if is_embedded_name(model_path):
        model_path = embedded_model_path()
    model_path = Path(model_path)
    torch_device = resolve_device(device)
    torch_dtype = resolve_dtype(dtype, torch_device)
    model = load_base(model_path, torch_dtype)
    tokenizer = load_tokenizer(model_path)
    if adapter_config is not None:
        method = adapter_config["method"]
        if method == "lora":
            model = method_module(method).load(model, adapter_dir, adapter_config, merge_lora)
        else:
            model = method_module(method).load(model, adapter_dir)
    model.to(torch_device)
    model.eval()
    return model, tokenizer


def load_embedded(dtype: str = "fp32", adapter: str | Path | None = None, device: str = "cpu"):
    """``(model, tokenizer)`` of the embedded SmolLM2, optionally with an adapter."""
    return load_causal_lm(embedded_model_path(), adapter=adapter, dtype=dtype, device=device)


def merged_model_key(model_path: str | Path | None, adapter: str | Path) -> str:
    """A short digest of (base name, adapter files): the cache name of a merge."""
    import hashlib

    adapter_dir = Path(adapter)
    digest = hashlib.sha256(str(model_path or "adapter-base").encode())
    for path in sorted(p for p in adapter_dir.iterdir() if p.is_file()):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return f"{adapter_dir.name}-{digest.hexdigest()[:16]}"


def export_merged_model(model_path: str | Path | None, adapter: str | Path, out_dir: str | Path) -> Path:
    """Write base + adapter as one plain safetensors checkpoint (with its tokenizer),
    atomically: what engines without dvvln's adapter formats (vLLM, llama.cpp
    converters, SGLang) load. LoRA is merged into the weights; normBias keeps its
    biases under ``attention_bias``/``mlp_bias``, which Llama loaders read."""
    model, tokenizer = load_causal_lm(model_path, adapter=adapter, dtype="fp32", device="cpu", merge_lora=True)
    forget_gguf_quantization(model)
    with atomic_directory(out_dir) as scratch:
        model.save_pretrained(scratch, safe_serialization=True)
        tokenizer.save_pretrained(scratch)
        (scratch / "dvvln_merged.json").write_text(json.dumps(
            {"base_model": str(model_path or "adapter base"), "adapter": str(adapter)}, indent=2) + "\n")
    return Path(out_dir)
