"""Shared fixtures: real data (skipped cleanly when absent) and hand-built graphs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from dvvln.env.data_root import DATA_ENV_VAR, default_shared_data


def _real_data_root() -> Path | None:
    value = os.environ.get(DATA_ENV_VAR)
    if value and (Path(value) / "matterport" / "connectivity").is_dir():
        return Path(value)
    return default_shared_data()


@pytest.fixture(scope="session")
def real_data() -> Path:
    root = _real_data_root()
    if root is None:
        pytest.skip("real data not found (set DVVLN_DATA or provide ../shared/data)")
    return root


def write_connectivity(folder: Path, scan: str, nodes: dict[str, tuple[float, float, float]], edges, excluded=()):
    """Write a Matterport-style connectivity file for a hand-built graph."""
    folder.mkdir(parents=True, exist_ok=True)
    names = list(nodes)
    index = {n: i for i, n in enumerate(names)}
    free = [[False] * len(names) for _ in names]
    for a, b in edges:
        free[index[a]][index[b]] = free[index[b]][index[a]] = True
    records = []
    for name in names:
        x, y, z = nodes[name]
        pose = [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]
        records.append(
            {
                "image_id": name,
                "pose": pose,
                "included": name not in excluded,
                "unobstructed": free[index[name]],
                "visible": free[index[name]],
                "height": 1.5,
            }
        )
    (folder / f"{scan}_connectivity.json").write_text(json.dumps(records))
    return folder


LINE_NODES = {"A": (0.0, 0.0, 1.5), "B": (0.0, 2.0, 1.5), "C": (0.0, 4.0, 1.5), "D": (0.0, 6.0, 1.5), "E": (2.0, 2.0, 1.5)}
LINE_EDGES = [("A", "B"), ("B", "C"), ("C", "D"), ("B", "E")]


@pytest.fixture
def line_world(tmp_path: Path) -> Path:
    """A data root with one scan: A-B-C-D along +y (2 m apart) and a branch B-E along +x."""
    root = tmp_path / "world"
    write_connectivity(root / "matterport" / "connectivity", "scanA", LINE_NODES, LINE_EDGES)
    (root / "matterport" / "connectivity" / "scans.txt").write_text("scanA\n")
    r2r = [
        {"scan": "scanA", "path_id": 7, "path": ["A", "B", "C", "D"], "heading": 0.0, "distance": 6.0,
         "instructions": ["Walk straight past the sofa and stop at the door.", "Go forward twice.", "Head to the end of the hall."]},
        {"scan": "scanA", "path_id": 8, "path": ["E", "B", "A"], "heading": 4.71238898, "distance": 4.0,
         "instructions": ["Walk to the hall and turn left.", "Go back to the start.", "Leave the office."]},
    ]
    (root / "R2R").mkdir(parents=True)
    (root / "R2R" / "R2R_val_seen.json").write_text(json.dumps(r2r))
    return root


@pytest.fixture
def one_thread():
    """Tiny models run fastest on one thread, and on a shared 2-core machine extra
    OpenMP threads spin against other jobs. Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


@pytest.fixture(scope="session")
def tiny_llama(tmp_path_factory) -> Path:
    """A tiny randomly initialised Llama (seed 0), built once per pytest run; tests
    only read it (a module needing another seed or shape builds its own)."""
    from dvvln.llm.tiny import build_tiny_llama

    return build_tiny_llama(tmp_path_factory.mktemp("tiny-llama") / "model", seed=0)
