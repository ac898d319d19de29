"""Reading models from disk: devices, dtypes, safetensors-only checks, tokenizers,
atomic directories. The lowest layer of model loading; nothing here knows adapters.

Only safetensors are read: pickled ``.bin`` checkpoints can execute code on load.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Iterator, Optional

import torch
from torch import nn

ADAPTER_CONFIG = "adapter_config.json"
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


def split_model_path(model_path: Path) -> tuple[Path, Optional[str]]:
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
    directory, gguf = split_model_path(model_path)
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


def load_base(model_path: Path, torch_dtype: torch.dtype):
    from transformers import AutoModelForCausalLM

    directory, gguf = split_model_path(model_path)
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


def write_tensor_adapter(out_dir: str | Path, weights: str, tensors: dict[str, torch.Tensor], config: dict) -> Path:
    """Write an adapter directory atomically: ``weights`` (safetensors) and
    ``adapter_config.json``; the shape of the normbias and full methods' folders."""
    import json

    from safetensors.torch import save_file

    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as scratch:
        save_file(tensors, str(scratch / weights), metadata={"format": "pt"})
        (scratch / ADAPTER_CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return out_dir


def read_adapter_tensors(adapter_dir: str | Path, weights: str) -> tuple[Path, dict[str, torch.Tensor]]:
    """``(path, tensors)`` of an adapter's safetensors file; a missing or unreadable
    file is a ModelLoadError naming it."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(adapter_dir) / weights
    if not path.is_file():
        raise ModelLoadError(f"adapter {adapter_dir}: missing {weights}")
    try:
        return path, load_file(str(path))
    except (SafetensorError, OSError) as error:
        raise ModelLoadError(f"{path}: unreadable safetensors file ({error})") from error


def copy_tensors(path: Path, targets: dict[str, nn.Parameter], tensors: dict[str, torch.Tensor]) -> int:
    """Copy ``tensors[name]`` into each ``targets[name]`` after checking its shape (an
    error names the file and the tensor); returns the scalars copied."""
    count = 0
    with torch.no_grad():
        for name, target in targets.items():
            tensor = tensors[name]
            if tuple(target.shape) != tuple(tensor.shape):
                raise ModelLoadError(f"{path}: tensor {name!r} has shape {tuple(tensor.shape)}, the model "
                                     f"expects {tuple(target.shape)}")
            target.copy_(tensor.to(target.dtype))
            count += tensor.numel()
    return count
