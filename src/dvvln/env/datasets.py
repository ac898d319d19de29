"""R2R, RxR (English) and REVERIE annotations as one Episode type."""

from __future__ import annotations

import gzip
import json
import lzma
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence

from dvvln.env import data_root as layout
from dvvln.env.errors import DataFormatError

MAX_STEPS = {"r2r": 15, "reverie": 15, "rxr": 20}
RXR_ENGLISH = ("en-US", "en-IN")


@dataclass
class Episode:
    """One instruction to follow from one start pose.

    ``goal_viewpoint`` is the end of the reference path (NE, SR and OSR are measured
    against it); for REVERIE ``target_object_id`` adds the object-based success rule.
    """

    episode_id: str
    dataset: str
    scan: str
    start_viewpoint: str
    start_heading: float
    instruction: str
    reference_path: list[str]
    path_id: str
    goal_viewpoint: str
    target_object_id: Optional[str] = None
    language: str = "en"
    max_steps: int = 15
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "episode_id": self.episode_id,
            "dataset": self.dataset,
            "scan": self.scan,
            "start_viewpoint": self.start_viewpoint,
            "start_heading": self.start_heading,
            "instruction": self.instruction,
            "reference_path": list(self.reference_path),
            "path_id": self.path_id,
            "goal_viewpoint": self.goal_viewpoint,
            "target_object_id": self.target_object_id,
            "language": self.language,
            "max_steps": self.max_steps,
        }


