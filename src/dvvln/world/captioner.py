"""The captioner: view windows of a ``SceneView`` turned into image-captioner sentences.

``Captioner`` writes one caption per view window (an 8-sector layer or a 36-view
image) and one summary sentence per 45-degree sector, in the style of a real image
captioner, from the entities in the window. ``NoiseModel`` keeps captions from being a
perfect oracle (missed objects, synonyms, wrong attributes, confused rooms, generic
captions); the noise never touches the annotation-like files (BBox, objects_list). Also
the room nouns and articles that captions and instructions share.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from dvvln.world import catalog
from dvvln.world.house import STAIRWELL, Viewpoint
from dvvln.world.visibility import Entity, SceneView


def room_word(room_type: str) -> str:
    """The noun a caption or an instruction uses for a room type."""
    return "stairwell" if room_type == STAIRWELL else room_type


def article(phrase: str) -> str:
    return ("an " if phrase[:1].lower() in "aeiou" else "a ") + phrase


def _cap_first(text: str) -> str:
    return text[:1].upper() + text[1:]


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


__all__ = ["NoiseModel", "Captioner", "room_word", "article"]
