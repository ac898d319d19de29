"""Parameter-efficient training: normBias bias tuning (default) or LoRA.

normBias (DESIGN.md 5, the LLaMA2-Accessory recipe the paper uses): every attention
q/k/v/o and MLP gate/up/down projection gets a zero-initialised bias, and only those
biases and the norm weights train. The model's output is unchanged at step 0.

This module is the recipe: ``prepare_model`` and the loop ``train`` over a typed
``TrainConfig`` (train.config). The loop: AdamW, linear warm-up then cosine decay
(train.optim), gradient accumulation with the loss normalised by the number of target
tokens in the whole accumulation window, loss on target tokens only (train.loss; or on
shared-prefix rows, train.packing), bf16 autocast with fp32 master weights where the
machine computes bf16 natively (``autocast="auto"``, the default), fp32 elsewhere.
Checkpoints (train.checkpoint) hold adapter + optimizer + scheduler + RNG + step and
are written atomically; ``resume`` continues at the saved step with the same data order,
giving the same final weights as an uninterrupted run. The adapters and what they
record: train.adapter.
"""

from __future__ import annotations

import json
import random
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import torch

from dvvln.llm import full, lora, normbias
from dvvln.llm.adapters import read_adapter_config
from dvvln.llm.loading import load_causal_lm
from dvvln.train.adapter import adapter_meta, save_adapter
from dvvln.train.allocator import keep_freed_pages
from dvvln.train.budget import StepBudget, time_micro_batches
from dvvln.train.checkpoint import (
    CONFIG_FILE,
    FINAL_ADAPTER,
    checkpoint_dirs,
    data_hash_for,
    resume_state,
    run_config,
    save_checkpoint,
    stop_for_memory,
    write_log,
    write_text_atomic,
)
from dvvln.train.config import TrainConfig
from dvvln.train.data import Example, collate, plan_batches, read_records, tasks_for, tokenize_records
from dvvln.train.loss import autocast_context, evaluate_loss, model_parts, target_loss_sum
from dvvln.train.optim import make_lr_scheduler, make_optimizer, total_steps_for
from dvvln.train.packing import collate_rows, mask_kind_for, pack_examples, packed_loss_sum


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
    elif config.method == "full":
        model, tokenizer = load_causal_lm(model_path, adapter=config.init, dtype="fp32", device=config.device)
        count = full.trainable(full.apply(model))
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


# -- the loop ----------------------------------------------------------------------


class _MicroBatches:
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


def planned_steps(out: Path) -> Optional[int]:
    """The step count recorded in ``out/train_config.json`` by a run that planned it
    (``--budget-seconds``), when such a run has checkpoints to resume; else None."""
    if not checkpoint_dirs(out):
        return None
    steps = run_config(out).get("steps")
    return int(steps) if steps else None


