"""World build time against an I/O floor measured in the same process.

    python benchmarks/world_build.py [--size tiny|default] [--repeat 1]

The baseline rewrites the bytes of the finished world (same files, same sizes, same
atomic temp-file-and-rename writes) without generating anything, so the ratio says how
much the generation itself costs on top of putting the files on disk.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from dvvln.world import WorldConfig, build_world
from dvvln.world.io import write_text


def _rewrite(src: Path, dst: Path) -> int:
    count = 0
    for folder, _, files in os.walk(src):
        for name in files:
            path = Path(folder) / name
            write_text(dst / path.relative_to(src), path.read_text(encoding="utf-8"))
            count += 1
    return count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", choices=("tiny", "default"), default="default")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = WorldConfig.preset(args.size)
    with tempfile.TemporaryDirectory() as tmp:
        builds, floors = [], []
        for k in range(args.repeat):
            out = Path(tmp) / f"world{k}"
            started = time.perf_counter()
            manifest = build_world(out, args.seed, config)
            builds.append(time.perf_counter() - started)
            copy = Path(tmp) / f"copy{k}"
            started = time.perf_counter()
            files = _rewrite(out, copy)
            floors.append(time.perf_counter() - started)
            shutil.rmtree(copy)
            shutil.rmtree(out)
        build_s, floor_s = min(builds), min(floors)
        print(f"size={args.size} houses={len(manifest['scans'])} viewpoints={manifest['totals']['viewpoints']} files={files}")
        print(f"build {build_s:.2f} s, I/O floor {floor_s:.2f} s, build / floor = {build_s / floor_s:.1f}x")


if __name__ == "__main__":
    main()
