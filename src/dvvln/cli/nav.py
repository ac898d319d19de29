"""`dvvln score` and `dvvln baseline`: scoring submissions and reference agents."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import typer

from dvvln.cli.common import DataOption, choices, data_root_or_exit, fail, print_table
from dvvln.env import data_root as layout
from dvvln.env.agents import REFERENCE_AGENTS, make_agent, run_agent
from dvvln.env.captions import CAPTION_LAYOUTS, caption_source
from dvvln.env.checks import check_episodes
from dvvln.env.datasets import LOADERS, annotation_file, load_annotations, load_episodes
from dvvln.env.errors import DataFormatError, SubmissionError
from dvvln.env.graph import GraphStore
from dvvln.env.metrics import METRIC_KEYS, json_ready, paired_differences
from dvvln.env.nav_env import NavEnv
from dvvln.env.objects import BBoxIndex
from dvvln.env.observations import ObservationBuilder
from dvvln.env.submission import read_submission, score_predictions, write_submission

DatasetOpt = typer.Option("r2r", "--dataset", help="Dataset.", metavar=choices(LOADERS))
NO_EPISODES = "the submission has no episodes: nothing to score (every metric is undefined)"


def _number(value, spec: str) -> str:
    """``value`` formatted, or "-" where it is undefined (no episodes)."""
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def _print_metrics(metrics: dict) -> None:
    from rich.table import Table

    table = Table(title=f"{metrics['episodes']} episodes")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("95% CI", justify="right")
    for key in METRIC_KEYS:
        low, high = metrics.get("CI", {}).get(key, (None, None))
        interval = f"[{_number(low, '.2f')}, {_number(high, '.2f')}]" if low is not None else "-"
        table.add_row(key, _number(metrics[key], ".2f"), interval)
    print_table(table)


def score(
    connectivity: Path = typer.Option(..., "--connectivity", help="Directory of <scan>_connectivity.json files."),
    annotations: Path = typer.Option(..., "--annotations", help="Annotation file of the split (R2R/REVERIE JSON, RxR JSONL)."),
    preds: Path = typer.Option(..., "--preds", help="Submission: [{instr_id, trajectory: [[vp, heading, elevation], ...]}]."),
    dataset: str = DatasetOpt,
    bbox: Optional[Path] = typer.Option(None, "--bbox", help="REVERIE BBox directory (default: <annotations dir>/BBox)."),
    partial: bool = typer.Option(False, "--partial", help="Score only the submitted episodes instead of failing on missing ones."),
    per_episode: Optional[Path] = typer.Option(None, "--per-episode", help="Also write per-episode scores (JSON lines)."),
    bootstrap: int = typer.Option(1000, "--bootstrap", help="Bootstrap resamples for the 95% intervals (0 = none)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
    against: Optional[Path] = typer.Option(
        None, "--against", help="A second submission: also give this one's metrics minus that one's on the episodes "
        "both have, with 95% paired bootstrap intervals (episodes resampled together)."),
) -> None:
    """Score a submission: TL NE SR OSR SPL nDTW SDTW CLS with 95% bootstrap intervals."""
    if bootstrap < 0:
        fail(f"--bootstrap must be >= 0, got {bootstrap}")
    try:
        episodes = load_annotations(annotations, dataset)
        graphs = GraphStore(connectivity)
        bbox_index = None
        if dataset.lower() == "reverie":
            bbox_dir = bbox or _default_bbox(annotations)
            bbox_index = BBoxIndex(bbox_dir)
        predictions = read_submission(preds)
        check_episodes([e for e in episodes if not partial or e.episode_id in predictions], graphs, annotations)
        scores, metrics = score_predictions(predictions, episodes, graphs, bbox_index, partial=partial, bootstrap=bootstrap)
        if against is not None:
            other, _ = score_predictions(read_submission(against), episodes, graphs, bbox_index, partial=True, bootstrap=0)
            metrics["minus_against"] = paired_differences(scores, other, samples=max(bootstrap, 1))
            metrics["against"] = str(against)
    except (SubmissionError, DataFormatError, FileNotFoundError, KeyError, ValueError) as error:
        fail(error)
    if per_episode is not None:
        from dvvln.env.submission import atomic_write_text

        atomic_write_text(per_episode, "".join(json.dumps(s.as_dict()) + "\n" for s in scores))
    if not scores:
        typer.echo(f"note: {NO_EPISODES}", err=True)
    if as_json:
        typer.echo(json.dumps(json_ready(metrics), allow_nan=False))
    else:
        _print_metrics(metrics)
        if "minus_against" in metrics:
            _print_differences(metrics["minus_against"], against)


def _print_differences(differences: dict, against: Path) -> None:
    from rich.table import Table

    table = Table(title=f"minus --against {against.name} ({differences['episodes']} common episodes)")
    table.add_column("metric")
    table.add_column("difference", justify="right")
    table.add_column("95% paired CI", justify="right")
    for key in METRIC_KEYS:
        mean, low, high = differences[key]
        table.add_row(key, f"{mean:+.2f}", f"[{low:+.2f}, {high:+.2f}]")
    print_table(table)


def _default_bbox(annotations: Path) -> Path:
    for candidate in (annotations.parent / "BBox", annotations.parent.parent / "BBox"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"no BBox directory next to {annotations}; pass --bbox")


def baseline(
    agent: str = typer.Option("oracle", "--agent", help="Reference agent: shortest-path oracle, seeded random walk, "
                              "forward heuristic, or the forward heuristic that follows the instruction's turn words "
                              "(cue).", metavar=choices(REFERENCE_AGENTS)),
    data: Optional[Path] = DataOption,
    dataset: str = DatasetOpt,
    split: str = typer.Option("val_seen", "--split", help="Split name, e.g. train, val_seen, val_unseen."),
    annotations: Optional[Path] = typer.Option(None, "--annotations", help="Annotation file overriding the split file."),
    out: Path = typer.Option(..., "--out", help="Where to write the submission JSON."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random walk."),
    moves: Optional[int] = typer.Option(None, "--moves", help="Moves before the heuristic (default 4) or cue "
                                        "(default 5) agent stops."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N episodes."),
    captions: str = typer.Option("navgpt-summarized", "--captions", help="Caption layout.",
                                 metavar=choices(CAPTION_LAYOUTS)),
    show_metrics: bool = typer.Option(True, "--score/--no-score", help="Score the run when the split has reference paths."),
) -> None:
    """Run a reference agent (shortest-path oracle, seeded random walk, forward heuristic, cue) and write a submission."""
    if agent not in REFERENCE_AGENTS:
        fail(f"unknown reference agent {agent!r}: choose from {', '.join(REFERENCE_AGENTS)}")
    for name, value in (("--moves", moves), ("--limit", limit)):
        if value is not None and value < 1:
            fail(f"{name} must be >= 1, got {value}")
    root = data_root_or_exit(data)
    try:
        episodes = load_episodes(root, dataset, split, annotations)
        if limit is not None:
            episodes = episodes[:limit]
        graphs = GraphStore(layout.connectivity_dir(root))
        observer = ObservationBuilder(caption_source(root, captions))
        check_episodes(episodes, graphs, annotation_file(root, dataset, split, annotations), observer)
        bbox_index = BBoxIndex(layout.bbox_dir(root)) if dataset.lower() == "reverie" and show_metrics else None
    except (FileNotFoundError, DataFormatError, ValueError) as error:
        fail(error)
    env = NavEnv(episodes, graphs, observer)
    trajectories = run_agent(env, make_agent(agent, seed=seed, moves=moves))
    write_submission(out, trajectories)
    typer.echo(f"wrote {len(trajectories)} trajectories to {out}")
    if show_metrics:
        _, metrics = score_predictions(read_submission(out), episodes, graphs, bbox_index, partial=True)
        _print_metrics(metrics)


def register(app: typer.Typer) -> None:
    app.command("score")(score)
    app.command("baseline")(baseline)
