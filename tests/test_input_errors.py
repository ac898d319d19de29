"""Bad inputs are caught before any model loads, as one line naming the file, the
record and the field; nothing is written for a run that cannot start; ``--debug``
shows the traceback; ``score --json`` writes valid JSON."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dvvln.agent.selectors import SELECTOR_NAMES
from dvvln.cli import app, debug_first
from dvvln.world import WorldConfig, build_world

#: a model that does not exist: a command reaching the model load would fail on it instead
NO_MODEL = "/nonexistent/model-never-loaded"
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("input-errors") / "world"
    build_world(root, 0, WorldConfig.tiny())
    return root


def _val_seen(world: Path) -> list:
    return json.loads((world / "R2R" / "R2R_val_seen.json").read_text())


def _copy(world: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "world"
    shutil.copytree(world, copy)
    return copy


def _eval(world: Path, out: Path, *extra: str):
    args = ["eval", "--data", str(world), "--out", str(out), "--limit", "1", "--model", NO_MODEL, *extra]
    begin = time.perf_counter()
    result = CliRunner().invoke(app, args)
    return result, time.perf_counter() - begin


def _error_line(result) -> str:
    """The last line on stderr, where the error goes (after any status line)."""
    lines = result.stderr.strip().splitlines()
    return lines[-1] if lines else ""


def _one_line_error(result, expected: str) -> None:
    """Exit status 2, the message on one line of stderr, and no traceback."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()  # status lines ("loading data: ...") may come first
    assert lines[-1] == f"error: {expected}" and [line for line in lines if "error" in line] == lines[-1:], lines
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)


@pytest.mark.parametrize("extra, expected", [
    (["--K", "0"], "--K must be >= 1, got 0"),
    (["--P", "-1"], "--P must be >= 1, got -1"),
    (["--R", "0"], "--R must be >= 1, got 0"),
    (["--limit", "0"], "--limit must be >= 1, got 0"),
    (["--selector", "bogus"], f"unknown selector 'bogus': choose from {', '.join(SELECTOR_NAMES)}"),
    (["--captions", "bogus"], "unknown caption layout 'bogus': choose from navgpt-summarized, navgpt, navcot"),
    (["--entities", "bogus"], "unknown entity extractor 'bogus': use lexical, spacy, llm"),
    (["--dataset", "bogus"], "unknown dataset 'bogus': choose from r2r, rxr, reverie"),
    (["--backend", "bogus"], "unknown backend 'bogus': use hf, vllm or openai"),
    (["--device", "gpu0"], "unknown device 'gpu0': use auto, cpu, cuda, cuda:N or mps"),
    (["--dtype", "int3"], "unknown dtype 'int3' for --backend hf: choose from auto, fp32, bf16, fp16, float32, "
                          "bfloat16, float16"),
    (["--workers", "3"], "--workers applies only with --ray"),
])
def test_bad_option_values_fail_before_anything_loads(world, tmp_path, extra, expected):
    out = tmp_path / "run"
    result, seconds = _eval(world, out, *extra)
    _one_line_error(result, expected)
    assert seconds < 5 and not out.exists()  # no model loaded, nothing written


def test_the_option_values_checked_are_the_ones_that_run(world, tmp_path):
    # the data and settings checks pass, so the (missing) model is what fails
    result, _ = _eval(world, tmp_path / "run", "--K", "1", "--selector", "greedy")
    assert result.exit_code == 2 and NO_MODEL in result.stderr
    assert not (tmp_path / "run" / "results.jsonl").exists()


def test_a_scan_without_connectivity_names_the_annotation_record_and_field(world, tmp_path):
    records = _val_seen(world)
    records[1]["scan"] = "noscan"
    annotations = tmp_path / "R2R_val_seen.json"
    annotations.write_text(json.dumps(records))
    out = tmp_path / "run"
    result, seconds = _eval(world, out, "--annotations", str(annotations), "--limit", "100")
    connectivity = world / "matterport" / "connectivity" / "noscan_connectivity.json"
    _one_line_error(result, f"file {annotations}, record 1 (path_id {records[1]['path_id']}), field 'scan': "
                            f"scan 'noscan' has no connectivity file {connectivity}")
    assert seconds < 5 and not out.exists()
    # ablate and sweep check the same data first, and leave no result files either
    for command in (["ablate", "--modes", "greedy,vote"], ["sweep", "--Ks", "1", "--Ps", ""]):
        result = CliRunner().invoke(app, [*command, "--data", str(world), "--annotations", str(annotations),
                                          "--out", str(out), "--model", NO_MODEL])
        assert result.exit_code == 2 and "scan 'noscan' has no connectivity file" in result.stderr, result.output
        assert not out.exists()


