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
"""

from __future__ import annotations

import contextlib
import time
from functools import lru_cache
from pathlib import Path
from typing import Any, Optional, Sequence

import torch

from dvvln.llm.adapters import read_adapter_config
from dvvln.llm.hub import count_parameters, prepare_tokenizer, resolve_device
from dvvln.llm.loading import load_causal_lm
from dvvln.llm.base import TokenUsage
from dvvln.llm.kv_cache import DEFAULT_HEADROOM, GrowingLayer, growing_cache, use_gqa_attention
from dvvln.llm.prefix_cache import PrefixStore
from dvvln.llm.util import apply_chat_template, check_generate_args, common_prefix_length, cut_at_stop, row_seed, UsageAccounting


@lru_cache(maxsize=1)
def cpu_kernel_family() -> str:
    """``cpu-<torch's vector ISA>`` plus ``-bf16`` where bf16 is native, e.g.
    ``cpu-avx512-bf16``: the CPUs on which the same model computes the same numbers."""
    try:
        capability = str(torch.backends.cpu.get_cpu_capability()).lower()
    except (AttributeError, RuntimeError):
        capability = "unknown"
    return f"cpu-{capability}" + ("-bf16" if cpu_has_fast_bf16() else "")


@lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """True when the CPU has native bf16 matrix instructions (AVX512-BF16 or AMX),
    where bf16 autocast speeds up prefill about 3x; elsewhere it is emulated."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def precast_linear_weights(model) -> int:
    """Keep bf16 copies of the projection weights, for a model run under bf16 autocast.

    Autocast casts every fp32 weight at the start of each call (its cache lives for
    one autocast region): for the 135M embedded model that is about 80 ms a call, and
    a DV-VLN decision makes three calls where a greedy one makes one. A weight cast
    once gives the same bf16 numbers. Embeddings and norms stay fp32, so the residual
    stream is unchanged; a tied output head gets its own bf16 copy. Only for a model
    the backend owns (never one that is being trained). Returns the weights cast."""
    embeddings = model.get_input_embeddings() if hasattr(model, "get_input_embeddings") else None
    embedding_weight = getattr(embeddings, "weight", None)
    count = 0
    for module in model.modules():
        if not isinstance(module, torch.nn.Linear) or module.weight.dtype != torch.float32:
            continue
        if module.weight is embedding_weight:
            module.weight = torch.nn.Parameter(module.weight.detach().to(torch.bfloat16), requires_grad=False)
        else:
            module.weight.data = module.weight.data.to(torch.bfloat16)
        count += 1
    return count


class ExactScoringHead(torch.nn.Module):
    """The output head of a model run under bf16 autocast, with an fp32 path for scoring.

    Under autocast the head's logits come out in bf16, whose step at logit magnitudes
    of 16-32 is 0.125: a True/False probability moves in steps of about 0.03, so the
    expected-value verifiers of most candidates tie exactly (measured on the shipped
    adapters: 4-6 distinct p(True) values over 200 verifier prompts, 56-58% of the
    correct-vs-wrong pairs tied; fp32 logits give 200 distinct values). With ``exact``
    set, the head runs in fp32 on the fp32 weights; otherwise (decoding) it is the bf16
    head it wraps. Scoring keeps few positions, so the fp32 head costs little there."""

    def __init__(self, head: torch.nn.Linear, weight: torch.Tensor, bias: Optional[torch.Tensor]):
        super().__init__()
        self.head = head
        # plain attributes, not parameters: the fp32 weight is often the input
        # embedding itself (a tied head), and must not be counted or cast twice
        self.fp32_weight = weight
        self.fp32_bias = bias
        self.exact = False

    @property
    def weight(self) -> torch.Tensor:  # code that inspects the head sees the one decoding uses
        return self.head.weight

    @property
    def bias(self) -> Optional[torch.Tensor]:
        return self.head.bias

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        if not self.exact:
            return self.head(hidden)
        with torch.autocast(device_type=hidden.device.type, enabled=False):
            return torch.nn.functional.linear(hidden.float(), self.fp32_weight, self.fp32_bias)


