"""The embedded synthetic world: procedural houses written in the real data layout.

``build_world(out_dir, seed, WorldConfig.tiny())`` writes connectivity graphs, NavGPT
and NavCoT captions, REVERIE BBox files and R2R / REVERIE / RxR episodes that every
env loader reads unchanged, so the whole system runs with no download and tests have
worlds whose answers are known. See docs/world.md.
"""

from dvvln.world.build import GENERATOR_VERSION, WorldConfig, build_world, scan_ids
from dvvln.world.house import HouseShape

__all__ = ["GENERATOR_VERSION", "WorldConfig", "HouseShape", "build_world", "scan_ids"]
