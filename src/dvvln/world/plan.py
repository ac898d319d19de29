"""The floor plan of a house: floors, rooms with their types, doors and stairwells.

Layout: every floor shares one footprint and one corridor (stacked, as in real houses);
rooms line both sides of the corridor and may sit at its ends; a stairwell room on the
corridor joins consecutive floors. ``plan_house`` draws the footprint, splits it into
rooms, types them from the catalog's room weights, places doors and open-plan openings
(adding doors until every floor is connected) and lays out the stair runs; everything
else about the house (furniture, viewpoints) is placed inside this plan.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from dvvln.world import catalog
from dvvln.world.house import STAIRWELL, Door, HouseShape, LayoutError, Room, Stair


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


def plan_house(rng: np.random.Generator, shape: HouseShape) -> tuple[list[float], list[Room], list[Door], list[Stair], float, float]:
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
