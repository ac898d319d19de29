"""`dvvln eval`, `ablate`, `sweep`, `report` and `demo`.

The data, agent and backend options are shared (dvvln.cli.options.SHARED_OPTIONS): every
evaluation command takes the same ones, and all but demo take ``--config FILE``. Each
run folder records its resolved configuration as OUT/config.toml."""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Iterator, Optional, Sequence

import typer

from dvvln.cli.common import EXIT_RESUME, number_list
from dvvln.cli.options import Run, evaluation_options
from dvvln.eval.budget import BudgetReached
from dvvln.eval.progress import Reporter, exit_code_of, interrupted_message, reporting, signals_raise

OutOpt = typer.Option(..., "--out", help="Output directory (results.jsonl, submission.json, metrics.json, "
                      "config.toml); runs resume here.")
RayOpt = typer.Option(None, "--ray", help="Shard episodes over Ray workers: 'local' for a local cluster or a "
                      "cluster address.")
WorkersOpt = typer.Option(2, "--workers", help="Ray workers (with --ray).")
ModesOpt = typer.Option("greedy,vote,tfv,mev,dual,dual-ev,dual-adaptive", "--modes", help="Comma-separated selectors to run.")
DryRunOpt = typer.Option(False, "--dry-run", help="Print the requests and tokens the run would take, estimated from "
                         "the finished episodes in OUT or else the first 2 run in a temporary folder; writes nothing "
                         "into OUT.")
QuietOpt = typer.Option(False, "--quiet", "-q", help="No status lines or progress on stderr (errors and results still "
                        "print).")


def modes_of(text: str) -> list[str]:
    return [m.strip() for m in text.split(",") if m.strip()]


class Job:
    """A long command's reporter, and what it says when a signal stops it: how many of
    its episodes are saved in the results.jsonl of its run ``folders``."""

    def __init__(self, out: Path, report: Reporter, folders: Optional[Sequence[Path]] = None, keeps: bool = True):
        self.out, self.report, self.keeps = out, report, keeps
        self.folders = list(folders) if folders is not None else [out]
        self.episode_ids: Optional[set[str]] = None

    def expect(self, episodes) -> None:
        """The episodes each run folder holds when the job is done."""
        self.episode_ids = {e.episode_id for e in episodes}

    def saved(self) -> int:
        from dvvln.eval.results_file import RESULTS, read_results

        return sum(len(self.episode_ids & set(read_results(folder / RESULTS))) for folder in self.folders)

    def message(self) -> str:
        if not self.keeps:
            return interrupted_message(None, None, self.out)
        if self.episode_ids is None:
            return interrupted_message(0, None, self.out)
        return interrupted_message(self.saved(), len(self.episode_ids) * len(self.folders), self.out)


@contextlib.contextmanager
def running(out: Path, quiet: bool, folders: Optional[Sequence[Path]] = None, keeps: bool = True) -> Iterator[Job]:
    """Run a long command: progress on stderr (unless quiet), and SIGINT or SIGTERM
    stop it with one line on what was saved and exit status 130 or 143; a run stopped by
    its budget (--max-tokens-total, --max-cost) prints its one line and exits with 75."""
    job = Job(out, Reporter(quiet=quiet), folders, keeps)
    with reporting(job.report), signals_raise():
        try:
            yield job
        except KeyboardInterrupt as stop:
            typer.echo(job.message(), err=True)
            raise typer.Exit(exit_code_of(stop)) from None
        except BudgetReached as reached:
            typer.echo(str(reached), err=True)
            raise typer.Exit(EXIT_RESUME) from None


def loading_data(settings) -> str:
    return f"loading data: {settings.dataset} {settings.split}" + (
        f", first {settings.limit} episodes" if settings.limit is not None else "")


def loading_model(spec) -> str:
    return f"loading the model: {spec.kind} {spec.model or 'embedded'}" + (
        f", adapter {spec.adapter}" if spec.adapter != "none" else "")


