"""The house model: the dataclasses every generator stage fills in and every later
module reads.

A ``House`` is floors (``floor_z``) of axis-aligned ``Room``s joined by ``Door``s (doors
and open doorways) and, between floors, by ``Stair``s; it holds its furniture as ``Obj``
boxes, its Matterport-like ``Viewpoint``s with their edges and line-of-sight matrix, and
the walls of each floor. This module also owns ``HouseShape`` (the generator's size
knobs), the constants shared by the stages (camera height, ceiling, the stairwell room
type, steps per flight), ``LayoutError``, and the house as Matterport's connectivity
records. Drawing a house is ``generate.generate_house``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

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
