"""Ground truth along a path: turns, doors, rooms, stairs and landmarks, in path order.

Instruction grammars only ever verbalize these events, so every landmark or turn an
instruction names is true of the path; the events are also written to the episode
metadata so tests (and users) can check each mention against the scene.

Turn convention (DESIGN.md): dh = heading of the next move minus the agent's current
heading, wrapped to (-pi, pi]; dh < 0 is left, dh > 0 right, |dh| > pi/2 back, small
|dh| forward. Turns near a boundary are left unnamed (no turn word is used), so the
words stay right whatever exact thresholds a consumer picks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from dvvln.world import catalog
from dvvln.world.geometry import heading_of, wrap
from dvvln.world.house import STAIRWELL, House, Obj
from dvvln.world.visibility import SceneView

FORWARD_MAX = math.radians(20.0)  # |dh| at most this: "forward"/"straight"
TURN_MIN = math.radians(40.0)  # left/right need |dh| in [TURN_MIN, TURN_MAX]
TURN_MAX = math.radians(80.0)
BACK_MIN = math.radians(110.0)  # "turn around" needs |dh| at least this
STAIR_ELEVATION = math.radians(15.0)
PASS_RANGE = 1.9  # an object this close to an intermediate viewpoint is "passed"
STOP_RANGE = 2.2  # an object this close to the goal may anchor the stop
SIDE_MIN = math.radians(35.0)
SIDE_MAX = math.radians(145.0)

NOT_LANDMARKS = {"door", "rug", "curtain", "towel"}  # plus everything on the ceiling


def turn_category(dh: float) -> str:
    """forward / left / right / back with margins; '' when too close to a boundary to name."""
    a = abs(dh)
    if a <= FORWARD_MAX:
        return "forward"
    if TURN_MIN <= a <= TURN_MAX:
        return "left" if dh < 0 else "right"
    if a >= BACK_MIN:
        return "back"
    return ""


def side_of(rel: float) -> str:
    """Which side of the walker an object is on, from its bearing relative to the walking heading."""
    if SIDE_MIN <= abs(rel) <= SIDE_MAX:
        return "left" if rel < 0 else "right"
    if abs(rel) < math.radians(20.0):
        return "ahead"
    return ""


@dataclass
class Event:
    """One verbalizable fact about the path."""

    kind: str  # start, turn, exit, door, enter, stairs, pass, along, stop
    move: int  # index of the move it belongs to (stop: len(path) - 1)
    category: str = ""  # turn: forward/left/right/back; stairs: up/down
    dh: float = 0.0
    room: Optional[int] = None
    door: Optional[int] = None
    obj: Optional[int] = None
    viewpoint: int = 0  # path index the landmark is judged at
    side: str = ""


@dataclass
class PathFacts:
    house: House
    path: list[int]  # viewpoint indices
    start_heading: float
    headings: list[float]
    elevations: list[float]
    dhs: list[float]
    rooms: list[Optional[int]]  # room each path viewpoint stands in (None for doorways)
    events: list[Event] = field(default_factory=list)

    @property
    def start_room(self) -> int:
        return next(r for r in self.rooms if r is not None)

    @property
    def goal_room(self) -> int:
        return next(r for r in reversed(self.rooms) if r is not None)


def _door_between(house: House, a: int, b: int) -> Optional[int]:
    va, vb = house.viewpoints[a], house.viewpoints[b]
    for vp in (va, vb):
        if vp.kind == "doorway":
            return vp.door
    ra, rb = set(house.viewpoint_rooms(va)), set(house.viewpoint_rooms(vb))
    if ra & rb:
        return None
    mid = ((va.pos[0] + vb.pos[0]) / 2.0, (va.pos[1] + vb.pos[1]) / 2.0)
    best = None
    for door in house.doors:
        if door.floor == va.floor and set(door.rooms) & ra and set(door.rooms) & rb:
            cx, cy = door.center
            d = math.hypot(cx - mid[0], cy - mid[1])
            if best is None or d < best[0]:
                best = (d, door.id)
    return None if best is None else best[1]


def landmark_objects(house: House, view: SceneView, vp_index: int, radius: float) -> list[tuple[float, Obj]]:
    """Objects in sight, in the viewpoint's room(s) and within radius, nearest first."""
    vp = house.viewpoints[vp_index]
    rooms = house.viewpoint_rooms(vp)
    out = []
    for ent in view.entities.get(vp_index, []):
        obj = ent.obj
        if obj is None or obj.name in NOT_LANDMARKS or obj.placement == catalog.CEILING or obj.room not in rooms:
            continue
        horiz = math.hypot(obj.center[0] - vp.pos[0], obj.center[1] - vp.pos[1])
        reach = max(0.0, horiz - 0.5 * min(obj.half[0], obj.half[1]) * 2.0)
        if reach <= radius:
            out.append((horiz, obj))
    out.sort(key=lambda t: (t[0], t[1].id))
    return out


