"""What each viewpoint sees: the camera, and the visible entities of a house.

For every viewpoint ``SceneView`` finds the visible entities (objects, doors and
openings with the room behind them, staircases) by line of sight and projects them to
heading and elevation spans, once per house; the captioner and every file of
``observations`` query those spans through view windows, so every file describes the
same scene. This module also owns the Matterport simulator camera REVERIE uses and the
ranges within which things are captioned or listed in BBox files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from dvvln.world.geometry import angular_span, angular_spans, wrap
from dvvln.world.house import House, Obj, Viewpoint


# Matterport simulator camera used by REVERIE: 640x480, vertical field of view 60 degrees.
IMAGE_W, IMAGE_H = 640, 480
VFOV = math.radians(60.0)
FOCAL = (IMAGE_H / 2.0) / math.tan(VFOV / 2.0)
HFOV = 2.0 * math.atan((IMAGE_W / 2.0) / FOCAL)
BBOX_RANGE = 3.0  # REVERIE lists the objects within 3 m of a viewpoint
CAPTION_RANGE = 7.5  # how far the captioner still names things
VIEW_HEADINGS = [math.radians((ix % 12) * 30.0) for ix in range(36)]
VIEW_ELEVATIONS = [math.radians((ix // 12 - 1) * 30.0) for ix in range(36)]
SECTOR_HALF = math.radians(22.5)
VIEW_HALF = math.radians(30.0)
LAYER_ELEVATIONS = (("down", -math.radians(30.0)), ("middle", 0.0), ("top", math.radians(30.0)))
LAYER_HALF = math.radians(30.0)

SMALL_THINGS = {"pillow", "lamp", "vase", "sink", "microwave", "computer", "towel", "clock", "laundry basket"}


@dataclass
class Entity:
    """One visible thing from one viewpoint."""

    kind: str  # "object", "opening" or "stairs"
    name: str
    obj: Optional[Obj]
    heading: float  # centre heading (rad, [0, 2pi))
    lo: float  # horizontal span offsets from the centre heading (rad)
    hi: float
    elo: float  # elevation span (rad)
    ehi: float
    distance: float  # metres, 3-D, to the centre
    weight: float
    beyond: Optional[int] = None  # room seen through a door or opening
    direction: str = ""  # stairs: "up" or "down"
    room: Optional[int] = None


class SceneView:
    """Per-viewpoint visible entities of one house, computed once and shared by all writers."""

    def __init__(self, house: House):
        self.house = house
        self.entities: dict[int, list[Entity]] = {}
        self._arrays: dict[int, tuple[np.ndarray, ...]] = {}
        self._compute()

    # -- visibility ------------------------------------------------------------------
    def _compute(self) -> None:
        house = self.house
        by_floor: dict[int, list[Obj]] = {}
        for obj in house.objects:
            by_floor.setdefault(obj.floor, []).append(obj)
        samples_cache: dict[int, np.ndarray] = {}
        self._corners = {obj.id: obj.corners() for obj in house.objects}
        for obj in house.objects:
            x0, y0, x1, y1 = obj.footprint()
            cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
            sx, sy = 0.8 * (x1 - x0) / 2.0, 0.8 * (y1 - y0) / 2.0
            samples_cache[obj.id] = np.array([[cx, cy], [cx - sx, cy - sy], [cx + sx, cy - sy],
                                              [cx - sx, cy + sy], [cx + sx, cy + sy]])
        for vp in house.viewpoints:
            if not vp.included:
                continue
            self.entities[vp.index] = self._entities_for(vp, by_floor, samples_cache)
            ents = self.entities[vp.index]
            self._arrays[vp.index] = (
                np.array([e.heading for e in ents]), np.array([e.lo for e in ents]), np.array([e.hi for e in ents]),
                np.array([e.elo for e in ents]), np.array([e.ehi for e in ents]), np.array([e.weight for e in ents]),
            )

    def _floors_seen(self, vp: Viewpoint) -> list[int]:
        if vp.kind == "stairs":
            return [vp.floor, vp.floor + 1]
        return [vp.floor]

    def _entities_for(self, vp: Viewpoint, by_floor: dict[int, list[Obj]], samples: dict[int, np.ndarray]) -> list[Entity]:
        house = self.house
        origin = np.array(vp.pos)
        own_rooms = house.viewpoint_rooms(vp)
        ents: list[Entity] = []
        for floor in self._floors_seen(vp):
            objs = [o for o in by_floor.get(floor, [])
                    if math.hypot(o.center[0] - origin[0], o.center[1] - origin[1]) <= CAPTION_RANGE]
            if vp.kind == "stairs":
                objs = [o for o in objs if o.room in own_rooms]
            if not objs:
                continue
            pts = np.concatenate([samples[o.id] for o in objs])
            clear = house.walls[floor].clear(np.repeat(origin[None, :2], len(pts), axis=0), pts).reshape(len(objs), 5)
            seen = []
            for obj, ok in zip(objs, clear):
                if vp.kind == "doorway" and obj.name == "door" and set(obj.rooms) == set(own_rooms):
                    dx, dy = obj.center[0] - origin[0], obj.center[1] - origin[1]
                    if math.hypot(dx, dy) < 0.3:
                        continue  # the door the viewpoint stands in
                # objects of one's own (convex) room are always in sight; others need a clear line
                if ok.any() or obj.room in own_rooms:
                    seen.append(obj)
            if seen:
                ents.extend(self._object_entities(origin, seen, own_rooms))
        ents.extend(self._opening_entities(vp, origin, own_rooms))
        ents.extend(self._stair_entities(vp, origin))
        return ents

    def _object_entities(self, origin: np.ndarray, objs: list[Obj], own_rooms: tuple[int, ...]) -> list[Entity]:
        corners = np.stack([self._corners[o.id] for o in objs])
        c, lo, hi, elo, ehi = angular_spans(origin, corners)
        centers = np.array([o.center for o in objs])
        dists = np.linalg.norm(centers - origin[None, :], axis=1)
        out = []
        for k, obj in enumerate(objs):
            weight = 0.6 if obj.name in SMALL_THINGS else 1.0
            beyond = None
            if obj.name == "door":
                weight = 1.3
                beyond = next((r for r in obj.rooms if r not in own_rooms), None)
                if beyond is None:
                    beyond = obj.rooms[1] if obj.rooms[0] in own_rooms else obj.rooms[0]
            out.append(Entity("object", obj.name, obj, float(c[k]), float(lo[k]), float(hi[k]), float(elo[k]),
                              float(ehi[k]), float(dists[k]), weight, beyond=beyond, room=obj.room))
        return out

    def _opening_entities(self, vp: Viewpoint, origin: np.ndarray, own_rooms: tuple[int, ...]) -> list[Entity]:
        house = self.house
        out = []
        for door in house.doors:
            if door.kind != "opening" or door.floor not in self._floors_seen(vp):
                continue
            if vp.door == door.id:
                continue
            cx, cy = door.center
            if math.hypot(cx - origin[0], cy - origin[1]) > CAPTION_RANGE:
                continue
            if not house.walls[door.floor].clear(origin[None, :2], np.array([[cx, cy]]))[0]:
                continue
            w = (door.hi - door.lo) / 2.0
            half = (0.02, w) if door.axis == "v" else (w, 0.02)
            z0 = house.floor_z[door.floor]
            corners = np.array([[cx + sx * half[0], cy + sy * half[1], z0 + z] for sx in (-1, 1) for sy in (-1, 1)
                                for z in (0.0, 2.1)])
            c, lo, hi = angular_span(origin, corners)
            horiz = np.maximum(np.hypot(corners[:, 0] - origin[0], corners[:, 1] - origin[1]), 0.05)
            elev = np.arctan2(corners[:, 2] - origin[2], horiz)
            beyond = next((r for r in door.rooms if r not in own_rooms), door.rooms[1])
            out.append(Entity("opening", "doorway", None, c, lo, hi, float(elev.min()), float(elev.max()),
                              float(math.hypot(cx - origin[0], cy - origin[1])), 1.2, beyond=beyond, room=door.rooms[0]))
        return out

    def _stair_entities(self, vp: Viewpoint, origin: np.ndarray) -> list[Entity]:
        house = self.house
        out = []
        for stair in house.stairs:
            z_lo = house.floor_z[stair.lower_floor]
            z_hi = house.floor_z[stair.lower_floor + 1]
            fx, fy = stair.foot
            tx, _ = stair.top
            if vp.kind == "stairs" and vp.stair == stair.id:
                parts = [("up", vp.pos[0], tx), ("down", fx, vp.pos[0])]
            elif vp.floor == stair.lower_floor:
                parts = [("up", fx, tx)]
            elif vp.floor == stair.lower_floor + 1:
                parts = [("down", fx, tx)]
            else:
                continue
            for direction, xa, xb in parts:
                if abs(xb - xa) < 0.2:
                    continue
                # the end of the flight nearest the viewer must be in sight
                near_x = xa if direction == "up" else xb
                if vp.kind != "stairs":
                    end = (fx, fy) if vp.floor == stair.lower_floor else (tx, fy)
                    if math.hypot(end[0] - origin[0], end[1] - origin[1]) > 6.0:
                        continue
                    if not house.walls[vp.floor].clear(origin[None, :2], np.array([end]))[0]:
                        continue
                za = z_lo + (z_hi - z_lo) * (xa - fx) / (tx - fx)
                zb = z_lo + (z_hi - z_lo) * (xb - fx) / (tx - fx)
                corners = np.array([[x, fy + sy * 0.5, z] for x, z in ((xa, za), (xb, zb)) for sy in (-1, 1)]
                                   + [[x, fy + sy * 0.5, z + 1.0] for x, z in ((xa, za), (xb, zb)) for sy in (-1, 1)])
                c, lo, hi = angular_span(origin, corners)
                horiz = np.maximum(np.hypot(corners[:, 0] - origin[0], corners[:, 1] - origin[1]), 0.05)
                elev = np.arctan2(corners[:, 2] - origin[2], horiz)
                mid = ((xa + xb) / 2.0, fy, (za + zb) / 2.0)
                out.append(Entity("stairs", "staircase", None, c, lo, hi, float(elev.min()), float(elev.max()),
                                  float(np.linalg.norm(np.array(mid) - origin)), 1.5, direction=direction,
                                  room=stair.rooms[0]))
                del near_x
        return out

    # -- queries -----------------------------------------------------------------------
    def in_window(self, vp: int, heading: float, half: float, elevation: float, ehalf: float) -> list[tuple[float, Entity]]:
        """Entities overlapping a view window, most salient first, with their salience."""
        return self.in_windows(vp, np.array([heading]), half, np.array([elevation]), ehalf)[0]

    def in_windows(self, vp: int, headings: np.ndarray, half: float, elevations: np.ndarray,
                   ehalf: float) -> list[list[tuple[float, Entity]]]:
        """in_window for many windows of the same size at once."""
        ents = self.entities[vp]
        if not ents:
            return [[] for _ in range(len(headings))]
        c, lo, hi, elo, ehi, weight = self._arrays[vp]
        rel = wrap(c[None, :] - np.asarray(headings)[:, None])
        h = np.clip(np.minimum(rel + hi[None, :], half) - np.maximum(rel + lo[None, :], -half), 0.0, None)
        e = np.asarray(elevations)[:, None]
        v = np.clip(np.minimum(ehi[None, :], e + ehalf) - np.maximum(elo[None, :], e - ehalf), 0.0, None)
        score = h * v * weight[None, :]
        out = []
        for row in score:
            idx = np.nonzero(row > 1e-4)[0]
            idx = idx[np.argsort(-row[idx], kind="stable")]
            out.append([(float(row[k]), ents[k]) for k in idx])
        return out

    def looking_into(self, vp: Viewpoint, heading: float) -> int:
        """The room a viewer at vp sees in direction heading (doorways face two rooms)."""
        if vp.kind == "doorway" and vp.door is not None:
            door = self.house.doors[vp.door]
            a, b = (self.house.rooms[r] for r in door.rooms)
            step = (math.sin(heading), math.cos(heading))
            axis_step = step[0] if door.axis == "v" else step[1]
            a_side = (a.center[0] if door.axis == "v" else a.center[1]) - door.c
            if abs(axis_step) < 0.2:
                return a.id
            return a.id if a_side * axis_step > 0 else b.id
        return vp.room


__all__ = [
    "IMAGE_W", "IMAGE_H", "VFOV", "FOCAL", "HFOV", "BBOX_RANGE", "CAPTION_RANGE", "VIEW_HEADINGS",
    "VIEW_ELEVATIONS", "SECTOR_HALF", "VIEW_HALF", "LAYER_ELEVATIONS", "LAYER_HALF", "Entity", "SceneView",
]
