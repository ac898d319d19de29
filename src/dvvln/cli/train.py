"""`dvvln labels` (CoT training sets from expert trajectories) and `dvvln train`
(normBias bias tuning or LoRA)."""

from __future__ import annotations

from dvvln.env.captions import DEFAULT_CAPTION_WORDS
from dvvln.env.observations import DEFAULT_OPTION_ORDER

import json
from pathlib import Path
from typing import Optional

import typer

from dvvln.cli.common import EXIT_RESUME, DataOption, data_root_or_exit, exec_resumed
from dvvln.train.config import PACKED_ATTENTION, PACKING_ROW_TOKENS



def _split_list(value: Optional[str]) -> tuple[str, ...]:
    return tuple(t.strip() for t in value.split(",") if t.strip()) if value else ()


def labels(
    out: Path = typer.Option(..., "--out", help="Output JSONL file (written atomically)."),
    data: Optional[Path] = DataOption,
    dataset: str = typer.Option("r2r", "--dataset", help="r2r, rxr or reverie."),
    split: str = typer.Option("train", "--split", help="Split to label (train, val_seen, ...)."),
    annotations: Optional[Path] = typer.Option(None, "--annotations", help="Annotation file overriding the split file."),
    captions: str = typer.Option("navgpt-summarized", "--captions", help="Caption layout: navgpt-summarized (short prompts), navgpt, navcot."),
    caption_words: int = typer.Option(DEFAULT_CAPTION_WORDS, "--caption-words", help="Cut option captions to N words (0 = whole); use the same value at evaluation."),
    option_order: str = typer.Option(DEFAULT_OPTION_ORDER, "--option-order", help="How moves are lettered: left-to-right (as the agent faces), straight-first (B is the move closest to straight ahead) or shuffled (a permutation fixed by the state); the trained adapter records it and evaluation follows."),
    extractor: str = typer.Option("spacy", "--extractor", help="Instruction entity extractor: spacy (noun chunks) or llm (prompted model)."),
    llm_model: str = typer.Option("embedded", "--llm-model", help="Model for --extractor llm (directory, GGUF file or 'embedded')."),
    matcher: str = typer.Option("minilm", "--matcher", help="Entity-to-view matcher: minilm (sentence embeddings), lexical (word overlap) or clip (images)."),
    clip_model: Optional[Path] = typer.Option(None, "--clip-model", help="Local CLIP checkpoint directory for --matcher clip."),
    images: Optional[Path] = typer.Option(None, "--images", help="Per-view images <scan>/<vp>/<ix>.jpg for --matcher clip."),
    tasks: str = typer.Option("pred,vm,act,cot", "--tasks", help="Navigation tasks to write (comma list of pred, vm, act, cot)."),
    verifier: bool = typer.Option(False, "--verifier/--no-verifier", help="Also write TFV and MEV verifier training records (off in the paper's setup)."),
    tfv_negatives: int = typer.Option(1, "--tfv-negatives", help="Wrong candidates per step for TFV (False examples)."),
    mev_entities: int = typer.Option(1, "--mev-entities", help="Masked entities per step for MEV."),
    tfv_negative_pick: str = typer.Option("random", "--tfv-negative-pick", help="TFV False records for: random wrong options, or adjacent (the options lettered next to the expert's, which is what sampled candidates compete with)."),
    mev_mask: str = typer.Option("random", "--mev-mask", help="MEV records mask: random (any instruction entity, expert action) or landmark (the step's landmark, plus wrong actions naming what they lead to)."),
    prediction: str = typer.Option("landmark", "--prediction", help="What the Prediction names: landmark (the paper's form) or move (the move toward it as the options phrase it: 'turn left to the sofa')."),
    in_context_example: bool = typer.Option(False, "--example/--no-example", help="Put the in-context example into cot prompts (longer, slower training)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N episodes."),
    seed: int = typer.Option(0, "--seed", help="Seed of the verifier negative and mask draws (and of --off-path)."),
    off_path: int = typer.Option(0, "--off-path", help="Seeded deviations from the reference path per episode: a wrong "
                                 "move, then teacher-labelled states (stop within 3 m, else a shortest-path move)."),
    off_path_follow: int = typer.Option(2, "--off-path-follow", help="Teacher-labelled states after each wrong move."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No status lines or progress on stderr (errors and the "
                               "summary still print)."),
) -> None:
    """Build step-wise CoT labels (Prediction / View match / Action) along the reference
    paths and write training records {task, episode_id, step, prompt, target, ...}."""
    from dvvln.env import data_root as layout
    from dvvln.env.captions import caption_source
    from dvvln.env.datasets import load_episodes
    from dvvln.env.errors import DataFormatError
    from dvvln.env.graph import GraphStore
    from dvvln.env.observations import ObservationBuilder
    from dvvln.train.entities import LLMEntityExtractor, SpacyEntityExtractor
    from dvvln.train.labels import LabelBuilder, LabelConfig, write_jsonl
    from dvvln.train.matching import make_matcher

    from dvvln.cli.evaluate import running

    root = data_root_or_exit(data)
    try:
        with running(out, quiet, keeps=False) as job:
            config = LabelConfig(
                tasks=_split_list(tasks), verifier=verifier, tfv_negatives=tfv_negatives,
                mev_entities=mev_entities, mev_mask=mev_mask, tfv_negative_pick=tfv_negative_pick,
                in_context_example=in_context_example, seed=seed, off_path=off_path, off_path_follow=off_path_follow,
                prediction=prediction,
            )
            job.report.status(f"loading data: {dataset} {split}" + (f", first {limit} episodes" if limit else ""))
            episodes = load_episodes(root, dataset, split, annotations)
            if limit is not None:
                episodes = episodes[:limit]
            job.report.status(f"loading the {extractor} entity extractor and the {matcher} matcher")
            if extractor == "spacy":
                entity_extractor = SpacyEntityExtractor()
            elif extractor == "llm":
                from dvvln.llm.hf import HFBackend

                entity_extractor = LLMEntityExtractor(HFBackend(llm_model), fallback=SpacyEntityExtractor())
            else:
                raise ValueError(f"unknown extractor {extractor!r}: expected spacy or llm")
            builder = LabelBuilder(
                GraphStore(layout.connectivity_dir(root)),
                ObservationBuilder(caption_source(root, captions), max_caption_words=caption_words or None,
                                   order=option_order),
                entity_extractor, make_matcher(matcher, clip_model, images), config,
            )
            with job.report.task("labels", len(episodes)) as task:
                count = write_jsonl(builder.records(episodes, on_episodes=task.advance), out)
    except (DataFormatError, FileNotFoundError, ValueError, RuntimeError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error
    typer.echo(f"wrote {count:,} records to {out}")
    typer.echo(json.dumps(builder.stats.as_dict()))


def train(
    train_file: Path = typer.Option(..., "--train", help="Training JSONL written by `dvvln labels`."),
    out: Path = typer.Option(..., "--out", help="Run directory: checkpoints/, train_log.jsonl, adapter/ (the final adapter)."),
    val: Optional[Path] = typer.Option(None, "--val", help="Validation JSONL for the periodic validation loss."),
    method: str = typer.Option("normbias", "--method", help="normbias (bias + norm tuning, the paper's), lora (PEFT) or full (every parameter; a file of about 540 MB for "
                                "SmolLM2-135M, for comparisons)."),
    model: str = typer.Option("embedded", "--model", help="Base model: 'embedded' (SmolLM2-135M) or a directory / GGUF file."),
    stage: str = typer.Option("finetune", "--stage", help="pretrain (pred,vm,act), finetune (cot), verifier (tfv,mev), all, or both (pretrain then finetune)."),
    tasks: Optional[str] = typer.Option(None, "--tasks", help="Explicit comma list of record tasks, overriding --stage."),
    init: Optional[Path] = typer.Option(None, "--init", help="Adapter to start from (e.g. the pretrain stage's adapter)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Optimizer steps (overrides --epochs)."),
    epochs: Optional[float] = typer.Option(None, "--epochs", help="Passes over the data (default 1 when --steps is not given)."),
    lr: float = typer.Option(1e-3, "--lr", help="Peak learning rate (AdamW)."),
    weight_decay: float = typer.Option(0.02, "--weight-decay", help="AdamW weight decay (matrices; 1-D tensors only with --decay-1d)."),
    decay_1d: bool = typer.Option(False, "--decay-1d/--no-decay-1d", help="Also decay biases and norm weights."),
    warmup: float = typer.Option(0.05, "--warmup", help="Linear warm-up: a fraction of the run (<1) or a step count."),
    batching: str = typer.Option("bucket", "--batching", help="bucket (length-bucketed, token budget) or random (fixed --batch-size)."),
    batch_tokens: int = typer.Option(3072, "--batch-tokens", help="Padded tokens per micro-batch for bucketed batching (3072 keeps SmolLM2-135M bias tuning near 6 GiB)."),
    batch_size: int = typer.Option(8, "--batch-size", help="Examples per micro-batch for random batching."),
    grad_accum: int = typer.Option(1, "--grad-accum", help="Micro-batches per optimizer step."),
    max_length: int = typer.Option(1024, "--max-length", help="Longest example in tokens (prompts are cut from the left)."),
    autocast: str = typer.Option("auto", "--autocast", help="bf16 (fp32 weights, bf16 compute; 2x on CPUs with AMX/AVX512-BF16), none (fp32), or auto: bf16 on a GPU or a CPU with native bf16, none elsewhere."),
    seed: int = typer.Option(0, "--seed", help="Seed of data order and initialisation."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the last checkpoint in --out (same step, same data order)."),
    save_every: int = typer.Option(200, "--save-every", help="Checkpoint every N steps."),
    keep_every: int = typer.Option(0, "--keep-every", help="Keep every checkpoint at a multiple of N steps (the "
                                   "newest two are kept anyway): adapters for a learning curve. 0: none."),
    max_resident_gb: Optional[float] = typer.Option(
        None, "--max-resident-gb",
        help="Stop at the first checkpoint after the process holds more than this many GB, exiting with code 75; "
             "rerun with --resume to continue (a loop: docs/training.md), or give --restart."),
    restart: bool = typer.Option(
        False, "--restart/--no-restart",
        help="With --max-resident-gb: instead of exiting with code 75, go on in a fresh process (this command "
             "with --resume), as often as it takes to finish the run."),
    eval_every: int = typer.Option(200, "--eval-every", help="Validation loss every N steps."),
    val_limit: int = typer.Option(256, "--val-limit", help="Validation records used."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N training records (of the chosen tasks)."),
    lora_r: int = typer.Option(8, "--lora-r", help="LoRA rank."),
    lora_alpha: int = typer.Option(16, "--lora-alpha", help="LoRA alpha."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", help="CPU threads for torch (default: torch's choice)."),
    val_accuracy: int = typer.Option(0, "--val-accuracy", help="After training, greedy step accuracy on the first N cot/act records of --val."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
    packing: bool = typer.Option(False, "--packing/--no-packing",
                                 help="Shared-prefix packing: records that begin alike (a step's CoT and TFV, an "
                                      "episode's steps) train as one row, each shared beginning once; the same loss "
                                      "(docs/training.md)."),
    packing_row_tokens: int = typer.Option(PACKING_ROW_TOKENS, "--packing-row-tokens",
                                           help="With --packing: the longest row, in tokens (0: one row per "
                                                "step, its records as flat branches: the step layout)."),
    packing_attention: str = typer.Option(PACKED_ATTENTION[0], "--packing-attention",
                                          help="With --packing: tree (the rows end to end, no padding, each row's "
                                               "root causal and the rest through the tree mask) or dense (padded "
                                               "rows, a dense tree mask)."),
    decision_weight: float = typer.Option(1.0, "--decision-weight",
                                          help="The loss of a CoT target's deciding letters (after 'View match:' "
                                               "and 'Action:') counts this many times; 1: every target token alike."),
    recipe: Optional[str] = typer.Option(
        None, "--recipe", help="A named recipe (r2r-full: the one-call GPU run, docs/training.md) that fixes the method, "
        "stages, learning rates, batching and packing and plans its steps to --budget-seconds; of the options above "
        "only --train, --out, --model, --device, --limit, --threads and --progress apply."),
    budget_seconds: Optional[float] = typer.Option(
        None, "--budget-seconds", help="Wall-clock seconds for the run, model loads included: the step count is "
        "planned from the measured time of a step and recorded (--steps N reproduces it; --resume keeps it). With "
        "--recipe: for the whole recipe (default: the recipe's, 480 for r2r-full)."),
) -> None:
    """Parameter-efficient training on CoT records: loss on target tokens only, AdamW with
    warm-up and cosine decay, checkpoints you can --resume, final adapter in OUT/adapter."""
    from dvvln.env.errors import DataFormatError
    from dvvln.llm.hub import ModelLoadError
    from dvvln.train.config import TrainConfig, command_line
    from dvvln.train.trainer import train as run_train, train_both

    if restart and (max_resident_gb is None or recipe is not None):
        typer.echo("error: --restart goes on after a --max-resident-gb stop: give it with --max-resident-gb, "
                   "without --recipe", err=True)
        raise typer.Exit(2)
    if recipe is not None:
        from dvvln.train.recipe import recipe_named, run_recipe

        try:
            results = run_recipe(recipe_named(recipe), train_file, out, device=device, model=model,
                                 budget_seconds=budget_seconds, limit=limit, threads=threads, progress=progress,
                                 log=typer.echo)
        except (DataFormatError, ModelLoadError, FileNotFoundError, FileExistsError, ValueError) as error:
            typer.echo(f"error: {error}", err=True)
            raise typer.Exit(2) from error
        typer.echo(f"adapter: {results[-1].adapter}")
        return
    step_budget = None
    if budget_seconds is not None:
        import time

        from dvvln.train.budget import StepBudget

        if budget_seconds <= 0 or steps is not None or epochs is not None or stage == "both":
            typer.echo("error: --budget-seconds plans the step count of one stage: give it without --steps, "
                       "--epochs and --stage both, and positive", err=True)
            raise typer.Exit(2)
        # the deadline counts from here, so model loading and tokenizing are inside it
        step_budget = StepBudget(time.perf_counter() + budget_seconds, max_epochs=1e9)

    if val_accuracy > 0 and val is not None:
        # refuse labels the accuracy report cannot read before training, not after
        from dvvln.train.data import read_records
        from dvvln.train.evaluate import check_forward_field

        try:
            check_forward_field(read_records(val, tasks=("cot", "act"), limit=val_accuracy))
        except (DataFormatError, FileNotFoundError, ValueError) as error:
            typer.echo(f"error: --val-accuracy: {error}", err=True)
            raise typer.Exit(2) from error
    try:
        config = TrainConfig(
            train=str(train_file), out=str(out), val=str(val) if val else None, model=model, method=method,
            stage="finetune" if stage == "both" else stage, tasks=_split_list(tasks),
            init=str(init) if init else None, steps=steps, epochs=epochs, lr=lr, weight_decay=weight_decay,
            decay_1d=decay_1d, warmup=warmup, batching=batching, batch_tokens=batch_tokens,
            batch_size=batch_size, grad_accum=grad_accum, max_length=max_length, autocast=autocast,
            seed=seed, resume=resume, save_every=save_every, keep_every=keep_every, eval_every=eval_every,
            val_limit=val_limit,
            limit=limit, lora_r=lora_r, lora_alpha=lora_alpha, device=device, threads=threads,
            max_resident_gb=max_resident_gb, packing=packing, packing_row_tokens=packing_row_tokens,
            packing_attention=packing_attention, decision_weight=decision_weight,
            command=command_line(),
        )
        results = train_both(config, progress=progress, log=typer.echo) if stage == "both" else [
            run_train(config, progress=progress, log=typer.echo, budget=step_budget)
        ]
    except (DataFormatError, ModelLoadError, FileNotFoundError, FileExistsError, ValueError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error
    final = results[-1]
    if final.stopped_for_memory:
        if restart:
            typer.echo(f"stopped for memory at step {final.steps} in {final.out}; going on in a fresh process",
                       err=True)
            exec_resumed()
        typer.echo(f"stopped for memory at step {final.steps} in {final.out}; rerun with --resume", err=True)
        raise typer.Exit(EXIT_RESUME)
    if val_accuracy > 0:
        if val is None:
            typer.echo("error: --val-accuracy needs --val", err=True)
            raise typer.Exit(2)
        from dvvln.llm.hf import HFBackend
        from dvvln.train.data import read_records
        from dvvln.train.evaluate import step_accuracy

        records = read_records(val, tasks=("cot", "act"), limit=val_accuracy)
        backend = HFBackend.from_model(final.model, final.tokenizer, autocast=config.autocast == "bf16")
        final.model.eval()
        report = step_accuracy(backend, records)
        typer.echo(json.dumps({k: v for k, v in report.items() if k != "examples"}))
    typer.echo(
        f"adapter: {final.adapter} ({final.trainable_parameters:,} trainable parameters, {final.steps} steps, "
        f"loss {final.final_loss:.4f}" + (f", val_loss {final.val_loss:.4f}" if final.val_loss is not None else "")
        + f", {final.tokens_per_second:,.0f} tok/s)"
    )


def register(app: typer.Typer) -> None:
    app.command("labels")(labels)
    app.command("train")(train)
