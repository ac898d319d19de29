"""`dvvln eval`, `ablate`, `sweep`, `report` and `demo`."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from dvvln.agent.selectors import CANDIDATE_TEMPERATURE
from dvvln.cli.common import DataOption, data_root_or_exit
from dvvln.cli.model import parse_autocast

SelectorOpt = typer.Option("dual", "--selector", help="greedy, vote, tfv, mev, dual, dual-ev or dual-adaptive.")
AdapterOpt = typer.Option("none", "--adapter", help="Shipped adapter name (world, r2r), an adapter directory from dvvln train, or none; "
                          "with --backend openai, the adapter the server serves merged (its prompt settings apply).")
ModelOpt = typer.Option(None, "--model", help="Model directory or GGUF file (default: the embedded SmolLM2-135M); the model name for --backend openai.")
BackendOpt = typer.Option("hf", "--backend", help="hf (local transformers), vllm (in-process vLLM, the [vllm] extra) or openai (any OpenAI-compatible server, e.g. vllm serve).")
BaseUrlOpt = typer.Option(None, "--base-url", help="Server URL for --backend openai, e.g. http://127.0.0.1:8000/v1.")
OutOpt = typer.Option(..., "--out", help="Output directory (results.jsonl, submission.json, metrics.json); runs resume here.")
DatasetOpt = typer.Option("r2r", "--dataset", help="r2r, rxr or reverie.")
SplitOpt = typer.Option("val_seen", "--split", help="Split name (train, val_seen, val_unseen, ...).")
AnnotationsOpt = typer.Option(None, "--annotations", help="Annotation file overriding the split file.")
LimitOpt = typer.Option(None, "--limit", help="Only the first N episodes.")
KOpt = typer.Option(4, "--K", help="Candidates sampled per step.")
POpt = typer.Option(4, "--P", help="Verification samples per candidate (and per masked entity).")
ROpt = typer.Option(1, "--R", help="Instruction entities masked per step (MEV); the paper's worked example uses one.")
SeedOpt = typer.Option(0, "--seed", help="Seed of every sampled draw.")
TempOpt = typer.Option(CANDIDATE_TEMPERATURE, "--temperature", help="Sampling temperature of the K candidates (top-p 0.95); chosen on val_seen, docs/results.md.")
VTempOpt = typer.Option(1.0, "--verify-temperature", help="Temperature of verification samples (1.0 samples the model's own probability).")
CaptionsOpt = typer.Option("navgpt-summarized", "--captions", help="Caption layout: navgpt-summarized, navgpt, navcot.")
CaptionWordsOpt = typer.Option(12, "--caption-words", help="Cut option captions to N words (0 = whole); match the adapter's training labels.")
BatchOpt = typer.Option(None, "--batch-episodes", help="Episodes advanced in lock step (default: all).")
EntitiesOpt = typer.Option("lexical", "--entities", help="Entity extractor for MEV: lexical, spacy (noun chunks) or llm (the backend, prompted).")
ThreadsOpt = typer.Option(None, "--threads", help="CPU threads for the local backend.")
ExampleOpt = typer.Option(None, "--example/--no-example", help="Include the in-context example in navigation prompts (default: as the adapter was trained; with no adapter, yes).")
AutocastOpt = typer.Option(
    "auto", "--autocast", help="hf backend: bf16 autocast over fp32 weights, auto (on CPUs with native bf16), on or off; "
    "results differ between the two (metrics.json records the numerics)."
)
RevisitOpt = typer.Option(False, "--avoid-revisits/--allow-revisits",
                          help="Leave out options back to viewpoints the episode already visited (not the paper's agent; "
                               "counted as excluded_options in metrics.json).")
SalienceOpt = typer.Option("window", "--mev-salience",
                           help="Entities MEV masks: window (slides with the step) or predicted (the candidates' predicted landmarks).")
GreedyCandidateOpt = typer.Option(False, "--greedy-candidate/--sampled-candidates",
                                  help="Make the first of the K candidates the temperature-0 decode (K - 1 sampled); "
                                       "the paper samples all K.")
OptionOrderOpt = typer.Option(None, "--option-order",
                              help="How moves are lettered: left-to-right or straight-first (default: the order the "
                                   "adapter was trained on, recorded in its config; left-to-right without one).")
MaxNewOpt = typer.Option(40, "--max-new-tokens", help="Longest chain of thought sampled per candidate.")
TfvOpt = typer.Option("model", "--tfv", help="TFV's verifier: model (the LLM) or oracle:Q, a controlled verifier right with "
                      "probability Q against the teacher action (runs are labelled as such).")
MevOpt = typer.Option("model", "--mev", help="MEV's verifier: model or oracle:Q (as --tfv).")
CandidatesOpt = typer.Option("per-action", "--candidates",
                             help="What verification scores: per-action (each distinct action once) or per-sample "
                                  "(every sample, the paper's argmax over k).")


def _settings(*, adapter: str, model: Optional[str], backend: str, annotations: Optional[Path] = None,
              caption_words: Optional[int] = None, example: Optional[bool] = None, **kw):
    """EvalSettings from the command options (translated to the settings' terms once,
    here), with the backend choice recorded for the outputs. An omitted
    ``caption_words`` keeps the settings' default; 0 means whole captions; an omitted
    ``option_order`` is the adapter's."""
    from dvvln.eval.setup import EvalSettings, adapter_option_order

    if caption_words is not None:
        kw["caption_words"] = caption_words or None
    if kw.get("option_order") is None:
        try:
            kw["option_order"] = adapter_option_order(adapter)
        except (FileNotFoundError, ValueError) as error:
            raise typer.BadParameter(str(error)) from error
    try:
        return EvalSettings(annotations=str(annotations) if annotations else None, in_context_example=example,
                            extra={"adapter": adapter, "model": model, "backend": backend}, **kw)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from error


