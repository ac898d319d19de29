"""R2R, REVERIE and RxR episodes on a generated house, with their instruction metadata.

Paths are graph shortest paths (R2R, REVERIE) or two shortest paths joined at a waypoint
(RxR, which is not shortest-path data). Every record is written in the real schema;
the metadata (what each instruction mentions) goes to a side file.
"""

from __future__ import annotations

import gzip
import math
import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from dvvln.env.graph import NavGraph
from dvvln.world import catalog
from dvvln.world.goals import realize_reverie
from dvvln.world.house import STAIRWELL, House
from dvvln.world.io import dumps, write_text
from dvvln.world.language import R2R_STYLES, realize_r2r, realize_rxr_en, realize_rxr_hi
from dvvln.world.pathfacts import analyse
from dvvln.world.visibility import BBOX_RANGE, SceneView

# R2R reference paths have 4-7 viewpoints; these weights follow its mix of 3..6 moves.
R2R_MOVES = {3: 0.02, 4: 0.36, 5: 0.28, 6: 0.34}
R2R_DISTANCE = (4.5, 17.0)
REVERIE_MOVES = {4: 0.25, 5: 0.35, 6: 0.4}
REVERIE_DISTANCE = (4.0, 20.0)
RXR_MOVES = (6, 16)
RXR_DISTANCE = (8.0, 30.0)


def house_graph(house: House) -> tuple[NavGraph, list[int]]:
    """The env layer's NavGraph over included viewpoints, plus graph index -> house index."""
    keep = [v.index for v in house.viewpoints if v.included]
    new = {old: i for i, old in enumerate(keep)}
    edges = [(new[a], new[b]) for a, b in sorted(house.edges) if a in new and b in new]
    positions = np.array([house.viewpoints[i].pos for i in keep])
    return NavGraph(house.scan, [house.viewpoints[i].id for i in keep], positions, edges), keep


@dataclass
class Sampled:
    path: list[int]  # house viewpoint indices
    heading: float


