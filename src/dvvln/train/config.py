"""The typed training configuration: every setting a run depends on, its validation,
and the resume key (the settings a resumed run must share with the one it continues).

A run is ``train(TrainConfig(...))`` (train.trainer); the config is written beside the
checkpoints (``train_config.json``) and its resume key into every checkpoint and adapter.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from typing import Optional

PACKING_ROW_TOKENS = 512
"""Default longest packed row (train.packing): the clusters of one episode share a row up
to this many tokens."""

PACKED_ATTENTION = ("tree", "dense")
"""How packed rows attend (train.packing): "tree", the rows of a micro-batch as one
sequence without padding, each row in two attention calls, its root causal and the rest
through the tree mask (train.tree_attention); "dense", padded rows through a dense
(L, L) tree mask."""


def autocast_for(device: str) -> str:
    """bf16 autocast on a GPU and on CPUs with native bf16; plain fp32 elsewhere (bf16
    emulated on an AVX2 CPU is several times slower than fp32)."""
    if device.startswith("cuda"):
        return "bf16"
    from dvvln.llm.numerics import cpu_has_fast_bf16

    return "bf16" if cpu_has_fast_bf16() else "none"


@dataclass
class TrainConfig:
    """Everything a run depends on; saved beside checkpoints so resume can check it."""

    train: str
    out: str
    val: Optional[str] = None
    model: str = "embedded"
    method: str = "normbias"
    stage: str = "finetune"
    tasks: tuple[str, ...] = ()
    init: Optional[str] = None
    steps: Optional[int] = None
    epochs: Optional[float] = None
    lr: float = 1e-3
    weight_decay: float = 0.02
    decay_1d: bool = False
    warmup: float = 0.05
    min_lr_ratio: float = 0.0
    batching: str = "bucket"
    batch_tokens: int = 3072
    batch_size: int = 8
    max_batch_size: int = 64
    grad_accum: int = 1
    max_length: int = 1024
    max_grad_norm: float = 1.0
    #: bf16, none, or auto (resolved here: bf16 on a GPU and on CPUs with native bf16)
    autocast: str = "auto"
    seed: int = 0
    save_every: int = 200
    keep_checkpoints: int = 2
    #: also keep every checkpoint whose step is a multiple of this, for learning curves
    #: (0: none; not part of the resume key)
    keep_every: int = 0
    eval_every: int = 200
    val_limit: int = 256
    limit: Optional[int] = None
    lora_r: int = 8
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    device: str = "cpu"
    threads: Optional[int] = None
    resume: bool = False
    #: stop at the first checkpoint after the process holds more than this (GB); a
    #: later --resume continues bit for bit (not part of the resume key)
    max_resident_gb: Optional[float] = None
    #: shared-prefix packing (train.packing): records that begin alike train as one
    #: row, their prefix tree, each shared beginning computed once; the same loss
    packing: bool = False
    #: with packing: the longest row; the clusters of one episode share a row up to it
    #: (0: the step layout, one flat row per step's cluster)
    packing_row_tokens: int = PACKING_ROW_TOKENS
    #: with packing: how the rows attend, one of PACKED_ATTENTION; the same loss up to
    #: float rounding
    packing_attention: str = PACKED_ATTENTION[0]
    #: the loss of a CoT target's deciding letters ('View match: X', 'Action: X') counts
    #: this many times (train.data.decision_weights); 1: every target token alike
    decision_weight: float = 1.0
    command: str = ""

    def __post_init__(self) -> None:
        if self.method not in ("normbias", "lora", "full"):
            raise ValueError(f"unknown method {self.method!r}: expected normbias, lora or full")
        if self.autocast not in ("auto", "bf16", "none"):
            raise ValueError(f"unknown autocast {self.autocast!r}: expected auto, bf16 or none")
        if self.autocast == "auto":
            self.autocast = autocast_for(self.device)
        if self.steps is None and self.epochs is None:
            self.epochs = 1.0
        if self.steps is not None and self.steps <= 0:
            raise ValueError("steps must be positive")
        if self.epochs is not None and self.epochs <= 0:
            raise ValueError("epochs must be positive")
        if self.grad_accum < 1:
            raise ValueError("grad_accum must be >= 1")
        if self.keep_every < 0:
            raise ValueError(f"keep_every must be 0 (off) or positive, got {self.keep_every}")
        if self.packing_row_tokens < 0:
            raise ValueError(f"packing_row_tokens must be 0 (one row per step) or positive, got {self.packing_row_tokens}")
        if self.packing_attention not in PACKED_ATTENTION:
            raise ValueError(f"unknown packing_attention {self.packing_attention!r}: expected one of "
                             f"{', '.join(PACKED_ATTENTION)}")
        if self.decision_weight <= 0:
            raise ValueError(f"decision_weight must be positive, got {self.decision_weight}")
        if self.max_resident_gb is not None and self.max_resident_gb <= 0:
            raise ValueError(f"max_resident_gb must be positive, got {self.max_resident_gb}")
        self.tasks = tuple(self.tasks)

    def resume_key(self) -> dict:
        """Settings that must match for a resumed run to equal an uninterrupted one."""
        keys = (
            "model", "method", "stage", "tasks", "init", "steps", "epochs", "lr", "weight_decay",
            "decay_1d", "warmup", "min_lr_ratio", "batching", "batch_tokens", "batch_size",
            "max_batch_size", "grad_accum", "max_length", "max_grad_norm", "autocast", "seed",
            "limit", "lora_r", "lora_alpha", "lora_dropout", "packing",
        )
        data = asdict(self)
        key = {k: (list(data[k]) if isinstance(data[k], tuple) else data[k]) for k in keys}
        if self.packing and self.packing_row_tokens:  # 0, the step layout, is what a key without it meant
            key["packing_row_tokens"] = self.packing_row_tokens
        if self.packing and self.packing_attention != "dense":  # dense is what a key without it meant
            key["packing_attention"] = self.packing_attention
        if self.decision_weight != 1.0:  # 1 is what a key without it meant
            key["decision_weight"] = self.decision_weight
        return key


def command_line() -> str:
    """The command that started this process, as recorded in ``TrainConfig.command``."""
    return " ".join(["dvvln", *sys.argv[1:]]) if sys.argv else "dvvln"
