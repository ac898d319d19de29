"""Procedural houses: floors joined by stairwells, rooms joined by doors, furniture per
room type, and a Matterport-like viewpoint graph.

Layout: every floor shares one footprint and one corridor (stacked, as in real houses);
rooms line both sides of the corridor and may sit at its ends; a stairwell room on the
corridor joins consecutive floors. Viewpoints sit on a jittered grid inside rooms, in
doorways and along the stairs; edges join unobstructed neighbours within a few metres,
thinned Gabriel-style so degrees resemble the real graphs.

Everything is drawn from the numpy Generator passed in, so one seed gives one house.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from dvvln.world import catalog
from dvvln.world.geometry import Walls, yaw_pose

CAMERA_HEIGHT = 1.5
CEILING = 2.7
STAIRWELL = "staircase"
STAIR_STEPS = 3  # viewpoints on a flight of stairs, between the two landings


@dataclass
class HouseShape:
    """Size knobs of the generator (the presets differ only here and in episode counts)."""

    footprint_x: tuple[float, float] = (12.0, 21.0)
    footprint_y: tuple[float, float] = (8.0, 12.5)
    floors: tuple[int, ...] = (1, 2, 2, 2, 3)  # drawn uniformly from this tuple
    grid_spacing: float = 2.05
    edge_range: float = 4.5
    gabriel_beta: float = 0.6
    door_viewpoint_prob: float = 0.85
    opening_viewpoint_prob: float = 0.45
    excluded_prob: float = 0.03
    stair_run: float = 3.6

    @staticmethod
    def tiny() -> "HouseShape":
        return HouseShape(footprint_x=(9.5, 12.5), footprint_y=(6.5, 8.5), floors=(1, 2), excluded_prob=0.05)


@dataclass
class Room:
    id: int
    floor: int
    type: str
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    @property
    def center(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin

    def sides(self) -> list[tuple[str, float, float, float, int]]:
        """Walls as (axis, c, lo, hi, inward sign): axis "v" is x=c, "h" is y=c."""
        return [("v", self.x0, self.y0, self.y1, +1), ("v", self.x1, self.y0, self.y1, -1),
                ("h", self.y0, self.x0, self.x1, +1), ("h", self.y1, self.x0, self.x1, -1)]


@dataclass
class Door:
    id: int
    floor: int
    axis: str  # "v": in the wall x=c; "h": in the wall y=c
    c: float
    lo: float
    hi: float
    rooms: tuple[int, int]
    kind: str  # "door" or "opening"

    @property
    def center(self) -> tuple[float, float]:
        mid = (self.lo + self.hi) / 2.0
        return (self.c, mid) if self.axis == "v" else (mid, self.c)

    def other(self, room: int) -> int:
        return self.rooms[1] if self.rooms[0] == room else self.rooms[0]


@dataclass
class Stair:
    id: int
    lower_floor: int
    rooms: tuple[int, int]  # stairwell room on the lower and on the upper floor
    foot: tuple[float, float]  # xy where the run starts (lower floor)
    top: tuple[float, float]  # xy where the run ends (upper floor)
    viewpoints: list[int] = field(default_factory=list)  # bottom landing, steps..., top landing


@dataclass
class Obj:
    id: int
    name: str
    room: int
    floor: int
    center: tuple[float, float, float]  # absolute, metres
    half: tuple[float, float, float]  # half extents along x, y, z
    colour: str
    material: str
    placement: str
    parent: Optional[int] = None
    rooms: tuple[int, ...] = ()  # every room it belongs to (doors have two)

    def corners(self) -> np.ndarray:
        cx, cy, cz = self.center
        hx, hy, hz = self.half
        return np.array([[cx + sx * hx, cy + sy * hy, cz + sz * hz]
                         for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])

    def footprint(self) -> tuple[float, float, float, float]:
        return (self.center[0] - self.half[0], self.center[1] - self.half[1],
                self.center[0] + self.half[0], self.center[1] + self.half[1])


@dataclass
class Viewpoint:
    index: int
    id: str
    floor: int
    pos: tuple[float, float, float]
    kind: str  # "room", "doorway" or "stairs"
    room: int  # room it stands in (doorway: first room of the door; stairs: lower stairwell)
    height: float
    yaw: float
    door: Optional[int] = None
    stair: Optional[int] = None
    included: bool = True
    twin: Optional[int] = None  # excluded duplicates point at the viewpoint they shadow


@dataclass
class House:
    scan: str
    floor_z: list[float]
    rooms: list[Room]
    doors: list[Door]
    stairs: list[Stair]
    objects: list[Obj]
    viewpoints: list[Viewpoint]
    edges: set[tuple[int, int]]
    walls: list[Walls]  # per floor
    visible: np.ndarray  # (n, n) bool over all viewpoints, excluded included

    @property
    def included(self) -> list[Viewpoint]:
        return [v for v in self.viewpoints if v.included]

    def room_of(self, vp: Viewpoint) -> Room:
        return self.rooms[vp.room]

    def viewpoint_rooms(self, vp: Viewpoint) -> tuple[int, ...]:
        """Rooms a viewpoint belongs to: both sides of a doorway, both stairwells of a staircase."""
        if vp.kind == "doorway" and vp.door is not None:
            return self.doors[vp.door].rooms
        if vp.kind == "stairs" and vp.stair is not None:
            return self.stairs[vp.stair].rooms
        return (vp.room,)

    def neighbours(self) -> list[list[int]]:
        adj: list[list[int]] = [[] for _ in self.viewpoints]
        for a, b in sorted(self.edges):
            adj[a].append(b)
            adj[b].append(a)
        return adj


class LayoutError(RuntimeError):
    """A draw produced an unusable house; the caller retries with the next draw."""


# ---------------------------------------------------------------------------------------
# floor plan


def _split_strip(rng: np.random.Generator, lo: float, hi: float, reserved: list[tuple[float, float]],
                 min_w: float = 2.4, max_w: float = 5.2) -> list[tuple[float, float]]:
    """Split [lo, hi] into room widths, keeping the reserved intervals as they are."""
    out: list[tuple[float, float]] = []
    cursor = lo
    for r_lo, r_hi in sorted(reserved) + [(hi, hi)]:
        free = r_lo - cursor
        pieces: list[float] = []
        while free > 1e-6:
            if free < min_w * 1.6:
                pieces.append(free)
                break
            w = float(rng.uniform(min_w, max_w))
            if free - w < min_w:
                w = free / 2.0 if free >= 2 * min_w else free
            pieces.append(w)
            free -= w
        for w in pieces:
            out.append((cursor, cursor + w))
            cursor += w
        if r_hi > r_lo:
            out.append((r_lo, r_hi))
            cursor = r_hi
    return [(a, b) for a, b in out if b - a > 1e-6]


def _stair_slots(rng: np.random.Generator, count: int, n_strips: int, xa: float, xb: float, width: float,
                 min_room: float = 2.4) -> list[tuple[int, float, float]]:
    """Stairwell slots (strip, x_lo, x_hi) leaving gaps that are either zero or room-sized."""
    if count == 0:
        return []
    slack = (xb - xa) - count * width
    if slack < min_room:
        width += slack / count
        offset = 0.0
    elif rng.random() < 0.35:
        offset = 0.0
    else:
        offset = float(rng.uniform(min_room, max(min_room, slack)))
        if slack - offset < min_room:
            offset = slack
    slots = []
    cursor = xa + offset
    for _ in range(count):
        slots.append((int(rng.integers(n_strips)), cursor, cursor + width))
        cursor += width
    return slots


def _choose_types(rng: np.random.Generator, rooms: list[Room], weights: dict[str, float], must: list[str]) -> None:
    """Give untyped rooms a type: small rooms get small types, the largest the 'must' types."""
    untyped = sorted((r for r in rooms if not r.type), key=lambda r: (-r.area, r.id))
    counts: dict[str, int] = {}
    pending = list(must)
    for room in untyped:
        small = min(room.x1 - room.x0, room.y1 - room.y0) < 2.2 or room.area < 5.5
        if pending and not small:
            room.type = pending.pop(0)
        else:
            names = [n for n in weights if (n in catalog.SMALL_ROOMS) == small or (small and n == "office")]
            if not names:
                names = list(catalog.SMALL_ROOMS)
            w = np.array([weights.get(n, 0.2) / (1.0 + 2.0 * counts.get(n, 0)) for n in names])
            room.type = names[int(rng.choice(len(names), p=w / w.sum()))]
        counts[room.type] = counts.get(room.type, 0) + 1


OPEN_PLAN = {frozenset(p) for p in [("kitchen", "dining room"), ("living room", "dining room"),
                                     ("living room", "family room"), ("kitchen", "family room"),
                                     ("living room", "entryway"), ("hallway", "living room")]}
ENSUITE = {frozenset(p) for p in [("bedroom", "bathroom"), ("bedroom", "closet"), ("office", "closet"),
                                   ("kitchen", "laundry room"), ("bedroom", "toilet")]}


def _shared_wall(a: Room, b: Room) -> Optional[tuple[str, float, float, float]]:
    for axis, ca, lo_a, hi_a, _ in a.sides():
        for axis_b, cb, lo_b, hi_b, _ in b.sides():
            if axis == axis_b and abs(ca - cb) < 1e-6:
                lo, hi = max(lo_a, lo_b), min(hi_a, hi_b)
                if hi - lo > 1e-6:
                    return axis, ca, lo, hi
    return None


def _wall_length(a: Room, b: Room) -> float:
    wall = _shared_wall(a, b)
    return 0.0 if wall is None else wall[3] - wall[2]


def _make_door(rng: np.random.Generator, doors: list[Door], floor: int, a: Room, b: Room, kind: str,
               near: Optional[float] = None) -> Optional[Door]:
    wall = _shared_wall(a, b)
    if wall is None:
        return None
    axis, c, lo, hi = wall
    span = hi - lo
    if span < 1.35:
        return None
    if kind == "opening" and span >= 2.3:
        width = float(rng.uniform(1.4, min(2.6, span - 0.5)))
    else:
        width = min(float(rng.uniform(0.85, 1.0)), span - 0.5)
    if near is None:
        start = float(rng.uniform(lo + 0.25, hi - 0.25 - width))
    else:
        start = min(max(near - width / 2.0, lo + 0.25), hi - 0.25 - width)
    door = Door(len(doors), floor, axis, c, start, start + width, (a.id, b.id), kind)
    doors.append(door)
    return door


def _plan(rng: np.random.Generator, shape: HouseShape) -> tuple[list[float], list[Room], list[Door], list[Stair], float, float]:
    n_floors = int(shape.floors[int(rng.integers(len(shape.floors)))])
    W = float(rng.uniform(*shape.footprint_x))
    D = float(rng.uniform(*shape.footprint_y))
    storey = float(rng.uniform(2.9, 3.3))
    floor_z = [float(round(f * storey + rng.uniform(-0.02, 0.02), 4)) for f in range(n_floors)]
    wc = float(rng.uniform(1.4, 1.9))
    two_sided = D - wc >= 5.2
    yc = float(rng.uniform(2.6, D - wc - 2.6)) if two_sided else 0.0
    stair_w = shape.stair_run + 2.2
    need = (n_floors - 1) * (stair_w + 0.3) + 3.0
    # end rooms take the ends of the footprint unless the corridor needs the length
    xa = float(rng.uniform(3.6, 5.5)) if rng.random() < 0.6 else 0.0
    xb = W - float(rng.uniform(3.6, 5.5)) if rng.random() < 0.6 else W
    while xb - xa < need and (xa > 0 or xb < W):
        if xa > 0:
            xa = 0.0
        else:
            xb = W
    if xb - xa < need:
        xb = xa + need
        W = xb
    strips = [(yc + wc, D)] + ([(0.0, yc)] if two_sided else [])
    # stairwells are reserved slots in the strips, the same on every floor
    stair_slots = _stair_slots(rng, n_floors - 1, len(strips), xa, xb, stair_w)
    rooms: list[Room] = []
    doors: list[Door] = []
    stairs: list[Stair] = []
    per_floor_rooms: list[dict[str, list[Room]]] = []
    for f in range(n_floors):
        fr: dict[str, list[Room]] = {"corridor": [], "side": [], "back": [], "end": [], "stair": []}
        corridor = Room(len(rooms), f, "hallway" if f > 0 or rng.random() < 0.6 else "entryway", xa, yc, xb, yc + wc)
        rooms.append(corridor)
        fr["corridor"].append(corridor)
        for s, (y_lo, y_hi) in enumerate(strips):
            reserved = [(lo, hi) for strip, lo, hi in stair_slots if strip == s]
            for x_lo, x_hi in _split_strip(rng, xa, xb, reserved):
                is_stair = any(abs(x_lo - lo) < 1e-9 and strip == s for strip, lo, _ in stair_slots)
                if is_stair:
                    # stairwell: the depth next to the corridor only
                    depth = min(2.4, y_hi - y_lo)
                    ys = (y_lo, y_lo + depth) if s == 0 else (y_hi - depth, y_hi)
                    room = Room(len(rooms), f, STAIRWELL, x_lo, ys[0], x_hi, ys[1])
                    rooms.append(room)
                    fr["stair"].append(room)
                    rest = (ys[1], y_hi) if s == 0 else (y_lo, ys[0])
                    if rest[1] - rest[0] > 1.2:
                        back = Room(len(rooms), f, "", x_lo, rest[0], x_hi, rest[1])
                        rooms.append(back)
                        fr["back"].append(back)
                    continue
                depth = y_hi - y_lo
                if depth > 4.6 and rng.random() < 0.35:
                    cut = float(rng.uniform(2.6, depth - 1.5))
                    near_corr = (y_lo, y_lo + cut) if s == 0 else (y_hi - cut, y_hi)
                    far = (y_lo + cut, y_hi) if s == 0 else (y_lo, y_hi - cut)
                    front = Room(len(rooms), f, "", x_lo, near_corr[0], x_hi, near_corr[1])
                    rooms.append(front)
                    back = Room(len(rooms), f, "", x_lo, far[0], x_hi, far[1])
                    rooms.append(back)
                    fr["side"].append(front)
                    fr["back"].append(back)
                else:
                    room = Room(len(rooms), f, "", x_lo, y_lo, x_hi, y_hi)
                    rooms.append(room)
                    fr["side"].append(room)
        for x_lo, x_hi in ([(0.0, xa)] if xa > 0 else []) + ([(xb, W)] if xb < W else []):
            if D > 7.0 and rng.random() < 0.4:
                cut = float(rng.uniform(0.4, 0.6)) * D
                for y_lo, y_hi in ((0.0, cut), (cut, D)):
                    room = Room(len(rooms), f, "", x_lo, y_lo, x_hi, y_hi)
                    rooms.append(room)
                    fr["end"].append(room)
            else:
                room = Room(len(rooms), f, "", x_lo, 0.0, x_hi, D)
                rooms.append(room)
                fr["end"].append(room)
        floor_rooms = [r for r in rooms if r.floor == f and not r.type]
        if f == 0:
            must = ["living room", "kitchen", "dining room"] if n_floors > 1 else ["living room", "kitchen", "bedroom", "bathroom"]
            _choose_types(rng, floor_rooms, catalog.GROUND_ROOMS if n_floors > 1 else {**catalog.GROUND_ROOMS, "bedroom": 2.0}, must)
        else:
            _choose_types(rng, floor_rooms, catalog.UPPER_ROOMS, ["bedroom", "bathroom", "bedroom"])
        per_floor_rooms.append(fr)

    # doors
    for f, fr in enumerate(per_floor_rooms):
        corridor = fr["corridor"][0]
        for room in fr["side"] + fr["end"]:
            pair = frozenset((corridor.type, room.type))
            kind = "opening" if pair in OPEN_PLAN and rng.random() < 0.6 else "door"
            _make_door(rng, doors, f, corridor, room, kind)  # None when they only touch at a corner
        for back in fr["back"]:
            fronts = sorted((r for r in fr["side"] + fr["end"] if _wall_length(r, back) > 0),
                            key=lambda r: (-_wall_length(r, back), r.id))
            if not fronts or _make_door(rng, doors, f, fronts[0], back, "door") is None:
                for other in fr["side"] + fr["end"] + fr["back"]:
                    if other is not back and _wall_length(other, back) > 0 \
                            and _make_door(rng, doors, f, other, back, "door") is not None:
                        break
        neighbours = fr["side"] + fr["end"] + fr["back"]
        for i, a in enumerate(neighbours):
            for b in neighbours[i + 1:]:
                pair = frozenset((a.type, b.type))
                if any(a.id in d.rooms and b.id in d.rooms for d in doors):
                    continue
                if pair in OPEN_PLAN:
                    p, kind = 0.7, "opening"
                elif pair in ENSUITE:
                    p, kind = 0.5, "door"
                else:
                    p, kind = 0.12, "door"
                if rng.random() < p:
                    _make_door(rng, doors, f, a, b, kind)
    # stairwells: opening to the corridor at the foot (lower floor) and at the top (upper floor)
    for k, (strip, x_lo, x_hi) in enumerate(stair_slots):
        lower = [r for r in per_floor_rooms[k]["stair"] if abs(r.x0 - x_lo) < 1e-9][0]
        upper = [r for r in per_floor_rooms[k + 1]["stair"] if abs(r.x0 - x_lo) < 1e-9][0]
        rising = +1 if rng.random() < 0.5 else -1
        y_mid = (lower.y0 + lower.y1) / 2.0
        margin = (stair_w - shape.stair_run) / 2.0
        foot_x = x_lo + margin if rising > 0 else x_hi - margin
        top_x = foot_x + rising * shape.stair_run
        corr_lo = per_floor_rooms[k]["corridor"][0]
        corr_hi = per_floor_rooms[k + 1]["corridor"][0]
        _make_door(rng, doors, k, corr_lo, lower, "opening", near=foot_x - rising * 0.6)
        _make_door(rng, doors, k + 1, corr_hi, upper, "opening", near=top_x + rising * 0.6)
        stairs.append(Stair(len(stairs), k, (lower.id, upper.id), (foot_x, y_mid), (top_x, y_mid)))
    # the type of a stairwell on a floor it does not serve: a plain room
    served = {r for s in stairs for r in s.rooms}
    for room in rooms:
        if room.type == STAIRWELL and room.id not in served:
            options = ("office", "bedroom", "library", "family room") if room.floor > 0 else ("office", "family room", "library")
            room.type = options[int(rng.integers(len(options)))]
    _connect_rooms(rng, rooms, doors)
    return floor_z, rooms, doors, stairs, W, D


def _connect_rooms(rng: np.random.Generator, rooms: list[Room], doors: list[Door]) -> None:
    """Add doors until every floor's rooms form one connected set (stairs join floors)."""
    for f in sorted({r.floor for r in rooms}):
        members = [r for r in rooms if r.floor == f]
        for _ in range(len(members)):
            parent = {r.id: r.id for r in members}

            def find(x: int) -> int:
                while parent[x] != x:
                    parent[x] = parent[parent[x]]
                    x = parent[x]
                return x

            for d in doors:
                if d.floor == f:
                    parent[find(d.rooms[0])] = find(d.rooms[1])
            groups = sorted({find(r.id) for r in members})
            if len(groups) <= 1:
                break
            joined = False
            for a in members:
                for b in members:
                    if find(a.id) != find(b.id) and a.type != STAIRWELL and b.type != STAIRWELL:
                        if _make_door(rng, doors, f, a, b, "door") is not None:
                            joined = True
                            break
                if joined:
                    break
            if not joined:
                raise LayoutError("rooms cannot be connected")


