"""Parameter-efficient training: normBias bias tuning (default) or LoRA.

normBias (DESIGN.md 5, the LLaMA2-Accessory recipe the paper uses): every attention
q/k/v/o and MLP gate/up/down projection gets a zero-initialised bias, and only those
biases and the norm weights train. The model's output is unchanged at step 0.

The loop: AdamW, linear warm-up then cosine decay, gradient accumulation with the
loss normalised by the number of target tokens in the whole accumulation window, loss
on target tokens only (the LM head runs on target positions only, which saves most of
its cost), bf16 autocast on CPU by default with fp32 master weights. Checkpoints hold
adapter + optimizer + scheduler + RNG + step and are written atomically; ``resume``
continues at the saved step with the same data order, giving the same final weights as
an uninterrupted run.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import json
import math
import os
import random
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import torch
import torch.nn.functional as F

from dvvln.agent.prompts import IN_CONTEXT_EXAMPLE, tfv_prompt_style
from dvvln.llm import lora, normbias
from dvvln.llm.adapters import read_adapter_config
from dvvln.llm.hub import atomic_directory, is_embedded_name
from dvvln.llm.loading import load_causal_lm
from dvvln.train.data import (
    IGNORE_INDEX,
    Example,
    collate,
    plan_batches,
    read_records,
    records_option_order,
    tasks_for,
    tokenize_records,
)
from dvvln.train.packing import collate_packed, mask_kind_for, pack_examples, packed_loss_sum

STATE_FILE = "trainer_state.pt"
CHECKPOINTS = "checkpoints"
FINAL_ADAPTER = "adapter"
LOG_FILE = "train_log.jsonl"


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
    autocast: str = "bf16"
    seed: int = 0
    save_every: int = 200
    keep_checkpoints: int = 2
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
    #: shared-prefix packing (train.packing): the records of a step that share the
    #: navigation prompt train as one row; same loss, the prompt computed once
    packing: bool = False
    command: str = ""

    def __post_init__(self) -> None:
        if self.method not in ("normbias", "lora"):
            raise ValueError(f"unknown method {self.method!r}: expected normbias or lora")
        if self.autocast not in ("bf16", "none"):
            raise ValueError(f"unknown autocast {self.autocast!r}: expected bf16 or none")
        if self.steps is None and self.epochs is None:
            self.epochs = 1.0
        if self.steps is not None and self.steps <= 0:
            raise ValueError("steps must be positive")
        if self.epochs is not None and self.epochs <= 0:
            raise ValueError("epochs must be positive")
        if self.grad_accum < 1:
            raise ValueError("grad_accum must be >= 1")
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
        return {k: (list(data[k]) if isinstance(data[k], tuple) else data[k]) for k in keys}


@dataclass
class TrainResult:
    out: Path
    adapter: Path
    steps: int
    trainable_parameters: int
    train_examples: int
    final_loss: float
    val_loss: Optional[float]
    tokens_per_second: float
    history: list[dict] = field(default_factory=list)
    #: the run stopped at a checkpoint because it held more than max_resident_gb
    stopped_for_memory: bool = False
    model: Any = field(default=None, repr=False)
    tokenizer: Any = field(default=None, repr=False)


# -- model ---------------------------------------------------------------------


def resident_gb() -> float:
    """The process's resident memory now (Linux), else its peak so far, in GB.

    Why a limit at all: long CPU runs fragment the heap and grow (docs/training.md,
    section 3) until the kernel kills them between checkpoints."""
    try:
        with open("/proc/self/statm", encoding="ascii") as handle:
            pages = int(handle.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e9
    except (OSError, ValueError, IndexError, AttributeError):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 1e9 if sys.platform == "darwin" else peak * 1024 / 1e9


def _set_seed(seed: int) -> None:
    random.seed(seed)
    torch.manual_seed(seed)


def prepare_model(config: TrainConfig):
    """Load base (+ init adapter), set up the trainable parameters; returns
    (model, tokenizer, trainable_count)."""
    init_config = read_adapter_config(config.init) if config.init else None
    if init_config is not None and init_config["method"] != config.method:
        raise ValueError(
            f"--init adapter {config.init} is {init_config['method']}, but --method is {config.method}"
        )
    model_path = config.model
    if config.method == "normbias":
        model, tokenizer = load_causal_lm(model_path, adapter=config.init, dtype="fp32", device=config.device)
        normbias.apply(model)
        count = normbias.trainable(model)
    else:
        model, tokenizer = load_causal_lm(model_path, adapter=None, dtype="fp32", device=config.device)
        if init_config is not None:
            r, alpha = int(init_config.get("r", config.lora_r)), int(init_config.get("lora_alpha", config.lora_alpha))
        else:
            r, alpha = config.lora_r, config.lora_alpha
        model = lora.apply(model, r=r, alpha=alpha, dropout=config.lora_dropout)
        if init_config is not None:
            lora.load_weights(model, config.init)
        count = lora.trainable(model)
    model.train()
    return model, tokenizer, count


def _parts(model):
    """(decoder, lm_head) of a causal LM, looking through a PEFT wrapper."""
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    decoder = getattr(base, "model", None)
    head = base.get_output_embeddings()
    if decoder is None or head is None:
        return None, None
    return decoder, head


def autocast_context(kind: str, device: str = "cpu"):
    if kind == "bf16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def target_loss_sum(model, batch: dict[str, torch.Tensor], autocast: str = "none", device: str = "cpu") -> tuple[torch.Tensor, int]:
    """Summed cross-entropy over target tokens and their count.

    The LM head is applied only where a target token is predicted: with ~10% of
    positions supervised, this skips most of the vocabulary projection.
    """
    input_ids = batch["input_ids"].to(device)
    attention_mask = batch["attention_mask"].to(device)
    labels = batch["labels"].to(device)[:, 1:]
    selected = labels != IGNORE_INDEX
    count = int(selected.sum())
    decoder, head = _parts(model)
    with autocast_context(autocast, device):
        if decoder is not None:
            hidden = decoder(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
            logits = head(hidden[:, :-1][selected])
        else:
            logits = model(input_ids=input_ids, attention_mask=attention_mask).logits[:, :-1][selected]
    loss = F.cross_entropy(logits.float(), labels[selected], reduction="sum")
    return loss, count


# -- schedule ------------------------------------------------------------------


def warmup_steps(config: TrainConfig, total_steps: int) -> int:
    """``warmup`` < 1 is a fraction of the run, otherwise a step count."""
    if config.warmup < 1:
        return max(0, int(round(config.warmup * total_steps)))
    return int(config.warmup)


def lr_lambda(total_steps: int, warmup: int, min_ratio: float) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        span = max(1, total_steps - warmup)
        progress = min(1.0, (step - warmup) / span)
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def make_optimizer(model, config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW. Following the usual bias-tuning practice, 1-D tensors (biases, norm
    weights) get no weight decay unless ``decay_1d``; LoRA matrices always do."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        (decay if param.dim() >= 2 or config.decay_1d else no_decay).append(param)
    groups = []
    if decay:
        groups.append({"params": decay, "weight_decay": config.weight_decay})
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    if not groups:
        raise ValueError("no trainable parameters")
    return torch.optim.AdamW(groups, lr=config.lr, betas=(0.9, 0.999), eps=1e-8)


# -- checkpoints -----------------------------------------------------------------


def _base_model_ref(config: TrainConfig) -> str:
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
    base = _base_model_ref(config)
    if config.method == "normbias":
        return normbias.save(model, out_dir, base, extra=meta)
    meta["trainable_parameters"] = lora.trainable(model)
    path = lora.save(model, out_dir, base, extra=meta)
    # Our metadata also lives in its own file, so PEFT tools that rewrite
    # adapter_config.json do not lose it.
    (path / "dvvln_adapter.json").write_text(json.dumps({"base_model": base, "method": "lora", **meta}, indent=2) + "\n")
    return path


def _load_adapter_weights(model, adapter_dir: Path, method: str) -> None:
    if method == "normbias":
        normbias.load_weights(model, adapter_dir)
    else:
        lora.load_weights(model, adapter_dir)


def checkpoint_dirs(out: Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    folder = Path(out) / CHECKPOINTS
    if not folder.is_dir():
        return []
    found = [p for p in folder.iterdir() if p.is_dir() and p.name.startswith("step-") and (p / STATE_FILE).is_file()]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def save_checkpoint(model, optimizer, scheduler, config: TrainConfig, step: int, history: list[dict], data_hash: str,
                    adapter_meta: Optional[dict] = None) -> Path:
    target = Path(config.out) / CHECKPOINTS / f"step-{step:08d}"
    with atomic_directory(target) as scratch:
        save_adapter(model, scratch / "adapter", config, extra={"step": step, **(adapter_meta or {})})
        state = {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "python_rng": repr(random.getstate()),
            "config": config.resume_key(),
            "data_hash": data_hash,
            "history": history,
            "commands": list((adapter_meta or {}).get("commands", [config.command])),
        }
        torch.save(state, scratch / STATE_FILE)
    for old in checkpoint_dirs(Path(config.out))[: -max(1, config.keep_checkpoints)]:
        shutil.rmtree(old, ignore_errors=True)
    return target


def load_checkpoint(model, optimizer, scheduler, config: TrainConfig,
                    data_hash: str) -> tuple[int, list[dict], list[str]]:
    """Restore the latest checkpoint: its step, its loss history, and the commands of the
    segments that wrote it (empty for checkpoints written before they were recorded)."""
    dirs = checkpoint_dirs(Path(config.out))
    if not dirs:
        return 0, [], []
    latest = dirs[-1]
    state = torch.load(latest / STATE_FILE, map_location="cpu", weights_only=True)
    saved, now = state["config"], config.resume_key()
    changed = sorted(k for k in now if saved.get(k) != now[k])
    if changed:
        raise ValueError(
            f"cannot resume from {latest}: settings changed since it was written: "
            + ", ".join(f"{k} {saved.get(k)!r} -> {now[k]!r}" for k in changed)
        )
    if state["data_hash"] != data_hash:
        raise ValueError(f"cannot resume from {latest}: the training data changed (content hash differs)")
    _load_adapter_weights(model, latest / "adapter", config.method)
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["torch_rng"])
    random.setstate(ast.literal_eval(state["python_rng"]))
    return int(state["step"]), list(state["history"]), list(state.get("commands", []))


def _file_hash(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_log(out: Path, history: list[dict]) -> None:
    _write_text_atomic(Path(out) / LOG_FILE, "".join(json.dumps(row) + "\n" for row in history))


# -- evaluation --------------------------------------------------------------------


@torch.no_grad()
def evaluate_loss(model, examples: Sequence[Example], pad_id: int, config: TrainConfig) -> float:
    """Mean target-token loss over examples (length-sorted batches, no padding waste)."""
    if not examples:
        return float("nan")
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    lengths = [len(e) for e in examples]
    batches = plan_batches(lengths, seed=0, epoch=0, batching="bucket",
                           batch_tokens=max(config.batch_tokens, max(lengths)),
                           max_batch_size=config.max_batch_size)
    for batch in batches:
        loss, n = target_loss_sum(model, collate([examples[i] for i in batch], pad_id), config.autocast, config.device)
        total += float(loss)
        count += n
    if was_training:
        model.train()
    return total / max(1, count)


# -- the loop ----------------------------------------------------------------------


class _Schedule:
    """The stream of micro-batches across epochs, addressable by global index.

    Bucketed epochs can differ in batch count, so counts are remembered per epoch and
    only the current epoch's plan is kept in memory."""

    def __init__(self, lengths: list[int], config: TrainConfig):
        self.lengths = lengths
        self.config = config
        self._counts: list[int] = []
        self._plan: tuple[int, list[list[int]]] = (-1, [])

    def epoch(self, epoch: int) -> list[list[int]]:
        if self._plan[0] != epoch:
            c = self.config
            batches = plan_batches(self.lengths, c.seed, epoch, c.batching, c.batch_tokens, c.batch_size, c.max_batch_size)
            self._plan = (epoch, batches)
        return self._plan[1]

    def count(self, epoch: int) -> int:
        while len(self._counts) <= epoch:
            self._counts.append(len(self.epoch(len(self._counts))))
        return self._counts[epoch]

    @property
    def per_epoch(self) -> int:
        return self.count(0)

    def micro_batch(self, index: int) -> list[int]:
        epoch = 0
        while index >= self.count(epoch):
            index -= self.count(epoch)
            epoch += 1
        return self.epoch(epoch)[index]


