"""Every metric against values worked out by hand on the line graph of conftest:
A(0,0) - B(0,2) - C(0,4) - D(0,6), branch B - E(2,2); all edges 2 m."""

import math

import numpy as np
import pytest

from dvvln.env.graph import GraphStore
from dvvln.env.metrics import EpisodeScore, aggregate, bootstrap_interval, cls, dtw, ndtw, paired_differences, score_episode

REF = ["A", "B", "C", "D"]


@pytest.fixture
def graph(line_world):
    return GraphStore(line_world / "matterport" / "connectivity").get("scanA")


def test_dtw_on_a_deviating_path(graph):
    # cost table worked by hand in the module docstring's graph: DTW = 8
    assert dtw(REF, ["A", "B", "E"], graph) == pytest.approx(8.0)
    assert ndtw(REF, ["A", "B", "E"], graph) == pytest.approx(math.exp(-8.0 / 12.0))
    assert ndtw(REF, REF, graph) == pytest.approx(1.0)


def test_cls_on_a_deviating_path(graph):
    coverage = (2 + math.exp(-2 / 3) + math.exp(-4 / 3)) / 4
    expected = coverage * 6.0
    length_score = expected / (expected + abs(expected - 4.0))
    assert cls(REF, ["A", "B", "E"], graph) == pytest.approx(coverage * length_score)
    assert cls(REF, REF, graph) == pytest.approx(1.0)


def test_failed_episode(graph):
    s = score_episode("e", graph, REF, ["A", "B", "E"])
    assert s.TL == pytest.approx(4.0)
    assert s.NE == pytest.approx(6.0)
    assert (s.SR, s.OSR, s.SPL, s.SDTW) == (0.0, 0.0, 0.0, 0.0)
    assert s.nDTW == pytest.approx(math.exp(-2 / 3))


def test_success_with_detour_spl(graph):
    s = score_episode("e", graph, REF, ["A", "B", "E", "B", "C"])
    assert s.TL == pytest.approx(8.0)
    assert s.NE == pytest.approx(2.0)
    assert s.SR == 1.0 and s.OSR == 1.0
    assert s.SPL == pytest.approx(6.0 / 8.0)
    assert s.SDTW == pytest.approx(s.nDTW)


def test_oracle_success_without_success(graph):
    # passes C (2 m from D) then walks back to A: OSR but not SR
    s = score_episode("e", graph, REF, ["A", "B", "C", "B", "A"])
    assert s.OSR == 1.0 and s.SR == 0.0 and s.NE == pytest.approx(6.0)


def test_repeated_viewpoints_are_not_moves(graph):
    a = score_episode("e", graph, REF, ["A", "A", "B", "B", "C", "D"])
    b = score_episode("e", graph, REF, REF)
    assert a == b


def test_object_success_rule_replaces_distance(graph):
    s = score_episode("e", graph, REF, ["A", "B", "E"], object_success=lambda vp: vp == "E")
    assert s.SR == 1.0 and s.OSR == 1.0
    s = score_episode("e", graph, REF, ["A", "B", "C", "D"], object_success=lambda vp: vp == "E")
    assert s.SR == 0.0


def test_aggregate_percent_and_intervals(graph):
    scores = [score_episode("a", graph, REF, REF), score_episode("b", graph, REF, ["A", "B", "E"])]
    metrics = aggregate(scores, bootstrap=500, seed=3)
    assert metrics["episodes"] == 2
    assert metrics["SR"] == pytest.approx(50.0)
    assert metrics["TL"] == pytest.approx(5.0)
    low, high = metrics["CI"]["SR"]
    assert 0.0 <= low <= 50.0 <= high <= 100.0
    assert aggregate(scores, bootstrap=500, seed=3) == metrics  # seeded


def test_bootstrap_interval_covers_mean():
    values = np.random.default_rng(0).normal(5.0, 1.0, size=400)
    low, high = bootstrap_interval(values, samples=2000, seed=1)
    assert low < values.mean() < high
    assert high - low == pytest.approx(2 * 1.96 / math.sqrt(400), rel=0.25)


def _score(episode_id: str, success: float, error: float) -> EpisodeScore:
    return EpisodeScore(episode_id, TL=10.0, NE=error, SR=success, OSR=success, SPL=success, nDTW=0.5, SDTW=0.0,
                        CLS=0.5, steps=4)


def test_paired_differences_use_common_episodes_and_resample_them_together():
    ours = [_score(str(i), float(i % 2), 2.0) for i in range(40)] + [_score("only-ours", 1.0, 0.0)]
    theirs = [_score(str(i), 0.0, 3.0) for i in range(40)]
    result = paired_differences(ours, theirs, samples=500, seed=1)
    assert result["episodes"] == 40
    mean, low, high = result["SR"]
    assert mean == pytest.approx(50.0)  # points
    assert low < 50.0 < high and high - low < 40.0
    assert result["NE"] == [-1.0, -1.0, -1.0]  # a constant difference has no spread
    assert paired_differences(theirs, theirs)["SR"] == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="no episode in common"):
        paired_differences(ours[:2], [_score("x", 1.0, 0.0)])
