"""The per-house records of the vision-to-text files, in the real files' layouts.

From one ``SceneView`` come the NavGPT 8-sector captions and their summaries, the NavCoT
36-view captions (``captions_for_house``, through the noisy captioner with per-viewpoint
seeded streams), the NavGPT navigable maps (``navigable_for_house``) and, noise-free,
the NavGPT objects_list and the REVERIE BBox entries with their pixel boxes in the 36
views (``bbox_and_objects_for_house``). ``build`` writes them to disk.
"""

from __future__ import annotations

import math
import random
from typing import Optional

import numpy as np

from dvvln.world.captioner import Captioner, NoiseModel
from dvvln.world.geometry import angular_span, heading_of, wrap
from dvvln.world.house import House, Obj
from dvvln.world.visibility import (BBOX_RANGE, FOCAL, IMAGE_H, IMAGE_W, LAYER_ELEVATIONS, LAYER_HALF, SECTOR_HALF,
                                    VIEW_ELEVATIONS, VIEW_HALF, VIEW_HEADINGS, SceneView)


def _caption_rng(seed: int, house_index: int, vp_index: int, stream: int) -> random.Random:
    state = np.random.SeedSequence([seed, 7001, stream, house_index, vp_index]).generate_state(2)
    return random.Random(int(state[0]) << 32 | int(state[1]))


def floor_covering(house: House, seed: int, house_index: int) -> dict[int, str]:
    r = _caption_rng(seed, house_index, 0, 99)
    out = {}
    for room in house.rooms:
        if room.type in ("bathroom", "toilet", "kitchen", "laundry room"):
            out[room.id] = r.choice(("tiled", "white tiled", "grey tiled"))
        elif room.type in ("bedroom", "family room", "office"):
            out[room.id] = r.choice(("carpeted", "wooden", "beige carpeted"))
        else:
            out[room.id] = r.choice(("wooden", "hardwood", "marble"))
    return out


_SECTOR_H = np.repeat(np.radians(45.0 * np.arange(8)), 3)
_SECTOR_E = np.tile(np.array([e for _, e in LAYER_ELEVATIONS]), 8)
_SUMMARY_H = np.radians(45.0 * np.arange(8))
_VIEW_H = np.array(VIEW_HEADINGS)
_VIEW_E = np.array(VIEW_ELEVATIONS)