def total_steps_for(config: TrainConfig, micro_per_epoch: int) -> int:
    if config.steps is not None:
        return int(config.steps)
    return max(1, math.ceil(config.epochs * micro_per_epoch / config.grad_accum))


def train(
    config: TrainConfig,
    progress: bool = True,
    log: Callable[[str], None] = print,
    stop_after: Optional[int] = None,
) -> TrainResult:
    """Run (or resume) one training stage. ``stop_after`` abandons the run after that
    step without checkpointing it, as a crash would (used by tests)."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if config.threads:
        # On a shared CPU fewer threads than cores avoids OpenMP spin-waiting on
        # descheduled threads, which can slow a step down by an order of magnitude.
        torch.set_num_threads(config.threads)
    _set_seed(config.seed)
    tasks = tasks_for(config.stage, config.tasks)
    records = read_records(config.train, tasks=tasks, limit=config.limit)
    if not records:
        raise ValueError(f"{config.train}: no records for tasks {list(tasks)}")
    # Evaluation must build navigation prompts the way training did: the adapter
    # records whether its cot prompts carried the in-context example.
    adapter_meta = {"in_context_example": any(
        IN_CONTEXT_EXAMPLE in r.get("prompt", "") for r in records if r.get("task") in ("cot", "pred", "vm", "act"))}
    # ... and which TFV prompt its verifier learned (the format changed once)
    tfv_prompts = [r.get("prompt", "") for r in records if r.get("task") == "tfv"]
    if tfv_prompts:
        adapter_meta["tfv_prompt"] = tfv_prompt_style(tfv_prompts[0])
    # ... and how its options were lettered
    adapter_meta["option_order"] = records_option_order(records, config.train)
    model, tokenizer, trainable = prepare_model(config)
    log(f"trainable parameters: {trainable:,} ({config.method})")
    pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    examples, truncated = tokenize_records(records, tokenizer, config.max_length, source=config.train)
    if truncated:
        log(f"warning: {truncated} prompts were cut from the left to fit max_length={config.max_length}")
    val_examples: list[Example] = []
    if config.val:
        val_records = read_records(config.val, tasks=tasks, limit=config.val_limit)
        val_examples, _ = tokenize_records(val_records, tokenizer, config.max_length, source=config.val)
    # what a micro-batch is made of: examples, or shared-prefix rows of several
    units: Sequence = pack_examples(records, examples) if config.packing else examples
    if config.packing:
        log(f"packing: {len(examples):,} records in {len(units):,} rows, "
            f"{sum(len(u) for u in units):,} tokens instead of {sum(len(e) for e in examples):,}")
    mask_kind = mask_kind_for(model)
    decoder, head = _parts(model)  # for packed rows
    lengths = [len(u) for u in units]
    schedule = _Schedule(lengths, config)
    micro_per_epoch = schedule.per_epoch
    total_steps = total_steps_for(config, micro_per_epoch)
    optimizer = make_optimizer(model, config)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda(total_steps, warmup_steps(config, total_steps), config.min_lr_ratio)
    )
    data_hash = hashlib.sha256(
        (_file_hash(Path(config.train)) + ":" + ",".join(tasks)).encode()
    ).hexdigest()
    start_step, history, earlier_commands = 0, [], []
    if checkpoint_dirs(out):
        if not config.resume:
            raise FileExistsError(
                f"{out} already holds checkpoints of a run: pass --resume to continue it, or choose a new --out"
            )
        start_step, history, earlier_commands = load_checkpoint(model, optimizer, scheduler, config, data_hash)
        log(f"resumed from step {start_step}")
    # A run stopped for memory and resumed is several processes; the adapter names the
    # command that started it (the one to reproduce it with) and every segment's.
    adapter_meta["commands"] = [*earlier_commands, config.command]
    adapter_meta["command"] = adapter_meta["commands"][0]
    _write_text_atomic(out / "train_config.json", json.dumps(asdict(config), indent=2) + "\n")
    log(
        f"{len(examples):,} examples ({', '.join(tasks)}), {micro_per_epoch:,} batches/epoch, "
        f"{total_steps:,} steps, grad_accum {config.grad_accum}"
    )
    tokens_done, seconds = 0, 0.0
    last_loss = float("nan")
    val_loss: Optional[float] = None
    bar = _progress(progress, total_steps, start_step)
    stopped_for_memory = False
    try:
        for step in range(start_step, total_steps):
            window = [schedule.micro_batch(step * config.grad_accum + k) for k in range(config.grad_accum)]
            target_tokens = sum(units[i].target_len for batch in window for i in batch)
            started = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            step_loss = 0.0
            step_tokens = 0
            for batch in window:
                chosen = [units[i] for i in batch]
                if config.packing:
                    loss_sum, _ = packed_loss_sum(model, collate_packed(chosen, pad_id, mask_kind), decoder, head,
                                                  autocast_context(config.autocast, config.device), config.device)
                else:
                    loss_sum, _ = target_loss_sum(model, collate(chosen, pad_id), config.autocast, config.device)
                (loss_sum / target_tokens).backward()
                step_loss += float(loss_sum.detach())
                step_tokens += sum(len(e) for e in chosen)
            if config.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(
                    [p for p in model.parameters() if p.requires_grad], config.max_grad_norm
                )
            optimizer.step()
            scheduler.step()
            elapsed = time.perf_counter() - started
            seconds += elapsed
            tokens_done += step_tokens
            last_loss = step_loss / target_tokens
            done = step + 1
            row: dict[str, Any] = {
                "step": done, "loss": round(last_loss, 6), "lr": scheduler.get_last_lr()[0],
                "tokens": step_tokens, "tok_s": round(step_tokens / max(elapsed, 1e-9), 1),
            }
            if val_examples and (done % config.eval_every == 0 or done == total_steps):
                val_loss = evaluate_loss(model, val_examples, pad_id, config)
                row["val_loss"] = round(val_loss, 6)
                log(f"step {done}: val_loss {val_loss:.4f}")
            history.append(row)
            if bar is not None:
                bar.update(done, last_loss, tokens_done / max(seconds, 1e-9))
            if done % config.save_every == 0 or done == total_steps:
                save_checkpoint(model, optimizer, scheduler, config, done, history, data_hash, adapter_meta)
                _write_log(out, history)
                if config.max_resident_gb is not None and done < total_steps:
                    held = resident_gb()
                    if held > config.max_resident_gb:
                        log(f"stopped at the step-{done} checkpoint: the process holds {held:.1f} GB, more than "
                            f"max_resident_gb={config.max_resident_gb:g}; rerun with --resume to continue")
                        stopped_for_memory = True
                        break
            if stop_after is not None and done >= stop_after:
                break
    finally:
        if bar is not None:
            bar.close()
    _write_log(out, history)
    final_step = history[-1]["step"] if history else start_step
    adapter = out / FINAL_ADAPTER
    if final_step >= total_steps:
        save_adapter(model, adapter, config, extra={"step": final_step, "val_loss": val_loss, **adapter_meta})
    return TrainResult(
        out=out, adapter=adapter, steps=final_step, trainable_parameters=trainable,
        train_examples=len(examples), final_loss=last_loss, val_loss=val_loss,
        tokens_per_second=tokens_done / max(seconds, 1e-9), history=history,
        stopped_for_memory=stopped_for_memory, model=model, tokenizer=tokenizer,
    )


class _Bar:
    def __init__(self, total: int, start: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.progress = Progress(
            TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[tok_s]} tok/s"),
            TimeRemainingColumn(), transient=False,
        )
        self.progress.start()
        self.task = self.progress.add_task("train", total=total, completed=start, loss="-", tok_s="-")

    def update(self, done: int, loss: float, tok_s: float) -> None:
        self.progress.update(self.task, completed=done, loss=f"{loss:.4f}", tok_s=f"{tok_s:,.0f}")

    def close(self) -> None:
        self.progress.stop()


def _progress(enabled: bool, total: int, start: int) -> Optional[_Bar]:
    return _Bar(total, start) if enabled else None


def command_line() -> str:
    return " ".join(["dvvln", *sys.argv[1:]]) if sys.argv else "dvvln"


def train_both(config: TrainConfig, progress: bool = True, log: Callable[[str], None] = print) -> list[TrainResult]:
    """The paper's schedule in one call: multi-task pretraining (pred, vm, act) into
    ``<out>/pretrain``, then CoT finetuning from that adapter into ``<out>/finetune``."""
    from dataclasses import replace

    out = Path(config.out)
    pre = replace(config, stage="pretrain", tasks=(), out=str(out / "pretrain"))
    log("stage 1/2: multi-task pretraining (pred, vm, act)")
    first = train(pre, progress=progress, log=log)
    if first.stopped_for_memory:
        return [first]
    fine = replace(config, stage="finetune", tasks=(), out=str(out / "finetune"), init=str(first.adapter))
    log("stage 2/2: CoT finetuning")
    second = train(fine, progress=progress, log=log)
    return [first, second]
