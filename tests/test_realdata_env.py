"""Real Matterport graphs, R2R, REVERIE and NavGPT captions (skipped without the data)."""

import json
import math
import random

import pytest
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.env import data_root as layout
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.observations import DIRECTIONS, ObservationBuilder

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def graphs(real_data):
    return GraphStore(layout.connectivity_dir(real_data))


def test_all_90_scans_load(graphs):
    scans = graphs.scans()
    assert len(scans) == 90
    total = sum(len(graphs.get(s)) for s in scans)
    assert total == 10567


@pytest.mark.parametrize("split", ["train", "val_seen"])
def test_every_r2r_reference_path_is_a_graph_path(real_data, graphs, split):
    episodes = load_episodes(real_data, "r2r", split)
    assert len(episodes) == {"train": 14039, "val_seen": 1021}[split]
    for episode in episodes[::3]:
        graph = graphs.get(episode.scan)
        path = episode.reference_path
        assert all(vp in graph for vp in path), episode.episode_id
        assert all(graph.has_edge(a, b) for a, b in zip(path, path[1:])), episode.episode_id


def test_headings_agree_with_navgpt_navigable(real_data, graphs):
    rng = random.Random(0)
    scans = rng.sample(graphs.scans(), 5)
    for scan in scans:
        navigable = json.loads((layout.navgpt_dir(real_data) / "navigable" / f"{scan}_navigable.json").read_text())
        graph = graphs.get(scan)
        for vp in rng.sample(sorted(navigable), 5):
            assert set(navigable[vp]) == set(graph.neighbors(vp))
            for neighbour, info in navigable[vp].items():
                heading, _ = graph.heading_elevation(vp, neighbour)
                assert math.isclose(math.cos(heading - info["heading"]), 1.0, abs_tol=1e-4)
                assert graph.edge_length(vp, neighbour) == pytest.approx(info["distance"], abs=0.02)


def test_observation_text_for_sample_viewpoints(real_data, graphs):
    builder = ObservationBuilder(NavGPTCaptions(real_data))
    episodes = load_episodes(real_data, "r2r", "val_seen")
    for episode in episodes[:60:6]:
        graph = graphs.get(episode.scan)
        obs = builder.observe(graph, episode.start_viewpoint, episode.start_heading)
        text = obs.text()
        assert text.startswith("[A. stop, B. ")
        assert len(obs.options) == len(graph.neighbors(episode.start_viewpoint)) + 1
        for option in obs.options[1:]:
            assert option.direction in DIRECTIONS
            assert option.caption and not option.caption_missing
        # the next reference viewpoint is one of the options
        assert obs.option_for_viewpoint(episode.reference_path[1]) is not None
    assert builder.counts["missing_captions"] == 0


def test_oracle_through_cli_scores_100(real_data, tmp_path):
    out = tmp_path / "oracle.json"
    runner = CliRunner()
    result = runner.invoke(app, ["baseline", "--agent", "oracle", "--data", str(real_data), "--split", "val_seen",
                                 "--out", str(out), "--no-score"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, [
        "score", "--connectivity", str(layout.connectivity_dir(real_data)),
        "--annotations", str(real_data / "R2R" / "R2R_val_seen.json"), "--preds", str(out), "--json",
    ])
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)
    assert metrics["episodes"] == 1021
    assert metrics["SR"] == 100.0 and metrics["SPL"] == 100.0 and metrics["NE"] == 0.0


def test_score_against_a_second_submission_gives_paired_differences(real_data, tmp_path):
    runner = CliRunner()
    for agent in ("oracle", "random"):
        result = runner.invoke(app, ["baseline", "--agent", agent, "--data", str(real_data), "--split", "val_seen",
                                     "--limit", "60", "--out", str(tmp_path / f"{agent}.json"), "--no-score"])
        assert result.exit_code == 0, result.output
    common = ["score", "--connectivity", str(layout.connectivity_dir(real_data)),
              "--annotations", str(real_data / "R2R" / "R2R_val_seen.json"), "--partial", "--json"]
    random_metrics = json.loads(runner.invoke(app, [*common, "--preds", str(tmp_path / "random.json")]).stdout)
    result = runner.invoke(app, [*common, "--preds", str(tmp_path / "oracle.json"),
                                 "--against", str(tmp_path / "random.json")])
    assert result.exit_code == 0, result.output
    differences = json.loads(result.stdout)["minus_against"]
    assert differences["episodes"] == 60
    assert differences["SR"][0] == pytest.approx(100.0 - random_metrics["SR"])
    assert differences["SR"][1] <= differences["SR"][0] <= differences["SR"][2]
    assert differences["NE"][0] == pytest.approx(-random_metrics["NE"], abs=1e-3)
    table = runner.invoke(app, [*common[:-1], "--preds", str(tmp_path / "oracle.json"),
                                "--against", str(tmp_path / "random.json")])
    assert table.exit_code == 0 and "95% paired CI" in table.stdout


def test_the_cue_agent_beats_the_forward_heuristic_on_real_r2r(real_data, tmp_path):
    """Reading only the instruction's turn words pays on real R2R (SR 26.0 against 19.0 on
    the first 300 val_seen episodes, docs/training.md section 10)."""
    runner = CliRunner()
    common = ["score", "--connectivity", str(layout.connectivity_dir(real_data)),
              "--annotations", str(real_data / "R2R" / "R2R_val_seen.json"), "--partial", "--json"]
    for agent in ("heuristic", "cue"):
        result = runner.invoke(app, ["baseline", "--agent", agent, "--data", str(real_data), "--split", "val_seen",
                                     "--moves", "5", "--limit", "300", "--out", str(tmp_path / f"{agent}.json"),
                                     "--no-score"])
        assert result.exit_code == 0, result.output
    result = runner.invoke(app, [*common, "--preds", str(tmp_path / "cue.json"), "--against", str(tmp_path / "heuristic.json")])
    assert result.exit_code == 0, result.output
    difference = json.loads(result.stdout)["minus_against"]["SR"]
    assert difference[0] >= 5.0 and difference[1] > 0.0  # the paired interval above 0


def test_reverie_oracle_object_success(real_data, tmp_path):
    out = tmp_path / "reverie.json"
    result = CliRunner().invoke(app, ["baseline", "--agent", "oracle", "--data", str(real_data), "--dataset", "reverie",
                                      "--split", "val_seen", "--out", str(out), "--limit", "200", "--no-score"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(app, [
        "score", "--dataset", "reverie", "--connectivity", str(layout.connectivity_dir(real_data)),
        "--annotations", str(real_data / "REVERIE" / "REVERIE_val_seen.json"), "--preds", str(out),
        "--json", "--partial",
    ])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["SR"] == 100.0
