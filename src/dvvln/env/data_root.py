"""Where data lives. One layout for the real data and the synthetic world.

    <root>/matterport/connectivity/<scan>_connectivity.json, scans.txt
    <root>/R2R/R2R_<split>.json            (or R2R_<split>_enc.json)
    <root>/RxR/rxr_<split>_guide.jsonl[.gz]
    <root>/REVERIE/REVERIE_<split>.json    (v1) and <root>/REVERIE/data_v2/REVERIE_<split>.json
    <root>/REVERIE/BBox/<scan>_<viewpoint>.json
    <root>/NavGPT/observations_list[_summarized]/<scan>.json, objects_list/<scan>.json,
                  navigable/<scan>_navigable.json
    <root>/NavCoT/captions/<scan>/<viewpoint>/<scan>_<viewpoint>.json   (36-view layout)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

DATA_ENV_VAR = "DVVLN_DATA"


def default_shared_data() -> Optional[Path]:
    """../shared/data next to the working directory or next to the source checkout."""
    candidates = [Path.cwd() / ".." / "shared" / "data"]
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidates.append(parent / ".." / "shared" / "data")
    for candidate in candidates:
        if (candidate / "matterport" / "connectivity").is_dir():
            return candidate.resolve()
    return None


def resolve_data_root(data: Optional[os.PathLike | str] = None) -> Path:
    """--data beats $DVVLN_DATA beats ../shared/data."""
    if data is not None:
        root = Path(data).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(f"data root {root} does not exist")
        return root.resolve()
    env_value = os.environ.get(DATA_ENV_VAR)
    if env_value:
        root = Path(env_value).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(f"${DATA_ENV_VAR}={env_value} is not a directory")
        return root.resolve()
    shared = default_shared_data()
    if shared is None:
        raise FileNotFoundError(
            f"no data root: pass --data DIR, set ${DATA_ENV_VAR}, or build a synthetic "
            "world with `dvvln world build --out DIR`"
        )
    return shared


def connectivity_dir(root: Path) -> Path:
    return Path(root) / "matterport" / "connectivity"


def navgpt_dir(root: Path) -> Path:
    return Path(root) / "NavGPT"


def navcot_captions_dir(root: Path) -> Path:
    return Path(root) / "NavCoT" / "captions"


def bbox_dir(root: Path) -> Path:
    return Path(root) / "REVERIE" / "BBox"


def split_file(root: Path, dataset: str, split: str) -> Path:
    """The annotation file for a dataset split, trying the known name variants."""
    root = Path(root)
    dataset = dataset.lower()
    if dataset == "r2r":
        options = [root / "R2R" / f"R2R_{split}.json", root / "R2R" / f"R2R_{split}_enc.json"]
    elif dataset == "rxr":
        options = [
            root / "RxR" / f"rxr_{split}_guide.jsonl",
            root / "RxR" / f"rxr_{split}_guide.jsonl.gz",
        ]
    elif dataset == "reverie":
        options = [
            root / "REVERIE" / f"REVERIE_{split}.json",
            root / "REVERIE" / "data_v2" / f"REVERIE_{split}.json",
        ]
    else:
        raise ValueError(f"unknown dataset {dataset!r}: expected r2r, rxr or reverie")
    for option in options:
        if option.is_file():
            return option
    raise FileNotFoundError(
        f"no {dataset} annotations for split {split!r}; looked for "
        + ", ".join(str(o) for o in options)
    )
