"""`dvvln model ...` and `dvvln caption` through typer's runner, on tiny models."""

from __future__ import annotations

import json

import pytest
import torch
import typer
from typer.testing import CliRunner

from dvvln.cli import model as model_cli
from dvvln.llm import normbias
from dvvln.llm.loading import load_causal_lm
from dvvln.llm.tiny import build_tiny_llama

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def app():
    application = typer.Typer()
    model_cli.register(application)
    return application


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_llama(tmp_path_factory.mktemp("tiny") / "model", seed=2)


def run(app, *args):
    return CliRunner().invoke(app, list(args))


def test_help_texts(app):
    for command in (["model", "--help"], ["model", "info", "--help"], ["model", "generate", "--help"],
                    ["model", "score", "--help"], ["model", "build-cache", "--help"], ["model", "average", "--help"], ["caption", "--help"]):
        result = run(app, *command)
        assert result.exit_code == 0, result.output
        assert "Usage" in result.output


def test_info_with_normbias_adapter(tmp_path, app, tiny_dir):
    model, _ = load_causal_lm(tiny_dir)
    normbias.apply(model)
    adapter = normbias.save(model, tmp_path / "adapter", base_model=str(tiny_dir))
    result = run(app, "model", "info", "--adapter", str(adapter), "--dtype", "fp32", "--device", "cpu", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["adapter_method"] == "normbias"
    assert data["adapter_base_model"] == str(tiny_dir)
    assert data["parameters"] > 0 and data["dtype"] == "float32"
    assert data["trainable_bias_norm_parameters"] > 0


def test_generate_and_score(app, tiny_dir):
    args = ["--model", str(tiny_dir), "--device", "cpu", "--dtype", "fp32"]
    result = run(app, "model", "generate", "--prompt", "Go", "--prompt", "Action:", "--n", "2",
                 "--temperature", "1.0", "--max-new-tokens", "5", "--seed", "3", "--json", *args)
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert [len(row) for row in data["texts"]] == [2, 2]
    assert data["usage"]["calls"] == 1
    again = json.loads(run(app, "model", "generate", "--prompt", "Go", "--prompt", "Action:", "--n", "2",
                           "--temperature", "1.0", "--max-new-tokens", "5", "--seed", "3", "--json", *args).output)
    assert again["texts"] == data["texts"]
    scored = run(app, "model", "score", "--prompt", "Answer:", "--option", " True", "--option", " False", *args)
    assert scored.exit_code == 0, scored.output
    probs = [float(line.split()[1]) for line in scored.output.strip().splitlines()]
    assert sum(probs) == pytest.approx(1.0, abs=1e-3)


def test_bad_model_is_a_clear_error(tmp_path, app):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "pytorch_model.bin").write_bytes(b"x")
    result = run(app, "model", "info", "--model", str(tmp_path))
    assert result.exit_code == 2
    assert "pickle" in result.output


def test_caption_command(tmp_path, app):
    import numpy as np
    from PIL import Image

    from dvvln.llm.vision import build_tiny_blip

    blip = build_tiny_blip(tmp_path / "blip")
    images = tmp_path / "views"
    images.mkdir()
    rng = np.random.default_rng(0)
    for ix in range(36):
        Image.fromarray(rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)).save(images / f"scanZ_vpQ_{ix}.png")
    out = tmp_path / "captions"
    result = run(app, "caption", "--images", str(images), "--model", str(blip), "--out", str(out),
                 "--max-new-tokens", "4", "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.strip().splitlines()[-1])["written"] == 1
    assert len(json.loads((out / "scanZ" / "vpQ" / "scanZ_vpQ.json").read_text())) == 36
    missing = run(app, "caption", "--images", str(tmp_path / "none"), "--model", str(blip), "--out", str(out))
    assert missing.exit_code == 2 and "does not exist" in missing.output


def test_model_average(app, tiny_dir, tmp_path):
    from dvvln.llm.tiny import randomize_normbias

    sources = []
    for seed in (0, 1):
        model, _ = load_causal_lm(tiny_dir)
        randomize_normbias(model, seed=seed)
        sources.append(str(normbias.save(model, tmp_path / f"a{seed}", base_model=str(tiny_dir))))
    result = run(app, "model", "average", "--adapter", sources[0], "--adapter", sources[1],
                 "--weight", "2", "--weight", "2", "--out", str(tmp_path / "soup"))
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "soup" / "adapter_config.json").read_text())
    assert [s["weight"] for s in config["averaged_from"]] == [0.5, 0.5]
    bad = run(app, "model", "average", "--adapter", sources[0], "--out", str(tmp_path / "one"))
    assert bad.exit_code != 0 and "at least two" in bad.output
    bad = run(app, "model", "average", "--adapter", sources[0], "--adapter", "none", "--out", str(tmp_path / "x"))
    assert bad.exit_code != 0 and "none" in bad.output
