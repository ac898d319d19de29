"""``build_world``: generate houses, observations and episodes and write the real layout.

The world is written into a fresh sibling directory and moved into place at the end,
so a reader never sees half a world, and rebuilding replaces an older world whole.
Every random stream is derived from (seed, purpose, house index), so the same seed
gives byte-identical files and changing one knob (say the caption noise) leaves the
houses and episodes as they were.
"""

from __future__ import annotations

import json
import random
import shutil
import string
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from dvvln.world import episodes as ep
from dvvln.world.captioner import NoiseModel
from dvvln.world.generate import generate_house
from dvvln.world.house import House, HouseShape, connectivity_records
from dvvln.world.io import write_json, write_text
from dvvln.world.observations import bbox_and_objects_for_house, captions_for_house, navigable_for_house
from dvvln.world.visibility import SceneView

GENERATOR = "dvvln.world"
GENERATOR_VERSION = "1.0.0"
SPLITS = ("train", "val_seen", "val_unseen")
SCAN_ALPHABET = string.digits + string.ascii_uppercase + string.ascii_lowercase

# stream numbers for derived seeds; never reuse one for another purpose
_IDS, _HOUSE, _VP_IDS, _R2R, _REVERIE, _RXR, _SPLIT = 1, 2, 3, 4, 5, 6, 7


