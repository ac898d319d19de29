"""`dvvln labels` and `dvvln train` end to end on a hand-built world and a tiny model."""

from __future__ import annotations

import json

import pytest
import torch
import typer
from typer.testing import CliRunner

from dvvln.cli.train import register
from dvvln.llm.tiny import build_tiny_llama

from tests.test_train_labels import caption_world  # noqa: F401  (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture
def app() -> typer.Typer:
    app = typer.Typer()
    register(app)
    return app


def test_labels_then_train(app, caption_world, tmp_path):  # noqa: F811
    runner = CliRunner()
    labels = tmp_path / "labels.jsonl"
    result = runner.invoke(app, ["labels", "--data", str(caption_world), "--split", "train", "--out", str(labels),
                                 "--matcher", "lexical", "--verifier"])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in labels.read_text().splitlines()]
    assert {r["task"] for r in records} == {"pred", "vm", "act", "cot", "tfv", "mev"}
    assert "wrote" in result.output and '"steps": 7' in result.output

    model = build_tiny_llama(tmp_path / "model", seed=1)
    out = tmp_path / "run"
    args = ["train", "--train", str(labels), "--val", str(labels), "--model", str(model), "--out", str(out),
            "--stage", "both", "--steps", "2", "--no-progress"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "trainable parameters: 672" in result.output
    adapter = out / "finetune" / "adapter"
    assert (adapter / "adapter.safetensors").is_file()
    config = json.loads((adapter / "adapter_config.json").read_text())
    assert config["init"] == str(out / "pretrain" / "adapter") and config["task"] == "cot"
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "--resume" in again.output
    # over --max-resident-gb the run stops at its first checkpoint with exit code 75; --resume finishes it
    limited = tmp_path / "limited"
    args = ["train", "--train", str(labels), "--model", str(model), "--out", str(limited), "--steps", "2",
            "--save-every", "1", "--no-progress"]
    stopped = runner.invoke(app, args + ["--max-resident-gb", "0.001"])
    assert stopped.exit_code == 75 and "--resume" in stopped.output
    assert not (limited / "adapter").exists()
    finished = runner.invoke(app, args + ["--resume"])
    assert finished.exit_code == 0 and (limited / "adapter" / "adapter.safetensors").is_file()
    # --decision-weight reaches the trainer's config (packed, on CoT and TFV records)
    weighted = tmp_path / "weighted"
    result = runner.invoke(app, ["train", "--train", str(labels), "--model", str(model), "--out", str(weighted),
                                 "--tasks", "cot,tfv", "--packing", "--steps", "1", "--decision-weight", "3",
                                 "--no-progress"])
    assert result.exit_code == 0, result.output
    assert json.loads((weighted / "train_config.json").read_text())["decision_weight"] == 3.0


def test_bad_records_and_options_give_clear_errors(app, tmp_path):
    runner = CliRunner()
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"task": "cot", "prompt": "x"}) + "\n")
    model = build_tiny_llama(tmp_path / "model")
    result = runner.invoke(app, ["train", "--train", str(bad), "--model", str(model), "--out", str(tmp_path / "r")])
    assert result.exit_code == 2
    assert "bad.jsonl" in result.output and "line 1" in result.output and "'target'" in result.output
    result = runner.invoke(app, ["train", "--train", str(bad), "--model", str(model), "--out", str(tmp_path / "r"),
                                 "--method", "adapters"])
    assert result.exit_code == 2 and "unknown method" in result.output


def test_every_command_has_help(app):
    runner = CliRunner()
    for command in ("labels", "train"):
        result = runner.invoke(app, [command, "--help"])
        assert result.exit_code == 0 and "--out" in result.output


def test_val_accuracy_refuses_labels_without_the_forward_field_before_training(app, tmp_path):
    runner = CliRunner()
    old = tmp_path / "old.jsonl"
    old.write_text(json.dumps({"task": "cot", "prompt": "Output:", "target": " Action: B.", "gt_letter": "B",
                               "n_options": 2, "episode_id": "1", "step": 0}) + "\n")
    out = tmp_path / "r"
    result = runner.invoke(app, ["train", "--train", str(old), "--val", str(old), "--val-accuracy", "5",
                                 "--model", str(tmp_path / "no-model"), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert "'forward' field" in result.output and "dvvln labels" in result.output
    assert not out.exists()  # refused before any training


def _cot_records(path):
    from dvvln.agent import prompts
    from dvvln.train.labels import write_jsonl

    options = prompts.letter_options(["stop", "go forward to a sofa", "turn left to a door"])
    write_jsonl([dict(task="cot", episode_id=str(i), step=0,
                      prompt=prompts.build_task_prompt("cot", f"Walk to the sofa {i}.", options, []),
                      target=prompts.task_target("cot", "sofa", "B")) for i in range(6)], path)
    return path


def test_restart_finishes_a_memory_limited_run_in_one_command(tmp_path):
    """`--restart`: each --max-resident-gb stop goes on in a fresh process (a real
    re-exec of `python -m dvvln train ... --resume`), and the run ends with the weights
    of an uninterrupted one."""
    import subprocess
    import sys

    from safetensors.torch import load_file

    labels = _cot_records(tmp_path / "cot.jsonl")
    model = build_tiny_llama(tmp_path / "model", seed=1)
    base = [sys.executable, "-m", "dvvln", "train", "--train", str(labels), "--model", str(model), "--steps", "3",
            "--save-every", "1", "--batch-tokens", "256", "--threads", "1", "--no-progress"]
    limited = subprocess.run(base + ["--out", str(tmp_path / "limited"), "--max-resident-gb", "0.001", "--restart"],
                             capture_output=True, text=True, timeout=600)
    assert limited.returncode == 0, limited.stderr
    assert limited.stderr.count("going on in a fresh process") == 2  # after steps 1 and 2, never after the last
    whole = subprocess.run(base + ["--out", str(tmp_path / "whole")], capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr
    a = load_file(str(tmp_path / "limited" / "adapter" / "adapter.safetensors"))
    b = load_file(str(tmp_path / "whole" / "adapter" / "adapter.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    meta = json.loads((tmp_path / "limited" / "adapter" / "adapter_config.json").read_text())
    assert len(meta["commands"]) == 3 and all(c.endswith("--resume") for c in meta["commands"][1:])


def test_restart_needs_a_memory_limit(app, tmp_path):
    labels = _cot_records(tmp_path / "cot.jsonl")
    result = CliRunner().invoke(app, ["train", "--train", str(labels), "--out", str(tmp_path / "r"), "--restart"])
    assert result.exit_code == 2 and "--max-resident-gb" in result.output
