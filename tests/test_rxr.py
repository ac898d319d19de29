"""RxR-English: guide files written by the synthetic world (plain and gzipped), the
English filter, the 20-decision limit, and nDTW/SDTW first in the ablation table."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.cli.evaluate import _print_rows
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.datasets import MAX_STEPS, RXR_ENGLISH, load_episodes, load_rxr
from dvvln.env.graph import GraphStore
from dvvln.env.nav_env import NavEnv
from dvvln.env.observations import ObservationBuilder
from dvvln.env.submission import score_predictions
from dvvln.world import WorldConfig, build_world
from dvvln.world.episodes import RXR_GUIDE_FIELDS, write_rxr_guide


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rxr-world") / "tiny"
    build_world(root, 0, WorldConfig.tiny())
    return root


def guide_records(path: Path) -> list[dict]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as handle:
        return [json.loads(line) for line in handle if line.strip()]


def test_world_writes_rxr_guide_files_that_load_in_english(world, tmp_path):
    for split in ("train", "val_seen", "val_unseen"):
        path = world / "RxR" / f"rxr_{split}_guide.jsonl"
        records = guide_records(path)  # the tiny world has none in val_seen
        assert all(set(RXR_GUIDE_FIELDS) <= set(r) for r in records)
        english = [r for r in records if r["language"] in RXR_ENGLISH]
        episodes = load_rxr(path)
        assert [e.episode_id for e in episodes] == [f"{r['path_id']}_{r['instruction_id']}" for r in english]
        assert all(e.dataset == "rxr" and e.max_steps == MAX_STEPS["rxr"] == 20 for e in episodes)
        # the gzipped form the official files come in: same episodes, same bytes each time
        packed = tmp_path / split / "RxR" / f"rxr_{split}_guide.jsonl.gz"
        write_rxr_guide(packed, records)
        first = packed.read_bytes()
        write_rxr_guide(packed, records)
        assert packed.read_bytes() == first
        assert [e.to_dict() for e in load_rxr(packed)] == [e.to_dict() for e in episodes]
        assert len(load_rxr(packed, languages=None)) == len(records)
    languages = {r["language"] for s in ("train", "val_seen", "val_unseen")
                 for r in guide_records(world / "RxR" / f"rxr_{s}_guide.jsonl")}
    assert "hi-IN" in languages and "en-US" in languages  # the filter keeps some and drops some


def test_the_data_root_finds_the_gzipped_guide(world, tmp_path):
    root = tmp_path / "root"
    records = guide_records(world / "RxR" / "rxr_val_unseen_guide.jsonl")
    write_rxr_guide(root / "RxR" / "rxr_val_unseen_guide.jsonl.gz", records)
    found = [e.episode_id for e in load_episodes(root, "rxr", "val_unseen")]
    assert found and found == [e.episode_id for e in load_rxr(world / "RxR" / "rxr_val_unseen_guide.jsonl")]


def test_a_guide_record_without_a_field_is_refused(tmp_path):
    record = {"instruction_id": 3, "path_id": 1, "scan": "s", "path": ["a"], "heading": 0.0, "instruction": "Go."}
    with pytest.raises(ValueError, match="RxR record 0 \\(instruction_id 3\\): missing field 'language'"):
        write_rxr_guide(tmp_path / "rxr_val_seen_guide.jsonl", [record])


def test_rxr_episodes_end_after_twenty_decisions(line_world):
    path = line_world / "rxr_val_seen_guide.jsonl"
    write_rxr_guide(path, [{"instruction_id": 1, "path_id": 9, "scan": "scanA", "path": ["A", "B", "C", "D"],
                            "heading": 0.0, "instruction": "Walk down the hall.", "language": "en-US"}])
    episodes = load_rxr(path)
    env = NavEnv(episodes, GraphStore(line_world / "matterport" / "connectivity"),
                 ObservationBuilder(NavGPTCaptions(line_world)))
    decisions = 0
    while not env.all_done:
        moves = [o for o in env.observe(0).options if not o.is_stop]
        env.step({0: moves[0]})  # never stops by itself
        decisions += 1
    state = env.states[0]
    assert decisions == 19 and state.moves == 19 and state.ended_by == "step_limit"
    assert len(env.trajectories()[episodes[0].episode_id]) == 20  # start + 19 moves: the 20th decision is the stop


def test_rxr_scores_ndtw_and_sdtw(world):
    episodes = load_rxr(world / "RxR" / "rxr_val_unseen_guide.jsonl")
    assert episodes
    graphs = GraphStore(world / "matterport" / "connectivity")
    follow = {e.episode_id: [[v, 0.0, 0.0] for v in e.reference_path] for e in episodes}
    scores, metrics = score_predictions(follow, episodes, graphs, bootstrap=100)
    assert all(s.nDTW == pytest.approx(1.0) and s.SDTW == pytest.approx(1.0) for s in scores)
    assert metrics["nDTW"] == pytest.approx(100.0) and len(metrics["CI"]["SDTW"]) == 2


def _row(mode, **values):
    row = {"mode": mode, "episodes": 4, "verifiers": "model", "cost_per_decision": {"wall_seconds": 0.5}}
    for key, value in values.items():
        row[key] = value
        row[f"{key}_CI"] = [value - 1, value + 1]
    return row


def _header(text: str) -> list[str]:
    line = next(line for line in text.splitlines() if "mode" in line)
    return [cell.strip() for cell in line.replace("┃", "|").split("|") if cell.strip()]


def test_ablation_table_puts_ndtw_and_sdtw_first_for_rxr(capsys):
    rows = [_row("greedy", SR=25.0, SPL=20.0, NE=5.5, OSR=50.0, nDTW=40.0, SDTW=18.0)]
    _print_rows(rows, "rxr val_unseen: 4 episodes")
    rxr = capsys.readouterr().out
    assert _header(rxr)[:8] == ["mode", "episodes", "nDTW", "SDTW", "SR", "SPL", "NE", "OSR"]
    assert "40.0 [39.0, 41.0]" in rxr and "18.0 [17.0, 19.0]" in rxr
    _print_rows(rows, "r2r val_seen: 4 episodes")
    assert _header(capsys.readouterr().out)[:7] == ["mode", "episodes", "SR", "SPL", "NE", "OSR", "nDTW"]
    del rows[0]["SDTW"]
    _print_rows(rows, "anything", dataset="rxr")
    assert _header(capsys.readouterr().out)[2:4] == ["nDTW", "SDTW"]


def test_ablate_on_world_rxr_prints_the_rxr_table(world, tiny_llama, tmp_path, one_thread):
    result = CliRunner().invoke(app, ["ablate", "--data", str(world), "--dataset", "rxr", "--split", "val_unseen",
                                      "--limit", "1", "--model", str(tiny_llama), "--modes", "greedy,dual", "--K", "2",
                                      "--P", "1", "--max-new-tokens", "6", "--out", str(tmp_path / "abl"), "-q"])
    assert result.exit_code == 0, result.output
    assert _header(result.output)[2:4] == ["nDTW", "SDTW"]
    rows = json.loads((tmp_path / "abl" / "ablation.json").read_text())["rows"]
    assert [r["mode"] for r in rows] == ["greedy", "dual"] and rows[0]["episodes"] == 1
