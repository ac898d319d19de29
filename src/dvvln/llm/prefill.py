"""Prefill with prompt-state reuse: the KV states of a prompt's head are computed once.

Owns the KV caches a prefill starts (:func:`new_cache`), the heads that several
prompts of one call share (:func:`shared_prefix_lengths`; prefilled once), the
cross-call :class:`~dvvln.llm.prefix_cache.PrefixStore` of recent prompts' states,
and :class:`PrefillMixin`, the backend's prefill: each prompt starts from the
longest stored prefix it has and computes only its tail, with a mask and positions
under which the model sees the same sequence as in one pass.
"""

from __future__ import annotations

import contextlib
from typing import Any, Optional, Sequence

import torch

from dvvln.llm.kv_cache import DEFAULT_HEADROOM, GrowingLayer, growing_cache
from dvvln.llm.prefix_cache import PrefixStore
from dvvln.llm.util import common_prefix_length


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


def new_cache(model, headroom: int = DEFAULT_HEADROOM):
    """A DynamicCache whose plain layers grow in place (:mod:`dvvln.llm.kv_cache`);
    ``headroom``: tokens expected beyond the first update, before any regrowth."""
    from transformers import DynamicCache

    try:
        cache = DynamicCache(config=model.config)
    except TypeError:
        cache = DynamicCache()
    return growing_cache(cache, headroom)


def plain_dynamic_layers(cache) -> bool:
    """True when every layer of ``cache`` is a plain growing key/value layer, the only
    kind whose states the prefix store can cut out per row and put back."""
    from transformers.cache_utils import DynamicLayer

    layers = getattr(cache, "layers", None)
    return bool(layers) and all(type(layer) in (DynamicLayer, GrowingLayer) for layer in layers)


class PrefillMixin:
    """The backend's prefill and its prompt-state reuse (a mixin of
    :class:`~dvvln.llm.hf.HFBackend`).

    Owns ``prefix_sharing``, ``prefix_store`` and the per-call reuse state. The host
    provides ``model``, ``device``, ``_forward(ids, mask, positions, cache,
    logits_to_keep)`` (one model call, logits in fp32) and ``_left_pad(sequences)``.
    """

    def _init_prefix_reuse(self, prefix_cache_tokens: int) -> None:
        #: Prefill a head shared by several prompts once (see ``_prefill``); off also
        #: turns off the cross-call store.
        self.prefix_sharing = True
        #: KV states of recent prompts for later calls that start the same way
        #: (None: only heads shared within one call are reused).
        self.prefix_store: Optional[PrefixStore] = PrefixStore(prefix_cache_tokens) if prefix_cache_tokens else None
        self._call_store: Optional[PrefixStore] = None
        self._store_supported: Optional[bool] = None  # plain (non-sliding) dynamic KV layers, checked once
        self._cached_in_call = 0  # prompt tokens served by shared heads in the current call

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

    def _sharing_order(self, encoded: Sequence[Sequence[int]]) -> Optional[list[int]]:
        """Lexicographic token order when some prompts share a head, so they land in
        the same batch; None (longest-first) otherwise."""
        if not self.prefix_sharing or not any(shared_prefix_lengths(encoded)):
            return None
        return sorted(range(len(encoded)), key=lambda i: (list(encoded[i]), i))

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
            cache = new_cache(self.model)
            ids, mask, positions = self._left_pad(prompt_ids)
            tails = prompt_ids
        else:
            tails = [list(ids[length:]) for ids, (length, _) in zip(prompt_ids, matches)]
            cache = new_cache(self.model, headroom=max(len(t) for t in tails) + DEFAULT_HEADROOM)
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
            self._store_supported = plain_dynamic_layers(cache)
        if keep_rows and store is not None and self._store_supported:
            valid = mask.bool()
            for row, sequence in enumerate(prompt_ids):
                where = valid[row]
                store.add(sequence, [layer.keys[row][:, where] for layer in cache.layers],
                          [layer.values[row][:, where] for layer in cache.layers])
        computed = sum(len(t) for t in tails)
        reused = sum(length for length, _ in matches)
        return cache, logits[:, -1, :] if keep == 1 else logits, mask, positions[:, -1:] + 1, computed, reused
