"""Leaderboard submissions: read, validate strictly, score, write atomically."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Optional, Sequence

from dvvln.env.datasets import Episode
from dvvln.env.errors import SubmissionError
from dvvln.env.graph import GraphStore
from dvvln.env.metrics import EpisodeScore, aggregate, score_episode
from dvvln.env.objects import BBoxIndex


def atomic_write_text(path: Path | str, text: str) -> None:
    """Write via a temporary file in the same folder, then rename: never a half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path | str, data: object, indent: Optional[int] = 2) -> None:
    atomic_write_text(path, json.dumps(data, indent=indent, sort_keys=False) + "\n")


def write_submission(path: Path | str, trajectories: dict[str, list[list]]) -> None:
    items = [{"instr_id": k, "trajectory": v} for k, v in trajectories.items()]
    atomic_write_json(path, items, indent=None)


def read_submission(path: Path | str) -> dict[str, list]:
    """Parse a submission; duplicate ids and malformed entries are errors naming the id."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise SubmissionError(f"{path}: not valid JSON ({error})") from error
    if not isinstance(data, list):
        raise SubmissionError(f"{path}: expected a list of {{instr_id, trajectory}} objects")
    predictions: dict[str, list] = {}
    for i, item in enumerate(data):
        if not isinstance(item, dict) or "instr_id" not in item:
            raise SubmissionError(f"{path}: entry {i} has no 'instr_id'")
        instr_id = str(item["instr_id"])
        if instr_id in predictions:
            raise SubmissionError(f"{path}: duplicate instr_id {instr_id}")
        trajectory = item.get("trajectory")
        if not isinstance(trajectory, list) or not trajectory:
            raise SubmissionError(f"{path}: instr_id {instr_id}: 'trajectory' must be a non-empty list")
        for step, point in enumerate(trajectory):
            if isinstance(point, str):
                continue
            if not (isinstance(point, (list, tuple)) and point and isinstance(point[0], str)):
                raise SubmissionError(
                    f"{path}: instr_id {instr_id}, step {step}: expected [viewpoint, heading, elevation]"
                )
        predictions[instr_id] = trajectory
    return predictions


def trajectory_viewpoints(trajectory: list) -> list[str]:
    return [p if isinstance(p, str) else p[0] for p in trajectory]


def validate(
    predictions: dict[str, list],
    episodes: Sequence[Episode],
    graphs: GraphStore,
    partial: bool = False,
) -> None:
    """Strict checks: unknown ids, missing episodes, unknown viewpoints, non-edge moves."""
    by_id = {e.episode_id: e for e in episodes}
    unknown = [k for k in predictions if k not in by_id]
    if unknown:
        raise SubmissionError(
            f"{len(unknown)} unknown instr_id(s) not in the annotations, e.g. {', '.join(unknown[:5])}"
        )
    if not partial:
        missing = [e.episode_id for e in episodes if e.episode_id not in predictions]
        if missing:
            raise SubmissionError(
                f"{len(missing)} episode(s) missing from the submission, e.g. {', '.join(missing[:5])}"
                " (use --partial to score only the submitted episodes)"
            )
    for instr_id, trajectory in predictions.items():
        episode = by_id[instr_id]
        graph = graphs.get(episode.scan)
        path = trajectory_viewpoints(trajectory)
        for step, vp in enumerate(path):
            if vp not in graph:
                raise SubmissionError(f"instr_id {instr_id}, step {step}: unknown viewpoint {vp} in scan {episode.scan}")
        if path[0] != episode.start_viewpoint:
            raise SubmissionError(
                f"instr_id {instr_id}, step 0: trajectory starts at {path[0]}, not the start viewpoint {episode.start_viewpoint}"
            )
        for step in range(1, len(path)):
            a, b = path[step - 1], path[step]
            if a != b and not graph.has_edge(a, b):
                raise SubmissionError(f"instr_id {instr_id}, step {step}: move {a} -> {b} is not a graph edge")


def score_predictions(
    predictions: dict[str, list],
    episodes: Sequence[Episode],
    graphs: GraphStore,
    bbox: Optional[BBoxIndex] = None,
    partial: bool = False,
    bootstrap: int = 1000,
    seed: int = 0,
) -> tuple[list[EpisodeScore], dict]:
    validate(predictions, episodes, graphs, partial=partial)
    scores = []
    for episode in episodes:
        if episode.episode_id not in predictions:
            continue
        graph = graphs.get(episode.scan)
        object_success = None
        if episode.target_object_id is not None:
            if bbox is None:
                raise SubmissionError("REVERIE scoring needs the BBox directory (--bbox)")
            object_success = lambda vp, e=episode: bbox.holds(e.scan, vp, e.target_object_id)  # noqa: E731
        scores.append(
            score_episode(
                episode.episode_id, graph, episode.reference_path,
                trajectory_viewpoints(predictions[episode.episode_id]),
                goal_viewpoint=episode.goal_viewpoint, object_success=object_success,
            )
        )
    return scores, aggregate(scores, bootstrap=bootstrap, seed=seed)
