"""Navigation-core speed: load all 90 graphs and score R2R val_seen.

Prints absolute times and the ratio against a straightforward networkx baseline
(per-query Dijkstra) run in the same process, since these machines are noisy.

    python benchmarks/bench_env.py [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import time

import networkx as nx

from dvvln.env import data_root as layout
from dvvln.env.agents import ForwardHeuristicAgent, run_agent
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.nav_env import NavEnv
from dvvln.env.observations import ObservationBuilder
from dvvln.env.submission import score_predictions, trajectory_viewpoints


def networkx_graphs(root):
    graphs = {}
    for path in sorted(layout.connectivity_dir(root).glob("*_connectivity.json")):
        records = json.loads(path.read_text())
        graph = nx.Graph()
        for i, r in enumerate(records):
            if not r["included"]:
                continue
            for j, free in enumerate(r["unobstructed"]):
                if free and records[j]["included"]:
                    a, b = r["pose"], records[j]["pose"]
                    d = ((a[3] - b[3]) ** 2 + (a[7] - b[7]) ** 2 + (a[11] - b[11]) ** 2) ** 0.5
                    graph.add_edge(r["image_id"], records[j]["image_id"], weight=d)
        graphs[path.name.split("_")[0]] = graph
    return graphs


def networkx_score(episodes, predictions, graphs):
    """Baseline: NE/SR/OSR/SPL with a Dijkstra call per query (no cache)."""
    totals = {"SR": 0.0, "SPL": 0.0}
    for e in episodes:
        g = graphs[e.scan]
        path = trajectory_viewpoints(predictions[e.episode_id])
        ne = nx.dijkstra_path_length(g, path[-1], e.goal_viewpoint)
        min(nx.dijkstra_path_length(g, v, e.goal_viewpoint) for v in path)
        shortest = nx.dijkstra_path_length(g, e.start_viewpoint, e.goal_viewpoint)
        tl = sum(g[a][b]["weight"] for a, b in zip(path, path[1:]) if a != b)
        sr = float(ne < 3.0)
        totals["SR"] += sr
        totals["SPL"] += sr * shortest / max(tl, shortest)
    return totals


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=None)
    args = parser.parse_args()
    root = layout.resolve_data_root(args.data)

    start = time.perf_counter()
    store = GraphStore(layout.connectivity_dir(root))
    for scan in store.scans():
        store.get(scan).distances  # load + all-pairs shortest paths
    ours_load = time.perf_counter() - start

    start = time.perf_counter()
    nx_graphs = networkx_graphs(root)
    nx_load = time.perf_counter() - start

    episodes = load_episodes(root, "r2r", "val_seen")
    env = NavEnv(episodes, store, ObservationBuilder(NavGPTCaptions(root)))
    predictions = run_agent(env, ForwardHeuristicAgent())

    start = time.perf_counter()
    scores, metrics = score_predictions(predictions, episodes, store, bootstrap=1000)
    ours_score = time.perf_counter() - start

    start = time.perf_counter()
    networkx_score(episodes, predictions, nx_graphs)
    nx_score = time.perf_counter() - start

    print(f"load 90 graphs + all-pairs shortest paths: {ours_load:.3f} s   (networkx graph build only: {nx_load:.3f} s, ratio {nx_load / ours_load:.2f}x)")
    print(f"score R2R val_seen ({len(episodes)} episodes, all 8 metrics + 1000 bootstrap CIs): {ours_score:.3f} s")
    print(f"networkx per-query baseline (NE/SR/OSR/SPL only): {nx_score:.3f} s   ratio {nx_score / ours_score:.2f}x")
    print(f"per 1,000 episodes: {ours_score / len(episodes) * 1000:.3f} s")


if __name__ == "__main__":
    main()