def record_ablation(run: Run, out: Path, modes: list[str], command_values: dict) -> None:
    """OUT/config.toml for the ablation, OUT/<mode>/config.toml for each of its runs
    (each mode validated here, before anything loads)."""
    settings = {mode: run.derive(selector=mode) for mode in modes}
    run.record(out, command_values=command_values, command="ablate")
    for mode, mode_settings in settings.items():
        run.record(out / mode, mode_settings)


def _print_rows(rows, title, dataset=None):
    """The ablation table. RxR's primary metrics, nDTW and SDTW, come first when the
    dataset (``dataset``, else the title's first word) is rxr; a metric a row lacks
    prints as "-"."""
    from rich.table import Table

    from dvvln.cli.common import print_table

    dataset = (dataset or (title.split() or [""])[0]).lower()
    metrics = ("nDTW", "SDTW", "SR", "SPL", "NE", "OSR") if dataset == "rxr" else ("SR", "SPL", "NE", "OSR", "nDTW")
    with_ci = ("nDTW", "SDTW", "SR") if dataset == "rxr" else ("SR",)

    def cell(r, key):
        value = r.get(key)
        if not isinstance(value, (int, float)):
            return "-"
        ci = r.get(f"{key}_CI") if key in with_ci else None
        return f"{value:.{2 if key == 'NE' else 1}f}" + (f" [{ci[0]:.1f}, {ci[1]:.1f}]" if ci else "")

    table = Table(title=title)
    for column in ("mode", "episodes", *metrics, "s/decision", "wall vs greedy"):
        table.add_column(column, justify="right")
    for r in rows:
        cost = r.get("cost_per_decision") or {}
        rel = (r.get("relative_cost") or {}).get("wall_seconds")
        mode = r["mode"] if r.get("verifiers", "model") == "model" else f"{r['mode']} [{r['verifiers']}]"
        table.add_row(mode, str(r["episodes"]), *(cell(r, key) for key in metrics),
                      f"{cost.get('wall_seconds', 0):.3f}",
                      f"{rel:.2f}x" if rel else ("1.00x" if r["mode"] == "greedy" else "-"))
    print_table(table)


@evaluation_options("eval")
def eval_command(run: Run, out: Path = OutOpt, ray: Optional[str] = RayOpt, workers: int = WorkersOpt,
                 dry_run: bool = DryRunOpt, quiet: bool = QuietOpt) -> None:
    """Evaluate the DV-VLN agent on a split; writes OUT/submission.json, OUT/metrics.json, per-step traces and
    OUT/config.toml (`dvvln eval --config OUT/config.toml --out NEW` runs it again)."""
    from dvvln.cli.common import fail

    settings = run.settings
    if ray is None and "workers" in run.given:
        fail("--workers applies only with --ray")
    if ray is not None and (dry_run or settings.max_tokens_total is not None or settings.max_cost is not None):
        fail("--dry-run, --max-tokens-total and --max-cost apply without --ray")
    with running(out, quiet, keeps=not dry_run) as job:
        job.report.status(loading_data(settings))
        eval_data = run.load()
        job.expect(eval_data.episodes)
        if dry_run:
            from dvvln.eval.estimate import estimate_run, estimate_text

            job.report.status(loading_model(settings.backend))
            estimate = estimate_run(run.backend(), eval_data, settings, out)
            typer.echo(json.dumps(estimate))
            typer.echo(estimate_text(estimate))
            return
        run.record(out, command_values={"ray": ray, "workers": workers})
        if ray is not None:
            from dvvln.eval.distributed import run_sharded
            from dvvln.eval.progress import resuming_message

            if job.saved():
                job.report.status(resuming_message(job.saved(), len(eval_data.episodes), out))
            spec = settings.backend
            metrics = run_sharded(eval_data, settings, out, backend=spec.kind, model=spec.model, adapter=spec.adapter,
                                  base_url=spec.base_url, address=ray, workers=workers, threads=spec.threads,
                                  backend_options=spec.backend_kwargs())
        else:
            from dvvln.eval.experiments import run_one

            job.report.status(loading_model(settings.backend))
            metrics = run_one(run.backend(), eval_data, settings, out)
    typer.echo(json.dumps({k: metrics[k] for k in ("episodes", "SR", "SPL", "NE", "OSR", "nDTW", "CI", "numerics", "verifiers")
                           if k in metrics}))
    typer.echo(f"wrote {out / 'submission.json'} and {out / 'metrics.json'}")


