"""Weight averaging of adapters: one adapter whose tensors are the weighted mean of several.

Fine-tunes of one base model from one starting point, trained on other data orders,
other loss weights or to other checkpoints, can be averaged parameter by parameter (a
"model soup", or checkpoint averaging within one run). The result is an adapter
directory like any other: evaluation, ``dvvln model merge`` and ``--init`` read it.

Only the tensor methods average exactly: normBias (projection biases and norm weights)
and full fine-tuning (every parameter). A LoRA adapter's update is the product ``B A``,
and the mean of products is not the product of means, so LoRA adapters are refused.

The sources must agree on everything that shapes what the model is given or how it is
loaded (:data:`MUST_AGREE`): base model, method, the bias layout, and the prompt
settings that evaluation reads from the adapter (``llm.adapters.PROMPT_FIELDS``:
option lettering, in-context example, TFV prompt, captions). The averaged adapter
keeps every field on which all sources agree but those of one run
(:data:`RUN_FIELDS`), and lists each source (path, weight, and its seed, step and
command where recorded) under ``averaged_from``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional, Sequence

import torch

from dvvln.llm import full, normbias
from dvvln.llm.adapters import PROMPT_FIELDS, read_adapter_config
from dvvln.llm.hub import ModelLoadError, read_adapter_tensors, write_tensor_adapter

TENSOR_METHODS = {"normbias": normbias.WEIGHTS, "full": full.WEIGHTS}
MUST_AGREE = ("method", "base_model", "attention_bias", "mlp_bias") + PROMPT_FIELDS
SOURCE_FIELDS = ("seed", "step", "command")
RUN_FIELDS = SOURCE_FIELDS + ("training", "val_loss", "created", "averaged_from")
"""Fields that describe one training run: never at the top of an average, where they
would read as the average's own (the first three are kept per source)."""


def check_weights(weights: Optional[Sequence[float]], n: int) -> list[float]:
    """One positive finite weight per adapter (default: equal), scaled to sum to 1."""
    if weights is None or len(weights) == 0:
        return [1.0 / n] * n
    if len(weights) != n:
        raise ValueError(f"{len(weights)} weights for {n} adapters: give one --weight per --adapter, or none")
    for w in weights:
        if not (math.isfinite(w) and w > 0):
            raise ValueError(f"every weight must be a positive finite number, got {w}")
    total = float(sum(weights))
    return [float(w) / total for w in weights]


def _configs(adapters: Sequence[Path]) -> list[dict]:
    configs = [read_adapter_config(path) for path in adapters]
    first = configs[0]
    if first["method"] not in TENSOR_METHODS:
        raise ModelLoadError(
            f"adapter {adapters[0]}: method {first['method']!r} cannot be averaged (only "
            f"{', '.join(TENSOR_METHODS)}: the mean of LoRA products B A is not a LoRA adapter)")
    for path, config in zip(adapters[1:], configs[1:]):
        for key in MUST_AGREE:
            if config.get(key) != first.get(key):
                raise ModelLoadError(
                    f"adapter {path}: field {key!r} is {config.get(key)!r}, but {adapters[0]} has "
                    f"{first.get(key)!r}; only adapters that agree on {', '.join(MUST_AGREE)} can be averaged")
    return configs


def average_adapters(adapters: Sequence[str | Path], out: str | Path,
                     weights: Optional[Sequence[float]] = None) -> Path:
    """Write to ``out`` (atomically) the adapter whose every tensor is the weighted mean
    of the same tensor in ``adapters``; returns ``out``. Errors name the adapter and
    the field or tensor that does not match."""
    paths = [Path(a) for a in adapters]
    if len(paths) < 2:
        raise ValueError(f"averaging needs at least two adapters, got {len(paths)}")
    if Path(out).resolve() in {p.resolve() for p in paths}:
        raise ValueError(f"the output {out} is one of the adapters averaged: write the average elsewhere")
    shares = check_weights(weights, len(paths))
    configs = _configs(paths)
    weights_file = TENSOR_METHODS[configs[0]["method"]]
    first_path, first_tensors = read_adapter_tensors(paths[0], weights_file)
    sums = {name: tensor.to(torch.float64) * shares[0] for name, tensor in first_tensors.items()}
    for path, share in zip(paths[1:], shares[1:]):
        file, tensors = read_adapter_tensors(path, weights_file)
        missing, extra = sorted(set(sums) - set(tensors)), sorted(set(tensors) - set(sums))
        if missing or extra:
            name = (missing or extra)[0]
            raise ModelLoadError(f"{file}: tensor {name!r} is {'missing' if missing else 'not in ' + str(first_path)}"
                                 f" ({len(missing)} missing, {len(extra)} extra); the adapters differ in layout")
        for name, tensor in tensors.items():
            if tuple(tensor.shape) != tuple(sums[name].shape):
                raise ModelLoadError(f"{file}: tensor {name!r} has shape {tuple(tensor.shape)}, {first_path} "
                                     f"has {tuple(sums[name].shape)}")
            sums[name] += tensor.to(torch.float64) * share
    averaged = {name: tensor.to(torch.float32).contiguous() for name, tensor in sums.items()}
    first = configs[0]
    config = {key: value for key, value in first.items()
              if key not in RUN_FIELDS and all(c.get(key) == value for c in configs[1:])}
    config["tensors"] = len(averaged)
    config["trainable_parameters"] = int(sum(t.numel() for t in averaged.values()))
    config["averaged_from"] = [
        {"adapter": str(path), "weight": share, **{k: c[k] for k in SOURCE_FIELDS if k in c}}
        for path, share, c in zip(paths, shares, configs)]
    return write_tensor_adapter(out, weights_file, averaged, config)
