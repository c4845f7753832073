"""Configuration files: TOML tables nested like the configuration dataclasses.

One file may configure both commands; each reads its own table::

    [map]                      # vizloc build-map: MapBuildConfig
    keyframe_spacing_m = 1.0

    [localize]                 # vizloc localize: LocalizeConfig
    scorer = "combined"

    [localize.filter]          # its RouteFilterConfig
    n_particles = 2000

A key the dataclass does not have, a value of the wrong type or out of range is a
:class:`~vizloc.errors.ConfigError` naming the key with its table, e.g.
``localize.filter.n_particles: must be in [10, 1e6] (got 3)`` (the checks are
:func:`vizloc.configs.apply_mapping`'s, the same as a fork's, a sweep's or a SLAM parameter
file's). :func:`defaults_toml` writes the defaults in the same layout (fields without a value,
such as an unset ``stop``, are written as comments).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, TypeVar

from vizloc.configs import apply_mapping, read_table
from vizloc.errors import ConfigError

T = TypeVar("T")

#: The top-level tables and the dataclass each one builds (filled in by :func:`sections`).
SECTION_NAMES = ("map", "localize")


def sections() -> dict[str, type]:
    """``{table name: configuration dataclass}`` of the commands that read a config file."""
    from vizloc.route.engine import LocalizeConfig
    from vizloc.route.keyframes import MapBuildConfig

    return {"map": MapBuildConfig, "localize": LocalizeConfig}


def load_section(path: str | Path | None, section: str, default: T) -> T:
    """The ``section`` table of the file at ``path`` over ``default`` (``default`` without a file);
    a table the file should not have is a ConfigError naming it."""
    if path is None:
        return default
    doc = read_table(path)
    unknown = sorted(set(doc) - set(SECTION_NAMES))
    if unknown:
        raise ConfigError(unknown[0], f"unknown table; known: {', '.join(SECTION_NAMES)}")
    table = doc.get(section, {})
    if not isinstance(table, dict):
        raise ConfigError(section, "expected a table")
    return apply_mapping(default, table, prefix=f"{section}.")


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