@evaluation_options("ablate", exclude=("selector",))
def ablate_command(run: Run, out: Path = OutOpt, modes: str = ModesOpt, quiet: bool = QuietOpt) -> None:
    """The paper's ablation rows (greedy, vote, tfv, mev, dual) plus the extra modes, on one split in one run."""
    from dvvln.eval.experiments import ablate

    settings, names = run.settings, modes_of(modes)
    for mode in names:
        run.derive(selector=mode)  # a wrong name fails before anything loads
    with running(out, quiet, [out / mode for mode in names]) as job:
        job.report.status(loading_data(settings))
        eval_data = run.load()
        job.expect(eval_data.episodes)
        record_ablation(run, out, names, {"modes": modes})
        job.report.status(loading_model(settings.backend))
        rows = ablate(run.backend(), eval_data, settings, out, modes=names,
                      progress=lambda mode, m: typer.echo(f"{mode}: SR {m['SR']:.1f} SPL {m['SPL']:.1f} "
                                                          f"({m['episodes']} episodes)"))
    _print_rows(rows, f"{settings.dataset} {settings.split}: {len(eval_data.episodes)} episodes, "
                f"K={settings.K} P={settings.P} R={settings.R} seed={settings.seed}"
                + (", avoiding revisits (not the paper's agent)" if settings.avoid_revisits else "")
                + (f", MEV salience {settings.mev_salience}" if settings.mev_salience != "window" else "")
                + (", greedy first candidate" if settings.greedy_candidate else ""), dataset=settings.dataset)
    typer.echo(f"wrote {out / 'ablation.json'} and {out / 'ablation.md'}")


@evaluation_options("sweep")
def sweep_command(
    run: Run, out: Path = OutOpt,
    ks: str = typer.Option("1,2,4,6,8", "--Ks", help="K values (at --P); empty skips the axis."),
    ps: str = typer.Option("1,2,4,6", "--Ps", help="P values (at --K); empty skips the axis."),
    temperatures: str = typer.Option("", "--temperatures",
                                     help="Candidate temperatures (at --K, --P), e.g. 0.2,0.4,0.7; empty (default) skips the axis."),
    quiet: bool = QuietOpt,
) -> None:
    """Sensitivity of --selector: K in 1,2,4,6,8 (at --P, default 4) and P in 1,2,4,6 (at --K, default 4), with the
    paper's plots; optionally the temperature."""
    from dvvln.eval.experiments import SWEEP_AXES, sweep

    settings = run.settings
    axes = {"K": number_list(ks, int, "--Ks"), "P": number_list(ps, int, "--Ps"),
            "temperature": number_list(temperatures, float, "--temperatures")}
    points = {f"{SWEEP_AXES[axis][0]}{value}": run.derive(**{axis: value})
              for axis, values in axes.items() for value in values}
    with running(out, quiet, [out / folder for folder in points]) as job:
        job.report.status(loading_data(settings))
        eval_data = run.load()
        job.expect(eval_data.episodes)
        run.record(out, command_values={"ks": ks, "ps": ps, "temperatures": temperatures})
        for folder, point in points.items():
            run.record(out / folder, point)
        job.report.status(loading_model(settings.backend))
        result = sweep(run.backend(), eval_data, settings, out, ks=axes["K"], ps=axes["P"],
                       temperatures=axes["temperature"], selector=settings.selector,
                       progress=lambda name, m: typer.echo(f"{name}: SR {m['SR']:.1f} SPL {m['SPL']:.1f}"))
    for axis in (a for a, values in axes.items() if values):
        typer.echo(f"{axis}: " + ", ".join(f"{p[axis]}->{p['SR']:.1f}" for p in result[axis]))
    typer.echo(f"wrote {out / 'sweep.json'} and " + ", ".join(str(out / f"sweep_{a}.png") for a, v in axes.items() if v))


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


