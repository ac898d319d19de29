"""VLN metrics (TL, NE, SR, OSR, SPL, nDTW, SDTW, CLS; REVERIE object success)
per episode, aggregated with 95% bootstrap confidence intervals."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from dvvln.env.graph import NavGraph

SUCCESS_DISTANCE = 3.0
RATE_KEYS = ("SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")
LENGTH_KEYS = ("TL", "NE")
METRIC_KEYS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")


def collapse(path: Sequence[str]) -> list[str]:
    """Drop consecutive repeats (a heading-only change is not a move)."""
    out: list[str] = []
    for vp in path:
        if not out or out[-1] != vp:
            out.append(vp)
    return out


def dtw(reference: Sequence[str], predicted: Sequence[str], graph: NavGraph) -> float:
    """Dynamic time warping with shortest-path distance as the cost."""
    ref_idx = [graph.index[v] for v in reference]
    pred_idx = [graph.index[v] for v in predicted]
    cost = graph.distances[np.ix_(ref_idx, pred_idx)]
    n, m = cost.shape
    table = np.full((n + 1, m + 1), np.inf)
    table[0, 0] = 0.0
    for i in range(1, n + 1):
        row_cost = cost[i - 1]
        prev = table[i - 1]
        cur = table[i]
        for j in range(1, m + 1):
            best = prev[j - 1]
            if prev[j] < best:
                best = prev[j]
            if cur[j - 1] < best:
                best = cur[j - 1]
            cur[j] = row_cost[j - 1] + best
    return float(table[n, m])


def ndtw(reference: Sequence[str], predicted: Sequence[str], graph: NavGraph, threshold: float = SUCCESS_DISTANCE) -> float:
    return math.exp(-dtw(reference, predicted, graph) / (threshold * len(reference)))


def cls(reference: Sequence[str], predicted: Sequence[str], graph: NavGraph, threshold: float = SUCCESS_DISTANCE) -> float:
    """Coverage weighted by Length Score."""
    ref_idx = [graph.index[v] for v in reference]
    pred_idx = [graph.index[v] for v in predicted]
    nearest = graph.distances[np.ix_(ref_idx, pred_idx)].min(axis=1)
    coverage = float(np.mean(np.exp(-nearest / threshold)))
    expected = coverage * graph.path_length(list(reference))
    predicted_length = graph.path_length(list(predicted))
    denominator = expected + abs(expected - predicted_length)
    length_score = expected / denominator if denominator > 0 else 0.0
    return coverage * length_score


@dataclass
class EpisodeScore:
    episode_id: str
    TL: float
    NE: float
    SR: float
    OSR: float
    SPL: float
    nDTW: float
    SDTW: float
    CLS: float
    steps: int

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("episode_id", *METRIC_KEYS, "steps")}


def score_episode(
    episode_id: str,
    graph: NavGraph,
    reference_path: Sequence[str],
    predicted_path: Sequence[str],
    goal_viewpoint: Optional[str] = None,
    object_success: Optional[Callable[[str], bool]] = None,
    threshold: float = SUCCESS_DISTANCE,
) -> EpisodeScore:
    """Score one trajectory. ``object_success(viewpoint)`` replaces the 3 m rule (REVERIE).

    SPL's shortest distance is from the start to ``goal_viewpoint`` (the reference
    path's end) for every dataset. For REVERIE this is the official evaluation's
    (``eval_release.py``: ``distances[start][gt['path'][-1]]``), not the distance to the
    nearest viewpoint that sees the object; NE is measured to the same viewpoint."""
    reference = collapse(reference_path)
    predicted = collapse(predicted_path)
    goal = goal_viewpoint or reference[-1]
    start = reference[0]
    trajectory_length = graph.path_length(predicted)
    final_error = graph.distance(predicted[-1], goal)
    if object_success is not None:
        success = float(object_success(predicted[-1]))
        oracle = float(any(object_success(v) for v in predicted))
    else:
        success = float(final_error < threshold)
        oracle = float(min(graph.distance(v, goal) for v in predicted) < threshold)
    shortest = graph.distance(start, goal)
    spl = success * shortest / max(trajectory_length, shortest) if max(trajectory_length, shortest) > 0 else success
    n = ndtw(reference, predicted, graph, threshold)
    return EpisodeScore(
        episode_id=episode_id, TL=trajectory_length, NE=final_error, SR=success, OSR=oracle,
        SPL=spl, nDTW=n, SDTW=success * n, CLS=cls(reference, predicted, graph, threshold),
        steps=len(predicted) - 1,
    )


def bootstrap_interval(values: np.ndarray, samples: int = 1000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean (seeded, so reports are reproducible)."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(samples, len(values)))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return float(low), float(high)


def aggregate(scores: Sequence[EpisodeScore], bootstrap: int = 1000, seed: int = 0) -> dict:
    """Means (rates in percent) with 95% bootstrap intervals under ``CI``."""
    result: dict = {"episodes": len(scores)}
    intervals: dict = {}
    for key in METRIC_KEYS:
        values = np.array([getattr(s, key) for s in scores], dtype=np.float64)
        factor = 100.0 if key in RATE_KEYS else 1.0
        mean = float(values.mean()) * factor if len(values) else float("nan")
        result[key] = round(mean, 4)
        if bootstrap > 0 and len(values):
            low, high = bootstrap_interval(values, samples=bootstrap, seed=seed)
            intervals[key] = [round(low * factor, 4), round(high * factor, 4)]
    result["steps"] = round(float(np.mean([s.steps for s in scores])), 4) if scores else float("nan")
    if intervals:
        result["CI"] = intervals
    return result


def paired_differences(scores: Sequence[EpisodeScore], other: Sequence[EpisodeScore], samples: int = 1000,
                       seed: int = 0) -> dict:
    """Per metric, mean of (this - other) over the episodes both submissions have, in
    the units of the metric table, with a 95% bootstrap interval of the paired
    differences: two agents on one split share most of their variance."""
    theirs = {s.episode_id: s for s in other}
    common = [s for s in scores if s.episode_id in theirs]
    if not common:
        raise ValueError("the two sets of scores have no episode in common")
    out: dict = {"episodes": len(common)}
    for key in METRIC_KEYS:
        factor = 100.0 if key in RATE_KEYS else 1.0
        diff = np.array([getattr(s, key) - getattr(theirs[s.episode_id], key) for s in common]) * factor
        low, high = bootstrap_interval(diff, samples=samples, seed=seed)
        out[key] = [round(float(diff.mean()), 4), round(low, 4), round(high, 4)]
    return out


def json_ready(value):
    """``value`` with every non-finite float (an undefined mean: NaN) as None, so
    ``json.dumps`` writes valid JSON (``null``)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    return value