def test_a_reference_path_off_the_graph_names_the_step(world, tmp_path):
    records = _val_seen(world)
    records[0]["path"][1] = "nowhere"
    annotations = tmp_path / "R2R_val_seen.json"
    annotations.write_text(json.dumps(records))
    result, _ = _eval(world, tmp_path / "run", "--annotations", str(annotations))
    scan = records[0]["scan"]
    connectivity = world / "matterport" / "connectivity" / f"{scan}_connectivity.json"
    _one_line_error(result, f"file {annotations}, record 0 (path_id {records[0]['path_id']}), field 'path[1]': "
                            f"viewpoint 'nowhere' is not in scan '{scan}' ({connectivity})")


def test_a_truncated_connectivity_file_is_one_line_naming_it(world, tmp_path):
    data = _copy(world, tmp_path)
    scan = _val_seen(data)[0]["scan"]
    file = data / "matterport" / "connectivity" / f"{scan}_connectivity.json"
    file.write_text(file.read_text()[:500])
    out = tmp_path / "run"
    result, seconds = _eval(data, out)
    assert result.exit_code == 2
    line = _error_line(result)
    assert "Traceback" not in result.output and line.startswith(f"error: file {file}: not valid JSON (")
    assert seconds < 5 and not out.exists()
    # the reference agents and the scorer check it the same way
    baseline = CliRunner().invoke(app, ["baseline", "--data", str(data), "--out", str(tmp_path / "b.json")])
    assert baseline.exit_code == 2 and _error_line(baseline).startswith(f"error: file {file}: not valid JSON (")
    assert not (tmp_path / "b.json").exists()


def test_a_connectivity_record_of_the_wrong_shape_names_the_field(world, tmp_path):
    data = _copy(world, tmp_path)
    scan = _val_seen(data)[0]["scan"]
    file = data / "matterport" / "connectivity" / f"{scan}_connectivity.json"
    records = json.loads(file.read_text())
    records[2]["unobstructed"] = None
    file.write_text(json.dumps(records))
    result, _ = _eval(data, tmp_path / "run")
    _one_line_error(result, f"file {file}, record {records[2]['image_id']}, field 'unobstructed': has a NoneType, "
                            f"expected a list of {len(records)}")


def test_malformed_caption_and_annotation_files_are_caught_first(world, tmp_path):
    data = _copy(world, tmp_path)
    scan = _val_seen(data)[0]["scan"]
    captions = data / "NavGPT" / "observations_list_summarized" / f"{scan}.json"
    captions.write_text(captions.read_text()[:200])
    out = tmp_path / "run"
    result, _ = _eval(data, out)
    assert result.exit_code == 2 and _error_line(result).startswith(f"error: file {captions}: not valid JSON (")
    assert not out.exists()
    viewpoint, sectors = next(iter(json.loads((world / captions.relative_to(data)).read_text()).items()))
    captions.write_text(json.dumps({viewpoint: sectors[:3]}))
    result, _ = _eval(data, out)
    _one_line_error(result, f"file {captions}, record {viewpoint}: expected 8 sector captions")
    annotations = data / "R2R" / "R2R_val_seen.json"
    annotations.write_text("[{")
    result, _ = _eval(data, out)
    assert result.exit_code == 2 and _error_line(result).startswith(f"error: file {annotations}: not valid JSON (")
    assert not out.exists()


def test_score_json_is_valid_and_says_when_there_are_no_episodes(world, tmp_path):
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    args = ["score", "--connectivity", str(world / "matterport" / "connectivity"),
            "--annotations", str(world / "R2R" / "R2R_val_seen.json"), "--preds", str(empty), "--partial"]
    result = CliRunner().invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)  # strict: NaN would not parse as the JSON standard has it
    assert "NaN" not in result.stdout and metrics["episodes"] == 0 and metrics["SR"] is None
    assert metrics["steps"] is None
    assert "the submission has no episodes" in result.stderr
    table = CliRunner().invoke(app, args)
    assert table.exit_code == 0 and "nan" not in table.stdout.lower() and "no episodes" in table.stderr
    # without --partial an empty submission misses every episode
    strict = CliRunner().invoke(app, args[:-1])
    assert strict.exit_code == 2 and "missing from the submission" in strict.stderr


