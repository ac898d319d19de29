"""`dvvln world build` through the typer app."""

from __future__ import annotations

import json

import typer
from typer.testing import CliRunner

from dvvln.cli import world as world_cli


def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Test entry point."""

    world_cli.register(app)
    return app


def test_world_build_command_writes_a_world(tmp_path):
    out = tmp_path / "w"
    result = CliRunner().invoke(_app(), ["world", "build", "--out", str(out), "--seed", "5", "--size", "tiny",
                                         "--houses", "1", "--val-unseen-houses", "1", "--noise", "0.3"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 5 and manifest["noise"] == 0.3 and manifest["size"] == "tiny"
    assert len(manifest["splits"]["train"]["houses"]) == 1 and len(manifest["splits"]["val_unseen"]["houses"]) == 1
    assert "val_unseen" in result.output and str(out) in result.output
    # rebuilding in place replaces the world whole
    again = CliRunner().invoke(_app(), ["world", "build", "--out", str(out), "--seed", "6", "--size", "tiny",
                                        "--houses", "1", "--val-unseen-houses", "0"])
    assert again.exit_code == 0, again.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 6
    listed = (out / "matterport" / "connectivity" / "scans.txt").read_text().split()
    assert sorted(p.name.split("_")[0] for p in (out / "matterport" / "connectivity").glob("*_connectivity.json")) == listed


def test_world_build_rejects_bad_options(tmp_path):
    runner = CliRunner()
    bad_noise = runner.invoke(_app(), ["world", "build", "--out", str(tmp_path / "a"), "--noise", "2", "--size", "tiny"])
    assert bad_noise.exit_code == 2 and "noise" in bad_noise.output
    bad_size = runner.invoke(_app(), ["world", "build", "--out", str(tmp_path / "b"), "--size", "huge"])
    assert bad_size.exit_code == 2 and "size" in bad_size.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_world_help_texts():
    runner = CliRunner()
    top = runner.invoke(_app(), ["world", "--help"])
    assert top.exit_code == 0 and "build" in top.output
    helped = runner.invoke(_app(), ["world", "build", "--help"])
    assert helped.exit_code == 0
    for option in ("--out", "--seed", "--houses", "--val-unseen-houses", "--noise", "--size"):
        assert option in helped.output
