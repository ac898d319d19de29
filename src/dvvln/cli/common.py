"""Options and helpers shared by command modules."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from dvvln.env.data_root import resolve_data_root

DataOption = typer.Option(
    None,
    "--data",
    help="Data root (default: $DVVLN_DATA, else ../shared/data when it exists).",
)


def data_root_or_exit(data: Optional[Path]) -> Path:
    try:
        return resolve_data_root(data)
    except FileNotFoundError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from error