def test_score_checks_the_scans_it_scores(world, tmp_path):
    submission = tmp_path / "preds.json"
    baseline = CliRunner().invoke(app, ["baseline", "--data", str(world), "--out", str(submission), "--no-score"])
    assert baseline.exit_code == 0, baseline.output
    connectivity = tmp_path / "connectivity"
    shutil.copytree(world / "matterport" / "connectivity", connectivity)
    scan = _val_seen(world)[0]["scan"]
    (connectivity / f"{scan}_connectivity.json").unlink()
    annotations = world / "R2R" / "R2R_val_seen.json"
    result = CliRunner().invoke(app, ["score", "--connectivity", str(connectivity), "--annotations", str(annotations),
                                      "--preds", str(submission), "--json"])
    assert result.exit_code == 2
    assert _error_line(result).startswith(f"error: file {annotations}, record 0 (path_id {_val_seen(world)[0]['path_id']}), "
                                    f"field 'scan': scan '{scan}' has no connectivity file")


def test_baseline_checks_its_options_first(world, tmp_path):
    result = CliRunner().invoke(app, ["baseline", "--data", str(world), "--out", str(tmp_path / "b.json"),
                                      "--agent", "bogus"])
    _one_line_error(result, "unknown reference agent 'bogus': choose from oracle, random, heuristic, cue")
    result = CliRunner().invoke(app, ["baseline", "--data", str(world), "--out", str(tmp_path / "b.json"),
                                      "--captions", "bogus"])
    assert result.exit_code == 2 and "unknown caption layout 'bogus'" in result.stderr
    assert not (tmp_path / "b.json").exists()


def test_test_knobs_and_sampling_options_are_checked_before_a_model_loads():
    served = CliRunner().invoke(app, ["serve", "--fail-rate", "2", "--model", NO_MODEL])
    _one_line_error(served, "--fail-rate must be in [0, 1), got 2.0")
    generated = CliRunner().invoke(app, ["model", "generate", "--prompt", "x", "--n", "0", "--model", NO_MODEL])
    _one_line_error(generated, "--n must be >= 1, got 0")
    autocast = CliRunner().invoke(app, ["model", "generate", "--prompt", "x", "--autocast", "maybe",
                                        "--model", NO_MODEL])
    _one_line_error(autocast, "--autocast must be auto, on or off, not 'maybe'")


# -- the entry point: one line for an unexpected error, --debug for its traceback ------------------

def _dvvln(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), COLUMNS="100")
    return subprocess.run([sys.executable, "-m", "dvvln", *args], capture_output=True, text=True, env=env,
                          timeout=120, cwd=ROOT)


def test_debug_shows_the_traceback_of_a_bad_input(world, tmp_path):
    out = tmp_path / "run"
    args = ["eval", "--data", str(world), "--out", str(out), "--K", "0", "--model", NO_MODEL]
    plain = _dvvln(*args)
    assert plain.returncode == 2 and plain.stderr == "error: --K must be >= 1, got 0\n"
    for debugged in (["--debug", *args], [*args, "--debug"]):
        shown = _dvvln(*debugged)
        assert shown.returncode == 1
        assert "Traceback" in shown.stderr and "ValueError" in shown.stderr and "--K must be >= 1" in shown.stderr
    assert not out.exists()


def test_an_unexpected_error_is_one_line_with_a_hint(world, tmp_path):
    args = ["score", "--connectivity", str(world / "matterport" / "connectivity"),
            "--annotations", str(world / "R2R" / "R2R_val_seen.json"), "--preds", str(tmp_path), "--partial"]
    plain = _dvvln(*args)
    assert plain.returncode == 1, plain.stderr
    assert plain.stderr.splitlines() == [f"error: IsADirectoryError: [Errno 21] Is a directory: '{tmp_path}'",
                                         "(run again with --debug for the traceback)"]
    shown = _dvvln("--debug", *args)
    assert shown.returncode == 1 and "Traceback" in shown.stderr and "IsADirectoryError" in shown.stderr


def test_debug_moves_to_the_front_but_not_past_a_double_dash():
    assert debug_first(["eval", "--K", "2", "--debug"]) == ["--debug", "eval", "--K", "2"]
    assert debug_first(["eval", "--", "--debug"]) == ["eval", "--", "--debug"]
    assert debug_first(["eval"]) == ["eval"]
