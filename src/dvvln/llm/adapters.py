"""One loader for causal LMs and their parameter-efficient adapters.

Training and inference both go through :func:`load_causal_lm`, so a model that was
tuned is evaluated exactly as it was trained (same bias layout, same tokenizer
settings). Two adapter kinds live in a directory with ``adapter_config.json``:

* ``"method": "normbias"`` -- LLaMA2-Accessory style bias tuning: zero-initialised
  biases on the attention q/k/v/o and MLP projections plus the norm weights.
  ``adapter.safetensors`` holds exactly those tensors, named like the model's
  state-dict keys (``model.layers.0.self_attn.q_proj.bias`` ...).
* ``"method": "lora"`` -- a PEFT LoRA directory (``adapter_model.safetensors``);
  the same ``adapter_config.json`` carries PEFT's fields plus ours.

Only safetensors are read: pickled ``.bin`` checkpoints can execute code on load.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterator, Optional

import torch
from torch import nn

ADAPTER_CONFIG = "adapter_config.json"
NORMBIAS_WEIGHTS = "adapter.safetensors"
LORA_WEIGHTS = "adapter_model.safetensors"
ATTENTION_PROJECTIONS = ("q_proj", "k_proj", "v_proj", "o_proj")
MLP_PROJECTIONS = ("gate_proj", "up_proj", "down_proj")
EMBEDDED_NAMES = ("embedded", "smollm2", "smollm2-135m-instruct")

_DTYPES = {
    "fp32": torch.float32,
    "float32": torch.float32,
    "bf16": torch.bfloat16,
    "bfloat16": torch.bfloat16,
    "fp16": torch.float16,
    "float16": torch.float16,
}


class ModelLoadError(ValueError):
    """A model or adapter on disk cannot be used; the message names the file."""


@contextlib.contextmanager
def offline_hub() -> Iterator[None]:
    """Forbid any Hugging Face Hub access while loading (everything is local) and
    keep loader progress bars off the user's terminal."""
    from transformers.utils import logging as hf_logging

    keys = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")
    saved = {key: os.environ.get(key) for key in keys}
    for key in keys:
        os.environ[key] = "1"
    bars = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if bars:
            hf_logging.enable_progress_bar()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def resolve_device(device: str = "auto") -> torch.device:
    """'auto' picks CUDA when present, else CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def resolve_dtype(dtype: str | torch.dtype, device: torch.device | str = "cpu") -> torch.dtype:
    """'auto' means bf16 on a GPU that supports it and fp32 on CPU (bf16 on CPU is
    an explicit choice or autocast, because it changes the numbers)."""
    if isinstance(dtype, torch.dtype):
        return dtype
    key = str(dtype).lower()
    if key == "auto":
        device = torch.device(device)
        if device.type == "cuda" and torch.cuda.is_bf16_supported():
            return torch.bfloat16
        return torch.float32
    if key not in _DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}: expected auto, fp32, bf16 or fp16")
    return _DTYPES[key]


def is_embedded_name(model_path: str | Path | None) -> bool:
    return model_path is None or str(model_path).lower() in EMBEDDED_NAMES


def read_adapter_config(adapter_dir: str | Path) -> dict[str, Any]:
    """Read and validate ``adapter_config.json``; the method is inferred for plain
    PEFT directories (they carry ``peft_type``)."""
    adapter_dir = Path(adapter_dir)
    path = adapter_dir / ADAPTER_CONFIG
    if not adapter_dir.is_dir():
        raise ModelLoadError(f"adapter {adapter_dir}: not a directory")
    if not path.is_file():
        raise ModelLoadError(f"adapter {adapter_dir}: missing {ADAPTER_CONFIG}")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ModelLoadError(f"{path}: invalid JSON ({error})") from error
    if not isinstance(config, dict):
        raise ModelLoadError(f"{path}: expected a JSON object, got {type(config).__name__}")
    method = config.get("method")
    if method is None and "peft_type" in config:
        method = "lora" if str(config["peft_type"]).upper() == "LORA" else str(config["peft_type"])
        config["method"] = method
    if method not in ("normbias", "lora"):
        raise ModelLoadError(f"{path}: field 'method' is {method!r}; expected 'normbias' or 'lora'")
    if "base_model" not in config and "base_model_name_or_path" in config:
        config["base_model"] = config["base_model_name_or_path"]
    return config


def _check_no_pickles(model_dir: Path) -> None:
    names = os.listdir(model_dir)
    if any(name.endswith(".safetensors") for name in names):
        return
    pickles = [name for name in names if name.endswith((".bin", ".pt", ".pth", ".ckpt"))]
    if pickles:
        raise ModelLoadError(
            f"model {model_dir}: only pickle checkpoints found ({', '.join(sorted(pickles))}); "
            "pickles can run arbitrary code when loaded, so dvvln reads safetensors only. "
            "Convert once with transformers: from_pretrained(dir).save_pretrained(out, "
            "safe_serialization=True) in a trusted environment."
        )
    raise ModelLoadError(f"model {model_dir}: no *.safetensors weights found")


def _split_model_path(model_path: Path) -> tuple[Path, Optional[str]]:
    """(directory, gguf file name or None)."""
    if model_path.is_file():
        if model_path.suffix.lower() == ".gguf":
            return model_path.parent, model_path.name
        if model_path.suffix.lower() in (".bin", ".pt", ".pth", ".ckpt"):
            raise ModelLoadError(
                f"model {model_path}: pickle checkpoints are refused (they can run code on "
                "load); give a directory with safetensors weights or a GGUF file"
            )
        raise ModelLoadError(
            f"model {model_path}: expected a model directory (config.json + safetensors) "
            "or a .gguf file"
        )
    if not model_path.is_dir():
        raise ModelLoadError(f"model {model_path}: no such file or directory")
    if not (model_path / "config.json").is_file():
        ggufs = sorted(p.name for p in model_path.glob("*.gguf"))
        if len(ggufs) == 1:
            return model_path, ggufs[0]
        raise ModelLoadError(f"model {model_path}: missing config.json")
    _check_no_pickles(model_path)
    return model_path, None


def load_tokenizer(model_path: str | Path):
    """The tokenizer of a model directory or GGUF file, set up for batched decoding
    (left padding, a pad token)."""
    from transformers import AutoTokenizer

    model_path = Path(model_path)
    directory, gguf = _split_model_path(model_path)
    with offline_hub():
        if gguf is not None:
            tokenizer = AutoTokenizer.from_pretrained(str(directory), gguf_file=gguf)
        else:
            tokenizer = AutoTokenizer.from_pretrained(str(directory))
    prepare_tokenizer(tokenizer)
    return tokenizer


def prepare_tokenizer(tokenizer) -> None:
    """Left padding keeps every prompt's last token at the right edge, which batched
    generation and scoring rely on; a missing pad token borrows EOS."""
    tokenizer.padding_side = "left"
    if tokenizer.pad_token is None:
        if tokenizer.eos_token is None:
            raise ModelLoadError("tokenizer has neither a pad nor an EOS token")
        tokenizer.pad_token = tokenizer.eos_token


def _load_base(model_path: Path, torch_dtype: torch.dtype):
    from transformers import AutoModelForCausalLM

    directory, gguf = _split_model_path(model_path)
    with offline_hub(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if gguf is not None:
            model = AutoModelForCausalLM.from_pretrained(
                str(directory), gguf_file=gguf, dtype=torch_dtype
            )
            forget_gguf_quantization(model)
        else:
            model = AutoModelForCausalLM.from_pretrained(
                str(directory), dtype=torch_dtype, use_safetensors=True
            )
    return model


def forget_gguf_quantization(model) -> None:
    """A GGUF-loaded model is already dequantized; dropping the quantizer record lets
    save_pretrained write plain safetensors."""
    if getattr(model, "hf_quantizer", None) is not None:
        model.hf_quantizer = None
    if hasattr(model.config, "quantization_config"):
        try:
            delattr(model.config, "quantization_config")
        except AttributeError:
            model.config.quantization_config = None
    if getattr(model, "is_quantized", False):
        with contextlib.suppress(AttributeError):
            model.is_quantized = False


def _normbias_projection(name: str) -> Optional[str]:
    leaf = name.rsplit(".", 1)[-1]
    if leaf in ATTENTION_PROJECTIONS:
        return "attention"
    if leaf in MLP_PROJECTIONS:
        return "mlp"
    return None


def apply_normbias(model: nn.Module) -> int:
    """Give every attention q/k/v/o and MLP projection a zero bias (where it has
    none) and set ``config.attention_bias = config.mlp_bias = True`` so the layout
    survives save/load. The output is unchanged. Returns the number of bias
    parameters added."""
    added = 0
    found = 0
    for name, module in model.named_modules():
        if not isinstance(module, nn.Linear) or _normbias_projection(name) is None:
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


def normbias_parameter_names(model: nn.Module) -> list[str]:
    """State-dict names of the parameters that normbias tuning trains: projection
    biases and normalisation weights/biases."""
    names: list[str] = []
    for module_name, module in model.named_modules():
        prefix = f"{module_name}." if module_name else ""
        if isinstance(module, nn.Linear) and _normbias_projection(module_name) is not None:
            if module.bias is not None:
                names.append(prefix + "bias")
        elif "norm" in type(module).__name__.lower():
            for param_name, _ in module.named_parameters(recurse=False):
                names.append(prefix + param_name)
    return names


def mark_normbias_trainable(model: nn.Module) -> int:
    """Freeze everything except the normbias parameters; returns how many scalars
    are trainable."""
    wanted = set(normbias_parameter_names(model))
    count = 0
    for name, param in model.named_parameters():
        param.requires_grad_(name in wanted)
        if name in wanted:
            count += param.numel()
    return count


@contextlib.contextmanager
def atomic_directory(target: str | Path) -> Iterator[Path]:
    """Yield a scratch directory beside ``target``; on success it replaces
    ``target`` in one rename, so readers never see a half-written directory."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield scratch
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.rmdir(old)
            os.replace(target, old)
            os.replace(scratch, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(scratch, target)
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise


def save_normbias_adapter(
    model: nn.Module,
    out_dir: str | Path,
    base_model: str,
    extra: Optional[dict[str, Any]] = None,
) -> Path:
    """Write the normbias tensors and ``adapter_config.json`` atomically.

    ``base_model`` is what :func:`load_causal_lm` loads when no model is given:
    a path, or "embedded" for the packaged SmolLM2."""
    from safetensors.torch import save_file

    names = normbias_parameter_names(model)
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
    if extra:
        config.update(extra)
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as scratch:
        save_file(tensors, str(scratch / NORMBIAS_WEIGHTS), metadata={"format": "pt"})
        (scratch / ADAPTER_CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return out_dir


def save_lora_adapter(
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


def load_normbias_weights(model: nn.Module, adapter_dir: str | Path) -> int:
    """Overwrite biases/norm weights from ``adapter.safetensors``; every tensor must
    name an existing parameter of the same shape. Returns the scalar count loaded."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(adapter_dir) / NORMBIAS_WEIGHTS
    if not path.is_file():
        raise ModelLoadError(f"adapter {adapter_dir}: missing {NORMBIAS_WEIGHTS}")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as error:
        raise ModelLoadError(f"{path}: unreadable safetensors file ({error})") from error
    params = dict(model.named_parameters())
    count = 0
    with torch.no_grad():
        for name, tensor in tensors.items():
            if name not in params:
                raise ModelLoadError(
                    f"{path}: tensor {name!r} does not name a parameter of "
                    f"{type(model).__name__} (is the adapter for another base model?)"
                )
            target = params[name]
            if tuple(target.shape) != tuple(tensor.shape):
                raise ModelLoadError(
                    f"{path}: tensor {name!r} has shape {tuple(tensor.shape)}, the model "
                    f"expects {tuple(target.shape)}"
                )
            target.copy_(tensor.to(target.dtype))
            count += tensor.numel()
    return count


def _load_lora(model, adapter_dir: Path, config: dict[str, Any], merge: bool):
    from peft import LoraConfig, PeftModel

    weights = adapter_dir / LORA_WEIGHTS
    if not weights.is_file():
        raise ModelLoadError(f"adapter {adapter_dir}: missing {LORA_WEIGHTS}")
    known = set(LoraConfig.__dataclass_fields__)
    lora_config = LoraConfig(**{k: v for k, v in config.items() if k in known})
    with offline_hub(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        peft_model = PeftModel.from_pretrained(model, str(adapter_dir), config=lora_config)
    if merge:
        return peft_model.merge_and_unload()
    return peft_model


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
        from dvvln.llm.embedded import embedded_model_path

        model_path = embedded_model_path()
    model_path = Path(model_path)
    torch_device = resolve_device(device)
    torch_dtype = resolve_dtype(dtype, torch_device)
    model = _load_base(model_path, torch_dtype)
    tokenizer = load_tokenizer(model_path)
    if adapter_config is not None:
        if adapter_config["method"] == "normbias":
            apply_normbias(model)
            load_normbias_weights(model, adapter_dir)
        else:
            model = _load_lora(model, adapter_dir, adapter_config, merge_lora)
    model.to(torch_device)
    model.eval()
    return model, tokenizer


def load_model_with_adapter(base_dir: str | Path | None, adapter_dir: str | Path | None, dtype: str = "fp32"):
    """Alias of :func:`load_causal_lm` on CPU (the name the design notes use)."""
    return load_causal_lm(base_dir, adapter_dir, dtype=dtype, device="cpu")


def count_parameters(model: nn.Module) -> int:
    """Distinct parameter scalars (tied embeddings counted once)."""
    seen: set[int] = set()
    total = 0
    for param in model.parameters():
        if id(param) in seen:
            continue
        seen.add(id(param))
        total += param.numel()
    return total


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
