"""Named training recipes: the paper's two-stage schedule with every setting fixed,
run to a wall-clock budget (``dvvln train --recipe NAME``).

``r2r-full`` is the one-call GPU recipe (docs/training.md, "The GPU recipe"): from the
embedded base model, normBias, multi-task pretraining on Pred / View match / Action,
then CoT finetuning with the TFV and MEV records, both with shared-prefix packing, on
every record of the labels file (R2R train-rest, off-path states included; the held-out
scans stay out so that the adapter can be judged on them). Each stage gets its share of
the budget; its step count is planned from the measured time of a step
(train.budget), at most ``max_epochs`` passes. ``OUT/recipe.json`` records the plan,
the measured speed and the commands that reproduce each stage step for step.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from dvvln.agent.prompts import PRETRAIN_TASKS
from dvvln.train.budget import StepBudget
from dvvln.train.checkpoint import write_text_atomic
from dvvln.train.config import TrainConfig, autocast_for, command_line
from dvvln.train.data import read_records
from dvvln.train.trainer import TrainResult, train


@dataclass(frozen=True)
class Stage:
    name: str
    tasks: tuple[str, ...]
    lr: float
    #: the share of the recipe's budget this stage ends by (cumulative over stages)
    share: float


@dataclass(frozen=True)
class Recipe:
    name: str
    summary: str
    #: the command that builds the labels the recipe trains on
    labels: str
    stages: tuple[Stage, ...]
    method: str = "normbias"
    budget_seconds: float = 480.0
    max_epochs: float = 2.0
    warmup: float = 0.05
    #: padded tokens per micro-batch, by device type
    batch_tokens: tuple[tuple[str, int], ...] = (("cuda", 32768), ("cpu", 4096))
    max_length: int = 1024
    seed: int = 0

    def tokens_for(self, device: str) -> int:
        kind = device.split(":", 1)[0]
        return dict(self.batch_tokens).get(kind, dict(self.batch_tokens)["cpu"])


R2R_FULL_LABELS = ("dvvln labels --split train-rest --tasks pred,vm,act,cot --verifier --mev-mask landmark "
                   "--option-order straight-first --off-path 2 --matcher minilm --seed 0 "
                   "--out runs/labels/r2r_full.jsonl")

RECIPES: dict[str, Recipe] = {
    "r2r-full": Recipe(
        name="r2r-full",
        summary="R2R train-rest, off-path states included: pretrain (pred, vm, act), then finetune (cot, tfv, mev)",
        labels=R2R_FULL_LABELS,
        stages=(Stage("pretrain", PRETRAIN_TASKS, 2e-3, 0.35), Stage("finetune", ("cot", "tfv", "mev"), 1e-3, 1.0)),
    ),
}


def recipe_named(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}: expected one of {', '.join(sorted(RECIPES))}")
    return RECIPES[name]


def stage_config(recipe: Recipe, stage: Stage, train_file: Path, out: Path, device: str, model: str,
                 init: Optional[str], limit: Optional[int], threads: Optional[int]) -> TrainConfig:
    """One stage's TrainConfig; its step count is left to the budget."""
    return TrainConfig(
        train=str(train_file), out=str(out / stage.name), model=model, method=recipe.method, stage=stage.name,
        tasks=stage.tasks, init=init, lr=stage.lr, warmup=recipe.warmup, batch_tokens=recipe.tokens_for(device),
        max_length=recipe.max_length, autocast=autocast_for(device), seed=recipe.seed, packing=True, device=device,
        # tree attention: on CPU; a GPU runs the dense mask in one fused call per layer
        packing_attention="tree" if device == "cpu" else "dense",
        threads=threads, limit=limit, save_every=10**9, eval_every=10**9, command=command_line(),
    )


def reproduce_command(config: TrainConfig, steps: int) -> str:
    """The plain ``dvvln train`` command that repeats a planned stage step for step."""
    parts = ["dvvln train", f"--train {config.train}", f"--out {config.out}", f"--model {config.model}",
             f"--method {config.method}", f"--tasks {','.join(config.tasks)}", f"--steps {steps}",
             f"--lr {config.lr:g}", f"--warmup {config.warmup:g}", f"--batch-tokens {config.batch_tokens}",
             f"--max-length {config.max_length}", f"--autocast {config.autocast}", f"--seed {config.seed}", "--packing",
             f"--packing-row-tokens {config.packing_row_tokens}", f"--packing-attention {config.packing_attention}",
             f"--device {config.device}",
             f"--save-every {steps}", f"--eval-every {steps}"]
    if config.init:
        parts.append(f"--init {config.init}")
    if config.limit is not None:
        parts.append(f"--limit {config.limit}")
    return " ".join(parts)


def run_recipe(recipe: Recipe, train_file: Path, out: Path, device: str = "cuda", model: str = "embedded",
               budget_seconds: Optional[float] = None, limit: Optional[int] = None, threads: Optional[int] = None,
               progress: bool = False, log: Callable[[str], None] = print) -> list[TrainResult]:
    """Every stage of ``recipe`` in order, each continuing the last, all within the budget
    (counted from this call: model loads and tokenization included)."""
    started = time.perf_counter()
    budget = float(budget_seconds or recipe.budget_seconds)
    if budget <= 0:
        raise ValueError(f"budget must be positive, got {budget}")
    out = Path(out)
    if not Path(train_file).is_file():
        raise FileNotFoundError(f"training file {train_file} does not exist (build it with: {recipe.labels})")
    log(f"recipe {recipe.name}: {recipe.summary}; {budget:.0f} s on {device}")
    # read once for every stage (each takes its tasks): the labels are ~1 GB of JSON
    records = read_records(train_file, tasks={task for stage in recipe.stages for task in stage.tasks})
    results: list[TrainResult] = []
    stages: list[dict] = []
    init: Optional[str] = None
    for number, stage in enumerate(recipe.stages, start=1):
        log(f"stage {number}/{len(recipe.stages)}: {stage.name} ({', '.join(stage.tasks)})")
        config = stage_config(recipe, stage, Path(train_file), out, device, model, init, limit, threads)
        begun = time.perf_counter()
        result = train(config, progress=progress, log=log,
                       budget=StepBudget(started + budget * stage.share, max_epochs=recipe.max_epochs),
                       records=records)
        results.append(result)
        stages.append({
            "stage": stage.name, "tasks": list(stage.tasks), "steps": result.steps,
            "tokens_per_second": round(result.tokens_per_second, 1),
            "tokens": sum(row.get("tokens", 0) for row in result.history),
            "seconds": round(time.perf_counter() - begun, 1), "final_loss": round(result.final_loss, 6),
            "adapter": str(result.adapter), "reproduce": reproduce_command(config, result.steps),
        })
        init = str(result.adapter)
    summary = {"recipe": recipe.name, "device": device, "budget_seconds": budget,
               "seconds": round(time.perf_counter() - started, 1), "train": str(train_file), "stages": stages,
               "adapter": init, "command": command_line()}
    write_text_atomic(out / "recipe.json", json.dumps(summary, indent=2) + "\n")
    log(f"recipe {recipe.name}: done in {summary['seconds']:.0f} s of {budget:.0f}; adapter {init}")
    return results
