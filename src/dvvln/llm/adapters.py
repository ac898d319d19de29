"""Adapter directories: ``adapter_config.json`` and the method that reads it.

Three methods, one module each with the same shape (``apply``, ``trainable``, ``save``,
``load``): :mod:`dvvln.llm.normbias` (``"method": "normbias"``), :mod:`dvvln.llm.lora`
(``"method": "lora"``, a PEFT directory) and :mod:`dvvln.llm.full` (``"method": "full"``,
every parameter; for comparisons, too large to ship). :func:`dvvln.llm.loading.load_causal_lm`
applies them, so training and inference load a tuned model the same way.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dvvln.llm import full, lora, normbias
from dvvln.llm.hub import ADAPTER_CONFIG, ModelLoadError

METHODS = {"normbias": normbias, "lora": lora, "full": full}

PROMPT_FIELDS = ("in_context_example", "tfv_prompt", "option_order", "captions", "caption_words")
"""The fields of ``adapter_config.json`` that say how the adapter's training prompts were
built (written by ``train.adapter.adapter_meta``; evaluation builds its prompts by them)."""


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
    if method not in METHODS:
        raise ModelLoadError(f"{path}: field 'method' is {method!r}; expected one of {', '.join(METHODS)}")
    if "base_model" not in config and "base_model_name_or_path" in config:
        config["base_model"] = config["base_model_name_or_path"]
    return config




def method_module(name: str):
    """The module of adapter method ``name`` (``normbias``, ``lora`` or ``full``)."""
    if name not in METHODS:
        raise ValueError(f"unknown adapter method {name!r}: expected one of {', '.join(METHODS)}")
    return METHODS[name]
