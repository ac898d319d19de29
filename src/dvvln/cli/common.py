"""Helpers every command module uses: clean errors (:func:`fail`), the data root,
tables, comma-separated option values, the resume exit code and the resumed re-exec.
The shared evaluation options live in :mod:`dvvln.cli.options`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, NoReturn, Optional

import typer

from dvvln.env.data_root import resolve_data_root

DATA_HELP = "Data root (default: $DVVLN_DATA, else ../shared/data when it exists)."
DataOption = typer.Option(None, "--data", help=DATA_HELP)

#: set by ``dvvln --debug``: errors raise, so their traceback shows
DEBUG = {"on": False}


def choices(names: Iterable[str]) -> str:
    """The help placeholder of an option taking one of ``names``: ``[a|b|c]``."""
    return "[" + "|".join(names) + "]"


EXIT_RESUME = 75
"""The exit code of a run that stopped at a point it resumes from (EX_TEMPFAIL): `dvvln
train` over --max-resident-gb (rerun with --resume), an evaluation at its token or cost
budget (rerun with a higher one)."""


def exec_resumed() -> NoReturn:
    """Replace this process with a fresh one running the same command with ``--resume``
    (``dvvln train --restart``): the new process starts at a fresh process's size, the
    environment (``LD_PRELOAD`` and the like) carried over."""
    import os
    import sys

    args = sys.argv[1:]
    if "--resume" not in args:
        args.append("--resume")
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, [sys.executable, "-m", "dvvln", *args])


def fail(message: object) -> NoReturn:
    """A clean one-line error and exit status 2; with ``--debug`` an exception
    ``message`` is raised instead, so its traceback shows."""
    if DEBUG["on"] and isinstance(message, BaseException):
        raise message
    typer.echo(f"error: {one_line(message)}", err=True)
    raise typer.Exit(2)


def one_line(message: object) -> str:
    """``message`` as one line (an exception with no text: its type)."""
    text = " ".join(str(message).split())
    if not text and isinstance(message, BaseException):
        return type(message).__name__
    return text


def print_table(table) -> None:
    """Print a rich table on stdout: as wide as the terminal, or, written to a file or
    a pipe, as wide as the table needs (never squeezed to 80 columns)."""
    from rich.console import Console
    from rich.measure import Measurement

    console = Console()
    if not console.is_terminal:
        wide = Console(width=100_000)
        width = Measurement.get(wide, wide.options, table).maximum
        console = Console(width=max(width, 80))
    console.print(table)


def data_root_or_exit(data: Optional[Path]) -> Path:
    try:
        return resolve_data_root(data)
    except FileNotFoundError as error:
        fail(error)


def number_list(text: str, kind, option: str) -> list:
    """A comma-separated option ("" is an empty list), with an error that names the option."""
    try:
        return [kind(part) for part in str(text).split(",") if part.strip()]
    except ValueError:
        fail(f"{option}: {text!r} is not a comma-separated list of numbers")


__all__ = ["DataOption", "DATA_HELP", "DEBUG", "EXIT_RESUME", "choices", "data_root_or_exit", "fail", "one_line",
           "print_table", "number_list"]
