"""Parameter plumbing shared by every stage's frozen dataclasses.

Each stage keeps its parameters in a frozen dataclass whose field defaults are the documented
values. :func:`override` builds a new instance from a mapping (a TOML table), rejecting unknown
keys and wrong types with a one-line :class:`~gtkit.errors.ConfigError` that names the source;
:func:`from_mapping` does the same starting from the defaults; :func:`load_toml` reads a file.
"""

from __future__ import annotations

import dataclasses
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
    changes: dict[str, Any] = {}
    for key, value in mapping.items():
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
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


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


def as_dict(instance: Any) -> dict[str, Any]:
    """JSON-ready dict of a (nested) parameter dataclass; tuples become lists."""
    return _jsonable(dataclasses.asdict(instance))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
