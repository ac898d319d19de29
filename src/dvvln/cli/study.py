"""`dvvln study verifiers`: SR against verifier quality, with controlled verifiers."""

from __future__ import annotations

from pathlib import Path

import typer

from dvvln.cli.common import fail, number_list
from dvvln.cli.options import Run, evaluation_options
from dvvln.cli.evaluate import OutOpt, QuietOpt, loading_data, loading_model, running

study_app = typer.Typer(help="Studies over many runs of one navigator.", no_args_is_help=True)


def _names(text: str, allowed: tuple, option: str) -> list[str]:
    names = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [n for n in names if n not in allowed]
    if unknown:
        fail(f"{option}: {', '.join(unknown)} not among {', '.join(allowed)}")
    return names


@study_app.command("verifiers")
@evaluation_options("study-verifiers", exclude=("selector", "tfv", "mev", "candidates"))
def verifiers_command(
    run: Run, out: Path = OutOpt,
    qualities: str = typer.Option("0.5,0.6,0.7,0.8,0.9,1.0", "--qualities",
                                  help="Controlled verifier accuracies q (q = 1, the ceiling, always runs for dual)."),
    selectors: str = typer.Option("tfv,mev,dual", "--selectors", help="Selectors run with controlled verifiers."),
    model_selectors: str = typer.Option("dual", "--model-selectors",
                                        help="Selectors run with the model's own verifiers (empty: none)."),
    temperatures: str = typer.Option("", "--temperatures",
                                     help="Also sweep the candidate temperature (e.g. 0.2,0.5,0.8,1.0): vote, and dual "
                                          "at --temperature-qualities, at each."),
    temperature_qualities: str = typer.Option("1.0,0.8", "--temperature-qualities",
                                              help="Controlled qualities of the temperature sweep's dual rows."),
    per_sample: bool = typer.Option(False, "--per-sample/--no-per-sample",
                                    help="Also run dual per sample (the paper's argmax over k), with the model's "
                                         "verifiers and at q = 0.8."),
    memo: bool = typer.Option(True, "--memo/--no-memo",
                              help="Share sampled requests across rows (OUT/requests.jsonl): a state reached by "
                                   "several rows is sampled once."),
    quiet: bool = QuietOpt,
) -> None:
    """Greedy, vote, and tfv/mev/dual with controlled verifiers at each quality q, plus the model's own dual, on the
    same episodes and seed; writes OUT/study.json, OUT/study.md and OUT/study.png."""
    from dvvln.agent.selectors import SELECTOR_NAMES
    from dvvln.eval.study import STUDY_SELECTORS, plan_study, study_markdown, study_verifiers

    levels = number_list(qualities, float, "--qualities")
    if not levels or any(not 0.0 <= q <= 1.0 for q in levels):
        fail(f"--qualities: {qualities!r} must list numbers in [0, 1]")
    plan = dict(qualities=levels, selectors=_names(selectors, STUDY_SELECTORS, "--selectors"),
                model_selectors=_names(model_selectors, tuple(s for s in SELECTOR_NAMES if s not in ("greedy", "vote")),
                                       "--model-selectors"),
                temperatures=number_list(temperatures, float, "--temperatures"),
                temperature_qualities=number_list(temperature_qualities, float, "--temperature-qualities"),
                per_sample=per_sample)
    settings = run.settings
    try:
        rows = plan_study(settings, **plan)
    except ValueError as error:
        fail(error)

    def progress(row, metrics):
        recall = (metrics.get("teacher") or {}).get("candidate_recall")
        typer.echo(f"{row.folder}: SR {metrics['SR']:.1f} SPL {metrics['SPL']:.1f} ({metrics['episodes']} episodes"
                   + (f", candidate recall {recall:.1f}%" if recall is not None else "") + ")")

    with running(out, quiet, [out / row.folder for row in rows]) as job:
        job.report.status(loading_data(settings))
        eval_data = run.load()
        job.expect(eval_data.episodes)
        run.record(out, command_values=dict(qualities=qualities, selectors=selectors, model_selectors=model_selectors,
                                            temperatures=temperatures, temperature_qualities=temperature_qualities,
                                            per_sample=per_sample, memo=memo))
        for row in rows:
            run.record(out / row.folder, row.settings)
        job.report.status(loading_model(settings.backend))
        llm = run.backend()
        result = study_verifiers(llm, eval_data, settings, out, memo=memo, progress=progress, **plan)
    typer.echo(study_markdown(result))
    typer.echo(f"wrote {out / 'study.json'}, {out / 'study.md'} and {out / 'study.png'}")


def register(app: typer.Typer) -> None:
    app.add_typer(study_app, name="study")