def _require(record: dict, key: str, kind: type | tuple, file: Path, record_id: object):
    if not isinstance(record, dict):
        raise DataFormatError("record is not an object", file=file, record=record_id)
    if key not in record:
        raise DataFormatError("missing field", file=file, record=record_id, field=key)
    value = record[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        raise DataFormatError(
            f"expected {' or '.join(k.__name__ for k in kinds)}, got {type(value).__name__}",
            file=file, record=record_id, field=key,
        )
    return value


def _check_path(path: list, file: Path, record_id: object) -> list[str]:
    if len(path) == 0 or not all(isinstance(v, str) and v for v in path):
        raise DataFormatError("must be a non-empty list of viewpoint ids", file=file, record=record_id, field="path")
    return list(path)


def _read_json_list(path: Path) -> list:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DataFormatError(f"not valid JSON ({error})", file=path) from error
    if not isinstance(data, list):
        raise DataFormatError("expected a JSON list of records", file=path)
    return data


def _route_records(path: Path, id_field: str):
    """Per JSON record: (record id, scan, path_id, route, heading, instructions), checked
    field by field. R2R and REVERIE share this shape (one route, several instructions)."""
    for i, record in enumerate(_read_json_list(path)):
        rid = record.get(id_field, f"#{i}") if isinstance(record, dict) else f"#{i}"
        label = f"{i} ({id_field} {rid})" if isinstance(record, dict) and id_field in record else f"{i}"
        scan = _require(record, "scan", str, path, rid)
        path_id = _require(record, "path_id", (int, str), path, rid)
        route = _check_path(_require(record, "path", list, path, rid), path, rid)
        heading = float(_require(record, "heading", (int, float), path, rid))
        instructions = _require(record, "instructions", list, path, rid)
        for j, text in enumerate(instructions):
            if not isinstance(text, str):
                raise DataFormatError("instructions must be strings", file=path, record=rid, field=f"instructions[{j}]")
        yield record, label, scan, path_id, route, heading, instructions


def load_r2r(path: Path | str) -> list[Episode]:
    """R2R (and the ``_enc`` variant): one episode per instruction, id ``{path_id}_{j}``."""
    path = Path(path)
    return [
        Episode(
            episode_id=f"{path_id}_{j}", dataset="r2r", scan=scan,
            start_viewpoint=route[0], start_heading=heading, instruction=text.strip(),
            reference_path=route, path_id=str(path_id), goal_viewpoint=route[-1],
            max_steps=MAX_STEPS["r2r"], extra={"distance": record.get("distance"), "record": label},
        )
        for record, label, scan, path_id, route, heading, instructions in _route_records(path, "path_id")
        for j, text in enumerate(instructions)
    ]


def open_text(path: Path | str):
    """A text file, read through gzip or xz when its name ends in .gz or .xz."""
    path = Path(path)
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8")
    if path.suffix == ".xz":
        return lzma.open(path, "rt", encoding="utf-8")
    return open(path, encoding="utf-8")


def load_rxr(path: Path | str, languages: Optional[Sequence[str]] = RXR_ENGLISH) -> list[Episode]:
    """RxR guide annotations (JSON lines, optionally gzipped); keeps ``languages`` only."""
    path = Path(path)
    episodes = []
    keep = set(languages) if languages else None
    with open_text(path) as handle:
        for line_number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            rid = f"line {line_number}"
            try:
                record = json.loads(line)
            except json.JSONDecodeError as error:
                raise DataFormatError(f"not valid JSON ({error})", file=path, record=rid) from error
            language = _require(record, "language", str, path, rid)
            if keep is not None and language not in keep:
                continue
            instruction_id = _require(record, "instruction_id", (int, str), path, rid)
            path_id = _require(record, "path_id", (int, str), path, rid)
            scan = _require(record, "scan", str, path, rid)
            route = _check_path(_require(record, "path", list, path, rid), path, rid)
            heading = float(_require(record, "heading", (int, float), path, rid))
            text = _require(record, "instruction", str, path, rid)
            episodes.append(
                Episode(
                    episode_id=f"{path_id}_{instruction_id}", dataset="rxr", scan=scan,
                    start_viewpoint=route[0], start_heading=heading, instruction=text.strip(),
                    reference_path=route, path_id=str(path_id), goal_viewpoint=route[-1],
                    language=language, max_steps=MAX_STEPS["rxr"], extra={"record": rid},
                )
            )
    return episodes


def load_reverie(path: Path | str) -> list[Episode]:
    """REVERIE v1 or v2: id ``{path_id}_{objId}_{j}``; the target object decides success."""
    path = Path(path)
    episodes = []
    for record, label, scan, path_id, route, heading, instructions in _route_records(path, "id"):
        obj_id = _require(record, "objId", (int, str), path, label)
        for j, text in enumerate(instructions):
            episodes.append(
                Episode(
                    episode_id=f"{path_id}_{obj_id}_{j}", dataset="reverie", scan=scan,
                    start_viewpoint=route[0], start_heading=heading, instruction=text.strip(),
                    reference_path=route, path_id=str(path_id), goal_viewpoint=route[-1],
                    target_object_id=str(obj_id), max_steps=MAX_STEPS["reverie"], extra={"record": label},
                )
            )
    return episodes


LOADERS = {"r2r": load_r2r, "rxr": load_rxr, "reverie": load_reverie}


def load_annotations(path: Path | str, dataset: str = "r2r") -> list[Episode]:
    dataset = dataset.lower()
    if dataset not in LOADERS:
        raise ValueError(f"unknown dataset {dataset!r}: expected one of {sorted(LOADERS)}")
    episodes = LOADERS[dataset](path)
    seen: set[str] = set()
    for episode in episodes:
        if episode.episode_id in seen:
            raise DataFormatError("duplicate episode id", file=path, record=episode.episode_id)
        seen.add(episode.episode_id)
    return episodes


HOLDOUT_SCANS = ("1pXnuDYAj8r", "S9hNv5qa7GM", "ULsKaCPVFJR", "mJXqzFtmKg4", "rPc6DW4iMge", "sKLMLpTHeUy")
"""The scan-disjoint validation houses: six of R2R train's 61 scans, drawn once with
``random.Random(0).sample(sorted(scans), 6)`` (R2R train: 551 paths, 1,654 episodes).
Choices about training (methods, mixes, schedules) are made on ``train-holdout``; an
adapter trained on ``train-rest`` never saw these houses. val_seen also has paths in
them, so for such an adapter val_seen is partly unseen."""

DERIVED_SPLITS = {"train-holdout": ("train", True), "train-rest": ("train", False)}
"""Splits cut from a file by scan: name -> (the split file, keep the holdout scans)."""


def annotation_file(root: Path | str, dataset: str = "r2r", split: str = "val_seen",
                    annotations: Optional[Path | str] = None) -> Path:
    """The file :func:`load_episodes` reads: ``annotations``, else the split's file."""
    if annotations is not None:
        return Path(annotations)
    return layout.split_file(Path(root), dataset, DERIVED_SPLITS.get(split, (split, None))[0])


def load_episodes(
    root: Path | str,
    dataset: str = "r2r",
    split: str = "val_seen",
    annotations: Optional[Path | str] = None,
) -> list[Episode]:
    """Episodes of a split under a data root; ``annotations`` overrides the split file.

    ``train-holdout`` and ``train-rest`` are train's episodes in and outside the
    :data:`HOLDOUT_SCANS` houses."""
    source, keep = DERIVED_SPLITS.get(split, (split, None))
    file = annotation_file(root, dataset, split, annotations)
    episodes = load_annotations(file, dataset)
    if keep is None:
        return episodes
    chosen = [e for e in episodes if (e.scan in HOLDOUT_SCANS) == keep]
    if keep and not chosen:
        raise DataFormatError(f"split {split}: none of the holdout scans ({', '.join(HOLDOUT_SCANS)}) occurs",
                              file=file)
    return chosen


def select(episodes: Iterable[Episode], limit: Optional[int] = None, ids: Optional[set[str]] = None) -> list[Episode]:
    chosen = [e for e in episodes if ids is None or e.episode_id in ids]
    return chosen[:limit] if limit is not None else chosen
