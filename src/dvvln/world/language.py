"""Instructions from path events: several grammars and lexicons, never a single template.

Each realizer returns the text and a metadata record listing every landmark and turn it
mentions (with the path index it refers to and the exact surface words), so the claims
an instruction makes can be checked against the scene.
"""

from __future__ import annotations

import random
from typing import Optional

from dvvln.world import catalog
from dvvln.world.captioner import room_word
from dvvln.world.house import STAIRWELL, House, Obj
from dvvln.world.pathfacts import Event, PathFacts, object_attribute_phrase

R2R_STYLES = ("imperative", "terse", "narrative", "casual", "landmark")

TURN_WORDS = {
    "left": ("turn left", "make a left", "take a left", "go left", "hang a left", "turn to your left"),
    "right": ("turn right", "make a right", "take a right", "go right", "hang a right", "turn to your right"),
    "back": ("turn around", "turn back around", "make a u-turn", "turn all the way around"),
}
EXIT_WORDS = ("exit the {R}", "walk out of the {R}", "leave the {R}", "go out of the {R}", "step out of the {R}")
ENTER_WORDS = ("enter the {R}", "walk into the {R}", "go into the {R}", "head into the {R}", "step into the {R}")
DOOR_WORDS = ("go through the {D}", "walk through the {D}", "pass through the {D}", "head through the {D}")
STAIR_WORDS = {
    "up": ("go up the stairs", "walk up the staircase", "climb the stairs", "take the stairs up", "head up the steps"),
    "down": ("go down the stairs", "walk down the staircase", "take the stairs down", "head down the steps",
             "descend the stairs"),
}
PASS_WORDS = ("walk past the {O}", "go past the {O}", "pass the {O}", "continue past the {O}", "walk by the {O}")
SIDE_WORDS = ("with the {O} on your {S}", "keeping the {O} on your {S}", "passing the {O} on your {S}")
ALONG_WORDS = ("walk down the {R}", "go along the {R}", "follow the {R}", "continue down the {R}")
STOP_OBJ = ("stop {P} the {O}", "wait {P} the {O}", "stand {P} the {O}", "stop when you reach the {O}",
            "come to a stop {P} the {O}", "wait {P} the {O} there")
STOP_PREP = ("next to", "by", "near", "beside", "close to")
STOP_ROOM = ("stop in the {R}", "wait in the {R}", "stop once you are inside the {R}", "stop just inside the {R}",
             "wait there in the {R}")
FORWARD_WORDS = ("walk forward", "go straight", "walk straight ahead", "keep going forward", "continue straight")
CONNECT = {
    "imperative": (" and ", ", then ", " and then "),
    "terse": (", ",),
    "narrative": (", then ", " and ", ". After that, ", ". Next, ", ". Then "),
    "casual": (" and ", ", ", " then "),
    "landmark": (", then ", " and ", ", "),
}


class Recorder:
    """Collects what a piece of text claims about the path."""

    def __init__(self, house: House, facts: Optional[PathFacts]):
        self.house = house
        self.facts = facts
        self.mentions: list[dict] = []
        self.turns: list[dict] = []

    def obj(self, r: random.Random, obj: Obj, path_index: int, relation: str, allow_attr: bool = True) -> str:
        """Name an object; relation says what is claimed: passed, stopped at, or faced at the start."""
        surface, name = object_attribute_phrase(obj, r, allow_attr)
        self.mentions.append({"kind": "object", "id": obj.id, "name": obj.name, "surface": surface,
                              "path_index": path_index, "relation": relation})
        return surface

    def room(self, r: random.Random, room: int, path_index: int, synonyms: bool = True) -> str:
        rtype = self.house.rooms[room].type
        word = room_word(rtype)
        if synonyms and r.random() < 0.2 and catalog.room_synonyms(rtype):
            word = r.choice(catalog.room_synonyms(rtype))
        self.mentions.append({"kind": "room", "id": room, "name": rtype, "surface": word, "path_index": path_index})
        return word

    def door(self, r: random.Random, door: int, path_index: int) -> str:
        d = self.house.doors[door]
        if d.kind == "opening":
            word = r.choice(("doorway", "opening", "archway", "open doorway"))
        else:
            word = r.choice(("door", "doorway", "open door"))
        self.mentions.append({"kind": "door", "id": door, "name": d.kind, "surface": word, "path_index": path_index})
        return word

    def stairs(self, direction: str, path_index: int, surface: str) -> None:
        self.mentions.append({"kind": "stairs", "direction": direction, "surface": surface, "path_index": path_index})

    def turn(self, event: Event, surface: str) -> None:
        self.turns.append({"move": event.move, "category": event.category, "dh": round(event.dh, 4), "surface": surface})

    def meta(self, **extra) -> dict:
        return {"mentions": self.mentions, "turns": self.turns, **extra}


