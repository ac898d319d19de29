"""REVERIE object annotations: ``BBox/<scan>_<viewpoint>.json``.

Each file lists the objects within 3 m of its viewpoint; an object counts as visible
there when it has at least one box (``visible_pos`` non-empty). REVERIE's official
evaluation (``eval_release.py`` of YuankaiQi/REVERIE) scores success and oracle
success on visible objects only, and :meth:`BBoxIndex.holds` follows it: about a
quarter of the listed objects have no box and do not count.
"""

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
        """Every object listed at the viewpoint, with or without a box."""
        return {str(k) for k in self.entries(scan, viewpoint)}

    def visible_object_ids(self, scan: str, viewpoint: str) -> set[str]:
        """The objects with at least one box at the viewpoint (the benchmark's rule)."""
        return {str(k) for k, v in self.entries(scan, viewpoint).items() if isinstance(v, dict) and v.get("visible_pos")}

    def holds(self, scan: str, viewpoint: str, object_id: str) -> bool:
        """Whether stopping at ``viewpoint`` succeeds for ``object_id``: the object is
        annotated as visible there."""
        return str(object_id) in self.visible_object_ids(scan, viewpoint)

    def goal_viewpoints(self, scan: str, viewpoints, object_id: str) -> list[str]:
        """The ``viewpoints`` of the scan from which ``object_id`` is visible."""
        return [v for v in viewpoints if self.holds(scan, v, object_id)]

    def object_names(self, scan: str, viewpoint: str) -> list[str]:
        return sorted({str(v.get("name", "")).strip() for v in self.entries(scan, viewpoint).values()
                       if isinstance(v, dict) and v.get("name")})