def _load(data, settings):
    from dvvln.env.errors import DataFormatError
    from dvvln.eval.setup import load_eval_data

    root = data_root_or_exit(data)
    try:
        return load_eval_data(root, settings)
    except (FileNotFoundError, DataFormatError, ValueError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error


def _backend_options(backend: str, autocast: str) -> dict:
    """Options only the local HF backend takes, checked before anything loads."""
    if autocast == "auto":
        return {}
    if backend != "hf":
        raise typer.BadParameter(f"--autocast applies to --backend hf, not {backend}")
    return {"autocast": parse_autocast(autocast)}


def _backend(backend, model, adapter, base_url, threads, options=None):
    from dvvln.eval.setup import make_backend

    try:
        return make_backend(backend, model=model, adapter=adapter, base_url=base_url, threads=threads, **(options or {}))
    except (FileNotFoundError, ValueError, ImportError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error


def _print_rows(rows, title):
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for column in ("mode", "episodes", "SR", "SPL", "NE", "OSR", "nDTW", "s/decision", "wall vs greedy"):
        table.add_column(column, justify="right")
    for r in rows:
        ci = r.get("SR_CI")
        sr = f"{r['SR']:.1f}" + (f" [{ci[0]:.1f}, {ci[1]:.1f}]" if ci else "")
        cost = r.get("cost_per_decision") or {}
        rel = (r.get("relative_cost") or {}).get("wall_seconds")
        mode = r["mode"] if r.get("verifiers", "model") == "model" else f"{r['mode']} [{r['verifiers']}]"
        table.add_row(mode, str(r["episodes"]), sr, f"{r['SPL']:.1f}", f"{r['NE']:.2f}", f"{r['OSR']:.1f}",
                      f"{r['nDTW']:.1f}", f"{cost.get('wall_seconds', 0):.3f}",
                      f"{rel:.2f}x" if rel else ("1.00x" if r["mode"] == "greedy" else "-"))
    Console().print(table)


def eval_command(
    data: Optional[Path] = DataOption, annotations: Optional[Path] = AnnotationsOpt, dataset: str = DatasetOpt,
    split: str = SplitOpt, selector: str = SelectorOpt, adapter: str = AdapterOpt, out: Path = OutOpt,
    limit: Optional[int] = LimitOpt, K: int = KOpt, P: int = POpt, R: int = ROpt, seed: int = SeedOpt,
    model: Optional[str] = ModelOpt, backend: str = BackendOpt, base_url: Optional[str] = BaseUrlOpt,
    temperature: float = TempOpt, verify_temperature: float = VTempOpt, captions: str = CaptionsOpt, caption_words: int = CaptionWordsOpt,
    batch_episodes: Optional[int] = BatchOpt, entities: str = EntitiesOpt, threads: Optional[int] = ThreadsOpt,
    example: Optional[bool] = ExampleOpt, max_new_tokens: int = MaxNewOpt, autocast: str = AutocastOpt,
    avoid_revisits: bool = RevisitOpt, mev_salience: str = SalienceOpt, greedy_candidate: bool = GreedyCandidateOpt,
    option_order: Optional[str] = OptionOrderOpt, tfv: str = TfvOpt, mev: str = MevOpt,
    candidates: str = CandidatesOpt,
    ray: Optional[str] = typer.Option(None, "--ray", help="Shard episodes over Ray workers: 'local' for a local cluster or a cluster address."),
    workers: int = typer.Option(2, "--workers", help="Ray workers (with --ray)."),
) -> None:
    """Evaluate the DV-VLN agent on a split; writes OUT/submission.json, OUT/metrics.json and per-step traces."""
    options = _backend_options(backend, autocast)
    settings = _settings(dataset=dataset, split=split, annotations=annotations, limit=limit, captions=captions,
                         caption_words=caption_words, selector=selector, K=K, P=P, R=R, temperature=temperature,
                         verify_temperature=verify_temperature, seed=seed, batch_episodes=batch_episodes,
                         entities=entities, example=example, max_new_tokens=max_new_tokens,
                         avoid_revisits=avoid_revisits, mev_salience=mev_salience, greedy_candidate=greedy_candidate,
                         option_order=option_order, tfv=tfv, mev=mev, candidates=candidates,
                         adapter=adapter, model=model, backend=backend)
    eval_data = _load(data, settings)
    if ray is not None:
        from dvvln.eval.distributed import run_sharded

        metrics = run_sharded(eval_data, settings, out, backend=backend, model=model, adapter=adapter,
                              base_url=base_url, address=ray, workers=workers, threads=threads,
                              backend_options=options)
    else:
        from dvvln.eval.experiments import run_one

        llm = _backend(backend, model, adapter, base_url, threads, options)
        metrics = run_one(llm, eval_data, settings, out)
    typer.echo(json.dumps({k: metrics[k] for k in ("episodes", "SR", "SPL", "NE", "OSR", "nDTW", "CI", "numerics", "verifiers")
                           if k in metrics}))
    typer.echo(f"wrote {out / 'submission.json'} and {out / 'metrics.json'}")


def ablate_command(
    data: Optional[Path] = DataOption, annotations: Optional[Path] = AnnotationsOpt, dataset: str = DatasetOpt,
    split: str = SplitOpt, adapter: str = AdapterOpt, out: Path = OutOpt, limit: Optional[int] = LimitOpt,
    K: int = KOpt, P: int = POpt, R: int = ROpt, seed: int = SeedOpt, model: Optional[str] = ModelOpt,
    backend: str = BackendOpt, base_url: Optional[str] = BaseUrlOpt, temperature: float = TempOpt,
    verify_temperature: float = VTempOpt, captions: str = CaptionsOpt, caption_words: int = CaptionWordsOpt, batch_episodes: Optional[int] = BatchOpt,
    entities: str = EntitiesOpt, threads: Optional[int] = ThreadsOpt, example: Optional[bool] = ExampleOpt,
    modes: str = typer.Option("greedy,vote,tfv,mev,dual,dual-ev,dual-adaptive", "--modes", help="Comma-separated selectors to run."),
    autocast: str = AutocastOpt, avoid_revisits: bool = RevisitOpt, mev_salience: str = SalienceOpt, greedy_candidate: bool = GreedyCandidateOpt,
    option_order: Optional[str] = OptionOrderOpt, tfv: str = TfvOpt, mev: str = MevOpt,
    candidates: str = CandidatesOpt,
) -> None:
    """The paper's ablation rows (greedy, vote, tfv, mev, dual) plus the extra modes, on one split in one run."""
    from dvvln.eval.experiments import ablate

    options = _backend_options(backend, autocast)
    settings = _settings(dataset=dataset, split=split, annotations=annotations, limit=limit, captions=captions,
                         caption_words=caption_words, K=K, P=P, R=R, temperature=temperature,
                         verify_temperature=verify_temperature, seed=seed, batch_episodes=batch_episodes,
                         entities=entities, example=example, avoid_revisits=avoid_revisits,
                         mev_salience=mev_salience, greedy_candidate=greedy_candidate, option_order=option_order,
                         tfv=tfv, mev=mev, candidates=candidates, adapter=adapter, model=model, backend=backend)
    eval_data = _load(data, settings)
    llm = _backend(backend, model, adapter, base_url, threads, options)
    rows = ablate(llm, eval_data, settings, out, modes=[m.strip() for m in modes.split(",") if m.strip()],
                  progress=lambda mode, m: typer.echo(f"{mode}: SR {m['SR']:.1f} SPL {m['SPL']:.1f} ({m['episodes']} episodes)"))
    _print_rows(rows, f"{dataset} {split}: {len(eval_data.episodes)} episodes, K={K} P={P} R={R} seed={seed}"
                + (", avoiding revisits (not the paper's agent)" if avoid_revisits else "")
                + (f", MEV salience {mev_salience}" if mev_salience != "window" else "")
                + (", greedy first candidate" if greedy_candidate else ""))
    typer.echo(f"wrote {out / 'ablation.json'} and {out / 'ablation.md'}")


def sweep_command(
    data: Optional[Path] = DataOption, annotations: Optional[Path] = AnnotationsOpt, dataset: str = DatasetOpt,
    split: str = SplitOpt, adapter: str = AdapterOpt, out: Path = OutOpt, limit: Optional[int] = LimitOpt,
    R: int = ROpt, seed: int = SeedOpt, model: Optional[str] = ModelOpt, backend: str = BackendOpt,
    base_url: Optional[str] = BaseUrlOpt, temperature: float = TempOpt, verify_temperature: float = VTempOpt,
    captions: str = CaptionsOpt, caption_words: int = CaptionWordsOpt, batch_episodes: Optional[int] = BatchOpt, entities: str = EntitiesOpt,
    threads: Optional[int] = ThreadsOpt, example: Optional[bool] = ExampleOpt,
    selector: str = typer.Option("dual", "--selector", help="Selector whose sensitivity is swept."),
    ks: str = typer.Option("1,2,4,6,8", "--Ks", help="K values (at P=4); empty skips the axis."),
    ps: str = typer.Option("1,2,4,6", "--Ps", help="P values (at K=4); empty skips the axis."),
    temperatures: str = typer.Option("", "--temperatures",
                                     help="Candidate temperatures (at K=4, P=4), e.g. 0.2,0.4,0.7; empty (default) skips the axis."),
    autocast: str = AutocastOpt, avoid_revisits: bool = RevisitOpt, mev_salience: str = SalienceOpt, greedy_candidate: bool = GreedyCandidateOpt,
    option_order: Optional[str] = OptionOrderOpt, tfv: str = TfvOpt, mev: str = MevOpt,
    candidates: str = CandidatesOpt,
) -> None:
    """Sensitivity: K in 1,2,4,6,8 (P=4) and P in 1,2,4,6 (K=4), with the paper's plots; optionally the temperature."""
    from dvvln.eval.experiments import sweep

    axes = {"K": _number_list(ks, int, "--Ks"), "P": _number_list(ps, int, "--Ps"),
            "temperature": _number_list(temperatures, float, "--temperatures")}
    options = _backend_options(backend, autocast)
    settings = _settings(dataset=dataset, split=split, annotations=annotations, limit=limit, captions=captions,
                         caption_words=caption_words, K=4, P=4, R=R, temperature=temperature,
                         verify_temperature=verify_temperature, seed=seed, batch_episodes=batch_episodes,
                         entities=entities, example=example, avoid_revisits=avoid_revisits,
                         mev_salience=mev_salience, greedy_candidate=greedy_candidate, option_order=option_order,
                         tfv=tfv, mev=mev, candidates=candidates, adapter=adapter, model=model, backend=backend)
    eval_data = _load(data, settings)
    llm = _backend(backend, model, adapter, base_url, threads, options)
    result = sweep(llm, eval_data, settings, out, ks=axes["K"], ps=axes["P"], temperatures=axes["temperature"],
                   selector=selector, progress=lambda name, m: typer.echo(f"{name}: SR {m['SR']:.1f} SPL {m['SPL']:.1f}"))
    for axis in (a for a, values in axes.items() if values):
        typer.echo(f"{axis}: " + ", ".join(f"{p[axis]}->{p['SR']:.1f}" for p in result[axis]))
    typer.echo(f"wrote {out / 'sweep.json'} and " + ", ".join(str(out / f"sweep_{a}.png") for a, v in axes.items() if v))


def _number_list(text: str, kind, option: str) -> list:
    """A comma-separated option ("" is an empty list), with an error that names the option."""
    try:
        return [kind(part) for part in text.split(",") if part.strip()]
    except ValueError as error:
        raise typer.BadParameter(f"{option}: {text!r} is not a comma-separated list of numbers") from error


def report_command(
    run: Path = typer.Argument(..., help="A run directory, or an ablate/sweep output directory."),
    out: Optional[Path] = typer.Option(None, "--out", help="HTML file (default: RUN/report.html)."),
    max_episodes: int = typer.Option(200, "--max-episodes", help="Episodes per run in the trace viewer."),
    title: str = typer.Option("DV-VLN report", "--title", help="Page title."),
) -> None:
    """Write a static HTML report: metrics with intervals, plots, cost per decision, trace viewer."""
    from dvvln.eval.report import build_report

    try:
        path = build_report(run, out, max_episodes=max_episodes, title=title)
    except FileNotFoundError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error
    typer.echo(f"wrote {path}")


def demo_command(
    out: Path = typer.Option(Path("dvvln-demo"), "--out", help="Where the world, runs and report go."),
    episodes: int = typer.Option(3, "--episodes", help="val_unseen episodes in the ablation."),
    seed: int = typer.Option(0, "--seed", help="Seed of the world and of every sampled draw."),
    modes: str = typer.Option("greedy,vote,tfv,mev,dual", "--modes", help="Selectors to compare (the paper's ablation rows; add dual-ev, dual-adaptive)."),
    adapter: str = typer.Option("world", "--adapter", help="Adapter for the embedded model (shipped: world, r2r)."),
    threads: Optional[int] = ThreadsOpt,
    autocast: str = AutocastOpt,
) -> None:
    """The main job on the embedded default: build a small synthetic world, load the embedded SmolLM2 with
    the shipped adapter, run the ablation on a val_unseen slice and print the table."""
    from dvvln.eval.experiments import ablate
    from dvvln.eval.report import build_report
    from dvvln.world import WorldConfig, build_world

    options = _backend_options("hf", autocast)
    begin = time.perf_counter()
    world = out / "world"
    if not (world / "manifest.json").is_file():
        typer.echo(f"building a synthetic world (seed {seed}) in {world} ...")
        build_world(world, seed, WorldConfig.tiny())
    settings = _settings(dataset="r2r", split="val_unseen", limit=episodes, K=4, P=4, R=1, seed=seed,
                         adapter=adapter, model="embedded", backend="hf")
    eval_data = _load(world, settings)
    typer.echo(f"loading the embedded model with adapter {adapter!r} ...")
    llm = _backend("hf", None, adapter, None, threads, options)
    rows = ablate(llm, eval_data, settings, out / "ablation", modes=[m.strip() for m in modes.split(",") if m.strip()],
                  progress=lambda mode, m: typer.echo(f"  {mode}: SR {m['SR']:.1f} ({m['episodes']} episodes)"))
    _print_rows(rows, f"synthetic world val_unseen: {len(eval_data.episodes)} episodes, K=4 P=4 R=1, seed {seed}")
    report = build_report(out / "ablation", title="dvvln demo")
    typer.echo(f"report: {report}   ({time.perf_counter() - begin:.0f} s)")


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
    app.command("ablate")(ablate_command)
    app.command("sweep")(sweep_command)
    app.command("report")(report_command)
    app.command("demo")(demo_command)