def analyse(house: House, view: SceneView, path: list[int], start_heading: float) -> PathFacts:
    pos = np.array([house.viewpoints[i].pos for i in path])
    d = pos[1:] - pos[:-1]
    headings = [float(h) for h in heading_of(d[:, 0], d[:, 1])]
    elevations = [math.atan2(float(z), math.hypot(float(x), float(y))) for x, y, z in d]
    prev = [start_heading] + headings[:-1]
    dhs = [float(wrap(h - p)) for h, p in zip(headings, prev)]
    rooms: list[Optional[int]] = []
    for i in path:
        vp = house.viewpoints[i]
        rooms.append(None if vp.kind == "doorway" else vp.room)
    facts = PathFacts(house, path, start_heading, headings, elevations, dhs, rooms)
    ev = facts.events
    ev.append(Event("start", 0, room=facts.start_room, viewpoint=0))
    current = facts.start_room
    left_start = False
    last_door: Optional[int] = None
    k_move = len(path) - 1
    i = 0
    while i < k_move:
        cat = turn_category(dhs[i])
        vertical = abs(elevations[i]) >= STAIR_ELEVATION and (
            house.viewpoints[path[i]].kind == "stairs" or house.viewpoints[path[i + 1]].kind == "stairs")
        if vertical:
            direction = "up" if elevations[i] > 0 else "down"
            j = i
            while j + 1 < k_move and abs(elevations[j + 1]) >= STAIR_ELEVATION and (elevations[j + 1] > 0) == (direction == "up"):
                j += 1
            if cat in ("left", "right", "back"):
                ev.append(Event("turn", i, category=cat, dh=dhs[i], viewpoint=i))
            ev.append(Event("stairs", i, category=direction, viewpoint=j + 1, room=rooms[j + 1]))
            current = rooms[j + 1] if rooms[j + 1] is not None else current
            i = j + 1
            continue
        if cat in ("left", "right", "back"):
            ev.append(Event("turn", i, category=cat, dh=dhs[i], viewpoint=i))
        door = _door_between(house, path[i], path[i + 1])
        nxt = rooms[i + 1]
        if door is not None and door == last_door:
            door = None  # the second half of walking through a doorway viewpoint
        if door is not None:
            last_door = door
        if door is not None and (nxt is None or nxt != current):
            if not left_start and current == facts.start_room:
                ev.append(Event("exit", i, room=current, door=door, viewpoint=i))
                left_start = True
            ev.append(Event("door", i, door=door, viewpoint=i + 1, room=current))
        if nxt is not None and nxt != current:
            if not left_start and current == facts.start_room:
                ev.append(Event("exit", i, room=current, viewpoint=i))
                left_start = True
            if house.rooms[nxt].type != STAIRWELL:
                ev.append(Event("enter", i, room=nxt, viewpoint=i + 1))
            current = nxt
        elif nxt is not None and house.rooms[nxt].type == "hallway" and i + 1 < k_move and rooms[i] == nxt:
            if not any(e.kind == "along" and e.room == nxt for e in ev):
                ev.append(Event("along", i, room=nxt, viewpoint=i + 1))
        if i + 1 < k_move:
            near = landmark_objects(house, view, path[i + 1], PASS_RANGE)
            if near:
                obj = near[0][1]
                vp = house.viewpoints[path[i + 1]]
                rel = float(wrap(float(heading_of(obj.center[0] - vp.pos[0], obj.center[1] - vp.pos[1])) - headings[i]))
                ev.append(Event("pass", i, obj=obj.id, viewpoint=i + 1, side=side_of(rel), room=obj.room,
                                category=cat, dh=dhs[i]))
        i += 1
    goal = path[-1]
    near = landmark_objects(house, view, goal, STOP_RANGE)
    stop = Event("stop", k_move, room=facts.goal_room, viewpoint=len(path) - 1)
    if near:
        # prefer an object whose name is unique in the goal room, so the stop is unambiguous
        names = [o.name for o in house.objects if o.room == near[0][1].room]
        unique = [(dist, o) for dist, o in near if names.count(o.name) == 1]
        obj = (unique or near)[0][1]
        stop.obj = obj.id
        vp = house.viewpoints[goal]
        rel = float(wrap(float(heading_of(obj.center[0] - vp.pos[0], obj.center[1] - vp.pos[1])) - headings[-1]))
        stop.side = side_of(rel)
    gvp = house.viewpoints[goal]
    if gvp.kind == "doorway":
        stop.door = gvp.door
    ev.append(stop)
    return facts


def object_attribute_phrase(obj: Obj, rng, allow_attr: bool = True) -> tuple[str, str]:
    """(surface form, name used) for an object: an optional true colour or material, maybe a synonym."""
    name = obj.name
    if rng.random() < 0.25 and catalog.object_synonyms(name):
        name = rng.choice(catalog.object_synonyms(name))
    attr = ""
    if allow_attr:
        roll = rng.random()
        if roll < 0.35 and obj.colour:
            attr = obj.colour
        elif roll < 0.5 and obj.material:
            attr = obj.material
    return (f"{attr} {name}" if attr else name), name
