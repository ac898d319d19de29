"""Checks of everything a run reads, done before any model loads: every scan the
episodes need has a readable connectivity file holding their reference paths, and
the caption and object files of those scans are well formed. Each failure is one
:class:`~dvvln.env.errors.DataFormatError` naming the file, the record and the field."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

from dvvln.env.datasets import Episode
from dvvln.env.errors import DataFormatError
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder


def check_episodes(episodes: Sequence[Episode], graphs: GraphStore, file: Optional[Path | str] = None,
                   observer: Optional[ObservationBuilder] = None) -> None:
    """Load the graph of every scan ``episodes`` need (cached in ``graphs``) and check
    each episode's reference path against it; with ``observer``, read the caption and
    object files of those scans. ``file`` is the annotation file named in errors."""
    checked: set[str] = set()
    for episode in episodes:
        record = episode.extra.get("record", episode.episode_id)
        if episode.scan not in graphs:
            raise DataFormatError(f"scan {episode.scan!r} has no connectivity file {graphs.path_for(episode.scan)}",
                                  file=file, record=record, field="scan")
        graph = graphs.get(episode.scan)  # a malformed file: a DataFormatError naming it
        for step, viewpoint in enumerate(episode.reference_path):
            if viewpoint not in graph:
                raise DataFormatError(f"viewpoint {viewpoint!r} is not in scan {episode.scan!r} "
                                      f"({graphs.path_for(episode.scan)})", file=file, record=record,
                                      field=f"path[{step}]")
        if observer is not None and episode.scan not in checked:
            observer.check(episode.scan, graph.viewpoints)
        checked.add(episode.scan)
