"""Typed fields of the settings dataclasses: a value from a config file or the command
line is checked against its field's type, and a wrong one is an error naming the field."""

from __future__ import annotations

import functools
import numbers
import typing
from dataclasses import fields

#: how an error names each field type
FIELD_KINDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a table"}


@functools.lru_cache(maxsize=None)
def field_types(cls) -> dict:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in fields(cls):
        hint, optional = hints[f.name], False
        if type(None) in typing.get_args(hint):
            optional, hint = True, next(a for a in typing.get_args(hint) if a is not type(None))
        out[f.name] = (hint, optional)
    return out


def check_field(cls, name: str, value, prefix: str = ""):
    """``value`` as field ``name`` of dataclass ``cls`` takes it (an int where a float
    goes becomes a float), or a ValueError naming the field (``prefix`` + name)."""
    types = field_types(cls)
    if name not in types:
        raise ValueError(f"unknown key {prefix + name!r} (known: {', '.join(prefix + k for k in types)})")
    hint, optional = types[name]
    if value is None:
        if optional or hint not in FIELD_KINDS:
            return value
        raise ValueError(f"{prefix}{name} must be {FIELD_KINDS[hint]}, got None")
    if hint not in FIELD_KINDS:
        return value
    if hint in (int, float):
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):  # numpy integers too
            return hint(value)
        if hint is float and isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
    elif isinstance(value, hint):
        return value
    raise ValueError(f"{prefix}{name} must be {FIELD_KINDS[hint]}, got {value!r}")


def check_fields(obj, prefix: str = "") -> None:
    for f in fields(obj):
        setattr(obj, f.name, check_field(type(obj), f.name, getattr(obj, f.name), prefix))