def capitalize(text: str) -> str:
    return text[:1].upper() + text[1:] if text else text


def _stair_end(house: House, vp_index: int) -> str:
    for s in house.stairs:
        if s.viewpoints and vp_index == s.viewpoints[-1]:
            return "top"
        if s.viewpoints and vp_index == s.viewpoints[0]:
            return "bottom"
    return ""


def _stop_clause(r: random.Random, rec: Recorder, facts: PathFacts, ev: Event, style: str) -> str:
    house = facts.house
    goal = facts.path[-1]
    end = _stair_end(house, goal)
    if end and r.random() < 0.7:
        return r.choice((f"stop at the {end} of the stairs", f"wait at the {end} of the staircase",
                         f"stop when you reach the {end} of the stairs"))
    if ev.obj is not None and r.random() < 0.85:
        obj = house.objects[ev.obj]
        o = rec.obj(r, obj, ev.viewpoint, "stop")
        if style == "terse":
            return r.choice((f"stop at {o}", f"stop by {o}", f"wait at the {o}"))
        prep = r.choice(STOP_PREP + (("in front of",) if ev.side == "ahead" else ()))
        clause = r.choice(STOP_OBJ).format(P=prep, O=o)
        if ev.side in ("left", "right") and r.random() < 0.4:
            clause += f" on your {ev.side}"
        return clause
    gvp = house.viewpoints[goal]
    if gvp.kind == "doorway" and gvp.door is not None:
        rec.mentions.append({"kind": "door", "id": gvp.door, "name": house.doors[gvp.door].kind, "surface": "doorway",
                             "path_index": ev.viewpoint})
        return r.choice(("stop in the doorway", "wait in the doorway", "stop right in the doorway"))
    R = rec.room(r, facts.goal_room, ev.viewpoint)
    return r.choice(STOP_ROOM).format(R=R)


def _clause(r: random.Random, rec: Recorder, facts: PathFacts, ev: Event, style: str) -> Optional[str]:
    house = facts.house
    if ev.kind == "turn":
        words = TURN_WORDS[ev.category]
        phrase = r.choice(words)
        rec.turn(ev, phrase)
        return phrase
    if ev.kind == "exit":
        R = rec.room(r, ev.room, ev.viewpoint)  # type: ignore[arg-type]
        if style == "terse" and r.random() < 0.5:
            return f"exit {R}"
        if style == "casual":
            return r.choice((f"head out of the {R}", f"get out of the {R}", f"leave the {R}"))
        return r.choice(EXIT_WORDS).format(R=R)
    if ev.kind == "enter":
        R = rec.room(r, ev.room, ev.viewpoint)  # type: ignore[arg-type]
        if style == "casual":
            return r.choice((f"keep going until you hit the {R}", f"make your way into the {R}", f"pop into the {R}"))
        if style == "terse" and r.random() < 0.5:
            return f"into {R}"
        return r.choice(ENTER_WORDS).format(R=R)
    if ev.kind == "door":
        D = rec.door(r, ev.door, ev.viewpoint)  # type: ignore[arg-type]
        return r.choice(DOOR_WORDS).format(D=D)
    if ev.kind == "stairs":
        phrase = r.choice(STAIR_WORDS[ev.category])
        rec.stairs(ev.category, ev.viewpoint, phrase)
        return phrase
    if ev.kind == "pass":
        obj = house.objects[ev.obj]  # type: ignore[index]
        O = rec.obj(r, obj, ev.viewpoint, "pass")
        if ev.side in ("left", "right") and r.random() < 0.5:
            if ev.category == "forward" and r.random() < 0.6:
                lead = r.choice(FORWARD_WORDS)
                rec.turn(ev, lead)  # "forward" is a claim about this move too
            else:
                lead = r.choice(("walk on", "keep walking", "carry on"))
            return lead + " " + r.choice(SIDE_WORDS).format(O=O, S=ev.side)
        return r.choice(PASS_WORDS).format(O=O)
    if ev.kind == "along":
        R = rec.room(r, ev.room, ev.viewpoint)  # type: ignore[arg-type]
        return r.choice(ALONG_WORDS).format(R=R)
    if ev.kind == "stop":
        return _stop_clause(r, rec, facts, ev, style)
    return None


