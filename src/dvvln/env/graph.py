"""Matterport navigation graphs: connectivity files, shortest paths, geometry.

All-pairs shortest paths are computed per scan with scipy's Dijkstra the first time
a scan is used and then cached, so scoring thousands of episodes is table look-ups.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from dvvln.env.errors import DataFormatError


def wrap_angle(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    wrapped = math.fmod(angle + math.pi, 2.0 * math.pi)
    if wrapped <= 0.0:
        wrapped += 2.0 * math.pi
    return wrapped - math.pi


def heading_elevation_between(source: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """R2R convention: heading clockwise from +y in [0, 2pi), elevation above horizontal."""
    dx, dy, dz = (float(v) for v in (target - source))
    heading = math.atan2(dx, dy) % (2.0 * math.pi)
    elevation = math.atan2(dz, math.hypot(dx, dy))
    return heading, elevation


class NavGraph:
    """One scan's navigation graph (included viewpoints; edges both-way unobstructed)."""

    def __init__(self, scan: str, viewpoints: list[str], positions: np.ndarray, edges: Iterable[tuple[int, int]]):
        self.scan = scan
        self.viewpoints = list(viewpoints)
        self.index = {vp: i for i, vp in enumerate(self.viewpoints)}
        self.positions = np.asarray(positions, dtype=np.float64)
        n = len(self.viewpoints)
        adjacency: list[set[int]] = [set() for _ in range(n)]
        for i, j in edges:
            if i != j:
                adjacency[i].add(j)
                adjacency[j].add(i)
        self._adjacency = [sorted(a) for a in adjacency]
        self._dist: Optional[np.ndarray] = None
        self._pred: Optional[np.ndarray] = None

    # -- structure ---------------------------------------------------------
    def __contains__(self, viewpoint: str) -> bool:
        return viewpoint in self.index

    def __len__(self) -> int:
        return len(self.viewpoints)

    def _idx(self, viewpoint: str) -> int:
        try:
            return self.index[viewpoint]
        except KeyError:
            raise KeyError(f"viewpoint {viewpoint} is not in scan {self.scan}") from None

    def neighbors(self, viewpoint: str) -> list[str]:
        return [self.viewpoints[j] for j in self._adjacency[self._idx(viewpoint)]]

    def has_edge(self, a: str, b: str) -> bool:
        if a not in self.index or b not in self.index:
            return False
        return self.index[b] in self._adjacency[self.index[a]]

    def edge_count(self) -> int:
        return sum(len(a) for a in self._adjacency) // 2

    def position(self, viewpoint: str) -> np.ndarray:
        return self.positions[self._idx(viewpoint)]

    def edge_length(self, a: str, b: str) -> float:
        return float(np.linalg.norm(self.position(a) - self.position(b)))

    def heading_elevation(self, a: str, b: str) -> tuple[float, float]:
        return heading_elevation_between(self.position(a), self.position(b))

    # -- shortest paths -----------------------------------------------------
    def _ensure_paths(self) -> None:
        if self._dist is not None:
            return
        n = len(self.viewpoints)
        rows, cols, weights = [], [], []
        for i, neighbours in enumerate(self._adjacency):
            for j in neighbours:
                rows.append(i)
                cols.append(j)
                # a zero weight would read as "no edge" in a sparse matrix
                weights.append(max(float(np.linalg.norm(self.positions[i] - self.positions[j])), 1e-9))
        matrix = csr_matrix((weights, (rows, cols)), shape=(n, n))
        self._dist, self._pred = dijkstra(matrix, directed=False, return_predecessors=True)

    @property
    def distances(self) -> np.ndarray:
        """All-pairs shortest-path distances in metres (inf when disconnected)."""
        self._ensure_paths()
        assert self._dist is not None
        return self._dist

    def distance(self, a: str, b: str) -> float:
        return float(self.distances[self._idx(a), self._idx(b)])

    def shortest_path(self, a: str, b: str) -> list[str]:
        self._ensure_paths()
        assert self._pred is not None
        source, target = self._idx(a), self._idx(b)
        if source == target:
            return [a]
        if not np.isfinite(self._dist[source, target]):
            raise ValueError(f"no path from {a} to {b} in scan {self.scan}")
        path = [target]
        while path[-1] != source:
            path.append(int(self._pred[source, path[-1]]))
        return [self.viewpoints[i] for i in reversed(path)]

    def path_length(self, path: list[str]) -> float:
        return float(sum(self.edge_length(a, b) for a, b in zip(path, path[1:]) if a != b))


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def load_connectivity(path: Path | str, scan: Optional[str] = None) -> NavGraph:
    """Read ``<scan>_connectivity.json`` into a NavGraph (only included viewpoints)."""
    path = Path(path)
    if scan is None:
        scan = path.name.replace("_connectivity.json", "")
    try:
        records = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DataFormatError(f"not valid JSON ({error})", file=path) from error
    if not isinstance(records, list):
        raise DataFormatError("expected a list of viewpoint records", file=path)
    ids, poses, included = [], [], []
    for i, record in enumerate(records):
        for key in ("image_id", "pose", "included", "unobstructed"):
            if not isinstance(record, dict) or key not in record:
                raise DataFormatError("missing field", file=path, record=i, field=key)
        if not isinstance(record["image_id"], str) or not record["image_id"]:
            raise DataFormatError("must be a non-empty string", file=path, record=i, field="image_id")
        pose = record["pose"]
        if not (isinstance(pose, list) and len(pose) == 16 and all(_is_number(v) for v in pose)):
            raise DataFormatError("pose must be 16 numbers", file=path, record=record["image_id"], field="pose")
        row = record["unobstructed"]
        if not isinstance(row, list) or len(row) != len(records):
            count = f"{len(row)} entries" if isinstance(row, list) else f"a {type(row).__name__}"
            raise DataFormatError(f"has {count}, expected a list of {len(records)}",
                                  file=path, record=record["image_id"], field="unobstructed")
        ids.append(record["image_id"])
        poses.append((pose[3], pose[7], pose[11]))
        included.append(bool(record["included"]))
    keep = [i for i in range(len(records)) if included[i]]
    new_index = {old: new for new, old in enumerate(keep)}
    edges = []
    for old_i in keep:
        row = records[old_i]["unobstructed"]
        for old_j, free in enumerate(row):
            if free and old_j in new_index and old_j > old_i and records[old_j]["unobstructed"][old_i]:
                edges.append((new_index[old_i], new_index[old_j]))
    return NavGraph(scan, [ids[i] for i in keep], np.array([poses[i] for i in keep]), edges)


class GraphStore:
    """Lazily loaded, cached graphs for every scan under a connectivity directory."""

    def __init__(self, connectivity_dir: Path | str):
        self.root = Path(connectivity_dir)
        if not self.root.is_dir():
            raise FileNotFoundError(f"connectivity directory {self.root} does not exist")
        self._cache: dict[str, NavGraph] = {}

    def scans(self) -> list[str]:
        listing = self.root / "scans.txt"
        if listing.is_file():
            return [line.strip() for line in listing.read_text().splitlines() if line.strip()]
        return sorted(p.name.replace("_connectivity.json", "") for p in self.root.glob("*_connectivity.json"))

    def path_for(self, scan: str) -> Path:
        return self.root / f"{scan}_connectivity.json"

    def get(self, scan: str) -> NavGraph:
        graph = self._cache.get(scan)
        if graph is None:
            file = self.path_for(scan)
            if not file.is_file():
                raise FileNotFoundError(f"no connectivity file for scan {scan!r}: {file}")
            graph = load_connectivity(file, scan)
            self._cache[scan] = graph
        return graph

    __getitem__ = get

    def __contains__(self, scan: str) -> bool:
        return scan in self._cache or self.path_for(scan).is_file()
