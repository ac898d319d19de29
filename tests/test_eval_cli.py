"""`dvvln eval`, `ablate`, `sweep` and `report` end to end with a real (tiny, random) model."""

import json

import pytest
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.eval.backends import resolve_adapter
from dvvln.eval.experiments import ablate, ablation_markdown
from dvvln.eval.report import build_report
from dvvln.eval.setup import EvalSettings, load_eval_data
from tests.runner_helpers import rule_backend


@pytest.fixture(scope="module")
def tiny_model(tiny_llama):
    return tiny_llama  # tests/conftest.py


def _records(run_dir):
    """results.jsonl without the measured wall-clock cost (the only non-deterministic field)."""
    records = [json.loads(line) for line in (run_dir / "results.jsonl").read_text().splitlines()]
    for record in records:
        record.pop("cost")
    return records


def test_eval_command_with_a_real_tiny_model(line_world, tiny_model, tmp_path):
    out = tmp_path / "run"
    args = ["eval", "--data", str(line_world), "--split", "val_seen", "--selector", "dual", "--model", str(tiny_model),
            "--out", str(out), "--K", "2", "--P", "2", "--R", "1", "--limit", "1", "--max-new-tokens", "6", "--seed", "3"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 1 and metrics["decisions"] >= 1
    assert metrics["usage_this_process"]["calls"] >= 1
    assert metrics["config"]["avoid_revisits"] is False
    submission = json.loads((out / "submission.json").read_text())
    assert [s["instr_id"] for s in submission] == ["7_0"]
    # same seed, fresh directory: identical sampled texts and trajectories
    again_args = [str(tmp_path / "again") if a == str(out) else a for a in args]
    again = CliRunner().invoke(app, again_args)
    assert again.exit_code == 0, again.output
    assert (tmp_path / "again" / "submission.json").read_text() == (out / "submission.json").read_text()
    assert _records(tmp_path / "again") == _records(out)
    samples = [s for line in (out / "results.jsonl").read_text().splitlines() for st in json.loads(line)["steps"] for s in st["samples"]]
    assert len(set(samples)) > 1  # really sampled
    other_args = [a if a != "3" else "4" for a in again_args]
    other_args = [str(tmp_path / "other") if a == str(tmp_path / "again") else a for a in other_args]
    assert CliRunner().invoke(app, other_args).exit_code == 0
    assert _records(tmp_path / "other") != _records(out)
    # resuming a finished run does no new work and keeps the files
    before = (out / "results.jsonl").read_text()
    assert CliRunner().invoke(app, args).exit_code == 0
    assert (out / "results.jsonl").read_text() == before
    # the arithmetic is recorded, and --autocast chooses it
    from dvvln.llm.numerics import cpu_has_fast_bf16, cpu_kernel_family

    bf16 = f"{cpu_kernel_family()}:float32+bf16-autocast+fp32-scores"
    assert metrics["numerics"] == {(bf16 if cpu_has_fast_bf16() else f"{cpu_kernel_family()}:float32"): 1}
    forced = [str(tmp_path / "bf16") if a == str(out) else a for a in args] + ["--autocast", "on"]
    assert CliRunner().invoke(app, forced).exit_code == 0
    assert json.loads((tmp_path / "bf16" / "metrics.json").read_text())["numerics"] == {bf16: 1}
    avoiding = [str(tmp_path / "avoid") if a == str(out) else a for a in args] + ["--avoid-revisits"]
    assert CliRunner().invoke(app, avoiding).exit_code == 0
    assert json.loads((tmp_path / "avoid" / "metrics.json").read_text())["config"]["avoid_revisits"] is True
    variant = [str(tmp_path / "variant") if a == str(out) else a for a in args] + [
        "--mev-salience", "predicted", "--greedy-candidate"]
    assert CliRunner().invoke(app, variant).exit_code == 0
    config = json.loads((tmp_path / "variant" / "metrics.json").read_text())["config"]
    assert config["mev_salience"] == "predicted" and config["greedy_candidate"] is True
    assert metrics["config"]["mev_salience"] == "window" and metrics["config"]["greedy_candidate"] is False
    assert metrics["config"]["option_order"] is None  # a bare model: the default lettering, any accepted
    # the choice reaches the run's config (how it letters: test_observations, and below)
    straight = [str(tmp_path / "straight") if a == str(out) else a for a in args] + ["--option-order", "straight-first"]
    assert CliRunner().invoke(app, straight).exit_code == 0
    assert json.loads((tmp_path / "straight" / "metrics.json").read_text())["config"]["option_order"] == "straight-first"
    wrong = CliRunner().invoke(app, args[:-2] + ["--seed", "3", "--option-order", "nearest"])
    assert wrong.exit_code == 2 and "unknown option order 'nearest'" in wrong.output
    wrong = CliRunner().invoke(app, args[:-2] + ["--seed", "3", "--mev-salience", "nearest"])
    assert wrong.exit_code == 2 and "unknown MEV salience 'nearest'" in wrong.output
    served = CliRunner().invoke(app, args[:-2] + ["--backend", "openai", "--autocast", "off"])
    assert served.exit_code == 2 and "--autocast applies to --backend hf" in served.output


def test_unknown_adapter_is_clear():
    with pytest.raises(FileNotFoundError, match="neither a directory nor a shipped adapter"):
        resolve_adapter("no-such-adapter")
    assert resolve_adapter("none") is None


def test_evaluation_letters_options_the_way_the_adapter_was_trained(line_world, tmp_path):
    import shutil

    from dvvln.cli.options import settings_from

    assert settings_from({"backend": {"adapter": "world"}}).option_order == "left-to-right"  # records none
    assert settings_from({"backend": {"adapter": "none"}}).option_order is None
    trained = tmp_path / "straight-adapter"
    shutil.copytree(resolve_adapter("world"), trained)
    config = json.loads((trained / "adapter_config.json").read_text())
    (trained / "adapter_config.json").write_text(json.dumps(dict(config, option_order="straight-first")))
    settings = settings_from({"backend": {"adapter": str(trained)}})
    assert settings.option_order == "straight-first"
    assert settings_from({"backend": {"adapter": str(trained)}, "option_order": "left-to-right"}).option_order == "left-to-right"
    data = load_eval_data(line_world, settings)
    assert data.observer.order == "straight-first"
    graph = data.graphs.get("scanA")
    # at B facing east: E ahead comes first, then the left turn to C, then the right turn to A
    assert [o.viewpoint for o in data.observer.observe(graph, "B", 1.5707963).options] == [None, "E", "C", "A"]


def test_a_world_folder_does_not_shadow_the_shipped_adapter(tmp_path, monkeypatch):
    (tmp_path / "world").mkdir()
    monkeypatch.chdir(tmp_path)
    resolved = resolve_adapter("world")
    assert resolved is not None and (resolved / "adapter_config.json").is_file()
    (tmp_path / "plain").mkdir()
    with pytest.raises(FileNotFoundError, match="not an adapter directory"):
        resolve_adapter(str(tmp_path / "plain"))


def test_ablation_table_and_report(line_world, tmp_path):
    settings = EvalSettings(split="val_seen", K=4, P=2, R=1)
    data = load_eval_data(line_world, settings)
    rows = ablate(rule_backend(), data, settings, tmp_path / "abl", modes=["greedy", "vote", "dual", "dual-ev"])
    assert [r["mode"] for r in rows] == ["greedy", "vote", "dual", "dual-ev"]
    assert rows[2]["relative_cost"]["backend_calls"] >= 1.0
    table = ablation_markdown(rows)
    assert table.split("\n\n")[0].count("\n") == 1 + 4 and "| dual |" in table
    # paired margins: the mean of per-episode differences, inside its own interval
    for row in rows[1:]:
        value, low, high = row["paired"]["SR_minus_greedy"]
        assert low <= value <= high
        assert value == pytest.approx(row["SR"] - rows[0]["SR"], abs=0.01)
        assert f"{row['mode']} SR - greedy: " in table
    assert "SR_minus_greedy" not in rows[0]["paired"]
    assert "SR_minus_vote" not in rows[0]["paired"]  # the mirror of vote - greedy is not listed again
    assert "SR_minus_vote" in rows[2]["paired"]
    assert json.loads((tmp_path / "abl" / "ablation.json").read_text())["rows"][0]["mode"] == "greedy"
    page = build_report(tmp_path / "abl").read_text()
    assert "Trace viewer" in page and "data:image/png;base64" in page
    for mode in ("greedy", "vote", "dual", "dual-ev"):
        assert f"<th>{mode}</th>" in page
    assert '"candidates"' in page  # the embedded traces
    # the decisions on the reference path, in the table and on the page
    for row in rows:
        o = row["on_reference_path"]
        assert o["decisions"] > 0 and f"- {row['mode']}: the expert's action in {o['chose_expert']:.1f}% of" in table
        assert (o["verified"] > 0) == (row["mode"] != "greedy")  # greedy samples once: nothing to choose between
        assert sum(b["decisions"] for b in o["by_path_position"].values()) == o["decisions"]
        first = o["by_path_position"]["0"]  # every episode decides once at its start
        assert f"0: {first['chose_expert']:.0f}% of {first['decisions']}" in table
        forward = o["forward_rule"]
        assert f"{forward['forward_chose_expert']:.1f}% for the instruction-free forward rule" in table
    vote = rows[1]["on_reference_path"]  # vote executes the most-voted candidate by definition
    assert vote["verified_overrode_vote"] == 0 and vote["verified_chose_expert"] == vote["verified_top_voted_expert"]
    assert "Decisions on the reference path" in page and "most-voted is expert" in page
    assert "by position on the path</th>" in page and "agent vs forward rule</th>" in page


def test_report_command_errors_clearly(tmp_path):
    result = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 2 and "no run" in result.output


def test_sweep_over_the_temperature_with_a_real_tiny_model(line_world, tiny_model, tmp_path):
    from dvvln.eval.experiments import sweep
    from dvvln.llm.hf import HFBackend

    settings = EvalSettings(split="val_seen", K=4, P=1, R=1, limit=1, max_new_tokens=8, seed=2)
    data = load_eval_data(line_world, settings)
    backend = HFBackend(tiny_model, device="cpu", dtype="fp32", autocast=False)
    result = sweep(backend, data, settings, tmp_path / "sw", ks=[], ps=[], temperatures=[0.05, 3.0], selector="vote")
    assert result["K"] == [] and result["P"] == []
    assert [p["temperature"] for p in result["temperature"]] == [0.05, 3.0]
    distinct = {}
    for temperature in (0.05, 3.0):
        run = tmp_path / "sw" / f"T{temperature}"
        assert json.loads((run / "metrics.json").read_text())["config"]["temperature"] == temperature
        steps = [st for r in _records(run) for st in r["steps"]]
        distinct[temperature] = sum(len(set(st["samples"])) for st in steps) / len(steps)
    # a near-zero temperature makes the K samples (almost) one text; a hot one spreads them
    assert distinct[0.05] < distinct[3.0]
    assert (tmp_path / "sw" / "sweep_temperature.png").is_file()
    assert not (tmp_path / "sw" / "sweep_K.png").exists()
    assert json.loads((tmp_path / "sw" / "sweep.json").read_text())["temperature"][1]["decisions"] >= 1


def test_sweep_command_rejects_a_malformed_axis(line_world, tmp_path):
    result = CliRunner().invoke(app, ["sweep", "--data", str(line_world), "--out", str(tmp_path / "s"),
                                      "--temperatures", "0.4,hot"])
    assert result.exit_code == 2 and "--temperatures" in result.output


def test_ablation_over_fewer_episodes_than_its_results_hold(line_world, tmp_path):
    settings = EvalSettings(split="val_seen", K=4, P=2, R=1)
    ablate(rule_backend(), load_eval_data(line_world, settings), settings, tmp_path / "abl", modes=["greedy", "vote"])
    fewer = EvalSettings(split="val_seen", K=4, P=2, R=1, limit=3)
    rows = ablate(rule_backend(), load_eval_data(line_world, fewer), fewer, tmp_path / "abl", modes=["greedy", "vote"])
    assert [r["episodes"] for r in rows] == [3, 3]
    value, low, high = rows[1]["paired"]["SR_minus_greedy"]
    assert value == pytest.approx(rows[1]["SR"] - rows[0]["SR"], abs=0.01) and low <= value <= high


def test_an_ablation_that_avoids_revisits_says_so(line_world, tmp_path):
    settings = EvalSettings(split="val_seen", K=2, P=2, R=1, avoid_revisits=True)
    data = load_eval_data(line_world, settings)
    ablate(rule_backend(), data, settings, tmp_path / "abl", modes=["greedy", "vote"])
    assert "(`--avoid-revisits`): not the paper's agent" in (tmp_path / "abl" / "ablation.md").read_text()
    assert "<code>--avoid-revisits</code>" in build_report(tmp_path / "abl").read_text()
    plain = EvalSettings(split="val_seen", K=2, P=2, R=1)
    ablate(rule_backend(), load_eval_data(line_world, plain), plain, tmp_path / "plain", modes=["greedy"])
    assert "avoid-revisits" not in (tmp_path / "plain" / "ablation.md").read_text()
    assert "avoid-revisits" not in build_report(tmp_path / "plain").read_text()


def test_an_ablation_names_its_agent_variants(line_world, tmp_path):
    settings = EvalSettings(split="val_seen", K=2, P=2, R=1, mev_salience="predicted", greedy_candidate=True)
    ablate(rule_backend(), load_eval_data(line_world, settings), settings, tmp_path / "abl", modes=["greedy", "mev"])
    table = (tmp_path / "abl" / "ablation.md").read_text()
    assert "`predicted` entities (`--mev-salience`)" in table and "(`--greedy-candidate`)" in table
    page = build_report(tmp_path / "abl").read_text()
    assert "MEV salience <code>predicted</code>" in page and "temperature-0 decode" in page
