"""Statistics that compare a world with the real data: graph shape and R2R episode shape.

Both sides are read through the env loaders from files, so the numbers describe what
every consumer actually sees.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from dvvln.env.graph import GraphStore, wrap_angle


def graph_stats(connectivity_dir: Path | str, scans: Optional[Iterable[str]] = None) -> dict:
    """Viewpoints per scan, degree distribution, edge lengths, connected components."""
    store = GraphStore(connectivity_dir)
    names = list(scans) if scans is not None else store.scans()
    sizes, degrees, lengths, components, rises = [], [], [], [], []
    for scan in names:
        graph = store.get(scan)
        sizes.append(len(graph))
        for vp in graph.viewpoints:
            neighbours = graph.neighbors(vp)
            degrees.append(len(neighbours))
            for other in neighbours:
                if other > vp:
                    lengths.append(graph.edge_length(vp, other))
                    dz = abs(float(graph.position(other)[2] - graph.position(vp)[2]))
                    rises.append(dz)
        dist = graph.distances
        seen = np.zeros(len(graph), dtype=bool)
        count = 0
        for i in range(len(graph)):
            if not seen[i]:
                count += 1
                seen |= np.isfinite(dist[i])
        components.append(count)
    deg = np.array(degrees)
    el = np.array(lengths)
    hist = np.bincount(np.minimum(deg, 10), minlength=11) / max(1, len(deg))
    return {
        "scans": len(names),
        "viewpoints_per_scan": {"mean": float(np.mean(sizes)), "median": float(np.median(sizes)),
                                "min": int(np.min(sizes)), "max": int(np.max(sizes))},
        "degree": {"mean": float(deg.mean()), "median": float(np.median(deg)),
                   "histogram_1_to_10plus": [round(float(x), 3) for x in hist[1:]]},
        "edge_length": {"mean": float(el.mean()), "median": float(np.median(el)),
                        "p5": float(np.percentile(el, 5)), "p95": float(np.percentile(el, 95))},
        "stair_edges_fraction": float(np.mean(np.array(rises) > 0.5)) if rises else 0.0,
        "components_per_scan": {"mean": float(np.mean(components)), "max": int(np.max(components))},
    }


_WORD = re.compile(r"[a-z]+")


def r2r_stats(files: Iterable[Path | str], connectivity_dir: Optional[Path | str] = None) -> dict:
    """Reference-path length (viewpoints, metres), instruction length and vocabulary."""
    records = []
    for file in files:
        records.extend(json.loads(Path(file).read_text()))
    n_vps = Counter(len(r["path"]) for r in records)
    dist = np.array([float(r["distance"]) for r in records])
    words: list[int] = []
    vocab: Counter = Counter()
    for r in records:
        for text in r["instructions"]:
            tokens = _WORD.findall(text.lower())
            words.append(len(tokens))
            vocab.update(tokens)
    out = {
        "paths": len(records),
        "instructions": len(words),
        "path_viewpoints": {str(k): round(v / len(records), 3) for k, v in sorted(n_vps.items())},
        "distance": {"mean": float(dist.mean()), "median": float(np.median(dist)),
                     "p5": float(np.percentile(dist, 5)), "p95": float(np.percentile(dist, 95))},
        "instruction_words": {"mean": float(np.mean(words)), "median": float(np.median(words))},
        "vocabulary": len(vocab),
    }
    if connectivity_dir is not None:
        store = GraphStore(connectivity_dir)
        shortest = 0
        turns: list[float] = []
        for r in records:
            graph = store.get(r["scan"])
            path = r["path"]
            if abs(graph.path_length(path) - graph.distance(path[0], path[-1])) < 1e-6:
                shortest += 1
            headings = [graph.heading_elevation(a, b)[0] for a, b in zip(path, path[1:])]
            turns.extend(abs(wrap_angle(b - a)) for a, b in zip(headings, headings[1:]))
        out["shortest_path_fraction"] = shortest / len(records)
        t = np.degrees(np.array(turns))
        # turns between consecutive moves, in the env's direction classes (30 / 90 degrees)
        out["interior_turns"] = {"forward": float(np.mean(t <= 30)), "left_or_right": float(np.mean((t > 30) & (t <= 90))),
                                 "back": float(np.mean(t > 90))}
    return out
