"""Local Hugging Face backend: any causal LM from a safetensors directory or GGUF.

Why a hand-written decoding loop instead of ``model.generate``:

* n samples per prompt share one prefill, and samples that have drawn the same
  tokens so far share one decoded row (the verifier and the K candidates dominate
  the cost).
* every returned sample has its own random stream, seeded from (seed, sample
  index, prompt text), so a prompt's samples do not depend on which other prompts
  share its batch or on their order -- resumable evaluation gives the same texts.
* rows that hit EOS or a stop string leave the batch at once (their KV cache rows
  are dropped), rather than being padded along until the slowest row finishes.
* prefill computes logits for the last position only.
* bf16 autocast wraps a whole call under ``torch.no_grad`` (not inference mode),
  so autocast's cache keeps the bf16 weight copies across decode steps.

The backend is composed of one module per responsibility:

* :mod:`dvvln.llm.numerics` -- CPU kernel family, bf16 detection, the autocast
  choice and the ``numerics`` label, bf16 weight copies, the fp32 scoring head;
* :mod:`dvvln.llm.prefill` -- prefill with prompt-state reuse (heads shared within
  a call, the cross-call prefix store);
* :mod:`dvvln.llm.decoding` -- ``generate``: batched greedy / sampled decoding with
  shared rows;
* :mod:`dvvln.llm.scoring` -- ``score``, ``score_choices(_batch)``, ``token_logprobs``.

This module keeps loading, the model call itself (``_forward``), padding and
batching, and ``info``.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, Optional, Sequence

import torch

from dvvln.llm.adapters import read_adapter_config
from dvvln.llm.hub import count_parameters, prepare_tokenizer, resolve_device
from dvvln.llm.loading import load_causal_lm
from dvvln.llm.base import TokenUsage
from dvvln.llm.decoding import DecodingMixin
from dvvln.llm.kv_cache import use_gqa_attention
from dvvln.llm.numerics import (
    ExactScoringHead,
    install_exact_scoring_head,
    numerics_label,
    precast_linear_weights,
    precision,
    resolve_autocast,
    scoring_precision,
)
from dvvln.llm.prefill import DEFAULT_PREFIX_CACHE_TOKENS, PrefillMixin
from dvvln.llm.scoring import ScoringMixin
from dvvln.llm.util import apply_chat_template, UsageAccounting


def _cache_keyword(model) -> str:
    """transformers 5.2x renamed ``past_key_values`` to ``cache``; support both."""
    parameters = inspect.signature(model.forward).parameters
    return "cache" if "cache" in parameters else "past_key_values"


class HFBackend(ScoringMixin, DecodingMixin, PrefillMixin, UsageAccounting):
    """Batched generation and scoring with a local transformers causal LM.

    Generation comes from :class:`~dvvln.llm.decoding.DecodingMixin`, scoring from
    :class:`~dvvln.llm.scoring.ScoringMixin`, and both prefill through
    :class:`~dvvln.llm.prefill.PrefillMixin`; this class loads the model and owns the
    model call, padding and batching they share.

    ``dtype``: "auto" (fp32 on CPU, bf16 on a bf16-capable GPU), "fp32" or "bf16".
    ``autocast``: "auto" runs fp32 weights under bf16 autocast on CPUs with native
    bf16 (faster, slightly different numbers); True/False force it.
    ``batch_size``: most sequences decoded at once (prompts x samples).
    ``max_batch_tokens``: cap on padded tokens in one prefill/scoring forward.
    """

    def __init__(
        self,
        model: str | Path | None = "embedded",
        adapter: str | Path | None = None,
        device: str = "auto",
        dtype: str = "auto",
        threads: Optional[int] = None,
        batch_size: int = 64,
        autocast: bool | str = "auto",
        max_batch_tokens: int = 32768,
        name: Optional[str] = None,
        prefix_cache_tokens: int = DEFAULT_PREFIX_CACHE_TOKENS,
    ) -> None:
        if threads is not None:
            if threads < 1:
                raise ValueError(f"threads must be >= 1, got {threads}")
            torch.set_num_threads(threads)
        torch_device = resolve_device(device)
        loaded, tokenizer = load_causal_lm(
            model, adapter=adapter, dtype=dtype, device=str(torch_device)
        )
        self.adapter = str(adapter) if adapter is not None else None
        self.adapter_config = read_adapter_config(adapter) if adapter is not None else None
        if model is not None:
            self.source = str(model)
        else:
            self.source = str((self.adapter_config or {}).get("base_model", "embedded"))
        self._setup(loaded, tokenizer, batch_size, autocast, max_batch_tokens, name, prefix_cache_tokens)
        if self.autocast:
            self._exact_head = install_exact_scoring_head(self.model)
            self.bf16_weights = precast_linear_weights(self.model)
        self.gqa_attention = use_gqa_attention(self.model)

    @classmethod
    def from_model(
        cls,
        model,
        tokenizer,
        batch_size: int = 64,
        autocast: bool | str = False,
        max_batch_tokens: int = 32768,
        name: str = "hf:in-memory",
        prefix_cache_tokens: int = 0,
        exact_scores: bool = False,
    ) -> "HFBackend":
        """Wrap a model already in memory (e.g. mid-training evaluation). No
        cross-call prefix store by default: the weights may change between calls.
        ``exact_scores`` (under autocast) wraps the model's output head in an
        :class:`ExactScoringHead`, which changes the model object; off by default, as a
        model being trained keeps its own modules."""
        backend = cls.__new__(cls)
        backend.source = name
        backend.adapter = None
        backend.adapter_config = None
        prepare_tokenizer(tokenizer)
        backend._setup(model, tokenizer, batch_size, autocast, max_batch_tokens, name, prefix_cache_tokens)
        if exact_scores and backend.autocast:
            backend._exact_head = install_exact_scoring_head(model)
        return backend

    def _setup(self, model, tokenizer, batch_size, autocast, max_batch_tokens, name, prefix_cache_tokens) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if max_batch_tokens < 1:
            raise ValueError(f"max_batch_tokens must be >= 1, got {max_batch_tokens}")
        self.model = model
        self.tokenizer = tokenizer
        self._parameter_count = count_parameters(model)  # before any bf16 copy of a tied head
        self.device = next(model.parameters()).device
        self.dtype = next(model.parameters()).dtype
        self.autocast = resolve_autocast(autocast, self.device, self.dtype)
        self.batch_size = batch_size
        self.max_batch_tokens = max_batch_tokens
        self.name = name or f"hf:{Path(self.source).name}"
        self.usage = TokenUsage()
        self.last_usage = TokenUsage()
        self._cache_kw = _cache_keyword(model)
        eos: set[int] = set()
        config_eos = getattr(getattr(model, "generation_config", None), "eos_token_id", None)
        for value in config_eos if isinstance(config_eos, (list, tuple)) else [config_eos]:
            if value is not None:
                eos.add(int(value))
        if tokenizer.eos_token_id is not None:
            eos.add(int(tokenizer.eos_token_id))
        self._eos = eos
        self._max_positions = int(getattr(model.config, "max_position_embeddings", 1 << 30))
        self._init_prefix_reuse(prefix_cache_tokens)
        self._init_decoding()
        self.bf16_weights = 0  # projection weights cast to bf16 once (precast_linear_weights)
        self.gqa_attention = False  # masked forwards broadcast the KV heads (kv_cache.gqa_sdpa_attention)
        self._exact_head: Optional[ExactScoringHead] = None  # fp32 logits for scoring under autocast

    # ------------------------------------------------------------------ helpers

    @property
    def numerics(self) -> str:
        """The arithmetic the results come from, e.g. ``cpu-avx512-bf16:float32+bf16-autocast``
        (:func:`~dvvln.llm.numerics.numerics_label`); runs record it with every episode."""
        return numerics_label(self.device, self.dtype, self.autocast, self._exact_head is not None)

    def info(self) -> dict[str, Any]:
        """What is loaded, for ``dvvln model info`` and run records."""
        data: dict[str, Any] = {
            "name": self.name,
            "source": self.source,
            "architecture": type(self.model).__name__,
            "parameters": self._parameter_count,
            "dtype": str(self.dtype).replace("torch.", ""),
            "autocast_bf16": self.autocast,
            "numerics": self.numerics,
            "bf16_weights": self.bf16_weights,
            "gqa_attention": self.gqa_attention,
            "exact_scoring_head": self._exact_head is not None,
            "device": str(self.device),
            "threads": torch.get_num_threads(),
            "vocab_size": len(self.tokenizer),
            "max_positions": self._max_positions,
            "prefix_sharing": self.prefix_sharing,
        }
        if self.adapter is not None:
            data["adapter"] = self.adapter
            data["adapter_method"] = self.adapter_config.get("method")
            data["adapter_base_model"] = self.adapter_config.get("base_model")
        return data

    def chat_prompt(self, user: str, system: Optional[str] = None) -> str:
        """Wrap text in the tokenizer's chat template (instruct models answer better)."""
        return apply_chat_template(self.tokenizer, user, system)

    def encode(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=True)["input_ids"])

    def _precision(self):
        return precision(self.device.type, self.autocast)

    def _scoring_precision(self):
        """:meth:`_precision`, with fp32 output logits where the head allows it."""
        return scoring_precision(self._exact_head, self.device.type, self.autocast)

    def _forward(self, input_ids, attention_mask, position_ids, cache, logits_to_keep: int):
        kwargs = {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "position_ids": position_ids,
            "use_cache": cache is not None,
            "logits_to_keep": logits_to_keep,
        }
        if cache is not None:
            kwargs[self._cache_kw] = cache
        with self._precision():
            return self.model(**kwargs).logits.float()

    def _left_pad(self, sequences: Sequence[Sequence[int]]):
        width = max(len(seq) for seq in sequences)
        pad = self.tokenizer.pad_token_id
        ids = torch.full((len(sequences), width), pad, dtype=torch.long)
        mask = torch.zeros((len(sequences), width), dtype=torch.long)
        for row, seq in enumerate(sequences):
            if seq:
                ids[row, width - len(seq) :] = torch.tensor(seq, dtype=torch.long)
                mask[row, width - len(seq) :] = 1
        positions = (mask.cumsum(-1) - 1).clamp(min=0)
        return ids.to(self.device), mask.to(self.device), positions.to(self.device)

    def _chunks(self, lengths: Sequence[int], rows_per_item: int,
                order: Optional[Sequence[int]] = None) -> list[list[int]]:
        """Indices grouped (longest-first unless ``order`` is given) into batches
        that respect both limits."""
        if order is None:
            order = sorted(range(len(lengths)), key=lambda i: (-lengths[i], i))
        items_per_batch = max(1, self.batch_size // rows_per_item)
        chunks: list[list[int]] = []
        current: list[int] = []
        width = 0
        for index in order:
            too_many = len(current) >= items_per_batch
            too_big = current and (len(current) + 1) * max(width, lengths[index]) > self.max_batch_tokens
            if too_many or too_big:
                chunks.append(current)
                current, width = [], 0
            current.append(index)
            width = max(width, lengths[index])
        if current:
            chunks.append(current)
        return chunks
