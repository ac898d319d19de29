"""REVERIE goal instructions: a room, an object and what to do with it, not a route.

The object and the room are each named so that no other one in the house fits the
phrase (colour, material, the furniture it stands on, the floor, an object only that
room holds); a target that cannot be named uniquely gets no instruction.
"""

from __future__ import annotations

import random
from typing import Optional

from dvvln.world import catalog
from dvvln.world.captioner import room_word
from dvvln.world.house import House, Obj
from dvvln.world.language import capitalize


def describe_target(house: House, obj: Obj, r: random.Random) -> Optional[tuple[str, str]]:
    """(target phrase, disambiguator) naming obj uniquely within its room, or None."""
    same = [o for o in house.objects if o.room == obj.room and o.name == obj.name and o.id != obj.id]
    name = obj.name
    if not same:
        if r.random() < 0.4 and obj.colour:
            return f"{obj.colour} {name}", "colour"
        return name, "name"
    if obj.colour and all(o.colour != obj.colour for o in same):
        return f"{obj.colour} {name}", "colour"
    if obj.material and all(o.material != obj.material for o in same):
        return f"{obj.material} {name}", "material"
    if obj.parent is not None and all(o.parent is None or house.objects[o.parent].name != house.objects[obj.parent].name
                                      for o in same):
        return f"{name} on the {house.objects[obj.parent].name}", "parent"
    return None


def describe_room(house: House, room: int, r: random.Random) -> Optional[tuple[str, dict]]:
    """(room phrase, facts) naming the room uniquely within the house, or None."""
    rm = house.rooms[room]
    word = room_word(rm.type)
    same = [x for x in house.rooms if x.type == rm.type and x.id != rm.id]
    n_floors = len(house.floor_z)

    def floor_phrase() -> str:
        if n_floors == 2 and r.random() < 0.5:
            return "upstairs" if rm.floor == 1 else "downstairs"
        if r.random() < 0.5:
            return f"on level {rm.floor + 1}"
        return f"on the {catalog.FLOOR_WORDS[rm.floor]} floor"

    if not same:
        if n_floors > 1 and r.random() < 0.35:
            fp = floor_phrase()
            return f"{word} {fp}", {"floor": rm.floor, "floor_phrase": fp}
        return word, {}
    if all(x.floor != rm.floor for x in same):
        fp = floor_phrase()
        return f"{word} {fp}", {"floor": rm.floor, "floor_phrase": fp}
    names_here = {o.name for o in house.objects if o.room == room and catalog.OBJECTS[o.name].placement != "on"}
    names_other = {o.name for x in same for o in house.objects if o.room == x.id}
    distinct = sorted(names_here - names_other - {"door", "ceiling light"})
    if distinct:
        key = r.choice(distinct)
        return f"{word} with the {key}", {"distinct_object": key}
    return None


def realize_reverie(house: House, obj: Obj, r: random.Random, path_index: int, n: int = 3) -> Optional[list[tuple[str, dict]]]:
    """n REVERIE goal instructions for a target object, or None when it cannot be named uniquely."""
    out = []
    for _ in range(n):
        target = describe_target(house, obj, r)
        room = describe_room(house, obj.room, r)
        if target is None or room is None:
            return None
        tphrase, how = target
        rphrase, rfacts = room
        verb = r.choice(catalog.OBJECTS[obj.name].verbs)
        templates = (
            "Go to the {R} and {V} the {T}",
            "{V} the {T} in the {R}",
            "In the {R}, {V} the {T}",
            "Head to the {R} and {V} the {T} there",
            "Please {V} the {T} in the {R}",
            "Walk to the {R} and {V} the {T}",
            "Could you go to the {R} and {V} the {T}",
        )
        text = r.choice(templates).format(R=rphrase, V=verb, T=tphrase)
        text = capitalize(text)
        if text.startswith("Could you"):
            text += "?"
        elif r.random() < 0.5:
            text += "."
        meta = {
            "style": "reverie",
            "mentions": [
                {"kind": "object", "id": obj.id, "name": obj.name, "surface": tphrase, "path_index": path_index,
                 "relation": "target", "disambiguation": how},
                {"kind": "room", "id": obj.room, "name": house.rooms[obj.room].type, "surface": rphrase,
                 "path_index": path_index, **rfacts},
            ],
            "turns": [],
            "verb": verb,
        }
        out.append((text, meta))
    return out