def install_exact_scoring_head(model) -> Optional[ExactScoringHead]:
    """Wrap a float32 model's linear output head in :class:`ExactScoringHead` (before
    :func:`precast_linear_weights` casts the head); None where there is no such head."""
    head = model.get_output_embeddings() if hasattr(model, "get_output_embeddings") else None
    if not isinstance(head, torch.nn.Linear) or head.weight.dtype != torch.float32:
        return None
    embeddings = model.get_input_embeddings() if hasattr(model, "get_input_embeddings") else None
    tied = head.weight is getattr(embeddings, "weight", None)
    weight = head.weight.detach() if tied else head.weight.detach().clone()
    bias = head.bias.detach().clone() if head.bias is not None else None
    wrapper = ExactScoringHead(head, weight, bias)
    model.set_output_embeddings(wrapper)
    if model.get_output_embeddings() is not wrapper:
        model.set_output_embeddings(head)
        return None
    return wrapper


NUCLEUS_TOP_K = 256
"""Candidates examined first for top-p sampling (the full sort is the fallback)."""

TAIL_GROUP_RATIO = 2
"""A scoring batch's rows run in one forward while the longest tail is at most this
many times the shortest (plus MIN_SHARED_PREFIX tokens)."""

MIN_SHARED_PREFIX = 16
"""Tokens two prompts must share before their common prefix is prefilled once."""

DEFAULT_PREFIX_CACHE_TOKENS = 32768
"""Prompt tokens whose KV states the HF backend keeps across calls (about 0.7 GiB for
SmolLM2-135M in bf16); 0 turns the cross-call store off."""


def shared_prefix_lengths(sequences: Sequence[Sequence[int]], min_shared: int = MIN_SHARED_PREFIX) -> list[int]:
    """Per sequence, how many leading tokens it shares with its most similar sibling
    (0 when under ``min_shared``), capped so at least one token of its own remains.

    The verifier prompts of one decision differ only after the instruction, the
    observation and the history, so this finds that shared head. After a
    lexicographic sort a sequence's longest common prefix with any other is the one
    with a neighbour, which keeps this O(n log n).
    """
    order = sorted(range(len(sequences)), key=lambda i: list(sequences[i]))
    shared = [0] * len(sequences)
    for left, right in zip(order, order[1:]):
        length = common_prefix_length(sequences[left], sequences[right])
        shared[left] = max(shared[left], length)
        shared[right] = max(shared[right], length)
    for index, seq in enumerate(sequences):
        length = min(shared[index], len(seq) - 1)
        shared[index] = length if length >= min_shared else 0
    return shared


def _new_cache(model, headroom: int = DEFAULT_HEADROOM):
    """A DynamicCache whose plain layers grow in place (:mod:`dvvln.llm.kv_cache`);
    ``headroom``: tokens expected beyond the first update, before any regrowth."""
    from transformers import DynamicCache

    try:
        cache = DynamicCache(config=model.config)
    except TypeError:
        cache = DynamicCache()
    return growing_cache(cache, headroom)


def _plain_dynamic_layers(cache) -> bool:
    """True when every layer of ``cache`` is a plain growing key/value layer, the only
    kind whose states the prefix store can cut out per row and put back."""
    from transformers.cache_utils import DynamicLayer

    layers = getattr(cache, "layers", None)
    return bool(layers) and all(type(layer) in (DynamicLayer, GrowingLayer) for layer in layers)


def _cache_keyword(model) -> str:
    """transformers 5.2x renamed ``past_key_values`` to ``cache``; support both."""
    import inspect

    parameters = inspect.signature(model.forward).parameters
    return "cache" if "cache" in parameters else "past_key_values"