def captions_for_house(house: House, view: SceneView, noise: NoiseModel, seed: int, house_index: int):
    """(observations_list, observations_list_summarized, NavCoT captions per viewpoint)."""
    captioner = Captioner(view, noise, floor_covering(house, seed, house_index))
    detailed: dict[str, list[str]] = {}
    summarized: dict[str, list[str]] = {}
    navcot: dict[str, dict[str, str]] = {}
    for vp in house.viewpoints:
        if not vp.included:
            continue
        r = _caption_rng(seed, house_index, vp.index, 1)
        sector_hits = view.in_windows(vp.index, _SECTOR_H, SECTOR_HALF, _SECTOR_E, LAYER_HALF)
        sectors = []
        for i in range(8):
            lines = [f"{name}: {captioner.caption(r, vp, _SECTOR_H[3 * i], sector_hits[3 * i + k], name)}"
                     for k, (name, _) in enumerate(LAYER_ELEVATIONS)]
            sectors.append("\n".join(lines))
        detailed[vp.id] = sectors
        summary_hits = view.in_windows(vp.index, _SUMMARY_H, SECTOR_HALF, np.zeros(8), math.radians(60.0))
        summarized[vp.id] = [captioner.summary(r, vp, _SUMMARY_H[i], summary_hits[i]) for i in range(8)]
        view_hits = view.in_windows(vp.index, _VIEW_H, VIEW_HALF, _VIEW_E, LAYER_HALF)
        navcot[vp.id] = {f"{house.scan}_{vp.id}_{ix}": captioner.caption(r, vp, VIEW_HEADINGS[ix], view_hits[ix],
                                                                         ("down", "middle", "top")[ix // 12])
                         for ix in range(36)}
    return detailed, summarized, navcot


def _nearest_view_offsets(heading: float, elevation: float) -> tuple[float, float]:
    step = math.radians(30.0)
    dh = heading - round(heading / step) * step
    de = elevation - min((-step, 0.0, step), key=lambda e: abs(elevation - e))
    return dh, de


def navigable_for_house(house: House) -> dict[str, dict[str, dict[str, float]]]:
    """NavGPT navigable map: absolute heading/elevation (rad), angular distance to the nearest view, 3-D distance."""
    adj = house.neighbours()
    out: dict[str, dict[str, dict[str, float]]] = {}
    for vp in house.viewpoints:
        if not vp.included:
            continue
        entry = {}
        for j in adj[vp.index]:
            other = house.viewpoints[j]
            if not other.included:
                continue
            d = np.array(other.pos) - np.array(vp.pos)
            horiz = math.hypot(d[0], d[1])
            heading = float(heading_of(d[0], d[1]))
            elevation = math.atan2(d[2], horiz)
            dh, de = _nearest_view_offsets(heading, elevation)
            entry[other.id] = {
                "heading": heading,
                "elevation": elevation,
                "ang_dis": math.hypot(dh, de),
                "distance": float(np.linalg.norm(d)),
            }
        out[vp.id] = entry
    return out


def _view_axes(headings: list[float], elevations: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward, right and up unit vectors (rows) of each view's camera."""
    h = np.asarray(headings)
    e = np.asarray(elevations)
    sh, ch, se, ce = np.sin(h), np.cos(h), np.sin(e), np.cos(e)
    forward = np.stack([sh * ce, ch * ce, se], axis=1)
    right = np.stack([ch, -sh, np.zeros_like(h)], axis=1)
    up = np.stack([-sh * se, -ch * se, ce], axis=1)
    return forward, right, up


_AXES = _view_axes(VIEW_HEADINGS, VIEW_ELEVATIONS)


def project_views(points: np.ndarray) -> list[Optional[list[int]]]:
    """Clipped pixel box [x, y, w, h] of camera-relative points in each of the 36 views (None: not in view)."""
    forward, right, up = _AXES
    z = points @ forward.T  # (points, views)
    keep = z > 0.05
    safe = np.where(keep, z, 1.0)
    u = IMAGE_W / 2.0 + FOCAL * (points @ right.T) / safe
    v = IMAGE_H / 2.0 - FOCAL * (points @ up.T) / safe
    x0 = np.maximum(0.0, np.where(keep, u, np.inf).min(axis=0))
    x1 = np.minimum(float(IMAGE_W), np.where(keep, u, -np.inf).max(axis=0))
    y0 = np.maximum(0.0, np.where(keep, v, np.inf).min(axis=0))
    y1 = np.minimum(float(IMAGE_H), np.where(keep, v, -np.inf).max(axis=0))
    ok = keep.any(axis=0) & (x1 - x0 >= 1.0) & (y1 - y0 >= 1.0)
    out: list[Optional[list[int]]] = []
    for ix in range(len(ok)):
        if not ok[ix]:
            out.append(None)
            continue
        out.append([int(round(x0[ix])), int(round(y0[ix])), int(round(x1[ix] - x0[ix])), int(round(y1[ix] - y0[ix]))])
    return out


def _box_samples(obj: Obj) -> np.ndarray:
    cx, cy, cz = obj.center
    hx, hy, hz = obj.half
    pts = [(cx + sx * hx, cy + sy * hy, cz + sz * hz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    pts += [(cx + s * hx, cy, cz) for s in (-1, 1)] + [(cx, cy + s * hy, cz) for s in (-1, 1)]
    pts += [(cx, cy, cz + s * hz) for s in (-1, 1)] + [(cx, cy, cz)]
    return np.array(pts)


def bbox_name(name: str) -> str:
    """REVERIE writes multi-word object names with '#'."""
    return name.replace(" ", "#")


def bbox_and_objects_for_house(house: House, view: SceneView):
    """REVERIE BBox entries ({vp: {objId: {...}}}) and NavGPT objects_list ({vp: [8 dicts]})."""
    bbox: dict[str, dict[str, dict]] = {}
    objects_list: dict[str, list[dict]] = {}
    centers = np.array([o.center for o in house.objects]).reshape(-1, 3)
    floors = np.array([o.floor for o in house.objects], dtype=int)
    for vp in house.viewpoints:
        if not vp.included:
            continue
        origin = np.array(vp.pos)
        visible_ids = {e.obj.id for e in view.entities[vp.index] if e.obj is not None}
        dists = np.linalg.norm(centers - origin[None, :], axis=1)
        floors_ok = (floors == vp.floor) | ((floors == vp.floor + 1) & (vp.kind == "stairs"))
        near = [house.objects[k] for k in np.nonzero(floors_ok & (dists <= BBOX_RANGE))[0]]
        entry: dict[str, dict] = {}
        sectors: list[dict[str, dict[str, float]]] = [{} for _ in range(8)]
        for obj in sorted(near, key=lambda o: o.id):
            positions: list[int] = []
            boxes: list[list[int]] = []
            if obj.id in visible_ids:
                for ix, box in enumerate(project_views(_box_samples(obj) - origin[None, :])):
                    if box is not None:
                        positions.append(ix)
                        boxes.append(box)
                c, lo, hi = angular_span(origin, obj.corners())
                dist = round(float(np.linalg.norm(np.array(obj.center) - origin)), 2)
                for i in range(8):
                    centre = math.radians(45.0 * i)
                    rel_c = wrap(c - centre)
                    a, b = max(rel_c + lo, -SECTOR_HALF), min(rel_c + hi, SECTOR_HALF)
                    if b <= a:
                        continue
                    heading_deg = round(math.degrees(centre + (a + b) / 2.0), 2)
                    key = obj.name
                    k = 1
                    while key in sectors[i]:
                        k += 1
                        key = f"{obj.name}_{k}"
                    sectors[i][key] = {"heading": heading_deg, "distance": dist}
            entry[str(obj.id)] = {"name": bbox_name(obj.name), "visible_pos": positions, "bbox2d": boxes}
        bbox[vp.id] = entry
        objects_list[vp.id] = sectors
    return bbox, objects_list


__all__ = ["floor_covering", "captions_for_house", "navigable_for_house", "project_views", "bbox_name",
           "bbox_and_objects_for_house"]
