"""Configuration files: TOML tables nested like the configuration dataclasses.

One file may configure both commands; each reads its own table::

    [map]                      # vizloc build-map: MapBuildConfig
    keyframe_spacing_m = 1.0

    [localize]                 # vizloc localize: LocalizeConfig
    scorer = "combined"

    [localize.filter]          # its RouteFilterConfig
    particles = 2000

A key the dataclass does not have, a value of the wrong type (an integer field takes only
integers; a float field integers or floats; an optional field its type, leaving the key out
means the default) or a value out of range is a :class:`~vizloc.errors.ConfigError` naming the
key with its table, e.g. ``localize.filter.particles: must be in [10, 1e6] (got 3)``.
:func:`defaults_toml` writes the defaults in the same layout (fields without a value, such as
an unset ``stop``, are written as comments). Files are read with the standard ``tomllib``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from vizloc.errors import ConfigError, InputError

T = TypeVar("T")

#: The top-level tables and the dataclass each one builds (filled in by :func:`sections`).
SECTION_NAMES = ("map", "localize")


def sections() -> dict[str, type]:
    """``{table name: configuration dataclass}`` of the commands that read a config file."""
    from vizloc.engine import LocalizeConfig
    from vizloc.keyframes import MapBuildConfig

    return {"map": MapBuildConfig, "localize": LocalizeConfig}


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed file; an unreadable or malformed file is an InputError naming it."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(p, f"not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - set(SECTION_NAMES))
    if unknown:
        raise ConfigError(unknown[0], f"unknown table; known: {', '.join(SECTION_NAMES)}")
    return doc


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, key: str) -> Any:
    """``value`` as the field type ``tp`` (a ConfigError naming ``key`` when it is not)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for a in [a for a in typing.get_args(tp) if a is not type(None)]:
            try:
                return _convert(value, a, key)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(key, " or ".join(errors))
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table, got {type(value).__name__}")
        return build(tp, value, key)
    if origin is tuple:
        args: tuple[Any, ...] = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(key, f"expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], key) for v in value)
        if len(value) != len(args):
            raise ConfigError(key, f"expected an array of {len(args)}, got {len(value)}")
        return tuple(_convert(v, a, key) for v, a in zip(value, args, strict=True))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(key, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    raise ConfigError(key, f"fields of type {_type_name(tp)} cannot be set from a file")


def build(cls: type[T], table: dict[str, Any], prefix: str) -> T:
    """An instance of the dataclass ``cls`` from ``table`` (missing keys keep their defaults).

    Checks keys and types, then runs the dataclass's own ``validate``/``__post_init__`` range
    checks; every ConfigError is re-raised with the key's full dotted name.
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    for name, value in table.items():
        key = f"{prefix}.{name}"
        if name not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(key, f"unknown key; {prefix} takes {known}")
        values[name] = _convert(value, hints[name], key)
    try:
        obj = cls(**values)
        validate = getattr(obj, "validate", None)
        if callable(validate):
            validate()
    except ConfigError as exc:
        if exc.field.startswith(prefix + "."):
            raise
        raise ConfigError(f"{prefix}.{exc.field}", exc.reason) from None
    return obj


def load_section(path: str | Path | None, section: str, default: T) -> T:
    """The ``section`` table of the file at ``path`` as ``type(default)`` (``default`` if no file)."""
    if path is None:
        return default
    doc = read_toml(path)
    table = doc.get(section, {})
    if not isinstance(table, dict):
        raise ConfigError(section, "expected a table")
    return build(type(default), table, section)


# --------------------------------------------------------------------------- writing


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _table_lines(obj: Any, name: str) -> list[str]:
    lines = [f"[{name}]"]
    nested = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            nested.append((f.name, value))
        elif value is None:
            lines.append(f"# {f.name} =  (not set)")
        else:
            lines.append(f"{f.name} = {_toml_value(value)}")
    for sub, value in nested:
        lines.append("")
        lines.extend(_table_lines(value, f"{name}.{sub}"))
    return lines


def defaults_toml() -> str:
    """The default configuration of every section as a TOML document (``tomllib`` reads it)."""
    out: list[str] = [
        "# vizloc defaults: `vizloc build-map --config FILE` reads [map],",
        "# `vizloc localize --config FILE` reads [localize] and [localize.filter].",
        "",
    ]
    for name, cls in sections().items():
        out.extend(_table_lines(cls(), name))
        out.append("")
    return "\n".join(out)
