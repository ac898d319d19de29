"""A run's whole configuration as a TOML file: read with the standard library's
``tomllib``, written by a small writer of the tables it needs.

Layout (every run folder records its own as ``OUT/config.toml``)::

    data = "/path/to/data"          # the data root the run read
    dataset = "r2r"                 # EvalSettings fields, None left out
    K = 4
    ...
    [backend]                       # EvalSettings.backend (BackendSpec)
    kind = "hf"
    ...
    [eval]                          # the command's own options (ray, workers, modes, ...)
    workers = 2

``caption_words = 0`` means whole captions (None in EvalSettings), as ``--caption-words 0``.
Tables of the other commands are theirs: a command reads its own and leaves the rest.
No secret is ever written: a backend spec refuses options that carry one.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional

from dvvln.env.submission import atomic_write_text
from dvvln.eval.backends import BackendSpec, is_secret_option
from dvvln.eval.fields import check_field
from dvvln.eval.setup import EvalSettings

CONFIG_FILE = "config.toml"
#: the tables of commands that take --config, one per command
COMMAND_TABLES = ("eval", "ablate", "sweep", "study-verifiers")
#: keys of a config file besides EvalSettings' fields
RUN_KEYS = ("data",)
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


class ConfigError(ValueError):
    """A config file that cannot be read or holds a key no one takes."""


# -- writing -------------------------------------------------------------------------------------


def _key(key: str) -> str:
    if not isinstance(key, str):
        raise TypeError(f"TOML keys are strings, got {key!r}")
    return key if _BARE_KEY.match(key) else _string(key)


def _string(text: str) -> str:
    out = []
    for char in text:
        if char in _ESCAPES:
            out.append(_ESCAPES[char])
        elif ord(char) < 0x20 or ord(char) == 0x7F:
            out.append(f"\\u{ord(char):04X}")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'


def _value(value: Any, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if not -(2**63) <= value < 2**63:
            raise ValueError(f"{where}: {value} does not fit a TOML integer")
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, (list, tuple)):
        if any(item is None for item in value):
            raise ValueError(f"{where}: TOML arrays cannot hold None")
        return "[" + ", ".join(_value(item, where) for item in value) + "]"
    if isinstance(value, Mapping):
        items = [f"{_key(k)} = {_value(v, f'{where}.{k}')}" for k, v in value.items() if v is not None]
        return "{" + ", ".join(items) + "}"
    if isinstance(value, os.PathLike):
        return _string(os.fspath(value))
    raise ValueError(f"{where}: cannot write {type(value).__name__} {value!r} to TOML")


def dumps_toml(mapping: Mapping[str, Any], header: str = "") -> str:
    """TOML text for nested mappings of strings, numbers, booleans and lists; None is
    left out, an empty table too (it reads back as missing)."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]

    def table(path: tuple[str, ...], values: Mapping[str, Any]) -> None:
        scalars = {k: v for k, v in values.items() if v is not None and not isinstance(v, Mapping)}
        tables = {k: v for k, v in values.items() if isinstance(v, Mapping)}
        if path and scalars:
            lines.append("")
            lines.append("[" + ".".join(_key(p) for p in path) + "]")
        for key, value in scalars.items():
            lines.append(f"{_key(key)} = {_value(value, '.'.join((*path, key)))}")
        for key, value in tables.items():
            table((*path, key), value)

    table((), mapping)
    return "\n".join(lines).lstrip("\n") + "\n"


def settings_mapping(settings: EvalSettings) -> dict:
    """EvalSettings as a config file holds them (the inverse of :func:`settings_from_mapping`)."""
    values = {}
    for f in fields(settings):
        value = getattr(settings, f.name)
        if f.name == "backend":
            value = {b.name: getattr(value, b.name) for b in fields(value)}
            value["options"] = {k: v for k, v in value["options"].items() if not is_secret_option(k)}
        elif f.name == "caption_words" and value is None:
            value = 0
        values[f.name] = value
    return values


