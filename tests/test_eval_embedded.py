"""End to end with the real embedded SmolLM2 and the shipped world adapter on a tiny world."""

import json

import pytest
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.eval.backends import shipped_adapters

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from dvvln.world import WorldConfig, build_world

    root = tmp_path_factory.mktemp("tinyworld") / "world"
    build_world(root, 0, WorldConfig.tiny())
    return root


def test_world_adapter_is_shipped():
    assert "world" in shipped_adapters()


def test_eval_with_embedded_model_and_world_adapter(tiny_world, tmp_path):
    out = tmp_path / "dual"
    result = CliRunner().invoke(app, [
        "eval", "--data", str(tiny_world), "--split", "val_unseen", "--selector", "dual", "--adapter", "world",
        "--out", str(out), "--limit", "2", "--K", "2", "--P", "2", "--R", "1", "--seed", "0", "--threads", "2",
    ])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 2
    # the adapter has learned the output format: most samples parse
    counts = metrics["navigator_counts"]
    assert counts.get("samples_unparsable", 0) <= 0.25 * counts["samples"]
    record = json.loads((out / "results.jsonl").read_text().splitlines()[0])
    assert record["steps"][0]["samples"][0].strip().startswith("Prediction:")
    assert json.loads((out / "submission.json").read_text())[0]["trajectory"][0][0]


@pytest.mark.realdata
def test_r2r_adapter_navigates_real_r2r(real_data, tmp_path):
    """The shipped r2r adapter on real R2R val_seen: its prompts carry no example and
    its options are lettered straight-first (as in training), every sample parses,
    and the run writes its files."""
    assert "r2r" in shipped_adapters()
    out = tmp_path / "greedy"
    result = CliRunner().invoke(app, [
        "eval", "--data", str(real_data), "--split", "val_seen", "--selector", "greedy", "--adapter", "r2r",
        "--out", str(out), "--limit", "2", "--seed", "0", "--threads", "2",
    ])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 2
    assert metrics["navigator_counts"].get("samples_unparsable", 0) == 0
    assert metrics["config"]["in_context_example"] is None  # resolved from the adapter: no example
    assert metrics["config"]["option_order"] == "straight-first"  # resolved from the adapter's config
    record = json.loads((out / "results.jsonl").read_text().splitlines()[0])
    assert record["steps"][0]["samples"][0].strip().startswith("Prediction:")
    # lettered as it was trained: B is always the smallest turn, the forward rule's pick
    steps = [s for line in (out / "results.jsonl").read_text().splitlines() for s in json.loads(line)["steps"]]
    assert all(s["forward"] == "B" for s in steps if len(s["options"]) > 1)


def test_demo_command_runs_the_ablation_and_writes_the_report(tmp_path):
    """`dvvln demo`, the README's first command, on a smaller slice: it builds its
    world, loads the embedded model with the world adapter, prints the table and
    writes the report; a second run reuses the world and the finished episodes."""
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--episodes", "1", "--modes", "greedy,dual", "--threads", "2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "building a synthetic world" in result.output and "synthetic world val_unseen: 1 episodes" in result.output
    assert (out / "world" / "manifest.json").is_file() and (out / "ablation" / "report.html").is_file()
    rows = {r["mode"]: r for r in json.loads((out / "ablation" / "ablation.json").read_text())["rows"]}
    assert set(rows) == {"greedy", "dual"} and all(r["episodes"] == 1 for r in rows.values())
    before = (out / "ablation" / "dual" / "results.jsonl").read_text()
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.output
    assert "building a synthetic world" not in again.output
    assert (out / "ablation" / "dual" / "results.jsonl").read_text() == before


def test_verifier_study_with_the_embedded_model_reaches_its_ceiling(tiny_world, tmp_path):
    """dvvln study verifiers end to end: the real navigator samples the candidates, the
    controlled dual at q = 1 executes a teacher action wherever one was a candidate,
    and a rerun resumes every row without sampling again."""
    out = tmp_path / "study"
    args = ["study", "verifiers", "--data", str(tiny_world), "--split", "val_unseen", "--adapter", "world",
            "--qualities", "0.5,1.0", "--selectors", "dual", "--model-selectors", "", "--limit", "3",
            "--temperature", "0.7", "--out", str(out), "--threads", "2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    study = json.loads((out / "study.json").read_text())
    assert [r["name"] for r in study["rows"]] == ["greedy", "vote", "dual-oracle1", "dual-oracle0.5"]
    steps = [s for line in (out / "dual-oracle1" / "results.jsonl").read_text().splitlines()
             for s in json.loads(line)["steps"]]
    verified = [s for s in steps if s["verified"]]
    assert verified, "no step had disagreeing candidates at temperature 0.7"
    for step in verified:
        if any(c["letter"] in step["teacher"] for c in step["candidates"]):
            assert step["choice"] in step["teacher"]
    assert (out / "study.png").is_file() and "Ceiling" in (out / "study.md").read_text()
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and "0 misses" in again.output