class PathSampler:
    """Draws shortest paths with a target number of moves and a distance window."""

    def __init__(self, house: House):
        self.house = house
        self.graph, self.keep = house_graph(house)
        self.dist = self.graph.distances
        self.n = len(self.keep)
        self.used: set[tuple[int, int]] = set()

    def _path(self, a: int, b: int) -> list[int]:
        ids = self.graph.shortest_path(self.graph.viewpoints[a], self.graph.viewpoints[b])
        return [self.keep[self.graph.index[v]] for v in ids]

    def shortest(self, r: random.Random, moves: dict[int, float], window: tuple[float, float],
                 goal: Optional[list[int]] = None, tries: int = 400) -> Optional[list[int]]:
        """A fresh shortest path (house indices); goal restricts the end viewpoint (graph indices)."""
        hop_counts = sorted(moves)
        weights = [moves[h] for h in hop_counts]
        target = r.choices(hop_counts, weights)[0]
        fallback = None
        for attempt in range(tries):
            b = r.choice(goal) if goal else r.randrange(self.n)
            row = self.dist[b]
            options = [a for a in range(self.n) if window[0] <= row[a] <= window[1] and (a, b) not in self.used]
            if not options:
                continue
            a = r.choice(options)
            path = self._path(a, b)
            hops = len(path) - 1
            if hops == target or (attempt > tries // 2 and hops in moves):
                self.used.add((a, b))
                return path
            if hops in moves and fallback is None:
                fallback = (a, b, path)
        if fallback is not None:
            self.used.add((fallback[0], fallback[1]))
            return fallback[2]
        return None

    def waypoint_path(self, r: random.Random, tries: int = 200) -> Optional[list[int]]:
        """A longer RxR-style path: two shortest paths joined at a waypoint, without revisits."""
        lo, hi = RXR_MOVES
        for _ in range(tries):
            a, w, b = (r.randrange(self.n) for _ in range(3))
            if len({a, w, b}) < 3 or not (np.isfinite(self.dist[a, w]) and np.isfinite(self.dist[w, b])):
                continue
            first, second = self._path(a, w), self._path(w, b)
            path = first + second[1:]
            if len(set(path)) != len(path) or not lo <= len(path) - 1 <= hi:
                continue
            length = float(self.dist[a, w] + self.dist[w, b])
            if RXR_DISTANCE[0] <= length <= RXR_DISTANCE[1]:
                return path
        return None


def path_length(house: House, path: list[int]) -> float:
    return float(sum(np.linalg.norm(np.subtract(house.viewpoints[a].pos, house.viewpoints[b].pos))
                     for a, b in zip(path, path[1:])))


FACING_HALF = math.radians(25.0)  # "facing the X": X overlaps this window around the start heading
FACING_RANGE = 4.5


def _facing(house: House, view: SceneView, vp: int, heading: float):
    for _, ent in view.in_window(vp, heading, FACING_HALF, 0.0, math.radians(30.0)):
        if ent.obj is not None and ent.obj.name != "door" and ent.obj.placement != "ceiling" \
                and ent.distance < FACING_RANGE and ent.obj.room in house.viewpoint_rooms(house.viewpoints[vp]):
            return ent.obj
    return None


def r2r_episode(house: House, view: SceneView, r: random.Random, path: list[int]) -> tuple[dict, list[dict]]:
    heading = round(r.uniform(0.0, 2.0 * math.pi), 3)
    facts = analyse(house, view, path, heading)
    styles = r.sample(R2R_STYLES, 3)
    texts, metas = [], []
    for style in styles:
        text, meta = realize_r2r(facts, r, style)
        texts.append(text)
        metas.append(meta)
    record = {
        "distance": round(path_length(house, path), 2),
        "scan": house.scan,
        "path": [house.viewpoints[i].id for i in path],
        "heading": heading,
        "instructions": texts,
    }
    return record, metas


def reverie_targets(house: House, view: SceneView) -> dict[int, list[int]]:
    """Object id -> viewpoints (house indices) from which it is within BBox range and in sight."""
    goals: dict[int, list[int]] = {}
    for vp in house.viewpoints:
        if not vp.included:
            continue
        for ent in view.entities.get(vp.index, []):
            obj = ent.obj
            if obj is None or not catalog.OBJECTS[obj.name].target or house.rooms[obj.room].type == STAIRWELL:
                continue
            if ent.distance <= BBOX_RANGE - 0.05:
                goals.setdefault(obj.id, []).append(vp.index)
    return goals


def reverie_episode(house: House, view: SceneView, r: random.Random, sampler: PathSampler, obj_id: int,
                    goals: list[int]) -> Optional[tuple[dict, dict]]:
    obj = house.objects[obj_id]
    # stop where a person fetching it would: a viewpoint in the object's own room
    in_room = [g for g in goals if obj.room in house.viewpoint_rooms(house.viewpoints[g])]
    ends = in_room or goals
    graph_ends = [sampler.keep.index(g) for g in ends]
    path = sampler.shortest(r, REVERIE_MOVES, REVERIE_DISTANCE, goal=graph_ends)
    if path is None:
        return None
    realized = realize_reverie(house, obj, r, len(path) - 1)
    if realized is None:
        return None
    heading = round(r.uniform(0.0, 2.0 * math.pi), 2)
    facts = analyse(house, view, path, heading)
    long_texts, long_metas = [], []
    for style in r.sample(R2R_STYLES, 3):
        text, meta = realize_r2r(facts, r, style)
        long_texts.append(text)
        long_metas.append(meta)
    record = {
        "distance": round(path_length(house, path), 2),
        "scan": house.scan,
        "heading": heading,
        "path": [house.viewpoints[i].id for i in path],
        "objId": obj.id,
        "instructions": [t for t, _ in realized],
        "instructions_l": long_texts,
    }
    meta = {
        "objId": obj.id,
        "target": obj.name,
        "room": obj.room,
        "goal_viewpoints": sorted(house.viewpoints[g].id for g in goals),
        "instructions": [m for _, m in realized],
        "instructions_l": long_metas,
    }
    return record, meta


def rxr_episodes(house: House, view: SceneView, r: random.Random, path: list[int], count: int,
                 hindi_fraction: float) -> list[tuple[dict, dict]]:
    heading = round(r.uniform(0.0, 2.0 * math.pi), 4)
    facts = analyse(house, view, path, heading)
    out = []
    for _ in range(count):
        roll = r.random()
        if roll < hindi_fraction:
            text, meta = realize_rxr_hi(facts, r)
            language = "hi-IN"
        else:
            facing = _facing(house, view, path[0], heading) if r.random() < 0.7 else None
            text, meta = realize_rxr_en(facts, r, facing)
            language = "en-IN" if r.random() < 0.45 else "en-US"
        record = {
            "scan": house.scan,
            "path": [house.viewpoints[i].id for i in path],
            "heading": heading,
            "instruction": text,
            "language": language,
        }
        out.append((record, meta))
    return out


RXR_GUIDE_FIELDS = ("instruction_id", "path_id", "scan", "path", "heading", "instruction", "language")
"""The fields of an RxR guide record that the loader reads (``dvvln.env.datasets.load_rxr``)."""


def rxr_guide_text(records: Iterable[dict]) -> str:
    """RxR guide annotations as JSON lines, one record a line, each checked for the
    guide fields."""
    lines = []
    for i, record in enumerate(records):
        missing = [name for name in RXR_GUIDE_FIELDS if name not in record]
        if missing:
            raise ValueError(f"RxR record {i} (instruction_id {record.get('instruction_id')}): "
                             f"missing field {missing[0]!r}")
        lines.append(dumps(record) + "\n")
    return "".join(lines)


def write_rxr_guide(path: Path | str, records: Iterable[dict]) -> None:
    """Write ``rxr_<split>_guide.jsonl``, or gzipped when the name ends in ``.gz`` (the
    official files' form); the same records give the same bytes."""
    path = Path(path)
    text = rxr_guide_text(records)
    if path.suffix != ".gz":
        write_text(path, text)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(gzip.compress(text.encode("utf-8"), mtime=0))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
