"""What each viewpoint sees, written as the real vision-to-text files are.

For every viewpoint the visible entities (objects, doors and openings with the room
behind them, staircases) are found by line of sight and projected to heading and
elevation spans. From those spans come the NavGPT 8-sector captions, the NavCoT 36-view
captions, NavGPT objects_list and navigable maps, and REVERIE BBox files, so every
file describes the same scene. A captioner-noise model (missed objects, synonyms,
wrong attributes, confused rooms, generic captions) keeps captions from being a
perfect oracle; the noise never touches the annotation-like files (BBox, objects_list).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Optional

import numpy as np

from dvvln.world import catalog
from dvvln.world.geometry import TWO_PI, angular_span, angular_spans, heading_of, wrap
from dvvln.world.house import STAIRWELL, House, Obj, Viewpoint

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


def room_word(room_type: str) -> str:
    """The noun a caption or an instruction uses for a room type."""
    return "stairwell" if room_type == STAIRWELL else room_type


def article(phrase: str) -> str:
    return ("an " if phrase[:1].lower() in "aeiou" else "a ") + phrase


def _cap_first(text: str) -> str:
    return text[:1].upper() + text[1:]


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


@dataclass(frozen=True)
class NoiseModel:
    """Captioner errors, all scaled by one level in [0, 1]."""

    level: float = 0.2

    def __post_init__(self) -> None:
        if not 0.0 <= self.level <= 1.0:
            raise ValueError(f"caption noise must be within [0, 1], got {self.level}")

    @property
    def miss(self) -> float:
        return 0.5 * self.level

    @property
    def synonym(self) -> float:
        return 0.5 * self.level

    @property
    def attribute(self) -> float:
        return 0.4 * self.level

    @property
    def generic(self) -> float:
        return 0.25 * self.level

    @property
    def room(self) -> float:
        return 0.2 * self.level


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


# ---------------------------------------------------------------------------------------
# captions


class Captioner:
    """Turns view windows into captions in the style of an image captioner, with noise."""

    def __init__(self, view: SceneView, noise: NoiseModel, floors: dict[int, str]):
        self.view = view
        self.house = view.house
        self.noise = noise
        self.floors = floors  # room id -> floor covering word

    def _room_name(self, r: random.Random, room: int) -> str:
        name = room_word(self.house.rooms[room].type)
        if r.random() < self.noise.room:
            options = catalog.CONFUSABLE_ROOMS.get(self.house.rooms[room].type, ())
            if options:
                name = r.choice(options)
        elif r.random() < 0.5 * self.noise.synonym and catalog.room_synonyms(name):
            name = r.choice(catalog.room_synonyms(name))
        return name

    def _object_phrase(self, r: random.Random, ent: Entity) -> str:
        obj = ent.obj
        assert obj is not None
        name = obj.name
        if r.random() < self.noise.synonym and catalog.object_synonyms(name):
            name = r.choice(catalog.object_synonyms(name))
        roll = r.random()
        attr = ""
        if roll < 0.45 and obj.colour:
            attr = obj.colour
            if r.random() < self.noise.attribute:
                attr = r.choice([c for c in catalog.COLOURS if c != obj.colour])
        elif roll < 0.65 and obj.material:
            attr = obj.material
            if r.random() < self.noise.attribute:
                attr = r.choice([m for m in catalog.MATERIALS if m != obj.material])
        return article(f"{attr} {name}" if attr else name)

    def _door_phrase(self, r: random.Random, ent: Entity) -> str:
        if ent.kind == "opening":
            return r.choice(("an open doorway", "an archway", "a wide opening", "a doorway"))
        obj = ent.obj
        assert obj is not None
        attr = obj.colour if r.random() < 0.5 else obj.material
        if attr and r.random() < self.noise.attribute:
            attr = r.choice([c for c in catalog.COLOURS if c != attr])
        return article(f"{attr} door" if attr else "door")

    def caption(self, r: random.Random, vp: Viewpoint, heading: float, hits: list[tuple[float, Entity]],
                layer: str) -> str:
        """One caption for a view window, from the entities in it (most salient first)."""
        if r.random() < self.noise.generic:
            return r.choice(catalog.GENERIC_CAPTIONS)
        own = self.view.looking_into(vp, heading)
        hits = [(s, e) for s, e in hits if not (e.kind == "object" and r.random() < self.noise.miss)]
        stairs = [e for _, e in hits if e.kind == "stairs"]
        doors = [e for _, e in hits if e.beyond is not None and e.kind in ("object", "opening")
                 and (e.obj is None or e.obj.name == "door") and e.distance < 5.0]
        things = [e for _, e in hits if e.kind == "object" and e.name != "door"][:3]
        room_of_view = own
        if things and things[0].room is not None and things[0].room != own:
            room_of_view = things[0].room
        R = self._room_name(r, room_of_view)
        aR = article(R)
        if stairs and (layer != "top" or stairs[0].direction == "up") and r.random() < 0.8:
            s = stairs[0]
            if s.direction == "up":
                return r.choice(("a staircase leading up", "a set of stairs going up to the next floor",
                                 f"stairs in {aR} leading upstairs", "a wooden staircase going up",
                                 f"{aR} with a staircase going up"))
            return r.choice(("stairs leading down", "a staircase going down to the floor below",
                             "a view down a staircase", f"{aR} with stairs going down", "the top of a staircase"))
        if doors and (layer == "middle" or not things) and r.random() < 0.75:
            d = doors[0]
            B = self._room_name(r, d.beyond) if d.beyond is not None else "room"
            aB = article(B)
            door = self._door_phrase(r, d)
            return r.choice((f"{door} leading to {aB}", f"{door} to {aB}", f"{aR} with {door} leading to {aB}",
                             f"{door} opening into {aB}", f"a view through {door} into {aB}"))
        if things:
            k = min(len(things), 1 + int(r.random() < 0.6) + int(r.random() < 0.2))
            phrases = [self._object_phrase(r, e) for e in things[:k]]
            if k == 1:
                o = phrases[0]
                return r.choice((f"{aR} with {o}", f"{o} in {aR}", f"{o} in the corner of {aR}",
                                 f"a close up of {o}", f"{o} against a wall", f"{aR} with {o} in it"))
            if k == 2:
                a, b = phrases
                return r.choice((f"{aR} with {a} and {b}", f"{a} and {b} in {aR}", f"{a} next to {b}",
                                 f"{aR} with {a} next to {b}"))
            return f"{aR} with {phrases[0]}, {phrases[1]} and {phrases[2]}"
        cover = self.floors.get(room_of_view, "wooden")
        if layer == "down":
            return r.choice((f"a {cover} floor in {aR}", f"the floor of {aR}", f"{aR} with a {cover} floor"))
        if layer == "top":
            return r.choice((f"a white ceiling in {aR}", f"the ceiling of {aR}", "a ceiling with recessed lights",
                             "a white ceiling"))
        return r.choice((f"a white wall in {aR}", f"{aR} with white walls", "a blank wall", f"a corner of {aR}"))

    def summary(self, r: random.Random, vp: Viewpoint, heading: float, hits: list[tuple[float, Entity]]) -> str:
        """One sentence for a 45-degree sector (the observations_list_summarized layout)."""
        if r.random() < self.noise.generic:
            return r.choice(catalog.GENERIC_CAPTIONS).capitalize() + "."
        hits = [(s, e) for s, e in hits if not (e.kind == "object" and r.random() < self.noise.miss)]
        own = self.view.looking_into(vp, heading)
        things = [e for _, e in hits if e.kind == "object" and e.name != "door"][:3]
        doors = [e for _, e in hits if e.beyond is not None and (e.obj is None or e.obj.name == "door") and e.distance < 5.0]
        stairs = [e for _, e in hits if e.kind == "stairs"]
        if things and things[0].room is not None and things[0].room != own:
            own = things[0].room
        R = self._room_name(r, own)
        aR, AR = article(R), _cap_first(article(R))
        parts = [self._object_phrase(r, e) for e in things]
        if stairs:
            tail = "a staircase leading up" if stairs[0].direction == "up" else "stairs going down"
            parts.append(tail)
        elif doors:
            d = doors[0]
            B = self._room_name(r, d.beyond) if d.beyond is not None else "room"
            parts.append(f"{self._door_phrase(r, d)} leading to {article(B)}")
        if not parts:
            return r.choice((f"A plain wall in {aR}.", f"A quiet corner of {aR}.", f"An empty part of {aR}."))
        listing = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
        lead = r.choice((f"{AR} with ", f"A view of {aR} featuring ", f"In {aR}, there is "))
        return lead + listing + "."


# ---------------------------------------------------------------------------------------
# files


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


__all__ = [
    "BBOX_RANGE", "HFOV", "VFOV", "IMAGE_W", "IMAGE_H", "NoiseModel", "SceneView", "Captioner", "Entity",
    "captions_for_house", "navigable_for_house", "bbox_and_objects_for_house", "room_word", "article", "bbox_name",
    "VIEW_HEADINGS", "VIEW_ELEVATIONS", "TWO_PI",
]