_KEEP = {  # probability of verbalizing an event kind, per style
    "imperative": {"turn": 0.85, "exit": 0.85, "enter": 0.8, "door": 0.3, "stairs": 1.0, "pass": 0.35, "along": 0.5},
    "terse": {"turn": 0.9, "exit": 0.8, "enter": 0.7, "door": 0.25, "stairs": 1.0, "pass": 0.2, "along": 0.3},
    "narrative": {"turn": 0.7, "exit": 0.8, "enter": 0.8, "door": 0.35, "stairs": 1.0, "pass": 0.4, "along": 0.5},
    "casual": {"turn": 0.85, "exit": 0.85, "enter": 0.7, "door": 0.3, "stairs": 1.0, "pass": 0.3, "along": 0.4},
    "landmark": {"turn": 0.35, "exit": 0.7, "enter": 0.85, "door": 0.5, "stairs": 1.0, "pass": 0.6, "along": 0.4},
    "rxr": {"turn": 1.0, "exit": 1.0, "enter": 1.0, "door": 0.7, "stairs": 1.0, "pass": 0.85, "along": 0.8},
}
_MAX_PASS = {"imperative": 2, "terse": 1, "narrative": 2, "casual": 1, "landmark": 3, "rxr": 6}


def _select(r: random.Random, facts: PathFacts, style: str) -> list[Event]:
    keep = _KEEP[style]
    chosen: list[Event] = []
    passes = 0
    for ev in facts.events:
        if ev.kind in ("start", "stop"):
            continue
        if ev.kind == "pass":
            if passes >= _MAX_PASS[style] or r.random() >= keep["pass"]:
                continue
            passes += 1
            chosen.append(ev)
            continue
        if r.random() < keep.get(ev.kind, 0.0):
            chosen.append(ev)
    if not chosen:
        movable = [e for e in facts.events if e.kind not in ("start", "stop")]
        if movable:
            chosen.append(movable[0])
    return chosen


def realize_r2r(facts: PathFacts, r: random.Random, style: str) -> tuple[str, dict]:
    """One R2R-style instruction (about 10-40 words) in the given style."""
    rec = Recorder(facts.house, facts)
    events = _select(r, facts, style)
    clauses = []
    for ev in events:
        c = _clause(r, rec, facts, ev, style)
        if c:
            clauses.append(c)
    stop = facts.events[-1]
    final = _stop_clause(r, rec, facts, stop, style)
    if style == "terse":
        text = ", ".join(clauses + [final]) + "."
        if r.random() < 0.5:
            text = capitalize(text)
    elif style == "narrative":
        opening = ""
        if r.random() < 0.6:
            R = rec.room(r, facts.start_room, 0)
            opening = r.choice((f"You are in the {R}. ", f"You start in the {R}. ", f"Starting in the {R}, "))
        body = _join(r, clauses, style)
        if opening.endswith(", "):
            text = opening + body
        else:
            text = opening + capitalize(body)
        text += r.choice((". Finally, ", ". Once there, ", ". At the end, ")) + final + "."
    elif style == "casual":
        body = _join(r, clauses, style)
        text = capitalize(body) + r.choice(("; ", ", and ", " and ")) + final + r.choice((".", " there.", "."))
    elif style == "landmark":
        body = _join(r, clauses, style)
        text = capitalize(body) + ", and " + final + "."
    else:  # imperative: short sentences
        sentences = []
        i = 0
        while i < len(clauses):
            n = 2 if i + 1 < len(clauses) and r.random() < 0.55 else 1
            sentences.append(capitalize(" and ".join(clauses[i:i + n])))
            i += n
        sentences.append(capitalize(final))
        text = ". ".join(sentences) + "."
    return _tidy(text), rec.meta(style=style)


def _join(r: random.Random, clauses: list[str], style: str) -> str:
    if not clauses:
        return r.choice(("go on", "keep walking", "carry on"))
    out = clauses[0]
    last = ""
    for c in clauses[1:]:
        options = [x for x in CONNECT[style] if x != last] or list(CONNECT[style])
        last = r.choice(options)
        out += last + c
    return out


def _tidy(text: str) -> str:
    text = " ".join(text.split())
    text = text.replace(" .", ".").replace("..", ".").replace(" ,", ",")
    parts = text.split(". ")
    return ". ".join(capitalize(p) for p in parts)


# ---------------------------------------------------------------------------------------
# RxR: long, every event, sides and orientation


