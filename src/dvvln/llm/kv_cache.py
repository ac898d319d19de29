"""A key/value cache layer that grows in place, with keys kept in the values' dtype.

Why not transformers' ``DynamicLayer``: it concatenates every new token onto the whole
cache, so each decode step copies every row's states, and under bf16 autocast on a
CPU it keeps keys in fp32 (rotary embeddings multiply the bf16 projection by fp32
cos/sin) while values are bf16 -- and attention then casts the whole fp32 key cache
back to bf16 on every step. With K samples per prompt those copies, not the matmuls,
dominate a decode step. This layer writes new states into a buffer with headroom
(doubling when full) and stores keys in the values' dtype. Attention reads exactly the
bf16 keys it read before (autocast rounds them the same way), so logits are
bit-identical; in fp32 nothing is cast at all.

Beside it, :func:`gqa_sdpa_attention`, the other half of how these states are read:
attention that broadcasts the key/value heads instead of copying them per query head.
"""

from __future__ import annotations

from typing import Optional

import torch
from transformers.cache_utils import DynamicLayer

DEFAULT_HEADROOM = 64
"""Token slots allocated beyond the first update (a decode run appends this many
before the first regrowth)."""


class GrowingLayer(DynamicLayer):
    """``DynamicLayer`` with in-place appends; ``keys``/``values`` are views of the
    filled part of the buffers."""

    def __init__(self, headroom: int = DEFAULT_HEADROOM):
        super().__init__()
        if headroom < 0:
            raise ValueError(f"headroom must be >= 0, got {headroom}")
        self.headroom = headroom
        self._key_buffer: Optional[torch.Tensor] = None
        self._value_buffer: Optional[torch.Tensor] = None
        self._length = 0

    # The mixin and DynamicLayer assign ``self.keys``/``self.values`` directly (reset,
    # crop); a whole tensor assigned becomes the buffer, filled to its length.
    @property
    def keys(self) -> Optional[torch.Tensor]:
        if self._key_buffer is None:
            return None
        return self._key_buffer[:, :, : self._length]

    @keys.setter
    def keys(self, tensor: Optional[torch.Tensor]) -> None:
        self._key_buffer = tensor
        self._length = 0 if tensor is None or tensor.dim() < 3 else tensor.shape[-2]

    @property
    def values(self) -> Optional[torch.Tensor]:
        if self._value_buffer is None:
            return None
        return self._value_buffer[:, :, : self._length]

    @values.setter
    def values(self, tensor: Optional[torch.Tensor]) -> None:
        self._value_buffer = tensor

    def lazy_initialization(self, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        self.device = key_states.device
        self.is_initialized = True

    @staticmethod
    def _allocate(like: torch.Tensor, capacity: int) -> torch.Tensor:
        """An empty buffer with ``like``'s rows, heads, dim and dtype, ``capacity`` long."""
        return like.new_empty((like.shape[0], like.shape[1], capacity, like.shape[3]))

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, *args, **kwargs):
        if not self.is_initialized:
            self.lazy_initialization(key_states, value_states)
        key_states = key_states.to(value_states.dtype)
        new = key_states.shape[-2]
        if self._key_buffer is None or self._length == 0:
            capacity = new + self.headroom
            self._key_buffer = self._allocate(value_states, capacity)
            self._value_buffer = self._allocate(value_states, capacity)
            self._length = 0
        elif self._length + new > self._key_buffer.shape[2]:
            capacity = max(2 * self._key_buffer.shape[2], self._length + new + self.headroom)
            for name in ("_key_buffer", "_value_buffer"):
                old = getattr(self, name)
                grown = self._allocate(old, capacity)
                grown[:, :, : self._length] = old[:, :, : self._length]
                setattr(self, name, grown)
        end = self._length + new
        self._key_buffer[:, :, self._length : end] = key_states
        self._value_buffer[:, :, self._length : end] = value_states
        self._length = end
        return self.keys, self.values

    def start(self, shape, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Zeroed key and value states of ``shape`` (rows, heads, length, dim) to fill
        in place: a batch that starts from stored prefixes writes them here with no
        extra copy (zeros, not uninitialised memory, under the masked pads: a NaN
        there would survive the mask)."""
        rows, heads, length, dim = shape
        capacity = length + self.headroom
        self._key_buffer = torch.zeros((rows, heads, capacity, dim), dtype=dtype, device=device)
        self._value_buffer = torch.zeros((rows, heads, capacity, dim), dtype=dtype, device=device)
        self._length = length
        self.device = device
        self.is_initialized = True
        return self.keys, self.values

    def get_seq_length(self) -> int:
        return self._length

    def crop(self, tokens_to_remove: int) -> None:
        if tokens_to_remove > 0:
            raise ValueError("crop takes a negative number of tokens to remove")
        if tokens_to_remove and self._length:
            self._length = max(0, self._length + tokens_to_remove)

    def batch_repeat_interleave(self, repeats: int) -> None:
        if self._length:
            self._key_buffer = self._key_buffer.repeat_interleave(repeats, dim=0)
            self._value_buffer = self._value_buffer.repeat_interleave(repeats, dim=0)

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        if self._length:
            self._key_buffer = self._key_buffer[indices]
            self._value_buffer = self._value_buffer[indices]

    def reset(self) -> None:
        self._key_buffer = self._value_buffer = None
        self._length = 0
        self.is_initialized = False


def growing_cache(cache, headroom: int = DEFAULT_HEADROOM):
    """Swap the plain ``DynamicLayer``s of a fresh ``DynamicCache`` for growing ones
    (other layer kinds, e.g. sliding windows, are left alone)."""
    layers = getattr(cache, "layers", None)
    if layers:
        for index, layer in enumerate(layers):
            if type(layer) is DynamicLayer and not layer.is_initialized:
                layers[index] = GrowingLayer(headroom)
    return cache


GQA_ATTENTION = "dvvln_sdpa_gqa"
"""Name of :func:`gqa_sdpa_attention` in transformers' attention registry."""


def gqa_sdpa_attention(module, query, key, value, attention_mask, dropout: float = 0.0,
                       scaling: Optional[float] = None, is_causal: Optional[bool] = None, **kwargs):
    """transformers' sdpa attention, except that a masked multi-token forward lets the
    kernel broadcast the key/value heads (``enable_gqa``) instead of first copying
    them once per query head. transformers does that copy whenever a mask is given,
    because CUDA kernels then fall back to the slow path; torch's CPU kernel gives the
    same numbers either way (tested), and every prefill from stored prefixes and every
    scoring pass here has a mask. Single-token decode steps and unmasked forwards go
    to transformers' own function, which already avoids the copy there."""
    from transformers.integrations.sdpa_attention import sdpa_attention_forward

    groups = getattr(module, "num_key_value_groups", 1)
    plain = (
        groups == 1 or attention_mask is None or query.shape[2] == 1 or query.device.type != "cpu"
        or kwargs.get("position_bias") is not None or kwargs.get("softcap") is not None
        or kwargs.get("output_attentions", False)
    )
    if plain:
        return sdpa_attention_forward(module, query, key, value, attention_mask, dropout=dropout,
                                      scaling=scaling, is_causal=is_causal, **kwargs)
    output = torch.nn.functional.scaled_dot_product_attention(
        query, key, value, attn_mask=attention_mask, dropout_p=dropout, scale=scaling, enable_gqa=True)
    return output.transpose(1, 2).contiguous(), None


def use_gqa_attention(model) -> bool:
    """Switch an sdpa model to :func:`gqa_sdpa_attention` (same masks as sdpa).
    Returns False, changing nothing, where the model or transformers cannot."""
    config = getattr(model, "config", None)
    if config is None or getattr(config, "_attn_implementation", None) != "sdpa":
        return False
    try:
        from transformers import AttentionInterface
        from transformers.masking_utils import AttentionMaskInterface, sdpa_mask
    except ImportError:
        return False
    AttentionInterface.register(GQA_ATTENTION, gqa_sdpa_attention)
    AttentionMaskInterface.register(GQA_ATTENTION, sdpa_mask)
    try:
        model.set_attn_implementation(GQA_ATTENTION)
    except (AttributeError, ValueError, TypeError):
        return False
    return getattr(config, "_attn_implementation", None) == GQA_ATTENTION
