"""Thin command-line front end: every command lives in its own module and registers
itself on the shared typer app, so layers stay independent.

Help is plain text (no rich markup, so brackets in help texts show as written). An
error is one line on stderr; ``dvvln --debug COMMAND ...`` (``--debug`` may also come
anywhere after the command) shows its traceback instead."""

from __future__ import annotations

import importlib
import sys

from dvvln.llm.threads import apply_thread_policy

apply_thread_policy()  # before anything imports torch

import typer  # noqa: E402

from dvvln.cli.common import DEBUG, one_line  # noqa: E402

app = typer.Typer(
    name="dvvln",
    help="DV-VLN: a language-only LLM navigator that verifies its own decisions.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
    pretty_exceptions_show_locals=False,
)

DEBUG_FLAG = "--debug"
DEBUG_HINT = f"(run again with {DEBUG_FLAG} for the traceback)"


@app.callback()
def _options(debug: bool = typer.Option(False, DEBUG_FLAG, help="Show the traceback of an error.")) -> None:
    DEBUG["on"] = debug


# Each module defines ``register(app)``. Add a module here to expose its commands.
COMMAND_MODULES = [
    "dvvln.cli.nav",
    "dvvln.cli.evaluate",
    "dvvln.cli.study",
    "dvvln.cli.world",
    "dvvln.cli.model",
    "dvvln.cli.train",
    "dvvln.cli.serve",
    "dvvln.cli.bundle",
]


def _register_all() -> None:
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(app)


_register_all()


def debug_first(args: list[str]) -> list[str]:
    """``args`` with a ``--debug`` given anywhere (before a ``--``) moved to the front,
    where the app's own option goes."""
    end = args.index("--") if "--" in args else len(args)
    if DEBUG_FLAG not in args[:end]:
        return list(args)
    return [DEBUG_FLAG] + [a for i, a in enumerate(args) if not (i < end and a == DEBUG_FLAG)]


def main() -> None:
    """The ``dvvln`` entry point: an unexpected error is one line (exit status 1)
    with a hint to run again with ``--debug``, which shows the traceback."""
    args = debug_first(sys.argv[1:])
    try:
        app(args=args, prog_name="dvvln")
    except Exception as error:  # noqa: BLE001 - the top-level handler
        if DEBUG["on"] or args[:1] == [DEBUG_FLAG]:
            raise
        typer.echo(f"error: {type(error).__name__}: {one_line(error)}", err=True)
        typer.echo(DEBUG_HINT, err=True)
        sys.exit(1)
