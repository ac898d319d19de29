"""REVERIE object annotations: ``BBox/<scan>_<viewpoint>.json``."""

from __future__ import annotations

import json
from pathlib import Path

from dvvln.env.errors import DataFormatError


class BBoxIndex:
    """Which object ids are annotated (within 3 m) at each viewpoint; loaded lazily."""

    def __init__(self, bbox_dir: Path | str):
        self.root = Path(bbox_dir)
        if not self.root.is_dir():
            raise FileNotFoundError(f"REVERIE BBox directory {self.root} does not exist")
        self._cache: dict[tuple[str, str], dict] = {}

    def entries(self, scan: str, viewpoint: str) -> dict:
        key = (scan, viewpoint)
        if key not in self._cache:
            path = self.root / f"{scan}_{viewpoint}.json"
            if not path.is_file():
                self._cache[key] = {}
            else:
                try:
                    data = json.loads(path.read_text())
                except json.JSONDecodeError as error:
                    raise DataFormatError(f"not valid JSON ({error})", file=path) from error
                if not isinstance(data, dict):
                    raise DataFormatError("expected {viewpoint: {objId: {...}}}", file=path)
                self._cache[key] = data.get(viewpoint, {}) or {}
        return self._cache[key]

    def object_ids(self, scan: str, viewpoint: str) -> set[str]:
        return {str(k) for k in self.entries(scan, viewpoint)}

    def holds(self, scan: str, viewpoint: str, object_id: str) -> bool:
        return str(object_id) in self.object_ids(scan, viewpoint)

    def object_names(self, scan: str, viewpoint: str) -> list[str]:
        return sorted({str(v.get("name", "")).strip() for v in self.entries(scan, viewpoint).values() if v.get("name")})
