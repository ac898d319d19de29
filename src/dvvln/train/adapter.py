"""Trained adapters: what they record about their training, and saving/loading them.

An adapter (normBias, LoRA or full, dvvln.llm) is written for every checkpoint and once at
the end of a run. Beside the weights it records the run's resume key, seed, command
and init adapter, and what evaluation must know to build prompts the way training
did (``adapter_meta``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

from dvvln.agent.prompts import IN_CONTEXT_EXAMPLE, tfv_prompt_style
from dvvln.llm import lora
from dvvln.llm.adapters import method_module
from dvvln.llm.hub import is_embedded_name
from dvvln.train.config import TrainConfig
from dvvln.train.data import records_option_order, tasks_for


def adapter_meta(records: Sequence[dict], source: str) -> dict:
    """What the training records say about the prompts an adapter learned."""
    # Evaluation must build navigation prompts the way training did: the adapter
    # records whether its cot prompts carried the in-context example.
    meta = {"in_context_example": any(
        IN_CONTEXT_EXAMPLE in r.get("prompt", "") for r in records if r.get("task") in ("cot", "pred", "vm", "act"))}
    # ... and which TFV prompt its verifier learned (the format changed once)
    tfv_prompts = [r.get("prompt", "") for r in records if r.get("task") == "tfv"]
    if tfv_prompts:
        meta["tfv_prompt"] = tfv_prompt_style(tfv_prompts[0])
    # ... and how its options were lettered
    meta["option_order"] = records_option_order(records, source)
    # ... and which captions its options showed, when every record says the same
    # (records from before the fields, or a mix of caption forms, record nothing)
    captions = {(r.get("captions"), r.get("caption_words")) for r in records}
    if len(captions) == 1 and None not in next(iter(captions)):
        meta["captions"], meta["caption_words"] = next(iter(captions))
    return meta


def base_model_ref(config: TrainConfig) -> str:
    if is_embedded_name(config.model):
        return "embedded"
    return str(Path(config.model).resolve())


def save_adapter(model, out_dir: Path, config: TrainConfig, extra: Optional[dict] = None) -> Path:
    meta = {
        "task": ",".join(tasks_for(config.stage, config.tasks)),
        "stage": config.stage,
        "seed": config.seed,
        "command": config.command,
        "init": config.init,
        "training": config.resume_key(),
    }
    if extra:
        meta.update(extra)
    base = base_model_ref(config)
    if config.method != "lora":
        return method_module(config.method).save(model, out_dir, base, extra=meta)
    meta["trainable_parameters"] = lora.trainable(model)
    path = lora.save(model, out_dir, base, extra=meta)
    # Our metadata also lives in its own file, so PEFT tools that rewrite
    # adapter_config.json do not lose it.
    (path / "dvvln_adapter.json").write_text(json.dumps({"base_model": base, "method": "lora", **meta}, indent=2) + "\n")
    return path


def load_adapter_weights(model, adapter_dir: Path, method: str) -> None:
    method_module(method).load_weights(model, adapter_dir)
