import json

import pytest
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.env.datasets import load_episodes
from dvvln.env.errors import SubmissionError
from dvvln.env.graph import GraphStore
from dvvln.env.submission import read_submission, validate

GOOD = {
    "7_0": [["A", 0, 0], ["B", 0, 0], ["C", 0, 0], ["D", 0, 0]],
    "7_1": [["A", 0, 0], ["B", 0, 0]],
    "7_2": [["A", 0, 0]],
    "8_0": [["E", 0, 0], ["B", 0, 0], ["A", 0, 0]],
    "8_1": [["E", 0, 0]],
    "8_2": [["E", 0, 0], ["B", 0, 0]],
}


def _write(path, predictions):
    path.write_text(json.dumps([{"instr_id": k, "trajectory": v} for k, v in predictions.items()]))
    return path


def _score(line_world, preds, *extra):
    return CliRunner().invoke(app, [
        "score", "--connectivity", str(line_world / "matterport" / "connectivity"),
        "--annotations", str(line_world / "R2R" / "R2R_val_seen.json"), "--preds", str(preds), "--json", *extra,
    ])


def test_score_cli_json(line_world, tmp_path):
    result = _score(line_world, _write(tmp_path / "p.json", GOOD))
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)
    assert set("TL NE SR OSR SPL nDTW SDTW CLS episodes".split()) <= set(metrics)
    assert metrics["episodes"] == 6
    # 7_0 and 8_0 reach the goal; 7_1 stops at B, 4 m from D; 8_2 stops at B, 2 m from A: success
    assert metrics["SR"] == pytest.approx(50.0)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda p: p.update({"9_0": [["A", 0, 0]]}), "unknown instr_id"),
        (lambda p: p.pop("7_1"), "missing from the submission"),
        (lambda p: p.update({"7_1": [["A", 0, 0], ["Q", 0, 0]]}), "instr_id 7_1, step 1: unknown viewpoint Q"),
        (lambda p: p.update({"7_1": [["A", 0, 0], ["C", 0, 0]]}), "instr_id 7_1, step 1: move A -> C is not a graph edge"),
        (lambda p: p.update({"7_1": [["B", 0, 0]]}), "instr_id 7_1, step 0: trajectory starts at B"),
    ],
)
def test_strict_checks(line_world, tmp_path, mutate, message):
    predictions = json.loads(json.dumps(GOOD))
    mutate(predictions)
    result = _score(line_world, _write(tmp_path / "p.json", predictions))
    assert result.exit_code == 2
    assert message in result.output


def test_duplicate_ids(tmp_path):
    path = tmp_path / "dup.json"
    path.write_text(json.dumps([{"instr_id": "7_0", "trajectory": [["A", 0, 0]]}] * 2))
    with pytest.raises(SubmissionError, match="duplicate instr_id 7_0"):
        read_submission(path)


def test_partial_scoring(line_world, tmp_path):
    result = _score(line_world, _write(tmp_path / "p.json", {"7_0": GOOD["7_0"]}), "--partial")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["episodes"] == 1


def test_validate_api(line_world):
    episodes = load_episodes(line_world, "r2r", "val_seen")
    graphs = GraphStore(line_world / "matterport" / "connectivity")
    assert validate(GOOD, episodes, graphs) is None  # a valid submission passes
    some = {"7_0": GOOD["7_0"]}
    with pytest.raises(SubmissionError, match="5 episode\\(s\\) missing from the submission"):
        validate(some, episodes, graphs)
    assert validate(some, episodes, graphs, partial=True) is None
    with pytest.raises(SubmissionError, match="instr_id 7_0, step 3: move E -> C is not a graph edge"):
        validate({"7_0": [["A", 0, 0], ["B", 0, 0], ["E", 0, 0], ["C", 0, 0]]}, episodes, graphs, partial=True)
