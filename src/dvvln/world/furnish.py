"""Furniture: the catalog's objects placed in each room of a floor plan.

``furnish`` turns every door into a door object (REVERIE's BBox files list them) and
fills each room from its ``catalog.RoomSpec``: objects against walls (windows on
exterior walls only, never across a doorway), mounted and ceiling objects, objects on
other objects, and free-standing ones (chairs around tables, stools at counters), kept
apart by a per-room occupancy record. Colours and materials are drawn per object.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from dvvln.world import catalog
from dvvln.world.house import CEILING, Door, Obj, Room


def _pick_attr(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    return options[int(rng.integers(len(options)))] if options else ""


class _Occupancy:
    """1-D occupied intervals per wall side and 2-D occupied boxes per room."""

    def __init__(self) -> None:
        self.sides: dict[tuple[int, int, str], list[tuple[float, float]]] = {}
        self.boxes: dict[int, list[tuple[float, float, float, float]]] = {}

    def side_free(self, key, lo: float, hi: float) -> bool:
        return all(hi <= a or lo >= b for a, b in self.sides.get(key, []))

    def take_side(self, key, lo: float, hi: float) -> None:
        self.sides.setdefault(key, []).append((lo, hi))

    def box_free(self, room: int, box, clearance: float = 0.25) -> bool:
        x0, y0, x1, y1 = box
        for a0, b0, a1, b1 in self.boxes.get(room, []):
            if x0 < a1 + clearance and x1 > a0 - clearance and y0 < b1 + clearance and y1 > b0 - clearance:
                return False
        return True

    def take_box(self, room: int, box) -> None:
        self.boxes.setdefault(room, []).append(box)


def furnish(rng: np.random.Generator, rooms: list[Room], doors: list[Door], floor_z: list[float],
             W: float, D: float) -> list[Obj]:
    objects: list[Obj] = []
    occ = _Occupancy()

    def add(name: str, room: Room, center, half, placement: str, parent: Optional[int] = None,
            rooms_: tuple[int, ...] = ()) -> Obj:
        spec = catalog.OBJECTS[name]
        obj = Obj(len(objects), name, room.id, room.floor, tuple(float(v) for v in center), tuple(float(v) for v in half),
                  _pick_attr(rng, spec.colours), _pick_attr(rng, spec.materials), placement, parent,
                  rooms_ or (room.id,))
        objects.append(obj)
        return obj

    # doors are objects too (REVERIE's BBox files list them); openings are not
    for door in doors:
        if door.kind != "door":
            continue
        room = rooms[door.rooms[0]]
        cx, cy = door.center
        w = (door.hi - door.lo) / 2.0
        half = (0.025, w, 1.025) if door.axis == "v" else (w, 0.025, 1.025)
        add("door", room, (cx, cy, floor_z[room.floor] + 1.025), half, catalog.WALL, rooms_=door.rooms)

    def door_gaps(room: Room, axis: str, c: float) -> list[tuple[float, float]]:
        return [(d.lo - 0.45, d.hi + 0.45) for d in doors
                if room.id in d.rooms and d.axis == axis and abs(d.c - c) < 1e-6]

    for room in rooms:
        spec = catalog.ROOMS.get(room.type)
        if spec is None:
            spec = catalog.RoomSpec(room.type, (1, 10), (catalog.Furnish("painting", 0.6), catalog.Furnish("ceiling light", 0.9)))
        z0 = floor_z[room.floor]
        placed: dict[str, list[Obj]] = {}
        for item in spec.furniture:
            if rng.random() >= item.prob:
                continue
            n = int(rng.integers(item.count[0], item.count[1] + 1))
            ospec = catalog.OBJECTS[item.name]
            for _ in range(n):
                obj = _place_one(rng, ospec, room, z0, W, D, occ, door_gaps, placed, add)
                if obj is not None:
                    placed.setdefault(item.name, []).append(obj)
    return objects


def _place_one(rng, ospec: catalog.ObjectSpec, room: Room, z0: float, W: float, D: float, occ: _Occupancy,
               door_gaps, placed: dict[str, list[Obj]], add) -> Optional[Obj]:
    w, d, h = ospec.size
    w *= float(rng.uniform(0.85, 1.15))
    d *= float(rng.uniform(0.9, 1.1))
    h *= float(rng.uniform(0.9, 1.1))
    if ospec.name == "curtain":
        windows = placed.get("window", [])
        if not windows:
            return None
        win = windows[int(rng.integers(len(windows)))]
        wx, wy, _ = win.center
        hx, hy, _ = win.half
        half = (hx + 0.2 if hx > hy else hx + 0.02, hy + 0.2 if hy > hx else hy + 0.02, h / 2.0)
        return add("curtain", room, (wx, wy, z0 + ospec.z + h / 2.0), half, ospec.placement)
    if ospec.placement in (catalog.WALL, catalog.MOUNTED):
        sides = room.sides()
        order = rng.permutation(len(sides))
        exterior_only = ospec.name == "window"
        for k in order:
            axis, c, lo, hi, inward = sides[int(k)]
            exterior = (axis == "v" and (abs(c) < 1e-6 or abs(c - W) < 1e-6)) or (axis == "h" and (abs(c) < 1e-6 or abs(c - D) < 1e-6))
            if exterior_only and not exterior:
                continue
            layer = "mounted" if ospec.placement == catalog.MOUNTED else "floor"
            key = (room.id, int(k), layer)
            if hi - lo < w + 0.3:
                continue
            for _ in range(6):
                pos = float(rng.uniform(lo + 0.15 + w / 2.0, hi - 0.15 - w / 2.0))
                seg = (pos - w / 2.0, pos + w / 2.0)
                if any(seg[0] < g1 and seg[1] > g0 for g0, g1 in door_gaps(room, axis, c)):
                    continue
                if not occ.side_free(key, *seg):
                    continue
                depth_c = c + inward * (d / 2.0 + 0.01)
                center_xy = (depth_c, pos) if axis == "v" else (pos, depth_c)
                half_xy = (d / 2.0, w / 2.0) if axis == "v" else (w / 2.0, d / 2.0)
                box = (center_xy[0] - half_xy[0], center_xy[1] - half_xy[1], center_xy[0] + half_xy[0], center_xy[1] + half_xy[1])
                if layer == "floor" and not occ.box_free(room.id, box, clearance=0.05):
                    continue
                occ.take_side(key, *seg)
                if layer == "floor":
                    occ.take_box(room.id, box)
                bottom = z0 + (ospec.z if ospec.placement == catalog.MOUNTED else 0.0)
                return add(ospec.name, room, (center_xy[0], center_xy[1], bottom + h / 2.0), (half_xy[0], half_xy[1], h / 2.0),
                           ospec.placement)
        return None
    if ospec.placement == catalog.CEILING:
        cx, cy = room.center
        if placed.get(ospec.name):
            cx = float(rng.uniform(room.x0 + 0.8, max(room.x0 + 0.81, room.x1 - 0.8)))
            cy = float(rng.uniform(room.y0 + 0.8, max(room.y0 + 0.81, room.y1 - 0.8)))
        return add(ospec.name, room, (cx, cy, z0 + min(ospec.z, CEILING - h) + h / 2.0), (w / 2.0, d / 2.0, h / 2.0),
                   ospec.placement)
    if ospec.placement == catalog.ON:
        parents = [o for name in ospec.parent for o in placed.get(name, [])]
        if not parents:
            return None
        parent = parents[0] if len(parents) == 1 else parents[int(rng.integers(len(parents)))]
        px, py, pz = parent.center
        hx, hy, hz = parent.half
        cx = px + float(rng.uniform(-1, 1)) * max(0.0, hx - w / 2.0)
        cy = py + float(rng.uniform(-1, 1)) * max(0.0, hy - d / 2.0)
        return add(ospec.name, room, (cx, cy, pz + hz + h / 2.0), (min(w / 2.0, hx), min(d / 2.0, hy), h / 2.0),
                   ospec.placement, parent=parent.id)
    # CENTER
    rot = rng.random() < 0.5 and ospec.name not in ("rug",)
    hx, hy = (d / 2.0, w / 2.0) if rot else (w / 2.0, d / 2.0)
    if room.x1 - room.x0 < 2 * hx + 1.0 or room.y1 - room.y0 < 2 * hy + 1.0:
        return None
    anchors: list[tuple[float, float]] = []
    if ospec.name == "chair" and placed.get("dining table"):
        t = placed["dining table"][0]
        anchors = _around(rng, t, 0.45)
    elif ospec.name == "stool":
        hosts = placed.get("kitchen island", []) + placed.get("counter", [])
        if hosts:
            anchors = _around(rng, hosts[0], 0.4)
    elif ospec.name == "office chair" and placed.get("desk"):
        anchors = _around(rng, placed["desk"][0], 0.45)
    for tries in range(14):
        if anchors and tries < len(anchors):
            cx, cy = anchors[tries]
        else:
            if anchors:
                return None
            cx = float(rng.uniform(room.x0 + 0.5 + hx, room.x1 - 0.5 - hx))
            cy = float(rng.uniform(room.y0 + 0.5 + hy, room.y1 - 0.5 - hy))
        if not room.contains(cx, cy, margin=max(hx, hy) * 0.5 + 0.2):
            continue
        box = (cx - hx, cy - hy, cx + hx, cy + hy)
        flat = h < 0.05
        if not flat and not occ.box_free(room.id, box):
            continue
        if not flat:
            occ.take_box(room.id, box)
        return add(ospec.name, room, (cx, cy, z0 + h / 2.0), (hx, hy, h / 2.0), ospec.placement)
    return None


def _around(rng: np.random.Generator, host: Obj, gap: float) -> list[tuple[float, float]]:
    px, py, _ = host.center
    hx, hy, _ = host.half
    spots = [(px - hx - gap, py), (px + hx + gap, py), (px, py - hy - gap), (px, py + hy + gap),
             (px - hx * 0.5, py - hy - gap), (px + hx * 0.5, py - hy - gap),
             (px - hx * 0.5, py + hy + gap), (px + hx * 0.5, py + hy + gap)]
    order = rng.permutation(len(spots))
    return [spots[int(i)] for i in order]
