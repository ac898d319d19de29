"""What a synthetic house can contain: room types, furniture per room type, attributes,
and the synonyms a captioner or an annotator may use.

Kept as plain data so generation, captions and instructions all draw names from one
place and the tests can check a mention against the object it names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

COLOURS = ("white", "black", "grey", "brown", "blue", "red", "green", "beige", "yellow", "orange", "silver")
MATERIALS = ("wooden", "metal", "glass", "leather", "fabric", "marble", "ceramic", "wicker", "plastic")

# Where an object sits: against a wall, free in the room, on the ceiling, on a parent
# object, or in the wall itself (windows, paintings).
WALL, CENTER, CEILING, ON, MOUNTED = "wall", "center", "ceiling", "on", "mounted"


@dataclass(frozen=True)
class ObjectSpec:
    """One kind of object and how it is placed in a room."""

    name: str
    placement: str
    size: tuple[float, float, float]  # width (along the wall), depth, height in metres
    z: float = 0.0  # bottom above the floor (mounted/ceiling objects)
    colours: tuple[str, ...] = ()
    materials: tuple[str, ...] = ()
    parent: tuple[str, ...] = ()  # for placement ON: objects it may sit on, in preference order
    target: bool = True  # may be a REVERIE goal object
    verbs: tuple[str, ...] = ("find", "go to")
    synonyms: tuple[str, ...] = ()


def _spec(name, placement, size, **kw) -> ObjectSpec:
    return ObjectSpec(name=name, placement=placement, size=tuple(size), **kw)


S = _spec
OBJECTS: dict[str, ObjectSpec] = {
    s.name: s
    for s in [
        S("bed", WALL, (1.6, 2.0, 0.6), colours=("white", "grey", "blue", "beige"), materials=("wooden", "metal"),
          verbs=("make", "tidy", "straighten the sheets on"), synonyms=("double bed",)),
        S("pillow", ON, (0.5, 0.35, 0.15), parent=("bed",), colours=("white", "blue", "red", "grey", "yellow", "green"),
          verbs=("pick up", "fluff", "bring me"), synonyms=("cushion",)),
        S("nightstand", WALL, (0.5, 0.4, 0.55), colours=("white", "brown", "black"), materials=("wooden",),
          verbs=("dust", "wipe", "open the drawer of"), synonyms=("bedside table", "night table")),
        S("lamp", ON, (0.3, 0.3, 0.5), parent=("nightstand", "desk", "dresser"), colours=("white", "black", "yellow", "beige"),
          materials=("metal", "ceramic", "glass"), verbs=("turn on", "switch off", "unplug"), synonyms=("table lamp",)),
        S("dresser", WALL, (1.2, 0.5, 0.9), colours=("white", "brown", "black"), materials=("wooden",),
          verbs=("dust", "open", "wipe"), synonyms=("chest of drawers",)),
        S("wardrobe", WALL, (1.2, 0.6, 2.0), colours=("white", "brown"), materials=("wooden",),
          verbs=("open", "close", "check"), synonyms=("closet cabinet", "armoire")),
        S("mirror", MOUNTED, (0.8, 0.05, 1.0), z=1.0, materials=("glass",), colours=("silver",),
          verbs=("clean", "wipe", "polish"), synonyms=("wall mirror",)),
        S("rug", CENTER, (2.0, 1.4, 0.02), colours=("blue", "red", "grey", "beige", "green"), materials=("fabric",),
          verbs=("vacuum", "straighten", "roll up"), synonyms=("carpet",)),
        S("window", MOUNTED, (1.2, 0.05, 1.3), z=0.9, materials=("glass",), target=True,
          verbs=("open", "close", "clean"), synonyms=("glass window",)),
        S("curtain", MOUNTED, (1.5, 0.05, 2.2), z=0.2, colours=("white", "blue", "beige", "red", "grey"),
          materials=("fabric",), verbs=("open", "close", "draw"), synonyms=("window curtain",)),
        S("painting", MOUNTED, (1.0, 0.05, 0.7), z=1.4, colours=("blue", "red", "green", "yellow", "black"),
          verbs=("straighten", "dust", "take down"), synonyms=("picture", "artwork")),
        S("plant", CENTER, (0.45, 0.45, 1.0), colours=("green",), materials=("ceramic", "wicker", "plastic"),
          verbs=("water", "move", "bring me"), synonyms=("potted plant", "houseplant")),
        S("ceiling light", CEILING, (0.5, 0.5, 0.15), z=2.6, colours=("white",), target=True,
          verbs=("turn on", "switch off"), synonyms=("light", "ceiling lamp")),
        S("ceiling fan", CEILING, (1.1, 1.1, 0.3), z=2.45, colours=("white", "brown"), materials=("wooden", "metal"),
          verbs=("turn on", "switch off", "dust"), synonyms=("fan",)),
        S("chandelier", CEILING, (0.8, 0.8, 0.6), z=2.3, materials=("glass", "metal"),
          verbs=("turn on", "dust", "switch off"), synonyms=("hanging light",)),
        S("couch", WALL, (2.1, 0.9, 0.85), colours=("grey", "blue", "brown", "beige", "black", "red", "white"),
          materials=("leather", "fabric"), verbs=("sit on", "vacuum", "straighten the cushions on"), synonyms=("sofa",)),
        S("armchair", CENTER, (0.85, 0.85, 0.9), colours=("grey", "blue", "brown", "beige", "red", "green"),
          materials=("leather", "fabric", "wicker"), verbs=("sit on", "move", "vacuum"), synonyms=("lounge chair",)),
        S("coffee table", CENTER, (1.1, 0.6, 0.45), colours=("brown", "black", "white"), materials=("wooden", "glass", "marble"),
          verbs=("clean", "wipe", "clear"), synonyms=("low table",)),
        S("tv", MOUNTED, (1.3, 0.08, 0.75), z=1.0, colours=("black",), verbs=("turn on", "switch off", "dust"),
          synonyms=("television", "flat screen")),
        S("bookshelf", WALL, (1.0, 0.35, 1.9), colours=("brown", "white", "black"), materials=("wooden", "metal"),
          verbs=("dust", "tidy", "get a book from"), synonyms=("bookcase", "shelves")),
        S("fireplace", WALL, (1.5, 0.5, 1.1), colours=("white", "grey", "black"), materials=("marble", "metal"),
          verbs=("clean", "light"), synonyms=("hearth",)),
        S("vase", ON, (0.2, 0.2, 0.35), parent=("coffee table", "dining table", "dresser", "cabinet"), colours=("white", "blue", "red", "green"),
          materials=("glass", "ceramic"), verbs=("pick up", "bring me", "refill"), synonyms=("flower vase",)),
        S("dining table", CENTER, (1.8, 1.0, 0.75), colours=("brown", "white", "black"), materials=("wooden", "glass", "marble"),
          verbs=("clean", "wipe", "set"), synonyms=("table",)),
        S("chair", CENTER, (0.45, 0.45, 0.9), colours=("brown", "black", "white", "red", "grey"),
          materials=("wooden", "metal", "plastic", "leather"), verbs=("push in", "move", "sit on"), synonyms=("seat",)),
        S("cabinet", WALL, (1.0, 0.45, 0.9), colours=("white", "brown", "grey"), materials=("wooden",),
          verbs=("open", "wipe", "close"), synonyms=("cupboard",)),
        S("counter", WALL, (2.2, 0.65, 0.92), colours=("white", "grey", "black"), materials=("marble", "wooden"),
          verbs=("wipe", "clean", "clear"), synonyms=("countertop", "kitchen counter")),
        S("sink", ON, (0.6, 0.45, 0.2), parent=("counter", "vanity", "kitchen island"), colours=("white", "silver"), materials=("metal", "ceramic"),
          verbs=("clean", "turn on the tap at", "empty"), synonyms=("basin",)),
        S("stove", WALL, (0.75, 0.65, 0.92), colours=("black", "white", "silver"), materials=("metal",),
          verbs=("turn off", "clean", "check"), synonyms=("cooker", "oven")),
        S("refrigerator", WALL, (0.9, 0.7, 1.8), colours=("white", "silver", "black"), materials=("metal",),
          verbs=("open", "close", "get a drink from"), synonyms=("fridge",)),
        S("microwave", ON, (0.5, 0.38, 0.3), parent=("counter", "kitchen island"), colours=("white", "black", "silver"),
          materials=("metal",),
          verbs=("open", "turn on", "clean")),
        S("kitchen island", CENTER, (1.8, 0.9, 0.92), colours=("white", "grey", "brown"), materials=("marble", "wooden"),
          verbs=("wipe", "clean", "clear"), synonyms=("island",)),
        S("stool", CENTER, (0.4, 0.4, 0.75), colours=("black", "brown", "white"), materials=("wooden", "metal", "leather"),
          verbs=("move", "sit on", "push in"), synonyms=("bar stool",)),
        S("toilet", WALL, (0.4, 0.7, 0.8), colours=("white",), materials=("ceramic",), verbs=("clean", "flush", "scrub"),
          synonyms=("commode",)),
        S("bathtub", WALL, (1.7, 0.75, 0.6), colours=("white",), materials=("ceramic", "marble"),
          verbs=("clean", "fill", "drain"), synonyms=("tub", "bath")),
        S("shower", WALL, (0.9, 0.9, 2.0), materials=("glass",), verbs=("clean", "turn on", "scrub"),
          synonyms=("shower stall",)),
        S("vanity", WALL, (1.0, 0.5, 0.85), colours=("white", "brown", "grey"), materials=("wooden", "marble"),
          verbs=("wipe", "clean", "open"), synonyms=("bathroom cabinet", "bath cabinet")),
        S("towel", MOUNTED, (0.5, 0.05, 0.7), z=0.9, colours=("white", "blue", "green", "yellow", "grey"),
          materials=("fabric",), verbs=("fold", "hang up", "bring me"), synonyms=("hand towel",)),
        S("desk", WALL, (1.3, 0.65, 0.75), colours=("brown", "white", "black"), materials=("wooden", "metal", "glass"),
          verbs=("tidy", "clear", "wipe"), synonyms=("writing desk", "work desk")),
        S("office chair", CENTER, (0.6, 0.6, 1.0), colours=("black", "grey", "blue"), materials=("leather", "fabric"),
          verbs=("push in", "move", "sit on"), synonyms=("desk chair", "swivel chair")),
        S("computer", ON, (0.55, 0.25, 0.45), parent=("desk",), colours=("black", "white", "silver"),
          verbs=("turn on", "switch off", "unplug"), synonyms=("monitor", "pc")),
        S("filing cabinet", WALL, (0.5, 0.6, 1.2), colours=("grey", "black", "white"), materials=("metal",),
          verbs=("open", "close", "lock")),
        S("washing machine", WALL, (0.6, 0.6, 0.85), colours=("white", "silver"), materials=("metal",),
          verbs=("empty", "turn on", "open"), synonyms=("washer",)),
        S("dryer", WALL, (0.6, 0.6, 0.85), colours=("white", "silver"), materials=("metal",),
          verbs=("empty", "turn on", "open"), synonyms=("tumble dryer",)),
        S("laundry basket", CENTER, (0.5, 0.4, 0.5), colours=("white", "brown", "blue"), materials=("wicker", "plastic"),
          verbs=("empty", "pick up", "bring me"), synonyms=("hamper",)),
        S("shelf", WALL, (1.0, 0.35, 1.6), colours=("white", "brown", "grey"), materials=("wooden", "metal"),
          verbs=("tidy", "dust", "organize"), synonyms=("shelving unit", "rack")),
        S("coat rack", WALL, (0.5, 0.5, 1.8), colours=("black", "brown"), materials=("wooden", "metal"),
          verbs=("hang a coat on", "move"), synonyms=("coat stand",)),
        S("bench", WALL, (1.2, 0.4, 0.45), colours=("brown", "white", "black"), materials=("wooden", "metal"),
          verbs=("sit on", "wipe", "move"), synonyms=("seat",)),
        S("shoe rack", WALL, (0.8, 0.3, 0.6), colours=("brown", "black", "white"), materials=("wooden", "metal"),
          verbs=("tidy", "organize")),
        S("clock", MOUNTED, (0.35, 0.05, 0.35), z=1.8, colours=("white", "black", "brown"), materials=("wooden", "metal"),
          verbs=("check", "fix", "take down"), synonyms=("wall clock",)),
        S("piano", WALL, (1.5, 0.6, 1.2), colours=("black", "brown", "white"), materials=("wooden",),
          verbs=("play", "dust", "close the lid of")),
        S("pool table", CENTER, (2.2, 1.2, 0.8), colours=("green", "blue", "red"), materials=("wooden",),
          verbs=("clean", "rack the balls on", "cover"), synonyms=("billiard table",)),
        S("treadmill", CENTER, (1.8, 0.8, 1.3), colours=("black", "grey"), materials=("metal",),
          verbs=("turn on", "switch off", "wipe")),
        S("exercise bike", CENTER, (1.1, 0.6, 1.2), colours=("black", "grey", "red"), materials=("metal",),
          verbs=("wipe", "move"), synonyms=("stationary bike",)),
S("door", WALL, (0.9, 0.05, 2.05), colours=("white", "brown"), materials=("wooden",), target=False,
          verbs=("open", "close"), synonyms=("doorway",)),
    ]
}


@dataclass(frozen=True)
class Furnish:
    """How often and how many of an object a room type gets."""

    name: str
    prob: float
    count: tuple[int, int] = (1, 1)


@dataclass(frozen=True)
class RoomSpec:
    """A room type: name, plausible size, what it holds."""

    name: str
    size: tuple[float, float]  # min, max side in metres
    furniture: tuple[Furnish, ...] = field(default_factory=tuple)
    synonyms: tuple[str, ...] = ()


F = Furnish
ROOMS: dict[str, RoomSpec] = {
    r.name: r
    for r in [
        RoomSpec("hallway", (1.4, 12.0), (F("painting", 0.6, (1, 2)), F("ceiling light", 0.9, (1, 2)), F("rug", 0.3),
                                          F("bench", 0.25), F("plant", 0.3), F("clock", 0.2), F("mirror", 0.3)),
                 ("corridor", "hall")),
        RoomSpec("entryway", (2.2, 4.5), (F("coat rack", 0.6), F("shoe rack", 0.5), F("bench", 0.5), F("mirror", 0.5),
                                          F("rug", 0.6), F("chandelier", 0.5), F("plant", 0.4)),
                 ("foyer", "entrance hall")),
        RoomSpec("living room", (3.5, 7.0), (F("couch", 1.0, (1, 2)), F("armchair", 0.7, (1, 2)), F("coffee table", 0.9),
                                             F("vase", 0.5), F("tv", 0.7), F("rug", 0.7), F("window", 0.9, (1, 2)),
                                             F("curtain", 0.5), F("painting", 0.7, (1, 2)), F("plant", 0.6),
                                             F("fireplace", 0.35), F("bookshelf", 0.4), F("ceiling light", 0.6),
                                             F("ceiling fan", 0.3), F("piano", 0.12)),
                 ("lounge", "sitting room")),
        RoomSpec("family room", (3.2, 6.0), (F("couch", 1.0), F("armchair", 0.5), F("tv", 0.9), F("coffee table", 0.6),
                                             F("rug", 0.6), F("window", 0.7), F("bookshelf", 0.4), F("ceiling fan", 0.4),
                                             F("plant", 0.4)),
                 ("tv room", "den")),
        RoomSpec("kitchen", (3.0, 6.0), (F("counter", 1.0, (1, 2)), F("sink", 1.0), F("stove", 1.0), F("refrigerator", 1.0),
                                         F("microwave", 0.7), F("cabinet", 0.8, (1, 2)), F("kitchen island", 0.5),
                                         F("stool", 0.5, (2, 3)), F("window", 0.7), F("ceiling light", 0.8),
                                         F("clock", 0.25)),
                 ("kitchen area",)),
        RoomSpec("dining room", (3.0, 5.5), (F("dining table", 1.0), F("chair", 1.0, (4, 6)), F("chandelier", 0.7),
                                             F("cabinet", 0.5), F("window", 0.8), F("painting", 0.6), F("rug", 0.4),
                                             F("plant", 0.3)),
                 ("dining area",)),
        RoomSpec("bedroom", (3.0, 5.5), (F("bed", 1.0), F("pillow", 1.0, (1, 3)), F("nightstand", 0.9, (1, 2)),
                                         F("lamp", 0.8), F("dresser", 0.6), F("wardrobe", 0.5), F("mirror", 0.5),
                                         F("window", 0.9), F("curtain", 0.6), F("rug", 0.5), F("painting", 0.5),
                                         F("ceiling fan", 0.4), F("ceiling light", 0.5), F("armchair", 0.25),
                                         F("desk", 0.2)),
                 ("guest room", "master bedroom")),
        RoomSpec("bathroom", (1.8, 3.5), (F("toilet", 1.0), F("vanity", 1.0), F("sink", 0.95), F("mirror", 0.9), F("bathtub", 0.5),
                                          F("shower", 0.6), F("towel", 0.9, (1, 2)), F("ceiling light", 0.8),
                                          F("window", 0.4), F("plant", 0.15)),
                 ("restroom", "washroom")),
        RoomSpec("toilet", (1.2, 2.2), (F("toilet", 1.0), F("vanity", 0.8), F("sink", 0.8), F("mirror", 0.8), F("towel", 0.6),
                                        F("ceiling light", 0.7)),
                 ("half bath", "powder room")),
        RoomSpec("office", (2.6, 4.5), (F("desk", 1.0), F("office chair", 1.0), F("computer", 0.9), F("bookshelf", 0.7),
                                        F("filing cabinet", 0.4), F("window", 0.8), F("lamp", 0.3), F("plant", 0.4),
                                        F("painting", 0.4), F("ceiling light", 0.6), F("armchair", 0.3)),
                 ("study", "home office")),
        RoomSpec("closet", (1.2, 2.2), (F("shelf", 1.0, (1, 2)), F("laundry basket", 0.3), F("ceiling light", 0.6)),
                 ("walk-in closet", "storage room")),
        RoomSpec("laundry room", (1.8, 3.2), (F("washing machine", 1.0), F("dryer", 0.8), F("laundry basket", 0.8),
                                              F("shelf", 0.6), F("cabinet", 0.5), F("ceiling light", 0.7),
                                              F("window", 0.3)),
                 ("utility room", "mudroom")),
        RoomSpec("library", (3.0, 5.0), (F("bookshelf", 1.0, (2, 4)), F("armchair", 0.9, (1, 2)),
                                         F("rug", 0.6), F("coffee table", 0.5), F("window", 0.6), F("chandelier", 0.4),
                                         F("desk", 0.3)),
                 ("reading room",)),
        RoomSpec("game room", (3.5, 6.0), (F("pool table", 0.8), F("couch", 0.6), F("tv", 0.7), F("bookshelf", 0.3),
                                           F("stool", 0.4, (2, 3)), F("ceiling light", 0.8), F("painting", 0.5),
                                           F("window", 0.5)),
                 ("rec room", "games room")),
        RoomSpec("gym", (3.0, 5.0), (F("treadmill", 0.9), F("exercise bike", 0.7), F("mirror", 0.8), F("rug", 0.5),
                                     F("tv", 0.4), F("window", 0.6), F("ceiling light", 0.8)),
                 ("workout room", "exercise room")),
    ]
}

# Rooms a captioner may mistake for one another (a noise source).
CONFUSABLE_ROOMS: dict[str, tuple[str, ...]] = {
    "living room": ("family room", "lounge", "dining room"),
    "family room": ("living room", "game room"),
    "kitchen": ("dining room", "laundry room"),
    "dining room": ("kitchen", "living room"),
    "bedroom": ("living room", "office"),
    "bathroom": ("toilet", "laundry room"),
    "toilet": ("bathroom",),
    "office": ("library", "bedroom"),
    "library": ("office", "living room"),
    "closet": ("hallway", "laundry room"),
    "laundry room": ("bathroom", "kitchen", "closet"),
    "hallway": ("entryway", "living room"),
    "entryway": ("hallway", "living room"),
    "game room": ("family room", "living room"),
    "gym": ("game room", "living room"),
}

# Ground floor and upper floor room mixes (weights); hallway and stairs are added by the layout.
GROUND_ROOMS = {
    "living room": 3.0, "kitchen": 2.5, "dining room": 2.0, "toilet": 1.0, "office": 1.0,
    "laundry room": 0.8, "family room": 0.8, "library": 0.4, "game room": 0.4, "closet": 0.6,
    "bathroom": 0.6, "gym": 0.3, "bedroom": 0.5,
}
UPPER_ROOMS = {
    "bedroom": 4.0, "bathroom": 2.0, "closet": 1.2, "office": 1.0, "family room": 0.6,
    "laundry room": 0.4, "library": 0.3, "game room": 0.3, "gym": 0.3, "toilet": 0.3,
}
SMALL_ROOMS = ("closet", "toilet", "bathroom", "laundry room")

# Captioner generic fallbacks when it gives up on a view.
GENERIC_CAPTIONS = (
    "a room with a white wall",
    "a blurry photo of a room",
    "a view of a room",
    "a white wall and a ceiling",
    "a close up of a wall",
    "an empty room",
    "a corner of a room",
)

FLOOR_WORDS = ("first", "second", "third", "fourth")

# Hindi lexicon (transliterated) for the small hi-IN fraction of RxR records.
HINDI_ROOMS = {
    "hallway": "galiyara", "entryway": "pravesh kaksh", "living room": "baithak", "family room": "parivaar kaksh",
    "kitchen": "rasoi", "dining room": "bhojan kaksh", "bedroom": "shayan kaksh", "bathroom": "snaanghar",
    "toilet": "shauchalay", "office": "daftar", "closet": "almaari kaksh", "laundry room": "kapde dhone ka kamra",
    "library": "pustakalay", "game room": "khel kaksh", "gym": "vyayaamshaala",
}
HINDI_OBJECTS = {
    "bed": "palang", "pillow": "takiya", "nightstand": "chhoti mez", "lamp": "lamp", "dresser": "almaari",
    "wardrobe": "almaari", "mirror": "aaina", "rug": "kaleen", "window": "khidki", "curtain": "parda",
    "painting": "tasveer", "plant": "paudha", "couch": "sofa", "armchair": "kursi", "coffee table": "mez",
    "tv": "tv", "bookshelf": "kitaabon ki almaari", "dining table": "khaane ki mez", "chair": "kursi",
    "counter": "counter", "sink": "sink", "stove": "chulha", "refrigerator": "fridge", "toilet": "toilet",
    "bathtub": "bathtub", "desk": "mez", "door": "darwaza", "stairs": "seedhiyan", "bench": "bench",
    "piano": "piano", "clock": "ghadi", "towel": "tauliya", "shelf": "shelf", "cabinet": "almaari",
}
HINDI_COLOURS = {
    "white": "safed", "black": "kaala", "grey": "sleti", "brown": "bhoora", "blue": "neela", "red": "laal",
    "green": "hara", "beige": "halka bhoora", "yellow": "peela", "orange": "naarangi",
}


def room_synonyms(room: str) -> tuple[str, ...]:
    return ROOMS[room].synonyms if room in ROOMS else ()


def object_synonyms(name: str) -> tuple[str, ...]:
    return OBJECTS[name].synonyms if name in OBJECTS else ()