# ---------------------------------------------------------------------------------------
# furniture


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


def _furnish(rng: np.random.Generator, rooms: list[Room], doors: list[Door], floor_z: list[float],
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


# ---------------------------------------------------------------------------------------
# viewpoints and graph


def _walls_per_floor(rooms: list[Room], doors: list[Door], n_floors: int) -> list[Walls]:
    out = []
    for f in range(n_floors):
        segments = []
        for room in rooms:
            if room.floor == f:
                segments.extend((axis, c, lo, hi) for axis, c, lo, hi, _ in room.sides())
        apertures = [(d.axis, d.c, d.lo, d.hi) for d in doors if d.floor == f]
        out.append(Walls.build(segments, apertures))
    return out


def _blocked_by_furniture(objects_by_room: dict[int, list[tuple[float, float, float, float]]], room: int,
                          x: float, y: float, clearance: float = 0.3) -> bool:
    for x0, y0, x1, y1 in objects_by_room.get(room, []):
        if x0 - clearance < x < x1 + clearance and y0 - clearance < y < y1 + clearance:
            return True
    return False


def _place_viewpoints(rng: np.random.Generator, shape: HouseShape, rooms: list[Room], doors: list[Door],
                      stairs: list[Stair], objects: list[Obj], floor_z: list[float]) -> list[dict]:
    """Viewpoint records (without ids yet): room grid, doorways, stairs."""
    solid: dict[int, list[tuple[float, float, float, float]]] = {}
    for o in objects:
        if o.placement in (catalog.WALL, catalog.CENTER) and o.half[2] * 2 > 0.1 and o.name != "door":
            solid.setdefault(o.room, []).append(o.footprint())
    stair_keepout: dict[int, list[tuple[float, float, float, float]]] = {}
    for s in stairs:
        x_lo, x_hi = sorted((s.foot[0], s.top[0]))
        for r in s.rooms:
            stair_keepout.setdefault(r, []).append((x_lo, rooms[r].y0, x_hi, rooms[r].y1))
    vps: list[dict] = []

    def new(floor: int, x: float, y: float, kind: str, room: int, **extra) -> dict:
        height = CAMERA_HEIGHT + float(rng.uniform(-0.06, 0.06))
        rec = dict(floor=floor, x=x, y=y, z=floor_z[floor] + height, height=height, kind=kind, room=room, **extra)
        vps.append(rec)
        return rec

    sp = shape.grid_spacing
    for room in rooms:
        if room.type == STAIRWELL:
            continue
        w, d = room.x1 - room.x0, room.y1 - room.y0
        nx = max(1, int(round((w - 0.3) / sp)))
        ny = max(1, int(round((d - 0.3) / sp)))
        got = 0
        for i in range(nx):
            for j in range(ny):
                base_x = room.x0 + (i + 0.5) * w / nx
                base_y = room.y0 + (j + 0.5) * d / ny
                for attempt in range(8):
                    jitter = 0.25 if attempt == 0 else 0.25 + 0.12 * attempt
                    x = base_x + float(rng.uniform(-jitter, jitter))
                    y = base_y + float(rng.uniform(-jitter, jitter))
                    if not room.contains(x, y, margin=0.45):
                        continue
                    if _blocked_by_furniture(solid, room.id, x, y) or _blocked_by_furniture(stair_keepout, room.id, x, y, 0.4):
                        continue
                    new(room.floor, x, y, "room", room.id)
                    got += 1
                    break
        if got == 0:
            cx, cy = room.center
            best = None
            for gx in np.linspace(room.x0 + 0.45, room.x1 - 0.45, 9):
                for gy in np.linspace(room.y0 + 0.45, room.y1 - 0.45, 9):
                    if not _blocked_by_furniture(solid, room.id, gx, gy, 0.15):
                        dist = (gx - cx) ** 2 + (gy - cy) ** 2
                        if best is None or dist < best[0]:
                            best = (dist, float(gx), float(gy))
            if best is None:
                best = (0.0, cx, cy)
            new(room.floor, best[1], best[2], "room", room.id)
    for door in doors:
        p = shape.door_viewpoint_prob if door.kind == "door" else shape.opening_viewpoint_prob
        if any(rooms[r].type == STAIRWELL for r in door.rooms):
            p = 1.0
        if rng.random() < p:
            x, y = door.center
            new(door.floor, x, y, "doorway", door.rooms[0], door=door.id)
    for s in stairs:
        lower, upper = s.rooms
        rising = 1.0 if s.top[0] > s.foot[0] else -1.0
        run = abs(s.top[0] - s.foot[0])
        storey = floor_z[s.lower_floor + 1] - floor_z[s.lower_floor]
        chain = [new(s.lower_floor, s.foot[0] - rising * 0.55, s.foot[1], "room", lower, stair_end=s.id)]
        for k in range(1, STAIR_STEPS + 1):
            frac = k / (STAIR_STEPS + 1.0)
            rec = new(s.lower_floor, s.foot[0] + rising * run * frac, s.foot[1], "stairs", lower, stair=s.id)
            rec["z"] = floor_z[s.lower_floor] + storey * frac + rec["height"]
            chain.append(rec)
        chain.append(new(s.lower_floor + 1, s.top[0] + rising * 0.55, s.top[1], "room", upper, stair_end=s.id))
        s.viewpoints = [id(rec) for rec in chain]  # resolved to indices by the caller
    return vps


def _build_edges(shape: HouseShape, positions: np.ndarray, floors: np.ndarray, kinds: list[str],
                 walls: list[Walls], stair_chains: list[list[int]]) -> set[tuple[int, int]]:
    edges: set[tuple[int, int]] = set()
    on_stairs = np.array([k == "stairs" for k in kinds])
    for f in range(len(walls)):
        idx = np.where((floors == f) & ~on_stairs)[0]
        m = len(idx)
        if m < 2:
            continue
        pts = positions[idx, :2]
        d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
        ii, jj = np.triu_indices(m, 1)
        near = d2[ii, jj] <= shape.edge_range ** 2
        ii, jj = ii[near], jj[near]
        ok = walls[f].clear(pts[ii], pts[jj])
        cand = np.zeros((m, m), dtype=bool)
        cand[ii[ok], jj[ok]] = True
        cand |= cand.T
        keep = cand.copy()
        beta = shape.gabriel_beta
        for a in range(m):
            # witness c for edge (a, b): both legs candidates and shorter in the Gabriel sense
            legs = cand[a][:, None] & cand  # [c, b]
            shorter = (d2[a][:, None] + d2) < beta * d2[a][None, :]
            witnessed = (legs & shorter).any(axis=0)
            keep[a] &= ~witnessed
        keep &= keep.T
        for a, b in zip(*np.nonzero(np.triu(keep, 1))):
            edges.add((int(idx[a]), int(idx[b])))
    for chain in stair_chains:
        for a, b in zip(chain, chain[1:]):
            edges.add((min(a, b), max(a, b)))
    return edges


def _components(n: int, edges: set[tuple[int, int]], members: list[int]) -> list[list[int]]:
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for v in members:
        groups.setdefault(find(v), []).append(v)
    return sorted(groups.values(), key=lambda g: (len(g), g[0]))


def generate_house(rng: np.random.Generator, id_rng: np.random.Generator, scan: str, shape: HouseShape,
                   used_ids: set[str], max_tries: int = 30) -> House:
    """One house from the generator's next draws (retrying draws that fail the checks)."""
    last_error: Optional[Exception] = None
    for _ in range(max_tries):
        try:
            return _generate_once(rng, id_rng, scan, shape, used_ids)
        except LayoutError as error:
            last_error = error
    raise RuntimeError(f"could not lay out house {scan} in {max_tries} draws: {last_error}")


def _generate_once(rng: np.random.Generator, id_rng: np.random.Generator, scan: str, shape: HouseShape,
                   used_ids: set[str]) -> House:
    floor_z, rooms, doors, stairs, W, D = _plan(rng, shape)
    objects = _furnish(rng, rooms, doors, floor_z, W, D)
    records = _place_viewpoints(rng, shape, rooms, doors, stairs, objects, floor_z)
    # excluded twins: overlapping captures the simulator leaves out, as in Matterport
    twins = []
    for k, rec in enumerate(list(records)):
        if rec["kind"] == "room" and "stair_end" not in rec and rng.random() < shape.excluded_prob:
            twin = dict(rec)
            twin["x"] += float(rng.uniform(-0.25, 0.25))
            twin["y"] += float(rng.uniform(-0.25, 0.25))
            twin["included"] = False
            twin["twin_of"] = k
            twins.append(twin)
    records.extend(twins)
    order = {id(rec): i for i, rec in enumerate(records)}
    for s in stairs:
        s.viewpoints = [order[key] for key in s.viewpoints]
    n = len(records)
    positions = np.array([[r["x"], r["y"], r["z"]] for r in records])
    floors = np.array([r["floor"] for r in records])
    kinds = [r["kind"] for r in records]
    walls = _walls_per_floor(rooms, doors, len(floor_z))
    included = np.array([r.get("included", True) for r in records])
    inc_idx = [i for i in range(n) if included[i]]
    inc_map = {old: new for new, old in enumerate(inc_idx)}
    sub_edges = _build_edges(shape, positions[inc_idx], floors[inc_idx], [kinds[i] for i in inc_idx], walls,
                             [[inc_map[v] for v in s.viewpoints] for s in stairs])
    edges = {(inc_idx[a], inc_idx[b]) for a, b in sub_edges}
    # stitch components that the thinning or the furniture separated
    for _ in range(n):
        comps = _components(n, edges, inc_idx)
        if len(comps) <= 1:
            break
        small = comps[0]
        others = [v for c in comps[1:] for v in c]
        best = None
        for a in small:
            for b in others:
                if floors[a] != floors[b] or kinds[a] == "stairs" or kinds[b] == "stairs":
                    continue
                dist = float(np.linalg.norm(positions[a, :2] - positions[b, :2]))
                if dist > 7.0 or (best is not None and dist >= best[0]):
                    continue
                if walls[floors[a]].clear(positions[a:a + 1, :2], positions[b:b + 1, :2])[0]:
                    best = (dist, a, b)
        if best is None:
            raise LayoutError("viewpoint graph is not connected")
        edges.add((min(best[1], best[2]), max(best[1], best[2])))
    if len(inc_idx) < 6:
        raise LayoutError("too few viewpoints")
    # excluded twins copy the links of the viewpoint they shadow
    for i in range(n):
        if not included[i]:
            k = records[i]["twin_of"]
            for a, b in list(edges):
                if k in (a, b) and included[a] and included[b]:
                    other = b if a == k else a
                    edges.add((min(i, other), max(i, other)))
    visible = np.zeros((n, n), dtype=bool)
    for f in range(len(floor_z)):
        idx = np.where(floors == f)[0]
        if len(idx) < 2:
            continue
        ii, jj = np.triu_indices(len(idx), 1)
        pa, pb = positions[idx[ii], :2], positions[idx[jj], :2]
        near = ((pa - pb) ** 2).sum(-1) <= 12.0 ** 2
        ok = np.zeros(len(ii), dtype=bool)
        ok[near] = walls[f].clear(pa[near], pb[near])
        visible[idx[ii[ok]], idx[jj[ok]]] = True
    for s in stairs:
        for a in s.viewpoints:
            for b in s.viewpoints:
                if a != b:
                    visible[a, b] = True
    for a, b in edges:
        visible[a, b] = True
    visible |= visible.T
    np.fill_diagonal(visible, False)
    viewpoints = []
    for i, rec in enumerate(records):
        vid = _new_id(id_rng, used_ids)
        viewpoints.append(Viewpoint(
            index=i, id=vid, floor=int(rec["floor"]), pos=(float(rec["x"]), float(rec["y"]), float(rec["z"])),
            kind=rec["kind"], room=int(rec["room"]), height=float(rec["height"]),
            yaw=float(rng.uniform(0.0, 2.0 * math.pi)), door=rec.get("door"), stair=rec.get("stair"),
            included=bool(rec.get("included", True)), twin=rec.get("twin_of")))
    return House(scan, floor_z, rooms, doors, stairs, objects, viewpoints, edges, walls, visible)


def _new_id(id_rng: np.random.Generator, used: set[str]) -> str:
    while True:
        value = id_rng.bytes(16).hex()
        if value not in used:
            used.add(value)
            return value


def connectivity_records(house: House, decimals: int = 6) -> list[dict]:
    """The house as Matterport's ``<scan>_connectivity.json`` list."""
    n = len(house.viewpoints)
    unob = np.zeros((n, n), dtype=bool)
    for a, b in house.edges:
        unob[a, b] = unob[b, a] = True
    out = []
    for vp in house.viewpoints:
        pose = yaw_pose(*vp.pos, vp.yaw)
        out.append({
            "image_id": vp.id,
            "pose": [round(float(v), decimals) + 0.0 for v in pose],
            "included": vp.included,
            "visible": [bool(v) for v in house.visible[vp.index]],
            "unobstructed": [bool(v) for v in unob[vp.index]],
            "height": round(vp.height, decimals),
        })
    return out
