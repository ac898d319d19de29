"""Help that reads as written (brackets kept, no stray types, test knobs hidden,
choices listed from their registries) and tables that keep their columns in pipes."""

from __future__ import annotations

import typer
from typer.testing import CliRunner

from dvvln.agent.selectors import SELECTOR_NAMES
from dvvln.cli import app
from dvvln.cli.common import print_table
from dvvln.env.captions import CAPTION_LAYOUTS
from dvvln.eval.setup import ENTITY_EXTRACTORS


def _help(*command: str) -> str:
    result = CliRunner().invoke(app, [*command, "--help"])
    assert result.exit_code == 0, result.output
    return result.stdout


def _command_paths(command=None, path=()):
    command = command or typer.main.get_command(app)
    yield path
    for name, sub in getattr(command, "commands", {}).items():
        yield from _command_paths(sub, (*path, name))


def test_brackets_in_help_texts_show_as_written():
    assert "[[vp, heading, elevation], ...]" in " ".join(_help("score").split())
    assert "dvvln[vllm]" in _help("eval")


def test_no_command_shows_a_type_on_a_flag():
    paths = list(_command_paths())
    assert ("eval",) in paths and ("study", "verifiers") in paths
    for path in paths:
        text = _help(*path)
        assert "<bool>" not in text, path
        assert "--help" in text and "Show this message and exit." in text


def test_choices_come_from_their_registries():
    text = " ".join(_help("eval").split())
    assert f"--selector [{'|'.join(SELECTOR_NAMES)}]" in text
    assert f"--captions [{'|'.join(CAPTION_LAYOUTS)}]" in text
    assert f"--entities [{'|'.join(ENTITY_EXTRACTORS)}]" in text
    assert "--dataset [r2r|rxr|reverie]" in text


def test_test_only_knobs_are_hidden():
    text = _help("serve")
    assert "--fail-rate" not in text and "--fail-seed" not in text
    assert "--api-key-env" in text and "--batch-size" in text


def test_the_global_debug_option_is_documented():
    assert "--debug" in _help()


def test_tables_keep_their_columns_in_a_pipe(capsys):
    from rich.table import Table

    table = Table(title="wide")
    columns = [f"column number {i}" for i in range(12)]
    for column in columns:
        table.add_column(column)
    table.add_row(*[f"episode_{i}_with_a_long_id" for i in range(12)])
    print_table(table)
    out = capsys.readouterr().out
    assert "…" not in out and all(column in out for column in columns)
    assert max(len(line) for line in out.splitlines()) > 200
    narrow = Table()
    narrow.add_column("metric")
    narrow.add_row("SR")
    print_table(narrow)
    assert max(len(line) for line in capsys.readouterr().out.splitlines()) < 80