def train(
    config: TrainConfig,
    progress: bool = True,
    log: Callable[[str], None] = print,
    stop_after: Optional[int] = None,
    budget: Optional[StepBudget] = None,
    records: Optional[Sequence[dict]] = None,
) -> TrainResult:
    """Run (or resume) one training stage. ``stop_after`` abandons the run after that
    step without checkpointing it, as a crash would (used by tests). With ``budget``
    (train.budget) the step count is planned from the measured time of a step so that
    the run ends by the budget's deadline; the count is written into train_config.json
    and the adapter, and ``--steps N`` reproduces it.
    ``records``: every record of ``config.train``, already read (the recipe reads
    the file once for all its stages); they are filtered and cut exactly as
    ``read_records(config.train, tasks, limit)`` would."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if config.threads:
        # On a shared CPU fewer threads than cores avoids OpenMP spin-waiting on
        # descheduled threads, which can slow a step down by an order of magnitude.
        torch.set_num_threads(config.threads)
    log(f"allocator: {keep_freed_pages()}")
    _set_seed(config.seed)
    tasks = tasks_for(config.stage, config.tasks)
    if records is None:
        records = read_records(config.train, tasks=tasks, limit=config.limit)
    else:
        records = [r for r in records if r["task"] in tasks][:config.limit]
    if not records:
        raise ValueError(f"{config.train}: no records for tasks {list(tasks)}")
    # what evaluation must know to build prompts the way training did
    meta = adapter_meta(records, config.train)
    model, tokenizer, trainable = prepare_model(config)
    log(f"trainable parameters: {trainable:,} ({config.method})")
    pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    examples, truncated = tokenize_records(records, tokenizer, config.max_length, source=config.train,
                                           decision_weight=config.decision_weight)
    if truncated:
        log(f"warning: {truncated} prompts were cut from the left to fit max_length={config.max_length}")
    val_examples: list[Example] = []
    if config.val:
        val_records = read_records(config.val, tasks=tasks, limit=config.val_limit)
        val_examples, _ = tokenize_records(val_records, tokenizer, config.max_length, source=config.val)
    # what a micro-batch is made of: examples, or shared-prefix rows of several
    units: Sequence = (pack_examples(records, examples, row_tokens=config.packing_row_tokens) if config.packing
                       else examples)
    if config.packing:
        log(f"packing: {len(examples):,} records in {len(units):,} rows, "
            f"{sum(len(u) for u in units):,} tokens instead of {sum(len(e) for e in examples):,}")
    mask_kind = mask_kind_for(model)
    decoder, head = model_parts(model)  # for packed rows

    def micro_loss(batch: Sequence[int]) -> tuple[torch.Tensor, int]:
        chosen = [units[i] for i in batch]
        if config.packing:
            rows = collate_rows(chosen, pad_id, config.packing_attention, mask_kind)
            loss_sum, _ = packed_loss_sum(model, rows, decoder, head, autocast_context(config.autocast, config.device),
                                          config.device)
        else:
            loss_sum, _ = target_loss_sum(model, collate(chosen, pad_id), config.autocast, config.device)
        return loss_sum, sum(len(u) for u in chosen)

    lengths = [len(u) for u in units]
    schedule = _MicroBatches(lengths, config)
    micro_per_epoch = schedule.per_epoch
    planned = planned_steps(out) if budget is not None and config.resume else None
    if planned is not None:
        # a resumed budgeted run keeps the step count its first segment planned
        config = replace(config, steps=planned)
        log(f"budget: resuming the planned {planned:,} steps")
    elif budget is not None:
        # time a few real micro-batches (gradients dropped, no optimizer step: the
        # weights are untouched), then fix the step count the time left allows
        seconds_per_micro, tokens_per_micro = time_micro_batches(micro_loss, schedule, model, budget.probe, config.device)
        config = replace(config, steps=budget.plan(seconds_per_micro * config.grad_accum, micro_per_epoch,
                                                   config.grad_accum, tokens_per_micro / seconds_per_micro, log))
    total_steps = total_steps_for(config, micro_per_epoch)
    optimizer = make_optimizer(model, config)
    scheduler = make_lr_scheduler(optimizer, config, total_steps)
    data_hash = data_hash_for(config, tasks)
    start_step, history, earlier_commands = resume_state(model, optimizer, scheduler, config, data_hash, log)
    # A run stopped for memory and resumed is several processes; the adapter names the
    # command that started it (the one to reproduce it with) and every segment's.
    meta["commands"] = [*earlier_commands, config.command]
    meta["command"] = meta["commands"][0]
    write_text_atomic(out / CONFIG_FILE, json.dumps(asdict(config), indent=2) + "\n")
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
                loss_sum, tokens = micro_loss(batch)
                (loss_sum / target_tokens).backward()
                step_loss += float(loss_sum.detach())
                step_tokens += tokens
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
                save_checkpoint(model, optimizer, scheduler, config, done, history, data_hash, meta)
                write_log(out, history)
                if stop_for_memory(config, done, total_steps, log):
                    stopped_for_memory = True
                    break
            if stop_after is not None and done >= stop_after:
                break
    finally:
        if bar is not None:
            bar.close()
    write_log(out, history)
    final_step = history[-1]["step"] if history else start_step
    adapter = out / FINAL_ADAPTER
    if final_step >= total_steps:
        save_adapter(model, adapter, config, extra={"step": final_step, "val_loss": val_loss, **meta})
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
