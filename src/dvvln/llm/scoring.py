"""Scoring: log-probabilities of given text under the model, with no decoding.

Owns ``score`` (log p(continuation | prompt)), ``score_choices`` /
``score_choices_batch`` (probabilities over a closed set of options; one forward
serves every single-token option of a prompt) and ``token_logprobs`` (every
token's log-probability, for OpenAI-style ``echo``). All of them run under the
scoring precision: fp32 output logits where the backend has an
:class:`~dvvln.llm.numerics.ExactScoringHead`.
"""

from __future__ import annotations

import time
from typing import Optional, Sequence

import torch

from dvvln.llm.base import TokenUsage
from dvvln.llm.util import common_prefix_length


class ScoringMixin:
    """Scoring for :class:`~dvvln.llm.hf.HFBackend` (a mixin; no state of its own).

    The host provides ``tokenizer``, ``encode``, ``_max_positions``, the prefill
    (``_call_scope``, ``_sharing_order``, ``_prefill``, ``_cached_in_call``),
    ``_chunks``, ``_left_pad``, ``_forward``, ``_scoring_precision`` and ``_account``.
    """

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