def realize_rxr_en(facts: PathFacts, r: random.Random, facing: Optional[Obj]) -> tuple[str, dict]:
    """A long RxR-style English instruction that verbalizes nearly every event."""
    rec = Recorder(facts.house, facts)
    R = rec.room(r, facts.start_room, 0)
    opening = r.choice((f"You are starting in the {R}", f"You begin in the {R}", f"Right now you are in the {R}"))
    if facing is not None:
        o = rec.obj(r, facing, 0, "facing")
        opening += r.choice((f", facing the {o}", f", looking toward the {o}"))
    sentences = [opening]
    events = _select(r, facts, "rxr")
    for ev in events:
        c = _clause(r, rec, facts, ev, "rxr")
        if not c:
            continue
        lead = r.choice(("", "Now ", "Then ", "Next, ", "After that, ", ""))
        sentences.append(lead + c)
    stop = facts.events[-1]
    final = _stop_clause(r, rec, facts, stop, "rxr")
    sentences.append(r.choice(("Finally, ", "", "Once you are there, ")) + final)
    sentences.append(r.choice(("That is your destination", "You have reached the goal", "This is where you end",
                               "You are done")))
    return _tidy(". ".join(capitalize(s) for s in sentences) + "."), rec.meta(style="rxr")


def _hi_obj(rec: Recorder, obj: Obj, path_index: int, relation: str, r: random.Random) -> str:
    word = catalog.HINDI_OBJECTS.get(obj.name, obj.name)
    if r.random() < 0.3 and obj.colour in catalog.HINDI_COLOURS:
        word = f"{catalog.HINDI_COLOURS[obj.colour]} {word}"
    rec.mentions.append({"kind": "object", "id": obj.id, "name": obj.name, "surface": word, "path_index": path_index,
                         "relation": relation})
    return word


def _hi_room(rec: Recorder, room: int, path_index: int) -> str:
    rtype = rec.house.rooms[room].type
    word = catalog.HINDI_ROOMS.get(rtype, "seedhiyon wala hissa" if rtype == STAIRWELL else rtype)
    rec.mentions.append({"kind": "room", "id": room, "name": rtype, "surface": word, "path_index": path_index})
    return word


def realize_rxr_hi(facts: PathFacts, r: random.Random) -> tuple[str, dict]:
    """A short transliterated Hindi instruction (the hi-IN records an English filter must drop)."""
    rec = Recorder(facts.house, facts)
    parts = [f"Aap {_hi_room(rec, facts.start_room, 0)} mein hain"]
    for ev in _select(r, facts, "terse")[:4]:
        if ev.kind == "turn":
            word = {"left": "baayen mudiye", "right": "daayen mudiye", "back": "peeche mudiye"}[ev.category]
            rec.turn(ev, word)
            parts.append(word)
        elif ev.kind == "exit":
            parts.append(f"{_hi_room(rec, ev.room, ev.viewpoint)} se bahar nikaliye")  # type: ignore[arg-type]
        elif ev.kind == "enter":
            parts.append(f"{_hi_room(rec, ev.room, ev.viewpoint)} mein jaiye")  # type: ignore[arg-type]
        elif ev.kind == "stairs":
            word = "seedhiyon se upar jaiye" if ev.category == "up" else "seedhiyon se neeche jaiye"
            rec.stairs(ev.category, ev.viewpoint, word)
            parts.append(word)
        elif ev.kind == "door":
            rec.mentions.append({"kind": "door", "id": ev.door, "name": facts.house.doors[ev.door].kind,  # type: ignore[index]
                                 "surface": "darwaze", "path_index": ev.viewpoint})
            parts.append("darwaze se hokar jaiye")
        elif ev.kind == "pass":
            parts.append(f"{_hi_obj(rec, facts.house.objects[ev.obj], ev.viewpoint, 'pass', r)} ke paas se guzariye")  # type: ignore[index]
        elif ev.kind == "along":
            parts.append("seedha chaliye")
    stop = facts.events[-1]
    if stop.obj is not None:
        parts.append(f"{_hi_obj(rec, facts.house.objects[stop.obj], stop.viewpoint, 'stop', r)} ke paas ruk jaiye")
    else:
        parts.append(f"{_hi_room(rec, facts.goal_room, stop.viewpoint)} mein ruk jaiye")
    text = parts[0] + ". " + ", phir ".join(parts[1:]) + "."
    return capitalize(text), rec.meta(style="hindi")


# ---------------------------------------------------------------------------------------