def config_text(settings: EvalSettings, data: Optional[os.PathLike | str] = None, command: Optional[str] = None,
                command_values: Optional[Mapping[str, Any]] = None) -> str:
    """The TOML a run folder records: the data root, the settings and the command's own options."""
    mapping: dict = {"data": os.path.abspath(data) if data is not None else None}
    mapping.update(settings_mapping(settings))
    if command is not None and command_values:
        mapping[command] = {k: v for k, v in command_values.items() if v is not None}
    verb = command.replace("-", " ") if command else "eval"
    header = (f"dvvln {verb}: the resolved configuration of this run.\n"
              f"`dvvln {verb} --config THIS_FILE --out NEW` runs it again.")
    return dumps_toml(mapping, header)


def write_config(folder: Path | str, settings: EvalSettings, data: Optional[os.PathLike | str] = None,
                 command: Optional[str] = None, command_values: Optional[Mapping[str, Any]] = None) -> Path:
    """Write FOLDER/config.toml atomically; returns its path."""
    path = Path(folder) / CONFIG_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, config_text(settings, data, command, command_values))
    return path


# -- reading -------------------------------------------------------------------------------------


def settings_from_mapping(mapping: Mapping[str, Any], source: str = "settings") -> EvalSettings:
    """EvalSettings from a config mapping (run keys and command tables ignored); bad keys
    or values are ConfigErrors that name ``source``."""
    values = {k: v for k, v in mapping.items() if k not in RUN_KEYS and k not in COMMAND_TABLES}
    check_settings_keys(values, source)
    try:
        return EvalSettings(**values)
    except ValueError as error:
        raise ConfigError(f"{source}: {error}") from error


def check_settings_keys(values: Mapping[str, Any], source: str) -> None:
    """Every key an EvalSettings field (and every [backend] key a BackendSpec field), with
    the right type: else a ConfigError naming ``source`` and the key."""
    known = {f.name for f in fields(EvalSettings)}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"{source}: unknown key {key!r}")
        if key == "backend":
            if not isinstance(value, Mapping):
                raise ConfigError(f"{source}: backend must be a table ([backend]), got {value!r}")
            spec_fields = {f.name for f in fields(BackendSpec)}
            for name, item in value.items():
                if name not in spec_fields:
                    hint = (" (secrets stay in the environment: $DVVLN_API_KEY or $OPENAI_API_KEY)"
                            if is_secret_option(name) else "")
                    raise ConfigError(f"{source}: unknown key 'backend.{name}'{hint}")
                _checked(BackendSpec, name, item, "backend.", source)
        else:
            _checked(EvalSettings, key, value, "", source)


def _checked(cls, name: str, value: Any, prefix: str, source: str) -> Any:
    try:
        return check_field(cls, name, value, prefix)
    except ValueError as error:
        raise ConfigError(f"{source}: {error}") from error


@dataclass
class ConfigFile:
    """A config file read for one command: its settings mapping (EvalSettings fields,
    ``backend`` a table), the data root and the command's own table."""

    path: Path
    settings: dict = field(default_factory=dict)
    data: Optional[str] = None
    command: dict = field(default_factory=dict)


def read_config(path: Path | str, command: Optional[str] = None, command_keys: Iterable[str] = ()) -> ConfigFile:
    """Read a config file for ``command`` (one of COMMAND_TABLES), whose table may hold
    ``command_keys``. Unknown keys, in any table this command reads, are ConfigErrors
    naming the file and the key."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            raw = tomllib.load(handle)
    except FileNotFoundError as error:
        raise ConfigError(f"{path}: no such config file") from error
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: not a readable TOML file: {error}") from error
    source = str(path)
    data = raw.pop("data", None)
    if data is not None and not isinstance(data, str):
        raise ConfigError(f"{source}: data must be a string (the data root), got {data!r}")
    tables = {name: raw.pop(name) for name in COMMAND_TABLES if name in raw}
    check_settings_keys(raw, source)
    own = tables.get(command, {}) if command else {}
    if not isinstance(own, Mapping):
        raise ConfigError(f"{source}: {command} must be a table ([{command}]), got {own!r}")
    allowed = set(command_keys)
    for key in own:
        if key not in allowed:
            raise ConfigError(f"{source}: unknown key '{command}.{key}'")
    return ConfigFile(path, dict(raw), data, dict(own))
