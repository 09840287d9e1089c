"""The one configuration path of every stage's frozen parameter dataclass.

Each stage keeps its parameters in a frozen dataclass whose field defaults are the documented
values. Every way in goes through here:

* :func:`from_file` ``(cls, path, section)`` — a TOML (or, for the extraction, YAML) file: the
  ``[section]`` table when the file has one (so the file ``gtkit run`` writes, with one table per
  stage, works for every stage command), else the file's top-level keys.
* :func:`from_mapping` ``(cls, data, where)`` — a dict (a TOML table, keyword arguments).
* :func:`override` — an existing instance with some fields replaced.

Unknown keys, wrong types and values the class's ``__post_init__`` refuses (out of range) all
become a one-line :class:`~gtkit.errors.ConfigError` naming the file, the section and the key,
e.g. ``gtkit.toml [calibrate].min_pairs: expected an integer, got 'six'``. A class may list
renamed keys in ``CONFIG_ALIASES = {"old": "new"}``; the old spelling is still accepted.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any, TypeVar

from .errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

T = TypeVar("T")


def override(instance: T, mapping: dict[str, Any] | None, source: str = "config") -> T:
    """Return ``instance`` with the fields named in ``mapping`` replaced.

    Nested dataclass fields take a nested mapping (a TOML sub-table). Tuples accept lists.

    Raises:
        ConfigError: an unknown key, or a value of the wrong type (the message names
            ``source`` and the key).
    """
    if not mapping:
        return instance
    if not dataclasses.is_dataclass(instance):
        raise TypeError("override() needs a dataclass instance")
    fields = {f.name: f for f in dataclasses.fields(instance)}
    aliases: dict[str, str] = getattr(type(instance), "CONFIG_ALIASES", {})
    changes: dict[str, Any] = {}
    for key, value in mapping.items():
        if key in aliases and key not in fields:
            new = aliases[key]
            if new in mapping:
                raise ConfigError(f"{source}: {key!r} and {new!r} are the same parameter")
            key = new
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: unknown key {key!r} (known: {known})")
        current = getattr(instance, key)
        where = f"{source}.{key}"
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
            changes[key] = override(current, value, where)
        else:
            changes[key] = _coerce(current, value, where)
    return dataclasses.replace(instance, **changes)


def from_mapping(cls: type[T], data: Any, where: str = "config") -> T:
    """The defaults of dataclass ``cls`` overridden by ``data`` (see :func:`override`).

    Validation in ``__post_init__`` that raises ``TypeError``/``ValueError`` becomes a
    :class:`ConfigError` naming ``where``.
    """
    if not isinstance(data, dict):
        raise ConfigError(
            f"{where}: expected a table for {cls.__name__}, got {type(data).__name__}"
        )
    try:
        return override(cls(), data, where)
    except ConfigError as exc:
        msg = str(exc)
        # __post_init__ range checks name the key but not the file: prefix it once
        raise ConfigError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


#: The TOML table of every stage in a ``gtkit run`` config, with the aliases each accepts.
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "calibrate": (),
    "extract": (),
    "dataset": ("pair",),
    "train": (),
    "train_tpe": (),
    "evaluate": (),
    "inspect": (),
    "run": (),
}


def section_of(data: dict[str, Any], section: str, source: str) -> tuple[dict[str, Any], str]:
    """The part of a parsed config file that belongs to ``section``, and where it came from.

    The ``[section]`` table (or an alias of it, e.g. ``[pair]`` for ``[dataset]``) when the file
    has one; otherwise the file's top-level keys, less the other stages' tables (a file of one
    stage's parameters, or a whole-pipeline file without this stage's table: its defaults).
    """
    names = (section, *STAGE_SECTIONS.get(section, ()))
    found = [n for n in names if isinstance(data.get(n), dict)]
    if len(found) > 1:
        raise ConfigError(f"{source}: [{found[0]}] and [{found[1]}] are the same table; keep one")
    if found:
        return dict(data[found[0]]), f"{source} [{found[0]}]"
    stage_tables = {n for k, v in STAGE_SECTIONS.items() for n in (k, *v)}
    rest = {k: v for k, v in data.items() if not (k in stage_tables and isinstance(v, dict))}
    return rest, source


def from_file(
    cls: type[T], path: str | os.PathLike[str], section: str, *, data: dict[str, Any] | None = None
) -> T:
    """The defaults of ``cls`` overridden by the ``[section]`` of a config file.

    Args:
        path: a TOML file (``.yaml``/``.yml``: YAML, see :func:`load_config_file`).
        section: the stage's table, e.g. ``"extract"`` (see :func:`section_of`).
        data: the parsed file, when the caller has it already (``path`` then only names it).

    Raises:
        ConfigError: one line naming the file, the section and the key.
    """
    doc = load_config_file(path) if data is None else data
    mapping, where = section_of(doc, section, str(path))
    return from_mapping(cls, mapping, where)


def load_config_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A TOML file, or a YAML one (``.yaml``/``.yml``; PyYAML when installed, else flat
    ``key: value`` lines), as a dict.

    Raises:
        ConfigError: the file is missing, unreadable, or does not hold a mapping.
    """
    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml"):
        return load_toml(p)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    data = _load_yaml(p.read_text(encoding="utf-8", errors="replace"), p)
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of parameters")
    return data


def _coerce(current: Any, value: Any, where: str) -> Any:
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if isinstance(current, int) and not isinstance(current, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_freeze(v) for v in value)
    if isinstance(current, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return {k: _freeze(v) for k, v in value.items()}
    if current is None:
        return _freeze(value)
    raise ConfigError(f"{where}: cannot override a value of type {type(current).__name__}")


def _freeze(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a TOML file into a dict.

    Raises:
        ConfigError: the file is missing or is not valid TOML (names the file).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (invalid byte at offset {exc.start})") from None


def _load_yaml(text: str, path: Path) -> dict[str, Any]:
    """YAML text as a dict (PyYAML when installed, else flat ``key: value`` lines)."""
    try:
        import yaml  # type: ignore[import-untyped]
    except ModuleNotFoundError:
        yaml = None
    if yaml is not None:
        try:
            return yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    # Without PyYAML: the flat subset parameters need (`key: value`, optional `extract:` header,
    # numbers, booleans, null, [a, b] lists), parsed with JSON's scalar rules.
    out: dict[str, Any] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip() or line.strip() == "---":
            continue
        key, sep, value = line.strip().partition(":")
        if not sep:
            raise ConfigError(f"{path}:{lineno}: expected 'key: value'")
        value = value.strip()
        if value == "" and key == "extract":
            continue
        low = value.lower()
        if low in ("true", "false"):
            out[key] = low == "true"
        elif low in ("null", "~", "none"):
            out[key] = None
        else:
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError:
                raise ConfigError(f"{path}:{lineno}: cannot read value {value!r}") from None
    return out


def as_dict(instance: Any) -> dict[str, Any]:
    """JSON-ready dict of a (nested) parameter dataclass; tuples become lists."""
    return _jsonable(dataclasses.asdict(instance))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