@dataclass
class WorldConfig:
    """What to generate. Presets: ``WorldConfig.tiny()`` and ``WorldConfig.default()``."""

    houses: int = 60  # training houses (train + val_seen episodes)
    val_unseen_houses: int = 10
    noise: float = 0.2  # captioner noise level in [0, 1]
    size: str = "default"
    r2r_paths_per_house: int = 40
    reverie_targets_per_house: int = 16
    rxr_paths_per_house: int = 8
    rxr_instructions_per_path: int = 2
    val_seen_fraction: float = 0.1  # of a training house's episodes held out as val_seen
    hindi_fraction: float = 0.1  # of RxR records
    shape: HouseShape = field(default_factory=HouseShape)

    @classmethod
    def default(cls) -> "WorldConfig":
        return cls()

    @classmethod
    def tiny(cls) -> "WorldConfig":
        return cls(houses=2, val_unseen_houses=1, size="tiny", r2r_paths_per_house=6, reverie_targets_per_house=3,
                   rxr_paths_per_house=2, rxr_instructions_per_path=2, val_seen_fraction=0.2,
                   hindi_fraction=0.25, shape=HouseShape.tiny())

    @classmethod
    def preset(cls, size: str) -> "WorldConfig":
        if size == "tiny":
            return cls.tiny()
        if size == "default":
            return cls.default()
        raise ValueError(f"unknown world size {size!r}: expected 'tiny' or 'default'")

    def validate(self) -> None:
        if self.houses < 1:
            raise ValueError(f"houses must be at least 1, got {self.houses}")
        if self.val_unseen_houses < 0:
            raise ValueError(f"val_unseen_houses must be >= 0, got {self.val_unseen_houses}")
        NoiseModel(self.noise)
        for name in ("val_seen_fraction", "hindi_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be within [0, 1], got {value}")
        for name in ("r2r_paths_per_house", "reverie_targets_per_house", "rxr_paths_per_house",
                     "rxr_instructions_per_path"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def _stream(seed: int, purpose: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng([seed, purpose, index])


def _pyrandom(seed: int, purpose: int, index: int = 0) -> random.Random:
    state = np.random.SeedSequence([seed, purpose, index]).generate_state(2)
    return random.Random(int(state[0]) << 32 | int(state[1]))


def scan_ids(seed: int, count: int) -> list[str]:
    """Matterport-looking scan ids: 11 characters from [0-9A-Za-z], distinct."""
    rng = _stream(seed, _IDS)
    out: list[str] = []
    seen: set[str] = set()
    while len(out) < count:
        value = "".join(SCAN_ALPHABET[int(k)] for k in rng.integers(0, len(SCAN_ALPHABET), 11))
        if value not in seen:
            seen.add(value)
            out.append(value)
    return out


def _r6(x: float) -> float:
    return round(float(x), 6) + 0.0


def _round_navigable(nav: dict) -> dict:
    return {vp: {nb: {k: _r6(v) for k, v in d.items()} for nb, d in entry.items()} for vp, entry in nav.items()}


def scene_record(house: House) -> dict:
    """Side file with the ground truth the public files derive from (rooms, objects, viewpoint rooms)."""
    return {
        "scan": house.scan,
        "floor_z": [_r6(z) for z in house.floor_z],
        "rooms": [{"id": r.id, "floor": r.floor, "type": r.type,
                   "bounds": [_r6(r.x0), _r6(r.y0), _r6(r.x1), _r6(r.y1)]} for r in house.rooms],
        "doors": [{"id": d.id, "floor": d.floor, "kind": d.kind, "rooms": list(d.rooms), "axis": d.axis,
                   "c": _r6(d.c), "span": [_r6(d.lo), _r6(d.hi)]} for d in house.doors],
        "stairs": [{"id": s.id, "lower_floor": s.lower_floor, "rooms": list(s.rooms),
                    "viewpoints": [house.viewpoints[i].id for i in s.viewpoints]} for s in house.stairs],
        "objects": [{"id": o.id, "name": o.name, "room": o.room, "rooms": list(o.rooms), "floor": o.floor,
                     "center": [_r6(v) for v in o.center], "half": [_r6(v) for v in o.half],
                     "colour": o.colour, "material": o.material, "placement": o.placement, "parent": o.parent}
                    for o in house.objects],
        "viewpoints": {v.id: {"floor": v.floor, "kind": v.kind, "room": v.room,
                              "rooms": list(house.viewpoint_rooms(v)), "door": v.door, "stair": v.stair,
                              "included": v.included} for v in house.viewpoints},
    }


class _Counter:
    def __init__(self) -> None:
        self.files: dict[str, int] = {}

    def add(self, kind: str, n: int = 1) -> None:
        self.files[kind] = self.files.get(kind, 0) + n


def _prepare_out(out_dir: Path) -> Path:
    """A fresh staging directory next to out_dir (refusing to clobber something that is not a world)."""
    out_dir = Path(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise FileExistsError(f"{out_dir} exists and is not a directory")
        if any(out_dir.iterdir()) and not (out_dir / "manifest.json").is_file():
            raise FileExistsError(f"{out_dir} is not empty and holds no world manifest.json; refusing to overwrite it")
        if (out_dir / "manifest.json").is_file():
            try:
                old = json.loads((out_dir / "manifest.json").read_text())
            except json.JSONDecodeError as error:
                raise FileExistsError(f"{out_dir}/manifest.json is not valid JSON; refusing to overwrite") from error
            if not isinstance(old, dict) or old.get("generator") != GENERATOR:
                raise FileExistsError(f"{out_dir}/manifest.json was not written by {GENERATOR}; refusing to overwrite")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = out_dir.parent / f".{out_dir.name}.building"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    return staging


def _swap_in(staging: Path, out_dir: Path) -> None:
    out_dir = Path(out_dir)
    trash = out_dir.parent / f".{out_dir.name}.old"
    if trash.exists():
        shutil.rmtree(trash)
    if out_dir.exists():
        out_dir.rename(trash)
    staging.rename(out_dir)
    if trash.exists():
        shutil.rmtree(trash)


def build_world(out_dir: Path | str, seed: int, config: Optional[WorldConfig] = None,
                on_house: Optional[Callable[[int, int], None]] = None) -> dict[str, Any]:
    """Generate a world into out_dir (the real data layout) and return its manifest;
    ``on_house(done, total)`` after each house is written (progress). Nothing replaces
    out_dir until the whole world is written, so an interruption leaves it as it was."""
    config = config or WorldConfig.default()
    config.validate()
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    out_dir = Path(out_dir)
    staging = _prepare_out(out_dir)
    try:
        manifest = _build_into(staging, seed, config, on_house)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _swap_in(staging, out_dir)
    return manifest


def _build_into(root: Path, seed: int, config: WorldConfig,
                on_house: Optional[Callable[[int, int], None]] = None) -> dict[str, Any]:
    noise = NoiseModel(config.noise)
    n_houses = config.houses + config.val_unseen_houses
    scans = scan_ids(seed, n_houses)
    house_split = {scan: ("train" if h < config.houses else "val_unseen") for h, scan in enumerate(scans)}
    conn_dir = root / "matterport" / "connectivity"
    navgpt = root / "NavGPT"
    counter = _Counter()
    used_vp_ids: set[str] = set()
    r2r: dict[str, list[dict]] = {s: [] for s in SPLITS}
    reverie: dict[str, list[dict]] = {s: [] for s in SPLITS}
    rxr: dict[str, list[dict]] = {s: [] for s in SPLITS}
    meta: dict[str, dict[str, dict]] = {"r2r": {}, "reverie": {}, "rxr": {}}
    next_path = {"r2r": 1, "reverie": 1, "rxr": 1}
    next_instruction = 0
    totals = {"viewpoints": 0, "excluded_viewpoints": 0, "edges": 0, "objects": 0, "rooms": 0}

    for h, scan in enumerate(scans):
        house = generate_house(_stream(seed, _HOUSE, h), _stream(seed, _VP_IDS, h), scan, config.shape, used_vp_ids)
        view = SceneView(house)
        totals["viewpoints"] += sum(v.included for v in house.viewpoints)
        totals["excluded_viewpoints"] += sum(not v.included for v in house.viewpoints)
        totals["edges"] += sum(house.viewpoints[a].included and house.viewpoints[b].included for a, b in house.edges)
        totals["objects"] += len(house.objects)
        totals["rooms"] += len(house.rooms)

        write_json(conn_dir / f"{scan}_connectivity.json", connectivity_records(house))
        counter.add("connectivity")
        detailed, summarized, navcot = captions_for_house(house, view, noise, seed, h)
        write_json(navgpt / "observations_list" / f"{scan}.json", detailed)
        write_json(navgpt / "observations_list_summarized" / f"{scan}.json", summarized)
        counter.add("navgpt_observations")
        counter.add("navgpt_observations_summarized")
        for vp_id, views in navcot.items():
            write_json(root / "NavCoT" / "captions" / scan / vp_id / f"{scan}_{vp_id}.json", views)
        counter.add("navcot_captions", len(navcot))
        bbox, objects_list = bbox_and_objects_for_house(house, view)
        write_json(navgpt / "objects_list" / f"{scan}.json", objects_list)
        counter.add("navgpt_objects")
        write_json(navgpt / "navigable" / f"{scan}_navigable.json", _round_navigable(navigable_for_house(house)))
        counter.add("navgpt_navigable")
        for vp_id, entry in bbox.items():
            write_json(root / "REVERIE" / "BBox" / f"{scan}_{vp_id}.json", {vp_id: entry})
        counter.add("reverie_bbox", len(bbox))
        write_json(root / "world" / "scenes" / f"{scan}.json", scene_record(house))
        counter.add("scenes")

        # -- episodes ------------------------------------------------------------------
        unseen = house_split[scan] == "val_unseen"
        split_rng = _pyrandom(seed, _SPLIT, h)

        def split_of() -> str:
            if unseen:
                return "val_unseen"
            return "val_seen" if split_rng.random() < config.val_seen_fraction else "train"

        sampler = ep.PathSampler(house)
        r = _pyrandom(seed, _R2R, h)
        for _ in range(config.r2r_paths_per_house):
            path = sampler.shortest(r, ep.R2R_MOVES, ep.R2R_DISTANCE)
            if path is None:
                break
            record, metas = ep.r2r_episode(house, view, r, path)
            record["path_id"] = next_path["r2r"]
            split = split_of()
            r2r[split].append(record)
            meta["r2r"][str(record["path_id"])] = {"split": split, "scan": scan, "instructions": metas}
            next_path["r2r"] += 1

        r = _pyrandom(seed, _REVERIE, h)
        goals = ep.reverie_targets(house, view)
        candidates = sorted(goals)
        r.shuffle(candidates)
        made = 0
        for obj_id in candidates:
            if made >= config.reverie_targets_per_house:
                break
            result = ep.reverie_episode(house, view, r, sampler, obj_id, goals[obj_id])
            if result is None:
                continue
            record, emeta = result
            path_id = next_path["reverie"]
            next_path["reverie"] += 1
            split = split_of()
            record["path_id"] = path_id
            record["id"] = f"{path_id}_{record['objId']}"
            record["ix"] = len(reverie[split])
            reverie[split].append(record)
            meta["reverie"][record["id"]] = {"split": split, "scan": scan, **emeta}
            made += 1

        r = _pyrandom(seed, _RXR, h)
        for _ in range(config.rxr_paths_per_house):
            path = sampler.waypoint_path(r)
            if path is None:
                break
            path_id = next_path["rxr"]
            next_path["rxr"] += 1
            split = split_of()
            for record, emeta in ep.rxr_episodes(house, view, r, path, config.rxr_instructions_per_path,
                                                 config.hindi_fraction):
                record["path_id"] = path_id
                record["instruction_id"] = next_instruction
                next_instruction += 1
                rxr[split].append(record)
                meta["rxr"][str(record["instruction_id"])] = {"split": split, "scan": scan, "path_id": path_id,
                                                               "language": record["language"], **emeta}
        if on_house is not None:
            on_house(h + 1, n_houses)

    write_text(conn_dir / "scans.txt", "".join(f"{s}\n" for s in sorted(scans)))
    for split in SPLITS:
        write_json(root / "R2R" / f"R2R_{split}.json", r2r[split])
        write_json(root / "REVERIE" / f"REVERIE_{split}.json", reverie[split])
        ep.write_rxr_guide(root / "RxR" / f"rxr_{split}_guide.jsonl", rxr[split])
        counter.add("r2r")
        counter.add("reverie")
        counter.add("rxr")
    write_json(root / "world" / "episodes_meta.json", meta)

    splits: dict[str, dict[str, Any]] = {}
    for split in SPLITS:
        languages: dict[str, int] = {}
        for rec in rxr[split]:
            languages[rec["language"]] = languages.get(rec["language"], 0) + 1
        splits[split] = {
            "houses": sorted(s for s in scans if house_split[s] == ("val_unseen" if split == "val_unseen" else "train")),
            "r2r_paths": len(r2r[split]),
            "r2r_instructions": sum(len(rec["instructions"]) for rec in r2r[split]),
            "reverie_paths": len(reverie[split]),
            "reverie_instructions": sum(len(rec["instructions"]) for rec in reverie[split]),
            "rxr_paths": len({rec["path_id"] for rec in rxr[split]}),
            "rxr_instructions": len(rxr[split]),
            "rxr_languages": dict(sorted(languages.items())),
        }
    config_record = asdict(config)
    config_record["shape"] = {k: list(v) if isinstance(v, tuple) else v for k, v in config_record["shape"].items()}
    manifest = {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "seed": seed,
        "noise": config.noise,
        "size": config.size,
        "config": config_record,
        "scans": sorted(scans),
        "splits": splits,
        "files": dict(sorted(counter.files.items())),
        "totals": totals,
    }
    write_json(root / "manifest.json", manifest, pretty=True)
    return manifest


def with_overrides(config: WorldConfig, **changes: Any) -> WorldConfig:
    """A copy of config with the given (non-None) fields replaced."""
    return replace(config, **{k: v for k, v in changes.items() if v is not None})


__all__ = ["WorldConfig", "build_world", "scan_ids", "GENERATOR_VERSION", "with_overrides"]
