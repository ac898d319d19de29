"""What the report knows of each episode of a run: its outcome, where it left the
reference path, the expert's option at each step, whole captions, and length buckets.

A run folder's ``results.jsonl`` holds each episode's instruction, trajectory and step
traces (options, their target viewpoints, the teacher's letters). Outcomes against the
reference path need the episodes themselves: when the run's ``config.toml`` (or its
parent's, for an ablation or study) names a data root that is still there, the report
reads the annotations, graphs and captions from it (:func:`load_run_data`). Without it
an episode that stopped is judged by the teacher's letters at the stop (the teacher
says stop where stopping succeeds, and at a dead end), and the buckets fall back to the
instruction's length in words."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

from dvvln.env import data_root as layout
from dvvln.env.captions import CaptionSource, caption_source, shorten_caption
from dvvln.env.datasets import Episode, load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.objects import BBoxIndex
from dvvln.env.submission import score_predictions
from dvvln.eval.report_plots import mean_interval

CONFIG_FILE = "config.toml"
BUCKETS = 3


@dataclass
class RunData:
    """The data a run read, as far as the report needs it."""

    root: Path
    episodes: dict[str, Episode]
    graphs: GraphStore
    captions: Optional[CaptionSource]
    bbox: Optional[BBoxIndex]
    caption_words: Optional[int]
    counts: dict = field(default_factory=lambda: {"whole_captions": 0, "caption_mismatches": 0})


def run_data_root(folder: Path) -> Optional[Path]:
    """The data root named by the run's config.toml (or its parent's), if it exists."""
    for candidate in (Path(folder) / CONFIG_FILE, Path(folder).parent / CONFIG_FILE):
        if candidate.is_file():
            try:
                data = tomllib.loads(candidate.read_text()).get("data")
            except (tomllib.TOMLDecodeError, OSError):
                return None
            return Path(data) if isinstance(data, str) and Path(data).is_dir() else None
    return None


def load_run_data(folder: Path, metrics: dict, cache: Optional[dict] = None) -> tuple[Optional[RunData], str]:
    """The run's data and a sentence saying where it came from (or why there is none).
    ``cache`` shares one load between the runs of a study that read the same data."""
    root = run_data_root(folder)
    if root is None:
        return None, "no data root named by the run's config.toml"
    config = metrics.get("config") or {}
    key = (str(root), config.get("dataset", "r2r"), config.get("split", "val_seen"), config.get("annotations"),
           config.get("captions", "navgpt-summarized"), config.get("caption_words"))
    if cache is not None and key in cache:
        return cache[key]
    try:
        episodes = load_episodes(root, key[1], key[2], key[3])
        bbox = BBoxIndex(layout.bbox_dir(root)) if key[1] == "reverie" and layout.bbox_dir(root).is_dir() else None
        data = RunData(root, {e.episode_id: e for e in episodes}, GraphStore(layout.connectivity_dir(root)),
                       caption_source(root, key[4]), bbox, key[5])
        found = data, f"episodes, graphs and captions read from {root}"
    except (OSError, ValueError) as error:  # DataFormatError is a ValueError
        found = None, f"the data root {root} could not be read ({type(error).__name__}: {error})"
    if cache is not None:
        cache[key] = found
    return found


# -- outcomes ----------------------------------------------------------------------------


def scored_outcomes(records: Sequence[dict], data: RunData) -> dict[str, dict]:
    """Per-episode scores (SR as success, NE, SPL, nDTW, TL) of the records whose episode
    the data holds."""
    known = [r for r in records if r["episode_id"] in data.episodes]
    if not known:
        return {}
    try:
        scores, _ = score_predictions({r["episode_id"]: r["trajectory"] for r in known},
                                      [data.episodes[r["episode_id"]] for r in known], data.graphs, data.bbox,
                                      partial=True, bootstrap=0)
    except (OSError, ValueError, KeyError):  # a graph or scan that changed since the run
        return {}
    return {s.episode_id: {"success": bool(s.SR), "source": "scored", "NE": s.NE, "SPL": s.SPL, "nDTW": s.nDTW,
                           "TL": s.TL} for s in scores}


def teacher_outcome(record: dict) -> dict:
    """Success judged from the trace alone: the agent chose stop where the teacher's only
    letter was stop. Unknown (None) when it never stopped or the trace has no teacher."""
    steps = record.get("steps") or []
    last = steps[-1] if steps else None
    if last is None or "teacher" not in last or last.get("targets") is None:
        return {"success": None, "source": None}
    stopped = last["targets"].get(last["choice"], "missing") is None
    if not stopped:
        return {"success": None, "source": None}
    return {"success": last["teacher"] == [last["choice"]], "source": "teacher"}


def reference_next(path: Sequence[str], viewpoint: str) -> tuple[Optional[int], Optional[str]]:
    """(position of viewpoint on the path, the path's next viewpoint there or None at the end)."""
    if viewpoint not in path:
        return None, None
    position = list(path).index(viewpoint)
    return position, (path[position + 1] if position + 1 < len(path) else None)


def departure(steps: Sequence[dict], path: Optional[Sequence[str]]) -> Optional[dict]:
    """The first step whose choice left the reference path (moved elsewhere than the path's
    next viewpoint, or stopped before its end, or went on past it) with the letter the
    path wanted there; None when the agent never left it. Without a path, the first step
    whose choice was not among the teacher's letters (``by``: which of the two)."""
    for k, step in enumerate(steps):
        targets = step.get("targets")
        if path is not None and targets is not None:
            position, expert = reference_next(path, step["viewpoint"])
            if position is None:
                return {"step": k, "expert": None, "by": "reference path"}
            if targets.get(step["choice"], "missing") != expert:
                letter = next((letter for letter, target in targets.items() if target == expert), None)
                return {"step": k, "expert": letter, "by": "reference path"}
        elif path is None and "teacher" in step and step["choice"] not in step["teacher"]:
            return {"step": k, "expert": "/".join(step["teacher"]), "by": "teacher"}
    return None


def expert_letters(step: dict, path: Optional[Sequence[str]]) -> list[str]:
    """The expert's option(s) at a step: the teacher's letters the trace recorded, or the
    reference path's next viewpoint's letter when the trace has none."""
    if "teacher" in step:
        return list(step["teacher"])
    targets = step.get("targets")
    if path is None or targets is None:
        return []
    position, expert = reference_next(path, step["viewpoint"])
    if position is None:
        return []
    return [letter for letter, target in targets.items() if target == expert]


def whole_options(step: dict, scan: str, data: Optional[RunData]) -> list[str]:
    """The step's option texts with whole captions from the data's caption source, where
    the recorded (possibly shortened) caption is the whole one's beginning; the recorded
    text elsewhere."""
    texts = list(step.get("options") or [])
    targets = step.get("targets")
    if data is None or data.captions is None or targets is None:
        return texts
    out = []
    for text in texts:
        letter, _, action = text.partition(". ")
        target = targets.get(letter)
        direction, marker, recorded = action.partition(" to <")
        if target is None or not marker or not recorded.endswith(">"):
            out.append(text)
            continue
        try:
            absolute, elevation = data.graphs.get(scan).heading_elevation(step["viewpoint"], target)
            whole = data.captions.caption(scan, step["viewpoint"], absolute, elevation)
        except (OSError, ValueError, KeyError):
            whole = None
        if whole is None or shorten_caption(whole, data.caption_words) != recorded[:-1]:
            data.counts["caption_mismatches"] += whole is not None
            out.append(text)
            continue
        data.counts["whole_captions"] += 1
        out.append(f"{letter}. {direction} to <{whole}>")
    return out


# -- length buckets ---------------------------------------------------------------------------


def path_length(episode: Episode, graphs: GraphStore) -> Optional[float]:
    """The reference path's length in metres along the graph."""
    try:
        graph = graphs.get(episode.scan)
        path = episode.reference_path
        return sum(graph.edge_length(a, b) for a, b in zip(path, path[1:]))
    except (OSError, ValueError, KeyError):
        return None


def bucket_edges(values: Sequence[float], buckets: int = BUCKETS) -> list[float]:
    """Cut points splitting the values into up to ``buckets`` groups of similar size
    (quantiles of the sorted values; fewer when values repeat)."""
    ordered = sorted(values)
    if not ordered:
        return []
    cuts = sorted({ordered[len(ordered) * k // buckets] for k in range(1, buckets)})
    return [c for c in cuts if c > ordered[0]]


def bucket_labels(edges: Sequence[float], unit: str) -> list[str]:
    """Below the first edge, [a, b) between two edges, at or above the last edge."""
    def fmt(value: float) -> str:
        return f"{value:.1f}".rstrip("0").rstrip(".")

    if not edges:
        return [f"all ({unit})"]
    labels = [f"< {fmt(edges[0])} {unit}"]
    labels += [f"[{fmt(a)}, {fmt(b)}) {unit}" for a, b in zip(edges, edges[1:])]
    return labels + [f">= {fmt(edges[-1])} {unit}"]


def bucket_of(value: float, edges: Sequence[float]) -> int:
    return sum(value >= edge for edge in edges)


def sr_by_bucket(lengths: dict[str, float], outcomes: dict[str, dict[str, dict]],
                 unit: str) -> tuple[list[str], dict[str, list[Optional[list[float]]]], dict[str, list[int]]]:
    """Bucket labels, then per run: SR (%) with a bootstrap interval per bucket (None when
    the bucket holds none of its judged episodes) and the episode count per bucket.
    The edges come from every run's episodes together, so all runs share the buckets."""
    judged = {run: {e: o["success"] for e, o in by_episode.items() if o["success"] is not None and e in lengths}
              for run, by_episode in outcomes.items()}
    ids = sorted({e for by_episode in judged.values() for e in by_episode})
    edges = bucket_edges([lengths[e] for e in ids])
    labels = bucket_labels(edges, unit)
    table, counts = {}, {}
    for run, by_episode in judged.items():
        groups: list[list[float]] = [[] for _ in labels]
        for episode_id in sorted(by_episode):
            groups[bucket_of(lengths[episode_id], edges)].append(100.0 * by_episode[episode_id])
        table[run] = [mean_interval(group) for group in groups]
        counts[run] = [len(group) for group in groups]
    return labels, table, counts
