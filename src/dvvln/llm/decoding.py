"""Decoding: batched greedy and sampled generation with shared rows.

Owns ``generate``: n samples of a prompt share one prefill, samples that have drawn
the same tokens so far share one decoded row, every sample draws from its own
random stream (seeded from the call's seed, the sample index and the prompt text),
and rows that hit EOS or a stop string leave the batch at once. The token choice
itself (greedy argmax, or inverse-CDF sampling with nucleus truncation) is
:func:`choose_tokens`.
"""

from __future__ import annotations

import time
from typing import Sequence

import torch

from dvvln.llm.base import TokenUsage
from dvvln.llm.util import check_generate_args, cut_at_stop, row_seed


NUCLEUS_TOP_K = 256
"""Candidates examined first for top-p sampling (the full sort is the fallback)."""


def choose_tokens(logits, active, generators, temperature: float, top_p: float) -> torch.Tensor:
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


def hit_stop(tokenizer, tokens: list[int], stop: tuple[str, ...]) -> bool:
    """Whether the decoded text of ``tokens`` contains one of the stop strings."""
    text = tokenizer.decode(tokens, skip_special_tokens=True)
    return any(token in text for token in stop)


class DecodingMixin:
    """``generate`` for :class:`~dvvln.llm.hf.HFBackend` (a mixin).

    Owns ``merge_samples``, ``decoded_rows`` and ``last_finish_reasons``. The host
    provides ``tokenizer``, ``device``, ``encode``, ``_eos`` (token ids that end a row),
    ``_max_positions``, the prefill (``_call_scope``, ``_sharing_order``, ``_prefill``),
    ``_chunks``, ``_precision``, ``_forward`` and ``_account``.
    """

    def _init_decoding(self) -> None:
        self.last_finish_reasons: list[list[str]] = []
        #: Samples of a prompt that drew the same tokens share one decoded row
        #: (off: one row per sample, as a reference); ``decoded_rows`` counts rows x steps.
        self.merge_samples = True
        self.decoded_rows = 0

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
            tokens = choose_tokens(row_logits, active, generators, temperature, top_p)
            keep: list[int] = []
            for slot, row in enumerate(active):
                token = int(tokens[slot])
                generated += 1
                if token in self._eos:
                    finished[row] = "stop"
                    continue
                outputs[row].append(token)
                if stop and hit_stop(self.tokenizer, outputs[row], stop):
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
