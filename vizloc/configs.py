"""Frozen configuration dataclasses from mappings: nested tables or dotted keys, checked.

Every stage's configuration is a frozen dataclass (``LocalizeConfig``, ``SlamConfig``, …).
:func:`apply_mapping` puts values over one: nested like the dataclass (``{"filter":
{"likelihood_lambda": 0.3}}``, as a TOML or JSON file reads) or dotted
(``{"filter.likelihood_lambda": 0.3}``, as a sweep or a fork names a parameter). An unknown
key, a wrong type or a table where a value belongs raises :class:`ConfigError` naming the key
(``filter.likelihod_lambda``); the dataclass's own checks (``__post_init__``) name the value
that is out of range. :func:`flat` is the other way: every leaf of a configuration by its
dotted key, e.g. to say which parameters two runs differ in.

A dataclass whose fields were renamed lists them in a ``RENAMED`` class attribute (old name →
new name); the old names are still read, at any depth (files and stores written before).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from vizloc.errors import ConfigError, InputError

C = TypeVar("C")


def read_table(path: str | Path) -> dict[str, Any]:
    """The table of a parameter file: JSON (``.json``) or TOML (anything else); InputError naming
    the file (and the line, where the parser says it) when it cannot be read or parsed."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(p, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        values = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(p, exc.msg, exc.lineno) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(p, f"not a TOML file: {exc}") from None
    if not isinstance(values, dict):
        raise InputError(p, "must hold a table (object) of parameters")
    return values


def nested(values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with dotted keys turned into nested tables (nested ones are kept)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        parts = str(key).split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(".".join(parts[: i + 1]), "is a value and a table at once")
            node = child
        leaf = parts[-1]
        if isinstance(value, Mapping):
            merged = node.setdefault(leaf, {})
            if not isinstance(merged, dict):
                raise ConfigError(str(key), "is a value and a table at once")
            merged.update(nested(value))
        elif isinstance(node.get(leaf), dict):
            raise ConfigError(str(key), "is a value and a table at once")
        else:
            node[leaf] = value
    return out


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, key: str) -> Any:
    """``value`` as the field type ``tp`` (a ConfigError naming ``key`` when it is not): an
    integer field takes only integers, a float field integers or floats (finite), a bool only
    true / false, an optional field its type, a tuple an array."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in [a for a in typing.get_args(tp) if a is not type(None)]:
            try:
                return _convert(value, arg, key)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(key, " or ".join(errors))
    if origin is tuple:
        args: tuple[Any, ...] = typing.get_args(tp)
        if not isinstance(value, list | tuple):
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
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(key, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    raise ConfigError(key, f"fields of type {_type_name(tp)} cannot be set from a file")


def renamed_fields(cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` (the fields of a ``cls``) with old names replaced by ``cls.RENAMED``."""
    renames: Mapping[str, str] = getattr(cls, "RENAMED", {})
    return {renames.get(k, k): v for k, v in values.items()}


def apply_mapping(base: C, values: Mapping[str, Any], prefix: str = "") -> C:
    """``base`` with ``values`` (nested or dotted, see the module docstring) put over it, each
    value checked against its field's type; then the dataclass's own checks (``__post_init__``,
    ``validate``). Every ConfigError names the key in full, from ``prefix`` (e.g. ``"localize."``).
    """
    if not dataclasses.is_dataclass(base) or isinstance(base, type):
        raise TypeError(f"not a configuration dataclass: {base!r}")
    hints = typing.get_type_hints(type(base))
    fields = {f.name for f in dataclasses.fields(base)}
    changes: dict[str, Any] = {}
    for key, value in renamed_fields(type(base), nested(values)).items():
        name = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(name, f"unknown key; it takes {', '.join(sorted(fields))}")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            if not isinstance(value, Mapping):
                raise ConfigError(name, f"expected a table, got {type(value).__name__}")
            changes[key] = apply_mapping(current, value, f"{name}.")
        else:
            changes[key] = _convert(value, hints[key], name)
    try:
        out = dataclasses.replace(base, **changes)
        validate = getattr(out, "validate", None)
        if callable(validate):
            validate()
    except ConfigError as exc:
        if not prefix or exc.field.startswith(prefix):
            raise
        raise ConfigError(f"{prefix}{exc.field}", exc.reason) from None
    return out


def flat_keys(values: Mapping[str, Any], base: Any = None) -> list[str]:
    """The dotted keys of the leaves of ``values`` (nested or dotted); with ``base`` (the
    configuration they go over), old names as its dataclasses' ``RENAMED`` say are replaced."""

    def walk(node: Mapping[str, Any], prefix: str, cfg: Any) -> list[str]:
        out: list[str] = []
        items = renamed_fields(type(cfg), node) if dataclasses.is_dataclass(cfg) else node
        for key, value in items.items():
            if isinstance(value, Mapping):
                out += walk(value, f"{prefix}{key}.", getattr(cfg, key, None))
            else:
                out.append(f"{prefix}{key}")
        return out

    return walk(nested(values), "", base)


def flat(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """Every leaf value of a configuration dataclass by its dotted key."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.update(flat(value, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = value
    return out