class HFBackend(UsageAccounting):
    """Batched generation and scoring with a local transformers causal LM.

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
        if autocast == "auto":
            autocast = (
                self.device.type == "cpu" and self.dtype == torch.float32 and cpu_has_fast_bf16()
            )
        self.autocast = bool(autocast)
        self.batch_size = batch_size
        self.max_batch_tokens = max_batch_tokens
        self.name = name or f"hf:{Path(self.source).name}"
        self.usage = TokenUsage()
        self.last_usage = TokenUsage()
        self.last_finish_reasons: list[list[str]] = []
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
        #: Prefill a head shared by several prompts once (see ``_prefill``); off also
        #: turns off the cross-call store.
        self.prefix_sharing = True
        #: KV states of recent prompts for later calls that start the same way
        #: (None: only heads shared within one call are reused).
        self.prefix_store: Optional[PrefixStore] = PrefixStore(prefix_cache_tokens) if prefix_cache_tokens else None
        self._call_store: Optional[PrefixStore] = None
        self._store_supported: Optional[bool] = None  # plain (non-sliding) dynamic KV layers, checked once
        self._cached_in_call = 0  # prompt tokens served by shared heads in the current call
        #: Samples of a prompt that drew the same tokens share one decoded row
        #: (off: one row per sample, as a reference); ``decoded_rows`` counts rows x steps.
        self.merge_samples = True
        self.decoded_rows = 0
        self.bf16_weights = 0  # projection weights cast to bf16 once (precast_linear_weights)
        self.gqa_attention = False  # masked forwards broadcast the KV heads (kv_cache.gqa_sdpa_attention)
        self._exact_head: Optional[ExactScoringHead] = None  # fp32 logits for scoring under autocast

    # ------------------------------------------------------------------ helpers

    def clear_prefix_cache(self) -> None:
        """Forget the stored prompt states (needed after changing the weights)."""
        if self.prefix_store is not None:
            self.prefix_store.clear()

    @contextlib.contextmanager
    def _call_scope(self):
        """One public call: reset the reuse count and pick the store shared heads go
        to (the cross-call one, or a store of this call's heads only)."""
        self._cached_in_call = 0
        if not self.prefix_sharing:
            self._call_store = None
        elif self.prefix_store is not None:
            self._call_store = self.prefix_store
        else:
            self._call_store = PrefixStore(1 << 62)
        try:
            yield
        finally:
            self._call_store = None

    @property
    def numerics(self) -> str:
        """The arithmetic the results come from, e.g. ``cpu-avx512-bf16:float32+bf16-autocast``:
        the same seed gives the same trajectories only on the same path (bf16 autocast
        rounds differently from fp32, and the kernels differ between CPUs with and
        without native bf16), so runs record it with every episode."""
        device = cpu_kernel_family() if self.device.type == "cpu" else self.device.type
        path = f"{device}:{str(self.dtype).replace('torch.', '')}"
        if self.autocast:
            path += "+bf16-autocast"
            if self._exact_head is not None:
                path += "+fp32-scores"
        return path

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
        if self.autocast:
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @contextlib.contextmanager
    def _scoring_precision(self):
        """:meth:`_precision`, with fp32 output logits where the head allows it."""
        head = self._exact_head
        if head is not None:
            head.exact = True
        try:
            with self._precision():
                yield
        finally:
            if head is not None:
                head.exact = False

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

    def _sharing_order(self, encoded: Sequence[Sequence[int]]) -> Optional[list[int]]:
        """Lexicographic token order when some prompts share a head, so they land in
        the same batch; None (longest-first) otherwise."""
        if not self.prefix_sharing or not any(shared_prefix_lengths(encoded)):
            return None
        return sorted(range(len(encoded)), key=lambda i: (list(encoded[i]), i))

    # --------------------------------------------------------------- generation

    def generate(
        self,
        prompts: Sequence[str],
        n: int = 1,
        temperature: float = 0.0,
        top_p: float = 1.0,
        max_new_tokens: int = 64,
        stop: Sequence[str] = (),
        seed: int = 0,
    ) -> list[list[str]]:
        """n completions per prompt; temperature 0 is greedy (one decode, n copies)."""
        stop = check_generate_args(prompts, n, temperature, top_p, max_new_tokens, stop)
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(prompts))
        greedy = temperature == 0
        samples = 1 if greedy else n
        encoded = [self.encode(prompt) for prompt in prompts]
        for index, ids in enumerate(encoded):
            if not ids:
                raise ValueError(f"prompt {index} encodes to no tokens; give at least one character")
            if len(ids) + max_new_tokens > self._max_positions:
                raise ValueError(
                    f"prompt {index} has {len(ids)} tokens; with max_new_tokens={max_new_tokens} "
                    f"it exceeds the model's {self._max_positions} positions"
                )
        results: list[list[str]] = [[] for _ in prompts]
        reasons: list[list[str]] = [[] for _ in prompts]
        # One autocast scope for the whole call: its cache then holds the bf16 copies
        # of the weights across decode steps instead of re-casting them every step.
        with self._call_scope(), self._precision():
            self._generate_chunks(prompts, encoded, samples, seed, temperature, top_p,
                                  max_new_tokens, stop, usage, results, reasons)
        usage.cached_prompt_tokens = self._cached_in_call
        if greedy and n > 1:
            results = [row * n for row in results]
            reasons = [row * n for row in reasons]
        #: Per prompt and sample: "stop" (EOS or a stop string) or "length".
        self.last_finish_reasons = reasons
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return results

    def _generate_chunks(self, prompts, encoded, samples, seed, temperature, top_p,
                         max_new_tokens, stop, usage, results, reasons) -> None:
        order = self._sharing_order(encoded)
        for chunk in self._chunks([len(ids) for ids in encoded], samples, order):
            seeds = [row_seed(seed, j, prompts[i]) for i in chunk for j in range(samples)]
            texts, finished, generated = self._decode_batch(
                [encoded[i] for i in chunk], samples, seeds, temperature, top_p, max_new_tokens, stop
            )
            usage.prompt_tokens += sum(len(encoded[i]) for i in chunk)
            usage.generated_tokens += generated
            for position, index in enumerate(chunk):
                results[index] = texts[position * samples : (position + 1) * samples]
                reasons[index] = finished[position * samples : (position + 1) * samples]

    @torch.no_grad()
    def _decode_batch(
        self,
        prompt_ids: list[list[int]],
        samples: int,
        seeds: list[int],
        temperature: float,
        top_p: float,
        max_new_tokens: int,
        stop: tuple[str, ...],
    ) -> tuple[list[str], list[str], int]:
        rows = len(prompt_ids) * samples
        if max_new_tokens == 0:
            return [""] * rows, ["length"] * rows, 0
        cache, logits, mask, next_position = self._prefill(prompt_ids)
        generators = None
        if temperature > 0:
            generators = []
            for value in seeds:
                generator = torch.Generator(device="cpu")
                generator.manual_seed(value)
                generators.append(generator)
        # Samples that have drawn the same tokens so far have the same states: they
        # share one computed row (``owner``) until their draws differ, each still
        # drawing from its own generator. On DV-VLN's CoTs this halves the rows
        # decoded (the K samples agree on the template and often on the landmark).
        active = list(range(rows))
        owner = [row // samples for row in range(rows)]
        computed = len(prompt_ids)
        if not self.merge_samples and samples > 1:  # one computed row per sample throughout
            cache.batch_repeat_interleave(samples)
            logits = logits.repeat_interleave(samples, dim=0)
            mask = mask.repeat_interleave(samples, dim=0)
            next_position = next_position.repeat_interleave(samples, dim=0)
            owner, computed = list(range(rows)), rows
        outputs: list[list[int]] = [[] for _ in range(rows)]
        finished = ["length"] * rows
        generated = 0
        for step in range(max_new_tokens):
            if owner != list(range(computed)):
                row_logits = logits[torch.tensor(owner, dtype=torch.long, device=logits.device)]
            else:
                row_logits = logits
            tokens = self._choose(row_logits, active, generators, temperature, top_p)
            keep: list[int] = []
            for slot, row in enumerate(active):
                token = int(tokens[slot])
                generated += 1
                if token in self._eos:
                    finished[row] = "stop"
                    continue
                outputs[row].append(token)
                if stop and self._hit_stop(outputs[row], stop):
                    finished[row] = "stop"
                    continue
                keep.append(slot)
            if not keep or step == max_new_tokens - 1:
                break
            merged: dict[tuple[int, int], int] = {}
            sources: list[int] = []  # computed row each new computed row continues
            step_tokens: list[int] = []
            new_owner: list[int] = []
            for slot in keep:
                key = (owner[slot], int(tokens[slot]) if self.merge_samples else slot)
                if key not in merged:
                    merged[key] = len(sources)
                    sources.append(owner[slot])
                    step_tokens.append(int(tokens[slot]))
                new_owner.append(merged[key])
            active = [active[slot] for slot in keep]
            owner = new_owner
            if sources != list(range(computed)):
                index = torch.tensor(sources, dtype=torch.long, device=self.device)
                cache.batch_select_indices(index)
                mask = mask[index]
                next_position = next_position[index]
            computed = len(sources)
            self.decoded_rows += computed
            mask = torch.cat([mask, torch.ones_like(mask[:, :1])], dim=1)
            step_ids = torch.tensor(step_tokens, dtype=torch.long, device=self.device).view(-1, 1)
            logits = self._forward(step_ids, mask, next_position, cache, logits_to_keep=1)[:, -1, :]
            next_position = next_position + 1
        texts = []
        for row in range(rows):
            text = self.tokenizer.decode(outputs[row], skip_special_tokens=True)
            texts.append(cut_at_stop(text, stop)[0])
        return texts, finished, generated

    def _prefill(self, prompt_ids: list[list[int]], keep: int = 1, min_tail: Optional[Sequence[int]] = None,
                 scoring: bool = False):
        """KV cache, logits of the last ``keep`` positions, attention mask and next
        positions for a batch of prompts.

        With prefix sharing on, a head shared by several prompts of the batch
        (``shared_prefix_lengths``) is prefilled once into the call's prefix store,
        and every prompt then starts from the longest stored prefix it has -- from
        this call or, with a cross-call store, an earlier one -- computing only its
        tail. ``min_tail[i]`` keeps at least that many of row i's last tokens in its
        tail (scoring needs logits there); the default is one. ``scoring=True``: only
        logits are wanted, so no cache is returned, the rows stay out of the
        cross-call store (scored verifier prompts are read once; copying their states
        out costs more than it saves), and rows with very different tails run in
        separate forwards, so a row with a stored prefix is not padded to the length
        of one that has none.
        """
        needs = list(min_tail) if min_tail is not None else [1] * len(prompt_ids)
        store = self._call_store
        if store is not None and self._store_supported is not False:
            shared = shared_prefix_lengths(prompt_ids)
            members: dict[tuple[int, ...], int] = {}
            for ids, length, need in zip(prompt_ids, shared, needs):
                length = min(length, len(ids) - need)
                if length >= MIN_SHARED_PREFIX:
                    head = tuple(ids[:length])
                    members[head] = members.get(head, 0) + 1
            # a head is worth its own forward when several prompts share it and it is
            # not (nearly) all in the store already
            missing = [list(h) for h, count in members.items()
                       if count > 1 and len(h) - store.match(h)[0] >= MIN_SHARED_PREFIX]
            forwarded = 0
            if missing:
                forwarded = self._forward_rows(missing, [1] * len(missing), 1, store, keep_rows=True)[4]
            if scoring:
                logits, reused = self._forward_tail_groups(prompt_ids, needs, keep, store)
                self._cached_in_call += reused - forwarded
                return None, logits, None, None
            cache, logits, mask, positions, _, reused = self._forward_rows(
                prompt_ids, needs, keep, store, keep_rows=store is self.prefix_store)
            self._cached_in_call += reused - forwarded
            return cache, logits, mask, positions
        cache, logits, mask, positions, _, _ = self._forward_rows(prompt_ids, needs, keep, None, keep_rows=False)
        return cache, logits, mask, positions

    def _forward_tail_groups(self, prompt_ids, needs, keep: int, store: PrefixStore):
        """Logits of :meth:`_forward_rows`, computed in groups of rows whose tails (the
        tokens beyond their stored prefixes) are of similar length: one forward pads
        every row to the longest tail, which for a verifier batch mixing rows with a
        stored head (30 tokens left) and rows without one (300) multiplies the work."""
        matches = self._matches(prompt_ids, needs, store)
        tails = [len(ids) - length for ids, (length, _) in zip(prompt_ids, matches)]
        order = sorted(range(len(prompt_ids)), key=lambda i: tails[i])
        groups: list[list[int]] = [[]]
        for index in order:
            group = groups[-1]
            if group and tails[index] > TAIL_GROUP_RATIO * tails[group[0]] + MIN_SHARED_PREFIX:
                groups.append([])
            groups[-1].append(index)
        if len(groups) == 1:
            _, logits, _, _, _, reused = self._forward_rows(prompt_ids, needs, keep, store, False, matches)
            return logits, reused
        parts, reused = [], 0
        for group in groups:
            _, part, _, _, _, group_reused = self._forward_rows(
                [prompt_ids[i] for i in group], [needs[i] for i in group], keep, store, False,
                [matches[i] for i in group])
            if keep > 1 and part.shape[1] < keep:  # a group of short rows: logits stay right-aligned
                part = torch.cat([part.new_zeros((part.shape[0], keep - part.shape[1], part.shape[2])), part], dim=1)
            parts.append(part)
            reused += group_reused
        logits = torch.cat(parts, dim=0)
        inverse = torch.empty(len(order), dtype=torch.long)
        inverse[torch.tensor(order, dtype=torch.long)] = torch.arange(len(order))
        return logits[inverse.to(logits.device)], reused

    @staticmethod
    def _matches(prompt_ids, needs, store: Optional[PrefixStore]) -> list[tuple[int, Any]]:
        """(stored prefix length, entry) per row; (0, None) below MIN_SHARED_PREFIX."""
        matches = []
        for ids, need in zip(prompt_ids, needs):
            length, entry = store.match(ids, len(ids) - need) if store is not None else (0, None)
            matches.append((length, entry) if length >= MIN_SHARED_PREFIX else (0, None))
        return matches

    def _forward_rows(self, prompt_ids, needs, keep: int, store: Optional[PrefixStore], keep_rows: bool,
                      matches: Optional[list] = None):
        """One forward of a batch whose rows start from their stored prefixes.

        A row is ``[pad][stored prefix][pad][rest]``: the mask skips both pads and
        positions count only real tokens, so the model sees the same sequence as in
        one pass. ``keep_rows`` puts every row's full states into the store.
        ``matches``: the rows' :meth:`_matches`, when the caller has them already.
        Returns (cache, logits, mask, next positions, tokens computed, tokens reused).
        """
        if matches is None:
            matches = self._matches(prompt_ids, needs, store)
        past_width = max(length for length, _ in matches)
        if past_width == 0:
            cache = _new_cache(self.model)
            ids, mask, positions = self._left_pad(prompt_ids)
            tails = prompt_ids
        else:
            tails = [list(ids[length:]) for ids, (length, _) in zip(prompt_ids, matches)]
            cache = _new_cache(self.model, headroom=max(len(t) for t in tails) + DEFAULT_HEADROOM)
            past_mask = torch.zeros((len(prompt_ids), past_width), dtype=torch.long)
            first = next(entry for _, entry in matches if entry is not None)
            for layer in range(len(first.keys)):
                k, v = first.keys[layer], first.values[layer]
                shape = (len(prompt_ids), k.shape[0], past_width, k.shape[2])
                target = cache.layers[layer] if getattr(cache, "layers", None) else None
                if isinstance(target, GrowingLayer):
                    keys, values = target.start(shape, v.dtype, k.device)
                else:
                    keys = torch.zeros(shape, dtype=k.dtype, device=k.device)
                    values = torch.zeros(shape, dtype=v.dtype, device=v.device)
                for row, (length, entry) in enumerate(matches):
                    if entry is not None:
                        keys[row, :, past_width - length :] = entry.keys[layer][:, :length]
                        values[row, :, past_width - length :] = entry.values[layer][:, :length]
                if not isinstance(target, GrowingLayer):
                    cache.update(keys, values, layer)
            for row, (length, entry) in enumerate(matches):
                if entry is not None:
                    past_mask[row, past_width - length :] = 1
                    store.touch(entry, length)
            ids, tail_mask, _ = self._left_pad(tails)
            mask = torch.cat([past_mask.to(self.device), tail_mask], dim=1)
            positions = (mask.cumsum(-1) - 1).clamp(min=0)[:, -ids.shape[1]:]
        logits = self._forward(ids, mask, positions, cache, logits_to_keep=keep)
        if self._store_supported is None:
            self._store_supported = _plain_dynamic_layers(cache)
        if keep_rows and store is not None and self._store_supported:
            valid = mask.bool()
            for row, sequence in enumerate(prompt_ids):
                where = valid[row]
                store.add(sequence, [layer.keys[row][:, where] for layer in cache.layers],
                          [layer.values[row][:, where] for layer in cache.layers])
        computed = sum(len(t) for t in tails)
        reused = sum(length for length, _ in matches)
        return cache, logits[:, -1, :] if keep == 1 else logits, mask, positions[:, -1:] + 1, computed, reused

    def _hit_stop(self, tokens: list[int], stop: tuple[str, ...]) -> bool:
        text = self.tokenizer.decode(tokens, skip_special_tokens=True)
        return any(token in text for token in stop)

    def _choose(self, logits, active, generators, temperature: float, top_p: float) -> torch.Tensor:
        """Greedy argmax, or inverse-CDF sampling with one uniform draw per row from
        that row's own generator (nucleus-truncated when top_p < 1)."""
        if generators is None:
            return logits.argmax(dim=-1).cpu()
        probs = torch.softmax(logits / temperature, dim=-1)
        if top_p < 1:
            # Nucleus: the smallest prefix of the descending probabilities whose mass
            # reaches top_p. The top NUCLEUS_TOP_K hold it almost always, and taking
            # them is far cheaper than sorting a 50k vocabulary for every row.
            k = min(NUCLEUS_TOP_K, probs.shape[-1])
            top, order = torch.topk(probs, k, dim=-1, sorted=True)
            if bool((top.sum(dim=-1) < top_p).any()):
                top, order = torch.sort(probs, dim=-1, descending=True, stable=True)
            before = top.cumsum(dim=-1) - top
            probs = top.masked_fill(before >= top_p, 0.0)
        else:
            order = None  # inverse CDF in vocabulary order: exact, and no sort needed
        cdf = probs.cumsum(dim=-1)
        uniforms = torch.cat([torch.rand(1, generator=generators[row]) for row in active])
        targets = (uniforms.to(cdf.device) * cdf[:, -1]).unsqueeze(1)
        picks = torch.searchsorted(cdf, targets, right=True).clamp(max=cdf.shape[1] - 1)
        if order is not None:
            picks = order.gather(1, picks)
        return picks.view(-1).cpu()

    # ------------------------------------------------------------------ scoring

    def _split_pair(self, prompt: str, continuation: str) -> tuple[list[int], list[int]]:
        """(context ids, continuation ids): the tokens of prompt+continuation beyond
        their common prefix with the prompt's own tokens are the ones scored."""
        prompt_ids = self.encode(prompt)
        full_ids = self.encode(prompt + continuation)
        split = common_prefix_length(prompt_ids, full_ids)
        context, scored = full_ids[:split], full_ids[split:]
        if not context and scored:
            bos = self.tokenizer.bos_token_id
            if bos is None:
                raise ValueError("cannot score from an empty prompt: the tokenizer has no BOS token")
            context = [bos]
        return context, scored

    def score(self, prompts: Sequence[str], continuations: Sequence[str]) -> list[float]:
        """log p(continuation | prompt) summed over the continuation's tokens."""
        if len(prompts) != len(continuations):
            raise ValueError(
                f"score: {len(prompts)} prompts but {len(continuations)} continuations"
            )
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(prompts))
        pairs = [self._split_pair(p, c) for p, c in zip(prompts, continuations)]
        totals = [0.0] * len(pairs)
        work = [i for i, (_, scored) in enumerate(pairs) if scored]
        for index, (context, scored) in enumerate(pairs):
            if len(context) + len(scored) > self._max_positions:
                raise ValueError(
                    f"score: pair {index} has {len(context) + len(scored)} tokens, more than "
                    f"the model's {self._max_positions} positions"
                )
        lengths = [len(pairs[i][0]) + len(pairs[i][1]) for i in work]
        order = self._sharing_order([pairs[i][0] + pairs[i][1] for i in work])
        with self._call_scope(), self._scoring_precision():
            for chunk in self._chunks(lengths, 1, order):
                members = [work[k] for k in chunk]
                values = self._score_batch([pairs[i] for i in members])
                for index, value in zip(members, values):
                    totals[index] = value
        usage.prompt_tokens = sum(len(context) for context, _ in pairs)
        usage.scored_tokens = sum(len(scored) for _, scored in pairs)
        usage.cached_prompt_tokens = self._cached_in_call
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return totals

    @torch.no_grad()
    def _score_batch(self, pairs: list[tuple[list[int], list[int]]]) -> list[float]:
        longest = max(len(scored) for _, scored in pairs)
        _, logits, _, _ = self._prefill([context + scored for context, scored in pairs], keep=longest + 1,
                                        min_tail=[len(scored) + 1 for _, scored in pairs], scoring=True)
        values = []
        for row, (_, scored) in enumerate(pairs):
            count = len(scored)
            window = logits[row, longest - count : longest, :]
            logprobs = torch.log_softmax(window, dim=-1)
            target = torch.tensor(scored, dtype=torch.long, device=logprobs.device)
            values.append(float(logprobs.gather(1, target.view(-1, 1)).sum()))
        return values

    def score_choices(self, prompt: str, options: Sequence[str]) -> list[float]:
        """Probabilities of ``options`` as continuations of ``prompt``, normalised
        over the options (e.g. ["True", "False"] -> [p, 1 - p])."""
        return self.score_choices_batch([prompt], [options])[0]

    def score_choices_batch(
        self, prompts: Sequence[str], options: Sequence[Sequence[str]]
    ) -> list[list[float]]:
        """:meth:`score_choices` for many prompts. When every option of a prompt is
        one token appended cleanly, one forward pass of the prompt serves them all."""
        if len(prompts) != len(options):
            raise ValueError(f"score_choices: {len(prompts)} prompts but {len(options)} option lists")
        for index, option_list in enumerate(options):
            if not option_list:
                raise ValueError(f"score_choices: prompt {index} has no options")
        results: list[Optional[list[float]]] = [None] * len(prompts)
        fast: list[tuple[int, list[int], list[int]]] = []
        slow: list[int] = []
        for index, (prompt, option_list) in enumerate(zip(prompts, options)):
            split = [self._split_pair(prompt, option) for option in option_list]
            contexts = {tuple(context) for context, _ in split}
            if len(contexts) == 1 and all(len(scored) == 1 for _, scored in split):
                fast.append((index, split[0][0], [scored[0] for _, scored in split]))
            else:
                slow.append(index)
        if fast:
            started = time.perf_counter()
            usage = TokenUsage(calls=1, prompts=len(fast))
            contexts = [context for _, context, _ in fast]
            chunks = self._chunks([len(context) for context in contexts], 1, self._sharing_order(contexts))
            with self._call_scope(), self._scoring_precision():
                for chunk in chunks:
                    batch = [fast[k] for k in chunk]
                    log_rows = self._next_token_logprobs([context for _, context, _ in batch])
                    for (index, _, tokens), row in zip(batch, log_rows):
                        values = row[torch.tensor(tokens, dtype=torch.long)]
                        results[index] = torch.softmax(values, dim=0).tolist()
            usage.prompt_tokens = sum(len(context) for _, context, _ in fast)
            usage.scored_tokens = sum(len(tokens) for _, _, tokens in fast)
            usage.cached_prompt_tokens = self._cached_in_call
            usage.seconds = time.perf_counter() - started
            self._account(usage)
        if slow:
            flat_prompts = [prompts[i] for i in slow for _ in options[i]]
            flat_options = [option for i in slow for option in options[i]]
            scores = self.score(flat_prompts, flat_options)
            cursor = 0
            for index in slow:
                count = len(options[index])
                values = torch.tensor(scores[cursor : cursor + count], dtype=torch.float64)
                results[index] = torch.softmax(values, dim=0).tolist()
                cursor += count
        return [list(row) for row in results]  # type: ignore[arg-type]

    def token_logprobs(self, texts: Sequence[str]) -> list[list[tuple[str, int, Optional[float]]]]:
        """Per text, every token as (text piece, character offset, log p given the
        tokens before it; None for the first). This is what an OpenAI-style
        ``echo`` + ``logprobs`` request returns, so the server can offer scoring."""
        started = time.perf_counter()
        usage = TokenUsage(calls=1, prompts=len(texts))
        encoded = []
        for text in texts:
            enc = self.tokenizer(text, add_special_tokens=True, return_offsets_mapping=True)
            encoded.append((list(enc["input_ids"]), [tuple(o) for o in enc["offset_mapping"]]))
        results: list[list[tuple[str, int, Optional[float]]]] = [[] for _ in texts]
        work = [i for i, (ids, _) in enumerate(encoded) if ids]
        for chunk in self._chunks([len(encoded[i][0]) for i in work], 1):
            members = [work[k] for k in chunk]
            rows = [encoded[i][0] for i in members]
            with self._scoring_precision():
                values = self._all_logprobs(rows)
            for index, ids, row_values in zip(members, rows, values):
                offsets = encoded[index][1]
                pieces = []
                for position in range(len(ids)):
                    start, end = offsets[position]
                    piece = texts[index][start:end]
                    logprob = None if position == 0 else float(row_values[position - 1])
                    pieces.append((piece, int(start), logprob))
                results[index] = pieces
        usage.scored_tokens = sum(len(ids) for ids, _ in encoded)
        usage.seconds = time.perf_counter() - started
        self._account(usage)
        return results

    @torch.no_grad()
    def _all_logprobs(self, rows: list[list[int]]) -> list[list[float]]:
        """log p(token t | tokens < t) for t >= 1 of every row (left padded batch)."""
        ids, mask, positions = self._left_pad(rows)
        logits = self._forward(ids, mask, positions, None, logits_to_keep=0)
        width = ids.shape[1]
        out = []
        for row, seq in enumerate(rows):
            count = len(seq)
            if count < 2:
                out.append([])
                continue
            window = torch.log_softmax(logits[row, width - count : width - 1, :], dim=-1)
            target = ids[row, width - count + 1 :].view(-1, 1)
            out.append(window.gather(1, target).view(-1).tolist())
        return out

    @torch.no_grad()
    def _next_token_logprobs(self, contexts: list[list[int]]) -> list[torch.Tensor]:
        _, logits, _, _ = self._prefill(contexts, scoring=True)
        return list(torch.log_softmax(logits, dim=-1).cpu())
