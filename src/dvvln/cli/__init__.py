"""Thin command-line front end: every command lives in its own module and registers
itself on the shared typer app, so layers stay independent."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="dvvln",
    help="DV-VLN: a language-only LLM navigator that verifies its own decisions.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)

# Each module defines ``register(app)``. Add a module here to expose its commands.
COMMAND_MODULES = [
    "dvvln.cli.nav",
    "dvvln.cli.evaluate",
    "dvvln.cli.study",
    "dvvln.cli.world",
    "dvvln.cli.model",
    "dvvln.cli.train",
    "dvvln.cli.serve",
]


def _register_all() -> None:
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(app)


_register_all()


def main() -> None:
    app()
