"""Tiny, randomly initialised models built offline in well under a second.

Tests across the project (agent, training, evaluation) need a real causal LM that
runs the whole code path fast; a 2-layer, 32-wide Llama with a byte-level BPE
tokenizer trained on a few navigation sentences is enough, and needs no download.
"""

from __future__ import annotations

from pathlib import Path

import torch

SPECIAL_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<pad>"]

_CORPUS = """
Instruction: Walk past the kitchen and stop at the bottom of the stairs.
Observation: [A. stop, B. go forward to a hallway with a wooden floor, C. turn left to a kitchen]
History: Step 1. go forward to a living room with a sofa and a television.
Output: Prediction: kitchen. View match: C supports the prediction. Action: C.
Is this the correct next step? Answer True or False. Answer: True. Answer: False.
Turn right into the bedroom, go up the stairs, go down the stairs, go back to the door.
The masked entity is the bathroom sink. Walk towards the dining table and wait near the plant.
Exit the room through the open door, then turn left at the painting and enter the office.
Go straight down the corridor and stop next to the white chair by the window.
A B C D E F G H I J K L M N O P 0 1 2 3 4 5 6 7 8 9 . , : ; ! ? ( ) [ ] < > - _ / ' "
"""


def build_tiny_tokenizer(vocab_size: int = 384):
    """A byte-level BPE tokenizer (any text encodes; merges make multi-character
    tokens, so tokenization-boundary effects are exercised)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    core = Tokenizer(models.BPE())
    core.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    core.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    lines = [line for line in _CORPUS.strip().splitlines() for _ in range(3)]
    core.train_from_iterator(lines, trainer=trainer)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=core,
        bos_token="<|im_start|>",
        eos_token="<|im_end|>",
        pad_token="<pad>",
        unk_token="<|endoftext|>",
    )
    tokenizer.padding_side = "left"
    return tokenizer


def build_tiny_llama(
    out_dir: str | Path,
    seed: int = 0,
    hidden_size: int = 32,
    num_layers: int = 2,
    bias: bool = False,
    tokenizer=None,
) -> Path:
    """Save a random LlamaForCausalLM (+ tokenizer) as safetensors under ``out_dir``.

    ``bias=True`` builds the normbias layout (attention and MLP biases) directly.
    The same seed gives the same weights."""
    from transformers import LlamaConfig, LlamaForCausalLM

    tokenizer = tokenizer if tokenizer is not None else build_tiny_tokenizer()
    config = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=hidden_size,
        intermediate_size=hidden_size * 2,
        num_hidden_layers=num_layers,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=2048,
        attention_bias=bias,
        mlp_bias=bias,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
        tie_word_embeddings=True,
    )
    generator_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = LlamaForCausalLM(config)
        with torch.no_grad():
            # Larger-than-default weights give peaked, seed-sensitive distributions,
            # so sampling tests can tell seeds apart.
            for param in model.parameters():
                if param.dim() >= 2:
                    param.normal_(0.0, 0.25)
            if bias:
                for name, param in model.named_parameters():
                    if name.endswith("bias"):
                        param.zero_()
    finally:
        torch.random.set_rng_state(generator_state)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(out_dir), safe_serialization=True)
    tokenizer.save_pretrained(str(out_dir))
    return out_dir


def randomize_normbias(model, seed: int = 0, scale: float = 0.1) -> None:
    """Give a model's normbias parameters (adding zero biases first if needed) seeded
    random offsets, so an adapter saved from it changes the outputs: tests use it to
    check that adapters survive saving, loading and merging."""
    from dvvln.llm import normbias

    normbias.apply(model)
    names = set(normbias.parameter_names(model))
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if name in names:
                param.add_(torch.randn(param.shape, generator=generator) * scale)
