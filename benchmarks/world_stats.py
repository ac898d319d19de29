"""Side-by-side statistics: real Matterport graphs / R2R against a synthetic world.

    python benchmarks/world_stats.py [--world DIR] [--data ../shared/data] [--seed 0]

Without --world a default world is built into a temporary directory first. Each
synthetic number is printed next to the real one and their ratio (synthetic / real).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from dvvln.env.data_root import default_shared_data
from dvvln.world import WorldConfig, build_world
from dvvln.world.stats import graph_stats, r2r_stats


def _rows(real: dict, synth: dict, prefix: str = ""):
    for key, value in real.items():
        other = synth.get(key)
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _rows(value, other or {}, name + ".")
        elif isinstance(value, list):
            yield name, value, other, None
        else:
            ratio = (other / value) if isinstance(other, (int, float)) and value else None
            yield name, value, other, ratio


def _fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.3f}"
    if isinstance(x, list):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    return str(x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, help="an existing world (default: build one)")
    parser.add_argument("--data", type=Path, default=default_shared_data(), help="real data root")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.data is None:
        raise SystemExit("real data not found: pass --data")
    tmp = None
    world = args.world
    if world is None:
        tmp = tempfile.TemporaryDirectory()
        world = Path(tmp.name) / "world"
        build_world(world, args.seed, WorldConfig.default())
    real_conn = args.data / "matterport" / "connectivity"
    synth_conn = world / "matterport" / "connectivity"
    tables = {
        "graph": (graph_stats(real_conn), graph_stats(synth_conn)),
        "R2R": (r2r_stats([args.data / "R2R" / "R2R_train.json"], real_conn),
                r2r_stats([world / "R2R" / "R2R_train.json"], synth_conn)),
    }
    for title, (real, synth) in tables.items():
        print(f"\n## {title}\n")
        print("| statistic | real | synthetic | synthetic / real |")
        print("|---|---|---|---|")
        for name, a, b, ratio in _rows(real, synth):
            print(f"| {name} | {_fmt(a)} | {_fmt(b)} | {'' if ratio is None else f'{ratio:.2f}'} |")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