@evaluation_options(None, exclude=("data", "annotations", "dataset", "split", "limit", "selector", "seed", "model",
                                  "backend", "base_url", "adapter"),
                    into={"episodes": "limit", "seed": "seed", "adapter": "backend.adapter"},
                    fixed={"dataset": "r2r", "split": "val_unseen"})
def demo_command(
    run: Run,
    out: Path = typer.Option(Path("dvvln-demo"), "--out", help="Where the world, runs and report go."),
    episodes: int = typer.Option(3, "--episodes", help="val_unseen episodes in the ablation."),
    seed: int = typer.Option(0, "--seed", help="Seed of the world and of every sampled draw."),
    modes: str = typer.Option("greedy,vote,dual", "--modes", help="Selectors to compare (greedy, vote and dual keep "
                              "the demo within 3 minutes on 2 cores; greedy,vote,tfv,mev,dual is the paper's ablation)."),
    adapter: str = typer.Option("world", "--adapter", help="Adapter for the embedded model (shipped: world, r2r)."),
    quiet: bool = QuietOpt,
) -> None:
    """The main job on the embedded default: build a small synthetic world, load the embedded SmolLM2 with
    the shipped adapter, run the ablation on a val_unseen slice and print the table."""
    from dvvln.eval.experiments import ablate
    from dvvln.eval.report import build_report
    from dvvln.world import WorldConfig, build_world

    settings, names = run.settings, modes_of(modes)
    begin = time.perf_counter()
    world = out / "world"
    run.data = world
    record_ablation(run, out / "ablation", names, {"modes": modes})  # `dvvln ablate --config` runs it again
    with running(out / "ablation", quiet, [out / "ablation" / mode for mode in names]) as job:
        if not (world / "manifest.json").is_file():
            job.report.status(f"building a synthetic world (seed {seed}) in {world} ...")
            config = WorldConfig.tiny()
            with job.report.task("world", config.houses + config.val_unseen_houses, unit="houses") as task:
                build_world(world, seed, config, on_house=lambda done, total: task.advance())
        job.report.status(loading_data(settings))
        eval_data = run.load()
        job.expect(eval_data.episodes)
        job.report.status(loading_model(settings.backend))
        rows = ablate(run.backend(), eval_data, settings, out / "ablation", modes=names,
                      progress=lambda mode, m: typer.echo(f"  {mode}: SR {m['SR']:.1f} ({m['episodes']} episodes)"))
    _print_rows(rows, f"synthetic world val_unseen: {len(eval_data.episodes)} episodes, "
                f"K={settings.K} P={settings.P} R={settings.R}, seed {seed}")
    typer.echo(demo_caveat(len(eval_data.episodes)))
    report = build_report(out / "ablation", title="dvvln demo")
    typer.echo(f"report: {report}   ({time.perf_counter() - begin:.0f} s)")
    typer.echo(f"next: {next_command(run.settings)}")


def demo_caveat(episodes: int) -> str:
    """The one line that says what a demo-sized table can and cannot show."""
    return (f"what this shows: on {episodes} episode{'s' if episodes != 1 else ''} each SR moves in steps of "
            f"{100 / max(episodes, 1):.0f} points "
            "and its interval spans most of 0-100, so the rows cannot rank the selectors; the cost columns "
            "(s/decision, wall vs greedy) do hold at this size. Ranking needs hundreds of episodes: the next command.")


REAL_DATA_EVAL = "dvvln eval --split val_seen --adapter r2r --selector dual --limit 100 --out runs/r2r-dual"


def next_command(settings) -> str:
    """The real-data run to try after the demo, or what it needs when no data is found."""
    from dvvln.env.data_root import resolve_data_root

    try:
        root = resolve_data_root(None)
    except FileNotFoundError:
        return (f"{REAL_DATA_EVAL} --data DIR  (DIR holds R2R and Matterport3D connectivity; README, "
                "'Real data')")
    return f"{REAL_DATA_EVAL}  (data: {root})"


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
    app.command("ablate")(ablate_command)
    app.command("sweep")(sweep_command)
    app.command("report")(report_command)
    app.command("demo")(demo_command)
