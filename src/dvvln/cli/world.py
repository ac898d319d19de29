"""`dvvln world build`: write a synthetic world in the real data layout (no download)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

world_app = typer.Typer(
    help="The embedded synthetic world: procedural houses written in the real data layout.",
    no_args_is_help=True,
)


@world_app.command("build")
def build(
    out: Path = typer.Option(..., "--out", help="Directory to write the world into (use it as --data)."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random draw; the same seed gives identical files."),
    houses: Optional[int] = typer.Option(None, "--houses", help="Training houses (train and val_seen episodes)."),
    val_unseen_houses: Optional[int] = typer.Option(None, "--val-unseen-houses", help="Held-out houses (val_unseen)."),
    noise: Optional[float] = typer.Option(None, "--noise", help="Captioner noise in [0, 1] (default 0.2)."),
    size: str = typer.Option("default", "--size", help="Preset: tiny (3 houses, ~1 s) or default (70 houses, <1 min)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress on stderr (errors and the summary still print)."),
) -> None:
    """Generate houses, captions, object boxes and R2R/REVERIE/RxR episodes, then write DIR/manifest.json."""
    from dvvln.world.build import WorldConfig, build_world, with_overrides

    try:
        config = with_overrides(WorldConfig.preset(size), houses=houses, val_unseen_houses=val_unseen_houses,
                                noise=noise)
        config.validate()
    except ValueError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error
    from dvvln.cli.evaluate import running

    started = time.perf_counter()
    try:
        with running(out, quiet, keeps=False) as job, \
                job.report.task("world", config.houses + config.val_unseen_houses, unit="houses") as task:
            manifest = build_world(out, seed, config, on_house=lambda done, total: task.advance())
    except (ValueError, FileExistsError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error
    elapsed = time.perf_counter() - started
    for split, counts in manifest["splits"].items():
        typer.echo(f"{split:>10}: {len(counts['houses'])} houses, {counts['r2r_instructions']} R2R, "
                   f"{counts['reverie_instructions']} REVERIE, {counts['rxr_instructions']} RxR instructions")
    typer.echo(f"wrote {manifest['totals']['viewpoints']} viewpoints in {len(manifest['scans'])} houses to {out} "
               f"in {elapsed:.1f} s (seed {seed}, noise {manifest['noise']})")


def register(app: typer.Typer) -> None:
    app.add_typer(world_app, name="world")
